//! Omega-phi-kappa rotations (docs/format.md: R = R_omega * R_phi * R_kappa, image to object).

/// A 3x3 matrix, row-major.
pub type Mat3 = [[f64; 3]; 3];

fn mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    c
}

fn factors(omega: f64, phi: f64, kappa: f64) -> [(Mat3, Mat3); 3] {
    let (sw, cw) = omega.sin_cos();
    let (sf, cf) = phi.sin_cos();
    let (sk, ck) = kappa.sin_cos();
    let rw = [[1.0, 0.0, 0.0], [0.0, cw, -sw], [0.0, sw, cw]];
    let dw = [[0.0, 0.0, 0.0], [0.0, -sw, -cw], [0.0, cw, -sw]];
    let rf = [[cf, 0.0, sf], [0.0, 1.0, 0.0], [-sf, 0.0, cf]];
    let df = [[-sf, 0.0, cf], [0.0, 0.0, 0.0], [-cf, 0.0, -sf]];
    let rk = [[ck, -sk, 0.0], [sk, ck, 0.0], [0.0, 0.0, 1.0]];
    let dk = [[-sk, -ck, 0.0], [ck, -sk, 0.0], [0.0, 0.0, 0.0]];
    [(rw, dw), (rf, df), (rk, dk)]
}

/// The rotation matrix from image to object frame for angles in radians.
pub fn opk_matrix(omega: f64, phi: f64, kappa: f64) -> Mat3 {
    let [(rw, _), (rf, _), (rk, _)] = factors(omega, phi, kappa);
    mul(&mul(&rw, &rf), &rk)
}

/// The rotation matrix and its derivatives with respect to omega, phi and kappa.
pub fn opk_matrix_derivatives(omega: f64, phi: f64, kappa: f64) -> (Mat3, [Mat3; 3]) {
    let [(rw, dw), (rf, df), (rk, dk)] = factors(omega, phi, kappa);
    let r = mul(&mul(&rw, &rf), &rk);
    let d_omega = mul(&mul(&dw, &rf), &rk);
    let d_phi = mul(&mul(&rw, &df), &rk);
    let d_kappa = mul(&mul(&rw, &rf), &dk);
    (r, [d_omega, d_phi, d_kappa])
}

/// An omega-phi-kappa rotation prepared once for all the points an image sees: R and its
/// derivatives with respect to omega, phi and kappa.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OpkRotation {
    /// The rotation matrix R (image to object).
    pub r: Mat3,
    /// dR/d(omega), dR/d(phi), dR/d(kappa).
    pub d: [Mat3; 3],
}

impl OpkRotation {
    /// Prepare the rotation of angles `omega`, `phi`, `kappa` (radians).
    pub fn new(omega: f64, phi: f64, kappa: f64) -> Self {
        let (r, d) = opk_matrix_derivatives(omega, phi, kappa);
        OpkRotation { r, d }
    }
}

// Angle-axis rotations (BAL, COLMAP poses).

fn skew(v: &[f64; 3]) -> Mat3 {
    [[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]]
}

fn mat_mul3(a: &Mat3, b: &Mat3) -> Mat3 {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
}

/// The rotation matrix of an angle-axis vector (Rodrigues' formula).
pub fn angle_axis_matrix(w: &[f64; 3]) -> [[f64; 3]; 3] {
    let theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
    let k = skew(w);
    let k2 = mat_mul3(&k, &k);
    let (a, b) = if theta2 > 1e-16 {
        let theta = theta2.sqrt();
        (theta.sin() / theta, (1.0 - theta.cos()) / theta2)
    } else {
        (1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0)
    };
    std::array::from_fn(|i| {
        std::array::from_fn(|j| if i == j { 1.0 } else { 0.0 } + a * k[i][j] + b * k2[i][j])
    })
}

/// R(w) x for an angle-axis `w`, with R and d(R(w) x)/dw (Gallego and Yezzi, 2015:
/// -R [x]x (w w^T + (R^T - I) [w]x) / |w|^2).
pub fn rotate_angle_axis_with_jacobian(w: &[f64; 3], x: &[f64; 3]) -> ([f64; 3], Mat3, Mat3) {
    let r = angle_axis_matrix(w);
    let rx: [f64; 3] = std::array::from_fn(|i| r[i][0] * x[0] + r[i][1] * x[1] + r[i][2] * x[2]);
    let theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
    let sx = skew(x);
    if theta2 < 1e-16 {
        let d = std::array::from_fn(|i| std::array::from_fn(|j| -sx[i][j]));
        return (rx, r, d);
    }
    let sw = skew(w);
    let rt_minus_i: Mat3 =
        std::array::from_fn(|i| std::array::from_fn(|j| r[j][i] - if i == j { 1.0 } else { 0.0 }));
    let m = mat_mul3(&rt_minus_i, &sw);
    let inner: Mat3 =
        std::array::from_fn(|i| std::array::from_fn(|j| (w[i] * w[j] + m[i][j]) / theta2));
    let out = mat_mul3(&mat_mul3(&r, &sx), &inner);
    let d = std::array::from_fn(|i| std::array::from_fn(|j| -out[i][j]));
    (rx, r, d)
}

