//! The photogrammetric project: project.toml and its CSV tables (docs/format.md).

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use super::table::{read_regular, InputError, Table};
use crate::geometry::{Calibration, FrameCamera, PARAMETERS, PARAMETER_NAMES};
use crate::problem::{
    forward_intersection, Block, Camera, CameraId, ControlPoint, Estimated, GnssCentre, Image,
    ImageId, ImageObservation, Point, PointId,
};
use crate::robust::Options;

/// The unit of omega, phi, kappa in the project's files.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AngleUnit {
    /// 400 per turn.
    Gon,
    /// 360 per turn.
    Deg,
    /// Radians.
    Rad,
}

impl AngleUnit {
    /// Radians per unit.
    pub fn to_radians(self) -> f64 {
        match self {
            AngleUnit::Gon => std::f64::consts::PI / 200.0,
            AngleUnit::Deg => std::f64::consts::PI / 180.0,
            AngleUnit::Rad => 1.0,
        }
    }

    /// The name used in project.toml.
    pub fn name(self) -> &'static str {
        match self {
            AngleUnit::Gon => "gon",
            AngleUnit::Deg => "deg",
            AngleUnit::Rad => "rad",
        }
    }
}

/// A project read from disk: the block, its units and the options of project.toml.
#[derive(Debug, Clone)]
pub struct Project {
    /// Free-text name.
    pub name: String,
    /// The project.toml that was read.
    pub path: PathBuf,
    /// Every input file (never overwritten by results).
    pub inputs: Vec<PathBuf>,
    /// Angle unit of the files.
    pub angle_unit: AngleUnit,
    /// Image unit (mm, um, px).
    pub image_unit: String,
    /// The block with approximate values.
    pub block: Block,
    /// Options from `[adjustment]` over the defaults.
    pub options: Options,
    /// Things worth telling the user that do not stop the adjustment.
    pub warnings: Vec<String>,
}

fn toml_line(text: &str, span: Option<std::ops::Range<usize>>) -> Option<usize> {
    span.map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1)
}

/// The line of `key`, a dotted path such as `camera[1].id` or `files.images`.
fn key_line(text: &str, key: &str) -> Option<usize> {
    let (section, camera, name) = match key.split_once('.') {
        Some((head, name)) => match head
            .strip_prefix("camera[")
            .and_then(|r| r.strip_suffix(']'))
        {
            Some(k) => ("[[camera]]".to_string(), k.parse::<usize>().ok(), name),
            None => (format!("[{head}]"), None, name),
        },
        None => (String::new(), None, key),
    };
    let mut in_section = section.is_empty();
    let mut cameras_seen = 0;
    for (i, l) in text.lines().enumerate() {
        let t = l.trim();
        if t.starts_with('[') {
            in_section = t == section && camera.is_none_or(|k| k == cameras_seen);
            if t == "[[camera]]" {
                cameras_seen += 1;
            }
            continue;
        }
        if in_section
            && t.strip_prefix(name)
                .is_some_and(|rest| rest.trim_start().starts_with('='))
        {
            return Some(i + 1);
        }
    }
    None
}

struct Toml<'a> {
    path: &'a Path,
    text: &'a str,
}

impl Toml<'_> {
    fn err(&self, key: &str, message: impl Into<String>) -> InputError {
        InputError::new(self.path, key_line(self.text, key), Some(key), message)
    }

    fn number(
        &self,
        table: &toml::Table,
        key: &str,
        full: &str,
    ) -> Result<Option<f64>, InputError> {
        match table.get(key) {
            None => Ok(None),
            Some(toml::Value::Float(f)) if f.is_finite() => Ok(Some(*f)),
            Some(toml::Value::Integer(i)) => Ok(Some(*i as f64)),
            Some(v) => Err(self.err(full, format!("expected a finite number, got {v}"))),
        }
    }

    fn positive(
        &self,
        table: &toml::Table,
        key: &str,
        full: &str,
    ) -> Result<Option<f64>, InputError> {
        match self.number(table, key, full)? {
            Some(v) if v <= 0.0 => Err(self.err(full, format!("must be positive, got {v}"))),
            other => Ok(other),
        }
    }

    fn string<'t>(
        &self,
        table: &'t toml::Table,
        key: &str,
        full: &str,
    ) -> Result<Option<&'t str>, InputError> {
        match table.get(key) {
            None => Ok(None),
            Some(toml::Value::String(s)) => Ok(Some(s)),
            Some(v) => Err(self.err(full, format!("expected a string, got {v}"))),
        }
    }

    fn only_keys(
        &self,
        table: &toml::Table,
        allowed: &[&str],
        prefix: &str,
    ) -> Result<(), InputError> {
        for key in table.keys() {
            if !allowed.contains(&key.as_str()) {
                let full = if prefix.is_empty() {
                    key.clone()
                } else {
                    format!("{prefix}.{key}")
                };
                return Err(self.err(
                    &full,
                    format!("unknown key (known here: {})", allowed.join(", ")),
                ));
            }
        }
        Ok(())
    }
}

