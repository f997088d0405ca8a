//! COLMAP sparse models: a folder holding `cameras`, `images` and `points3D`, as text
//! (`.txt`) or binary (`.bin`, little-endian, COLMAP's record layout).
//!
//! Text: `#` lines are comments; `cameras.txt` has one line per camera (`CAMERA_ID MODEL WIDTH
//! HEIGHT PARAMS[]`); `images.txt` two lines per image (`IMAGE_ID QW QX QY QZ TX TY TZ
//! CAMERA_ID NAME`, then `POINTS2D[]` as `X Y POINT3D_ID`, -1 for none); `points3D.txt` one line
//! per point (`POINT3D_ID X Y Z R G B ERROR TRACK[]` as `IMAGE_ID POINT2D_IDX`).
//!
//! Binary: each file starts with a `u64` count; a camera is `u32 id, i32 model_id, u64 width,
//! u64 height, f64 params[]`; an image `u32 id, f64 qvec[4], f64 tvec[3], u32 camera_id`, the
//! name NUL-terminated, `u64 n`, then n times `f64 x, f64 y, u64 point3D_id` (`u64::MAX` for
//! none); a point `u64 id, f64 xyz[3], u8 rgb[3], f64 error, u64 n`, then n times
//! `u32 image_id, u32 point2D_idx`.
//!
//! Errors name the file and the line (text) or the record (binary: counting from 1, with its
//! byte offset) and the field. The pose of an image maps world to camera: P = R(qvec) X + tvec.
//! Supported camera models: SIMPLE_PINHOLE (0), PINHOLE (1), SIMPLE_RADIAL (2), RADIAL (3),
//! OPENCV (4); other models are refused.

use std::collections::{HashMap, HashSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::table::{read_regular, read_regular_bytes, InputError};
use crate::geometry::{CameraModel, Intrinsics, MAX_INTRINSICS};
use crate::robust::Options;

/// Text or binary files.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColmapFormat {
    /// `cameras.txt`, `images.txt`, `points3D.txt`.
    Text,
    /// `cameras.bin`, `images.bin`, `points3D.bin`.
    Binary,
}

impl ColmapFormat {
    /// `text` or `binary`.
    pub fn name(self) -> &'static str {
        match self {
            ColmapFormat::Text => "text",
            ColmapFormat::Binary => "binary",
        }
    }

    fn extension(self) -> &'static str {
        match self {
            ColmapFormat::Text => "txt",
            ColmapFormat::Binary => "bin",
        }
    }

    /// The names of the three files.
    pub fn file_names(self) -> [String; 3] {
        let e = self.extension();
        [
            format!("cameras.{e}"),
            format!("images.{e}"),
            format!("points3D.{e}"),
        ]
    }
}

/// One camera (intrinsics shared by the images that name it).
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapCamera {
    /// COLMAP's camera id.
    pub id: u32,
    /// The camera model.
    pub model: CameraModel,
    /// Image width in pixels.
    pub width: u64,
    /// Image height in pixels.
    pub height: u64,
    /// The model's parameters, in COLMAP's order.
    pub params: Vec<f64>,
}

impl ColmapCamera {
    /// The parameters padded to [`MAX_INTRINSICS`].
    pub fn intrinsics(&self) -> Intrinsics {
        let mut k = [0.0; MAX_INTRINSICS];
        for (a, b) in k.iter_mut().zip(&self.params) {
            *a = *b;
        }
        k
    }
}

/// One 2D point of an image: its coordinates and the 3D point it observes, if any.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColmapPoint2D {
    /// Pixel coordinates.
    pub xy: [f64; 2],
    /// The id of the 3D point (`None`: -1 in text, `u64::MAX` in binary).
    pub point3d: Option<u64>,
}

/// One registered image.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapImage {
    /// COLMAP's image id.
    pub id: u32,
    /// Rotation world to camera as a quaternion (w, x, y, z).
    pub qvec: [f64; 4],
    /// Translation: P = R X + t.
    pub tvec: [f64; 3],
    /// The camera's id.
    pub camera_id: u32,
    /// The image file name.
    pub name: String,
    /// The 2D points, in file order (their index is COLMAP's `POINT2D_IDX`).
    pub points2d: Vec<ColmapPoint2D>,
}

/// One 3D point.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapPoint3D {
    /// COLMAP's point id.
    pub id: u64,
    /// Coordinates.
    pub xyz: [f64; 3],
    /// Colour.
    pub rgb: [u8; 3],
    /// Mean reprojection error (pixels) as COLMAP computed it.
    pub error: f64,
    /// The track: (image id, index of the 2D point in that image).
    pub track: Vec<(u32, u32)>,
}

/// A COLMAP sparse model.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapModel {
    /// The folder it was read from.
    pub folder: PathBuf,
    /// The format it was read in (and is exported in).
    pub format: ColmapFormat,
    /// Cameras, in file order.
    pub cameras: Vec<ColmapCamera>,
    /// Images, in file order.
    pub images: Vec<ColmapImage>,
    /// 3D points, in file order.
    pub points: Vec<ColmapPoint3D>,
}

/// One observation of a 3D point: indices into the model's lists.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColmapObservation {
    /// Index of the image in [`ColmapModel::images`].
    pub image: u32,
    /// Index of the 2D point in the image.
    pub point2d: u32,
    /// Index of the 3D point in [`ColmapModel::points`].
    pub point: u32,
    /// Pixel coordinates.
    pub xy: [f64; 2],
}

impl ColmapModel {
    /// The three files of the model (in its format).
    pub fn files(&self) -> Vec<PathBuf> {
        self.format
            .file_names()
            .iter()
            .map(|n| self.folder.join(n))
            .collect()
    }

    /// Index of each camera id in [`ColmapModel::cameras`].
    pub fn camera_index(&self) -> HashMap<u32, usize> {
        self.cameras
            .iter()
            .enumerate()
            .map(|(i, c)| (c.id, i))
            .collect()
    }

