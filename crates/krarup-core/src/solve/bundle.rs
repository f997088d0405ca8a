//! The photogrammetric bundle: frame cameras with omega-phi-kappa orientations, ground control
//! and check points, on the generic Schur model.

use super::schur::{
    CentreObservation, Observation, PointControl, Projector, SchurModel, SchurProblem,
    SharedJacobian, SharedLayout, SharedPrior, StepRule,
};
use crate::geometry::{Calibration, OpkRotation, PARAMETER_NAMES};
use crate::problem::{Block, BlockError};
use crate::robust::{DatumChoice, Options};

/// The frame camera of each image: parameters X0, Y0, Z0, omega, phi, kappa; the free camera
/// parameters (self-calibration) are the shared parameters, camera after camera.
pub struct FrameProjector {
    /// Camera of each image.
    camera_of: Vec<usize>,
    /// Calibration of each camera, kept current with the shared parameters.
    cameras: Vec<Calibration>,
    /// The free parameters of each camera (indices into PARAMETER_NAMES).
    layout: SharedLayout,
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
    type Frame = OpkRotation;
    fn frame(&self, _: usize, params: &[f64; 6]) -> OpkRotation {
        OpkRotation::new(params[3], params[4], params[5])
    }
    fn project_in(
        &self,
        rot: &OpkRotation,
        image: usize,
        params: &[f64; 6],
        point: &[f64; 3],
    ) -> [f64; 2] {
        let cal = self.calibration(image);
        if self.plain[self.camera_of[image]] {
            cal.frame().project_rotated(rot, params, point)
        } else {
            cal.project_rotated_with_jacobians(rot, params, point)
                .projection
                .xy
        }
    }

    fn project_in_with_jacobians(
        &self,
        rot: &OpkRotation,
        image: usize,
        params: &[f64; 6],
        point: &[f64; 3],
    ) -> ([f64; 2], [[f64; 6]; 2], [[f64; 3]; 2]) {
        let cal = self.calibration(image);
        let p = if self.plain[self.camera_of[image]] {
            cal.frame()
                .project_rotated_with_jacobians(rot, params, point)
        } else {
            cal.project_rotated_with_jacobians(rot, params, point)
                .projection
        };
        (p.xy, p.d_orientation, p.d_point)
    }

    fn centre(&self, params: &[f64; 6]) -> [f64; 3] {
        [params[0], params[1], params[2]]
    }

    /// Projection centres in object units, angles (radians) times the length scale: the
    /// displacement of the image's rays at the block's viewing distance.
    fn correction_size(&self, d: &[f64; 6], length: f64) -> f64 {
        // f64::max drops a NaN: a correction that is not finite must reach the schedule
        if d.iter().any(|x| x.is_nan()) {
            return f64::NAN;
        }
        let centre = d[0].abs().max(d[1].abs()).max(d[2].abs());
        let angle = d[3].abs().max(d[4].abs()).max(d[5].abs());
        centre.max(angle * length)
    }

    fn image_distance(&self, image: usize) -> Option<f64> {
        Some(self.calibration(image).values[0])
    }

    fn shared_count(&self) -> usize {
        self.layout.count()
    }

    fn shared_width(&self) -> usize {
        self.layout.width()
    }

    fn shared_names(&self) -> Vec<String> {
        self.layout
            .names(&self.names, |_, k| PARAMETER_NAMES[k].to_string())
    }

    fn shared_values(&self) -> Vec<f64> {
        self.layout
            .values(self.cameras.iter().map(|c| c.values.as_slice()))
    }

    fn set_shared(&mut self, values: &[f64]) {
        self.layout.set(
            values,
            self.cameras.iter_mut().map(|c| c.values.as_mut_slice()),
        );
    }

    fn shared_jacobian_in(
        &self,
        rot: &OpkRotation,
        image: usize,
        params: &[f64; 6],
        point: &[f64; 3],
    ) -> SharedJacobian {
        let camera = self.camera_of[image];
        if !self.layout.is_free(camera) {
            return SharedJacobian::NONE;
        }
        let p = self
            .calibration(image)
            .project_rotated_with_jacobians(rot, params, point);
        self.layout
            .jacobian(camera, [&p.d_camera[0], &p.d_camera[1]])
    }
}

/// The bundle adjustment of a [`Block`].
pub type BundleModel = SchurModel<6, FrameProjector>;

