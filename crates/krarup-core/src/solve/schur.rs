//! The generic bundle model: image parameter blocks of `B` unknowns, object points of three,
//! image observations through a camera model ([`Projector`]), and control on the points. The
//! points are eliminated by the Schur complement; the reduced system goes to [`ReducedSolver`].

use std::time::Instant;

use rayon::prelude::*;

use super::reduced::{BlockPattern, ReducedSolver, SolverKind};
use super::small::inverse_spd3;

mod approximate;
mod border;
mod inexact;
mod precision;

use crate::problem::BlockError;
use crate::robust::{
    GroupInfo, GroupKind, LinearSolver, Model, ModelFailure, Options, PrecisionMethod, Status,
    StepReport,
};
pub use approximate::{Approximation, SAMPLE_SEED};
pub use border::{SharedJacobian, SharedLayout, SharedPrior, SharedRows};
pub use precision::Cofactors;

/// The least Levenberg-Marquardt damping a step is given.
const LAMBDA_FLOOR: f64 = 1e-10;

/// A camera model: image coordinates of a point from an image's parameter block.
pub trait Projector<const B: usize>: Sync {
    /// What all observations of one image share (a rotation matrix, say), computed once per
    /// image each time all observations are evaluated.
    type Frame: Send + Sync;
    /// The frame of image `image` with parameters `params`.
    fn frame(&self, image: usize, params: &[f64; B]) -> Self::Frame;
    /// Image coordinates of `point` in image `image` with parameters `params` and their frame.
    fn project_in(
        &self,
        frame: &Self::Frame,
        image: usize,
        params: &[f64; B],
        point: &[f64; 3],
    ) -> [f64; 2];
    /// Image coordinates with d/d(params) and d/d(point), in the image's frame.
    fn project_in_with_jacobians(
        &self,
        frame: &Self::Frame,
        image: usize,
        params: &[f64; B],
        point: &[f64; 3],
    ) -> ([f64; 2], [[f64; B]; 2], [[f64; 3]; 2]);
    /// Image coordinates of `point` in image `image` with parameters `params`.
    fn project(&self, image: usize, params: &[f64; B], point: &[f64; 3]) -> [f64; 2] {
        self.project_in(&self.frame(image, params), image, params, point)
    }
    /// Image coordinates with d/d(params) and d/d(point).
    fn project_with_jacobians(
        &self,
        image: usize,
        params: &[f64; B],
        point: &[f64; 3],
    ) -> ([f64; 2], [[f64; B]; 2], [[f64; 3]; 2]) {
        self.project_in_with_jacobians(&self.frame(image, params), image, params, point)
    }
    /// The projection centre of an image (for the viewing-distance estimate).
    fn centre(&self, params: &[f64; B]) -> [f64; 3];
    /// The size of the correction `d` to an image's parameters for the convergence test, in
    /// object units (`length` converts radians). 0 by default: the images are not watched.
    fn correction_size(&self, d: &[f64; B], length: f64) -> f64 {
        let _ = (d, length);
        0.0
    }
    /// The image distance (principal distance, focal length) of an image's camera, which
    /// turns the image displacement a correction of shared parameters causes into an angle.
    /// `None` by default: the shared parameters are not watched.
    fn image_distance(&self, image: usize) -> Option<f64> {
        let _ = image;
        None
    }
    /// Number of parameters shared between images (free camera parameters); none by default.
    fn shared_count(&self) -> usize {
        0
    }
    /// Names of the shared parameters, for messages and results.
    fn shared_names(&self) -> Vec<String> {
        Vec::new()
    }
    /// The most shared parameters one observation depends on (the columns the slots' shared
    /// Jacobians are stored with).
    fn shared_width(&self) -> usize {
        self.shared_count().min(border::MAX_SHARED)
    }
    /// Current values of the shared parameters.
    fn shared_values(&self) -> Vec<f64> {
        Vec::new()
    }
    /// Replace the values of the shared parameters.
    fn set_shared(&mut self, values: &[f64]) {
        let _ = values;
    }
    /// The shared parameters an observation in `image` depends on, with its Jacobian (a model
    /// with shared parameters implements [`Projector::shared_jacobian_in`]).
    fn shared_jacobian(&self, image: usize, params: &[f64; B], point: &[f64; 3]) -> SharedJacobian {
        self.shared_jacobian_in(&self.frame(image, params), image, params, point)
    }
    /// The same in the image's frame.
    fn shared_jacobian_in(
        &self,
        frame: &Self::Frame,
        image: usize,
        params: &[f64; B],
        point: &[f64; 3],
    ) -> SharedJacobian {
        let _ = (frame, image, params, point);
        SharedJacobian::NONE
    }
    /// Image coordinates with all three Jacobians, in the image's frame: a model with shared
    /// parameters may compute them in one go.
    #[allow(clippy::type_complexity)]
    fn project_in_with_all_jacobians(
        &self,
        frame: &Self::Frame,
        image: usize,
        params: &[f64; B],
        point: &[f64; 3],
    ) -> ([f64; 2], [[f64; B]; 2], [[f64; 3]; 2], SharedJacobian) {
        let (xy, jc, jp) = self.project_in_with_jacobians(frame, image, params, point);
        let shared = self.shared_jacobian_in(frame, image, params, point);
        (xy, jc, jp, shared)
    }
}

/// One image observation of the generic model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Image index.
    pub image: u32,
    /// Point index.
    pub point: u32,
    /// Observed image coordinates.
    pub xy: [f64; 2],
    /// A priori weight of the group.
    pub ap: f64,
}

/// A control group on one object point: planimetry (X, Y) or height (Z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointControl {
    /// Point index.
    pub point: u32,
    /// Height (Z) rather than planimetry (X, Y).
    pub z: bool,
    /// Given coordinates (only the observed ones are used).
    pub given: [f64; 3],
    /// A priori weight of the group.
    pub ap: f64,
}

/// An observed projection centre: the first three parameters of one image (X0, Y0, Z0), one
/// group of three components.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CentreObservation {
    /// Image index.
    pub image: u32,
    /// Observed X0, Y0, Z0.
    pub given: [f64; 3],
    /// A priori weight of the group.
    pub ap: f64,
}

/// How each iteration's step is taken.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StepRule {
    /// Gauss-Newton; only a step that would increase the weighted sum of squares is retried
    /// with Levenberg-Marquardt damping (good approximations: docs/method.md, "One iteration").
    GaussNewton,
    /// Levenberg-Marquardt throughout, the damping carried from step to step (poor starting
    /// values, no datum: the damping also fixes the gauge).
    LevenbergMarquardt,
}

/// The data of a generic bundle problem.
#[derive(Debug, Clone)]
pub struct SchurProblem<const B: usize> {
    /// Parameters of each image.
    pub params: Vec<[f64; B]>,
    /// Whether each image's parameters are held fixed.
    pub fixed: Vec<bool>,
    /// Single parameters held fixed (image, parameter index): a minimal datum.
    pub fixed_parameters: Vec<(u32, usize)>,
    /// Object points.
    pub points: Vec<[f64; 3]>,
    /// Image observations.
    pub observations: Vec<Observation>,
    /// Control groups, after the image groups.
    pub control: Vec<PointControl>,
    /// Observed projection centres (for projectors whose first three parameters are the
    /// centre), groups after the control groups.
    pub centres: Vec<CentreObservation>,
    /// A priori values of shared (camera) parameters, groups after the centres.
    pub shared_priors: Vec<SharedPrior>,
    /// A priori sigma of unit weight.
    pub sigma_ref: f64,
    /// The convergence length (flying height); `None`: the viewing-distance estimate.
    pub length_scale: Option<f64>,
    /// Parameters the observations cannot fix (7 for a similarity datum without control);
    /// subtracted from the unknowns in the redundancy.
    pub gauge_freedom: usize,
    /// Names of the images and points, for messages.
    pub image_names: Vec<String>,
    /// Names of the points, for messages.
    pub point_names: Vec<String>,
}

impl<const B: usize> SchurProblem<B> {
    /// A structure-from-motion problem: no control, no datum (gauge freedom 7), every image
    /// observation with the a priori weight 1 (sigma `sigma` in pixels). A point that only one
    /// image observes is refused: nothing fixes its depth.
    pub fn structure_from_motion(
        params: Vec<[f64; B]>,
        fixed: Vec<bool>,
        points: Vec<[f64; 3]>,
        observations: impl Iterator<Item = (u32, u32, [f64; 2])>,
        sigma: f64,
        image_names: Vec<String>,
        point_names: Vec<String>,
    ) -> Result<Self, BlockError> {
        let observations: Vec<Observation> = observations
            .map(|(image, point, xy)| Observation {
                image,
                point,
                xy,
                ap: 1.0,
            })
            .collect();
        let mut rays = vec![0usize; points.len()];
        for o in &observations {
            rays[o.point as usize] += 1;
        }
        if let Some(i) = rays.iter().position(|&r| r == 1) {
            return Err(BlockError::SingleRay(point_names[i].clone()));
        }
        Ok(SchurProblem {
            params,
            fixed,
            fixed_parameters: Vec::new(),
            points,
            observations,
            control: Vec::new(),
            centres: Vec::new(),
            shared_priors: Vec::new(),
            sigma_ref: sigma,
            length_scale: None,
            gauge_freedom: 7,
            image_names,
            point_names,
        })
    }
}

