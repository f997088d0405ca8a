//! The interior orientation of a frame camera with additional parameters: principal distance,
//! principal point, Brown's radial (K1, K2, K3) and decentring (P1, P2) distortion, affinity
//! and shear (B1, B2), and Ebner's 12 parameters. docs/calibration.md gives the formulas.

use super::frame::{FrameCamera, Projection};
use super::rotation::OpkRotation;

/// Number of camera parameters.
pub const PARAMETERS: usize = 22;

/// Names of the camera parameters, in storage order (as in project.toml `estimate`).
pub const PARAMETER_NAMES: [&str; PARAMETERS] = [
    "principal_distance",
    "x0",
    "y0",
    "K1",
    "K2",
    "K3",
    "P1",
    "P2",
    "B1",
    "B2",
    "E1",
    "E2",
    "E3",
    "E4",
    "E5",
    "E6",
    "E7",
    "E8",
    "E9",
    "E10",
    "E11",
    "E12",
];

/// Index of the first of Ebner's parameters.
const EBNER: usize = 10;

/// A camera's interior orientation and additional parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    /// Values in the order of [`PARAMETER_NAMES`] (image units: c, x0, y0 in the unit, the
    /// distortion coefficients in the matching powers of it).
    pub values: [f64; PARAMETERS],
    /// Ebner's grid spacing b (image units): the parameters are orthogonal on a 3 x 3 grid of
    /// spacing b about the principal point.
    pub ebner_base: f64,
}

/// A projection with the Jacobian with respect to every camera parameter as well.
#[derive(Debug, Clone, Copy)]
pub struct CalibratedProjection {
    /// Image coordinates, orientation and point Jacobians (distortion included).
    pub projection: Projection,
    /// d(x, y) / d(camera parameters).
    pub d_camera: [[f64; PARAMETERS]; 2],
}

impl Calibration {
    /// A camera without distortion.
    pub fn new(camera: FrameCamera) -> Self {
        let mut values = [0.0; PARAMETERS];
        values[0] = camera.principal_distance;
        values[1] = camera.x0;
        values[2] = camera.y0;
        Calibration {
            values,
            ebner_base: 1.0,
        }
    }

    /// The distortion-free camera of c, x0, y0.
    pub fn frame(&self) -> FrameCamera {
        FrameCamera {
            principal_distance: self.values[0],
            x0: self.values[1],
            y0: self.values[2],
        }
    }

    /// Whether every distortion parameter is zero.
    pub fn is_plain(&self) -> bool {
        self.values[3..].iter().all(|&v| v == 0.0)
    }