    /// The checks the reader makes across the three files (unique ids, references that exist,
    /// tracks that agree with the images' 2D points), for a model built in memory; errors name
    /// the entry (counting from 1) of the list at fault.
    pub fn validate(&self) -> Result<(), InputError> {
        let entries = |n: usize| (1..=n).map(Loc::Entry).collect::<Vec<_>>();
        let locs = Locations {
            cameras: entries(self.cameras.len()),
            images: entries(self.images.len())
                .into_iter()
                .map(|l| (l, l))
                .collect(),
            points: entries(self.points.len()),
        };
        for (c, loc) in self.cameras.iter().zip(&locs.cameras) {
            if c.params.len() != c.model.num_params() {
                return Err(error(
                    &self.files()[0],
                    *loc,
                    "PARAMS",
                    format!(
                        "camera {}: {} has {} parameters, not {}",
                        c.id,
                        c.model,
                        c.model.num_params(),
                        c.params.len()
                    ),
                ));
            }
        }
        for (im, loc) in self.images.iter().zip(&locs.images) {
            check_quaternion(&im.qvec).map_err(|m| error(&self.files()[1], loc.0, "QW", m))?;
        }
        check(self, &self.files(), &locs)
    }

    /// Every 2D point that observes a 3D point, image by image in file order. 2D points whose
    /// 3D point is not in the model are skipped (the reader refuses them).
    pub fn observations(&self) -> Vec<ColmapObservation> {
        let index: HashMap<u64, u32> = self
            .points
            .iter()
            .enumerate()
            .map(|(i, p)| (p.id, i as u32))
            .collect();
        let mut out = Vec::new();
        for (i, im) in self.images.iter().enumerate() {
            for (k, p) in im.points2d.iter().enumerate() {
                if let Some(j) = p.point3d.and_then(|id| index.get(&id)) {
                    out.push(ColmapObservation {
                        image: i as u32,
                        point2d: k as u32,
                        point: *j,
                        xy: p.xy,
                    });
                }
            }
        }
        out
    }
}

/// Where something is in a file.
#[derive(Debug, Clone, Copy)]
enum Loc {
    Line(usize),
    Header,
    /// Record (from 1) and its byte offset.
    Record(usize, usize),
    /// An entry of a model built in memory (from 1).
    Entry(usize),
}

fn error(path: &Path, loc: Loc, field: &str, message: impl Into<String>) -> InputError {
    let message = message.into();
    match loc {
        Loc::Line(l) => InputError::new(path, Some(l), Some(field), message),
        Loc::Header => InputError::new(path, None, Some(field), format!("header: {message}")),
        Loc::Record(r, at) => InputError::new(
            path,
            None,
            Some(field),
            format!("record {r} (byte {at}): {message}"),
        ),
        Loc::Entry(r) => InputError::new(path, None, Some(field), format!("entry {r}: {message}")),
    }
}

/// Where each item of a model was read (for the checks across files).
struct Locations {
    cameras: Vec<Loc>,
    /// The image line and its POINTS2D line (binary: the record, twice).
    images: Vec<(Loc, Loc)>,
    points: Vec<Loc>,
}

fn unsupported_model(id_or_name: &str) -> String {
    let names: Vec<&str> = CameraModel::ALL.iter().map(|m| m.name()).collect();
    format!(
        "the camera model {id_or_name} is not supported (supported: {})",
        names.join(", ")
    )
}

/// COLMAP's names of the models krarup does not support, for messages.
fn other_model_name(id: i32) -> Option<&'static str> {
    Some(match id {
        5 => "OPENCV_FISHEYE",
        6 => "FULL_OPENCV",
        7 => "FOV",
        8 => "SIMPLE_RADIAL_FISHEYE",
        9 => "RADIAL_FISHEYE",
        10 => "THIN_PRISM_FISHEYE",
        11 => "RAD_TAN_THIN_PRISM_FISHEYE",
        _ => return None,
    })
}

/// Read the COLMAP model in `path`: a folder holding `cameras.bin, images.bin, points3D.bin`
/// (read first when all three are there, as COLMAP does) or `cameras.txt, images.txt,
/// points3D.txt`; one of those files names its folder.
pub fn read_colmap(path: &Path) -> Result<ColmapModel, InputError> {
    let folder = if path.is_file() {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let known = [ColmapFormat::Text, ColmapFormat::Binary]
            .iter()
            .any(|f| f.file_names().contains(&name));
        if !known {
            return Err(InputError::new(
                path,
                None,
                None,
                "not a COLMAP model: give the folder that holds cameras, images and points3D (.bin or .txt)",
            ));
        }
        path.parent().unwrap_or(Path::new(".")).to_path_buf()
    } else {
        path.to_path_buf()
    };
    let format = if all_there(&folder, ColmapFormat::Binary) {
        ColmapFormat::Binary
    } else if all_there(&folder, ColmapFormat::Text) {
        ColmapFormat::Text
    } else {
        return Err(incomplete_model(&folder).unwrap_or_else(|| {
            InputError::new(
                &folder,
                None,
                None,
                "no COLMAP model here: expected cameras, images and points3D (.bin or .txt)",
            )
        }));
    };
    let files: Vec<PathBuf> = format.file_names().iter().map(|n| folder.join(n)).collect();
    // Refused unless regular files (a FIFO would block, /dev/zero read without end).
    let raw = |p: &Path| read_regular_bytes(p, "the file");
    let (cameras, images, points, locs) = match format {
        ColmapFormat::Text => {
            let text = |p: &Path| read_regular(p, "the file");
            let (cameras, lc) = read_cameras_text(&files[0], &text(&files[0])?)?;
            let (images, li) = read_images_text(&files[1], &text(&files[1])?)?;
            let (points, lp) = read_points_text(&files[2], &text(&files[2])?)?;
            (
                cameras,
                images,
                points,
                Locations {
                    cameras: lc,
                    images: li,
                    points: lp,
                },
            )
        }
        ColmapFormat::Binary => {
            let (cameras, lc) = read_cameras_binary(&files[0], &raw(&files[0])?)?;
            let (images, li) = read_images_binary(&files[1], &raw(&files[1])?)?;
            let (points, lp) = read_points_binary(&files[2], &raw(&files[2])?)?;
            (
                cameras,
                images,
                points,
                Locations {
                    cameras: lc,
                    images: li,
                    points: lp,
                },
            )
        }
    };
    let model = ColmapModel {
        folder,
        format,
        cameras,
        images,
        points,
    };
    check(&model, &files, &locs)?;
    Ok(model)
}

/// Whether `folder` holds the three files of `format` (something by each name: what is not a
/// regular file is refused when it is read).
fn all_there(folder: &Path, format: ColmapFormat) -> bool {
    format.file_names().iter().all(|n| folder.join(n).exists())
}