/// Seconds spent in each part of the solver, summed over all iterations.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Timings {
    /// Residuals and Jacobians.
    pub evaluation: f64,
    /// Point blocks, Schur complement and back substitution.
    pub schur: f64,
    /// Factorisation and solution of the reduced system.
    pub factorization: f64,
    /// Steps taken (including damped retries).
    pub solves: usize,
    /// Conjugate-gradient iterations (iterative solver and inexact steps).
    pub cg_iterations: usize,
    /// Reduced systems damped more on their diagonal and factorised again (see [`REDAMPINGS`]).
    pub redampings: usize,
    /// Steps solved inexactly, without forming the reduced system (`reweighting_tolerance`).
    pub inexact_steps: usize,
}

/// Compressed lists: items of entry i are `items[ptr[i]..ptr[i + 1]]`.
struct Lists {
    ptr: Vec<usize>,
    items: Vec<u32>,
}

impl Lists {
    fn build(n: usize, keys: impl Iterator<Item = (usize, u32)> + Clone) -> Lists {
        let mut ptr = vec![0usize; n + 1];
        for (k, _) in keys.clone() {
            ptr[k + 1] += 1;
        }
        for i in 0..n {
            ptr[i + 1] += ptr[i];
        }
        let mut fill = ptr.clone();
        let mut items = vec![0u32; ptr[n]];
        for (k, v) in keys {
            items[fill[k]] = v;
            fill[k] += 1;
        }
        Lists { ptr, items }
    }
    fn get(&self, i: usize) -> &[u32] {
        &self.items[self.ptr[i]..self.ptr[i + 1]]
    }
}

#[derive(Clone, Copy)]
struct Eval<const B: usize> {
    v: [f64; 2],
    jc: [[f64; B]; 2],
    jp: [[f64; 3]; 2],
}

/// A linear step: corrections and the decrease of the weighted sum of squares it predicts.
struct LinearStep<const B: usize> {
    dc: Vec<[f64; B]>,
    dp: Vec<[f64; 3]>,
    dg: Vec<f64>,
    predicted: f64,
    /// The damping of the image parameters: more than asked for where the reduced system
    /// needed it (see [`REDAMPINGS`]).
    image_damping: f64,
}

/// Levenberg-Marquardt: how often a reduced system that is not positive definite (the gauge
/// of a problem without datum, at a small damping) is damped ten times more on its diagonal
/// and factorised again, before the step is given up. The points keep their damping, so the
/// reduced system need not be summed again; the step is that of a system damped more on the
/// image parameters than on the points, still a descent direction.
const REDAMPINGS: usize = 3;

/// The generic bundle model, ready for the schedule.
pub struct SchurModel<const B: usize, P: Projector<B>> {
    problem: SchurProblem<B>,
    projector: P,
    groups: Vec<GroupInfo>,
    /// Reduced-system index of each image (None: fixed).
    free: Vec<Option<u32>>,
    /// Observations in slot order (sorted by point); slot s holds observation `slot_obs[s]`.
    slot_obs: Vec<u32>,
    /// Slots of each point (contiguous).
    point_slots: Vec<(usize, usize)>,
    /// The points in slot order: the slots of `point_order[q]` follow those of
    /// `point_order[q - 1]`.
    point_order: Vec<u32>,
    /// Reduced-system index of each slot's image (`u32::MAX`: fixed image).
    slot_free: Vec<u32>,
    /// The point of each slot (a lookup of the observation would be a cache miss per slot).
    slot_point: Vec<u32>,
    /// The image and the observed coordinates of each slot, for the evaluations, which go
    /// along the slots (point by point) while the observations are in the input's order.
    slot_observed: Vec<(u32, [f64; 2])>,
    /// Slots of each free image.
    image_slots: Lists,
    /// Control groups of each point.
    point_control: Lists,
    control_offsets: Vec<usize>,
    /// Slot pairs of each block of the reduced system.
    block_pairs: Lists,
    pair_slots: Vec<(u32, u32)>,
    diagonal_block: Vec<bool>,
    /// The pairs in point order, for a small reduced system (see [`PointMajor`]).
    point_major: Option<PointMajor>,
    solver: ReducedSolver,
    rays: Vec<usize>,
    active: Vec<bool>,
    length_scale: f64,
    resolve_bound: f64,
    max_retries: usize,
    /// Exact or approximate redundancy numbers for the methods that need them every iteration.
    precision_method: PrecisionMethod,
    rule: StepRule,
    lambda: f64,
    /// Relative residual to which steps may be solved (0: exactly; see `inexact`).
    step_tolerance: f64,
    /// Conjugate-gradient iterations an inexact step may take.
    inexact_max_cg: usize,
    /// When to renew the preconditioner of inexact steps (see [`inexact::Renewal`]).
    renewal: inexact::Renewal,
    timings: Timings,
    wy_buffer: Vec<([[f64; B]; 3], [[f64; 3]; B])>,
    eval_buffer: Vec<Eval<B>>,
    shared_buffer: SharedRows,
    block_buffer: Vec<f64>,
    /// V^-1 of each point from the last linear solve.
    vinv_buffer: Vec<[f64; 9]>,
    /// Number of shared parameters (the border of the reduced system).
    n_shared: usize,
    /// Offset of the first centre group's component.
    centre_offset: usize,
    /// Offset of the first prior group's component.
    prior_offset: usize,
    /// Z and M^-1 of the last bordered solve.
    border_solution: Option<border::BorderSolution>,
    /// The weights and damping of the last step when it was inexact with shared parameters:
    /// `border_solution` is then that of an older formed system.
    border_stale: Option<(Vec<f64>, f64)>,
    /// Per free image: which of its parameters are held fixed (a minimal datum).
    held: Vec<[bool; B]>,
    /// Blocks of the reduced system in the block row or column of each image with held
    /// parameters: (free image, blocks where it is the row, blocks where it is the column).
    held_blocks: Vec<(usize, Vec<usize>, Vec<usize>)>,
}

