//! The results folder (docs/results.md): written whole into a new sibling folder and swapped in
//! with one rename, so that a reader never sees a mix of two runs; input files and folders
//! that krarup did not write are never replaced.

use std::ffi::OsString;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

use rayon::prelude::*;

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

/// `x` as results.md writes numbers, the text of Rust's `{}` (the shortest that reads back to
/// the same double, no exponent), empty when not finite; appended to `s`. Ryu finds the same
/// shortest digits several times faster; they are laid out here as `{}` would.
fn put_num(s: &mut String, x: f64) {
    if !x.is_finite() {
        return;
    }
    let mut buffer = ryu::Buffer::new();
    let text = buffer.format_finite(x);
    if text.contains('e') {
        return put_scientific(s, x, text);
    }
    // "123.45" as `{}` writes it; "120.0" is "120".
    if let Some(int) = text.strip_suffix(".0") {
        s.push_str(int);
        return;
    }
    let frac = text.len() - text.find('.').map_or(text.len(), |p| p + 1);
    if is_halfway(x, -(frac as i32)) {
        let _ = write!(s, "{x}");
    } else {
        s.push_str(text);
    }
}

/// Two shortest texts are equally close to x only when x lies exactly halfway between them,
/// which needs x = odd * 2^(j-1), j the place of the last digit (10^j); Ryu and `{}` may break
/// that tie differently, so such (rare) values are written by `{}` itself.
fn is_halfway(x: f64, j: i32) -> bool {
    binary_valuation(x) == j - 1
}

/// Ryu's exponent form ("1.25e-7", "-3e22") laid out without an exponent.
fn put_scientific(s: &mut String, x: f64, text: &str) {
    let (mantissa, exponent) = text.split_once('e').unwrap_or((text, "0"));
    let exponent: i32 = exponent.parse().unwrap_or(0);
    let (negative, mantissa) = match mantissa.strip_prefix('-') {
        Some(m) => (true, m),
        None => (false, mantissa),
    };
    let (int, frac) = mantissa.split_once('.').unwrap_or((mantissa, ""));
    // The significant digits (Ryu writes one before the point, none of them trailing zeros),
    // and how many stand before the decimal point.
    let digits: String = [int, frac].concat();
    let point = int.len() as i32 + exponent;
    if is_halfway(x, point - digits.len() as i32) {
        let _ = write!(s, "{x}");
        return;
    }
    if negative {
        s.push('-');
    }
    let zeros = |s: &mut String, k: usize| s.extend((0..k).map(|_| '0'));
    if point <= 0 {
        s.push_str("0.");
        zeros(s, point.unsigned_abs() as usize);
        s.push_str(&digits);
    } else if point as usize >= digits.len() {
        s.push_str(&digits);
        zeros(s, point as usize - digits.len());
    } else {
        let (int, frac) = digits.split_at(point as usize);
        s.push_str(int);
        s.push('.');
        s.push_str(frac);
    }
}

/// The power of two in the finite nonzero `x`: x = odd * 2^v.
fn binary_valuation(x: f64) -> i32 {
    let bits = x.to_bits();
    let exponent = ((bits >> 52) & 0x7ff) as i32;
    let fraction = bits & ((1 << 52) - 1);
    let (m, e) = if exponent == 0 {
        (fraction, -1074)
    } else {
        (fraction | (1 << 52), exponent - 1075)
    };
    e + m.trailing_zeros() as i32
}

/// An identifier, quoted when it holds a comma, a quote or a newline.
fn put_field(s: &mut String, f: &str) {
    if f.contains([',', '"', '\n']) {
        s.push('"');
        s.push_str(&f.replace('"', "\"\""));
        s.push('"');
    } else {
        s.push_str(f);
    }
}

/// Rows per parallel chunk of observations.csv: large enough that joining is cheap.
const CHUNK_ROWS: usize = 4096;

/// Everything observations.csv needs, borrowed from the outcome.
struct Groups<'a> {
    labels: Vec<(GroupKind, String, String)>,
    a: &'a Adjustment,
    reliability: Option<&'a [GroupReliability]>,
    v3: bool,
}

