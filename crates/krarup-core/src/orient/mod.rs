//! Orientations as Gauss-Markov models on the schedule: absolute (7-parameter similarity),
//! dependent relative orientation of two images, and the resection of one image.

mod absolute;
mod input;
mod relative;
mod resection;

pub use absolute::{
    closed_form_similarity, orient_absolute, orient_absolute_files, similarity_residuals,
    SimilarityResiduals,
};
pub use input::{read_control, read_model_points, ControlRow};
pub use relative::{model_point, orient_relative, y_parallax, ParallaxResiduals};
pub use resection::{
    closed_form_start, dlt_start, orient_resection, similarity_start, ResectionResiduals,
};

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde_json::json;

use crate::geometry::Mat3;
use crate::network::NetworkOutcome;

/// One parameter of an orientation, in output units.
#[derive(Debug, Clone, PartialEq)]
pub struct Parameter {
    /// Name (scale, omega, X0, by, ...).
    pub name: String,
    /// Adjusted value.
    pub value: f64,
    /// Standard deviation (0 when fixed).
    pub sd: f64,
    /// Whether it was held fixed.
    pub fixed: bool,
}

/// The adjusted unknowns as parameters in output units: the unknowns in `angles` are angles
/// (radians inside), converted with `to_radians`.
pub(crate) fn parameters(
    names: &[&str],
    out: &NetworkOutcome,
    fixed: &[bool],
    angles: std::ops::Range<usize>,
    to_radians: f64,
) -> Vec<Parameter> {
    names
        .iter()
        .enumerate()
        .map(|(i, name)| {
            let f = if angles.contains(&i) {
                1.0 / to_radians
            } else {
                1.0
            };
            Parameter {
                name: name.to_string(),
                value: out.x[i] * f,
                sd: out.sd_x[i] * f,
                fixed: fixed[i],
            }
        })
        .collect()
}

/// The result of an orientation.
#[derive(Debug, Clone)]
pub struct Orientation {
    /// `absolute`, `relative` or `resection`.
    pub kind: &'static str,
    /// The network adjustment underneath.
    pub network: NetworkOutcome,
    /// The parameters in output units (angles in `angle_unit`).
    pub parameters: Vec<Parameter>,
    /// Name of each group's kind in result files.
    pub group_kinds: Vec<&'static str>,
    /// Points with coordinates (absolute: model points in the ground frame; relative: model
    /// coordinates; resection: none).
    pub points: Vec<(String, [f64; 3])>,
    /// The angle unit of the parameters.
    pub angle_unit: crate::io::AngleUnit,
    /// Input files (never overwritten).
    pub inputs: Vec<PathBuf>,
    /// Extra entries for summary.json.
    pub extra: serde_json::Map<String, serde_json::Value>,
}

impl Orientation {
    /// A network result in the same shape: its unknowns as the parameters.
    pub fn from_network(network: NetworkOutcome) -> Orientation {
        let parameters = (0..network.x.len())
            .map(|i| Parameter {
                name: network.names[i].clone(),
                value: network.x[i],
                sd: network.sd_x[i],
                fixed: network.fixed[i],
            })
            .collect();
        Orientation {
            kind: "network",
            group_kinds: network.kinds.iter().map(|k| k.name()).collect(),
            network,
            parameters,
            points: Vec::new(),
            angle_unit: crate::io::AngleUnit::Rad,
            inputs: Vec::new(),
            extra: serde_json::Map::new(),
        }
    }

    /// Group residual components of group `g`.
    pub fn v(&self, g: usize) -> &[f64] {
        self.network.adjustment.v(g)
    }
}

fn orientation_error(message: impl Into<String>) -> crate::Error {
    crate::Error::Orientation(message.into())
}

/// Omega, phi, kappa (radians) of a rotation matrix R = R_omega R_phi R_kappa.
pub fn opk_from_matrix(r: &Mat3) -> [f64; 3] {
    let phi = r[0][2].clamp(-1.0, 1.0).asin();
    let omega = (-r[1][2]).atan2(r[2][2]);
    let kappa = (-r[0][1]).atan2(r[0][0]);
    [omega, phi, kappa]
}

