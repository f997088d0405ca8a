//! The outcome of an adjustment, whatever the input was: the schedule's result, the adjusted
//! scene, and the tables the results folder and the bindings read.

use super::schur::{Approximation, Projector, SchurModel, Timings};
use crate::geometry::PARAMETER_NAMES;
use crate::io::{BalProblem, ColmapModel};
use crate::problem::Block;
use std::time::Instant;

use crate::robust::{
    reliability, Adjustment, GroupKind, GroupReliability, Model, Options, PrecisionMethod,
};

/// The adjusted input.
#[derive(Debug, Clone)]
pub enum Scene {
    /// A photogrammetric block (project format).
    Block(Block),
    /// A BAL problem.
    Bal(BalProblem),
    /// A COLMAP sparse model.
    Colmap(ColmapModel),
}

/// The result of an adjustment: the schedule's outcome and the adjusted scene.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// Status, trace, residuals, weights and gross errors.
    pub adjustment: Adjustment,
    /// The adjusted block or problem.
    pub scene: Scene,
    /// Image observations per point.
    pub rays: Vec<usize>,
    /// Whether each point took part (observed in at least one image).
    pub active: Vec<bool>,
    /// For each control group after the image groups: (control index, is height).
    pub control_groups: Vec<(usize, bool)>,
    /// The length the convergence rule used (flying height or its estimate).
    pub length_scale: f64,
    /// The a priori sigma of unit weight.
    pub sigma_ref: f64,
    /// Whether the sparse Cholesky solved the reduced system.
    pub sparse: bool,
    /// Time per part of the solver.
    pub timings: Timings,
    /// The options of the run.
    pub options: Options,
    /// Standard deviations and reliability, when the option `precision` asked for them; the
    /// error says why they could not be computed.
    pub precision: Option<Result<Precision, String>>,
    /// The estimated camera parameters (self-calibration), in the order of the border.
    pub shared: Vec<SharedEstimate>,
    /// Warnings about the result (high correlations of camera parameters).
    pub warnings: Vec<String>,
    /// How a free datum was defined (`None`: by the control).
    pub datum: Option<String>,
}

/// One estimated camera parameter.
#[derive(Debug, Clone, PartialEq)]
pub struct SharedEstimate {
    /// The camera's identifier.
    pub camera: String,
    /// The parameter's name.
    pub parameter: String,
    /// The adjusted value.
    pub value: f64,
    /// Its standard deviation, sigma0 sqrt(Q) (NaN if the run failed).
    pub sd: f64,
}

/// Correlations of shared parameters above this are reported.
const CORRELATION_WARNING: f64 = 0.95;

fn shared_estimates<const B: usize, P: Projector<B>>(
    model: &mut SchurModel<B, P>,
    sigma0: f64,
) -> (Vec<SharedEstimate>, Vec<String>) {
    let names = model.projector().shared_names();
    let values = model.projector().shared_values();
    let k = names.len();
    let q = model.shared_cofactors();
    let sd = |a: usize| q.map_or(f64::NAN, |q| sigma0 * q[a * k + a].sqrt());
    let estimates = names
        .iter()
        .zip(&values)
        .enumerate()
        .map(|(a, (name, &value))| {
            let (camera, parameter) = name.rsplit_once('.').unwrap_or(("", name));
            SharedEstimate {
                camera: camera.to_string(),
                parameter: parameter.to_string(),
                value,
                sd: sd(a),
            }
        })
        .collect();
    let mut warnings = Vec::new();
    if let Some(q) = q {
        for a in 0..k {
            for b in 0..a {
                let r = q[a * k + b] / (q[a * k + a] * q[b * k + b]).sqrt();
                if r.abs() > CORRELATION_WARNING {
                    warnings.push(format!(
                        "camera parameters {} and {} are correlated by {r:.3}: the block does not separate them; estimate fewer or give a priori sigmas",
                        names[b], names[a]
                    ));
                }
            }
        }
    }
    (estimates, warnings)
}

/// Standard deviations (sigma0 times the square roots of the cofactors) and reliability.
#[derive(Debug, Clone)]
pub struct Precision {
    /// Per image, the standard deviations of its parameters (radians for angles); `None`: fixed.
    pub images: Vec<Option<Vec<f64>>>,
    /// Per object point, the standard deviations of X, Y, Z (NaN for points not observed).
    pub points: Vec<[f64; 3]>,
    /// Per observation group, its reliability.
    pub groups: Vec<GroupReliability>,
    /// Sum of the redundancy numbers (n - u for least squares).
    pub redundancy_sum: f64,
    /// Seconds spent on the inverse.
    pub seconds: f64,
    /// How it was computed: exact, or approximate (option `precision_method`).
    pub method: PrecisionMethod,
    /// The approximation's bounds and its error measured on a sample (approximate only).
    pub approximation: Option<Approximation>,
}