impl Groups<'_> {
    fn header(&self) -> String {
        let mut s = String::from(if self.v3 {
            "kind,image,point,v1,v2,v3,r,u,p,gross"
        } else {
            "kind,image,point,v1,v2,r,u,p,gross"
        });
        s.push_str(if self.reliability.is_some() {
            ",redundancy,w,tau,mdb,mdb_effect\n"
        } else {
            "\n"
        });
        s
    }

    fn row(&self, s: &mut String, g: usize) {
        let (kind, image, point) = &self.labels[g];
        let a = self.a;
        let v = a.v(g);
        s.push_str(kind.name());
        s.push(',');
        put_field(s, image);
        s.push(',');
        put_field(s, point);
        s.push(',');
        put_num(s, v[0]);
        s.push(',');
        if let Some(&x) = v.get(1) {
            put_num(s, x);
        }
        if self.v3 {
            s.push(',');
            if let Some(&x) = v.get(2) {
                put_num(s, x);
            }
        }
        for x in [a.r[g], a.u[g], a.p[g]] {
            s.push(',');
            put_num(s, x);
        }
        s.push_str(if a.gross[g] { ",1" } else { ",0" });
        if let Some(rel) = self.reliability {
            let q = rel[g];
            for x in [q.redundancy, q.w, q.tau, q.mdb, q.mdb_effect] {
                s.push(',');
                put_num(s, x);
            }
        }
        s.push('\n');
    }

    /// The file for the groups `idx`, in that order, formatted in parallel chunks.
    fn csv(&self, idx: &[usize]) -> String {
        let chunks: Vec<String> = idx
            .par_chunks(CHUNK_ROWS)
            .map(|c| {
                let mut s = String::with_capacity(c.len() * 96);
                for &g in c {
                    self.row(&mut s, g);
                }
                s
            })
            .collect();
        let mut s = self.header();
        s.reserve(chunks.iter().map(String::len).sum());
        for c in &chunks {
            s.push_str(c);
        }
        s
    }
}

/// Write the results folder `dir` for `outcome`: the whole folder or nothing
/// ([`write_target`]); `argument` names `dir` in messages (`--out`, `path`).
pub fn write_results(
    dir: &Path,
    outcome: &Outcome,
    ctx: &ResultsContext<'_>,
    argument: &str,
) -> Result<Vec<PathBuf>, String> {
    // Refuse a bad folder before any work.
    let target = check_target(dir, ctx.inputs, argument)?;
    let files = results_files(outcome, ctx)?;
    write_target(dir, &target, &files, argument)
}

/// The files of the results folder, built in parallel.
fn results_files(
    outcome: &Outcome,
    ctx: &ResultsContext<'_>,
) -> Result<Vec<(&'static str, String)>, String> {
    let a = &outcome.adjustment;
    let groups = Groups {
        labels: outcome.group_labels(),
        a,
        reliability: outcome.precision().map(|p| p.groups.as_slice()),
        v3: (0..a.p.len()).any(|g| a.v(g).len() > 2),
    };
    let all: Vec<usize> = (0..a.p.len()).collect();
    let mut gross: Vec<usize> = all.iter().copied().filter(|&g| a.gross[g]).collect();
    gross.sort_by(|&x, &y| a.u[y].total_cmp(&a.u[x]));
    let point_rows = outcome.point_rows();
    let image_rows = outcome.image_rows(ctx.angle_to_radians);

    let summary = || summary_text(outcome, ctx, &groups, &gross, &point_rows, &image_rows);
    let observations = || groups.csv(&all);
    let gross_csv = || groups.csv(&gross);
    let images = || images_csv(outcome, ctx, &image_rows);
    let points = || points_csv(outcome, &point_rows);
    let (summary, (observations, (gross_csv, (images, points)))) = rayon::join(summary, || {
        rayon::join(observations, || {
            rayon::join(gross_csv, || rayon::join(images, points))
        })
    });
    let mut checks = String::from("point,dX,dY,dZ\n");
    for (name, d) in outcome.check_points() {
        put_field(&mut checks, &name);
        for x in d {
            checks.push(',');
            put_num(&mut checks, x);
        }
        checks.push('\n');
    }
    let mut files = vec![
        ("summary.json", summary?),
        ("observations.csv", observations),
        ("gross_errors.csv", gross_csv),
        ("images.csv", images),
        ("points.csv", points),
        ("check_points.csv", checks),
    ];
    if !outcome.shared.is_empty() {
        let mut cameras = String::from("camera,parameter,value,sd\n");
        for e in &outcome.shared {
            put_field(&mut cameras, &e.camera);
            let _ = write!(cameras, ",{},", e.parameter);
            put_num(&mut cameras, e.value);
            cameras.push(',');
            put_num(&mut cameras, e.sd);
            cameras.push('\n');
        }
        files.push(("cameras.csv", cameras));
    }
    Ok(files)
}