impl<const B: usize, P: Projector<B>> SchurModel<B, P> {
    /// Prepare the model; `options` gives the linear solver, the resolve bound and the retries.
    pub fn new(
        problem: SchurProblem<B>,
        projector: P,
        options: &Options,
        rule: StepRule,
    ) -> Result<Self, String> {
        let n_points = problem.points.len();
        let mut rays = vec![0usize; n_points];
        for o in &problem.observations {
            rays[o.point as usize] += 1;
        }
        let active: Vec<bool> = rays.iter().map(|&r| r > 0).collect();
        let mut groups: Vec<GroupInfo> = problem
            .observations
            .iter()
            .map(|o| GroupInfo {
                kind: GroupKind::Image,
                components: 2,
                ap: o.ap,
                rays: rays[o.point as usize],
            })
            .collect();
        let mut control_offsets = Vec::with_capacity(problem.control.len());
        let mut at = 2 * problem.observations.len();
        for c in &problem.control {
            let (kind, components) = if c.z {
                (GroupKind::ControlZ, 1)
            } else {
                (GroupKind::ControlXy, 2)
            };
            groups.push(GroupInfo {
                kind,
                components,
                ap: c.ap,
                rays: 0,
            });
            control_offsets.push(at);
            at += components;
        }
        let centre_offset = at;
        for c in &problem.centres {
            groups.push(GroupInfo {
                kind: GroupKind::Gnss,
                components: 3,
                ap: c.ap,
                rays: 0,
            });
            at += 3;
        }
        let prior_offset = at;
        for p in &problem.shared_priors {
            groups.push(GroupInfo {
                kind: GroupKind::Camera,
                components: 1,
                ap: p.ap,
                rays: 0,
            });
        }
        let n_shared = projector.shared_count();
        if let Some(p) = problem.shared_priors.iter().find(|p| p.index >= n_shared) {
            return Err(format!(
                "a priori value for shared parameter {} of {n_shared}",
                p.index
            ));
        }
        let mut next = 0u32;
        let free: Vec<Option<u32>> = problem
            .fixed
            .iter()
            .map(|&fixed| {
                (!fixed).then(|| {
                    next += 1;
                    next - 1
                })
            })
            .collect();
        let n_free = next as usize;
        let by_point = Lists::build(
            n_points,
            problem
                .observations
                .iter()
                .enumerate()
                .map(|(k, o)| (o.point as usize, k as u32)),
        );
        // Slots hold each point's observations together, the points ordered by the first image
        // that sees them: the Schur blocks of one image pair then read nearby memory.
        let mut first_image = vec![u32::MAX; n_points];
        for o in &problem.observations {
            first_image[o.point as usize] = first_image[o.point as usize].min(o.image);
        }
        let mut order: Vec<u32> = (0..n_points as u32).collect();
        order.sort_by_key(|&i| (first_image[i as usize], i));
        let mut slot_obs = Vec::with_capacity(problem.observations.len());
        let mut point_slots = vec![(0usize, 0usize); n_points];
        for &i in &order {
            let start = slot_obs.len();
            slot_obs.extend_from_slice(by_point.get(i as usize));
            point_slots[i as usize] = (start, slot_obs.len());
        }
        drop(by_point);
        let image_of_slot = |s: usize| problem.observations[slot_obs[s] as usize].image as usize;
        let image_slots = Lists::build(
            n_free,
            (0..slot_obs.len())
                .filter_map(|s| free[image_of_slot(s)].map(|f| (f as usize, s as u32))),
        );
        let point_control = Lists::build(
            n_points,
            problem
                .control
                .iter()
                .enumerate()
                .map(|(k, c)| (c.point as usize, k as u32)),
        );

        // Pairs of slots of one point in two free images make the blocks of the reduced system;
        // made point by point, they come in slot order (row slot, then column slot).
        let mut pairs: Vec<(u32, u32, u32, u32)> = Vec::new(); // (col, row, slot_row, slot_col)
        for &i in &order {
            let (start, end) = point_slots[i as usize];
            for a in start..end {
                let Some(fa) = free[image_of_slot(a)] else {
                    continue;
                };
                for b in start..end {
                    let Some(fb) = free[image_of_slot(b)] else {
                        continue;
                    };
                    if fa <= fb {
                        pairs.push((fb, fa, a as u32, b as u32));
                    }
                }
            }
        }
        // The block pattern, column by column with ascending rows; every free image has its
        // diagonal block, even without observations (then singular). Counting, not sorting:
        // setting up costs a fraction of one step.
        let by_column = Lists::build(
            n_free,
            pairs
                .iter()
                .enumerate()
                .map(|(p, q)| (q.0 as usize, p as u32)),
        );
        let mut col_ptr = vec![0usize; n_free + 1];
        let mut rows = Vec::new();
        let mut block_of_pair = vec![0usize; pairs.len()];
        let mut block_of_row = vec![usize::MAX; n_free];
        for j in 0..n_free {
            let start = rows.len();
            for &p in by_column.get(j) {
                let row = pairs[p as usize].1 as usize;
                if block_of_row[row] == usize::MAX {
                    block_of_row[row] = 0;
                    rows.push(row);
                }
            }
            if block_of_row[j] == usize::MAX {
                rows.push(j);
            }
            rows[start..].sort_unstable();
            for (k, &row) in rows.iter().enumerate().skip(start) {
                block_of_row[row] = k;
            }
            for &p in by_column.get(j) {
                block_of_pair[p as usize] = block_of_row[pairs[p as usize].1 as usize];
            }
            for &row in &rows[start..] {
                block_of_row[row] = usize::MAX;
            }
            col_ptr[j + 1] = rows.len();
        }
        drop(by_column);
        let block_pairs = Lists::build(
            rows.len(),
            block_of_pair
                .iter()
                .enumerate()
                .map(|(p, &b)| (b, p as u32)),
        );
        let pair_slots: Vec<(u32, u32)> = pairs.iter().map(|p| (p.2, p.3)).collect();
        let slot_point: Vec<u32> = slot_obs
            .iter()
            .map(|&k| problem.observations[k as usize].point)
            .collect();
        let slot_observed: Vec<(u32, [f64; 2])> = slot_obs
            .iter()
            .map(|&k| {
                let o = &problem.observations[k as usize];
                (o.image, o.xy)
            })
            .collect();
        let slot_free: Vec<u32> = (0..slot_obs.len())
            .map(|s| free[image_of_slot(s)].unwrap_or(u32::MAX))
            .collect();
        let point_major = (rows.len() * B * B * 8 <= POINT_MAJOR_BYTES).then(|| {
            PointMajor::build(
                rows.len(),
                slot_obs.len(),
                &pairs,
                &block_of_pair,
                &point_slots,
                &order,
            )
        });
        let mut diagonal_block = vec![false; rows.len()];
        for j in 0..n_free {
            diagonal_block[col_ptr[j + 1] - 1] = true;
        }
        let pattern = BlockPattern {
            b: B,
            n: n_free,
            col_ptr,
            rows,
        };
        let iterative = SolverKind::Iterative {
            tolerance: options.cg_tolerance,
            max_iterations: options.cg_max_iterations,
        };
        let density = pattern.rows.len() as f64 / (n_free * (n_free + 1) / 2).max(1) as f64;
        let kind = match options.linear_solver {
            LinearSolver::Dense => SolverKind::Dense,
            LinearSolver::Sparse => SolverKind::Sparse,
            LinearSolver::Iterative => iterative,
            // Small: dense. Large and filled in (the factor of a dense-ish pattern outgrows
            // memory and time): iterative. Otherwise the sparse Cholesky.
            LinearSolver::Auto if n_free * B <= 600 || density > 0.3 && n_free * B <= 3000 => {
                SolverKind::Dense
            }
            LinearSolver::Auto if density > 0.05 && n_free * B > 20000 => iterative,
            LinearSolver::Auto => SolverKind::Sparse,
        };
        let mut held = vec![[false; B]; n_free];
        for &(image, k) in &problem.fixed_parameters {
            let f =
                free.get(image as usize).copied().flatten().ok_or_else(|| {
                    format!("a held parameter of image {image}, which is not free")
                })?;
            if k >= B {
                return Err(format!("parameter {k} of a block of {B}"));
            }
            held[f as usize][k] = true;
        }
        let mut held_blocks: Vec<(usize, Vec<usize>, Vec<usize>)> = Vec::new();
        for (f, h) in held.iter().enumerate() {
            if !h.iter().any(|&x| x) {
                continue;
            }
            let mut as_row = Vec::new();
            let mut as_col = Vec::new();
            for j in 0..n_free {
                for k in pattern.col_ptr[j]..pattern.col_ptr[j + 1] {
                    if pattern.rows[k] == f {
                        as_row.push(k);
                    }
                    if j == f {
                        as_col.push(k);
                    }
                }
            }
            held_blocks.push((f, as_row, as_col));
        }
        let renewal = inexact::Renewal::new(inexact::form_cost(
            B,
            slot_obs.len(),
            pairs.len(),
            n_free,
            &kind,
        ));
        let mut solver = ReducedSolver::new(pattern, kind)?;
        // Inexact reweighting steps are preconditioned by the last factorisation.
        solver.keep_factorisation(options.reweighting_tolerance > 0.0);
        let length_scale = match problem.length_scale {
            Some(h) => h,
            None => viewing_distance(&problem, &projector),
        };
        Ok(SchurModel {
            problem,
            projector,
            groups,
            free,
            slot_obs,
            point_slots,
            point_order: order,
            image_slots,
            point_control,
            control_offsets,
            block_pairs,
            pair_slots,
            diagonal_block,
            point_major,
            solver,
            rays,
            active,
            length_scale,
            resolve_bound: options.sigma0_min_weight,
            max_retries: options.max_damping_retries,
            precision_method: options.precision_method,
            rule,
            lambda: 1e-4,
            step_tolerance: 0.0,
            inexact_max_cg: inexact::INEXACT_MAX_CG,
            renewal,
            slot_free,
            slot_point,
            slot_observed,
            timings: Timings::default(),
            wy_buffer: Vec::new(),
            eval_buffer: Vec::new(),
            shared_buffer: SharedRows::default(),
            block_buffer: Vec::new(),
            vinv_buffer: Vec::new(),
            n_shared,
            centre_offset,
            prior_offset,
            border_solution: None,
            border_stale: None,
            held,
            held_blocks,
        })
    }

    /// Cofactors for a method that needs redundancy numbers every iteration (danish_redundancy,
    /// snooping): exact, or, where `precision_method` says so, the local approximation without
    /// its measured sample (its image redundancy numbers are upper bounds).
    fn iteration_cofactors(&mut self, weights: &[f64]) -> Option<Cofactors<B>> {
        if self.precision_method.approximates(self.reduced_unknowns()) {
            self.approximate_cofactors(weights, 0).ok()
        } else {
            self.cofactors(weights).ok()
        }
    }

    /// The problem with the current estimate.
    pub fn problem(&self) -> &SchurProblem<B> {
        &self.problem
    }

    /// Cofactors of the shared parameters (K x K row-major) from the normal equations of the
    /// last solve; `None` without shared parameters or when that system is singular. When
    /// the last solve was inexact the system is formed for its weights at the current
    /// estimate, with the least damping a step may have (without a datum the cofactors depend
    /// on the damping a little; a step ends there as it converges), or else with the
    /// step's own.
    pub fn shared_cofactors(&mut self) -> Option<&[f64]> {
        if let Some((weights, lambda)) = self.border_stale.take() {
            let (mut evals, mut shared) = (Vec::new(), SharedRows::default());
            let (params, points) = (&self.problem.params, &self.problem.points);
            self.evaluate_all_into(params, points, &mut evals, &mut shared);
            // The cofactors do not depend on the residuals.
            let n_components = self.groups.iter().map(|g| g.components).sum();
            let v = vec![0.0; n_components];
            let formed = [lambda.min(LAMBDA_FLOOR), lambda].iter().any(|&l| {
                self.solve_corrections(&evals, &shared, &weights, &v, l)
                    .is_ok()
            });
            if !formed {
                self.border_solution = None;
            }
        }
        self.border_solution.as_ref().map(|b| b.m_inv.as_slice())
    }

