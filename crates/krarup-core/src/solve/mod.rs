//! Evaluation, Schur complement, linear solvers and the Gauss-Newton / Levenberg-Marquardt step.

mod bundle;
mod reduced;
mod small;

pub use bundle::{BundleModel, Timings};
pub use reduced::{BlockPattern, ReducedSolver};

use crate::problem::{Block, BlockError};
use crate::robust::{run_schedule, Adjustment, Options, TraceEntry};

/// The result of adjusting a block: the schedule's outcome and the adjusted block.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// Status, trace, residuals, weights and gross errors.
    pub adjustment: Adjustment,
    /// The block with adjusted orientations and points.
    pub block: Block,
    /// Image observations per point.
    pub rays: Vec<usize>,
    /// Whether each point took part (observed in at least one image).
    pub active: Vec<bool>,
    /// For each control group after the image groups: (control index, is height).
    pub control_groups: Vec<(usize, bool)>,
    /// The length the convergence rule used (flying height or its estimate).
    pub length_scale: f64,
    /// Whether the sparse Cholesky solved the reduced system.
    pub sparse: bool,
    /// Time per part of the solver.
    pub timings: Timings,
    /// The options of the run.
    pub options: Options,
}

/// Adjust `block` with `options`, calling `observer` after each iteration.
pub fn adjust(
    block: Block,
    options: &Options,
    observer: &mut dyn FnMut(&TraceEntry),
) -> Result<Outcome, BlockError> {
    options.validate().map_err(BlockError::Options)?;
    block.check_geometry()?;
    let mut model = BundleModel::new(block, options).map_err(BlockError::Options)?;
    let adjustment = run_schedule(&mut model, options, observer);
    let rays = model.rays().to_vec();
    let active = rays.iter().map(|&r| r > 0).collect();
    let control_groups = model.control_group_sources();
    let timings = model.timings();
    let sparse = model.is_sparse();
    let length_scale = crate::robust::Model::length_scale(&model);
    Ok(Outcome {
        adjustment,
        block: model.into_block(),
        rays,
        active,
        control_groups,
        length_scale,
        sparse,
        timings,
        options: options.clone(),
    })
}