/// The error for a folder that holds some of a COLMAP model's files but not all three of one
/// format: the folder is taken as a COLMAP model, and the message says which files are
/// missing. `None` when the folder holds none of them, or a whole model.
pub(crate) fn incomplete_model(folder: &Path) -> Option<InputError> {
    let formats = [ColmapFormat::Binary, ColmapFormat::Text];
    if formats.iter().any(|&f| all_there(folder, f)) {
        return None;
    }
    let held = |f: ColmapFormat| -> Vec<String> {
        f.file_names()
            .into_iter()
            .filter(|n| folder.join(n).exists())
            .collect()
    };
    // The format with more of its files there (binary on a tie, as COLMAP reads it first).
    let format = formats
        .into_iter()
        .max_by_key(|&f| (held(f).len(), f == ColmapFormat::Binary))?;
    let present = held(format);
    if present.is_empty() {
        return None;
    }
    let missing: Vec<String> = format
        .file_names()
        .into_iter()
        .filter(|n| !present.contains(n))
        .collect();
    Some(InputError::new(
        folder,
        None,
        None,
        format!(
            "the folder is taken as a COLMAP model (it holds {}), but it is incomplete: {} missing",
            present.join(", "),
            missing.join(", ")
        ),
    ))
}

/// The checks across the three files: unique ids, references that exist, tracks that agree
/// with the images' 2D points.
fn check(model: &ColmapModel, files: &[PathBuf], locs: &Locations) -> Result<(), InputError> {
    let mut cameras = HashSet::with_capacity(model.cameras.len());
    for (c, loc) in model.cameras.iter().zip(&locs.cameras) {
        if !cameras.insert(c.id) {
            return Err(error(
                &files[0],
                *loc,
                "CAMERA_ID",
                format!("camera {} appears twice", c.id),
            ));
        }
    }
    let mut images = HashMap::with_capacity(model.images.len());
    for (i, (im, loc)) in model.images.iter().zip(&locs.images).enumerate() {
        if images.insert(im.id, i).is_some() {
            return Err(error(
                &files[1],
                loc.0,
                "IMAGE_ID",
                format!("image {} appears twice", im.id),
            ));
        }
        if !cameras.contains(&im.camera_id) {
            return Err(error(
                &files[1],
                loc.0,
                "CAMERA_ID",
                format!(
                    "image {} names camera {}, which is not in {}",
                    im.id,
                    im.camera_id,
                    file_name(&files[0])
                ),
            ));
        }
    }
    let mut points = HashMap::with_capacity(model.points.len());
    for (j, (p, loc)) in model.points.iter().zip(&locs.points).enumerate() {
        if points.insert(p.id, j).is_some() {
            return Err(error(
                &files[2],
                *loc,
                "POINT3D_ID",
                format!("point {} appears twice", p.id),
            ));
        }
    }
    let mut refs = vec![0usize; model.points.len()];
    for (im, loc) in model.images.iter().zip(&locs.images) {
        for (k, p) in im.points2d.iter().enumerate() {
            let Some(id) = p.point3d else { continue };
            match points.get(&id) {
                Some(&j) => refs[j] += 1,
                None => {
                    return Err(error(
                        &files[1],
                        loc.1,
                        &format!("POINTS2D[{k}].POINT3D_ID"),
                        format!(
                            "image {} observes point {id}, which is not in {}",
                            im.id,
                            file_name(&files[2])
                        ),
                    ))
                }
            }
        }
    }
    for (j, (p, loc)) in model.points.iter().zip(&locs.points).enumerate() {
        for (k, &(image_id, idx)) in p.track.iter().enumerate() {
            let Some(&i) = images.get(&image_id) else {
                return Err(error(
                    &files[2],
                    *loc,
                    &format!("TRACK[{k}].IMAGE_ID"),
                    format!(
                        "point {} is seen in image {image_id}, which is not in {}",
                        p.id,
                        file_name(&files[1])
                    ),
                ));
            };
            let im = &model.images[i];
            match im.points2d.get(idx as usize) {
                None => {
                    return Err(error(
                        &files[2],
                        *loc,
                        &format!("TRACK[{k}].POINT2D_IDX"),
                        format!(
                            "image {image_id} has {} 2D points, no index {idx}",
                            im.points2d.len()
                        ),
                    ))
                }
                Some(q) if q.point3d != Some(p.id) => {
                    return Err(error(
                        &files[2],
                        *loc,
                        &format!("TRACK[{k}].POINT2D_IDX"),
                        format!(
                            "2D point {idx} of image {image_id} observes {}, not point {}",
                            q.point3d
                                .map_or("no 3D point".to_string(), |x| format!("point {x}")),
                            p.id
                        ),
                    ))
                }
                Some(_) => {}
            }
        }
        if refs[j] != p.track.len() {
            return Err(error(
                &files[2],
                *loc,
                "TRACK",
                format!(
                    "the track of point {} lists {} observations, but the images' 2D points refer to it {} times",
                    p.id,
                    p.track.len(),
                    refs[j]
                ),
            ));
        }
    }
    Ok(())
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

// ---------------------------------------------------------------------------------------------
// Text

/// The fields of one line.
struct Fields<'a> {
    path: &'a Path,
    line: usize,
    rest: &'a str,
}

impl<'a> Fields<'a> {
    fn new(path: &'a Path, line: usize, text: &'a str) -> Self {
        Fields {
            path,
            line,
            rest: text,
        }
    }

    fn err(&self, field: &str, message: impl Into<String>) -> InputError {
        InputError::new(self.path, Some(self.line), Some(field), message)
    }

    fn next(&mut self, field: &str) -> Result<&'a str, InputError> {
        self.rest = self.rest.trim_start();
        if self.rest.is_empty() {
            return Err(self.err(field, "the line ends early"));
        }
        let end = self
            .rest
            .find(|c: char| c.is_ascii_whitespace())
            .unwrap_or(self.rest.len());
        let (tok, rest) = self.rest.split_at(end);
        self.rest = rest;
        Ok(tok)
    }

    fn done(&self) -> bool {
        self.rest.trim().is_empty()
    }

    /// The rest of the line, trimmed.
    fn remainder(&mut self, field: &str) -> Result<&'a str, InputError> {
        let r = self.rest.trim();
        if r.is_empty() {
            return Err(self.err(field, "the line ends early"));
        }
        self.rest = "";
        Ok(r)
    }

    fn number(&mut self, field: &str) -> Result<f64, InputError> {
        let tok = self.next(field)?;
        match tok.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(self.err(field, format!("'{tok}' is not a finite number"))),
        }
    }

    fn any_number(&mut self, field: &str) -> Result<f64, InputError> {
        let tok = self.next(field)?;
        tok.parse::<f64>()
            .map_err(|_| self.err(field, format!("'{tok}' is not a number")))
    }

    fn integer<T: std::str::FromStr>(&mut self, field: &str, what: &str) -> Result<T, InputError> {
        let tok = self.next(field)?;
        tok.parse::<T>()
            .map_err(|_| self.err(field, format!("'{tok}' is not {what}")))
    }
}

