//! The frame camera and the collinearity equations (docs/format.md, conventions).

use super::rotation::{Mat3, OpkRotation};

/// A frame camera: principal distance and principal point, in image units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameCamera {
    /// Principal distance c.
    pub principal_distance: f64,
    /// Principal point x0.
    pub x0: f64,
    /// Principal point y0.
    pub y0: f64,
}

/// The projection of one object point with its Jacobians.
#[derive(Debug, Clone, Copy)]
pub struct Projection {
    /// Computed image coordinates (x, y).
    pub xy: [f64; 2],
    /// d(x, y) / d(X0, Y0, Z0, omega, phi, kappa).
    pub d_orientation: [[f64; 6]; 2],
    /// d(x, y) / d(X, Y, Z).
    pub d_point: [[f64; 3]; 2],
    /// Depth of the point along the viewing direction (negative: behind the camera).
    pub depth: f64,
}

fn transpose_times(r: &Mat3, d: &[f64; 3]) -> [f64; 3] {
    [
        r[0][0] * d[0] + r[1][0] * d[1] + r[2][0] * d[2],
        r[0][1] * d[0] + r[1][1] * d[1] + r[2][1] * d[2],
        r[0][2] * d[0] + r[1][2] * d[1] + r[2][2] * d[2],
    ]
}

impl FrameCamera {
    /// Image coordinates of `point` seen from exterior orientation
    /// `eo = [X0, Y0, Z0, omega, phi, kappa]` (angles in radians).
    pub fn project(&self, eo: &[f64; 6], point: &[f64; 3]) -> [f64; 2] {
        self.project_rotated(&OpkRotation::new(eo[3], eo[4], eo[5]), eo, point)
    }

    /// Image coordinates of `point`, the rotation of `eo` prepared as `rot`.
    pub fn project_rotated(&self, rot: &OpkRotation, eo: &[f64; 6], point: &[f64; 3]) -> [f64; 2] {
        let d = [point[0] - eo[0], point[1] - eo[1], point[2] - eo[2]];
        let q = transpose_times(&rot.r, &d);
        let c = self.principal_distance;
        let inv = 1.0 / q[2];
        [self.x0 - c * q[0] * inv, self.y0 - c * q[1] * inv]
    }

    /// Image coordinates and their analytic Jacobians.
    pub fn project_with_jacobians(&self, eo: &[f64; 6], point: &[f64; 3]) -> Projection {
        self.project_rotated_with_jacobians(&OpkRotation::new(eo[3], eo[4], eo[5]), eo, point)
    }

    /// Image coordinates and their analytic Jacobians, the rotation of `eo` prepared as `rot`.
    pub fn project_rotated_with_jacobians(
        &self,
        rot: &OpkRotation,
        eo: &[f64; 6],
        point: &[f64; 3],
    ) -> Projection {
        let (r, dr) = (&rot.r, &rot.d);
        let d = [point[0] - eo[0], point[1] - eo[1], point[2] - eo[2]];
        // Camera-frame coordinates: q = R^T d; x = x0 - c q1/q3, y = y0 - c q2/q3.
        let q = transpose_times(r, &d);
        let c = self.principal_distance;
        let inv = 1.0 / q[2];
        let xy = [self.x0 - c * q[0] * inv, self.y0 - c * q[1] * inv];
        // d(x,y)/dq
        let dxq = [-c * inv, 0.0, c * q[0] * inv * inv];
        let dyq = [0.0, -c * inv, c * q[1] * inv * inv];
        let mut d_point = [[0.0; 3]; 2];
        let mut d_orientation = [[0.0; 6]; 2];
        for (row, dq) in [dxq, dyq].iter().enumerate() {
            // dq/dX = R^T, so d/dX_j = sum_i dq_i * r[j][i].
            for j in 0..3 {
                let v = dq[0] * r[j][0] + dq[1] * r[j][1] + dq[2] * r[j][2];
                d_point[row][j] = v;
                d_orientation[row][j] = -v;
            }
            for (a, dra) in dr.iter().enumerate() {
                let dqa = transpose_times(dra, &d);
                d_orientation[row][3 + a] = dq[0] * dqa[0] + dq[1] * dqa[1] + dq[2] * dqa[2];
            }
        }
        Projection {
            xy,
            d_orientation,
            d_point,
            depth: -q[2],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GON: f64 = std::f64::consts::PI / 200.0;

    #[test]
    fn format_test_vector_nadir() {
        let cam = FrameCamera {
            principal_distance: 150.0,
            x0: 0.0,
            y0: 0.0,
        };
        let xy = cam.project(&[0.0, 0.0, 1000.0, 0.0, 0.0, 0.0], &[100.0, 50.0, 0.0]);
        assert!((xy[0] - 15.0).abs() < 1e-12);
        assert!((xy[1] - 7.5).abs() < 1e-12);
    }

    #[test]
    fn format_test_vector_tilted() {
        let cam = FrameCamera {
            principal_distance: 153.0,
            x0: 0.01,
            y0: -0.02,
        };
        let eo = [500.0, 300.0, 1200.0, 2.0 * GON, -1.5 * GON, 30.0 * GON];
        let xy = cam.project(&eo, &[620.0, 250.0, 35.0]);
        assert!((xy[0] - 5.678989).abs() < 5e-7, "x = {}", xy[0]);
        assert!((xy[1] + 15.664436).abs() < 5e-7, "y = {}", xy[1]);
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let cam = FrameCamera {
            principal_distance: 153.0,
            x0: 0.01,
            y0: -0.02,
        };
        let eo = [500.0, 300.0, 1200.0, 0.07, -0.05, 0.9];
        let pt = [620.0, 250.0, 35.0];
        let p = cam.project_with_jacobians(&eo, &pt);
        for j in 0..6 {
            let h = if j < 3 { 1e-4 } else { 1e-7 };
            let (mut a, mut b) = (eo, eo);
            a[j] += h;
            b[j] -= h;
            let (xa, xb) = (cam.project(&a, &pt), cam.project(&b, &pt));
            for row in 0..2 {
                let fd = (xa[row] - xb[row]) / (2.0 * h);
                let an = p.d_orientation[row][j];
                assert!(
                    (fd - an).abs() < 1e-6 * (1.0 + an.abs()),
                    "eo {j} row {row}: {fd} vs {an}"
                );
            }
        }
        for j in 0..3 {
            let h = 1e-4;
            let (mut a, mut b) = (pt, pt);
            a[j] += h;
            b[j] -= h;
            let (xa, xb) = (cam.project(&eo, &a), cam.project(&eo, &b));
            for row in 0..2 {
                let fd = (xa[row] - xb[row]) / (2.0 * h);
                let an = p.d_point[row][j];
                assert!(
                    (fd - an).abs() < 1e-6 * (1.0 + an.abs()),
                    "pt {j} row {row}: {fd} vs {an}"
                );
            }
        }
    }
}
