//! Absolute orientation: the 7-parameter similarity X = T + s R(omega, phi, kappa) x from model
//! to ground, with the control points' XY and Z groups as observations.

use std::collections::HashMap;
use std::ops::ControlFlow;
use std::path::Path;

use super::{orientation_error, symmetric_eigen, ControlRow, Orientation};
use crate::geometry::{opk_matrix, opk_matrix_derivatives, Mat3};
use crate::io::AngleUnit;
use crate::network::{adjust_model, NetworkGroup, NetworkModel, Residuals};
use crate::robust::{GroupKind, Options, TraceEntry};

/// Unknowns: scale, omega, phi, kappa (radians), tX, tY, tZ.
pub const SIMILARITY_NAMES: [&str; 7] = ["scale", "omega", "phi", "kappa", "tX", "tY", "tZ"];

/// Residuals of control coordinates under the similarity: one entry per group, the model
/// point and which coordinates it observes.
#[derive(Debug, Clone)]
pub struct SimilarityResiduals {
    /// (model coordinates, ground coordinates, true: X and Y; false: Z).
    pub groups: Vec<([f64; 3], [f64; 3], bool)>,
    /// The size of the control (for the convergence test of scale and angles).
    pub extent: f64,
}

/// The similarity residuals for model and control points matched by name.
pub fn similarity_residuals(
    model: &[(String, [f64; 3])],
    control: &[ControlRow],
) -> (SimilarityResiduals, Vec<NetworkGroup>) {
    let by_name: HashMap<&str, [f64; 3]> = model.iter().map(|(n, x)| (n.as_str(), *x)).collect();
    let mut groups = Vec::new();
    let mut infos = Vec::new();
    for c in control.iter().filter(|c| !c.check) {
        let Some(&m) = by_name.get(c.point.as_str()) else {
            continue;
        };
        if let Some(s) = c.sigma_xy {
            groups.push((m, c.xyz, true));
            infos.push(NetworkGroup {
                kind: GroupKind::ControlXy,
                components: 2,
                sigma: s,
                label: c.point.clone(),
            });
        }
        if let Some(s) = c.sigma_z {
            groups.push((m, c.xyz, false));
            infos.push(NetworkGroup {
                kind: GroupKind::ControlZ,
                components: 1,
                sigma: s,
                label: c.point.clone(),
            });
        }
    }
    (
        SimilarityResiduals {
            groups,
            extent: 1.0,
        },
        infos,
    )
}

/// X = T + s R x and its derivatives with respect to the seven unknowns (columns).
fn transform(x: &[f64], m: &[f64; 3]) -> ([f64; 3], [[f64; 7]; 3]) {
    let (r, dr) = opk_matrix_derivatives(x[1], x[2], x[3]);
    let rm = mat_vec(&r, m);
    let mut d = [[0.0; 7]; 3];
    let mut out = [0.0; 3];
    for i in 0..3 {
        out[i] = x[4 + i] + x[0] * rm[i];
        d[i][0] = rm[i];
        for a in 0..3 {
            d[i][1 + a] = x[0] * mat_vec(&dr[a], m)[i];
        }
        d[i][4 + i] = 1.0;
    }
    (out, d)
}

fn mat_vec(r: &Mat3, v: &[f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2])
}

impl Residuals for SimilarityResiduals {
    fn unknowns(&self) -> usize {
        7
    }
    fn components(&self) -> usize {
        self.groups.iter().map(|g| if g.2 { 2 } else { 1 }).sum()
    }
    fn evaluate(
        &self,
        x: &[f64],
        v: &mut [f64],
        mut jacobian: Option<&mut Vec<(usize, usize, f64)>>,
    ) -> Result<(), String> {
        let mut row = 0;
        for (m, g, xy) in &self.groups {
            let (t, d) = transform(x, m);
            let comps: &[usize] = if *xy { &[0, 1] } else { &[2] };
            for &k in comps {
                v[row] = g[k] - t[k];
                if let Some(j) = jacobian.as_deref_mut() {
                    for (c, &dv) in d[k].iter().enumerate() {
                        j.push((row, c, -dv));
                    }
                }
                row += 1;
            }
        }
        Ok(())
    }
    fn correction_scale(&self, unknown: usize) -> f64 {
        if unknown < 4 {
            self.extent
        } else {
            1.0
        }
    }
}

