//! The results folder (FORMAT.md): every file written to a temporary name first, then renamed,
//! so that a failure leaves no half-written file; input files are never overwritten.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde_json::json;

use crate::robust::{Adjustment, GroupKind, GroupReliability, DELTA0, W_CRITICAL};
use crate::solve::Outcome;

/// What the results writer needs besides the outcome.
pub struct ResultsContext<'a> {
    /// Radians to the output angle unit: output = radians / to_radians.
    pub angle_to_radians: f64,
    /// Files that must not be overwritten.
    pub inputs: &'a [PathBuf],
    /// Extra entries for summary.json (project name, units, ...).
    pub extra: serde_json::Map<String, serde_json::Value>,
}

fn num(x: f64) -> String {
    if x.is_finite() {
        format!("{x}")
    } else {
        String::new()
    }
}

/// One row of observations.csv.
struct GroupRow {
    kind: GroupKind,
    image: String,
    point: String,
    v: Vec<f64>,
    r: f64,
    u: f64,
    p: f64,
    gross: bool,
    reliability: Option<GroupReliability>,
}

fn group_rows(outcome: &Outcome) -> Vec<GroupRow> {
    let a: &Adjustment = &outcome.adjustment;
    outcome
        .group_labels()
        .into_iter()
        .enumerate()
        .map(|(g, (kind, image, point))| GroupRow {
            kind,
            image,
            point,
            v: a.v(g).to_vec(),
            r: a.r[g],
            u: a.u[g],
            p: a.p[g],
            gross: a.gross[g],
            reliability: outcome.precision().map(|pr| pr.groups[g]),
        })
        .collect()
}