    /// The camera model (with the adjusted shared parameters).
    pub fn projector(&self) -> &P {
        &self.projector
    }

    /// Consume the model, returning the problem with the adjusted values.
    pub fn into_problem(self) -> SchurProblem<B> {
        self.problem
    }

    /// Image observations per point.
    pub fn rays(&self) -> &[usize] {
        &self.rays
    }

    /// Time spent so far.
    pub fn timings(&self) -> Timings {
        Timings {
            cg_iterations: self.solver.cg_iterations() + self.timings.cg_iterations,
            ..self.timings
        }
    }

    /// The linear solver in use: dense, sparse or iterative.
    pub fn linear_solver(&self) -> &'static str {
        self.solver.kind_name()
    }

    /// Whether the reduced system is solved by the sparse Cholesky.
    pub fn is_sparse(&self) -> bool {
        self.solver.is_sparse()
    }

    /// The frame of every image at `params`.
    fn frames(&self, params: &[[f64; B]]) -> Vec<P::Frame> {
        params
            .par_iter()
            .enumerate()
            .map(|(i, p)| self.projector.frame(i, p))
            .collect()
    }

    fn evaluate_slots(&self, params: &[[f64; B]], points: &[[f64; 3]]) -> Vec<Eval<B>> {
        let mut evals = Vec::new();
        self.evaluate_slots_into(params, points, &mut evals);
        evals
    }

    /// [`Self::evaluate_slots`] into a buffer kept from step to step (a new one of that size
    /// costs page faults every step).
    fn evaluate_slots_into(
        &self,
        params: &[[f64; B]],
        points: &[[f64; 3]],
        evals: &mut Vec<Eval<B>>,
    ) {
        let frames = self.frames(params);
        evals.clear();
        self.slot_observed
            .par_iter()
            .zip(self.slot_point.par_iter())
            .map(|(&(image, observed), &point)| {
                let image = image as usize;
                let (xy, jc, jp) = self.projector.project_in_with_jacobians(
                    &frames[image],
                    image,
                    &params[image],
                    &points[point as usize],
                );
                Eval {
                    v: [observed[0] - xy[0], observed[1] - xy[1]],
                    jc,
                    jp,
                }
            })
            .collect_into_vec(evals);
    }

    /// [`Self::evaluate_slots_into`] and, with shared parameters, their Jacobians (slot order)
    /// in the same pass.
    fn evaluate_all_into(
        &self,
        params: &[[f64; B]],
        points: &[[f64; 3]],
        evals: &mut Vec<Eval<B>>,
        shared: &mut SharedRows,
    ) {
        if self.n_shared == 0 {
            shared.clear();
            self.evaluate_slots_into(params, points, evals);
            return;
        }
        let frames = self.frames(params);
        let n = self.slot_obs.len();
        let zero = Eval {
            v: [0.0; 2],
            jc: [[0.0; B]; 2],
            jp: [[0.0; 3]; 2],
        };
        evals.resize(n, zero);
        // One projection per slot gives its Eval and its shared Jacobian.
        shared.fill_along(self.projector.shared_width(), evals, |s, e| {
            let (image, observed) = self.slot_observed[s];
            let image = image as usize;
            let (xy, jc, jp, jg) = self.projector.project_in_with_all_jacobians(
                &frames[image],
                image,
                &params[image],
                &points[self.slot_point[s] as usize],
            );
            *e = Eval {
                v: [observed[0] - xy[0], observed[1] - xy[1]],
                jc,
                jp,
            };
            jg
        });
    }

    fn residuals_at(&self, params: &[[f64; B]], points: &[[f64; 3]], out: &mut [f64]) {
        let obs = &self.problem.observations;
        let n_obs = obs.len();
        let frames = self.frames(params);
        out[..2 * n_obs]
            .par_chunks_mut(2)
            .zip(obs.par_iter())
            .for_each(|(v, o)| {
                let image = o.image as usize;
                let xy = self.projector.project_in(
                    &frames[image],
                    image,
                    &params[image],
                    &points[o.point as usize],
                );
                v[0] = o.xy[0] - xy[0];
                v[1] = o.xy[1] - xy[1];
            });
        for (c, &at) in self.problem.control.iter().zip(&self.control_offsets) {
            let x = &points[c.point as usize];
            if c.z {
                out[at] = c.given[2] - x[2];
            } else {
                out[at] = c.given[0] - x[0];
                out[at + 1] = c.given[1] - x[1];
            }
        }
        for (k, c) in self.problem.centres.iter().enumerate() {
            let p = &params[c.image as usize];
            for a in 0..3 {
                out[self.centre_offset + 3 * k + a] = c.given[a] - p[a];
            }
        }
        if !self.problem.shared_priors.is_empty() {
            let shared = self.projector.shared_values();
            for (k, p) in self.problem.shared_priors.iter().enumerate() {
                out[self.prior_offset + k] = p.value - shared[p.index];
            }
        }
    }

    /// Group index of the k-th centre.
    fn centre_group(&self, k: usize) -> usize {
        self.problem.observations.len() + self.problem.control.len() + k
    }

    /// Group index of the k-th prior.
    fn prior_group(&self, k: usize) -> usize {
        self.centre_group(self.problem.centres.len()) + k
    }

    /// Component offset of group g (image, control, centre or prior).
    fn offset_of(&self, g: usize) -> usize {
        let n_obs = self.problem.observations.len();
        let n_control = self.problem.control.len();
        let n_centres = self.problem.centres.len();
        if g < n_obs {
            2 * g
        } else if g < n_obs + n_control {
            self.control_offsets[g - n_obs]
        } else if g < n_obs + n_control + n_centres {
            self.centre_offset + 3 * (g - n_obs - n_control)
        } else {
            self.prior_offset + (g - n_obs - n_control - n_centres)
        }
    }

    /// The failure of a singular reduced system, naming the image where it broke down.
    fn singular_reduced(&self, e: super::reduced::NotPositiveDefinite) -> ModelFailure {
        let which = e.index.and_then(|i| {
            let f = (i / B) as u32;
            self.free.iter().position(|&x| x == Some(f)).map(|image| {
                format!(
                    " (at the parameters of image '{}')",
                    self.problem.image_names[image]
                )
            })
        });
        ModelFailure {
            kind: Status::Singular,
            message: format!("the reduced normal equations are singular{}: the datum or the geometry is insufficient", which.unwrap_or_default()),
        }
    }

    fn weighted_ss(&self, weights: &[f64], v: &[f64]) -> f64 {
        let n_obs = self.problem.observations.len();
        // Partial sums over fixed chunks, added in order: the total does not depend on how
        // rayon splits the work, so accepted steps and results are identical run to run.
        const CHUNK: usize = 4096;
        let partial: Vec<f64> = weights[..n_obs]
            .par_chunks(CHUNK)
            .zip(v[..2 * n_obs].par_chunks(2 * CHUNK))
            .map(|(w, c)| {
                w.iter()
                    .zip(c.chunks_exact(2))
                    .map(|(w, c)| w * (c[0] * c[0] + c[1] * c[1]))
                    .sum::<f64>()
            })
            .collect();
        let images: f64 = partial.iter().sum();
        let control: f64 = self
            .problem
            .control
            .iter()
            .zip(&self.control_offsets)
            .enumerate()
            .map(|(k, (c, &at))| {
                let ss = if c.z {
                    v[at] * v[at]
                } else {
                    v[at] * v[at] + v[at + 1] * v[at + 1]
                };
                weights[n_obs + k] * ss
            })
            .sum();
        let centres: f64 = (0..self.problem.centres.len())
            .map(|k| {
                let x = &v[self.centre_offset + 3 * k..self.centre_offset + 3 * k + 3];
                weights[self.centre_group(k)] * (x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
            })
            .sum();
        let priors: f64 = (0..self.problem.shared_priors.len())
            .map(|k| {
                let x = v[self.prior_offset + k];
                weights[self.prior_group(k)] * x * x
            })
            .sum();
        images + control + centres + priors
    }

    /// Point `i`'s V^-1 (damped), right-hand side b_p and undamped diagonal of V; `None`
    /// when V is singular.
    #[inline]
    fn point_block(
        &self,
        i: usize,
        evals: &[Eval<B>],
        weights: &[f64],
        v: &[f64],
        lambda: f64,
    ) -> Option<([f64; 9], [f64; 3], [f64; 3])> {
        if !self.active[i] {
            return Some(([0.0; 9], [0.0; 3], [0.0; 3]));
        }
        let (s0, s1) = self.point_slots[i];
        let mut m = [0.0; 9];
        let mut bp = [0.0; 3];
        for (e, &k) in evals[s0..s1].iter().zip(&self.slot_obs[s0..s1]) {
            let w = weights[k as usize];
            for r in 0..2 {
                for a in 0..3 {
                    bp[a] += w * e.jp[r][a] * e.v[r];
                    for c in 0..3 {
                        m[a * 3 + c] += w * e.jp[r][a] * e.jp[r][c];
                    }
                }
            }
        }
        let n_obs = self.problem.observations.len();
        for &cg in self.point_control.get(i) {
            let c = &self.problem.control[cg as usize];
            let at = self.control_offsets[cg as usize];
            let w = weights[n_obs + cg as usize];
            if c.z {
                m[8] += w;
                bp[2] += w * v[at];
            } else {
                m[0] += w;
                m[4] += w;
                bp[0] += w * v[at];
                bp[1] += w * v[at + 1];
            }
        }
        let diag = [m[0], m[4], m[8]];
        for a in 0..3 {
            m[a * 4] *= 1.0 + lambda;
        }
        inverse_spd3(&m).map(|inv| (inv, bp, diag))
    }

    /// The corrections of every image from the solution `x` of the reduced system (zero for a
    /// fixed image).
    fn image_corrections(&self, x: &[f64]) -> Vec<[f64; B]> {
        self.free
            .iter()
            .map(|f| match f {
                Some(f) => std::array::from_fn(|a| x[*f as usize * B + a]),
                None => [0.0; B],
            })
            .collect()
    }

    fn singular_point(&self, i: usize) -> ModelFailure {
        ModelFailure {
            kind: Status::Singular,
            message: format!("the normal equations of point '{}' are singular (its rays and control do not fix it)", self.problem.point_names[i]),
        }
    }

    /// Per point: V^-1 of its damped normal block, its right-hand side b_p and the undamped
    /// diagonal of V.
    #[allow(clippy::type_complexity)]
    fn point_blocks(
        &self,
        evals: &[Eval<B>],
        weights: &[f64],
        v: &[f64],
        lambda: f64,
    ) -> Result<(Vec<[f64; 9]>, Vec<[f64; 3]>, Vec<[f64; 3]>), ModelFailure> {
        let point_blocks: Vec<Option<([f64; 9], [f64; 3], [f64; 3])>> =
            (0..self.problem.points.len())
                .into_par_iter()
                .map(|i| self.point_block(i, evals, weights, v, lambda))
                .collect();
        let mut vinv = Vec::with_capacity(point_blocks.len());
        let mut bpt = Vec::with_capacity(point_blocks.len());
        let mut vdiag = Vec::with_capacity(point_blocks.len());
        for (i, r) in point_blocks.into_iter().enumerate() {
            let Some((m, b, d)) = r else {
                return Err(self.singular_point(i));
            };
            vinv.push(m);
            bpt.push(b);
            vdiag.push(d);
        }
        Ok((vinv, bpt, vdiag))
    }

    /// One linear solve with Marquardt damping `lambda` (0: Gauss-Newton).
    fn solve_corrections(
        &mut self,
        evals: &[Eval<B>],
        shared: &SharedRows,
        weights: &[f64],
        v: &[f64],
        lambda: f64,
    ) -> Result<LinearStep<B>, ModelFailure> {
        let t0 = Instant::now();
        let slot_weight = |s: usize| weights[self.slot_obs[s] as usize];
        let point_of_slot = |s: usize| self.slot_point[s] as usize;
        let (vinv, bpt, vdiag) = self.point_blocks(evals, weights, v, lambda)?;
        // Per slot: W = w Jc^T Jp (B x 3) and Y = W V^-1.
        // Buffers kept from step to step: allocating them anew costs page faults.
        let mut wy = std::mem::take(&mut self.wy_buffer);
        // Per slot: W^T (3 x B, rows contiguous for the block products) and Y = W V^-1 (B x 3).
        wy.resize(self.slot_obs.len(), ([[0.0; B]; 3], [[0.0; 3]; B]));
        wy.par_iter_mut().enumerate().for_each(|(s, slot)| {
            let (e, w) = (&evals[s], slot_weight(s));
            let mut wt = [[0.0; B]; 3];
            for c in 0..3 {
                for a in 0..B {
                    wt[c][a] = w * (e.jc[0][a] * e.jp[0][c] + e.jc[1][a] * e.jp[1][c]);
                }
            }
            let vi = &vinv[point_of_slot(s)];
            let mut y = [[0.0; 3]; B];
            for a in 0..B {
                for c in 0..3 {
                    y[a][c] = wt[0][a] * vi[c] + wt[1][a] * vi[3 + c] + wt[2][a] * vi[6 + c];
                }
            }
            *slot = (wt, y);
        });
        // Reduced blocks S_ij = U_ij - sum Y_a W_b^T, flat row-major B x B each.
        let n_blocks = self.solver.pattern().rows.len();
        let mut blocks = std::mem::take(&mut self.block_buffer);
        blocks.resize(n_blocks * B * B, 0.0);
        let n_free = self.solver.pattern().n;
        let kernel = BlockKernel {
            evals,
            weights,
            slot_obs: &self.slot_obs,
            slot_free: &self.slot_free,
            wy: &wy,
            pair_slots: &self.pair_slots,
            lambda,
        };
        let (mut udiag_of_block, mut grads) = match &self.point_major {
            Some(pm) => pm.accumulate(&kernel, &self.diagonal_block, n_free, &bpt, &mut blocks),
            None => {
                let udiag: Vec<[f64; B]> = blocks
                    .par_chunks_mut(B * B)
                    .enumerate()
                    .map(|(k, s)| kernel.block(self.block_pairs.get(k), self.diagonal_block[k], s))
                    .collect();
                // Gradient per free image and the reduced right-hand side.
                let grads: Vec<([f64; B], [f64; B])> = (0..n_free)
                    .into_par_iter()
                    .map(|j| {
                        let mut g = ([0.0; B], [0.0; B]);
                        for &s in self.image_slots.get(j) {
                            kernel.add_gradient(
                                s as usize,
                                &bpt[point_of_slot(s as usize)],
                                &mut g,
                            );
                        }
                        g
                    })
                    .collect();
                (udiag, grads)
            }
        };
        // Observed centres act on the first three parameters of their image only.
        for (k, c) in self.problem.centres.iter().enumerate() {
            let Some(f) = self.free[c.image as usize] else {
                continue;
            };
            let w = weights[self.centre_group(k)];
            let kb = self.solver.pattern().diagonal(f as usize);
            for a in 0..3 {
                let va = v[self.centre_offset + 3 * k + a];
                blocks[kb * B * B + a * B + a] += w * (1.0 + lambda);
                udiag_of_block[kb][a] += w;
                grads[f as usize].0[a] += w * va;
                grads[f as usize].1[a] += w * va;
            }
        }
        // Held parameters: their rows and columns of S become those of the identity.
        for (f, as_row, as_col) in &self.held_blocks {
            for (r, _) in self.held[*f].iter().enumerate().filter(|(_, &h)| h) {
                for &k in as_row {
                    blocks[k * B * B + r * B..k * B * B + (r + 1) * B].fill(0.0);
                }
                for &k in as_col {
                    for row in 0..B {
                        blocks[k * B * B + row * B + r] = 0.0;
                    }
                }
                let kd = self.solver.pattern().diagonal(*f);
                blocks[kd * B * B + r * B + r] = 1.0;
                grads[*f].0[r] = 0.0;
                grads[*f].1[r] = 0.0;
            }
        }
        let rhs: Vec<f64> = grads.iter().flat_map(|(_, r)| r.iter().copied()).collect();
        let t1 = Instant::now();
        let mut border = (self.n_shared > 0)
            .then(|| self.border_system(evals, shared, weights, v, lambda, &vinv, &bpt, &wy));
        if let Some(system) = border.as_mut() {
            for (f, h) in self.held.iter().enumerate() {
                for (r, _) in h.iter().enumerate().filter(|(_, &x)| x) {
                    system.hold(f * B + r);
                }
            }
        }
        let mut image_damping = lambda;
        let (x, dg) = match &border {
            None => {
                let mut solved = self.solver.solve(&blocks, &rhs);
                for _ in 0..REDAMPINGS {
                    if solved.is_ok() || self.rule != StepRule::LevenbergMarquardt || lambda <= 0.0
                    {
                        break;
                    }
                    let more = 9.0 * image_damping;
                    for (f, held) in self.held.iter().enumerate() {
                        let kd = self.solver.pattern().diagonal(f);
                        for r in (0..B).filter(|&r| !held[r]) {
                            blocks[kd * B * B + r * B + r] += more * udiag_of_block[kd][r];
                        }
                    }
                    image_damping *= 10.0;
                    self.timings.redampings += 1;
                    solved = self.solver.solve(&blocks, &rhs);
                }
                (solved.map_err(|e| self.singular_reduced(e))?, Vec::new())
            }
            Some(system) => match border::solve_bordered(&mut self.solver, &blocks, &rhs, system) {
                Ok((x, dg, solution)) => {
                    self.border_solution = Some(solution);
                    self.border_stale = None;
                    (x, dg)
                }
                Err(border::BorderFailure::Reduced(e)) => return Err(self.singular_reduced(e)),
                Err(border::BorderFailure::Shared) => return Err(ModelFailure {
                    kind: Status::Singular,
                    message: format!(
                        "the free camera parameters are not determined by the block ({}): estimate fewer, or give them a priori sigmas",
                        self.projector.shared_names().join(", ")
                    ),
                }),
            },
        };
        let t2 = Instant::now();
        let dc = self.image_corrections(&x);
        let dp: Vec<[f64; 3]> = (0..self.problem.points.len())
            .into_par_iter()
            .map(|i| {
                if !self.active[i] {
                    return [0.0; 3];
                }
                let mut r = bpt[i];
                let (s0, s1) = self.point_slots[i];
                if !dg.is_empty() {
                    // Hpg dg: each slot's image shift from the shared corrections.
                    for s in s0..s1 {
                        let sh = shared.row(s);
                        let w = slot_weight(s);
                        let mut t = [0.0; 2];
                        for (row, tr) in t.iter_mut().enumerate() {
                            *tr = (0..sh.count).map(|a| sh.d[row][a] * dg[sh.start + a]).sum();
                        }
                        let e = &evals[s];
                        for (c, rc) in r.iter_mut().enumerate() {
                            *rc -= w * (e.jp[0][c] * t[0] + e.jp[1][c] * t[1]);
                        }
                    }
                }
                for (s, &f) in (s0..s1).zip(&self.slot_free[s0..s1]) {
                    if f == u32::MAX {
                        continue;
                    }
                    let d = &x[f as usize * B..(f as usize + 1) * B];
                    let w = &wy[s].0;
                    for (c, rc) in r.iter_mut().enumerate() {
                        *rc -= (0..B).map(|a| w[c][a] * d[a]).sum::<f64>();
                    }
                }
                let vi = &vinv[i];
                [
                    vi[0] * r[0] + vi[1] * r[1] + vi[2] * r[2],
                    vi[3] * r[0] + vi[4] * r[1] + vi[5] * r[2],
                    vi[6] * r[0] + vi[7] * r[1] + vi[8] * r[2],
                ]
            })
            .collect();
        // Predicted decrease of the weighted sum of squares: h^T g + lambda h^T D h.
        let mut predicted = 0.0;
        for (j, f) in self.free.iter().enumerate() {
            if let Some(f) = f {
                let (g, _) = &grads[*f as usize];
                let k = self.solver.pattern().diagonal(*f as usize);
                let d = &udiag_of_block[k];
                for a in 0..B {
                    predicted += dc[j][a] * g[a] + image_damping * d[a] * dc[j][a] * dc[j][a];
                }
            }
        }
        for i in 0..dp.len() {
            for a in 0..3 {
                predicted += dp[i][a] * bpt[i][a] + lambda * vdiag[i][a] * dp[i][a] * dp[i][a];
            }
        }
        if let Some(system) = &border {
            for (a, &d) in dg.iter().enumerate() {
                predicted += d * system.bg[a] + lambda * system.hdiag[a] * d * d;
            }
        }
        let t3 = Instant::now();
        self.timings.schur += (t1 - t0).as_secs_f64() + (t3 - t2).as_secs_f64();
        self.timings.factorization += (t2 - t1).as_secs_f64();
        self.timings.solves += 1;
        self.wy_buffer = wy;
        self.block_buffer = blocks;
        self.vinv_buffer = vinv;
        Ok(LinearStep {
            dc,
            dp,
            dg,
            predicted,
            image_damping,
        })
    }
}