/// 3D point ids from here up (`u64::MAX` included, COLMAP's "no point") are negative numbers
/// written as unsigned: ids count from 0 (COLMAP's from 1).
const NEGATIVE: u64 = 1 << 63;

const TOO_LARGE: &str = "too large for a 3D point id (ids from 9223372036854775808 up are negative numbers written unsigned)";

/// The message for a negative 3D point id, as written (binary: as a signed integer).
fn negative_id(id: &str) -> String {
    format!("the 3D point id {id} is negative: ids count from 0 (only a 2D point's -1 means 'no 3D point')")
}

/// Data lines: (line number, text), skipping comments and blank lines.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

fn read_cameras_text(path: &Path, text: &str) -> Result<(Vec<ColmapCamera>, Vec<Loc>), InputError> {
    let mut cameras = Vec::new();
    let mut locs = Vec::new();
    for (line, l) in data_lines(text) {
        let mut f = Fields::new(path, line, l);
        let id: u32 = f.integer("CAMERA_ID", "a camera id (0 to 4294967295)")?;
        let name = f.next("MODEL")?;
        let model = CameraModel::from_name(name)
            .ok_or_else(|| f.err("MODEL", format!("camera {id}: {}", unsupported_model(name))))?;
        let width: u64 = f.integer("WIDTH", "a width in pixels")?;
        let height: u64 = f.integer("HEIGHT", "a height in pixels")?;
        let mut params = Vec::with_capacity(model.num_params());
        for name in model.param_names() {
            params.push(f.number(&format!("PARAMS.{name}"))?);
        }
        if !f.done() {
            return Err(f.err(
                "PARAMS",
                format!(
                    "camera {id}: {model} has {} parameters ({}), the line has more",
                    model.num_params(),
                    model.param_names().join(", ")
                ),
            ));
        }
        cameras.push(ColmapCamera {
            id,
            model,
            width,
            height,
            params,
        });
        locs.push(Loc::Line(line));
    }
    Ok((cameras, locs))
}

fn check_quaternion(q: &[f64; 4]) -> Result<(), &'static str> {
    let n = q.iter().map(|x| x * x).sum::<f64>();
    if n > 0.0 && n.is_finite() {
        Ok(())
    } else {
        Err("the quaternion (QW, QX, QY, QZ) is zero or not finite")
    }
}

fn read_images_text(
    path: &Path,
    text: &str,
) -> Result<(Vec<ColmapImage>, Vec<(Loc, Loc)>), InputError> {
    let mut images = Vec::new();
    let mut locs = Vec::new();
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim()));
    while let Some((line, l)) = lines.next() {
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let mut f = Fields::new(path, line, l);
        let id: u32 = f.integer("IMAGE_ID", "an image id (0 to 4294967295)")?;
        let mut qvec = [0.0; 4];
        for (k, name) in ["QW", "QX", "QY", "QZ"].iter().enumerate() {
            qvec[k] = f.number(name)?;
        }
        check_quaternion(&qvec).map_err(|m| f.err("QW", m))?;
        let mut tvec = [0.0; 3];
        for (k, name) in ["TX", "TY", "TZ"].iter().enumerate() {
            tvec[k] = f.number(name)?;
        }
        let camera_id: u32 = f.integer("CAMERA_ID", "a camera id (0 to 4294967295)")?;
        let name = f.remainder("NAME")?.to_string();
        // The POINTS2D line follows at once (it may be empty).
        let (pline, pl) = lines.next().unwrap_or((line + 1, ""));
        let mut g = Fields::new(path, pline, pl);
        let mut points2d = Vec::new();
        while !g.done() {
            let k = points2d.len();
            let x = g.number(&format!("POINTS2D[{k}].X"))?;
            let y = g.number(&format!("POINTS2D[{k}].Y"))?;
            let field = format!("POINTS2D[{k}].POINT3D_ID");
            let tok = g.next(&field)?;
            let point3d = if tok == "-1" {
                None
            } else {
                match tok.parse::<u64>() {
                    Ok(v) if v < NEGATIVE => Some(v),
                    Ok(_) => return Err(g.err(&field, format!("'{tok}' is {TOO_LARGE}"))),
                    _ if tok.starts_with('-') && tok[1..].parse::<u64>().is_ok() => {
                        return Err(g.err(&field, negative_id(tok)))
                    }
                    _ => {
                        return Err(g.err(
                            &field,
                            format!("'{tok}' is not a 3D point id (or -1 for none)"),
                        ))
                    }
                }
            };
            points2d.push(ColmapPoint2D {
                xy: [x, y],
                point3d,
            });
        }
        images.push(ColmapImage {
            id,
            qvec,
            tvec,
            camera_id,
            name,
            points2d,
        });
        locs.push((Loc::Line(line), Loc::Line(pline)));
    }
    Ok((images, locs))
}

fn read_points_text(path: &Path, text: &str) -> Result<(Vec<ColmapPoint3D>, Vec<Loc>), InputError> {
    let mut points = Vec::new();
    let mut locs = Vec::new();
    for (line, l) in data_lines(text) {
        let mut f = Fields::new(path, line, l);
        let id = f.next("POINT3D_ID")?;
        let id: u64 = match id.parse::<u64>() {
            Ok(v) if v < NEGATIVE => v,
            Ok(_) => return Err(f.err("POINT3D_ID", format!("'{id}' is {TOO_LARGE}"))),
            Err(_) if id.starts_with('-') && id[1..].parse::<u64>().is_ok() => {
                return Err(f.err("POINT3D_ID", negative_id(id)))
            }
            Err(_) => return Err(f.err("POINT3D_ID", format!("'{id}' is not a 3D point id"))),
        };
        let xyz = [f.number("X")?, f.number("Y")?, f.number("Z")?];
        let rgb = [
            f.integer::<u8>("R", "a colour value (0 to 255)")?,
            f.integer::<u8>("G", "a colour value (0 to 255)")?,
            f.integer::<u8>("B", "a colour value (0 to 255)")?,
        ];
        let error = f.any_number("ERROR")?;
        let mut track = Vec::new();
        while !f.done() {
            let k = track.len();
            let image: u32 = f.integer(&format!("TRACK[{k}].IMAGE_ID"), "an image id")?;
            let idx: u32 = f.integer(&format!("TRACK[{k}].POINT2D_IDX"), "a 2D point index")?;
            track.push((image, idx));
        }
        points.push(ColmapPoint3D {
            id,
            xyz,
            rgb,
            error,
            track,
        });
        locs.push(Loc::Line(line));
    }
    Ok((points, locs))
}