/// The minimal datum of a free network: all six parameters of the image with the most
/// observations, and of the image sharing points with it whose approximate centre is farthest
/// from its own, the one centre coordinate along which they differ most (the scale). Returns
/// the held (image, parameter) pairs and their description.
fn free_datum(block: &Block) -> Result<(Vec<(u32, usize)>, String), String> {
    let n = block.images.len();
    let mut count = vec![0usize; n];
    let mut images_of_point: Vec<Vec<usize>> = vec![Vec::new(); block.points.len()];
    for o in &block.observations {
        count[o.image.0 as usize] += 1;
        images_of_point[o.point.0 as usize].push(o.image.0 as usize);
    }
    let free = |i: usize| !block.images[i].fixed;
    let a = (0..n)
        .filter(|&i| free(i))
        .max_by_key(|&i| (count[i], std::cmp::Reverse(i)))
        .ok_or("a free network needs free images")?;
    let mut shared = vec![0usize; n];
    for list in &images_of_point {
        if list.contains(&a) {
            for &i in list {
                shared[i] += 1;
            }
        }
    }
    let ca = &block.images[a].orientation;
    let distance = |i: usize| {
        let c = &block.images[i].orientation;
        ((c[0] - ca[0]).powi(2) + (c[1] - ca[1]).powi(2) + (c[2] - ca[2]).powi(2)).sqrt()
    };
    let b = (0..n)
        .filter(|&i| i != a && free(i) && shared[i] >= 5)
        .max_by(|&i, &j| distance(i).total_cmp(&distance(j)))
        .ok_or_else(|| {
            format!(
                "a free network needs a second image sharing at least 5 points with image '{}'",
                block.images[a].name
            )
        })?;
    let cb = &block.images[b].orientation;
    let axis = (0..3)
        .max_by(|&i, &j| (cb[i] - ca[i]).abs().total_cmp(&(cb[j] - ca[j]).abs()))
        .unwrap_or(0);
    let mut held: Vec<(u32, usize)> = (0..6).map(|k| (a as u32, k)).collect();
    held.push((b as u32, axis));
    let names = ["X0", "Y0", "Z0"];
    let text = format!(
        "free network: image '{}' (all six orientation parameters) and {} of image '{}' held at their approximate values; ground control not used",
        block.images[a].name, names[axis], block.images[b].name
    );
    Ok((held, text))
}

/// Build the model of `block`; also returns, for each control group, (control index, is
/// height), and the description of a free datum.
pub fn bundle_model(
    block: &Block,
    options: &Options,
) -> Result<(BundleModel, Vec<(usize, bool)>, Option<String>), BlockError> {
    let free_network = options.datum == DatumChoice::Free;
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
        if c.check || rays[c.point.0 as usize] == 0 || free_network {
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
        fixed_parameters: Vec::new(),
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
        next += cam.estimate.len();
    }
    problem.shared_priors = shared_priors;
    let datum = if free_network {
        let (held, text) = free_datum(block).map_err(BlockError::NoDatum)?;
        problem.fixed_parameters = held;
        Some(text)
    } else {
        None
    };
    let projector = FrameProjector {
        camera_of: block.images.iter().map(|im| im.camera.0 as usize).collect(),
        cameras: block.cameras.iter().map(|c| c.calibration).collect(),
        plain: block
            .cameras
            .iter()
            .map(|c| c.calibration.is_plain() && c.estimate.is_empty())
            .collect(),
        layout: SharedLayout::new(
            block
                .cameras
                .iter()
                .map(|c| c.estimate.iter().map(|e| e.index).collect())
                .collect(),
        ),
        names: block.cameras.iter().map(|c| c.name.clone()).collect(),
    };
    Ok((
        SchurModel::new(problem, projector, options, StepRule::GaussNewton)
            .map_err(BlockError::Options)?,
        sources,
        datum,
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

#[cfg(test)]
mod tests {
    use super::{FrameProjector, Projector, SharedLayout};
    use crate::geometry::{Calibration, FrameCamera};

    #[test]
    fn frame_corrections_are_sized_in_object_units() {
        let projector = FrameProjector {
            camera_of: vec![0],
            cameras: vec![Calibration::new(FrameCamera {
                principal_distance: 153.0,
                x0: 0.0,
                y0: 0.0,
            })],
            layout: SharedLayout::new(vec![Vec::new()]),
            plain: vec![true],
            names: vec!["cam".into()],
        };
        // centres in object units, angles (radians) times the length
        let size = |d: [f64; 6]| projector.correction_size(&d, 1500.0);
        assert_eq!(size([0.0, -0.02, 0.01, 0.0, 0.0, 0.0]), 0.02);
        assert!((size([0.001, 0.0, 0.0, 0.0, -2e-5, 1e-5]) - 0.03).abs() < 1e-15);
        assert!(size([0.0, 0.0, 0.0, f64::NAN, 0.0, 0.0]).is_nan());
        // the shared parameters' image shift is turned into an angle by the principal distance
        assert_eq!(projector.image_distance(0), Some(153.0));
    }
}
