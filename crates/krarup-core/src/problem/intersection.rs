//! Forward intersection: approximate object coordinates from the approximate orientations.

use super::Block;
use crate::geometry::opk_matrix;

/// The point nearest (in least squares) to the rays of its image observations, or `None`
/// when fewer than two rays or (nearly) parallel rays leave it undetermined.
pub fn forward_intersection(block: &Block, observations: &[usize]) -> Option<[f64; 3]> {
    if observations.len() < 2 {
        return None;
    }
    // Sum over rays of (I - d d^T) X = sum (I - d d^T) C.
    let mut a = [[0.0; 3]; 3];
    let mut b = [0.0; 3];
    for &k in observations {
        let o = &block.observations[k];
        let image = &block.images[o.image.0 as usize];
        let cam = &block.cameras[image.camera.0 as usize].model;
        let e = &image.orientation;
        let r = opk_matrix(e[3], e[4], e[5]);
        let q = [o.xy[0] - cam.x0, o.xy[1] - cam.y0, -cam.principal_distance];
        let mut d = [0.0; 3];
        for (i, di) in d.iter_mut().enumerate() {
            *di = r[i][0] * q[0] + r[i][1] * q[1] + r[i][2] * q[2];
        }
        let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        for di in &mut d {
            *di /= norm;
        }
        for i in 0..3 {
            for j in 0..3 {
                let m = if i == j { 1.0 } else { 0.0 } - d[i] * d[j];
                a[i][j] += m;
                b[i] += m * e[j];
            }
        }
    }
    solve3(&a, &b)
}

/// Solve a symmetric 3x3 system by Cramer's rule; `None` if it is (nearly) singular.
pub(crate) fn solve3(a: &[[f64; 3]; 3], b: &[f64; 3]) -> Option<[f64; 3]> {
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(a);
    let scale = a.iter().flatten().map(|x| x.abs()).fold(0.0, f64::max);
    if !(d.abs() > 1e-12 * scale.powi(3)) {
        return None;
    }
    let mut x = [0.0; 3];
    for (k, xk) in x.iter_mut().enumerate() {
        let mut m = *a;
        for i in 0..3 {
            m[i][k] = b[i];
        }
        *xk = det(&m) / d;
    }
    Some(x)
}