/// The data one block of the reduced system is summed from.
struct BlockKernel<'a, const B: usize> {
    evals: &'a [Eval<B>],
    weights: &'a [f64],
    slot_obs: &'a [u32],
    slot_free: &'a [u32],
    wy: &'a [([[f64; B]; 3], [[f64; 3]; B])],
    pair_slots: &'a [(u32, u32)],
    lambda: f64,
}

impl<const B: usize> BlockKernel<'_, B> {
    /// Add slot `s`'s share of its image's gradient and reduced right-hand side to `g`.
    #[inline(always)]
    fn add_gradient(&self, s: usize, bp: &[f64; 3], g: &mut ([f64; B], [f64; B])) {
        let e = &self.evals[s];
        let w = self.weights[self.slot_obs[s] as usize];
        let y = &self.wy[s].1;
        for a in 0..B {
            let ga = w * (e.jc[0][a] * e.v[0] + e.jc[1][a] * e.v[1]);
            g.0[a] += ga;
            g.1[a] += ga - (y[a][0] * bp[0] + y[a][1] * bp[1] + y[a][2] * bp[2]);
        }
    }

    /// One chunk of points of the point-major sum (see [`PointMajor`]).
    fn chunk(&self, pm: &PointMajor, chunk: usize, bpt: &[[f64; 3]], part: &mut Partial<B>) {
        let (p0, p1, s0, s1) = pm.chunks[chunk];
        let wy = self.wy;
        for &(a, b, k) in &pm.pairs[p0..p1] {
            let acc = &mut part.blocks[k as usize];
            if a == b {
                let a = a as usize;
                let e = &self.evals[a];
                let w = self.weights[self.slot_obs[a] as usize];
                let (j0, j1) = (&e.jc[0], &e.jc[1]);
                let ya = &wy[a].1;
                let [w0, w1, w2] = &wy[a].0;
                let diag = &mut part.udiag[k as usize];
                for r in 0..B {
                    let [y0, y1, y2] = ya[r];
                    let (x0, x1) = (w * j0[r], w * j1[r]);
                    diag[r] += x0 * j0[r] + x1 * j1[r];
                    let row = &mut acc[r];
                    for c in r..B {
                        row[c] += x0 * j0[c] + x1 * j1[c] - (y0 * w0[c] + y1 * w1[c] + y2 * w2[c]);
                    }
                }
            } else {
                let ya = &wy[a as usize].1;
                let [w0, w1, w2] = &wy[b as usize].0;
                for r in 0..B {
                    let [y0, y1, y2] = ya[r];
                    let row = &mut acc[r];
                    for c in 0..B {
                        row[c] -= y0 * w0[c] + y1 * w1[c] + y2 * w2[c];
                    }
                }
            }
        }
        for s in s0..s1 {
            let f = self.slot_free[s];
            if f != u32::MAX {
                self.add_gradient(
                    s,
                    &bpt[pm.slot_point[s] as usize],
                    &mut part.grads[f as usize],
                );
            }
        }
    }

    /// Block S_ij = U_ij - sum Y_a W_b^T over the slot pairs `pairs`, written row-major into
    /// `out`; returns the diagonal of U (zero for an off-diagonal block).
    fn block(&self, pairs: &[u32], diagonal: bool, out: &mut [f64]) -> [f64; B] {
        // Accumulate in fixed-size arrays: no bounds checks, so the loops vectorise.
        let mut acc = [[0.0; B]; B];
        let mut diag = [0.0; B];
        let wy = self.wy;
        if diagonal {
            // Only (a, a) pairs meet here (one observation per point and image), and
            // U - Y W^T is symmetric: the upper triangle, mirrored below.
            for &p in pairs {
                let a = self.pair_slots[p as usize].0 as usize;
                let e = &self.evals[a];
                let w = self.weights[self.slot_obs[a] as usize];
                let (j0, j1) = (&e.jc[0], &e.jc[1]);
                let ya = &wy[a].1;
                let [w0, w1, w2] = &wy[a].0;
                for r in 0..B {
                    let [y0, y1, y2] = ya[r];
                    let (x0, x1) = (w * j0[r], w * j1[r]);
                    diag[r] += x0 * j0[r] + x1 * j1[r];
                    let row = &mut acc[r];
                    for c in r..B {
                        row[c] += x0 * j0[c] + x1 * j1[c] - (y0 * w0[c] + y1 * w1[c] + y2 * w2[c]);
                    }
                }
            }
            for r in 0..B {
                acc[r][r] += self.lambda * diag[r];
                for c in 0..r {
                    acc[r][c] = acc[c][r];
                }
            }
        } else {
            for &p in pairs {
                let (a, b) = self.pair_slots[p as usize];
                let ya = &wy[a as usize].1;
                let [w0, w1, w2] = &wy[b as usize].0;
                for r in 0..B {
                    let [y0, y1, y2] = ya[r];
                    let row = &mut acc[r];
                    for c in 0..B {
                        row[c] -= y0 * w0[c] + y1 * w1[c] + y2 * w2[c];
                    }
                }
            }
        }
        for (row, out) in acc.iter().zip(out.chunks_exact_mut(B)) {
            out.copy_from_slice(row);
        }
        diag
    }
}

