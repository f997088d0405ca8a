//! The COLMAP camera models (`colmap/sensor/models.h`), each mapping a point in the camera
//! frame to pixels. The camera looks down +z; the normalized coordinates are u = X/Z, v = Y/Z;
//! the distortion (du, dv) is added to them, then x = fx (u + du) + cx, y = fy (v + dv) + cy.
//!
//! | model | id | parameters | distortion |
//! |---|---|---|---|
//! | SIMPLE_PINHOLE | 0 | f, cx, cy | none |
//! | PINHOLE | 1 | fx, fy, cx, cy | none |
//! | SIMPLE_RADIAL | 2 | f, cx, cy, k | (u, v) k r^2 |
//! | RADIAL | 3 | f, cx, cy, k1, k2 | (u, v) (k1 r^2 + k2 r^4) |
//! | OPENCV | 4 | fx, fy, cx, cy, k1, k2, p1, p2 | radial as RADIAL plus tangential p1, p2 |
//!
//! with r^2 = u^2 + v^2. The Jacobians are analytic, with respect to the camera-frame point
//! and to the intrinsics (the latter for self-calibration).

use std::fmt;

use super::Mat3;

/// The most intrinsic parameters of any supported model (OPENCV).
pub const MAX_INTRINSICS: usize = 8;

/// Intrinsic parameters in the model's order, padded with zeros to [`MAX_INTRINSICS`].
pub type Intrinsics = [f64; MAX_INTRINSICS];

/// A COLMAP camera model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CameraModel {
    /// f, cx, cy.
    SimplePinhole,
    /// fx, fy, cx, cy.
    Pinhole,
    /// f, cx, cy, k.
    SimpleRadial,
    /// f, cx, cy, k1, k2.
    Radial,
    /// fx, fy, cx, cy, k1, k2, p1, p2.
    OpenCv,
}

/// Where each part of the model is in its parameter list.
struct Layout {
    fx: usize,
    fy: usize,
    cx: usize,
    cy: usize,
    /// The first distortion parameter.
    distortion: usize,
}

impl CameraModel {
    /// Every supported model, in the order of their COLMAP ids.
    pub const ALL: [CameraModel; 5] = [
        CameraModel::SimplePinhole,
        CameraModel::Pinhole,
        CameraModel::SimpleRadial,
        CameraModel::Radial,
        CameraModel::OpenCv,
    ];