/// Closed-form similarity (Horn's quaternion method): scale, omega, phi, kappa, T from pairs
/// of model and ground points. Refuses fewer than 3 points and collinear points.
pub fn closed_form_similarity(pairs: &[([f64; 3], [f64; 3])]) -> Result<[f64; 7], String> {
    if pairs.len() < 3 {
        return Err(format!(
            "the closed-form start needs at least 3 control points with X, Y and Z that are in \
             the model; there are {}",
            pairs.len()
        ));
    }
    let n = pairs.len() as f64;
    let mut cm = [0.0; 3];
    let mut cg = [0.0; 3];
    for (m, g) in pairs {
        for k in 0..3 {
            cm[k] += m[k] / n;
            cg[k] += g[k] / n;
        }
    }
    let mut s = [[0.0; 3]; 3];
    let mut cov = [[0.0; 3]; 3];
    let (mut ssm, mut ssg) = (0.0, 0.0);
    for (m, g) in pairs {
        let dm: [f64; 3] = std::array::from_fn(|k| m[k] - cm[k]);
        let dg: [f64; 3] = std::array::from_fn(|k| g[k] - cg[k]);
        for a in 0..3 {
            ssm += dm[a] * dm[a];
            ssg += dg[a] * dg[a];
            for b in 0..3 {
                s[a][b] += dm[a] * dg[b];
                cov[a][b] += dm[a] * dm[b];
            }
        }
    }
    let (ev, _) = symmetric_eigen(cov);
    if !(ev[1] > 1e-10 * ev[2]) {
        return Err(
            "the control points are collinear (or coincide) in the model: they do not fix the \
             rotation about their line"
                .into(),
        );
    }
    if let Some(message) = mirrored(&s, ssm, ssg, n) {
        return Err(message);
    }
    let [[sxx, sxy, sxz], [syx, syy, syz], [szx, szy, szz]] = s;
    let horn = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    let (_, vecs) = symmetric_eigen(horn);
    let q: [f64; 4] = std::array::from_fn(|i| vecs[i][3]);
    let [q0, qx, qy, qz] = q;
    let r = [
        [
            q0 * q0 + qx * qx - qy * qy - qz * qz,
            2.0 * (qx * qy - q0 * qz),
            2.0 * (qx * qz + q0 * qy),
        ],
        [
            2.0 * (qy * qx + q0 * qz),
            q0 * q0 - qx * qx + qy * qy - qz * qz,
            2.0 * (qy * qz - q0 * qx),
        ],
        [
            2.0 * (qz * qx - q0 * qy),
            2.0 * (qz * qy + q0 * qx),
            q0 * q0 - qx * qx - qy * qy + qz * qz,
        ],
    ];
    let scale = (ssg / ssm).sqrt();
    let [omega, phi, kappa] = super::opk_from_matrix(&r);
    let rm = mat_vec(&opk_matrix(omega, phi, kappa), &cm);
    Ok([
        scale,
        omega,
        phi,
        kappa,
        cg[0] - scale * rm[0],
        cg[1] - scale * rm[1],
        cg[2] - scale * rm[2],
    ])
}

