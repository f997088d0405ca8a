//! Dependent relative orientation of two images: the first image fixed (its camera frame is
//! the model frame), the base component bx fixed (it sets the model scale), by, bz, omega,
//! phi, kappa of the second image free; one observation per common point: its y-parallax.

use super::{opk_from_matrix, orientation_error, Orientation};
use crate::geometry::{opk_matrix, opk_matrix_derivatives, FrameCamera, Mat3};
use crate::io::Project;
use crate::network::{adjust_model, NetworkGroup, NetworkModel, Residuals};
use crate::robust::{GroupKind, Options, TraceEntry};
use std::ops::ControlFlow;

/// Unknowns bx (fixed), by, bz, omega, phi, kappa of the second image.
pub const RELATIVE_NAMES: [&str; 6] = ["bx", "by", "bz", "omega", "phi", "kappa"];

/// y-parallaxes of the common points.
#[derive(Debug, Clone)]
pub struct ParallaxResiduals {
    /// Per common point: the ray of the first image (x - x0, y - y0, -c) and the image vector
    /// of the second image (x - x0, y - y0, -c) before its rotation.
    pub rays: Vec<([f64; 3], [f64; 3])>,
    /// Model distance (for the convergence test of the angles).
    pub distance: f64,
}

fn mat_vec(r: &Mat3, v: &[f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2])
}

/// The y-parallax q (image units of the first image) of rays d1 and d2 = R q2 with base b,
/// with dq / d(bx, by, bz, d2x, d2y, d2z). The rays meet in X and Z: l1 d1 = b + l2 d2 there;
/// q = (l1 d1y - by - l2 d2y) / l1.
pub fn y_parallax(b: &[f64; 3], d1: &[f64; 3], d2: &[f64; 3]) -> Option<(f64, [f64; 6])> {
    let d = d2[0] * d1[2] - d1[0] * d2[2];
    let n1 = d2[0] * b[2] - b[0] * d2[2];
    let n2 = d1[0] * b[2] - d1[2] * b[0];
    if !(n1.abs() > 1e-12 * (d2[0].abs() + d2[2].abs()) * (b[0].abs() + b[2].abs())) || d == 0.0 {
        return None;
    }
    let m = b[1] * d + n2 * d2[1];
    let q = d1[1] - m / n1;
    // dq = -(dM n1 - M dn1) / n1^2 for (bx, by, bz, d2x, d2y, d2z).
    let dm = [
        -d1[2] * d2[1],
        d,
        d1[0] * d2[1],
        b[1] * d1[2],
        n2,
        -b[1] * d1[0],
    ];
    let dn1 = [-d2[2], 0.0, d2[0], b[2], 0.0, -b[0]];
    let grad = std::array::from_fn(|k| -(dm[k] * n1 - m * dn1[k]) / (n1 * n1));
    Some((q, grad))
}

/// Model coordinates of the point of rays d1, d2 with base b (Y: the mean of the two rays).
pub fn model_point(b: &[f64; 3], d1: &[f64; 3], d2: &[f64; 3]) -> [f64; 3] {
    let d = d2[0] * d1[2] - d1[0] * d2[2];
    let l1 = (d2[0] * b[2] - b[0] * d2[2]) / d;
    let l2 = (d1[0] * b[2] - d1[2] * b[0]) / d;
    [
        l1 * d1[0],
        0.5 * (l1 * d1[1] + b[1] + l2 * d2[1]),
        l1 * d1[2],
    ]
}