/// Partial sums of one chunk of points: reduced blocks, diagonals of U, gradients.
struct Partial<const B: usize> {
    blocks: Vec<[[f64; B]; B]>,
    udiag: Vec<[f64; B]>,
    grads: Vec<([f64; B], [f64; B])>,
}

/// Point-major summation, for reduced systems that fit in cache (few images, as in most BAL
/// and COLMAP problems): each point's slots are contiguous, so walking the pairs point by point
/// streams the slot data through once while the whole reduced system stays in cache, instead of
/// gathering every block's slots from all over memory. Chunks of points are fixed in advance and
/// their partial sums added in chunk order, so the result does not depend on the threads.
struct PointMajor {
    /// (row slot, column slot, block) of every pair, in slot order.
    pairs: Vec<(u32, u32, u32)>,
    /// Each chunk's pair range and slot range.
    chunks: Vec<(usize, usize, usize, usize)>,
    /// Point of each slot.
    slot_point: Vec<u32>,
    n_blocks: usize,
}

/// Largest reduced system (bytes of its blocks) summed point by point.
const POINT_MAJOR_BYTES: usize = 1 << 20;

impl PointMajor {
    fn build(
        n_blocks: usize,
        n_slots: usize,
        pairs: &[(u32, u32, u32, u32)],
        block_of_pair: &[usize],
        point_slots: &[(usize, usize)],
        order: &[u32],
    ) -> PointMajor {
        // `pairs` come in slot order already.
        let sorted: Vec<(u32, u32, u32)> = pairs
            .iter()
            .zip(block_of_pair)
            .map(|(p, &k)| (p.2, p.3, k as u32))
            .collect();
        debug_assert!(sorted.windows(2).all(|w| w[0] <= w[1]));
        // Chunks big enough that adding the partial systems costs little next to the pairs.
        let chunk_pairs = (8 * n_blocks).max(16384);
        let mut chunks = Vec::new();
        let (mut p_begin, mut s_begin, mut p_end) = (0, 0, 0);
        for &i in order {
            let s_end = point_slots[i as usize].1;
            while p_end < sorted.len() && (sorted[p_end].0 as usize) < s_end {
                p_end += 1;
            }
            if p_end - p_begin >= chunk_pairs {
                chunks.push((p_begin, p_end, s_begin, s_end));
                (p_begin, s_begin) = (p_end, s_end);
            }
        }
        if s_begin < n_slots || p_begin < sorted.len() {
            chunks.push((p_begin, sorted.len(), s_begin, n_slots));
        }
        let mut slot_point = vec![0u32; n_slots];
        for (i, &(s0, s1)) in point_slots.iter().enumerate() {
            slot_point[s0..s1].fill(i as u32);
        }
        PointMajor {
            pairs: sorted,
            chunks,
            slot_point,
            n_blocks,
        }
    }