/// The model is mirrored relative to the control when the best orthogonal fit of the centred
/// points is a reflection (det -1) that fits clearly better than every rotation: no similarity
/// can fit it, and the rotation closest to it would flag good control as gross errors.
/// `s` is the cross-covariance sum of model (rows) and ground (columns) coordinates, `ssm`
/// and `ssg` their centred sums of squares, `n` the number of points.
fn mirrored(s: &Mat3, ssm: f64, ssg: f64, n: f64) -> Option<String> {
    let det = s[0][0] * (s[1][1] * s[2][2] - s[1][2] * s[2][1])
        - s[0][1] * (s[1][0] * s[2][2] - s[1][2] * s[2][0])
        + s[0][2] * (s[1][0] * s[2][1] - s[1][1] * s[2][0]);
    if !(det < 0.0) {
        return None;
    }
    // Singular values of s: the best trace of Q^T s is s1 + s2 + s3 over all orthogonal Q,
    // s1 + s2 - s3 over rotations; with the optimal scale the sum of squares is
    // ssg - trace^2 / ssm.
    let sts: Mat3 =
        std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| s[k][i] * s[k][j]).sum()));
    let (ev, _) = symmetric_eigen(sts);
    let sv: [f64; 3] = std::array::from_fn(|k| ev[k].max(0.0).sqrt());
    let (small, rest) = (sv[0], sv[1] + sv[2]);
    let rss_reflection = (ssg - (rest + small).powi(2) / ssm).max(0.0);
    let rss_rotation = (ssg - (rest - small).powi(2) / ssm).max(0.0);
    let gain = rss_rotation - rss_reflection;
    // Coplanar control cannot tell a reflection across its plane from a rotation (small = 0).
    if gain > 1e-12 * ssg && rss_reflection < 0.25 * rss_rotation {
        let rms = |rss: f64| (rss / n).sqrt();
        return Some(format!(
            "the model is mirrored relative to the control (reflection, det -1): its mirror \
             image fits the control with an RMS of {:.4}, the best rotation only with {:.4} \
             (ground units); no similarity fits a mirrored model: check the handedness of the \
             model coordinates (one axis reversed, or X and Y swapped)",
            rms(rss_reflection),
            rms(rss_rotation)
        ));
    }
    None
}

/// Absolute orientation of the model points `model` to `control`; angles reported in
/// `angle_unit`.
pub fn orient_absolute(
    model: &[(String, [f64; 3])],
    control: &[ControlRow],
    angle_unit: AngleUnit,
    options: &Options,
    observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
) -> Result<Orientation, crate::Error> {
    options
        .validate()
        .map_err(|e| crate::Error::Block(crate::problem::BlockError::Options(e)))?;
    let by_name: HashMap<&str, [f64; 3]> = model.iter().map(|(n, x)| (n.as_str(), *x)).collect();
    let pairs: Vec<([f64; 3], [f64; 3])> = control
        .iter()
        .filter(|c| !c.check && c.sigma_xy.is_some() && c.sigma_z.is_some())
        .filter_map(|c| by_name.get(c.point.as_str()).map(|&m| (m, c.xyz)))
        .collect();
    let x0 = closed_form_similarity(&pairs).map_err(orientation_error)?;
    let (mut residuals, groups) = similarity_residuals(model, control);
    let components = residuals.components();
    if components <= 7 {
        return Err(orientation_error(format!(
            "the absolute orientation has 7 unknowns and {components} observed control \
             coordinates in the model: at least 8 are needed for a redundancy"
        )));
    }
    let cg: Vec<[f64; 3]> = pairs.iter().map(|p| p.1).collect();
    let n = cg.len() as f64;
    let centre: [f64; 3] = std::array::from_fn(|k| cg.iter().map(|g| g[k]).sum::<f64>() / n);
    let extent = (cg
        .iter()
        .map(|g| (0..3).map(|k| (g[k] - centre[k]).powi(2)).sum::<f64>())
        .sum::<f64>()
        / n)
        .sqrt();
    residuals.extent = extent.max(f64::MIN_POSITIVE);
    let names: Vec<String> = SIMILARITY_NAMES.iter().map(|s| s.to_string()).collect();
    let fixed = [false; 7];
    let net = NetworkModel::new(
        residuals,
        x0.to_vec(),
        &fixed,
        names,
        &groups,
        None,
        extent,
        options,
    )?;
    let out = adjust_model(net, &groups, &fixed, options, observer);
    let parameters = super::parameters(
        &SIMILARITY_NAMES,
        &out,
        &fixed,
        1..4,
        angle_unit.to_radians(),
    );
    let points = model
        .iter()
        .map(|(name, m)| (name.clone(), transform(&out.x, m).0))
        .collect();
    let group_kinds = groups.iter().map(|g| g.kind.name()).collect();
    let mut extra = serde_json::Map::new();
    let check: Vec<_> = control
        .iter()
        .filter(|c| c.check)
        .filter_map(|c| {
            by_name.get(c.point.as_str()).map(|m| {
                let t = transform(&out.x, m).0;
                serde_json::json!({"point": c.point, "dX": t[0] - c.xyz[0], "dY": t[1] - c.xyz[1], "dZ": t[2] - c.xyz[2]})
            })
        })
        .collect();
    extra.insert("check_points".into(), serde_json::json!(check));
    let unused: Vec<&str> = control
        .iter()
        .filter(|c| !by_name.contains_key(c.point.as_str()))
        .map(|c| c.point.as_str())
        .collect();
    extra.insert("control_not_in_model".into(), serde_json::json!(unused));
    Ok(Orientation {
        kind: "absolute",
        network: out,
        parameters,
        group_kinds,
        points,
        angle_unit,
        inputs: Vec::new(),
        extra,
    })
}

