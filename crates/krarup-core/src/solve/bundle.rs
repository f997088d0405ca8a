//! The photogrammetric bundle: frame cameras with omega-phi-kappa orientations, ground control
//! and check points, on the generic Schur model.

use super::schur::{
    CentreObservation, Observation, PointControl, Projector, SchurModel, SchurProblem,
    SharedJacobian, SharedPrior, StepRule,
};
use crate::geometry::{Calibration, PARAMETER_NAMES};
use crate::problem::Block;
use crate::robust::Options;

/// The frame camera of each image: parameters X0, Y0, Z0, omega, phi, kappa; the free camera
/// parameters (self-calibration) are the shared parameters, camera after camera.
pub struct FrameProjector {
    /// Camera of each image.
    camera_of: Vec<usize>,
    /// Calibration of each camera, kept current with the shared parameters.
    cameras: Vec<Calibration>,
    /// Per camera: its free parameters (indices into PARAMETER_NAMES) and its first shared index.
    free: Vec<(Vec<usize>, usize)>,
    /// Per camera: no distortion and nothing free (the plain collinearity equations).
    plain: Vec<bool>,
    /// Names of the cameras.
    names: Vec<String>,
}

impl FrameProjector {
    /// The current calibration of each camera.
    pub fn calibrations(&self) -> &[Calibration] {
        &self.cameras
    }

    fn calibration(&self, image: usize) -> &Calibration {
        &self.cameras[self.camera_of[image]]
    }
}

impl Projector<6> for FrameProjector {
    fn project(&self, image: usize, params: &[f64; 6], point: &[f64; 3]) -> [f64; 2] {
        let cal = self.calibration(image);
        if self.plain[self.camera_of[image]] {
            cal.frame().project(params, point)
        } else {
            cal.project(params, point)
        }
    }

    fn project_with_jacobians(
        &self,
        image: usize,
        params: &[f64; 6],
        point: &[f64; 3],
    ) -> ([f64; 2], [[f64; 6]; 2], [[f64; 3]; 2]) {
        let cal = self.calibration(image);
        let p = if self.plain[self.camera_of[image]] {
            cal.frame().project_with_jacobians(params, point)
        } else {
            cal.project_with_jacobians(params, point).projection
        };
        (p.xy, p.d_orientation, p.d_point)
    }

    fn centre(&self, params: &[f64; 6]) -> [f64; 3] {
        [params[0], params[1], params[2]]
    }

    fn shared_count(&self) -> usize {
        self.free.iter().map(|(f, _)| f.len()).sum()
    }

    fn shared_names(&self) -> Vec<String> {
        self.free
            .iter()
            .zip(&self.names)
            .flat_map(|((f, _), name)| {
                f.iter()
                    .map(move |&k| format!("{name}.{}", PARAMETER_NAMES[k]))
            })
            .collect()
    }

    fn shared_values(&self) -> Vec<f64> {
        self.free
            .iter()
            .zip(&self.cameras)
            .flat_map(|((f, _), cal)| f.iter().map(|&k| cal.values[k]))
            .collect()
    }

    fn set_shared(&mut self, values: &[f64]) {
        for ((f, start), cal) in self.free.iter().zip(self.cameras.iter_mut()) {
            for (a, &k) in f.iter().enumerate() {
                cal.values[k] = values[start + a];
            }
        }
    }

    fn shared_jacobian(&self, image: usize, params: &[f64; 6], point: &[f64; 3]) -> SharedJacobian {
        let (free, start) = &self.free[self.camera_of[image]];
        if free.is_empty() {
            return SharedJacobian::NONE;
        }
        let p = self
            .calibration(image)
            .project_with_jacobians(params, point);
        let mut out = SharedJacobian {
            start: *start,
            count: free.len(),
            ..SharedJacobian::NONE
        };
        for (a, &k) in free.iter().enumerate() {
            out.d[0][a] = p.d_camera[0][k];
            out.d[1][a] = p.d_camera[1][k];
        }
        out
    }
}

/// The bundle adjustment of a [`Block`].
pub type BundleModel = SchurModel<6, FrameProjector>;

/// Build the model of `block`; also returns, for each control group, (control index, is height).
pub fn bundle_model(
    block: &Block,
    options: &Options,
) -> Result<(BundleModel, Vec<(usize, bool)>), String> {
    let rays = block.rays();
    let observations = block
        .observations
        .iter()
        .map(|o| Observation {
            image: o.image.0,
            point: o.point.0,
            xy: o.xy,
            ap: (block.sigma_ref / o.sigma).powi(2),
        })
        .collect();
    let mut control = Vec::new();
    let mut sources = Vec::new();
    for (ci, c) in block.control.iter().enumerate() {
        if c.check || rays[c.point.0 as usize] == 0 {
            continue;
        }
        for (sigma, z) in [(c.sigma_xy, false), (c.sigma_z, true)] {
            if let Some(s) = sigma {
                control.push(PointControl {
                    point: c.point.0,
                    z,
                    given: c.xyz,
                    ap: (block.sigma_ref / s).powi(2),
                });
                sources.push((ci, z));
            }
        }
    }
    let mut problem = SchurProblem {
        params: block.images.iter().map(|im| im.orientation).collect(),
        fixed: block.images.iter().map(|im| im.fixed).collect(),
        points: block.points.iter().map(|p| p.xyz).collect(),
        observations,
        control,
        centres: block
            .gnss
            .iter()
            .map(|g| CentreObservation {
                image: g.image.0,
                given: g.xyz,
                ap: (block.sigma_ref / g.sigma).powi(2),
            })
            .collect(),
        shared_priors: Vec::new(),
        sigma_ref: block.sigma_ref,
        length_scale: block.flying_height,
        gauge_freedom: 0,
        image_names: block.images.iter().map(|im| im.name.clone()).collect(),
        point_names: block.points.iter().map(|p| p.name.clone()).collect(),
    };
    let mut free = Vec::with_capacity(block.cameras.len());
    let mut shared_priors = Vec::new();
    let mut next = 0;
    for cam in &block.cameras {
        for (a, e) in cam.estimate.iter().enumerate() {
            if let Some(sigma) = e.sigma {
                shared_priors.push(SharedPrior {
                    index: next + a,
                    value: cam.calibration.values[e.index],
                    ap: (block.sigma_ref / sigma).powi(2),
                });
            }
        }
        free.push((cam.estimate.iter().map(|e| e.index).collect(), next));
        next += cam.estimate.len();
    }
    problem.shared_priors = shared_priors;
    let projector = FrameProjector {
        camera_of: block.images.iter().map(|im| im.camera.0 as usize).collect(),
        cameras: block.cameras.iter().map(|c| c.calibration).collect(),
        plain: block
            .cameras
            .iter()
            .map(|c| c.calibration.is_plain() && c.estimate.is_empty())
            .collect(),
        free,
        names: block.cameras.iter().map(|c| c.name.clone()).collect(),
    };
    Ok((
        SchurModel::new(problem, projector, options, StepRule::GaussNewton)?,
        sources,
    ))
}

/// Copy the adjusted values of `model` into `block`.
pub fn write_back(block: &mut Block, model: &BundleModel) {
    for (cam, cal) in block
        .cameras
        .iter_mut()
        .zip(model.projector().calibrations())
    {
        cam.calibration = *cal;
        cam.model = cal.frame();
    }
    let problem = model.problem();
    for (im, o) in block.images.iter_mut().zip(&problem.params) {
        im.orientation = *o;
    }
    for (p, x) in block.points.iter_mut().zip(&problem.points) {
        p.xyz = *x;
    }
}
