//! Small fixed-size matrix helpers for the hot loops.

/// Inverse of a symmetric positive definite 3x3 matrix (row-major), or `None` when it is not
/// positive definite.
pub fn inverse_spd3(m: &[f64; 9]) -> Option<[f64; 9]> {
    // Cholesky m = L L^T.
    let l00 = m[0];
    if !(l00 > 0.0) {
        return None;
    }
    let l00 = l00.sqrt();
    let l10 = m[3] / l00;
    let l20 = m[6] / l00;
    let d1 = m[4] - l10 * l10;
    if !(d1 > 1e-14 * m[4].abs()) {
        return None;
    }
    let l11 = d1.sqrt();
    let l21 = (m[7] - l20 * l10) / l11;
    let d2 = m[8] - l20 * l20 - l21 * l21;
    if !(d2 > 1e-14 * m[8].abs()) {
        return None;
    }
    let l22 = d2.sqrt();
    // Inverse of L (lower triangular).
    let i00 = 1.0 / l00;
    let i11 = 1.0 / l11;
    let i22 = 1.0 / l22;
    let i10 = -l10 * i00 * i11;
    let i21 = -l21 * i11 * i22;
    let i20 = -(l20 * i00 + l21 * i10) * i22;
    // m^-1 = L^-T L^-1.
    let a00 = i00 * i00 + i10 * i10 + i20 * i20;
    let a01 = i11 * i10 + i21 * i20;
    let a02 = i22 * i20;
    let a11 = i11 * i11 + i21 * i21;
    let a12 = i22 * i21;
    let a22 = i22 * i22;
    Some([a00, a01, a02, a01, a11, a12, a02, a12, a22])
}

/// m v for a 3 x 3 m (row-major).
pub fn times3(m: &[f64; 9], v: &[f64; 3]) -> [f64; 3] {
    std::array::from_fn(|r| m[r * 3] * v[0] + m[r * 3 + 1] * v[1] + m[r * 3 + 2] * v[2])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_times_matrix_is_identity() {
        let m = [4.0, 1.0, 0.5, 1.0, 3.0, -0.2, 0.5, -0.2, 2.0];
        let inv = inverse_spd3(&m).unwrap();
        for i in 0..3 {
            for j in 0..3 {
                let s: f64 = (0..3).map(|k| m[i * 3 + k] * inv[k * 3 + j]).sum();
                assert!((s - if i == j { 1.0 } else { 0.0 }).abs() < 1e-14);
            }
        }
    }

    #[test]
    fn singular_is_refused() {
        let m = [1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        assert!(inverse_spd3(&m).is_none());
    }
}