/// Index of the first of Ebner's parameters in [`PARAMETER_NAMES`].
const EBNER: usize = 10;

/// The additional parameters of a `[[camera]]` table and its `estimate` / `sigmas` keys.
fn read_calibration(
    t: &Toml<'_>,
    c: &toml::Table,
    prefix: &str,
    model: FrameCamera,
) -> Result<(Calibration, Vec<Estimated>), InputError> {
    let mut cal = Calibration::new(model);
    for (k, name) in PARAMETER_NAMES.iter().enumerate().take(EBNER).skip(3) {
        if let Some(v) = t.number(c, name, &format!("{prefix}.{name}"))? {
            cal.values[k] = v;
        }
    }
    let ebner_key = format!("{prefix}.ebner");
    match c.get("ebner") {
        None => {}
        Some(toml::Value::Array(a)) if a.len() == 12 => {
            for (i, v) in a.iter().enumerate() {
                cal.values[EBNER + i] = match v {
                    toml::Value::Float(f) if f.is_finite() => *f,
                    toml::Value::Integer(n) => *n as f64,
                    _ => return Err(t.err(&ebner_key, "expected 12 numbers")),
                };
            }
        }
        Some(_) => return Err(t.err(&ebner_key, "expected a list of 12 numbers (E1 ... E12)")),
    }
    let base = t.positive(c, "ebner_base", &format!("{prefix}.ebner_base"))?;
    let estimate_key = format!("{prefix}.estimate");
    let mut free: Vec<usize> = Vec::new();
    match c.get("estimate") {
        None => {}
        Some(toml::Value::Array(a)) => {
            for v in a {
                let toml::Value::String(name) = v else {
                    return Err(t.err(&estimate_key, "expected a list of parameter names"));
                };
                let indices: Vec<usize> = match name.as_str() {
                    "principal_point" => vec![1, 2],
                    "ebner" => (EBNER..PARAMETERS).collect(),
                    other => match PARAMETER_NAMES.iter().position(|n| *n == other) {
                        Some(k) => vec![k],
                        None => {
                            return Err(t.err(
                                &estimate_key,
                                format!(
                                    "unknown camera parameter '{other}' (known: {}, principal_point, ebner)",
                                    PARAMETER_NAMES.join(", ")
                                ),
                            ))
                        }
                    },
                };
                for k in indices {
                    if free.contains(&k) {
                        return Err(t.err(
                            &estimate_key,
                            format!("'{}' is named twice", PARAMETER_NAMES[k]),
                        ));
                    }
                    free.push(k);
                }
            }
        }
        Some(_) => return Err(t.err(&estimate_key, "expected a list of parameter names")),
    }
    free.sort_unstable();
    let uses_ebner =
        free.iter().any(|&k| k >= EBNER) || cal.values[EBNER..].iter().any(|&v| v != 0.0);
    match base {
        Some(b) => cal.ebner_base = b,
        None if uses_ebner => {
            return Err(t.err(
                &format!("{prefix}.ebner_base"),
                "Ebner's parameters need ebner_base, the grid spacing b in image units",
            ))
        }
        None => {}
    }
    let sigmas_key = format!("{prefix}.sigmas");
    let mut estimate: Vec<Estimated> = free
        .iter()
        .map(|&index| Estimated { index, sigma: None })
        .collect();
    match c.get("sigmas") {
        None => {}
        Some(toml::Value::Table(table)) => {
            for (name, v) in table {
                let sigma = match v {
                    toml::Value::Float(f) if f.is_finite() && *f > 0.0 => *f,
                    toml::Value::Integer(n) if *n > 0 => *n as f64,
                    _ => {
                        return Err(t.err(
                            &sigmas_key,
                            format!("sigma of '{name}' must be a positive number"),
                        ))
                    }
                };
                let Some(e) = estimate
                    .iter_mut()
                    .find(|e| PARAMETER_NAMES[e.index] == name.as_str())
                else {
                    return Err(t.err(
                        &sigmas_key,
                        format!("'{name}' has a sigma but is not in estimate"),
                    ));
                };
                e.sigma = Some(sigma);
            }
        }
        Some(_) => return Err(t.err(&sigmas_key, "expected a table such as { K1 = 1e-6 }")),
    }
    Ok((cal, estimate))
}