/// Read MODEL.csv and control.csv and orient; `inputs` of the result are the two files.
#[allow(clippy::too_many_arguments)]
pub fn orient_absolute_files(
    model_path: &Path,
    control_path: &Path,
    sigma_xy: Option<f64>,
    sigma_z: Option<f64>,
    angle_unit: AngleUnit,
    options: &Options,
    observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
) -> Result<Orientation, crate::Error> {
    let model = super::read_model_points(model_path)?;
    let control = super::read_control(control_path, sigma_xy, sigma_z)?;
    let mut o = orient_absolute(&model, &control, angle_unit, options, observer)?;
    o.inputs = vec![model_path.to_path_buf(), control_path.to_path_buf()];
    Ok(o)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pairs(mirror: bool) -> Vec<([f64; 3], [f64; 3])> {
        let r = opk_matrix(0.05, -0.03, 0.9);
        let ground = [
            [0.0, 0.0, 10.0],
            [100.0, 5.0, 12.0],
            [95.0, 110.0, 30.0],
            [-5.0, 90.0, 18.0],
            [50.0, 50.0, 45.0],
            [20.0, 70.0, 5.0],
        ];
        ground
            .iter()
            .map(|g| {
                let d: [f64; 3] = std::array::from_fn(|k| (g[k] - [40.0, 50.0, 20.0][k]) / 2.0);
                // model = R^T (ground - shift) / scale, with X reversed for the mirror
                let mut m: [f64; 3] = std::array::from_fn(|i| (0..3).map(|k| r[k][i] * d[k]).sum());
                if mirror {
                    m[0] = -m[0];
                }
                (m, *g)
            })
            .collect()
    }

    #[test]
    fn a_mirrored_model_is_refused_and_a_rotated_one_is_not() {
        let x = closed_form_similarity(&pairs(false)).unwrap();
        assert!((x[0] - 2.0).abs() < 1e-9, "scale {}", x[0]);
        let err = closed_form_similarity(&pairs(true)).unwrap_err();
        assert!(
            err.contains("mirrored relative to the control (reflection, det -1)"),
            "{err}"
        );
        assert!(err.contains("RMS of 0.0000,"), "{err}");
    }

    #[test]
    fn coplanar_control_is_not_called_mirrored() {
        // Flat control: a reflection across its plane is a rotation's equal, not a mirror.
        let mut p = pairs(true);
        for (m, g) in &mut p {
            m[2] = 0.0;
            g[2] = 0.0;
        }
        let result = closed_form_similarity(&p);
        assert!(
            result
                .as_ref()
                .map_or_else(|e| !e.contains("mirrored"), |_| true),
            "{result:?}"
        );
    }
}