impl Precision {
    fn compute<const B: usize, P: Projector<B>>(
        model: &mut SchurModel<B, P>,
        adjustment: &Adjustment,
        options: &Options,
    ) -> Result<Precision, String> {
        if !adjustment.status.ran() {
            return Err(format!(
                "no precision: the adjustment ended {}",
                adjustment.status.name()
            ));
        }
        let t0 = Instant::now();
        // The normal equations of the final weights, bounded as the schedule bounds them.
        let weights: Vec<f64> = model
            .groups()
            .iter()
            .zip(&adjustment.p)
            .map(|(g, &p)| {
                g.ap * p.clamp(options.normal_weight_floor, options.normal_weight_ceiling)
            })
            .collect();
        let approximate = options
            .precision_method
            .approximates(model.reduced_unknowns());
        let cof = if approximate {
            model.approximate_cofactors(&weights, options.precision_sample)
        } else {
            model.cofactors(&weights)
        }
        .map_err(|f| f.message)?;
        let s0 = adjustment.sigma0;
        let images = cof
            .images
            .iter()
            .map(|q| q.map(|q| (0..B).map(|k| s0 * q[k][k].sqrt()).collect()))
            .collect();
        let points = cof
            .points
            .iter()
            .map(|q| [0, 4, 8].map(|k| s0 * q[k].sqrt()))
            .collect();
        let groups = reliability(
            model.groups(),
            &adjustment.r,
            &cof.redundancy,
            &cof.point_influence,
            model.sigma_ref(),
            s0,
        );
        Ok(Precision {
            images,
            points,
            groups,
            redundancy_sum: cof.redundancy.iter().sum(),
            seconds: t0.elapsed().as_secs_f64(),
            method: if approximate {
                PrecisionMethod::Approximate
            } else {
                PrecisionMethod::Exact
            },
            approximation: cof.approximation,
        })
    }
}

/// One row of the image table: the name and the values.
pub type ImageRow = (String, Vec<f64>);

impl Outcome {
    pub(crate) fn new<const B: usize, P: Projector<B>>(
        adjustment: Adjustment,
        model: &mut SchurModel<B, P>,
        scene: Scene,
        control_groups: Vec<(usize, bool)>,
        options: &Options,
    ) -> Outcome {
        let timings = model.timings();
        let precision = options
            .precision
            .then(|| Precision::compute(model, &adjustment, options));
        let (shared, warnings) = shared_estimates(model, adjustment.sigma0);
        let rays = model.rays().to_vec();
        let active = rays.iter().map(|&r| r > 0).collect();
        Outcome {
            adjustment,
            scene,
            rays,
            active,
            control_groups,
            length_scale: model.length_scale(),
            sigma_ref: model.sigma_ref(),
            sparse: model.is_sparse(),
            timings,
            options: options.clone(),
            precision,
            shared,
            warnings,
            datum: None,
        }
    }

    /// The computed precision, if any.
    pub fn precision(&self) -> Option<&Precision> {
        self.precision.as_ref().and_then(|p| p.as_ref().ok())
    }

    /// The block, for project input.
    pub fn block(&self) -> Option<&Block> {
        match &self.scene {
            Scene::Block(b) => Some(b),
            Scene::Bal(_) | Scene::Colmap(_) => None,
        }
    }

    fn image_count(&self) -> usize {
        match &self.scene {
            Scene::Block(b) => b.observations.len(),
            Scene::Bal(p) => p.observations.len(),
            Scene::Colmap(m) => m.observations().len(),
        }
    }

    /// Kind, image and point of every observation group, in group order.
    pub fn group_labels(&self) -> Vec<(GroupKind, String, String)> {
        let mut labels = Vec::with_capacity(self.adjustment.p.len());
        match &self.scene {
            Scene::Block(b) => {
                for o in &b.observations {
                    labels.push((
                        GroupKind::Image,
                        b.images[o.image.0 as usize].name.clone(),
                        b.points[o.point.0 as usize].name.clone(),
                    ));
                }
                for &(ci, z) in &self.control_groups {
                    let kind = if z {
                        GroupKind::ControlZ
                    } else {
                        GroupKind::ControlXy
                    };
                    labels.push((
                        kind,
                        String::new(),
                        b.points[b.control[ci].point.0 as usize].name.clone(),
                    ));
                }
                for g in &b.gnss {
                    labels.push((
                        GroupKind::Gnss,
                        b.images[g.image.0 as usize].name.clone(),
                        String::new(),
                    ));
                }
                // A priori camera parameters, in the order bundle_model makes them.
                for cam in &b.cameras {
                    for e in cam.estimate.iter().filter(|e| e.sigma.is_some()) {
                        labels.push((
                            GroupKind::Camera,
                            cam.name.clone(),
                            PARAMETER_NAMES[e.index].to_string(),
                        ));
                    }
                }
            }
            Scene::Bal(p) => {
                for &(c, pt, _) in &p.observations {
                    labels.push((GroupKind::Image, c.to_string(), pt.to_string()));
                }
            }
            Scene::Colmap(m) => {
                for o in m.observations() {
                    labels.push((
                        GroupKind::Image,
                        m.images[o.image as usize].name.clone(),
                        m.points[o.point as usize].id.to_string(),
                    ));
                }
            }
        }
        labels
    }

