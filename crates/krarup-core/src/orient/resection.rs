//! Resection: one image's exterior orientation from the image measurements of control points.

use super::{orientation_error, symmetric_eigen, Orientation};
use crate::geometry::FrameCamera;
use crate::io::Project;
use crate::network::{adjust_model, NetworkGroup, NetworkModel, Residuals};
use crate::robust::{GroupKind, Options, TraceEntry};
use std::ops::ControlFlow;

/// Unknowns X0, Y0, Z0, omega, phi, kappa.
pub const EO_NAMES: [&str; 6] = ["X0", "Y0", "Z0", "omega", "phi", "kappa"];

/// Image residuals of known object points under one exterior orientation.
#[derive(Debug, Clone)]
pub struct ResectionResiduals {
    /// The camera.
    pub camera: FrameCamera,
    /// (object point, observed x, y).
    pub points: Vec<([f64; 3], [f64; 2])>,
    /// Viewing distance (for the convergence test of the angles).
    pub distance: f64,
}

impl Residuals for ResectionResiduals {
    fn unknowns(&self) -> usize {
        6
    }
    fn components(&self) -> usize {
        2 * self.points.len()
    }
    fn evaluate(
        &self,
        x: &[f64],
        v: &mut [f64],
        mut jacobian: Option<&mut Vec<(usize, usize, f64)>>,
    ) -> Result<(), String> {
        let eo: [f64; 6] = std::array::from_fn(|k| x[k]);
        for (i, (pt, obs)) in self.points.iter().enumerate() {
            let p = self.camera.project_with_jacobians(&eo, pt);
            if !(p.depth > 0.0) {
                return Err(format!("control point {i} lies behind the camera"));
            }
            for k in 0..2 {
                v[2 * i + k] = obs[k] - p.xy[k];
                if let Some(j) = jacobian.as_deref_mut() {
                    for c in 0..6 {
                        j.push((2 * i + k, c, -p.d_orientation[k][c]));
                    }
                }
            }
        }
        Ok(())
    }
    fn correction_scale(&self, unknown: usize) -> f64 {
        if unknown >= 3 {
            self.distance
        } else {
            1.0
        }
    }
}

/// Closed-form start for a near-vertical image: the 2D similarity from image to ground
/// coordinates gives X0, Y0, kappa and the scale, the scale times c the height above the
/// points' mean height; omega = phi = 0.
pub fn similarity_start(
    camera: &FrameCamera,
    points: &[([f64; 3], [f64; 2])],
) -> Result<[f64; 6], String> {
    if points.len() < 4 {
        return Err(format!(
            "a resection needs at least 4 control points with X, Y and Z measured in the image \
             (6 unknowns, 2 coordinates each); there are {}",
            points.len()
        ));
    }
    let n = points.len() as f64;
    let xy: Vec<[f64; 2]> = points
        .iter()
        .map(|(_, o)| [o[0] - camera.x0, o[1] - camera.y0])
        .collect();
    let mean = |f: &dyn Fn(usize) -> f64| (0..points.len()).map(f).sum::<f64>() / n;
    let (mx, my) = (mean(&|i| xy[i][0]), mean(&|i| xy[i][1]));
    let (mgx, mgy, mgz) = (
        mean(&|i| points[i].0[0]),
        mean(&|i| points[i].0[1]),
        mean(&|i| points[i].0[2]),
    );
    let mut cov = [[0.0; 2]; 2];
    let (mut sa, mut sb, mut ss) = (0.0, 0.0, 0.0);
    for (i, (g, _)) in points.iter().enumerate() {
        let (x, y) = (xy[i][0] - mx, xy[i][1] - my);
        let (gx, gy) = (g[0] - mgx, g[1] - mgy);
        sa += x * gx + y * gy;
        sb += x * gy - y * gx;
        ss += x * x + y * y;
        cov[0][0] += x * x;
        cov[0][1] += x * y;
        cov[1][0] += x * y;
        cov[1][1] += y * y;
    }
    let (ev, _) = symmetric_eigen(cov);
    if !(ev[0] > 1e-8 * ev[1]) {
        return Err(
            "the control points are collinear in the image: they do not fix the orientation".into(),
        );
    }
    let (a, b) = (sa / ss, sb / ss);
    let m = a.hypot(b);
    let kappa = b.atan2(a);
    Ok([
        mgx - (a * mx - b * my),
        mgy - (b * mx + a * my),
        mgz + m * camera.principal_distance,
        0.0,
        0.0,
        kappa,
    ])
}