    /// The distortion (dx, dy) at reduced coordinates (xb, yb) = (x - x0, y - y0) of the ideal
    /// image, its 2 x 2 derivative, and the derivatives with respect to the parameters 3...
    fn distortion(&self, xb: f64, yb: f64) -> ([f64; 2], [[f64; 2]; 2], [[f64; PARAMETERS]; 2]) {
        let v = &self.values;
        let (k1, k2, k3, p1, p2, b1, b2) = (v[3], v[4], v[5], v[6], v[7], v[8], v[9]);
        let e = &v[EBNER..];
        let r2 = xb * xb + yb * yb;
        let radial = k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
        let dradial = k1 + 2.0 * k2 * r2 + 3.0 * k3 * r2 * r2; // d radial / d r2
        let s = 2.0 * self.ebner_base * self.ebner_base / 3.0;
        let (x, y) = (xb, yb);
        let (xs, ys) = (x * x - s, y * y - s);
        let ebx = e[0] * x + e[1] * y - e[2] * (2.0 * x * x - 2.0 * s)
            + e[3] * x * y
            + e[4] * ys
            + e[6] * x * ys
            + e[8] * y * xs
            + e[10] * xs * ys;
        let eby = -e[0] * y + e[1] * x + e[2] * x * y - e[3] * (2.0 * y * y - 2.0 * s)
            + e[5] * xs
            + e[7] * y * xs
            + e[9] * x * ys
            + e[11] * xs * ys;
        let dx = x * radial + p1 * (r2 + 2.0 * x * x) + 2.0 * p2 * x * y + b1 * x + b2 * y + ebx;
        let dy = y * radial + p2 * (r2 + 2.0 * y * y) + 2.0 * p1 * x * y + eby;
        let ebx_x = e[0] - 4.0 * e[2] * x
            + e[3] * y
            + e[6] * ys
            + 2.0 * e[8] * x * y
            + 2.0 * e[10] * x * ys;
        let ebx_y = e[1]
            + e[3] * x
            + 2.0 * e[4] * y
            + 2.0 * e[6] * x * y
            + e[8] * xs
            + 2.0 * e[10] * y * xs;
        let eby_x = e[1]
            + e[2] * y
            + 2.0 * e[5] * x
            + 2.0 * e[7] * x * y
            + e[9] * ys
            + 2.0 * e[11] * x * ys;
        let eby_y = -e[0] + e[2] * x - 4.0 * e[3] * y
            + e[7] * xs
            + 2.0 * e[9] * x * y
            + 2.0 * e[11] * y * xs;
        let d = [
            [
                radial + 2.0 * x * x * dradial + 6.0 * p1 * x + 2.0 * p2 * y + b1 + ebx_x,
                2.0 * x * y * dradial + 2.0 * p1 * y + 2.0 * p2 * x + b2 + ebx_y,
            ],
            [
                2.0 * x * y * dradial + 2.0 * p2 * x + 2.0 * p1 * y + eby_x,
                radial + 2.0 * y * y * dradial + 6.0 * p2 * y + 2.0 * p1 * x + eby_y,
            ],
        ];
        let mut dp = [[0.0; PARAMETERS]; 2];
        let rows = [
            // K1, K2, K3
            (3, [x * r2, y * r2]),
            (4, [x * r2 * r2, y * r2 * r2]),
            (5, [x * r2 * r2 * r2, y * r2 * r2 * r2]),
            // P1, P2
            (6, [r2 + 2.0 * x * x, 2.0 * x * y]),
            (7, [2.0 * x * y, r2 + 2.0 * y * y]),
            // B1, B2
            (8, [x, 0.0]),
            (9, [y, 0.0]),
            // Ebner 1-12
            (EBNER, [x, -y]),
            (EBNER + 1, [y, x]),
            (EBNER + 2, [-(2.0 * x * x - 2.0 * s), x * y]),
            (EBNER + 3, [x * y, -(2.0 * y * y - 2.0 * s)]),
            (EBNER + 4, [ys, 0.0]),
            (EBNER + 5, [0.0, xs]),
            (EBNER + 6, [x * ys, 0.0]),
            (EBNER + 7, [0.0, y * xs]),
            (EBNER + 8, [y * xs, 0.0]),
            (EBNER + 9, [0.0, x * ys]),
            (EBNER + 10, [xs * ys, 0.0]),
            (EBNER + 11, [0.0, xs * ys]),
        ];
        for (k, [gx, gy]) in rows {
            dp[0][k] = gx;
            dp[1][k] = gy;
        }
        ([dx, dy], d, dp)
    }

    /// Image coordinates of `point` from `eo`, distortion included.
    pub fn project(&self, eo: &[f64; 6], point: &[f64; 3]) -> [f64; 2] {
        self.project_with_jacobians(eo, point).projection.xy
    }

    /// Image coordinates with the Jacobians with respect to orientation, point and camera.
    pub fn project_with_jacobians(&self, eo: &[f64; 6], point: &[f64; 3]) -> CalibratedProjection {
        self.project_rotated_with_jacobians(&OpkRotation::new(eo[3], eo[4], eo[5]), eo, point)
    }

