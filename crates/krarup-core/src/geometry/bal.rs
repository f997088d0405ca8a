//! The camera of "Bundle Adjustment in the Large" (BAL): angle-axis rotation R, translation t,
//! focal length f and radial distortion k1, k2. P = R X + t, p = -P.xy / P.z,
//! pixel = f (1 + k1 |p|^2 + k2 |p|^4) p.

use super::rotation::{angle_axis_matrix, AngleAxisRotation};

/// Parameters of one BAL camera: [w1, w2, w3, t1, t2, t3, f, k1, k2].
pub type BalParams = [f64; 9];

/// Pixel coordinates of `point` seen by the camera `c`.
pub fn bal_project(c: &BalParams, point: &[f64; 3]) -> [f64; 2] {
    bal_project_rotated(&AngleAxisRotation::new(&[c[0], c[1], c[2]]), c, point)
}

/// Pixel coordinates of `point` seen by the camera `c`, whose rotation is `rot`.
pub fn bal_project_rotated(rot: &AngleAxisRotation, c: &BalParams, point: &[f64; 3]) -> [f64; 2] {
    let rx = rot.rotate(point);
    let p = [rx[0] + c[3], rx[1] + c[4], rx[2] + c[5]];
    let inv = 1.0 / p[2];
    let q = [-p[0] * inv, -p[1] * inv];
    let r2 = q[0] * q[0] + q[1] * q[1];
    let d = 1.0 + c[7] * r2 + c[8] * r2 * r2;
    [c[6] * d * q[0], c[6] * d * q[1]]
}

/// Pixel coordinates with d/d(camera) (2 x 9) and d/d(point) (2 x 3).
pub fn bal_project_with_jacobians(
    c: &BalParams,
    point: &[f64; 3],
) -> ([f64; 2], [[f64; 9]; 2], [[f64; 3]; 2]) {
    bal_project_rotated_with_jacobians(&AngleAxisRotation::new(&[c[0], c[1], c[2]]), c, point)
}

/// Pixel coordinates with d/d(camera) and d/d(point), for the camera's rotation `rot`.
pub fn bal_project_rotated_with_jacobians(
    rot: &AngleAxisRotation,
    c: &BalParams,
    point: &[f64; 3],
) -> ([f64; 2], [[f64; 9]; 2], [[f64; 3]; 2]) {
    let r = &rot.r;
    let (rx, dp_dw) = rot.rotate_with_jacobian(point);
    let p = [rx[0] + c[3], rx[1] + c[4], rx[2] + c[5]];
    let inv = 1.0 / p[2];
    let q = [-p[0] * inv, -p[1] * inv];
    let r2 = q[0] * q[0] + q[1] * q[1];
    let (f, k1, k2) = (c[6], c[7], c[8]);
    let d = 1.0 + k1 * r2 + k2 * r2 * r2;
    let xy = [f * d * q[0], f * d * q[1]];
    // d(xy)/dq = f (d I + q (dd/dq)^T), dd/dq = 2 (k1 + 2 k2 r2) q.
    let dd = 2.0 * (k1 + 2.0 * k2 * r2);
    let dxy_dq = [
        [f * (d + q[0] * dd * q[0]), f * q[0] * dd * q[1]],
        [f * q[1] * dd * q[0], f * (d + q[1] * dd * q[1])],
    ];
    // dq/dP
    let dq_dp = [[-inv, 0.0, p[0] * inv * inv], [0.0, -inv, p[1] * inv * inv]];
    let dxy_dp: [[f64; 3]; 2] = std::array::from_fn(|i| {
        std::array::from_fn(|j| dxy_dq[i][0] * dq_dp[0][j] + dxy_dq[i][1] * dq_dp[1][j])
    });
    let mut jc = [[0.0; 9]; 2];
    let mut jp = [[0.0; 3]; 2];
    for i in 0..2 {
        for j in 0..3 {
            jc[i][j] = (0..3).map(|k| dxy_dp[i][k] * dp_dw[k][j]).sum();
            jc[i][3 + j] = dxy_dp[i][j];
            jp[i][j] = (0..3).map(|k| dxy_dp[i][k] * r[k][j]).sum();
        }
        jc[i][6] = d * q[i];
        jc[i][7] = f * r2 * q[i];
        jc[i][8] = f * r2 * r2 * q[i];
    }
    (xy, jc, jp)
}

/// The projection centre -R^T t.
pub fn bal_centre(c: &BalParams) -> [f64; 3] {
    let r = angle_axis_matrix(&[c[0], c[1], c[2]]);
    std::array::from_fn(|j| -(r[0][j] * c[3] + r[1][j] * c[4] + r[2][j] * c[5]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check_jacobians(c: BalParams, x: [f64; 3]) {
        let (xy, jc, jp) = bal_project_with_jacobians(&c, &x);
        assert_eq!(xy, bal_project(&c, &x));
        for j in 0..9 {
            let h = 1e-6 * c[j].abs().max(1e-3);
            let (mut a, mut b) = (c, c);
            a[j] += h;
            b[j] -= h;
            let (pa, pb) = (bal_project(&a, &x), bal_project(&b, &x));
            for i in 0..2 {
                let fd = (pa[i] - pb[i]) / (2.0 * h);
                assert!(
                    (fd - jc[i][j]).abs() < 1e-5 * (1.0 + fd.abs()),
                    "camera {j} row {i}: {fd} vs {}",
                    jc[i][j]
                );
            }
        }
        for j in 0..3 {
            let h = 1e-6;
            let (mut a, mut b) = (x, x);
            a[j] += h;
            b[j] -= h;
            let (pa, pb) = (bal_project(&c, &a), bal_project(&c, &b));
            for i in 0..2 {
                let fd = (pa[i] - pb[i]) / (2.0 * h);
                assert!(
                    (fd - jp[i][j]).abs() < 1e-5 * (1.0 + fd.abs()),
                    "point {j} row {i}: {fd} vs {}",
                    jp[i][j]
                );
            }
        }
    }

    #[test]
    fn jacobians_match_finite_differences() {
        check_jacobians(
            [0.3, -0.2, 0.1, 0.5, -0.3, -4.0, 500.0, -0.1, 0.02],
            [0.4, 0.7, -1.0],
        );
        check_jacobians(
            [0.0, 0.0, 0.0, 0.1, 0.2, -3.0, 800.0, 0.05, -0.01],
            [0.2, -0.1, 0.5],
        );
        check_jacobians(
            [1e-9, -2e-9, 0.0, 0.0, 0.0, -2.0, 300.0, 0.0, 0.0],
            [0.1, 0.3, 0.2],
        );
    }

    #[test]
    fn rotation_is_rodrigues() {
        // A quarter turn about z maps x to y.
        let r = angle_axis_matrix(&[0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        assert!((r[1][0] - 1.0).abs() < 1e-15 && r[0][0].abs() < 1e-15);
        let c = bal_centre(&[
            0.0,
            0.0,
            std::f64::consts::FRAC_PI_2,
            1.0,
            2.0,
            3.0,
            1.0,
            0.0,
            0.0,
        ]);
        // C = -R^T t = -(2, -1, 3)
        assert!(
            (c[0] + 2.0).abs() < 1e-12 && (c[1] - 1.0).abs() < 1e-12 && (c[2] + 3.0).abs() < 1e-12
        );
    }
}