/// Eigenvalues (ascending) and eigenvectors (columns) of a symmetric matrix (Jacobi rotations).
pub(crate) fn symmetric_eigen<const N: usize>(mut a: [[f64; N]; N]) -> ([f64; N], [[f64; N]; N]) {
    let mut v = [[0.0; N]; N];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _ in 0..100 {
        let off: f64 = (0..N)
            .flat_map(|i| (0..N).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i][j] * a[i][j])
            .sum();
        let scale: f64 = (0..N).map(|i| a[i][i] * a[i][i]).sum::<f64>() + off;
        if off <= 1e-30 * scale || off == 0.0 {
            break;
        }
        for p in 0..N {
            for q in p + 1..N {
                if a[p][q] == 0.0 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..N {
                    let (akp, akq) = (a[k][p], a[k][q]);
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for k in 0..N {
                    let (apk, aqk) = (a[p][k], a[q][k]);
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for k in 0..N {
                    let (vkp, vkq) = (v[k][p], v[k][q]);
                    v[k][p] = c * vkp - s * vkq;
                    v[k][q] = s * vkp + c * vkq;
                }
            }
        }
    }
    let mut order: Vec<usize> = (0..N).collect();
    order.sort_by(|&i, &j| a[i][i].total_cmp(&a[j][j]));
    let values = std::array::from_fn(|k| a[order[k]][order[k]]);
    let vectors = std::array::from_fn(|i| std::array::from_fn(|k| v[i][order[k]]));
    (values, vectors)
}

fn num(x: f64) -> String {
    if x.is_finite() {
        format!("{x}")
    } else {
        String::new()
    }
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn observation_rows(o: &Orientation, gross_only: bool) -> String {
    let a = &o.network.adjustment;
    let mut s = String::from("kind,point,v1,v2,v3,r,u,p,gross,redundancy_number\n");
    let mut idx: Vec<usize> = (0..a.p.len())
        .filter(|&g| !gross_only || a.gross[g])
        .collect();
    if gross_only {
        idx.sort_by(|&x, &y| a.u[y].total_cmp(&a.u[x]));
    }
    for g in idx {
        let v = o.v(g);
        let comp = |k: usize| v.get(k).map(|&x| num(x)).unwrap_or_default();
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{},{},{}",
            o.group_kinds[g],
            csv_field(&o.network.labels[g]),
            comp(0),
            comp(1),
            comp(2),
            num(a.r[g]),
            num(a.u[g]),
            num(a.p[g]),
            u8::from(a.gross[g]),
            num(o.network.redundancy_numbers[g])
        );
    }
    s
}

/// summary.json of an orientation.
pub fn orientation_summary(o: &Orientation) -> serde_json::Value {
    let a = &o.network.adjustment;
    let finite = |x: f64| {
        if x.is_finite() {
            json!(x)
        } else {
            serde_json::Value::Null
        }
    };
    let trace: Vec<_> = a
        .trace
        .iter()
        .map(|t| json!({"phase": t.phase.name(), "iteration": t.iteration, "sigma0": t.sigma0, "reduced": t.reduced, "rejected": t.rejected, "max_correction": t.max_correction, "damped": t.damped}))
        .collect();
    let mut params = serde_json::Map::new();
    for p in &o.parameters {
        params.insert(
            p.name.clone(),
            json!({"value": finite(p.value), "sd": finite(p.sd), "fixed": p.fixed}),
        );
    }
    let mut gross: Vec<usize> = (0..a.p.len()).filter(|&g| a.gross[g]).collect();
    gross.sort_by(|&x, &y| a.u[y].total_cmp(&a.u[x]));
    let gross_list: Vec<_> = gross
        .iter()
        .map(|&g| json!({"kind": o.group_kinds[g], "point": o.network.labels[g], "v": o.v(g), "r": a.r[g], "u": a.u[g], "p": a.p[g]}))
        .collect();
    let mut s = serde_json::Map::new();
    s.insert("orientation".into(), json!(o.kind));
    s.insert("status".into(), json!(a.status.name()));
    if let Some(m) = &a.message {
        s.insert("message".into(), json!(m));
    }
    s.insert("method".into(), json!(a.method.name()));
    s.insert("sigma0".into(), finite(a.sigma0));
    s.insert("sigma_ref".into(), json!(o.network.sigma_ref));
    s.insert("redundancy".into(), json!(a.redundancy));
    s.insert("iterations".into(), json!(trace));
    s.insert("gross_errors".into(), json!(gross.len()));
    s.insert("gross_error_list".into(), json!(gross_list));
    s.insert("parameters".into(), json!(params));
    s.insert("angle_unit".into(), json!(o.angle_unit.name()));
    s.insert(
        "options".into(),
        serde_json::to_value(&o.network.options).unwrap_or_default(),
    );
    for (k, v) in &o.extra {
        s.insert(k.clone(), v.clone());
    }
    serde_json::Value::Object(s)
}

/// Write the results folder of an orientation, whole or not at all; `argument` names `dir` in
/// messages.
pub fn write_orientation(
    dir: &Path,
    o: &Orientation,
    argument: &str,
) -> Result<Vec<PathBuf>, String> {
    let target = crate::io::check_target(dir, &o.inputs, argument)?;
    let summary =
        serde_json::to_string_pretty(&orientation_summary(o)).map_err(|e| e.to_string())? + "\n";
    let mut params = String::from("parameter,value,sd,fixed\n");
    for p in &o.parameters {
        let _ = writeln!(
            params,
            "{},{},{},{}",
            p.name,
            num(p.value),
            num(p.sd),
            u8::from(p.fixed)
        );
    }
    let mut files = vec![
        ("summary.json", summary),
        ("parameters.csv", params),
        ("observations.csv", observation_rows(o, false)),
        ("gross_errors.csv", observation_rows(o, true)),
    ];
    if !o.points.is_empty() {
        let mut pts = String::from("point,X,Y,Z\n");
        for (name, x) in &o.points {
            let _ = writeln!(
                pts,
                "{},{},{},{}",
                csv_field(name),
                num(x[0]),
                num(x[1]),
                num(x[2])
            );
        }
        files.push(("points.csv", pts));
    }
    crate::io::write_target(dir, &target, &files, argument)
}

#[cfg(test)]
mod tests;