/// Solve the square system `a x = b` (row-major) by Gaussian elimination with partial
/// pivoting; `None` when it is singular.
fn solve_dense(mut a: Vec<f64>, mut b: Vec<f64>) -> Option<Vec<f64>> {
    let n = b.len();
    let norm = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    for k in 0..n {
        let p = (k..n).max_by(|&i, &j| a[i * n + k].abs().total_cmp(&a[j * n + k].abs()))?;
        if !(a[p * n + k].abs() > 1e-12 * norm) {
            return None;
        }
        for j in 0..n {
            a.swap(k * n + j, p * n + j);
        }
        b.swap(k, p);
        for i in k + 1..n {
            let f = a[i * n + k] / a[k * n + k];
            for j in k..n {
                a[i * n + j] -= f * a[k * n + j];
            }
            b[i] -= f * b[k];
        }
    }
    let mut x = vec![0.0; n];
    for k in (0..n).rev() {
        let s: f64 = (k + 1..n).map(|j| a[k * n + j] * x[j]).sum();
        x[k] = (b[k] - s) / a[k * n + k];
    }
    Some(x)
}

/// Closed-form start by the direct linear transformation (at least 6 points, not coplanar):
/// the 11 DLT parameters of the reduced image coordinates (x - x0, y - y0) / -c are
/// lambda [R^T | -R^T X0]; R is the nearest rotation to M / cbrt(det M).
pub fn dlt_start(camera: &FrameCamera, points: &[([f64; 3], [f64; 2])]) -> Option<[f64; 6]> {
    if points.len() < 6 {
        return None;
    }
    let n = points.len() as f64;
    let centre: [f64; 3] = std::array::from_fn(|k| points.iter().map(|p| p.0[k]).sum::<f64>() / n);
    let spread = (points
        .iter()
        .map(|p| (0..3).map(|k| (p.0[k] - centre[k]).powi(2)).sum::<f64>())
        .sum::<f64>()
        / n)
        .sqrt();
    if !(spread > 0.0) {
        return None;
    }
    let c = -camera.principal_distance;
    let mut ata = vec![0.0; 121];
    let mut atb = vec![0.0; 11];
    for (g, o) in points {
        let x: [f64; 3] = std::array::from_fn(|k| (g[k] - centre[k]) / spread);
        let xn = [(o[0] - camera.x0) / c, (o[1] - camera.y0) / c];
        for (r, &obs) in xn.iter().enumerate() {
            let mut row = [0.0; 11];
            row[4 * r..4 * r + 3].copy_from_slice(&x);
            row[4 * r + 3] = 1.0;
            for k in 0..3 {
                row[8 + k] = -obs * x[k];
            }
            for i in 0..11 {
                atb[i] += row[i] * obs;
                for j in 0..11 {
                    ata[i * 11 + j] += row[i] * row[j];
                }
            }
        }
    }
    let l = solve_dense(ata, atb)?;
    let m = [[l[0], l[1], l[2]], [l[4], l[5], l[6]], [l[8], l[9], l[10]]];
    let p4 = [l[3], l[7], 1.0];
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    if !(det.abs() > 0.0) {
        return None;
    }
    let lambda = det.cbrt();
    // Centre: M X0 + p4 = 0.
    let a: Vec<f64> = m.iter().flatten().copied().collect();
    let x0 = solve_dense(a, p4.iter().map(|v| -v).collect())?;
    // Nearest rotation to Rt = M / lambda: Rt (Rt^T Rt)^(-1/2).
    let rt: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| m[i][j] / lambda));
    let mtm: [[f64; 3]; 3] =
        std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| rt[k][i] * rt[k][j]).sum()));
    let (ev, v) = symmetric_eigen(mtm);
    if !(ev[0] > 0.0) {
        return None;
    }
    let inv_sqrt: [[f64; 3]; 3] = std::array::from_fn(|i| {
        std::array::from_fn(|j| (0..3).map(|k| v[i][k] * v[j][k] / ev[k].sqrt()).sum())
    });
    let q: [[f64; 3]; 3] = std::array::from_fn(|i| {
        std::array::from_fn(|j| (0..3).map(|k| rt[i][k] * inv_sqrt[k][j]).sum())
    });
    let r: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| q[j][i]));
    let [omega, phi, kappa] = super::opk_from_matrix(&r);
    let eo = [
        centre[0] + spread * x0[0],
        centre[1] + spread * x0[1],
        centre[2] + spread * x0[2],
        omega,
        phi,
        kappa,
    ];
    eo.iter().all(|v| v.is_finite()).then_some(eo)
}