fn summary_text(
    outcome: &Outcome,
    ctx: &ResultsContext<'_>,
    groups: &Groups<'_>,
    gross: &[usize],
    point_rows: &[(String, [f64; 3], usize, bool)],
    image_rows: &[(String, Vec<f64>)],
) -> Result<String, String> {
    let a = &outcome.adjustment;
    let unresolved: Vec<&str> = point_rows
        .iter()
        .filter(|p| !p.3)
        .map(|p| p.0.as_str())
        .collect();
    let trace: Vec<_> = a
        .trace
        .iter()
        .map(|t| json!({"phase": t.phase.name(), "iteration": t.iteration, "sigma0": t.sigma0, "reduced": t.reduced, "rejected": t.rejected, "max_correction": t.max_correction, "damped": t.damped}))
        .collect();
    let gross_list: Vec<_> = gross
        .iter()
        .map(|&g| {
            let (kind, image, point) = &groups.labels[g];
            json!({"kind": kind.name(), "image": if image.is_empty() { serde_json::Value::Null } else { json!(image) }, "point": point, "v": a.v(g), "r": a.r[g], "u": a.u[g], "p": a.p[g]})
        })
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
    let image_observations = groups
        .labels
        .iter()
        .filter(|l| l.0 == GroupKind::Image)
        .count();
    summary.insert(
        "counts".into(),
        json!({"images": image_rows.len(), "points": point_rows.len(), "image_observations": image_observations, "groups": a.p.len()}),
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
    serde_json::to_string_pretty(&serde_json::Value::Object(summary))
        .map(|t| t + "\n")
        .map_err(|e| e.to_string())
}

fn images_csv(
    outcome: &Outcome,
    ctx: &ResultsContext<'_>,
    image_rows: &[(String, Vec<f64>)],
) -> String {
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
        put_field(&mut images, name);
        if let Some(b) = block {
            images.push(',');
            put_field(&mut images, &b.cameras[b.images[k].camera.0 as usize].name);
        }
        for &v in values {
            images.push(',');
            put_num(&mut images, v);
        }
        if let Some(b) = block {
            images.push_str(if b.images[k].fixed { ",1" } else { ",0" });
        }
        if let Some(sd) = &image_sd {
            for c in 0..values.len() {
                images.push(',');
                if let Some(&x) = sd[k].get(c) {
                    put_num(&mut images, x);
                }
            }
        }
        images.push('\n');
    }
    images
}

fn points_csv(outcome: &Outcome, point_rows: &[(String, [f64; 3], usize, bool)]) -> String {
    let point_sd = outcome.point_sd_rows();
    let mut points = String::with_capacity(64 + point_rows.len() * 80);
    points.push_str("point,X,Y,Z,rays,resolved");
    points.push_str(if point_sd.is_some() {
        ",sX,sY,sZ\n"
    } else {
        "\n"
    });
    for (k, (name, p, rays, resolved)) in point_rows.iter().enumerate() {
        put_field(&mut points, name);
        for &x in p {
            points.push(',');
            put_num(&mut points, x);
        }
        let _ = write!(points, ",{rays},{}", u8::from(*resolved));
        if let Some(sd) = &point_sd {
            for &x in &sd[k] {
                points.push(',');
                put_num(&mut points, x);
            }
        }
        points.push('\n');
    }
    points
}