/// An approximate orientation of image `k` by resection (closed form: the DLT or a 2D
/// similarity) from the points it observes whose coordinates are known (full control, check
/// points, points.csv).
#[allow(clippy::too_many_arguments)]
fn resection_approximation(
    k: usize,
    images: &[Image],
    cameras: &[Camera],
    points: &[Point],
    observations: &[ImageObservation],
    control: &[ControlPoint],
    known: &HashSet<usize>,
) -> Result<[f64; 6], String> {
    let mut coords: HashMap<usize, [f64; 3]> = known.iter().map(|&i| (i, points[i].xyz)).collect();
    for c in control {
        if c.xyz.iter().all(|v| v.is_finite()) {
            coords.entry(c.point.0 as usize).or_insert(c.xyz);
        }
    }
    let pairs: Vec<([f64; 3], [f64; 2])> = observations
        .iter()
        .filter(|o| o.image.0 as usize == k)
        .filter_map(|o| coords.get(&(o.point.0 as usize)).map(|x| (*x, o.xy)))
        .collect();
    let camera = cameras[images[k].camera.0 as usize].model;
    crate::orient::closed_form_start(&camera, &pairs)
        .map(|(eo, _)| eo)
        .map_err(|e| {
            format!(
                "image '{}' has no approximate orientation and resection from the {} points of known coordinates it observes failed: {e}",
                images[k].name,
                pairs.len()
            )
        })
}

/// Read a project: `path` is project.toml or the folder holding it.
/// Bad files give [`crate::Error::Input`]; a block that cannot be adjusted (no datum, a point
/// that neither rays nor control fix) gives [`crate::Error::Block`].
pub fn read_project(path: &Path) -> Result<Project, crate::Error> {
    let mut project = read_files(path)?;
    let in_project = |error| crate::Error::Geometry {
        file: project_file(path),
        error,
    };
    let datum = project.options.datum == crate::robust::DatumChoice::Control;
    project
        .block
        .check_geometry_with(datum)
        .map_err(in_project)?;
    approximate_points(&mut project.block).map_err(in_project)?;
    Ok(project)
}

/// Read a project's files without the block checks of [`read_project`] (datum, determined
/// points): for the orientations, which use parts of a block.
pub fn read_project_files(path: &Path) -> Result<Project, InputError> {
    read_files(path)
}

fn project_file(path: &Path) -> PathBuf {
    if path.is_dir() {
        path.join("project.toml")
    } else {
        path.to_path_buf()
    }
}