/// Shortest text that reads back as the same double (Rust's `{:?}`: round-trips exactly).
fn real(s: &mut String, x: f64) {
    let _ = write!(s, "{x:?}");
}

/// The three text files of a model.
pub fn colmap_text(model: &ColmapModel) -> [String; 3] {
    let mut cameras = String::from(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n",
    );
    let _ = writeln!(cameras, "# Number of cameras: {}", model.cameras.len());
    for c in &model.cameras {
        let _ = write!(
            cameras,
            "{} {} {} {}",
            c.id,
            c.model.name(),
            c.width,
            c.height
        );
        for &p in &c.params {
            cameras.push(' ');
            real(&mut cameras, p);
        }
        cameras.push('\n');
    }
    let n_obs: usize = model
        .images
        .iter()
        .map(|im| im.points2d.iter().filter(|p| p.point3d.is_some()).count())
        .sum();
    let mut images = String::with_capacity(64 * model.images.len() + 60 * n_obs);
    images.push_str("# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n");
    let mean = if model.images.is_empty() {
        0.0
    } else {
        n_obs as f64 / model.images.len() as f64
    };
    let _ = writeln!(
        images,
        "# Number of images: {}, mean observations per image: {mean}",
        model.images.len()
    );
    for im in &model.images {
        let _ = write!(images, "{}", im.id);
        for &v in im.qvec.iter().chain(&im.tvec) {
            images.push(' ');
            real(&mut images, v);
        }
        let _ = writeln!(images, " {} {}", im.camera_id, im.name);
        for (k, p) in im.points2d.iter().enumerate() {
            if k > 0 {
                images.push(' ');
            }
            real(&mut images, p.xy[0]);
            images.push(' ');
            real(&mut images, p.xy[1]);
            match p.point3d {
                Some(id) => {
                    let _ = write!(images, " {id}");
                }
                None => images.push_str(" -1"),
            }
        }
        images.push('\n');
    }
    let track_total: usize = model.points.iter().map(|p| p.track.len()).sum();
    let mut points = String::with_capacity(80 * model.points.len() + 16 * track_total);
    points.push_str("# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n");
    let mean = if model.points.is_empty() {
        0.0
    } else {
        track_total as f64 / model.points.len() as f64
    };
    let _ = writeln!(
        points,
        "# Number of points: {}, mean track length: {mean}",
        model.points.len()
    );
    for p in &model.points {
        let _ = write!(points, "{}", p.id);
        for &v in &p.xyz {
            points.push(' ');
            real(&mut points, v);
        }
        let _ = write!(points, " {} {} {} ", p.rgb[0], p.rgb[1], p.rgb[2]);
        real(&mut points, p.error);
        for (image, idx) in &p.track {
            let _ = write!(points, " {image} {idx}");
        }
        points.push('\n');
    }
    [cameras, images, points]
}

// ---------------------------------------------------------------------------------------------
// Binary

struct Bytes<'a> {
    path: &'a Path,
    data: &'a [u8],
    pos: usize,
    loc: Loc,
}

impl<'a> Bytes<'a> {
    fn new(path: &'a Path, data: &'a [u8]) -> Self {
        Bytes {
            path,
            data,
            pos: 0,
            loc: Loc::Header,
        }
    }

    fn begin(&mut self, record: usize) {
        self.loc = Loc::Record(record, self.pos);
    }

    fn err(&self, field: &str, message: impl Into<String>) -> InputError {
        error(self.path, self.loc, field, message)
    }

    fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }

    fn take<const N: usize>(&mut self, field: &str) -> Result<[u8; N], InputError> {
        let Some(bytes) = self.data.get(self.pos..self.pos + N) else {
            return Err(self.err(field, "the file ends early"));
        };
        let mut out = [0u8; N];
        out.copy_from_slice(bytes);
        self.pos += N;
        Ok(out)
    }

    fn u64(&mut self, field: &str) -> Result<u64, InputError> {
        self.take::<8>(field).map(u64::from_le_bytes)
    }

    fn u32(&mut self, field: &str) -> Result<u32, InputError> {
        self.take::<4>(field).map(u32::from_le_bytes)
    }

    fn i32(&mut self, field: &str) -> Result<i32, InputError> {
        self.take::<4>(field).map(i32::from_le_bytes)
    }

    fn any_f64(&mut self, field: &str) -> Result<f64, InputError> {
        self.take::<8>(field).map(f64::from_le_bytes)
    }

    fn f64(&mut self, field: &str) -> Result<f64, InputError> {
        let v = self.any_f64(field)?;
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.err(field, format!("{v} is not a finite number")))
        }
    }

    /// A count, and the capacity to reserve for items of at least `size` bytes each (no more
    /// than fit in the rest of the file: a wrong count fails at the record that is not there).
    fn count(&mut self, field: &str, size: usize) -> Result<(usize, usize), InputError> {
        let n = self.u64(field)?;
        let n = usize::try_from(n).map_err(|_| self.err(field, format!("{n} is too many")))?;
        Ok((n, n.min(self.remaining() / size)))
    }

    fn name(&mut self, field: &str) -> Result<String, InputError> {
        let rest = &self.data[self.pos..];
        let Some(end) = rest.iter().position(|&b| b == 0) else {
            return Err(self.err(
                field,
                "the name has no terminating NUL: the file ends early",
            ));
        };
        let name = std::str::from_utf8(&rest[..end])
            .map_err(|_| self.err(field, "the name is not UTF-8"))?
            .to_string();
        self.pos += end + 1;
        Ok(name)
    }

    fn finish(&self) -> Result<(), InputError> {
        if self.pos == self.data.len() {
            Ok(())
        } else {
            Err(error(
                self.path,
                Loc::Header,
                "end",
                format!(
                    "{} bytes after the last record (at byte {})",
                    self.remaining(),
                    self.pos
                ),
            ))
        }
    }
}