/// Write every file into `dir` under a temporary name, then rename them into place one by one
/// (the exports: a BAL file, a COLMAP model, written beside what the folder holds).
pub(crate) fn write_all<C: AsRef<[u8]>>(
    dir: &Path,
    files: &[(&str, C)],
    inputs: &[PathBuf],
) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(dir)
        .map_err(|e| format!("cannot create the folder {}: {e}", dir.display()))?;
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
                    "refusing to overwrite the input file {}: choose another place",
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

// ------------------------------------------------------------------ the folder, whole or not

/// The files a krarup results folder can hold (adjustments and orientations). A folder is a
/// results folder, which krarup may replace whole, when it is empty or holds summary.json and
/// nothing but these (and `.NAME.tmp-PID` files left by earlier versions).
pub const RESULT_FILES: [&str; 8] = [
    "summary.json",
    "observations.csv",
    "gross_errors.csv",
    "images.csv",
    "points.csv",
    "check_points.csv",
    "cameras.csv",
    "parameters.csv",
];

/// An output path resolved: the real parent folder and the name in it.
pub(crate) struct Target {
    parent: PathBuf,
    name: OsString,
    /// What is there now: None (nothing), Some(true) a folder, Some(false) something else.
    existing: Option<bool>,
}

impl Target {
    fn path(&self) -> PathBuf {
        self.parent.join(&self.name)
    }
    /// `.NAME.krarup-WHAT-PID-N`, a sibling of the target.
    fn sibling(&self, what: &str, n: u64) -> PathBuf {
        let mut s = OsString::from(".");
        s.push(&self.name);
        s.push(format!(".krarup-{what}-{}-{n}", std::process::id()));
        self.parent.join(s)
    }
}

/// Resolve `path` (links followed) to its real parent and name; the parent must exist.
fn resolve(path: &Path, argument: &str) -> Result<Target, String> {
    let shown = path.display();
    if path.as_os_str().is_empty() {
        return Err(format!(
            "{argument} is empty: name a folder or file to write"
        ));
    }
    let split = |full: PathBuf, existing| match (full.parent(), full.file_name()) {
        (Some(parent), Some(name)) => Ok(Target {
            parent: parent.to_path_buf(),
            name: name.to_os_string(),
            existing,
        }),
        _ => Err(format!("{argument} {shown} is the root folder")),
    };
    match std::fs::metadata(path) {
        Ok(meta) => {
            let full = path
                .canonicalize()
                .map_err(|e| format!("{argument} {shown}: {e}"))?;
            split(full, Some(meta.is_dir()))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            if path.symlink_metadata().is_ok() {
                return Err(format!("{argument} {shown} is a link to nothing"));
            }
            let parent = path
                .parent()
                .filter(|p| !p.as_os_str().is_empty())
                .unwrap_or(Path::new("."));
            let real = parent
                .canonicalize()
                .ok()
                .filter(|p| p.is_dir())
                .ok_or_else(|| {
                    format!(
                        "{argument} {shown}: the folder {} does not exist",
                        parent.display()
                    )
                })?;
            match path.file_name() {
                Some(name) => split(real.join(name), None),
                None => Err(format!("{argument} {shown}: not a name krarup can write")),
            }
        }
        Err(e) => Err(format!("{argument} {shown}: {e}")),
    }
}

/// Refuse inputs at `full` or under it (`deep`: anywhere below, for a folder replaced whole;
/// otherwise directly in it, for files written into it).
fn refuse_inputs(
    full: &Path,
    shown: &Path,
    inputs: &[PathBuf],
    deep: bool,
    argument: &str,
) -> Result<(), String> {
    for input in inputs {
        let Ok(c) = input.canonicalize() else {
            continue;
        };
        if c == full {
            let (what, holding) = if c.is_dir() {
                ("folder", ", which holds the input files")
            } else {
                ("file", "")
            };
            return Err(format!(
                "{argument} {} is the input {what} {}{holding}: choose another place",
                shown.display(),
                input.display()
            ));
        }
        if (deep && c.starts_with(full)) || c.parent() == Some(full) {
            return Err(format!(
                "{argument} {} holds the input file {}: choose another folder",
                shown.display(),
                input.display()
            ));
        }
    }
    Ok(())
}