    /// COLMAP's name of the model (`SIMPLE_RADIAL`).
    pub fn name(self) -> &'static str {
        match self {
            CameraModel::SimplePinhole => "SIMPLE_PINHOLE",
            CameraModel::Pinhole => "PINHOLE",
            CameraModel::SimpleRadial => "SIMPLE_RADIAL",
            CameraModel::Radial => "RADIAL",
            CameraModel::OpenCv => "OPENCV",
        }
    }

    /// COLMAP's numeric id of the model (binary files).
    pub fn id(self) -> i32 {
        match self {
            CameraModel::SimplePinhole => 0,
            CameraModel::Pinhole => 1,
            CameraModel::SimpleRadial => 2,
            CameraModel::Radial => 3,
            CameraModel::OpenCv => 4,
        }
    }

    /// The model of a COLMAP id, if supported.
    pub fn from_id(id: i32) -> Option<CameraModel> {
        CameraModel::ALL.into_iter().find(|m| m.id() == id)
    }

    /// The model of a COLMAP name, if supported.
    pub fn from_name(name: &str) -> Option<CameraModel> {
        CameraModel::ALL.into_iter().find(|m| m.name() == name)
    }

    /// Number of intrinsic parameters.
    pub fn num_params(self) -> usize {
        self.param_names().len()
    }

    /// Names of the intrinsic parameters, in order.
    pub fn param_names(self) -> &'static [&'static str] {
        match self {
            CameraModel::SimplePinhole => &["f", "cx", "cy"],
            CameraModel::Pinhole => &["fx", "fy", "cx", "cy"],
            CameraModel::SimpleRadial => &["f", "cx", "cy", "k"],
            CameraModel::Radial => &["f", "cx", "cy", "k1", "k2"],
            CameraModel::OpenCv => &["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"],
        }
    }

    fn layout(self) -> Layout {
        match self {
            CameraModel::SimplePinhole | CameraModel::SimpleRadial | CameraModel::Radial => {
                Layout {
                    fx: 0,
                    fy: 0,
                    cx: 1,
                    cy: 2,
                    distortion: 3,
                }
            }
            CameraModel::Pinhole | CameraModel::OpenCv => Layout {
                fx: 0,
                fy: 1,
                cx: 2,
                cy: 3,
                distortion: 4,
            },
        }
    }

    /// The distortion parameters k1, k2, p1, p2 of `k` (zero where the model has none).
    fn distortion_parameters(self, k: &[f64]) -> [f64; 4] {
        let param = |i: usize| k.get(i).copied().unwrap_or(0.0);
        match self {
            CameraModel::SimplePinhole | CameraModel::Pinhole => [0.0; 4],
            CameraModel::SimpleRadial => [param(0), 0.0, 0.0, 0.0],
            CameraModel::Radial => [param(0), param(1), 0.0, 0.0],
            CameraModel::OpenCv => [param(0), param(1), param(2), param(3)],
        }
    }

    /// The distortion (du, dv) of normalized (u, v) alone (the residuals need no derivatives).
    fn distortion_value(self, k: &[f64], u: f64, v: f64) -> [f64; 2] {
        let [k1, k2, p1, p2] = self.distortion_parameters(k);
        let (u2, uv, v2) = (u * u, u * v, v * v);
        let r2 = u2 + v2;
        let radial = k1 * r2 + k2 * r2 * r2;
        [
            u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2),
            v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2),
        ]
    }

    /// The distortion (du, dv) of normalized (u, v), with d(du, dv)/d(u, v) and
    /// d(du, dv)/d(distortion parameters) (up to four).
    fn distortion(self, k: &[f64], u: f64, v: f64) -> ([f64; 2], [[f64; 2]; 2], [[f64; 4]; 2]) {
        let [k1, k2, p1, p2] = self.distortion_parameters(k);
        let (u2, uv, v2) = (u * u, u * v, v * v);
        let r2 = u2 + v2;
        let radial = k1 * r2 + k2 * r2 * r2;
        let d = self.distortion_value(k, u, v);
        // d(radial)/du = (k1 + 2 k2 r2) 2u, likewise for v.
        let dr = 2.0 * (k1 + 2.0 * k2 * r2);
        let (dr_du, dr_dv) = (dr * u, dr * v);
        let duv = [
            [
                radial + u * dr_du + 2.0 * p1 * v + 6.0 * p2 * u,
                u * dr_dv + 2.0 * p1 * u + 2.0 * p2 * v,
            ],
            [
                v * dr_du + 2.0 * p2 * v + 2.0 * p1 * u,
                radial + v * dr_dv + 2.0 * p2 * u + 6.0 * p1 * v,
            ],
        ];
        // The columns of the model's own parameters (k1; k1, k2; k1, k2, p1, p2).
        let mut dk = [[0.0; 4]; 2];
        if self != CameraModel::SimplePinhole && self != CameraModel::Pinhole {
            dk[0][0] = u * r2;
            dk[1][0] = v * r2;
        }
        if self == CameraModel::Radial || self == CameraModel::OpenCv {
            dk[0][1] = u * r2 * r2;
            dk[1][1] = v * r2 * r2;
        }
        if self == CameraModel::OpenCv {
            dk[0][2] = 2.0 * uv;
            dk[1][2] = r2 + 2.0 * v2;
            dk[0][3] = r2 + 2.0 * u2;
            dk[1][3] = 2.0 * uv;
        }
        (d, duv, dk)
    }

    /// Pixel coordinates of the camera-frame point `p` with intrinsics `params`.
    pub fn project(self, params: &Intrinsics, p: &[f64; 3]) -> [f64; 2] {
        let l = self.layout();
        let (fx, fy, cx, cy) = (params[l.fx], params[l.fy], params[l.cx], params[l.cy]);
        let inv = 1.0 / p[2];
        let (u, v) = (p[0] * inv, p[1] * inv);
        let d = self.distortion_value(&params[l.distortion..], u, v);
        [fx * (u + d[0]) + cx, fy * (v + d[1]) + cy]
    }

    /// Pixel coordinates with d/d(point) (2 x 3) and d/d(intrinsics) (2 x [`MAX_INTRINSICS`],
    /// the columns past [`CameraModel::num_params`] zero).
    pub fn project_with_jacobians(
        self,
        params: &Intrinsics,
        p: &[f64; 3],
    ) -> ([f64; 2], [[f64; 3]; 2], [[f64; MAX_INTRINSICS]; 2]) {
        let l = self.layout();
        let (fx, fy, cx, cy) = (params[l.fx], params[l.fy], params[l.cx], params[l.cy]);
        let inv = 1.0 / p[2];
        let (u, v) = (p[0] * inv, p[1] * inv);
        let (d, duv, dk) = self.distortion(&params[l.distortion..], u, v);
        let (xd, yd) = (u + d[0], v + d[1]);
        let xy = [fx * xd + cx, fy * yd + cy];
        // d(u, v)/dP
        let duv_dp = [[inv, 0.0, -u * inv], [0.0, inv, -v * inv]];
        // d(xy)/d(u, v) = diag(fx, fy) (I + d(du, dv)/d(u, v))
        let f = [fx, fy];
        let dxy_duv: [[f64; 2]; 2] = std::array::from_fn(|i| {
            std::array::from_fn(|j| f[i] * (if i == j { 1.0 } else { 0.0 } + duv[i][j]))
        });
        let jp: [[f64; 3]; 2] = std::array::from_fn(|i| {
            std::array::from_fn(|j| dxy_duv[i][0] * duv_dp[0][j] + dxy_duv[i][1] * duv_dp[1][j])
        });
        let mut jk = [[0.0; MAX_INTRINSICS]; 2];
        // fx and fy may be the same parameter: add.
        jk[0][l.fx] += xd;
        jk[1][l.fy] += yd;
        jk[0][l.cx] = 1.0;
        jk[1][l.cy] = 1.0;
        for k in 0..self.num_params() - l.distortion {
            jk[0][l.distortion + k] = fx * dk[0][k];
            jk[1][l.distortion + k] = fy * dk[1][k];
        }
        (xy, jp, jk)
    }
}