fn read_cameras_binary(
    path: &Path,
    data: &[u8],
) -> Result<(Vec<ColmapCamera>, Vec<Loc>), InputError> {
    let mut b = Bytes::new(path, data);
    let (n, cap) = b.count("num_cameras", 24)?;
    let mut cameras = Vec::with_capacity(cap);
    let mut locs = Vec::with_capacity(cap);
    for r in 1..=n {
        b.begin(r);
        let id = b.u32("CAMERA_ID")?;
        let model_id = b.i32("MODEL_ID")?;
        let model = CameraModel::from_id(model_id).ok_or_else(|| {
            let what = match other_model_name(model_id) {
                Some(name) => format!("{name} (id {model_id})"),
                None => format!("id {model_id}"),
            };
            b.err(
                "MODEL_ID",
                format!("camera {id}: {}", unsupported_model(&what)),
            )
        })?;
        let width = b.u64("WIDTH")?;
        let height = b.u64("HEIGHT")?;
        let mut params = Vec::with_capacity(model.num_params());
        for name in model.param_names() {
            params.push(b.f64(&format!("PARAMS.{name}"))?);
        }
        cameras.push(ColmapCamera {
            id,
            model,
            width,
            height,
            params,
        });
        locs.push(b.loc);
    }
    b.finish()?;
    Ok((cameras, locs))
}

fn read_images_binary(
    path: &Path,
    data: &[u8],
) -> Result<(Vec<ColmapImage>, Vec<(Loc, Loc)>), InputError> {
    let mut b = Bytes::new(path, data);
    // id, qvec, tvec, camera id, NUL, count
    let (n, cap) = b.count("num_images", 4 + 56 + 4 + 1 + 8)?;
    let mut images = Vec::with_capacity(cap);
    let mut locs = Vec::with_capacity(cap);
    for r in 1..=n {
        b.begin(r);
        let id = b.u32("IMAGE_ID")?;
        let mut qvec = [0.0; 4];
        for (k, name) in ["QW", "QX", "QY", "QZ"].iter().enumerate() {
            qvec[k] = b.f64(name)?;
        }
        check_quaternion(&qvec).map_err(|m| b.err("QW", m))?;
        let mut tvec = [0.0; 3];
        for (k, name) in ["TX", "TY", "TZ"].iter().enumerate() {
            tvec[k] = b.f64(name)?;
        }
        let camera_id = b.u32("CAMERA_ID")?;
        let name = b.name("NAME")?;
        let (m, cap) = b.count("num_points2D", 24)?;
        let mut points2d = Vec::with_capacity(cap);
        for k in 0..m {
            let x = b.f64(&format!("POINTS2D[{k}].X"))?;
            let y = b.f64(&format!("POINTS2D[{k}].Y"))?;
            let field = format!("POINTS2D[{k}].POINT3D_ID");
            let id = b.u64(&field)?;
            if (NEGATIVE..u64::MAX).contains(&id) {
                return Err(b.err(&field, negative_id(&(id as i64).to_string())));
            }
            points2d.push(ColmapPoint2D {
                xy: [x, y],
                point3d: (id != u64::MAX).then_some(id),
            });
        }
        images.push(ColmapImage {
            id,
            qvec,
            tvec,
            camera_id,
            name,
            points2d,
        });
        locs.push((b.loc, b.loc));
    }
    b.finish()?;
    Ok((images, locs))
}

fn read_points_binary(
    path: &Path,
    data: &[u8],
) -> Result<(Vec<ColmapPoint3D>, Vec<Loc>), InputError> {
    let mut b = Bytes::new(path, data);
    // id, xyz, rgb, error, track length
    let (n, cap) = b.count("num_points3D", 8 + 24 + 3 + 8 + 8)?;
    let mut points = Vec::with_capacity(cap);
    let mut locs = Vec::with_capacity(cap);
    for r in 1..=n {
        b.begin(r);
        let id = b.u64("POINT3D_ID")?;
        if id >= NEGATIVE {
            return Err(b.err("POINT3D_ID", negative_id(&(id as i64).to_string())));
        }
        let xyz = [b.f64("X")?, b.f64("Y")?, b.f64("Z")?];
        let rgb = b.take::<3>("RGB")?;
        let error = b.any_f64("ERROR")?;
        let (m, cap) = b.count("TRACK_LENGTH", 8)?;
        let mut track = Vec::with_capacity(cap);
        for k in 0..m {
            let image = b.u32(&format!("TRACK[{k}].IMAGE_ID"))?;
            let idx = b.u32(&format!("TRACK[{k}].POINT2D_IDX"))?;
            track.push((image, idx));
        }
        points.push(ColmapPoint3D {
            id,
            xyz,
            rgb,
            error,
            track,
        });
        locs.push(b.loc);
    }
    b.finish()?;
    Ok((points, locs))
}

/// The three binary files of a model.
pub fn colmap_binary(model: &ColmapModel) -> [Vec<u8>; 3] {
    let mut cameras = Vec::with_capacity(8 + model.cameras.len() * 88);
    cameras.extend_from_slice(&(model.cameras.len() as u64).to_le_bytes());
    for c in &model.cameras {
        cameras.extend_from_slice(&c.id.to_le_bytes());
        cameras.extend_from_slice(&c.model.id().to_le_bytes());
        cameras.extend_from_slice(&c.width.to_le_bytes());
        cameras.extend_from_slice(&c.height.to_le_bytes());
        for p in &c.params {
            cameras.extend_from_slice(&p.to_le_bytes());
        }
    }
    let size: usize = model
        .images
        .iter()
        .map(|im| 80 + im.name.len() + 24 * im.points2d.len())
        .sum();
    let mut images = Vec::with_capacity(8 + size);
    images.extend_from_slice(&(model.images.len() as u64).to_le_bytes());
    for im in &model.images {
        images.extend_from_slice(&im.id.to_le_bytes());
        for v in im.qvec.iter().chain(&im.tvec) {
            images.extend_from_slice(&v.to_le_bytes());
        }
        images.extend_from_slice(&im.camera_id.to_le_bytes());
        images.extend_from_slice(im.name.as_bytes());
        images.push(0);
        images.extend_from_slice(&(im.points2d.len() as u64).to_le_bytes());
        for p in &im.points2d {
            images.extend_from_slice(&p.xy[0].to_le_bytes());
            images.extend_from_slice(&p.xy[1].to_le_bytes());
            images.extend_from_slice(&p.point3d.unwrap_or(u64::MAX).to_le_bytes());
        }
    }
    let size: usize = model.points.iter().map(|p| 51 + 8 * p.track.len()).sum();
    let mut points = Vec::with_capacity(8 + size);
    points.extend_from_slice(&(model.points.len() as u64).to_le_bytes());
    for p in &model.points {
        points.extend_from_slice(&p.id.to_le_bytes());
        for v in &p.xyz {
            points.extend_from_slice(&v.to_le_bytes());
        }
        points.extend_from_slice(&p.rgb);
        points.extend_from_slice(&p.error.to_le_bytes());
        points.extend_from_slice(&(p.track.len() as u64).to_le_bytes());
        for (image, idx) in &p.track {
            points.extend_from_slice(&image.to_le_bytes());
            points.extend_from_slice(&idx.to_le_bytes());
        }
    }
    [cameras, images, points]
}