/// Every check of a results folder `dir` that can be made before writing: a path, in an
/// existing folder, not an existing file, not a folder holding anything krarup does not write
/// (it would be removed with the folder), not the input nor holding it, not the current
/// folder. `argument` names `dir` in the messages.
pub(crate) fn check_target(
    dir: &Path,
    inputs: &[PathBuf],
    argument: &str,
) -> Result<Target, String> {
    let target = resolve(dir, argument)?;
    let full = target.path();
    let shown = dir.display();
    refuse_inputs(&full, dir, inputs, true, argument)?;
    if target.existing == Some(false) {
        return Err(format!(
            "{argument} {shown} exists and is not a folder: choose a folder"
        ));
    }
    if let Ok(cwd) = std::env::current_dir().and_then(|d| d.canonicalize()) {
        if cwd.starts_with(&full) {
            return Err(format!(
                "{argument} {shown} is the current folder or holds it: krarup replaces the \
                 results folder whole; choose another folder"
            ));
        }
    }
    if target.existing == Some(true) {
        let entries = std::fs::read_dir(&full).map_err(|e| format!("{argument} {shown}: {e}"))?;
        let mut marked = false;
        let mut names = 0;
        for entry in entries {
            let entry = entry.map_err(|e| format!("{argument} {shown}: {e}"))?;
            let name = entry.file_name();
            let name = name.to_string_lossy();
            let is_file = entry.file_type().is_ok_and(|t| t.is_file());
            if !is_file || !is_result_file(&name) {
                return Err(format!(
                    "{argument} {shown} is not a krarup results folder: it holds {name}, which \
                     krarup does not write, and krarup replaces the results folder whole; choose \
                     a new or empty folder, or one holding an earlier run's results"
                ));
            }
            marked |= name == "summary.json";
            names += 1;
        }
        if names > 0 && !marked {
            return Err(format!(
                "{argument} {shown} is not a krarup results folder: it has no summary.json, and \
                 krarup replaces the results folder whole; choose a new or empty folder, or one \
                 holding an earlier run's results"
            ));
        }
    }
    Ok(target)
}

/// A file name a results folder may hold: one of [`RESULT_FILES`] or an earlier version's
/// temporary `.NAME.tmp-PID`.
fn is_result_file(name: &str) -> bool {
    RESULT_FILES.contains(&name)
        || name
            .strip_prefix('.')
            .and_then(|n| n.rsplit_once(".tmp-"))
            .is_some_and(|(f, pid)| {
                RESULT_FILES.contains(&f) && pid.bytes().all(|b| b.is_ascii_digit())
            })
}

/// Check a results folder before any work (the CLI's `--out`, `Result.write` on entry): the
/// checks of [`check_target`], and that a folder can be made beside it.
pub fn check_results_folder(dir: &Path, inputs: &[PathBuf], argument: &str) -> Result<(), String> {
    let target = check_target(dir, inputs, argument)?;
    let probe = new_sibling(&target, "tmp", argument)?;
    let _ = std::fs::remove_dir(&probe);
    Ok(())
}

/// Check an export path before any work: in an existing folder, not the input nor holding
/// it, not inside (or equal to) the results folder `results`, and a folder for COLMAP
/// (`folder`), a file for BAL.
pub fn check_export_path(
    path: &Path,
    inputs: &[PathBuf],
    results: Option<&Path>,
    folder: Option<bool>,
    argument: &str,
) -> Result<(), String> {
    let shown = path.display();
    // First, as the results folder may not exist yet.
    if let Some(results) = results {
        if real_prefix(path).starts_with(real_prefix(results)) {
            return Err(format!(
                "{argument} {shown} is inside the results folder {}: krarup replaces that \
                 folder whole; export elsewhere",
                results.display()
            ));
        }
    }
    let target = resolve(path, argument)?;
    let full = target.path();
    refuse_inputs(&full, path, inputs, false, argument)?;
    match (folder, target.existing) {
        (Some(true), Some(false)) => Err(format!(
            "{argument} {shown} exists and is not a folder: a COLMAP model is exported into a \
             folder"
        )),
        (Some(false), Some(true)) => Err(format!(
            "{argument} {shown} is a folder: a BAL problem is exported as a file"
        )),
        _ => Ok(()),
    }
}