fn read_files(path: &Path) -> Result<Project, InputError> {
    let toml_path = if path.is_dir() {
        path.join("project.toml")
    } else {
        path.to_path_buf()
    };
    if path.is_dir() && !toml_path.exists() {
        // A folder with some of a COLMAP model's files is taken as a COLMAP model: say which
        // of its files is missing rather than that project.toml is.
        if let Some(e) = super::colmap::incomplete_model(path) {
            return Err(e);
        }
    }
    let text = read_regular(&toml_path, "the project file")?;
    let root: toml::Table = text.parse().map_err(|e: toml::de::Error| {
        InputError::new(
            &toml_path,
            toml_line(&text, e.span()),
            None,
            e.message().to_string(),
        )
    })?;
    let t = Toml {
        path: &toml_path,
        text: &text,
    };
    t.only_keys(
        &root,
        &[
            "name",
            "angle_unit",
            "image_unit",
            "sigma_image",
            "flying_height",
            "sigma_control_xy",
            "sigma_gnss",
            "sigma_control_z",
            "files",
            "camera",
            "adjustment",
        ],
        "",
    )?;
    let dir = toml_path
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_default();
    let name = t.string(&root, "name", "name")?.unwrap_or("").to_string();
    let angle_unit = match t
        .string(&root, "angle_unit", "angle_unit")?
        .unwrap_or("gon")
    {
        "gon" => AngleUnit::Gon,
        "deg" => AngleUnit::Deg,
        "rad" => AngleUnit::Rad,
        other => {
            return Err(t.err(
                "angle_unit",
                format!("'{other}' is not one of gon, deg, rad"),
            ))
        }
    };
    let image_unit = t
        .string(&root, "image_unit", "image_unit")?
        .unwrap_or("mm")
        .to_string();
    if !["mm", "um", "px"].contains(&image_unit.as_str()) {
        return Err(t.err(
            "image_unit",
            format!("'{image_unit}' is not one of mm, um, px"),
        ));
    }
    let sigma_image = t
        .positive(&root, "sigma_image", "sigma_image")?
        .ok_or_else(|| {
            t.err(
                "sigma_image",
                "the a priori sigma of an image coordinate is required",
            )
        })?;
    let flying_height = t.positive(&root, "flying_height", "flying_height")?;
    let sigma_control_xy = t.positive(&root, "sigma_control_xy", "sigma_control_xy")?;
    let sigma_control_z = t.positive(&root, "sigma_control_z", "sigma_control_z")?;
    let sigma_gnss = t.positive(&root, "sigma_gnss", "sigma_gnss")?;

    let files = match root.get("files") {
        Some(toml::Value::Table(f)) => f.clone(),
        Some(_) => return Err(t.err("files", "expected a table [files]")),
        None => {
            return Err(InputError::new(
                &toml_path,
                None,
                Some("files"),
                "the table [files] is missing",
            ))
        }
    };
    t.only_keys(
        &files,
        &["images", "observations", "control", "points", "gnss"],
        "files",
    )?;
    let file = |key: &str, required: bool| -> Result<Option<PathBuf>, InputError> {
        match t.string(&files, key, &format!("files.{key}"))? {
            Some(p) => Ok(Some(dir.join(p))),
            None if required => Err(t.err(&format!("files.{key}"), "this file is required")),
            None => Ok(None),
        }
    };
    let images_path = file("images", true)?.unwrap_or_default();
    let observations_path = file("observations", true)?.unwrap_or_default();
    let control_path = file("control", false)?;
    let points_path = file("points", false)?;
    let gnss_path = file("gnss", false)?;

    // Cameras.
    let mut cameras = Vec::new();
    let mut camera_ids = HashMap::new();
    match root.get("camera") {
        Some(toml::Value::Array(list)) => {
            for (k, entry) in list.iter().enumerate() {
                let prefix = format!("camera[{k}]");
                let toml::Value::Table(c) = entry else {
                    return Err(t.err("camera", "expected [[camera]] tables"));
                };
                let mut allowed = vec![
                    "id",
                    "principal_distance",
                    "principal_point",
                    "ebner",
                    "ebner_base",
                    "estimate",
                    "sigmas",
                ];
                allowed.extend_from_slice(&PARAMETER_NAMES[3..EBNER]);
                t.only_keys(c, &allowed, &prefix)?;
                let id = t
                    .string(c, "id", &format!("{prefix}.id"))?
                    .filter(|s| !s.is_empty())
                    .ok_or_else(|| {
                        t.err(&format!("{prefix}.id"), "the camera needs a non-empty id")
                    })?;
                let pd = t
                    .positive(
                        c,
                        "principal_distance",
                        &format!("{prefix}.principal_distance"),
                    )?
                    .ok_or_else(|| t.err(&format!("{prefix}.principal_distance"), "required"))?;
                let pp = match c.get("principal_point") {
                    None => [0.0, 0.0],
                    Some(toml::Value::Array(a)) if a.len() == 2 => {
                        let mut pp = [0.0; 2];
                        for (i, v) in a.iter().enumerate() {
                            pp[i] = match v {
                                toml::Value::Float(f) if f.is_finite() => *f,
                                toml::Value::Integer(n) => *n as f64,
                                _ => {
                                    return Err(t.err(
                                        &format!("{prefix}.principal_point"),
                                        "expected two numbers",
                                    ))
                                }
                            };
                        }
                        pp
                    }
                    Some(_) => {
                        return Err(t.err(&format!("{prefix}.principal_point"), "expected [x0, y0]"))
                    }
                };
                if camera_ids
                    .insert(id.to_string(), CameraId(cameras.len() as u32))
                    .is_some()
                {
                    return Err(t.err(
                        &format!("{prefix}.id"),
                        format!("duplicate camera id '{id}'"),
                    ));
                }
                let model = FrameCamera {
                    principal_distance: pd,
                    x0: pp[0],
                    y0: pp[1],
                };
                let (calibration, estimate) = read_calibration(&t, c, &prefix, model)?;
                cameras.push(Camera {
                    name: id.to_string(),
                    model,
                    calibration,
                    estimate,
                });
            }
        }
        Some(_) => return Err(t.err("camera", "expected [[camera]] tables")),
        None => {
            return Err(InputError::new(
                &toml_path,
                None,
                Some("camera"),
                "no [[camera]] is defined",
            ))
        }
    }

    // Options.
    let mut options = Options::default();
    if let Some(adj) = root.get("adjustment") {
        let toml::Value::Table(adj) = adj else {
            return Err(t.err("adjustment", "expected a table [adjustment]"));
        };
        for (key, value) in adj {
            let text_value = match value {
                toml::Value::String(s) => s.clone(),
                toml::Value::Float(f) => f.to_string(),
                toml::Value::Integer(i) => i.to_string(),
                toml::Value::Boolean(b) => b.to_string(),
                other => {
                    return Err(t.err(
                        &format!("adjustment.{key}"),
                        format!("unsupported value {other}"),
                    ))
                }
            };
            options
                .set(key, &text_value)
                .map_err(|e| t.err(&format!("adjustment.{key}"), e))?;
        }
        options
            .validate()
            .map_err(|e| InputError::new(&toml_path, None, Some("adjustment"), e))?;
    }

    // Images.
    let table = Table::read(
        &images_path,
        &["image", "camera", "X0", "Y0", "Z0", "omega", "phi", "kappa"],
    )?;
    let mut column_warnings = table.near_misses(&[
        "image", "camera", "X0", "Y0", "Z0", "omega", "phi", "kappa", "fixed",
    ]);
    let to_rad = angle_unit.to_radians();
    let mut images = Vec::new();
    let mut image_ids = HashMap::new();
    // Images without an approximate orientation (all six cells empty): resection later.
    let mut unoriented: Vec<(usize, InputError)> = Vec::new();
    for row in table.rows() {
        let id = row.id("image")?;
        let cam = row.id("camera")?;
        let camera = *camera_ids.get(&cam).ok_or_else(|| {
            row.fail(
                "camera",
                format!("unknown camera '{cam}' (not in project.toml)"),
            )
        })?;
        let mut o = [0.0; 6];
        let columns = ["X0", "Y0", "Z0", "omega", "phi", "kappa"];
        let mut given = 0;
        for col in columns {
            given += usize::from(row.optional_number(col)?.is_some());
        }
        if given == 0 {
            unoriented.push((images.len(), row.fail("X0", "")));
        } else {
            for (k, col) in columns.iter().enumerate() {
                o[k] = row.number(col)? * if k >= 3 { to_rad } else { 1.0 };
            }
        }
        let fixed = row.flag("fixed")?;
        if image_ids
            .insert(id.clone(), ImageId(images.len() as u32))
            .is_some()
        {
            return Err(row.fail("image", format!("duplicate image id '{id}'")));
        }
        images.push(Image {
            name: id,
            camera,
            orientation: o,
            fixed,
        });
    }
    if images.is_empty() {
        return Err(InputError::new(
            &images_path,
            None,
            None,
            "the table has no images",
        ));
    }

    // Object points appear in observations, control and points.csv.
    let mut points: Vec<Point> = Vec::new();
    let mut known: HashSet<usize> = HashSet::new();
    let mut point_ids: HashMap<String, PointId> = HashMap::new();
    let mut point_id = |name: &str, points: &mut Vec<Point>| -> PointId {
        *point_ids.entry(name.to_string()).or_insert_with(|| {
            points.push(Point {
                name: name.to_string(),
                xyz: [f64::NAN; 3],
            });
            PointId(points.len() as u32 - 1)
        })
    };

    let table = Table::read(&observations_path, &["image", "point", "x", "y"])?;
    let mut observations = Vec::new();
    let mut seen = HashSet::new();
    for row in table.rows() {
        let im = row.id("image")?;
        let image = *image_ids.get(&im).ok_or_else(|| {
            row.fail(
                "image",
                format!("unknown image '{im}' (not in {})", images_path.display()),
            )
        })?;
        let pname = row.id("point")?;
        let point = point_id(&pname, &mut points);
        let xy = [row.number("x")?, row.number("y")?];
        let sigma = row.optional_sigma("sigma")?.unwrap_or(sigma_image);
        if !seen.insert((image, point)) {
            return Err(row.fail(
                "point",
                format!("point '{pname}' is measured twice in image '{im}'"),
            ));
        }
        observations.push(ImageObservation {
            image,
            point,
            xy,
            sigma,
        });
    }

    let mut control = Vec::new();
    let mut inputs = vec![
        toml_path.clone(),
        images_path.clone(),
        observations_path.clone(),
    ];
    if let Some(cp) = &control_path {
        inputs.push(cp.clone());
        let table = Table::read(cp, &["point", "X", "Y", "Z"])?;
        column_warnings
            .extend(table.near_misses(&["point", "X", "Y", "Z", "sigma_xy", "sigma_z", "check"]));
        let mut seen = HashSet::new();
        for row in table.rows() {
            let pname = row.id("point")?;
            let check = row.flag("check")?;
            let xy_col = table.has("sigma_xy");
            let z_col = table.has("sigma_z");
            let sigma_xy = if xy_col {
                row.optional_sigma("sigma_xy")?
            } else if check {
                None
            } else {
                Some(sigma_control_xy.ok_or_else(|| {
                    row.fail(
                        "sigma_xy",
                        "control.csv has no column sigma_xy and project.toml no sigma_control_xy",
                    )
                })?)
            };
            let sigma_z = if z_col {
                row.optional_sigma("sigma_z")?
            } else if check {
                None
            } else {
                Some(sigma_control_z.ok_or_else(|| {
                    row.fail(
                        "sigma_z",
                        "control.csv has no column sigma_z and project.toml no sigma_control_z",
                    )
                })?)
            };
            let x = row.optional_number("X")?;
            let y = row.optional_number("Y")?;
            let z = row.optional_number("Z")?;
            let need = |v: Option<f64>, col: &str, used: bool| -> Result<f64, InputError> {
                match v {
                    Some(v) => Ok(v),
                    None if !used => Ok(f64::NAN),
                    None => Err(row.fail(col, "the value is empty")),
                }
            };
            let xyz = [
                need(x, "X", sigma_xy.is_some() || check)?,
                need(y, "Y", sigma_xy.is_some() || check)?,
                need(z, "Z", sigma_z.is_some() || check)?,
            ];
            if !check && sigma_xy.is_none() && sigma_z.is_none() {
                return Err(row.fail("sigma_xy", format!("control point '{pname}' has neither sigma_xy nor sigma_z: nothing is observed")));
            }
            if !seen.insert(pname.clone()) {
                return Err(row.fail("point", format!("duplicate control point '{pname}'")));
            }
            let point = point_id(&pname, &mut points);
            control.push(ControlPoint {
                point,
                xyz,
                sigma_xy: if check { None } else { sigma_xy },
                sigma_z: if check { None } else { sigma_z },
                check,
            });
        }
    }
    let mut gnss = Vec::new();
    if let Some(gp) = &gnss_path {
        inputs.push(gp.clone());
        let table = Table::read(gp, &["image", "X", "Y", "Z"])?;
        let mut seen = HashSet::new();
        for row in table.rows() {
            let name = row.id("image")?;
            let image = *image_ids.get(&name).ok_or_else(|| {
                row.fail(
                    "image",
                    format!("unknown image '{name}' (not in images.csv)"),
                )
            })?;
            let xyz = [row.number("X")?, row.number("Y")?, row.number("Z")?];
            let sigma = match row.optional_sigma("sigma")? {
                Some(s) => s,
                None => sigma_gnss.ok_or_else(|| {
                    row.fail(
                        "sigma",
                        "gnss.csv gives no sigma here and project.toml no sigma_gnss",
                    )
                })?,
            };
            if !seen.insert(name.clone()) {
                return Err(row.fail(
                    "image",
                    format!("duplicate projection centre of image '{name}'"),
                ));
            }
            gnss.push(GnssCentre { image, xyz, sigma });
        }
    }
    if let Some(pp) = &points_path {
        inputs.push(pp.clone());
        let table = Table::read(pp, &["point", "X", "Y", "Z"])?;
        let mut seen = HashSet::new();
        for row in table.rows() {
            let pname = row.id("point")?;
            let xyz = [row.number("X")?, row.number("Y")?, row.number("Z")?];
            if !seen.insert(pname.clone()) {
                return Err(row.fail("point", format!("duplicate point '{pname}'")));
            }
            let id = point_id(&pname, &mut points);
            points[id.0 as usize].xyz = xyz;
            known.insert(id.0 as usize);
        }
    }

    for (k, template) in unoriented {
        images[k].orientation = resection_approximation(
            k,
            &images,
            &cameras,
            &points,
            &observations,
            &control,
            &known,
        )
        .map_err(|message| InputError {
            message,
            ..template
        })?;
    }
    let block = Block {
        cameras,
        images,
        points,
        observations,
        control,
        gnss,
        sigma_ref: sigma_image,
        flying_height,
    };
    let mut warnings = column_warnings;
    let rays = block.rays();
    for c in &block.control {
        if rays[c.point.0 as usize] == 0 {
            let what = if c.check {
                "check point"
            } else {
                "control point"
            };
            warnings.push(format!(
                "{what} '{}' is not measured in any image and is not used",
                block.points[c.point.0 as usize].name
            ));
        }
    }
    Ok(Project {
        name,
        path: toml_path,
        inputs,
        angle_unit,
        image_unit,
        block,
        options,
        warnings,
    })
}

/// Give every observed point without approximate coordinates a position: control coordinates
/// where complete, else forward intersection.
fn approximate_points(block: &mut Block) -> Result<(), crate::problem::BlockError> {
    let mut by_point: Vec<Vec<usize>> = vec![Vec::new(); block.points.len()];
    for (k, o) in block.observations.iter().enumerate() {
        by_point[o.point.0 as usize].push(k);
    }
    for c in block.control.iter().filter(|c| !c.check) {
        let p = &mut block.points[c.point.0 as usize];
        if p.xyz.iter().any(|v| v.is_nan()) && c.xyz.iter().all(|v| v.is_finite()) {
            p.xyz = c.xyz;
        }
    }
    for i in 0..block.points.len() {
        if by_point[i].is_empty() || block.points[i].xyz.iter().all(|v| v.is_finite()) {
            continue;
        }
        match forward_intersection(block, &by_point[i]) {
            Some(x) => block.points[i].xyz = x,
            None if by_point[i].len() < 2 => {
                return Err(crate::problem::BlockError::NoApproximation(
                    block.points[i].name.clone(),
                ));
            }
            None => {
                return Err(crate::problem::BlockError::NoIntersection(
                    block.points[i].name.clone(),
                ))
            }
        }
    }
    Ok(())
}