/// The closed-form start with the smaller image residuals: the DLT (at least 6 points, not
/// coplanar) or the 2D similarity (near-vertical images); its name.
pub fn closed_form_start(
    camera: &FrameCamera,
    points: &[([f64; 3], [f64; 2])],
) -> Result<([f64; 6], &'static str), String> {
    let similarity = similarity_start(camera, points)?;
    let rms = |eo: &[f64; 6]| {
        let mut ss = 0.0;
        for (g, o) in points {
            let p = camera.project_with_jacobians(eo, g);
            if !(p.depth > 0.0) {
                return f64::INFINITY;
            }
            ss += (o[0] - p.xy[0]).powi(2) + (o[1] - p.xy[1]).powi(2);
        }
        ss.sqrt()
    };
    match dlt_start(camera, points) {
        Some(dlt) if rms(&dlt) < rms(&similarity) => Ok((dlt, "dlt")),
        _ => Ok((similarity, "similarity")),
    }
}

/// Resection of `image` of `project` from its control points (X, Y and Z given, not check
/// points); angles in the project's unit.
pub fn orient_resection(
    project: &Project,
    image: &str,
    options: &Options,
    observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
) -> Result<Orientation, crate::Error> {
    options
        .validate()
        .map_err(|e| crate::Error::Block(crate::problem::BlockError::Options(e)))?;
    let block = &project.block;
    let Some(k) = block.images.iter().position(|im| im.name == image) else {
        return Err(orientation_error(format!(
            "image '{image}' is not in the project's images"
        )));
    };
    let camera = block.cameras[block.images[k].camera.0 as usize].model;
    let mut points = Vec::new();
    let mut groups = Vec::new();
    for o in block
        .observations
        .iter()
        .filter(|o| o.image.0 as usize == k)
    {
        let Some(c) = block
            .control
            .iter()
            .find(|c| c.point == o.point && !c.check && c.xyz.iter().all(|v| v.is_finite()))
        else {
            continue;
        };
        points.push((c.xyz, o.xy));
        groups.push(NetworkGroup {
            kind: GroupKind::Image,
            components: 2,
            sigma: o.sigma,
            label: block.points[o.point.0 as usize].name.clone(),
        });
    }
    let (x0, start) = closed_form_start(&camera, &points).map_err(orientation_error)?;
    let distance = (x0[2] - points.iter().map(|p| p.0[2]).sum::<f64>() / points.len() as f64).abs();
    let residuals = ResectionResiduals {
        camera,
        points,
        distance,
    };
    let fixed = [false; 6];
    let names = EO_NAMES.iter().map(|s| s.to_string()).collect();
    let net = NetworkModel::new(
        residuals,
        x0.to_vec(),
        &fixed,
        names,
        &groups,
        Some(block.sigma_ref),
        distance,
        options,
    )?;
    let out = adjust_model(net, &groups, &fixed, options, observer);
    let to_rad = project.angle_unit.to_radians();
    let parameters = super::parameters(&EO_NAMES, &out, &fixed, 3..6, to_rad);
    let mut extra = serde_json::Map::new();
    extra.insert("image".into(), serde_json::json!(image));
    extra.insert("project".into(), serde_json::json!(project.name));
    extra.insert("start_method".into(), serde_json::json!(start));
    extra.insert(
        "start".into(),
        serde_json::json!(x0
            .iter()
            .enumerate()
            .map(|(i, v)| if i >= 3 { v / to_rad } else { *v })
            .collect::<Vec<_>>()),
    );
    Ok(Orientation {
        kind: "resection",
        group_kinds: groups.iter().map(|g| g.kind.name()).collect(),
        network: out,
        parameters,
        points: Vec::new(),
        angle_unit: project.angle_unit,
        inputs: project.inputs.clone(),
        extra,
    })
}