    /// Image coordinates and Jacobians, the rotation of `eo` prepared as `rot`.
    pub fn project_rotated_with_jacobians(
        &self,
        rot: &OpkRotation,
        eo: &[f64; 6],
        point: &[f64; 3],
    ) -> CalibratedProjection {
        let mut p = self.frame().project_rotated_with_jacobians(rot, eo, point);
        let c = self.values[0];
        let (xb, yb) = (p.xy[0] - self.values[1], p.xy[1] - self.values[2]);
        let (dxy, d, mut d_camera) = self.distortion(xb, yb);
        // x = x0 + xb + dx(xb, yb): the ideal Jacobians go through (I + D).
        let m = [[1.0 + d[0][0], d[0][1]], [d[1][0], 1.0 + d[1][1]]];
        let chain = |j0: f64, j1: f64| [m[0][0] * j0 + m[0][1] * j1, m[1][0] * j0 + m[1][1] * j1];
        for k in 0..6 {
            let [a, b] = chain(p.d_orientation[0][k], p.d_orientation[1][k]);
            p.d_orientation[0][k] = a;
            p.d_orientation[1][k] = b;
        }
        for k in 0..3 {
            let [a, b] = chain(p.d_point[0][k], p.d_point[1][k]);
            p.d_point[0][k] = a;
            p.d_point[1][k] = b;
        }
        // (xb, yb) scale with c; x0 and y0 shift the image only.
        let [gc0, gc1] = chain(xb / c, yb / c);
        d_camera[0][0] = gc0;
        d_camera[1][0] = gc1;
        d_camera[0][1] = 1.0;
        d_camera[1][2] = 1.0;
        p.xy = [self.values[1] + xb + dxy[0], self.values[2] + yb + dxy[1]];
        CalibratedProjection {
            projection: p,
            d_camera,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> Calibration {
        let mut cal = Calibration::new(FrameCamera {
            principal_distance: 153.0,
            x0: 0.01,
            y0: -0.02,
        });
        let distortion = [
            2e-6, -3e-10, 1e-15, 4e-6, -2e-6, 1e-4, -2e-4, 1e-5, -2e-5, 3e-7, -1e-7, 2e-7, 5e-7,
            -3e-7, 1e-9, 2e-9, -1e-9, 3e-12, -2e-12,
        ];
        cal.values[3..].copy_from_slice(&distortion);
        cal.ebner_base = 80.0;
        cal
    }

    #[test]
    fn without_distortion_it_is_the_frame_camera() {
        let cal = Calibration::new(FrameCamera {
            principal_distance: 153.0,
            x0: 0.01,
            y0: -0.02,
        });
        let gon = std::f64::consts::PI / 200.0;
        let eo = [500.0, 300.0, 1200.0, 2.0 * gon, -1.5 * gon, 30.0 * gon];
        let xy = cal.project(&eo, &[620.0, 250.0, 35.0]);
        assert!((xy[0] - 5.678989).abs() < 5e-7 && (xy[1] + 15.664436).abs() < 5e-7);
        assert!(cal.is_plain() && !camera().is_plain());
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let cal = camera();
        let eo = [500.0, 300.0, 1200.0, 0.07, -0.05, 0.9];
        let pt = [820.0, -150.0, 35.0];
        let p = cal.project_with_jacobians(&eo, &pt);
        let check = |fd: f64, an: f64, what: String| {
            assert!(
                (fd - an).abs() < 1e-6 * (1.0 + an.abs()),
                "{what}: {fd} vs {an}"
            );
        };
        for j in 0..6 {
            let h = if j < 3 { 1e-4 } else { 1e-7 };
            let (mut a, mut b) = (eo, eo);
            a[j] += h;
            b[j] -= h;
            let (xa, xb) = (cal.project(&a, &pt), cal.project(&b, &pt));
            for row in 0..2 {
                let fd = (xa[row] - xb[row]) / (2.0 * h);
                check(
                    fd,
                    p.projection.d_orientation[row][j],
                    format!("eo {j} row {row}"),
                );
            }
        }
        for j in 0..3 {
            let (mut a, mut b) = (pt, pt);
            a[j] += 1e-4;
            b[j] -= 1e-4;
            let (xa, xb) = (cal.project(&eo, &a), cal.project(&eo, &b));
            for row in 0..2 {
                let fd = (xa[row] - xb[row]) / 2e-4;
                check(
                    fd,
                    p.projection.d_point[row][j],
                    format!("point {j} row {row}"),
                );
            }
        }
        for j in 0..PARAMETERS {
            // Steps scaled to each parameter's effect: about 1e-4 image units at the corner.
            let h = 1e-4
                / p.d_camera[0][j]
                    .abs()
                    .max(p.d_camera[1][j].abs())
                    .max(1e-12);
            let (mut a, mut b) = (cal, cal);
            a.values[j] += h;
            b.values[j] -= h;
            let (xa, xb) = (a.project(&eo, &pt), b.project(&eo, &pt));
            for row in 0..2 {
                let fd = (xa[row] - xb[row]) / (2.0 * h);
                let an = p.d_camera[row][j];
                assert!(
                    (fd - an).abs() < 1e-6 * (an.abs() + p.d_camera[0][j].abs() + 1e-9),
                    "{} row {row}: {fd} vs {an}",
                    PARAMETER_NAMES[j]
                );
            }
        }
    }
}