    /// Sum the reduced blocks into `blocks` (flat, row-major) and return the diagonals of U
    /// per block and the gradients and reduced right-hand sides per free image.
    fn accumulate<const B: usize>(
        &self,
        kernel: &BlockKernel<'_, B>,
        diagonal_block: &[bool],
        n_free: usize,
        bpt: &[[f64; 3]],
        blocks: &mut [f64],
    ) -> (Vec<[f64; B]>, Vec<([f64; B], [f64; B])>) {
        let parts: Vec<Partial<B>> = (0..self.chunks.len())
            .into_par_iter()
            .map(|c| {
                let mut part = Partial {
                    blocks: vec![[[0.0; B]; B]; self.n_blocks],
                    udiag: vec![[0.0; B]; self.n_blocks],
                    grads: vec![([0.0; B], [0.0; B]); n_free],
                };
                kernel.chunk(self, c, bpt, &mut part);
                part
            })
            .collect();
        let udiag: Vec<[f64; B]> = blocks
            .par_chunks_mut(B * B)
            .enumerate()
            .map(|(k, out)| {
                let mut acc = [[0.0; B]; B];
                let mut diag = [0.0; B];
                for part in &parts {
                    for r in 0..B {
                        diag[r] += part.udiag[k][r];
                        for c in 0..B {
                            acc[r][c] += part.blocks[k][r][c];
                        }
                    }
                }
                if diagonal_block[k] {
                    for r in 0..B {
                        acc[r][r] += kernel.lambda * diag[r];
                        for c in 0..r {
                            acc[r][c] = acc[c][r];
                        }
                    }
                }
                for (row, out) in acc.iter().zip(out.chunks_exact_mut(B)) {
                    out.copy_from_slice(row);
                }
                diag
            })
            .collect();
        let mut grads = vec![([0.0; B], [0.0; B]); n_free];
        for part in &parts {
            for (g, p) in grads.iter_mut().zip(&part.grads) {
                for a in 0..B {
                    g.0[a] += p.0[a];
                    g.1[a] += p.1[a];
                }
            }
        }
        (udiag, grads)
    }
}

/// The median over images of the distance from the projection centre to the median of the
/// points it observes (docs/method.md, "Convergence and resolved points").
fn viewing_distance<const B: usize, P: Projector<B>>(
    problem: &SchurProblem<B>,
    projector: &P,
) -> f64 {
    let mut per_image: Vec<Vec<[f64; 3]>> = vec![Vec::new(); problem.params.len()];
    for o in &problem.observations {
        per_image[o.image as usize].push(problem.points[o.point as usize]);
    }
    let distances: Vec<f64> = per_image
        .iter()
        .enumerate()
        .filter(|(_, pts)| !pts.is_empty())
        .map(|(i, pts)| {
            let m: Vec<f64> = (0..3)
                .map(|k| median(pts.iter().map(|p| p[k]).collect()))
                .collect();
            let c = projector.centre(&problem.params[i]);
            ((m[0] - c[0]).powi(2) + (m[1] - c[1]).powi(2) + (m[2] - c[2]).powi(2)).sqrt()
        })
        .filter(|d| d.is_finite())
        .collect();
    if distances.is_empty() {
        return 1.0;
    }
    median(distances)
}

/// The median of a list (the mean of the middle two for an even count).
pub(crate) fn median(mut values: Vec<f64>) -> f64 {
    let n = values.len();
    if n == 0 {
        return f64::NAN;
    }
    let (below, &mut middle, _) = values.select_nth_unstable_by(n / 2, f64::total_cmp);
    if n % 2 == 1 {
        middle
    } else {
        let lower = below
            .iter()
            .copied()
            .max_by(f64::total_cmp)
            .unwrap_or(middle);
        0.5 * (lower + middle)
    }
}

impl<const B: usize, P: Projector<B>> Model for SchurModel<B, P> {
    fn groups(&self) -> &[GroupInfo] {
        &self.groups
    }

    fn sigma_ref(&self) -> f64 {
        self.problem.sigma_ref
    }

    fn free_unknowns(&self) -> usize {
        let u = B * self.solver.pattern().n
            + 3 * self.active.iter().filter(|&&a| a).count()
            + self.n_shared
            - self.problem.fixed_parameters.len();
        u.saturating_sub(self.problem.gauge_freedom)
    }

    fn length_scale(&self) -> f64 {
        self.length_scale
    }

    fn residuals(&self, out: &mut [f64]) {
        self.residuals_at(&self.problem.params, &self.problem.points, out);
    }

    fn step(
        &mut self,
        weights: &[f64],
        p: &[f64],
        residuals: &mut [f64],
    ) -> Result<StepReport, ModelFailure> {
        let t0 = Instant::now();
        // `residuals` holds those of the current estimate (the schedule keeps them current).
        let mut evals = std::mem::take(&mut self.eval_buffer);
        let mut shared = std::mem::take(&mut self.shared_buffer);
        self.evaluate_all_into(
            &self.problem.params,
            &self.problem.points,
            &mut evals,
            &mut shared,
        );
        let outcome = self.step_from(&evals, &shared, t0, weights, p, residuals);
        (self.eval_buffer, self.shared_buffer) = (evals, shared);
        outcome
    }

    fn set_remaining_steps(&mut self, steps: usize) {
        self.renewal.remaining = steps;
    }

    fn set_step_tolerance(&mut self, tolerance: f64) {
        self.step_tolerance = tolerance;
    }

    fn resolved(&self, p: &[f64]) -> Vec<bool> {
        let n_obs = self.problem.observations.len();
        let bound = self.resolve_bound;
        (0..self.problem.points.len())
            .into_par_iter()
            .map(|i| {
                let (s0, s1) = self.point_slots[i];
                let images = (s0..s1)
                    .filter(|&s| p[self.slot_obs[s] as usize] >= bound)
                    .count();
                let (mut xy, mut z) = (false, false);
                for &cg in self.point_control.get(i) {
                    if p[n_obs + cg as usize] >= bound {
                        if self.problem.control[cg as usize].z {
                            z = true;
                        } else {
                            xy = true;
                        }
                    }
                }
                images >= 2 || (images == 1 && (xy || z)) || (xy && z)
            })
            .collect()
    }

    fn redundancy_numbers(&mut self, weights: &[f64]) -> Option<Vec<f64>> {
        self.iteration_cofactors(weights).map(|c| c.redundancy)
    }

    fn redundancy_per_component(&mut self, weights: &[f64]) -> Option<Vec<f64>> {
        self.iteration_cofactors(weights)
            .map(|c| c.component_redundancy)
    }
}