/// An angle-axis rotation prepared once for all the points an image sees: R and the
/// derivatives dR/dw_k, so that each point costs matrix products only (no trigonometry).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AngleAxisRotation {
    /// The rotation matrix R(w).
    pub r: Mat3,
    /// dR/dw_k for k = 0, 1, 2.
    pub d: [Mat3; 3],
}

impl AngleAxisRotation {
    /// Prepare the rotation of angle-axis `w`. With x fixed, d(R x)/dw = -R [x]x M (see
    /// [`rotate_angle_axis_with_jacobian`]); its column k is R [m_k]x x, so dR/dw_k = R [m_k]x
    /// with m_k the k-th column of M (the identity for a vanishing angle).
    pub fn new(w: &[f64; 3]) -> Self {
        let r = angle_axis_matrix(w);
        let theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
        let m: Mat3 = if theta2 < 1e-16 {
            std::array::from_fn(|i| std::array::from_fn(|j| if i == j { 1.0 } else { 0.0 }))
        } else {
            let rt_minus_i: Mat3 = std::array::from_fn(|i| {
                std::array::from_fn(|j| r[j][i] - if i == j { 1.0 } else { 0.0 })
            });
            let m = mat_mul3(&rt_minus_i, &skew(w));
            std::array::from_fn(|i| std::array::from_fn(|j| (w[i] * w[j] + m[i][j]) / theta2))
        };
        let d = std::array::from_fn(|k| mat_mul3(&r, &skew(&[m[0][k], m[1][k], m[2][k]])));
        AngleAxisRotation { r, d }
    }

    /// R x.
    pub fn rotate(&self, x: &[f64; 3]) -> [f64; 3] {
        let r = &self.r;
        std::array::from_fn(|i| r[i][0] * x[0] + r[i][1] * x[1] + r[i][2] * x[2])
    }

    /// R x and d(R x)/dw (3 x 3, column k the derivative with respect to w_k).
    pub fn rotate_with_jacobian(&self, x: &[f64; 3]) -> ([f64; 3], Mat3) {
        let mut jw = [[0.0; 3]; 3];
        for (k, dk) in self.d.iter().enumerate() {
            for i in 0..3 {
                jw[i][k] = dk[i][0] * x[0] + dk[i][1] * x[1] + dk[i][2] * x[2];
            }
        }
        (self.rotate(x), jw)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_is_orthonormal() {
        let r = opk_matrix(0.3, -0.2, 1.1);
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
                let expected = if i == j { 1.0 } else { 0.0 };
                assert!((dot - expected).abs() < 1e-14);
            }
        }
    }

    #[test]
    fn prepared_rotation_matches_the_per_point_jacobian() {
        let x = [0.4, -1.3, 2.2];
        for w in [
            [0.3, -0.2, 1.1],
            [1e-10, 2e-10, -1e-10],
            [0.0, 0.0, 0.0],
            [2.9, 0.5, -0.7],
        ] {
            let prepared = AngleAxisRotation::new(&w);
            let (rx, jw) = prepared.rotate_with_jacobian(&x);
            let (want_rx, _, want_jw) = rotate_angle_axis_with_jacobian(&w, &x);
            for i in 0..3 {
                assert!((rx[i] - want_rx[i]).abs() < 1e-14, "{w:?}");
                for k in 0..3 {
                    assert!((jw[i][k] - want_jw[i][k]).abs() < 1e-9, "{w:?} {i}{k}");
                }
            }
            // And against central differences of R(w) x.
            for k in 0..3 {
                let h = 1e-6;
                let (mut a, mut b) = (w, w);
                a[k] += h;
                b[k] -= h;
                let (ra, rb) = (angle_axis_matrix(&a), angle_axis_matrix(&b));
                for i in 0..3 {
                    let fd: f64 =
                        (0..3).map(|j| (ra[i][j] - rb[i][j]) * x[j]).sum::<f64>() / (2.0 * h);
                    assert!((fd - jw[i][k]).abs() < 1e-7, "{w:?} fd {i}{k}");
                }
            }
        }
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let angles = [0.3, -0.2, 1.1];
        let (_, d) = opk_matrix_derivatives(angles[0], angles[1], angles[2]);
        let h = 1e-6;
        for (a, da) in d.iter().enumerate() {
            let mut plus = angles;
            let mut minus = angles;
            plus[a] += h;
            minus[a] -= h;
            let rp = opk_matrix(plus[0], plus[1], plus[2]);
            let rm = opk_matrix(minus[0], minus[1], minus[2]);
            for i in 0..3 {
                for j in 0..3 {
                    let fd = (rp[i][j] - rm[i][j]) / (2.0 * h);
                    assert!((fd - da[i][j]).abs() < 1e-8, "angle {a} element {i}{j}");
                }
            }
        }
    }
}