/// Write `model` into the folder `dir` in `format`: every file to a temporary name first, then
/// renamed into place; never over the files the model was read from. Returns the paths written.
pub fn write_colmap(
    dir: &Path,
    model: &ColmapModel,
    format: ColmapFormat,
) -> Result<Vec<PathBuf>, String> {
    let names = format.file_names();
    let contents: [Vec<u8>; 3] = match format {
        ColmapFormat::Text => colmap_text(model).map(String::into_bytes),
        ColmapFormat::Binary => colmap_binary(model),
    };
    let files: Vec<(&str, Vec<u8>)> = names.iter().map(String::as_str).zip(contents).collect();
    super::results::write_all(dir, &files, &model.files())
}

/// The options a COLMAP model starts from: those of structure-from-motion data with poor
/// starting values, as for BAL ([`super::bal_options`]).
pub fn colmap_options() -> Options {
    super::bal_options()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small model with every camera model, an unobserved 2D point and a point seen twice.
    pub(crate) fn small_model(format: ColmapFormat) -> ColmapModel {
        let cameras = vec![
            ColmapCamera {
                id: 1,
                model: CameraModel::SimpleRadial,
                width: 800,
                height: 600,
                params: vec![812.5, 400.0, 300.0, -0.071],
            },
            ColmapCamera {
                id: 7,
                model: CameraModel::OpenCv,
                width: 640,
                height: 480,
                params: vec![500.1, 499.9, 320.2, 239.8, 0.01, -0.002, 1e-4, -3e-5],
            },
            ColmapCamera {
                id: 3,
                model: CameraModel::SimplePinhole,
                width: 10,
                height: 10,
                params: vec![1.0 / 3.0, 5.0, 5.0],
            },
        ];
        let images = vec![
            ColmapImage {
                id: 4,
                qvec: [0.9, 0.1, -0.2, 0.3],
                tvec: [0.1, 1e-300, -2.5],
                camera_id: 1,
                name: "a/img 1.jpg".into(),
                points2d: vec![
                    ColmapPoint2D {
                        xy: [10.5, 20.25],
                        point3d: Some(100),
                    },
                    ColmapPoint2D {
                        xy: [0.1, 0.2],
                        point3d: None,
                    },
                    ColmapPoint2D {
                        xy: [-3.0, 7.0 / 3.0],
                        point3d: Some(5),
                    },
                ],
            },
            ColmapImage {
                id: 9,
                qvec: [-1.0, 0.0, 0.0, 0.0],
                tvec: [0.0, -0.0, 1.0],
                camera_id: 7,
                name: "b.png".into(),
                points2d: vec![
                    ColmapPoint2D {
                        xy: [1.0, 2.0],
                        point3d: Some(5),
                    },
                    ColmapPoint2D {
                        xy: [3.0, 4.0],
                        point3d: Some(100),
                    },
                ],
            },
            ColmapImage {
                id: 2,
                qvec: [1.0, 0.0, 0.0, 0.0],
                tvec: [0.0, 0.0, 0.0],
                camera_id: 3,
                name: "empty.jpg".into(),
                points2d: vec![],
            },
        ];
        let points = vec![
            ColmapPoint3D {
                id: 100,
                xyz: [1.0, 2.0, 3.0e10],
                rgb: [255, 0, 17],
                error: 0.75,
                track: vec![(4, 0), (9, 1)],
            },
            ColmapPoint3D {
                id: 5,
                xyz: [-0.1, std::f64::consts::PI, 1e-7],
                rgb: [1, 2, 3],
                error: -1.0,
                track: vec![(9, 0), (4, 2)],
            },
            ColmapPoint3D {
                id: 6,
                xyz: [0.0, 0.0, 1.0],
                rgb: [0, 0, 0],
                error: 0.0,
                track: vec![],
            },
        ];
        ColmapModel {
            folder: PathBuf::new(),
            format,
            cameras,
            images,
            points,
        }
    }

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("krarup-colmap-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn same_content(a: &ColmapModel, b: &ColmapModel) {
        assert_eq!(a.cameras, b.cameras);
        assert_eq!(a.images, b.images);
        // Bit-exact coordinates (-0.0, 1e-300 included).
        for (p, q) in a.images.iter().zip(&b.images) {
            for (x, y) in p.tvec.iter().zip(&q.tvec) {
                assert_eq!(x.to_bits(), y.to_bits());
            }
        }
        assert_eq!(a.points, b.points);
    }

    #[test]
    fn binary_and_text_round_trips_are_lossless() {
        for format in [ColmapFormat::Binary, ColmapFormat::Text] {
            let model = small_model(format);
            let d = tmp(&format!("rt-{}", format.name()));
            let written = write_colmap(&d, &model, format).unwrap();
            assert_eq!(written.len(), 3);
            let read = read_colmap(&d).unwrap();
            assert_eq!(read.format, format);
            same_content(&model, &read);
            // And again: the files written from what was read are byte-identical.
            let d2 = tmp(&format!("rt2-{}", format.name()));
            write_colmap(&d2, &read, format).unwrap();
            for n in format.file_names() {
                assert_eq!(
                    std::fs::read(d.join(&n)).unwrap(),
                    std::fs::read(d2.join(&n)).unwrap()
                );
            }
            // Across formats: the same values.
            let other = match format {
                ColmapFormat::Binary => ColmapFormat::Text,
                ColmapFormat::Text => ColmapFormat::Binary,
            };
            let d3 = tmp(&format!("rt3-{}", format.name()));
            write_colmap(&d3, &read, other).unwrap();
            let across = read_colmap(&d3).unwrap();
            assert_eq!(across.format, other);
            same_content(&model, &across);
        }
    }

    #[test]
    fn observations_skip_points_without_3d() {
        let m = small_model(ColmapFormat::Text);
        let obs = m.observations();
        assert_eq!(obs.len(), 4);
        assert_eq!((obs[1].image, obs[1].point2d, obs[1].point), (0, 2, 1));
    }

    #[test]
    fn never_writes_over_the_input() {
        let d = tmp("input");
        write_colmap(&d, &small_model(ColmapFormat::Text), ColmapFormat::Text).unwrap();
        let read = read_colmap(&d).unwrap();
        let e = write_colmap(&d, &read, ColmapFormat::Text).unwrap_err();
        assert!(e.contains("refusing to overwrite"), "{e}");
    }

    fn text_model(cameras: &str, images: &str, points: &str) -> PathBuf {
        static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let d = tmp(&format!(
            "t{}",
            N.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
        ));
        std::fs::write(d.join("cameras.txt"), cameras).unwrap();
        std::fs::write(d.join("images.txt"), images).unwrap();
        std::fs::write(d.join("points3D.txt"), points).unwrap();
        d
    }

    const CAMS: &str = "# c\n1 PINHOLE 100 100 50 50 50 50\n";
    const IMGS: &str =
        "# i\n\n1 1 0 0 0 0 0 1 1 a.jpg\n1 2 7 3 4 -1\n2 1 0 0 0 0 0 2 1 b.jpg\n1 2 7\n";
    const PTS: &str = "7 0 0 5 1 2 3 0.5 1 0 2 0\n";

    #[test]
    fn text_errors_name_file_line_and_field() {
        assert!(read_colmap(&text_model(CAMS, IMGS, PTS)).is_ok());
        let e = read_colmap(&text_model("1 FISHEYE 1 1 1\n", IMGS, PTS)).unwrap_err();
        assert_eq!((e.line, e.field.as_deref()), (Some(1), Some("MODEL")));
        assert!(
            e.message.contains("camera 1") && e.message.contains("FISHEYE"),
            "{e}"
        );
        assert!(e.file.ends_with("cameras.txt"));
        let e = read_colmap(&text_model("1 PINHOLE 1 1 1 1 1\n", IMGS, PTS)).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("PARAMS.cy"));
        let bad = IMGS.replace("1 2 7 3 4 -1", "1 2 7 3 x -1");
        let e = read_colmap(&text_model(CAMS, &bad, PTS)).unwrap_err();
        assert_eq!(
            (e.line, e.field.as_deref()),
            (Some(4), Some("POINTS2D[1].Y"))
        );
        let bad = IMGS.replace("1 2 7 3 4 -1", "1 2 8 3 4 -1");
        let e = read_colmap(&text_model(CAMS, &bad, PTS)).unwrap_err();
        assert_eq!(
            (e.line, e.field.as_deref()),
            (Some(4), Some("POINTS2D[0].POINT3D_ID"))
        );
        assert!(e.file.ends_with("images.txt"));
        let e = read_colmap(&text_model(CAMS, IMGS, "7 0 0 5 1 2 3 0.5 1 0 2 1\n")).unwrap_err();
        assert_eq!(
            (e.line, e.field.as_deref()),
            (Some(1), Some("TRACK[1].POINT2D_IDX"))
        );
        let e = read_colmap(&text_model(CAMS, IMGS, "7 0 0 5 1 2 3 0.5 1 0\n")).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("TRACK"));
        let e = read_colmap(&text_model(CAMS, IMGS, "7 0 0 5 1 2 300 0.5 1 0 2 0\n")).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("B"));
        let e = read_colmap(&text_model(
            CAMS,
            &IMGS.replace("2 1 0 0 0 0 0 2 1", "2 0 0 0 0 0 0 2 1"),
            PTS,
        ))
        .unwrap_err();
        assert_eq!((e.line, e.field.as_deref()), (Some(5), Some("QW")));
        let e = read_colmap(&text_model(
            CAMS,
            &IMGS.replace(" 1 b.jpg", " 2 b.jpg"),
            PTS,
        ))
        .unwrap_err();
        assert_eq!((e.line, e.field.as_deref()), (Some(5), Some("CAMERA_ID")));
    }

    #[test]
    fn binary_errors_name_the_record_and_field() {
        let d = tmp("bin-err");
        let model = small_model(ColmapFormat::Binary);
        write_colmap(&d, &model, ColmapFormat::Binary).unwrap();
        let images = std::fs::read(d.join("images.bin")).unwrap();
        // Cut the file inside the second image.
        let first = 8 + 4 + 56 + 4 + "a/img 1.jpg".len() + 1 + 8 + 3 * 24;
        std::fs::write(d.join("images.bin"), &images[..first + 14]).unwrap();
        let e = read_colmap(&d).unwrap_err();
        assert!(
            e.message.starts_with(&format!("record 2 (byte {first})")),
            "{e}"
        );
        assert_eq!(e.field.as_deref(), Some("QX"));
        assert!(e.message.contains("ends early"));
        // An unsupported model id.
        let mut cams = std::fs::read(d.join("cameras.bin")).unwrap();
        cams[12..16].copy_from_slice(&6i32.to_le_bytes());
        std::fs::write(d.join("cameras.bin"), &cams).unwrap();
        std::fs::write(d.join("images.bin"), &images).unwrap();
        let e = read_colmap(&d).unwrap_err();
        assert!(
            e.message.contains("FULL_OPENCV") && e.message.contains("camera 1"),
            "{e}"
        );
        assert!(e.message.starts_with("record 1 (byte 8)"), "{e}");
        // A huge count is refused without allocating.
        let mut pts = vec![0u8; 8];
        pts[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        write_colmap(&d.join("ok"), &model, ColmapFormat::Binary).unwrap();
        std::fs::write(d.join("ok").join("points3D.bin"), &pts).unwrap();
        let e = read_colmap(&d.join("ok")).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("POINT3D_ID"));
        assert!(
            e.message.starts_with("record 1 (byte 8)") && e.message.contains("ends early"),
            "{e}"
        );
        // Trailing bytes.
        let mut extra = colmap_binary(&model)[2].clone();
        extra.push(1);
        std::fs::write(d.join("ok").join("points3D.bin"), &extra).unwrap();
        assert!(read_colmap(&d.join("ok"))
            .unwrap_err()
            .message
            .contains("after the last record"));
    }

    #[test]
    fn folder_detection() {
        let d = tmp("detect");
        let e = read_colmap(&d).unwrap_err();
        assert!(e.message.contains("no COLMAP model"), "{e}");
        std::fs::write(d.join("cameras.bin"), []).unwrap();
        let e = read_colmap(&d).unwrap_err();
        assert!(
            e.message.contains("images.bin, points3D.bin missing"),
            "{e}"
        );
        let d = text_model(CAMS, IMGS, PTS);
        assert_eq!(
            read_colmap(&d.join("cameras.txt")).unwrap().format,
            ColmapFormat::Text
        );
    }
}