fn observations_csv(rows: &[&GroupRow], reliability: bool, v3: bool) -> String {
    let mut s = String::from(if v3 {
        "kind,image,point,v1,v2,v3,r,u,p,gross"
    } else {
        "kind,image,point,v1,v2,r,u,p,gross"
    });
    s.push_str(if reliability {
        ",redundancy,w,tau,mdb,mdb_effect\n"
    } else {
        "\n"
    });
    for r in rows {
        let mut v2 = r.v.get(1).map(|&x| num(x)).unwrap_or_default();
        if v3 {
            v2.push(',');
            v2.push_str(&r.v.get(2).map(|&x| num(x)).unwrap_or_default());
        }
        let _ = write!(
            s,
            "{},{},{},{},{},{},{},{},{}",
            r.kind.name(),
            csv_field(&r.image),
            csv_field(&r.point),
            num(r.v[0]),
            v2,
            num(r.r),
            num(r.u),
            num(r.p),
            u8::from(r.gross)
        );
        if reliability {
            let q = r.reliability.unwrap_or(GroupReliability {
                redundancy: f64::NAN,
                w: f64::NAN,
                tau: f64::NAN,
                mdb: f64::NAN,
                mdb_effect: f64::NAN,
            });
            let _ = write!(
                s,
                ",{},{},{},{},{}",
                num(q.redundancy),
                num(q.w),
                num(q.tau),
                num(q.mdb),
                num(q.mdb_effect)
            );
        }
        s.push('\n');
    }
    s
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// Write the results folder `dir` for `outcome`.
pub fn write_results(
    dir: &Path,
    outcome: &Outcome,
    ctx: &ResultsContext<'_>,
) -> Result<Vec<PathBuf>, String> {
    let a = &outcome.adjustment;
    let rows = group_rows(outcome);
    let all: Vec<&GroupRow> = rows.iter().collect();
    let mut gross: Vec<&GroupRow> = rows.iter().filter(|r| r.gross).collect();
    gross.sort_by(|x, y| y.u.total_cmp(&x.u));
    let point_rows = outcome.point_rows();
    let unresolved: Vec<&str> = point_rows
        .iter()
        .filter(|p| !p.3)
        .map(|p| p.0.as_str())
        .collect();
    let image_rows = outcome.image_rows(ctx.angle_to_radians);

    let trace: Vec<_> = a
        .trace
        .iter()
        .map(|t| json!({"phase": t.phase.name(), "iteration": t.iteration, "sigma0": t.sigma0, "reduced": t.reduced, "rejected": t.rejected, "max_correction": t.max_correction, "damped": t.damped}))
        .collect();
    let gross_list: Vec<_> = gross
        .iter()
        .map(|r| json!({"kind": r.kind.name(), "image": if r.image.is_empty() { serde_json::Value::Null } else { json!(r.image) }, "point": r.point, "v": r.v, "r": r.r, "u": r.u, "p": r.p}))
        .collect();
    let finite = |x: f64| {
        if x.is_finite() {
            json!(x)
        } else {
            serde_json::Value::Null
        }
    };
    let mut summary = serde_json::Map::new();
    summary.insert("status".into(), json!(a.status.name()));
    if let Some(m) = &a.message {
        summary.insert("message".into(), json!(m));
    }
    summary.insert("method".into(), json!(a.method.name()));
    summary.insert("sigma0".into(), finite(a.sigma0));
    summary.insert("sigma_ref".into(), json!(outcome.sigma_ref));
    summary.insert("redundancy".into(), json!(a.redundancy));
    summary.insert("iterations".into(), json!(trace));
    summary.insert("gross_errors".into(), json!(gross.len()));
    summary.insert("unresolved".into(), json!(unresolved.len()));
    summary.insert("gross_error_list".into(), json!(gross_list));
    summary.insert("unresolved_points".into(), json!(unresolved));
    summary.insert("image_cost".into(), finite(outcome.image_cost(false)));
    summary.insert("image_cost_kept".into(), finite(outcome.image_cost(true)));
    summary.insert("image_rms".into(), finite(outcome.image_rms(false)));
    summary.insert("image_rms_kept".into(), finite(outcome.image_rms(true)));
    summary.insert("length_scale".into(), json!(outcome.length_scale));
    summary.insert(
        "counts".into(),
        json!({"images": image_rows.len(), "points": point_rows.len(), "image_observations": rows.iter().filter(|r| r.kind == GroupKind::Image).count(), "groups": a.p.len()}),
    );
    summary.insert(
        "options".into(),
        serde_json::to_value(&outcome.options).unwrap_or_default(),
    );
    summary.insert("timings".into(), {
        let mut t = serde_json::to_value(outcome.timings).unwrap_or_default();
        t["sparse"] = json!(outcome.sparse);
        t
    });
    if let Some(precision) = &outcome.precision {
        let value = match precision {
            Ok(p) => {
                let mut value = json!({"computed": true, "method": p.method.name(), "redundancy_sum": p.redundancy_sum, "seconds": p.seconds, "delta0": DELTA0, "w_critical": W_CRITICAL, "sigma0_scales": "standard deviations are sigma0 times the square roots of the cofactors"});
                if let Some(a) = &p.approximation {
                    value["approximation"] = approximation_json(a);
                }
                value
            }
            Err(m) => json!({"computed": false, "message": m}),
        };
        summary.insert("precision".into(), value);
    }
    summary.insert("warnings".into(), json!(outcome.warnings));
    if let Some(d) = &outcome.datum {
        summary.insert("datum".into(), json!(d));
    }
    for (k, v) in &ctx.extra {
        summary.insert(k.clone(), v.clone());
    }
    let summary_text = serde_json::to_string_pretty(&serde_json::Value::Object(summary))
        .map_err(|e| e.to_string())?
        + "\n";

    let block = outcome.block();
    let mut images = String::from("image");
    if block.is_some() {
        images.push_str(",camera");
    }
    for c in outcome.image_columns() {
        images.push(',');
        images.push_str(c);
    }
    if block.is_some() {
        images.push_str(",fixed");
    }
    let image_sd = outcome.image_sd_rows(ctx.angle_to_radians);
    if image_sd.is_some() {
        for c in outcome.image_columns() {
            images.push_str(",s");
            images.push_str(c);
        }
    }
    images.push('\n');
    for (k, (name, values)) in image_rows.iter().enumerate() {
        images.push_str(&csv_field(name));
        if let Some(b) = block {
            images.push(',');
            images.push_str(&csv_field(&b.cameras[b.images[k].camera.0 as usize].name));
        }
        for v in values {
            images.push(',');
            images.push_str(&num(*v));
        }
        if let Some(b) = block {
            let _ = write!(images, ",{}", u8::from(b.images[k].fixed));
        }
        if let Some(sd) = &image_sd {
            for c in 0..values.len() {
                images.push(',');
                images.push_str(&sd[k].get(c).map(|&x| num(x)).unwrap_or_default());
            }
        }
        images.push('\n');
    }
    let point_sd = outcome.point_sd_rows();
    let mut points = String::from("point,X,Y,Z,rays,resolved");
    points.push_str(if point_sd.is_some() {
        ",sX,sY,sZ\n"
    } else {
        "\n"
    });
    for (k, (name, p, rays, resolved)) in point_rows.iter().enumerate() {
        let _ = write!(
            points,
            "{},{},{},{},{},{}",
            csv_field(name),
            num(p[0]),
            num(p[1]),
            num(p[2]),
            rays,
            u8::from(*resolved)
        );
        if let Some(sd) = &point_sd {
            let _ = write!(
                points,
                ",{},{},{}",
                num(sd[k][0]),
                num(sd[k][1]),
                num(sd[k][2])
            );
        }
        points.push('\n');
    }
    let mut checks = String::from("point,dX,dY,dZ\n");
    for (name, d) in outcome.check_points() {
        let _ = writeln!(
            checks,
            "{},{},{},{}",
            csv_field(&name),
            num(d[0]),
            num(d[1]),
            num(d[2])
        );
    }

    let mut cameras = String::from("camera,parameter,value,sd\n");
    for e in &outcome.shared {
        let _ = writeln!(
            cameras,
            "{},{},{},{}",
            csv_field(&e.camera),
            e.parameter,
            num(e.value),
            num(e.sd)
        );
    }
    let with_reliability = outcome.precision().is_some();
    let v3 = rows.iter().any(|r| r.v.len() > 2);
    let mut files = vec![
        ("summary.json", summary_text),
        (
            "observations.csv",
            observations_csv(&all, with_reliability, v3),
        ),
        (
            "gross_errors.csv",
            observations_csv(&gross, with_reliability, v3),
        ),
        ("images.csv", images),
        ("points.csv", points),
        ("check_points.csv", checks),
    ];
    if !outcome.shared.is_empty() {
        files.push(("cameras.csv", cameras));
    }
    write_all(dir, &files, ctx.inputs)
}

/// Write every file to a temporary name, then rename them all into place.
pub(crate) fn write_all<C: AsRef<[u8]>>(
    dir: &Path,
    files: &[(&str, C)],
    inputs: &[PathBuf],
) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(dir)
        .map_err(|e| format!("cannot create the results folder {}: {e}", dir.display()))?;
    let canonical_inputs: Vec<PathBuf> = inputs
        .iter()
        .filter_map(|p| p.canonicalize().ok())
        .collect();
    let mut written = Vec::new();
    for (name, _) in files {
        let target = dir.join(name);
        if let Ok(c) = target.canonicalize() {
            if canonical_inputs.contains(&c) {
                return Err(format!(
                    "refusing to overwrite the input file {}: choose another --out folder",
                    target.display()
                ));
            }
        }
    }
    let mut temps = Vec::new();
    for (name, content) in files {
        let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
        if let Err(e) = std::fs::write(&tmp, content) {
            for t in &temps {
                let _ = std::fs::remove_file(t);
            }
            let _ = std::fs::remove_file(&tmp);
            return Err(format!("cannot write {}: {e}", tmp.display()));
        }
        temps.push(tmp);
    }
    for (k, ((name, _), tmp)) in files.iter().zip(&temps).enumerate() {
        let target = dir.join(name);
        if let Err(e) = std::fs::rename(tmp, &target) {
            for t in &temps[k..] {
                let _ = std::fs::remove_file(t);
            }
            return Err(format!(
                "cannot rename {} to {}: {e}",
                tmp.display(),
                target.display()
            ));
        }
        written.push(target);
    }
    Ok(written)
}

/// What summary.json says about the local approximation: its bounds, and its error measured
/// on the sample (statistics null when nothing was sampled).
fn approximation_json(a: &crate::solve::Approximation) -> serde_json::Value {
    let summary = |e: &crate::robust::ErrorSummary| {
        if e.count == 0 {
            serde_json::Value::Null
        } else {
            json!({"count": e.count, "mean": e.mean, "p95": e.p95, "max": e.max})
        }
    };
    json!({
        "sample": a.groups.len(),
        "sample_seed": crate::solve::SAMPLE_SEED,
        "redundancy_error": summary(&a.redundancy_error),
        "control_sample": a.control_groups.len(),
        "control_redundancy_error": summary(&a.control_redundancy_error),
        "point_sd_error": summary(&a.point_sd_error),
        "image_sd_error": summary(&a.image_sd_error),
        "redundancy_exact_sum": a.redundancy_exact_sum,
        "redundancy_overstatement_total": a.redundancy_overstatement_total,
        "bounds": "standard deviations are lower bounds (the shared camera parameters' are exact); redundancy numbers of image and control groups are upper bounds, so |w| and mdb are too small; redundancy_error is r_approx - r_exact, the sd errors are 1 - sd_approx / sd_exact",
    })
}