/// `path` with its longest existing ancestor resolved (links, `..`), the rest appended.
fn real_prefix(path: &Path) -> PathBuf {
    let mut rest = Vec::new();
    let mut head = path;
    loop {
        let base = if head.as_os_str().is_empty() {
            Path::new(".")
        } else {
            head
        };
        if let Ok(real) = base.canonicalize() {
            return rest.iter().rev().fold(real, |p, name| p.join(name));
        }
        match (head.parent(), head.file_name()) {
            (Some(parent), Some(name)) => {
                rest.push(name.to_os_string());
                head = parent;
            }
            _ => return path.to_path_buf(),
        }
    }
}

/// Make a new empty sibling folder `.NAME.krarup-WHAT-PID-N` (N counts within the process, so
/// threads writing at once do not collide).
fn new_sibling(target: &Target, what: &str, argument: &str) -> Result<PathBuf, String> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    loop {
        let path = target.sibling(what, COUNTER.fetch_add(1, Ordering::Relaxed));
        match std::fs::create_dir(&path) {
            Ok(()) => return Ok(path),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => {
                return Err(format!(
                    "{argument} {}: cannot make a folder in {}: {e}",
                    target.path().display(),
                    target.parent.display()
                ))
            }
        }
    }
}

/// Remove the `.NAME.krarup-tmp-PID-N` and `.NAME.krarup-old-PID-N` siblings that processes
/// no longer alive left behind (killed while writing). A live process's are its own business.
fn remove_leftovers(target: &Target) {
    let prefix = format!(".{}.krarup-", target.name.to_string_lossy());
    let Ok(entries) = std::fs::read_dir(&target.parent) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(rest) = name.to_str().and_then(|n| n.strip_prefix(&prefix)) else {
            continue;
        };
        let pid = rest
            .strip_prefix("tmp-")
            .or_else(|| rest.strip_prefix("old-"))
            .and_then(|r| r.split_once('-'))
            .and_then(|(pid, n)| n.parse::<u64>().ok().and(pid.parse::<u32>().ok()));
        if pid.is_some_and(|pid| !process_alive(pid, &entry)) {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

/// Whether the process `pid` may still be writing: on Linux, whether /proc/PID exists;
/// elsewhere, whether the leftover is younger than a day.
fn process_alive(pid: u32, entry: &std::fs::DirEntry) -> bool {
    if pid == std::process::id() {
        return true;
    }
    if Path::new("/proc/self").exists() {
        return Path::new("/proc").join(pid.to_string()).exists();
    }
    let stale = entry
        .metadata()
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.elapsed().ok())
        .is_some_and(|age| age.as_secs() >= 86_400);
    !stale
}

/// The test-only hook `KRARUP_TEST_WRITE_PAUSE=STEP[,no_exchange][,seconds=N]`, read once: at
/// STEP (`folder`: the new folder made; `file`: its first file written; `files`: all written;
/// `moved`: the earlier set moved aside, without an exchange; `swapped`: the new set in place,
/// the earlier one not yet removed) the writer says so on stderr and sleeps N seconds (120),
/// for a test to kill it there; `no_exchange` takes the path of systems that cannot exchange
/// two folders atomically.
struct TestHook {
    pause: Option<String>,
    no_exchange: bool,
    seconds: u64,
}

fn test_hook() -> &'static TestHook {
    static HOOK: OnceLock<TestHook> = OnceLock::new();
    HOOK.get_or_init(|| {
        let value = std::env::var("KRARUP_TEST_WRITE_PAUSE").unwrap_or_default();
        let mut parts = value.split(',');
        let pause = parts.next().filter(|s| !s.is_empty()).map(str::to_string);
        let mut hook = TestHook {
            pause,
            no_exchange: false,
            seconds: 120,
        };
        for part in parts {
            if part == "no_exchange" {
                hook.no_exchange = true;
            } else if let Some(n) = part.strip_prefix("seconds=").and_then(|n| n.parse().ok()) {
                hook.seconds = n;
            }
        }
        hook
    })
}

fn test_pause(step: &str) {
    let hook = test_hook();
    if hook.pause.as_deref() == Some(step) {
        eprintln!("krarup-test: write paused at {step}");
        std::thread::sleep(std::time::Duration::from_secs(hook.seconds));
    }
}

