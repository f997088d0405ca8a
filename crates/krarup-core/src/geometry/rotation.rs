//! Omega-phi-kappa rotations (FORMAT.md: R = R_omega * R_phi * R_kappa, image to object).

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