impl<const B: usize, P: Projector<B>> SchurModel<B, P> {
    /// The largest correction of `step` to the images and the shared parameters, in object
    /// units (see [`StepReport::max_image_correction`]): the image displacement of the shared
    /// parameters, linearised with the Jacobians `shared`, at any observation, times
    /// length / image distance of its camera. NaN stays NaN, so the schedule sees it.
    fn image_correction(&self, step: &LinearStep<B>, shared: &SharedRows) -> f64 {
        let length = self.length_scale;
        let largest = |a: f64, b: f64| {
            if a.is_nan() || b.is_nan() {
                f64::NAN
            } else {
                a.max(b)
            }
        };
        let images = step
            .dc
            .par_iter()
            .map(|d| self.projector.correction_size(d, length))
            .reduce(|| 0.0, largest);
        if step.dg.is_empty() {
            return images;
        }
        let cameras = (0..self.slot_observed.len())
            .into_par_iter()
            .filter_map(|s| {
                let c = self
                    .projector
                    .image_distance(self.slot_observed[s].0 as usize)?
                    .abs();
                if c.is_nan() || c == 0.0 {
                    return None;
                }
                let row = shared.get(s)?;
                let dg = step.dg.get(row.start..row.start + row.count)?;
                let shift = row
                    .d
                    .iter()
                    .map(|j| j.iter().zip(dg).map(|(j, d)| j * d).sum::<f64>().abs())
                    .fold(0.0, largest);
                Some(shift * length / c)
            })
            .reduce(|| 0.0, largest);
        largest(images, cameras)
    }

    /// One step from the Jacobians `evals` at the current estimate (see [`Model::step`]).
    fn step_from(
        &mut self,
        evals: &[Eval<B>],
        shared: &SharedRows,
        t0: Instant,
        weights: &[f64],
        p: &[f64],
        residuals: &mut [f64],
    ) -> Result<StepReport, ModelFailure> {
        let shared_before = self.projector.shared_values();
        self.timings.evaluation += t0.elapsed().as_secs_f64();
        let before = self.weighted_ss(weights, residuals);
        let resolved = self.resolved(p);
        let mut lambda = match self.rule {
            StepRule::GaussNewton => 0.0,
            StepRule::LevenbergMarquardt => self.lambda,
        };
        let mut trial = vec![0.0; residuals.len()];
        for attempt in 0..=self.max_retries {
            // The first try of a reweighting step may be inexact; a retry forms the system, and
            // so does a step whose preconditioner has grown too stale to pay for itself.
            let inexact = if attempt == 0 && self.step_tolerance > 0.0 && !self.renewal.due() {
                self.inexact_corrections(evals, shared, weights, residuals, lambda)?
            } else {
                None
            };
            let solved = match inexact {
                Some(step) => Ok(step),
                None => {
                    self.renewal.formed(self.step_tolerance > 0.0);
                    self.solve_corrections(evals, shared, weights, residuals, lambda)
                }
            };
            let step = match solved {
                Ok(step) => step,
                // Without a datum the undamped system is singular (the gauge): damp more.
                Err(_)
                    if self.rule == StepRule::LevenbergMarquardt && attempt < self.max_retries =>
                {
                    lambda *= 10.0;
                    continue;
                }
                Err(e) => return Err(e),
            };
            let redamped = step.image_damping > lambda;
            lambda = lambda.max(step.image_damping);
            // Levenberg-Marquardt: a rejected step is first shortened along its own direction
            // (a descent direction), which costs residuals only, before a new solve with more
            // damping. Gauss-Newton (projects) retries with damping as docs/method.md, "One iteration" says.
            let lengths: &[f64] = match self.rule {
                StepRule::LevenbergMarquardt => &[1.0, 0.5, 0.25],
                _ => &[1.0],
            };
            for (k, &alpha) in lengths.iter().enumerate() {
                let new_c: Vec<[f64; B]> = self
                    .problem
                    .params
                    .iter()
                    .zip(&step.dc)
                    .map(|(o, d)| std::array::from_fn(|i| o[i] + alpha * d[i]))
                    .collect();
                let new_p: Vec<[f64; 3]> = self
                    .problem
                    .points
                    .iter()
                    .zip(&step.dp)
                    .map(|(x, d)| std::array::from_fn(|i| x[i] + alpha * d[i]))
                    .collect();
                let t = Instant::now();
                if !step.dg.is_empty() {
                    let new_g: Vec<f64> = shared_before
                        .iter()
                        .zip(&step.dg)
                        .map(|(g, d)| g + alpha * d)
                        .collect();
                    self.projector.set_shared(&new_g);
                }
                self.residuals_at(&new_c, &new_p, &mut trial);
                self.timings.evaluation += t.elapsed().as_secs_f64();
                let after = self.weighted_ss(weights, &trial);
                if !(after.is_finite() && after <= before * (1.0 + 1e-10) + f64::MIN_POSITIVE) {
                    continue;
                }
                let max_correction = step
                    .dp
                    .iter()
                    .zip(&resolved)
                    .filter(|(_, &r)| r)
                    .map(|(d, _)| alpha * d[0].abs().max(d[1].abs()).max(d[2].abs()))
                    .fold(0.0, f64::max);
                let max_image_correction = alpha * self.image_correction(&step, shared);
                if self.rule == StepRule::LevenbergMarquardt {
                    self.lambda = if k == 0 {
                        // Nielsen's update from the gain ratio of actual to predicted decrease.
                        let rho = if step.predicted > 0.0 {
                            (before - after) / step.predicted
                        } else {
                            0.0
                        };
                        let factor = (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0);
                        (lambda * factor).max(LAMBDA_FLOOR)
                    } else {
                        // The model promised too much: damp the next step as a retry would.
                        lambda * 10.0
                    };
                }
                self.problem.params = new_c;
                self.problem.points = new_p;
                residuals.copy_from_slice(&trial);
                let relative_decrease = if before > 0.0 {
                    (before - after) / before
                } else {
                    0.0
                };
                return Ok(StepReport {
                    max_correction,
                    max_image_correction,
                    damped: attempt > 0 || k > 0 || redamped,
                    relative_decrease,
                });
            }
            if self.n_shared > 0 {
                self.projector.set_shared(&shared_before);
            }
            lambda = if lambda == 0.0 { 1e-4 } else { lambda * 10.0 };
        }
        Err(ModelFailure {
            kind: Status::Diverged,
            message: format!(
                "no step reduced the weighted sum of squares ({before:.6e}), even with damping"
            ),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::{median, Model, SchurModel, SchurProblem, StepRule};
    use crate::robust::Options;
    use crate::solve::BalProjector;

    /// Four BAL cameras around 40 points, noise-free observations, perturbed starting values.
    pub(super) fn small_bal() -> SchurModel<9, BalProjector> {
        let cameras: Vec<[f64; 9]> = (0..4)
            .map(|i| {
                let a = 0.15 * (i as f64 - 1.5);
                [0.0, a, 0.0, 0.3 * i as f64, 0.0, -8.0, 600.0, -0.02, 0.001]
            })
            .collect();
        let points: Vec<[f64; 3]> = (0..40)
            .map(|j| {
                let j = j as f64;
                [
                    (j * 0.37).sin() * 2.0,
                    (j * 0.61).cos() * 1.5,
                    (j * 0.23).sin(),
                ]
            })
            .collect();
        let mut observations = Vec::new();
        for (i, c) in cameras.iter().enumerate() {
            for (j, x) in points.iter().enumerate() {
                let xy = super::Projector::project(&BalProjector, i, c, x);
                observations.push((i as u32, j as u32, xy));
            }
        }
        let start_cameras: Vec<[f64; 9]> = cameras
            .iter()
            .map(|c| std::array::from_fn(|k| c[k] + if k < 6 { 0.01 } else { 0.0 }))
            .collect();
        let start_points: Vec<[f64; 3]> = points
            .iter()
            .map(|x| [x[0] + 0.05, x[1] - 0.04, x[2] + 0.03])
            .collect();
        let problem = SchurProblem::structure_from_motion(
            start_cameras,
            vec![false; 4],
            start_points,
            observations.into_iter(),
            1.0,
            (0..4).map(|i| i.to_string()).collect(),
            (0..40).map(|j| j.to_string()).collect(),
        )
        .unwrap();
        SchurModel::new(
            problem,
            BalProjector,
            &Options::default(),
            StepRule::LevenbergMarquardt,
        )
        .unwrap()
    }

    #[test]
    fn a_gauge_singular_reduced_system_is_damped_again_without_a_new_sum() {
        // At a vanishing damping the seven gauge directions of a problem without datum leave
        // the reduced system singular: it is damped more and factorised again, and the step
        // still lowers the cost, with one sum of the reduced system.
        let mut model = small_bal();
        model.lambda = 1e-20;
        let n = model.groups().len();
        let mut v = vec![0.0; 2 * n];
        model.residuals(&mut v);
        let before: f64 = v.iter().map(|x| x * x).sum();
        let report = model.step(&vec![1.0; n], &vec![1.0; n], &mut v).unwrap();
        let after: f64 = v.iter().map(|x| x * x).sum();
        let timings = model.timings();
        assert!(timings.redampings >= 1, "{timings:?}");
        assert_eq!(timings.solves, 1);
        assert!(report.damped);
        assert!(after < 0.5 * before, "{before} -> {after}");
        // The next step starts from the damping that worked.
        assert!(model.lambda > 1e-20);
    }

    #[test]
    fn median_of_odd_even_and_empty_lists() {
        assert_eq!(median(vec![3.0, -1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(vec![5.0, 5.0, 1.0, 9.0]), 5.0);
        assert_eq!(median(vec![7.0]), 7.0);
        assert!(median(Vec::new()).is_nan());
    }
}