    /// Column names of the image table (after `image`).
    pub fn image_columns(&self) -> &'static [&'static str] {
        match &self.scene {
            Scene::Block(_) => &["X0", "Y0", "Z0", "omega", "phi", "kappa"],
            Scene::Bal(_) => &["w1", "w2", "w3", "t1", "t2", "t3", "f", "k1", "k2"],
            Scene::Colmap(_) => &["qw", "qx", "qy", "qz", "tx", "ty", "tz"],
        }
    }

    /// The adjusted image parameters; angles of blocks divided by `angle_to_radians`; for
    /// COLMAP models the pose as in images.txt (qw, qx, qy, qz, tx, ty, tz).
    pub fn image_rows(&self, angle_to_radians: f64) -> Vec<ImageRow> {
        match &self.scene {
            Scene::Block(b) => b
                .images
                .iter()
                .map(|im| {
                    let o = im.orientation;
                    let k = angle_to_radians;
                    (
                        im.name.clone(),
                        vec![o[0], o[1], o[2], o[3] / k, o[4] / k, o[5] / k],
                    )
                })
                .collect(),
            Scene::Bal(p) => p
                .cameras
                .iter()
                .enumerate()
                .map(|(i, c)| (i.to_string(), c.to_vec()))
                .collect(),
            Scene::Colmap(m) => m
                .images
                .iter()
                .map(|im| {
                    let mut v = im.qvec.to_vec();
                    v.extend_from_slice(&im.tvec);
                    (im.name.clone(), v)
                })
                .collect(),
        }
    }

    /// Standard deviations of the image parameters in the columns and units of `image_rows`
    /// (empty for fixed images), when precision was computed.
    pub fn image_sd_rows(&self, angle_to_radians: f64) -> Option<Vec<Vec<f64>>> {
        let precision = self.precision()?;
        let block = matches!(self.scene, Scene::Block(_));
        Some(
            precision
                .images
                .iter()
                .map(|sd| match sd {
                    Some(sd) if block => sd
                        .iter()
                        .enumerate()
                        .map(|(k, &x)| if k >= 3 { x / angle_to_radians } else { x })
                        .collect(),
                    Some(sd) => sd.clone(),
                    None => Vec::new(),
                })
                .collect(),
        )
    }

    /// Standard deviations of the points of `point_rows`, when precision was computed.
    pub fn point_sd_rows(&self) -> Option<Vec<[f64; 3]>> {
        let precision = self.precision()?;
        Some(
            precision
                .points
                .iter()
                .zip(&self.active)
                .filter(|(_, &a)| a)
                .map(|(sd, _)| *sd)
                .collect(),
        )
    }

    /// The adjusted points that took part: name, coordinates, rays, resolved.
    pub fn point_rows(&self) -> Vec<(String, [f64; 3], usize, bool)> {
        let coords: Vec<(String, [f64; 3])> = match &self.scene {
            Scene::Block(b) => b.points.iter().map(|p| (p.name.clone(), p.xyz)).collect(),
            Scene::Bal(p) => p
                .points
                .iter()
                .enumerate()
                .map(|(i, x)| (i.to_string(), *x))
                .collect(),
            Scene::Colmap(m) => m.points.iter().map(|p| (p.id.to_string(), p.xyz)).collect(),
        };
        coords
            .into_iter()
            .enumerate()
            .filter(|(i, _)| self.active[*i])
            .map(|(i, (name, xyz))| (name, xyz, self.rays[i], self.adjustment.resolved[i]))
            .collect()
    }

    /// Check points: name and adjusted minus given coordinates.
    pub fn check_points(&self) -> Vec<(String, [f64; 3])> {
        let Some(b) = self.block() else {
            return Vec::new();
        };
        b.control
            .iter()
            .filter(|c| c.check && self.active[c.point.0 as usize])
            .map(|c| {
                let p = &b.points[c.point.0 as usize];
                (p.name.clone(), std::array::from_fn(|k| p.xyz[k] - c.xyz[k]))
            })
            .collect()
    }

    /// 0.5 times the sum of squared image residuals (image units), over all image groups, or
    /// over those not flagged as gross errors with `kept_only`.
    pub fn image_cost(&self, kept_only: bool) -> f64 {
        self.image_squares(kept_only).0 * 0.5
    }

    /// Reprojection RMS (image units): the square root of the mean of v_x^2 + v_y^2 over the
    /// image observations, or over those not flagged as gross errors when `kept_only`; NaN
    /// when there are none.
    pub fn image_rms(&self, kept_only: bool) -> f64 {
        let (sum, n) = self.image_squares(kept_only);
        if n == 0 {
            f64::NAN
        } else {
            (sum / n as f64).sqrt()
        }
    }

    /// Sum of v_x^2 + v_y^2 over the image groups (all, or those not flagged) and their count.
    fn image_squares(&self, kept_only: bool) -> (f64, usize) {
        let a = &self.adjustment;
        (0..self.image_count())
            .filter(|&g| !(kept_only && a.gross[g]))
            .fold((0.0, 0), |(sum, n), g| {
                (sum + a.v(g).iter().map(|v| v * v).sum::<f64>(), n + 1)
            })
    }
}