impl Residuals for ParallaxResiduals {
    fn unknowns(&self) -> usize {
        6
    }
    fn components(&self) -> usize {
        self.rays.len()
    }
    fn evaluate(
        &self,
        x: &[f64],
        v: &mut [f64],
        mut jacobian: Option<&mut Vec<(usize, usize, f64)>>,
    ) -> Result<(), String> {
        let (r, dr) = opk_matrix_derivatives(x[3], x[4], x[5]);
        let b = [x[0], x[1], x[2]];
        for (i, (d1, q2)) in self.rays.iter().enumerate() {
            let d2 = mat_vec(&r, q2);
            let (q, g) = y_parallax(&b, d1, &d2)
                .ok_or_else(|| format!("the rays of common point {i} do not intersect"))?;
            v[i] = -q;
            if let Some(j) = jacobian.as_deref_mut() {
                for c in 0..3 {
                    j.push((i, c, -g[c]));
                }
                for a in 0..3 {
                    let dd = mat_vec(&dr[a], q2);
                    let dq: f64 = (0..3).map(|k| g[3 + k] * dd[k]).sum();
                    j.push((i, 3 + a, -dq));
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

fn image_vector(camera: &FrameCamera, xy: &[f64; 2]) -> [f64; 3] {
    [
        xy[0] - camera.x0,
        xy[1] - camera.y0,
        -camera.principal_distance,
    ]
}

/// Dependent relative orientation of images `first` and `second` of `project`; the start is
/// the approximate orientations of images.csv, expressed in the first image's frame.
pub fn orient_relative(
    project: &Project,
    first: &str,
    second: &str,
    options: &Options,
    observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
) -> Result<Orientation, crate::Error> {
    options
        .validate()
        .map_err(|e| crate::Error::Block(crate::problem::BlockError::Options(e)))?;
    let block = &project.block;
    let find = |name: &str| {
        block
            .images
            .iter()
            .position(|im| im.name == name)
            .ok_or_else(|| {
                orientation_error(format!("image '{name}' is not in the project's images"))
            })
    };
    let (ia, ib) = (find(first)?, find(second)?);
    if ia == ib {
        return Err(orientation_error(
            "a relative orientation needs two different images",
        ));
    }
    let (ea, eb) = (block.images[ia].orientation, block.images[ib].orientation);
    let ca = block.cameras[block.images[ia].camera.0 as usize].model;
    let cb = block.cameras[block.images[ib].camera.0 as usize].model;
    let ra = opk_matrix(ea[3], ea[4], ea[5]);
    let rb = opk_matrix(eb[3], eb[4], eb[5]);
    // In the first image's frame: b = Ra^T (C_b - C_a), R = Ra^T Rb.
    let dc = [eb[0] - ea[0], eb[1] - ea[1], eb[2] - ea[2]];
    let base: [f64; 3] = std::array::from_fn(|i| (0..3).map(|k| ra[k][i] * dc[k]).sum());
    let rel: Mat3 =
        std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| ra[k][i] * rb[k][j]).sum()));
    let length = base.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !(base[0].abs() > 0.3 * length) {
        return Err(orientation_error(format!(
            "the base of '{first}' to '{second}' lies along y or z of '{first}' (bx = {:.4}, \
             |b| = {length:.4}): bx, the fixed component, cannot set the scale",
            base[0]
        )));
    }
    let mut rays = Vec::new();
    let mut groups = Vec::new();
    let mut names = Vec::new();
    for oa in block
        .observations
        .iter()
        .filter(|o| o.image.0 as usize == ia)
    {
        if let Some(ob) = block
            .observations
            .iter()
            .find(|o| o.image.0 as usize == ib && o.point == oa.point)
        {
            rays.push((image_vector(&ca, &oa.xy), image_vector(&cb, &ob.xy)));
            let name = block.points[oa.point.0 as usize].name.clone();
            groups.push(NetworkGroup {
                kind: GroupKind::Other,
                components: 1,
                sigma: oa.sigma.hypot(ob.sigma),
                label: name.clone(),
            });
            names.push(name);
        }
    }
    if rays.len() < 6 {
        return Err(orientation_error(format!(
            "a relative orientation needs at least 6 points common to '{first}' and '{second}' \
             (5 unknowns); there are {}",
            rays.len()
        )));
    }
    let angles = opk_from_matrix(&rel);
    let x0 = vec![base[0], base[1], base[2], angles[0], angles[1], angles[2]];
    let residuals = ParallaxResiduals {
        rays,
        distance: length,
    };
    let fixed = [true, false, false, false, false, false];
    let unknown_names = RELATIVE_NAMES.iter().map(|s| s.to_string()).collect();
    let net = NetworkModel::new(
        residuals,
        x0,
        &fixed,
        unknown_names,
        &groups,
        Some(block.sigma_ref),
        length,
        options,
    )?;
    let out = adjust_model(net, &groups, &fixed, options, observer);
    let parameters = super::parameters(
        &RELATIVE_NAMES,
        &out,
        &fixed,
        3..RELATIVE_NAMES.len(),
        project.angle_unit.to_radians(),
    );
    let x = &out.x;
    let r = opk_matrix(x[3], x[4], x[5]);
    let b = [x[0], x[1], x[2]];
    let rays = {
        let mut v = Vec::new();
        for oa in block
            .observations
            .iter()
            .filter(|o| o.image.0 as usize == ia)
        {
            if let Some(ob) = block
                .observations
                .iter()
                .find(|o| o.image.0 as usize == ib && o.point == oa.point)
            {
                v.push((
                    image_vector(&ca, &oa.xy),
                    mat_vec(&r, &image_vector(&cb, &ob.xy)),
                ));
            }
        }
        v
    };
    let points = names
        .into_iter()
        .zip(&rays)
        .map(|(n, (d1, d2))| (n, model_point(&b, d1, d2)))
        .collect();
    let mut extra = serde_json::Map::new();
    extra.insert("images".into(), serde_json::json!([first, second]));
    extra.insert("project".into(), serde_json::json!(project.name));
    Ok(Orientation {
        kind: "relative",
        group_kinds: vec!["y_parallax"; groups.len()],
        network: out,
        parameters,
        points,
        angle_unit: project.angle_unit,
        inputs: project.inputs.clone(),
        extra,
    })
}