impl fmt::Display for CameraModel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The rotation matrix of a unit quaternion (w, x, y, z) (COLMAP's `qvec`; normalized here).
pub fn quaternion_matrix(q: &[f64; 4]) -> Mat3 {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let (w, x, y, z) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// The angle-axis vector of a quaternion (w, x, y, z) (normalized here; angle in [0, pi]).
pub fn quaternion_to_angle_axis(q: &[f64; 4]) -> [f64; 3] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let s = if q[0] < 0.0 { -1.0 / n } else { 1.0 / n };
    let (w, v) = (q[0] * s, [q[1] * s, q[2] * s, q[3] * s]);
    let sin_half = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    // angle = 2 atan2(|v|, w); the factor angle / |v| tends to 2 / w for small |v|.
    let factor = if sin_half > 1e-12 {
        2.0 * sin_half.atan2(w) / sin_half
    } else {
        2.0 / w
    };
    [v[0] * factor, v[1] * factor, v[2] * factor]
}

/// The unit quaternion (w, x, y, z), w >= 0, of an angle-axis vector.
pub fn angle_axis_to_quaternion(a: &[f64; 3]) -> [f64; 4] {
    let theta = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    let (w, k) = if theta > 1e-12 {
        ((0.5 * theta).cos(), (0.5 * theta).sin() / theta)
    } else {
        (1.0, 0.5 - theta * theta / 48.0)
    };
    [w, a[0] * k, a[1] * k, a[2] * k]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{angle_axis_matrix, rotate_angle_axis_with_jacobian};

    fn sample_params(model: CameraModel) -> Intrinsics {
        let mut k = [0.0; MAX_INTRINSICS];
        let values: &[f64] = match model {
            CameraModel::SimplePinhole => &[812.0, 401.0, 598.0],
            CameraModel::Pinhole => &[812.0, 790.0, 401.0, 598.0],
            CameraModel::SimpleRadial => &[812.0, 401.0, 598.0, -0.3],
            CameraModel::Radial => &[812.0, 401.0, 598.0, -0.3, 0.08],
            CameraModel::OpenCv => &[812.0, 790.0, 401.0, 598.0, -0.3, 0.08, 0.002, -0.003],
        };
        k[..values.len()].copy_from_slice(values);
        k
    }

    /// The one conformance test every camera model passes: analytic Jacobians against central
    /// differences, with respect to the camera-frame point and to the intrinsics.
    fn check_model(model: CameraModel, k: Intrinsics, p: [f64; 3]) {
        let (xy, jp, jk) = model.project_with_jacobians(&k, &p);
        assert_eq!(xy, model.project(&k, &p));
        let close = |fd: f64, an: f64| (fd - an).abs() < 1e-6 * (1.0 + fd.abs());
        for j in 0..3 {
            let h = 1e-6 * p[j].abs().max(1.0);
            let (mut a, mut b) = (p, p);
            a[j] += h;
            b[j] -= h;
            let (pa, pb) = (model.project(&k, &a), model.project(&k, &b));
            for i in 0..2 {
                let fd = (pa[i] - pb[i]) / (2.0 * h);
                assert!(
                    close(fd, jp[i][j]),
                    "{model} point {j} row {i}: {fd} vs {}",
                    jp[i][j]
                );
            }
        }
        for j in 0..MAX_INTRINSICS {
            let h = 1e-6 * k[j].abs().max(1.0);
            let (mut a, mut b) = (k, k);
            a[j] += h;
            b[j] -= h;
            let (pa, pb) = (model.project(&a, &p), model.project(&b, &p));
            for i in 0..2 {
                let fd = (pa[i] - pb[i]) / (2.0 * h);
                assert!(
                    close(fd, jk[i][j]),
                    "{model} intrinsic {j} row {i}: {fd} vs {}",
                    jk[i][j]
                );
                if j >= model.num_params() {
                    assert_eq!(jk[i][j], 0.0);
                }
            }
        }
    }

    #[test]
    fn every_camera_model_has_jacobians_matching_finite_differences() {
        let points = [
            [0.4, -0.7, 3.0],
            [-0.1, 0.25, 1.5],
            [0.0, 0.0, 2.0],
            [1e-4, 2e-4, 0.7],
        ];
        for model in CameraModel::ALL {
            for p in points {
                check_model(model, sample_params(model), p);
            }
        }
    }

    #[test]
    fn models_are_colmap_s() {
        // Values computed by hand from COLMAP's definitions.
        let p = [0.2, -0.1, 2.0];
        let (u, v) = (0.1, -0.05);
        let r2: f64 = u * u + v * v;
        let k = sample_params(CameraModel::SimplePinhole);
        assert_eq!(
            CameraModel::SimplePinhole.project(&k, &p),
            [812.0 * u + 401.0, 812.0 * v + 598.0]
        );
        let k = sample_params(CameraModel::SimpleRadial);
        let xy = CameraModel::SimpleRadial.project(&k, &p);
        let s = 1.0 - 0.3 * r2;
        assert!((xy[0] - (812.0 * u * s + 401.0)).abs() < 1e-12);
        assert!((xy[1] - (812.0 * v * s + 598.0)).abs() < 1e-12);
        let k = sample_params(CameraModel::OpenCv);
        let xy = CameraModel::OpenCv.project(&k, &p);
        let radial = -0.3 * r2 + 0.08 * r2 * r2;
        let du = u * radial + 2.0 * 0.002 * u * v + -0.003 * (r2 + 2.0 * u * u);
        let dv = v * radial + 2.0 * -0.003 * u * v + 0.002 * (r2 + 2.0 * v * v);
        assert!((xy[0] - (812.0 * (u + du) + 401.0)).abs() < 1e-12);
        assert!((xy[1] - (790.0 * (v + dv) + 598.0)).abs() < 1e-12);
        for m in CameraModel::ALL {
            assert_eq!(CameraModel::from_id(m.id()), Some(m));
            assert_eq!(CameraModel::from_name(m.name()), Some(m));
        }
        assert_eq!(CameraModel::from_id(5), None);
    }

    #[test]
    fn quaternions_and_angle_axis_agree() {
        for q in [
            [0.9, 0.1, -0.3, 0.2],
            [-0.5, 0.5, 0.5, -0.5],
            [1.0, 0.0, 0.0, 0.0],
            [1.0, 1e-14, 0.0, -2e-14],
            [0.0, 0.0, 1.0, 0.0],
        ] {
            let w = quaternion_to_angle_axis(&q);
            let (a, b) = (quaternion_matrix(&q), angle_axis_matrix(&w));
            for i in 0..3 {
                for j in 0..3 {
                    assert!((a[i][j] - b[i][j]).abs() < 1e-14, "{q:?}");
                }
            }
            let back = angle_axis_to_quaternion(&w);
            let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
            let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
            for k in 0..4 {
                assert!(
                    (back[k] - sign * q[k] / n).abs() < 1e-14,
                    "{q:?} -> {back:?}"
                );
            }
        }
    }

    #[test]
    fn rotation_jacobian_matches_finite_differences() {
        let x = [0.3, -1.2, 2.0];
        for w in [
            [0.3, -0.2, 0.4],
            [0.0, 0.0, 0.0],
            [1e-9, 0.0, -1e-9],
            [2.0, 1.0, -0.5],
        ] {
            let (_, _, d) = rotate_angle_axis_with_jacobian(&w, &x);
            for j in 0..3 {
                let h = 1e-6;
                let (mut a, mut b) = (w, w);
                a[j] += h;
                b[j] -= h;
                let (pa, pb) = (
                    rotate_angle_axis_with_jacobian(&a, &x).0,
                    rotate_angle_axis_with_jacobian(&b, &x).0,
                );
                for i in 0..3 {
                    let fd = (pa[i] - pb[i]) / (2.0 * h);
                    assert!(
                        (fd - d[i][j]).abs() < 1e-7,
                        "{w:?} {i}{j}: {fd} vs {}",
                        d[i][j]
                    );
                }
            }
        }
    }
}