/// Swap the folders `a` and `b` in one step (Linux `renameat2(RENAME_EXCHANGE)`); Ok(false)
/// where the system or file system cannot.
#[cfg(target_os = "linux")]
fn exchange(a: &Path, b: &Path) -> std::io::Result<bool> {
    use std::os::unix::ffi::OsStrExt;
    if test_hook().no_exchange {
        return Ok(false);
    }
    let c = |p: &Path| {
        std::ffi::CString::new(p.as_os_str().as_bytes())
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))
    };
    let (a, b) = (c(a)?, c(b)?);
    // SAFETY: two valid NUL-terminated paths; the kernel reads them and keeps no pointer.
    let r = unsafe {
        libc::syscall(
            libc::SYS_renameat2,
            libc::AT_FDCWD,
            a.as_ptr(),
            libc::AT_FDCWD,
            b.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if r == 0 {
        return Ok(true);
    }
    let e = std::io::Error::last_os_error();
    match e.raw_os_error() {
        Some(libc::EINVAL | libc::ENOSYS | libc::EOPNOTSUPP) => Ok(false),
        _ => Err(e),
    }
}

#[cfg(not(target_os = "linux"))]
fn exchange(_: &Path, _: &Path) -> std::io::Result<bool> {
    Ok(false)
}

/// Flush a folder's entries to disk; where folders cannot be opened for that, nothing.
fn sync_dir(dir: &Path) {
    if let Ok(f) = std::fs::File::open(dir) {
        let _ = f.sync_all();
    }
}

/// Write the folder `dir` (checked into `target` by [`check_target`]) whole or not at all:
/// every file into a new sibling `.NAME.krarup-tmp-PID-N`, flushed to disk, then swapped in
/// with one rename, so that a reader sees the earlier run's complete set or this one's, never
/// a mix, and `dir` holds exactly `files` afterwards. Leftovers of killed writers go first.
pub(crate) fn write_target<C: AsRef<[u8]> + Sync>(
    dir: &Path,
    target: &Target,
    files: &[(&str, C)],
    argument: &str,
) -> Result<Vec<PathBuf>, String> {
    remove_leftovers(target);
    let tmp = new_sibling(target, "tmp", argument)?;
    test_pause("folder");
    let written = files
        .par_iter()
        .enumerate()
        .try_for_each(|(k, (name, content))| {
            let path = tmp.join(name);
            let write = || -> std::io::Result<()> {
                let mut f = std::fs::File::create(&path)?;
                std::io::Write::write_all(&mut f, content.as_ref())?;
                f.sync_data()
            };
            write().map_err(|e| format!("cannot write {}: {e}", path.display()))?;
            if k == 0 {
                test_pause("file");
            }
            Ok::<(), String>(())
        });
    if let Err(e) = written {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    sync_dir(&tmp);
    test_pause("files");
    if let Err(e) = swap(&tmp, target) {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    sync_dir(&target.parent);
    Ok(files.iter().map(|(name, _)| dir.join(name)).collect())
}

/// Put the complete folder `tmp` in the place of `target` and remove the earlier set.
fn swap(tmp: &Path, target: &Target) -> Result<(), String> {
    let full = target.path();
    let failed =
        |e: std::io::Error| format!("cannot put the results in place at {}: {e}", full.display());
    if target.existing.is_none() {
        return std::fs::rename(tmp, &full).map_err(failed);
    }
    if exchange(tmp, &full).map_err(failed)? {
        // `tmp` now holds the earlier set.
        test_pause("swapped");
        let _ = std::fs::remove_dir_all(tmp);
        return Ok(());
    }
    // Without an exchange: a reader may find no folder for an instant, never a mix.
    let old = (0..)
        .map(|n| target.sibling("old", n))
        .find(|p| p.symlink_metadata().is_err())
        .unwrap_or_else(|| target.sibling("old", u64::MAX));
    std::fs::rename(&full, &old).map_err(failed)?;
    test_pause("moved");
    if let Err(e) = std::fs::rename(tmp, &full) {
        let _ = std::fs::rename(&old, &full);
        return Err(failed(e));
    }
    test_pause("swapped");
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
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

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("krarup-results-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn write(dir: &Path, files: &[(&str, &str)]) -> Result<Vec<PathBuf>, String> {
        let target = check_target(dir, &[], "--out")?;
        write_target(dir, &target, files, "--out")
    }

    fn names(dir: &Path) -> Vec<String> {
        let mut n: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        n.sort();
        n
    }

    #[test]
    fn a_rewrite_holds_exactly_the_new_files_and_no_leftover() {
        let base = scratch("rewrite");
        let out = base.join("out");
        write(&out, &[("summary.json", "{1}"), ("cameras.csv", "c")]).unwrap();
        let dead = base.join(".out.krarup-tmp-4294967-0");
        std::fs::create_dir(&dead).unwrap();
        let written = write(&out, &[("summary.json", "{2}"), ("points.csv", "p")]).unwrap();
        assert_eq!(
            written,
            vec![out.join("summary.json"), out.join("points.csv")]
        );
        assert_eq!(names(&out), ["points.csv", "summary.json"]);
        assert_eq!(
            std::fs::read_to_string(out.join("summary.json")).unwrap(),
            "{2}"
        );
        assert_eq!(names(&base), ["out"]);
        let _ = std::fs::remove_dir_all(&base);
    }

    #[test]
    fn what_krarup_did_not_write_is_refused_and_kept() {
        let base = scratch("refuse");
        let file = base.join("file");
        std::fs::write(&file, "mine").unwrap();
        let e = write(&file, &[("summary.json", "{}")]).unwrap_err();
        assert!(e.contains("exists and is not a folder"), "{e}");
        let mine = base.join("mine");
        std::fs::create_dir(&mine).unwrap();
        std::fs::write(mine.join("summary.json"), "{}").unwrap();
        std::fs::write(mine.join("notes.txt"), "keep").unwrap();
        let e = write(&mine, &[("summary.json", "{}")]).unwrap_err();
        assert!(e.contains("it holds notes.txt"), "{e}");
        assert_eq!(names(&mine), ["notes.txt", "summary.json"]);
        let e = write(&base.join("no/out"), &[("summary.json", "{}")]).unwrap_err();
        assert!(e.contains("does not exist"), "{e}");
        let e = write(Path::new(""), &[("summary.json", "{}")]).unwrap_err();
        assert_eq!(e, "--out is empty: name a folder or file to write");
        assert_eq!(names(&base), ["file", "mine"]);
        let _ = std::fs::remove_dir_all(&base);
    }

    #[test]
    fn numbers_are_written_as_rusts_display_writes_them() {
        let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
        let mut values = vec![
            0.0,
            -0.0,
            1.0,
            -1.0,
            0.1,
            1e-7,
            1.5e-300,
            1e16,
            1.2345e22,
            123456.0,
            5e-324,
            f64::MAX,
            f64::MIN_POSITIVE,
            0.3,
            2.0f64.powi(60),
            1e15 + 0.3,
            1e23,
        ];
        for k in 0..4096 {
            // values with few binary digits after the point: where halfway ties live
            values.push(1e15 + k as f64 / 8.0);
            values.push(2f64.powi(52) + k as f64 / 2.0);
            values.push(123456789012345.0 + k as f64 / 64.0);
            values.push(-(9e15 + k as f64 / 4.0));
        }
        for _ in 0..200_000 {
            // xorshift: every bit pattern, so every exponent and digit count
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            values.push(f64::from_bits(x));
            values.push((x >> 11) as f64 / (1u64 << 53) as f64 * 1e4 - 5e3);
        }
        for v in values {
            let mut s = String::new();
            put_num(&mut s, v);
            let expected = if v.is_finite() {
                format!("{v}")
            } else {
                String::new()
            };
            assert_eq!(s, expected, "{v:e}");
        }
    }

    #[test]
    fn result_file_names() {
        assert!(is_result_file("cameras.csv") && is_result_file(".points.csv.tmp-42"));
        assert!(!is_result_file("notes.txt") && !is_result_file(".points.csv.tmp-x"));
        assert!(!is_result_file(".project.toml.tmp-42"));
    }
}
