//! Evaluation, Schur complement, linear solvers and the Gauss-Newton / Levenberg-Marquardt step.

mod bundle;
mod colmap;
mod reduced;
mod schur;
mod small;

pub use bundle::{bundle_model, write_back, BundleModel, FrameProjector};
pub use colmap::{adjust_colmap, ColmapProjector};
pub use reduced::{BlockPattern, ReducedSolver};
pub use schur::{
    Approximation, Cofactors, Observation, PointControl, Projector, SchurModel, SchurProblem,
    StepRule, Timings, SAMPLE_SEED,
};

mod outcome;

pub use outcome::{Outcome, Precision, Scene, SharedEstimate};

use crate::geometry::{
    bal_centre, bal_project_rotated, bal_project_rotated_with_jacobians, AngleAxisRotation,
};
use crate::io::BalProblem;
use crate::problem::{Block, BlockError};
use crate::robust::{run_schedule, DatumChoice, Options, TraceEntry};
use std::ops::ControlFlow;

/// Adjust `block` with `options`, calling `observer` after each iteration.
pub fn adjust(
    mut block: Block,
    options: &Options,
    observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
) -> Result<Outcome, BlockError> {
    options.validate().map_err(BlockError::Options)?;
    block.check_geometry_with(options.datum == DatumChoice::Control)?;
    let (mut model, control_groups, datum) = bundle_model(&block, options)?;
    let adjustment = run_schedule(&mut model, options, observer);
    write_back(&mut block, &model);
    let mut outcome = Outcome::new(
        adjustment,
        &mut model,
        Scene::Block(block),
        control_groups,
        options,
    );
    outcome.datum = datum;
    Ok(outcome)
}

/// The BAL camera model on the generic Schur model: all nine parameters of each camera free.
pub struct BalProjector;

impl Projector<9> for BalProjector {
    type Frame = AngleAxisRotation;
    fn frame(&self, _image: usize, params: &[f64; 9]) -> AngleAxisRotation {
        AngleAxisRotation::new(&[params[0], params[1], params[2]])
    }
    fn project_in(
        &self,
        rot: &AngleAxisRotation,
        _image: usize,
        params: &[f64; 9],
        point: &[f64; 3],
    ) -> [f64; 2] {
        bal_project_rotated(rot, params, point)
    }
    fn project_in_with_jacobians(
        &self,
        rot: &AngleAxisRotation,
        _image: usize,
        params: &[f64; 9],
        point: &[f64; 3],
    ) -> ([f64; 2], [[f64; 9]; 2], [[f64; 3]; 2]) {
        bal_project_rotated_with_jacobians(rot, params, point)
    }
    fn centre(&self, params: &[f64; 9]) -> [f64; 3] {
        bal_centre(params)
    }

    fn correction_size(&self, d: &[f64; 9], length: f64) -> f64 {
        // f64::max drops a NaN: a correction that is not finite must reach the schedule
        if d.iter().any(|x| x.is_nan()) {
            return f64::NAN;
        }
        let angle = d[0].abs().max(d[1].abs()).max(d[2].abs());
        let shift = d[3].abs().max(d[4].abs()).max(d[5].abs());
        shift.max(angle * length)
    }
}

/// Adjust a BAL problem (no control, no datum: Levenberg-Marquardt throughout), with image
/// sigma `sigma` (pixels).
pub fn adjust_bal(
    mut bal: BalProblem,
    options: &Options,
    sigma: f64,
    observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
) -> Result<Outcome, BlockError> {
    options.validate().map_err(BlockError::Options)?;
    let problem = SchurProblem::structure_from_motion(
        bal.cameras.clone(),
        vec![false; bal.cameras.len()],
        bal.points.clone(),
        bal.observations.iter().copied(),
        sigma,
        (0..bal.cameras.len()).map(|i| i.to_string()).collect(),
        (0..bal.points.len()).map(|i| i.to_string()).collect(),
    )?;
    let mut model = SchurModel::new(problem, BalProjector, options, StepRule::LevenbergMarquardt)
        .map_err(BlockError::Options)?;
    let adjustment = run_schedule(&mut model, options, observer);
    bal.cameras = model.problem().params.clone();
    bal.points = model.problem().points.clone();
    Ok(Outcome::new(
        adjustment,
        &mut model,
        Scene::Bal(bal),
        Vec::new(),
        options,
    ))
}
