//! The photogrammetric bundle: frame cameras with omega-phi-kappa orientations, ground control
//! and check points, on the generic Schur model.

use super::schur::{Observation, PointControl, Projector, SchurModel, SchurProblem, StepRule};
use crate::geometry::FrameCamera;
use crate::problem::Block;
use crate::robust::Options;

/// The frame camera of each image: parameters X0, Y0, Z0, omega, phi, kappa.
pub struct FrameProjector {
    cameras: Vec<FrameCamera>,
}

impl Projector<6> for FrameProjector {
    fn project(&self, image: usize, params: &[f64; 6], point: &[f64; 3]) -> [f64; 2] {
        self.cameras[image].project(params, point)
    }

    fn project_with_jacobians(
        &self,
        image: usize,
        params: &[f64; 6],
        point: &[f64; 3],
    ) -> ([f64; 2], [[f64; 6]; 2], [[f64; 3]; 2]) {
        let p = self.cameras[image].project_with_jacobians(params, point);
        (p.xy, p.d_orientation, p.d_point)
    }

    fn centre(&self, params: &[f64; 6]) -> [f64; 3] {
        [params[0], params[1], params[2]]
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
    let problem = SchurProblem {
        params: block.images.iter().map(|im| im.orientation).collect(),
        fixed: block.images.iter().map(|im| im.fixed).collect(),
        points: block.points.iter().map(|p| p.xyz).collect(),
        observations,
        control,
        sigma_ref: block.sigma_ref,
        length_scale: block.flying_height,
        gauge_freedom: 0,
        image_names: block.images.iter().map(|im| im.name.clone()).collect(),
        point_names: block.points.iter().map(|p| p.name.clone()).collect(),
    };
    let projector = FrameProjector {
        cameras: block
            .images
            .iter()
            .map(|im| block.cameras[im.camera.0 as usize].model)
            .collect(),
    };
    Ok((
        SchurModel::new(problem, projector, options, StepRule::GaussNewton)?,
        sources,
    ))
}

/// Copy the adjusted values of `problem` into `block`.
pub fn write_back(block: &mut Block, problem: &SchurProblem<6>) {
    for (im, o) in block.images.iter_mut().zip(&problem.params) {
        im.orientation = *o;
    }
    for (p, x) in block.points.iter_mut().zip(&problem.points) {
        p.xyz = *x;
    }
}
