//! The reweighting schedule of docs/method.md. It knows nothing about cameras: it drives
//! any [`Model`] that reports residuals per observation group and takes one weighted step.

use rayon::prelude::*;
use serde::Serialize;
use std::ops::ControlFlow;

use super::options::{Method, Options};
use super::weight::{lp_weight, Estimator, WeightFunction};

/// The kind of an observation group.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GroupKind {
    /// Image coordinates (x, y) of one point in one image.
    Image,
    /// Planimetric control (X, Y).
    ControlXy,
    /// Height control (Z).
    ControlZ,
    /// An observed projection centre (GNSS): X0, Y0, Z0.
    Gnss,
    /// An a priori value of a camera parameter (self-calibration).
    Camera,
    /// Any other observation (networks, orientations).
    Other,
}

impl GroupKind {
    /// The name used in result files.
    pub fn name(self) -> &'static str {
        match self {
            GroupKind::Image => "image",
            GroupKind::ControlXy => "control_xy",
            GroupKind::ControlZ => "control_z",
            GroupKind::Gnss => "gnss",
            GroupKind::Camera => "camera",
            GroupKind::Other => "other",
        }
    }
}

/// What the schedule needs to know about one observation group.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroupInfo {
    /// Kind of the group.
    pub kind: GroupKind,
    /// Number of scalar components (1 to 3).
    pub components: usize,
    /// A priori weight ap = (sigma_ref / sigma_group)^2.
    pub ap: f64,
    /// For image groups: image observations of the object point in the input (docs/method.md, "Observation groups and standardized residuals").
    pub rays: usize,
}

/// What one weighted step reports back.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepReport {
    /// Largest correction to a coordinate of a resolved object point (object units).
    pub max_correction: f64,
    /// Largest correction of the other unknowns the convergence test watches, in object
    /// units: projection centres, angles times the length scale, shared camera parameters as
    /// the image displacement they cause times length / principal distance (0: none watched).
    pub max_image_correction: f64,
    /// Whether Levenberg-Marquardt damping was needed to reduce the weighted sum of squares.
    pub damped: bool,
    /// Decrease of the weighted sum of squares relative to its value before the step.
    pub relative_decrease: f64,
}

/// Why a model could not take a step.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ModelFailure {
    /// `singular` or `diverged`.
    pub kind: Status,
    /// What happened, in words.
    pub message: String,
}

/// An adjustment model that the schedule can drive (docs/architecture.md, seam 1).
pub trait Model {
    /// The observation groups, in a fixed order.
    fn groups(&self) -> &[GroupInfo];
    /// The a priori standard deviation of unit weight.
    fn sigma_ref(&self) -> f64;
    /// Number of free unknowns.
    fn free_unknowns(&self) -> usize;
    /// The length that the convergence ratio multiplies (flying height, viewing distance).
    fn length_scale(&self) -> f64;
    /// Residual components (observed minus computed) at the current estimate, group after group.
    fn residuals(&self, out: &mut [f64]);
    /// One iteration with the given normal-equation weights per group (`ap * max(p, floor)`);
    /// `p` (the literal weights) decides which points are resolved. On success `residuals`
    /// (on entry: those at the current estimate) holds those at the new estimate.
    fn step(
        &mut self,
        weights: &[f64],
        p: &[f64],
        residuals: &mut [f64],
    ) -> Result<StepReport, ModelFailure>;
    /// Which object points (or other unknowns the convergence test watches) are resolved by `p`.
    fn resolved(&self, p: &[f64]) -> Vec<bool>;
    /// The relative residual to which the following steps may solve their linear system
    /// (0: exactly). The schedule sets it before every step: `reweighting_tolerance` in the
    /// phases whose weights change from step to step, 0 in least squares. A model that always
    /// solves exactly ignores it.
    fn set_step_tolerance(&mut self, tolerance: f64) {
        let _ = tolerance;
    }
    /// The most reweighting steps the schedule may still take, the next one included (0 in
    /// least squares): what a model that reuses work from step to step can weigh its renewal
    /// against. A model that reuses nothing ignores it.
    fn set_remaining_steps(&mut self, steps: usize) {
        let _ = steps;
    }
    /// Redundancy numbers at the current estimate with the normal-equation weights `weights`
    /// (as `step` gets them): per group, the sum over its components of the diagonal of
    /// Q_vv P, so that they add up to n - u. `None`: this model cannot compute them.
    fn redundancy_numbers(&mut self, weights: &[f64]) -> Option<Vec<f64>> {
        let _ = weights;
        None
    }
    /// The diagonal of Q_vv P per component, in the order of the residuals. By default each
    /// group's redundancy number spread evenly over its components (exact for one-component
    /// groups).
    fn redundancy_per_component(&mut self, weights: &[f64]) -> Option<Vec<f64>> {
        let numbers = self.redundancy_numbers(weights)?;
        let groups = self.groups();
        if numbers.len() != groups.len() {
            return None;
        }
        Some(
            groups
                .iter()
                .zip(&numbers)
                .flat_map(|(g, &r)| std::iter::repeat_n(r / g.components as f64, g.components))
                .collect(),
        )
    }
}

/// A phase of the schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Weights one.
    LeastSquares,
    /// The drastic weight function.
    Drastic,
    /// The soft weight function.
    Soft,
    /// The Lp-norm weights.
    Lp,
    /// Data snooping: least squares after the first removal.
    Snooping,
    /// Huber weights.
    Huber,
    /// Tukey biweight weights.
    Tukey,
    /// Cauchy weights.
    Cauchy,
    /// IGG-III weights.
    Igg3,
    /// L1 weights.
    L1,
}

impl Phase {
    /// The name used in traces.
    pub fn name(self) -> &'static str {
        match self {
            Phase::LeastSquares => "least_squares",
            Phase::Drastic => "drastic",
            Phase::Soft => "soft",
            Phase::Lp => "lp",
            Phase::Snooping => "snooping",
            Phase::Huber => "huber",
            Phase::Tukey => "tukey",
            Phase::Cauchy => "cauchy",
            Phase::Igg3 => "igg3",
            Phase::L1 => "l1",
        }
    }

    /// Whether the weights change from step to step in this phase (all but least squares and
    /// the least-squares rounds of data snooping).
    pub fn reweights(self) -> bool {
        !matches!(self, Phase::LeastSquares | Phase::Snooping)
    }
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// The convergence rule held.
    Converged,
    /// An iteration limit was reached first; every result is still there.
    NotConverged,
    /// The normal equations were singular.
    Singular,
    /// The solution ran away (no step reduced the weighted sum of squares, or numbers overflowed).
    Diverged,
    /// The redundancy n' - u is not positive.
    NoRedundancy,
    /// The method needs something the model cannot compute (redundancy numbers).
    Unsupported,
    /// The observer asked to stop (Ctrl-C, a failing progress callback) after an iteration.
    Interrupted,
}

impl Status {
    /// The name used in summary.json.
    pub fn name(self) -> &'static str {
        match self {
            Status::Converged => "converged",
            Status::NotConverged => "not_converged",
            Status::Singular => "singular",
            Status::Diverged => "diverged",
            Status::NoRedundancy => "no_redundancy",
            Status::Unsupported => "unsupported",
            Status::Interrupted => "interrupted",
        }
    }

    /// Whether the adjustment ran to its end (with or without converging).
    pub fn ran(self) -> bool {
        matches!(self, Status::Converged | Status::NotConverged)
    }
}

/// One line of the iteration trace (docs/method.md, "Phases").
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TraceEntry {
    /// Phase of the iteration.
    pub phase: Phase,
    /// Iteration number within its phase, from 1.
    pub iteration: usize,
    /// sigma0 from the residuals after this iteration's update.
    pub sigma0: f64,
    /// Groups with p < 1 in this iteration.
    pub reduced: usize,
    /// Groups with p < sigma0_min_weight in this iteration.
    pub rejected: usize,
    /// Largest correction to a resolved object point coordinate.
    pub max_correction: f64,
    /// Whether the step needed damping.
    pub damped: bool,
}

/// The outcome of a run of the schedule.
#[derive(Debug, Clone, Serialize)]
pub struct Adjustment {
    /// How the run ended.
    pub status: Status,
    /// A message for failures.
    pub message: Option<String>,
    /// The method that ran.
    pub method: Method,
    /// sigma0 with the final weights (docs/method.md, "Final weights and gross errors").
    pub sigma0: f64,
    /// n' - u with the final weights.
    pub redundancy: i64,
    /// The iteration trace.
    pub trace: Vec<TraceEntry>,
    /// Final residual components, group after group.
    pub residuals: Vec<f64>,
    /// Offsets of each group's components in `residuals` (one more than groups).
    pub offsets: Vec<usize>,
    /// Group residual r.
    pub r: Vec<f64>,
    /// Standardized residual u of the final weights.
    pub u: Vec<f64>,
    /// Final weight p.
    pub p: Vec<f64>,
    /// Whether each group is a gross error.
    pub gross: Vec<bool>,
    /// The model's resolved flags with the final weights.
    pub resolved: Vec<bool>,
}

impl Adjustment {
    /// The residual components of group `g`.
    pub fn v(&self, g: usize) -> &[f64] {
        &self.residuals[self.offsets[g]..self.offsets[g + 1]]
    }

    /// The residuals as a row-major table of `width` columns per group, NaN where a group has
    /// fewer components.
    pub fn residual_table(&self, width: usize) -> Vec<f64> {
        let n = self.offsets.len().saturating_sub(1);
        (0..n)
            .flat_map(|g| (0..width).map(move |k| self.v(g).get(k).copied().unwrap_or(f64::NAN)))
            .collect()
    }

    /// The most components of any group.
    pub fn max_components(&self) -> usize {
        self.offsets
            .windows(2)
            .map(|w| w[1] - w[0])
            .max()
            .unwrap_or(0)
    }
}

struct Groups<'a> {
    info: &'a [GroupInfo],
    offsets: &'a [usize],
}

/// Groups per chunk of a parallel sum over groups: the chunks, and so the sum, do not depend on
/// the threads.
const SUM_CHUNK: usize = 4096;

impl Groups<'_> {
    fn r(&self, v: &[f64]) -> Vec<f64> {
        self.info
            .par_iter()
            .enumerate()
            .map(|(g, info)| {
                let comps = &v[self.offsets[g]..self.offsets[g + 1]];
                if info.components == 1 {
                    comps[0].abs()
                } else {
                    (comps.iter().map(|x| x * x).sum::<f64>() / info.components as f64).sqrt()
                }
            })
            .collect()
    }

    fn count_below(p: &[f64], bound: f64) -> usize {
        p.par_iter().filter(|&&x| x < bound).count()
    }

    /// sigma0 and the redundancy (docs/method.md); `weighted` includes p in the sum.
    fn sigma0(
        &self,
        v: &[f64],
        p: &[f64],
        opts: &Options,
        weighted: bool,
        free: usize,
    ) -> (f64, i64) {
        // Partial sums over fixed chunks of groups, added in order.
        let partial: Vec<(f64, usize)> = self
            .info
            .par_chunks(SUM_CHUNK)
            .enumerate()
            .map(|(c, chunk)| {
                let (mut sum, mut n) = (0.0, 0usize);
                for (k, info) in chunk.iter().enumerate() {
                    let g = c * SUM_CHUNK + k;
                    if p[g] < opts.sigma0_min_weight {
                        continue;
                    }
                    let comps = &v[self.offsets[g]..self.offsets[g + 1]];
                    let ss: f64 = comps.iter().map(|x| x * x).sum();
                    let w = if weighted { p[g] } else { 1.0 };
                    sum += info.ap * w * ss;
                    n += info.components;
                }
                (sum, n)
            })
            .collect();
        let (sum, n) = partial
            .iter()
            .fold((0.0, 0usize), |(s, n), &(ps, pn)| (s + ps, n + pn));
        let redundancy = n as i64 - free as i64;
        let sigma0 = if redundancy > 0 {
            (sum / redundancy as f64).sqrt()
        } else {
            f64::NAN
        };
        (sigma0, redundancy)
    }

    /// Standardized residuals u = m sqrt(ap) r / (sigma0 d) and their weights, d a group's
    /// redundancy scale (danish_redundancy) or 1.
    fn danish_weights(
        &self,
        r: &[f64],
        sigma0: f64,
        f: &WeightFunction,
        multiplier: Option<&Options>,
        redundancy_scale: Option<&[f64]>,
    ) -> (Vec<f64>, Vec<f64>) {
        // Each group on its own (an exp and a power each): in parallel, the same in any order.
        self.info
            .par_iter()
            .enumerate()
            .map(|(g, info)| {
                let m = match multiplier {
                    Some(o) if info.kind == GroupKind::Image => match info.rays {
                        2 => o.multiplier_two_rays,
                        3 => o.multiplier_three_rays,
                        _ => 1.0,
                    },
                    _ => 1.0,
                };
                let scale = redundancy_scale.map_or(1.0, |d| d[g]);
                let ug = m * info.ap.sqrt() * r[g] / (sigma0 * scale);
                (ug, f.weight(ug))
            })
            .unzip()
    }

    /// Standardized residuals u = sqrt(ap) r / scale and an M-estimator's weights.
    fn estimator_weights(&self, r: &[f64], scale: f64, e: &Estimator) -> (Vec<f64>, Vec<f64>) {
        let u: Vec<f64> = self
            .info
            .iter()
            .zip(r)
            .map(|(info, &rg)| info.ap.sqrt() * rg / scale)
            .collect();
        let p = u.iter().map(|&ug| e.weight(ug)).collect();
        (u, p)
    }
}

/// Which final groups an M-estimator flags (docs/method.md): redescending ones by their weight
/// (Tukey: p < flag_below; IGG-III: the rejection segment u > k1), the others by |u|.
fn estimator_flags(e: &Estimator, u: &[f64], p: &[f64], opts: &Options) -> Vec<bool> {
    u.iter()
        .zip(p)
        .map(|(&ug, &pg)| match e {
            Estimator::Tukey { .. } => pg < opts.flag_below,
            Estimator::Igg3 { k1, .. } => ug > *k1 || ug.is_nan(),
            _ => ug > opts.flag_u_above || ug.is_nan(),
        })
        .collect()
}

/// Weights as they enter sigma0 in the M-estimator phases: zero for the groups the method
/// flags (an outlier must not inflate the scale that judges it), one otherwise: a trimmed
/// least-squares scale, since a weighted one shrinks as the weights fall and then rejects more.
fn sigma0_weights(e: &Estimator, u: &[f64], p: &[f64], opts: &Options) -> Vec<f64> {
    estimator_flags(e, u, p, opts)
        .iter()
        .map(|&flag| if flag { 0.0 } else { 1.0 })
        .collect()
}

/// Redundancy below which a component counts as having none: its residual is rounding noise.
const NO_REDUNDANCY: f64 = 1e-6;

/// One component's scale for danish_redundancy: its residual v over d is the residual
/// standardized by its own redundancy as it would be had the group its a priori weight, every
/// other group keeping its current weight (docs/method.md). From the redundancy `r` at the
/// weight factor `w` (normal-equation weight over ap) that produced v: full weight gives the
/// residual v r0 / r with r0 = r w / (r w + 1 - r), so d^2 = r^2 / r0 = r^2 + r (1 - r) / w,
/// a value that does not depend on w: the component's own weight cannot push its u up or
/// down. `None` when r0 is below `share` times `r_ls`, its least-squares redundancy (the others
/// that fixed it have lost their weight, as when both rays of a two-ray point are reduced), or
/// below `NO_REDUNDANCY`.
fn full_weight_scale(r: f64, r_ls: f64, w: f64, share: f64) -> Option<f64> {
    let r = r.clamp(0.0, 1.0);
    let d2 = r * r + r * (1.0 - r) / w;
    let r0 = if d2 > 0.0 { r * r / d2 } else { 0.0 };
    (r0 >= NO_REDUNDANCY && r0 >= share * r_ls).then(|| d2.sqrt())
}

/// The scale d of one group for danish_redundancy, u = sqrt(ap) r_g / (sigma0 d), with r_g the
/// root mean square of the residual components `v`; `red` are their redundancy numbers at the
/// weight factor `w`, `red_ls` at least squares. u is the root mean square of the testable
/// components' standardized residuals; without any, of all components standardized by their
/// current redundancy (the formula at the current weights), which keeps a group whose
/// checks have gone as reduced as its residual says.
fn group_scale(v: &[f64], red: &[f64], red_ls: &[f64], w: f64, share: f64) -> f64 {
    let mut tested = (0.0, 0usize);
    for ((&vc, &rc), &rl) in v.iter().zip(red).zip(red_ls) {
        if let Some(d) = full_weight_scale(rc, rl, w, share) {
            tested = (tested.0 + (vc / d).powi(2), tested.1 + 1);
        }
    }
    let n = v.len().max(1) as f64;
    let standardized = if tested.1 > 0 {
        tested.0 / tested.1 as f64
    } else {
        let current = v.iter().zip(red);
        current
            .map(|(&vc, &rc)| vc * vc / rc.clamp(NO_REDUNDANCY, 1.0))
            .sum::<f64>()
            / n
    };
    let r2 = v.iter().map(|x| x * x).sum::<f64>() / n;
    if standardized > 0.0 && r2 > 0.0 {
        (r2 / standardized).sqrt()
    } else {
        1.0
    }
}

/// sigma0 bounded below by `sigma0_floor` times sigma_ref.
fn floored(sigma0: f64, opts: &Options, sigma_ref: f64) -> f64 {
    sigma0.max(opts.sigma0_floor * sigma_ref)
}

struct Runner<'m, M: Model> {
    model: &'m mut M,
    opts: Options,
    groups: Vec<GroupInfo>,
    offsets: Vec<usize>,
    v: Vec<f64>,
    sigma0: f64,
    trace: Vec<TraceEntry>,
    tolerance: f64,
    free: usize,
    /// Normal-equation weights of the last iteration (those the current residuals belong to).
    last_weights: Vec<f64>,
    /// danish_redundancy: the final u and p (docs/method.md, "Final weights and gross errors").
    final_weights: Option<(Vec<f64>, Vec<f64>)>,
    /// danish_redundancy: the redundancy per component at least squares.
    ls_redundancy: Option<Vec<f64>>,
    /// snooping: the final w-test statistics.
    final_w: Option<Vec<f64>>,
    /// snooping: removed groups.
    removed: Vec<bool>,
    /// The a priori sigma of unit weight.
    sigma_ref: f64,
}

enum Iteration {
    Converged,
    Continue,
}

impl<M: Model> Runner<'_, M> {
    /// sigma0 as the standardized residuals divide by it: never below `sigma0_floor` times
    /// sigma_ref, so that exact data (sigma0 = 0) give u = 0, not 0/0.
    fn scale(&self) -> f64 {
        floored(self.sigma0, &self.opts, self.sigma_ref)
    }

    fn groups(&self) -> Groups<'_> {
        Groups {
            info: &self.groups,
            offsets: &self.offsets,
        }
    }

    /// One iteration with literal weights `p`; records the trace line.
    fn iterate(
        &mut self,
        phase: Phase,
        iteration: usize,
        p: &[f64],
        observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
    ) -> Result<Iteration, ModelFailure> {
        self.iterate_with(phase, iteration, p, p, observer)
    }

    /// One iteration with literal weights `p`, sigma0 and `rejected` from `sigma0_p`.
    fn iterate_with(
        &mut self,
        phase: Phase,
        iteration: usize,
        p: &[f64],
        sigma0_p: &[f64],
        observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
    ) -> Result<Iteration, ModelFailure> {
        let (floor, ceiling) = (
            self.opts.normal_weight_floor,
            self.opts.normal_weight_ceiling,
        );
        let weights: Vec<f64> = self
            .groups
            .par_iter()
            .zip(p)
            .map(|(g, &pg)| g.ap * pg.clamp(floor, ceiling))
            .collect();
        self.model.set_step_tolerance(if phase.reweights() {
            self.opts.reweighting_tolerance
        } else {
            0.0
        });
        self.model
            .set_remaining_steps(remaining_steps(phase, iteration, &self.opts));
        let step = self.model.step(&weights, p, &mut self.v)?;
        self.last_weights = weights;
        let (sigma0, redundancy) = self.groups().sigma0(
            &self.v,
            sigma0_p,
            &self.opts,
            self.opts.sigma0_weighted,
            self.free,
        );
        if redundancy <= 0 {
            return Err(ModelFailure {
                kind: Status::NoRedundancy,
                message: format!("redundancy n' - u = {redundancy} is not positive: too few observations keep a weight of at least {}", self.opts.sigma0_min_weight),
            });
        }
        if !sigma0.is_finite()
            || !step.max_correction.is_finite()
            || !step.max_image_correction.is_finite()
        {
            return Err(ModelFailure {
                kind: Status::Diverged,
                message: format!(
                    "{} iteration {iteration}: sigma0 or the corrections are not finite",
                    phase.name()
                ),
            });
        }
        self.sigma0 = sigma0;
        let entry = TraceEntry {
            phase,
            iteration,
            sigma0,
            reduced: Groups::count_below(p, 1.0),
            rejected: Groups::count_below(sigma0_p, self.opts.sigma0_min_weight),
            max_correction: step.max_correction,
            damped: step.damped,
        };
        let wanted = observer(&entry);
        self.trace.push(entry);
        if wanted.is_break() {
            return Err(ModelFailure {
                kind: Status::Interrupted,
                message: format!("interrupted after {} iteration {iteration}", phase.name()),
            });
        }
        let stalled = self.opts.function_tolerance > 0.0
            && step.relative_decrease < self.opts.function_tolerance;
        // The points' test decides as before; an iteration whose images (or shared camera
        // parameters) still move has not converged, even with no free point to watch.
        let still =
            step.max_correction < self.tolerance && step.max_image_correction < self.tolerance;
        Ok(if still || stalled {
            Iteration::Converged
        } else {
            Iteration::Continue
        })
    }

    fn least_squares(
        &mut self,
        iterations: usize,
        observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
    ) -> Result<bool, ModelFailure> {
        let ones = vec![1.0; self.groups.len()];
        for i in 1..=iterations {
            if let Iteration::Converged = self.iterate(Phase::LeastSquares, i, &ones, observer)? {
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// Redundancy numbers of each group (the sum over its components) at the last iteration's
    /// weights, those the current residuals belong to.
    fn redundancy_numbers(&mut self) -> Result<Vec<f64>, ModelFailure> {
        let weights = self.last_weights.clone();
        let numbers = self
            .model
            .redundancy_numbers(&weights)
            .ok_or_else(|| self.without_redundancy_numbers())?;
        if numbers.len() != self.groups.len() {
            return Err(ModelFailure {
                kind: Status::Unsupported,
                message: format!(
                    "the model returned {} redundancy numbers for {} groups",
                    numbers.len(),
                    self.groups.len()
                ),
            });
        }
        Ok(numbers)
    }

    /// The failure of a method that needs redundancy numbers the model cannot give.
    fn without_redundancy_numbers(&self) -> ModelFailure {
        ModelFailure {
            kind: Status::Unsupported,
            message: format!(
                "the method {} needs redundancy numbers, which this model could not compute (not implemented, or a singular system)",
                self.opts.method
            ),
        }
    }

    /// Mean redundancy number of each group (sum over its components / components) at the
    /// last iteration's weights, bounded below by `redundancy_floor` and above by one.
    fn mean_redundancy(&mut self) -> Result<Vec<f64>, ModelFailure> {
        let numbers = self.redundancy_numbers()?;
        let floor = self.opts.redundancy_floor;
        Ok(self
            .groups
            .iter()
            .zip(numbers)
            .map(|(g, r)| (r / g.components as f64).max(floor).min(1.0))
            .collect())
    }

    /// danish_redundancy: the scale d of each group, u = sqrt(ap) r / (sigma0 d), at the
    /// weights that produced the current residuals (`group_scale`), over the square root of the
    /// block's mean redundancy at least squares.
    fn redundancy_scale_if_needed(&mut self) -> Result<Option<Vec<f64>>, ModelFailure> {
        if self.opts.method != Method::DanishRedundancy {
            return Ok(None);
        }
        let weights = self.last_weights.clone();
        let per_component = self
            .model
            .redundancy_per_component(&weights)
            .filter(|c| c.len() == self.v.len())
            .ok_or_else(|| self.without_redundancy_numbers())?;
        // The first call comes after the least-squares phase, at full weights.
        let at_ls = self
            .ls_redundancy
            .get_or_insert_with(|| per_component.clone());
        let share = self.opts.testable_share;
        // The Danish constants were fitted to literal residuals, which in a block of uniform
        // redundancy rbar are sqrt(rbar) times the standardized ones: scaled by sqrt(rbar), u is
        // the literal u there and departs from it only where a group's redundancy does.
        let rbar = at_ls.iter().sum::<f64>() / at_ls.len().max(1) as f64;
        let calibrate = rbar.sqrt();
        let scales = self
            .groups
            .iter()
            .enumerate()
            .map(|(g, info)| {
                let (a, b) = (self.offsets[g], self.offsets[g + 1]);
                let w = weights[g] / info.ap;
                let v = &self.v[a..b];
                group_scale(v, &per_component[a..b], &at_ls[a..b], w, share) / calibrate
            })
            .collect();
        Ok(Some(scales))
    }

    /// u and the Danish weights of `f` from the current residuals, with the residual multiplier
    /// of docs/method.md, "Observation groups and standardized residuals" when `multiplier`.
    fn danish_weights(
        &mut self,
        f: &WeightFunction,
        multiplier: bool,
    ) -> Result<(Vec<f64>, Vec<f64>), ModelFailure> {
        let r = self.groups().r(&self.v);
        let d = self.redundancy_scale_if_needed()?;
        Ok(self.groups().danish_weights(
            &r,
            self.scale(),
            f,
            multiplier.then_some(&self.opts),
            d.as_deref(),
        ))
    }

    fn danish(
        &mut self,
        observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
    ) -> Result<bool, ModelFailure> {
        self.least_squares(self.opts.ls_iterations, observer)?;
        let drastic = self.opts.drastic();
        let entering = self.sigma0;
        let mut planned = self.opts.drastic_iterations;
        let mut i = 1;
        while i <= planned {
            let (_, p) = self.danish_weights(&drastic, true)?;
            self.iterate(Phase::Drastic, i, &p, observer)?;
            if i == self.opts.drastic_iterations
                && self.sigma0 < (1.0 - self.opts.drastic_extra_decrease) * entering
            {
                planned += 1;
            }
            i += 1;
        }
        let soft = self.opts.soft();
        let mut converged = false;
        for i in 1..=self.opts.soft_max_iterations {
            let (_, p) = self.danish_weights(&soft, false)?;
            if let Iteration::Converged = self.iterate(Phase::Soft, i, &p, observer)? {
                converged = true;
                break;
            }
        }
        if self.opts.method == Method::DanishRedundancy {
            self.final_weights = Some(self.danish_weights(&soft, false)?);
        }
        Ok(converged)
    }

    /// Least squares, then the M-estimator `e` until converged (docs/method.md).
    fn m_estimator(
        &mut self,
        e: Estimator,
        observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
    ) -> Result<bool, ModelFailure> {
        let phase = match e {
            Estimator::Huber { .. } => Phase::Huber,
            Estimator::Tukey { .. } => Phase::Tukey,
            Estimator::Cauchy { .. } => Phase::Cauchy,
            Estimator::Igg3 { .. } => Phase::Igg3,
            Estimator::L1 { .. } => Phase::L1,
        };
        self.least_squares(self.opts.ls_iterations, observer)?;
        for i in 1..=self.opts.soft_max_iterations {
            let r = self.groups().r(&self.v);
            let (u, p) = self.groups().estimator_weights(&r, self.scale(), &e);
            let sigma0_p = sigma0_weights(&e, &u, &p, &self.opts);
            if let Iteration::Converged = self.iterate_with(phase, i, &p, &sigma0_p, observer)? {
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// Baarda's iterative data snooping: adjust by least squares; remove the group with the
    /// largest w-test above `snooping_critical`; repeat until none exceeds it.
    fn snooping(
        &mut self,
        observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
    ) -> Result<bool, ModelFailure> {
        let n = self.groups.len();
        let sigma_ref = self.model.sigma_ref();
        let mut p = vec![1.0; n];
        let mut iteration = 0;
        for round in 0..=self.opts.snooping_max_rounds {
            let phase = if round == 0 {
                Phase::LeastSquares
            } else {
                Phase::Snooping
            };
            if round == 1 {
                iteration = 0;
            }
            let mut converged = false;
            for _ in 0..self.opts.ls_max_iterations {
                iteration += 1;
                if let Iteration::Converged = self.iterate(phase, iteration, &p, observer)? {
                    converged = true;
                    break;
                }
            }
            let rbar = self.mean_redundancy()?;
            let r = self.groups().r(&self.v);
            let w: Vec<f64> = (0..n)
                .map(|g| self.groups[g].ap.sqrt() * r[g] / (sigma_ref * rbar[g].sqrt()))
                .collect();
            let worst = (0..n)
                .filter(|&g| p[g] > 0.0 && w[g] > self.opts.snooping_critical)
                .max_by(|&a, &b| w[a].total_cmp(&w[b]));
            self.final_w = Some(w);
            match worst {
                None => return Ok(converged),
                Some(g) if round < self.opts.snooping_max_rounds => {
                    p[g] = 0.0;
                    self.removed[g] = true;
                }
                Some(_) => break,
            }
        }
        Ok(false)
    }

    fn lp(
        &mut self,
        observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
    ) -> Result<bool, ModelFailure> {
        self.least_squares(self.opts.ls_iterations, observer)?;
        let sigma_ref = self.model.sigma_ref();
        for i in 1..=self.opts.soft_max_iterations {
            let r = self.groups().r(&self.v);
            let p: Vec<f64> = self
                .groups
                .iter()
                .zip(&r)
                .map(|(g, &rg)| lp_weight(g.ap.sqrt() * rg / sigma_ref, self.opts.lp_norm, i))
                .collect();
            if let Iteration::Converged = self.iterate(Phase::Lp, i, &p, observer)? {
                return Ok(true);
            }
        }
        Ok(false)
    }
}

/// The most reweighting steps left in the schedule at iteration `iteration` of `phase`, that one
/// included: the drastic phase's (with its possible extra one) and the soft phase's, or those
/// of the single reweighting phase of the other methods.
fn remaining_steps(phase: Phase, iteration: usize, opts: &Options) -> usize {
    let soft = opts.soft_max_iterations;
    match phase {
        Phase::LeastSquares | Phase::Snooping => 0,
        Phase::Drastic => {
            (opts.drastic_iterations + 2)
                .saturating_sub(iteration)
                .max(1)
                + soft
        }
        _ => (soft + 1).saturating_sub(iteration).max(1),
    }
}

/// Run the schedule of `opts.method` on `model`, calling `observer` after every iteration; the
/// run stops with status `interrupted` after an iteration for which it returns `Break`.
pub fn run_schedule<M: Model>(
    model: &mut M,
    opts: &Options,
    observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
) -> Adjustment {
    let groups = model.groups().to_vec();
    let mut offsets = Vec::with_capacity(groups.len() + 1);
    offsets.push(0);
    for g in &groups {
        offsets.push(offsets.last().copied().unwrap_or(0) + g.components);
    }
    let mut v = vec![0.0; *offsets.last().unwrap_or(&0)];
    model.residuals(&mut v);
    let tolerance = opts.convergence_ratio * model.length_scale();
    let free = model.free_unknowns();
    let mut runner = Runner {
        model,
        opts: opts.clone(),
        groups,
        offsets,
        v,
        sigma0: f64::NAN,
        trace: Vec::new(),
        tolerance,
        free,
        last_weights: Vec::new(),
        final_weights: None,
        ls_redundancy: None,
        final_w: None,
        removed: Vec::new(),
        sigma_ref: 0.0,
    };
    runner.sigma_ref = runner.model.sigma_ref();
    runner.last_weights = runner.groups.iter().map(|g| g.ap).collect();
    runner.removed = vec![false; runner.groups.len()];
    // Too few observations whatever the weights: say so before any step moves the estimate.
    let components = runner.v.len();
    let redundancy = components as i64 - free as i64;
    if redundancy <= 0 {
        let outcome = Err(ModelFailure {
            kind: Status::NoRedundancy,
            message: format!(
                "redundancy n - u = {redundancy} is not positive: {components} observation components for {free} free unknowns"
            ),
        });
        return finish(runner, outcome);
    }
    let outcome = match opts.method {
        Method::LeastSquares => runner.least_squares(opts.ls_max_iterations, observer),
        Method::Danish | Method::DanishRedundancy => runner.danish(observer),
        Method::Lp => runner.lp(observer),
        Method::Snooping => runner.snooping(observer),
        Method::Huber | Method::Tukey | Method::Cauchy | Method::Igg3 | Method::L1 => {
            match opts.estimator() {
                Some(e) => runner.m_estimator(e, observer),
                None => Err(ModelFailure {
                    kind: Status::Unsupported,
                    message: format!("no weight function for the method {}", opts.method),
                }),
            }
        }
    };
    finish(runner, outcome)
}

fn finish<M: Model>(runner: Runner<'_, M>, outcome: Result<bool, ModelFailure>) -> Adjustment {
    let opts = &runner.opts;
    let g = runner.groups();
    let r = g.r(&runner.v);
    let n = runner.groups.len();
    let (status, message) = match &outcome {
        Ok(true) => (Status::Converged, None),
        Ok(false) => (Status::NotConverged, None),
        Err(f) => (f.kind, Some(f.message.clone())),
    };
    let sigma_ref = runner.model.sigma_ref();
    let scale = floored(runner.sigma0, opts, sigma_ref);
    let failed = !status.ran()
        || !runner.sigma0.is_finite()
        || (opts.method == Method::DanishRedundancy && runner.final_weights.is_none())
        || (opts.method == Method::Snooping && runner.final_w.is_none());
    let no_final_weights = || {
        let p = vec![1.0; n];
        let (s, red) = g.sigma0(&runner.v, &p, opts, false, runner.free);
        (vec![f64::NAN; n], p, vec![false; n], s, red)
    };
    let (u, p, gross, sigma0, redundancy) = match (opts.method, opts.estimator()) {
        // A failed run has no final weights: it flags nothing and reports the state it reached.
        _ if failed => no_final_weights(),
        (Method::LeastSquares, _) => {
            let u: Vec<f64> = runner
                .groups
                .iter()
                .zip(&r)
                .map(|(gi, &rg)| gi.ap.sqrt() * rg / scale)
                .collect();
            let p = vec![1.0; n];
            let (s, red) = g.sigma0(&runner.v, &p, opts, true, runner.free);
            (u, p, vec![false; n], s, red)
        }
        (Method::Danish | Method::DanishRedundancy, _) => {
            // docs/method.md, "Final weights and gross errors": final weights from the final residuals with the soft function.
            let (u, p) = match &runner.final_weights {
                Some(up) => up.clone(),
                None => g.danish_weights(&r, scale, &opts.soft(), None, None),
            };
            let gross: Vec<bool> = p.iter().map(|&x| x < opts.flag_below).collect();
            let (s, red) = g.sigma0(&runner.v, &p, opts, opts.sigma0_weighted, runner.free);
            (u, p, gross, s, red)
        }
        (Method::Lp, _) => {
            // Lp (docs/method.md, "Phases"): flags by the final-weight rule relative to sigma_ref; sigma0 is the
            // least-squares sigma0 of the groups not flagged.
            let (u, p) = g.danish_weights(&r, sigma_ref, &opts.soft(), None, None);
            let gross: Vec<bool> = p.iter().map(|&x| x < opts.flag_below).collect();
            let kept: Vec<f64> = gross.iter().map(|&fl| if fl { 0.0 } else { 1.0 }).collect();
            let (s, red) = g.sigma0(&runner.v, &kept, opts, false, runner.free);
            (u, p, gross, s, red)
        }
        (Method::Snooping, _) => {
            // Flags = removed groups; u = the w-test; sigma0 = least squares without them.
            let u = runner.final_w.clone().unwrap_or_else(|| vec![f64::NAN; n]);
            let p: Vec<f64> = runner
                .removed
                .iter()
                .map(|&x| if x { 0.0 } else { 1.0 })
                .collect();
            let (s, red) = g.sigma0(&runner.v, &p, opts, false, runner.free);
            (u, p, runner.removed.clone(), s, red)
        }
        (_, Some(e)) => {
            // As docs/method.md, "Final weights and gross errors": final weights once more from the final residuals.
            let (u, p) = g.estimator_weights(&r, scale, &e);
            let gross = estimator_flags(&e, &u, &p, opts);
            let sp = sigma0_weights(&e, &u, &p, opts);
            let (s, red) = g.sigma0(&runner.v, &sp, opts, opts.sigma0_weighted, runner.free);
            (u, p, gross, s, red)
        }
        (_, None) => no_final_weights(),
    };
    // Final weights that leave no redundancy, or a sigma0 that is not a number, are a failed
    // run for every method: nothing can be said about the observations they flag.
    let final_failure = if !status.ran() {
        None
    } else if redundancy <= 0 {
        let flagged = gross.iter().filter(|&&x| x).count();
        Some((
            Status::NoRedundancy,
            format!(
                "the final weights leave redundancy n' - u = {redundancy}, not positive: \
                 {flagged} of {n} groups are flagged as gross errors and too few observations \
                 keep a weight of at least {} to estimate sigma0",
                opts.sigma0_min_weight
            ),
        ))
    } else if !sigma0.is_finite() {
        Some((
            Status::Diverged,
            format!("the final sigma0 is not finite ({sigma0}) with redundancy {redundancy}"),
        ))
    } else {
        None
    };
    let (status, message, u, p, gross, sigma0, redundancy) = match final_failure {
        Some((kind, text)) => {
            let (u, p, gross, s, red) = no_final_weights();
            (kind, Some(text), u, p, gross, s, red)
        }
        None => (status, message, u, p, gross, sigma0, redundancy),
    };
    let resolved = runner.model.resolved(&p);
    let offsets = runner.offsets.clone();
    Adjustment {
        status,
        message,
        method: opts.method,
        sigma0,
        redundancy,
        trace: runner.trace,
        residuals: runner.v,
        offsets,
        r,
        u,
        p,
        gross,
        resolved,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn remaining_steps_count_the_drastic_extra_step_and_the_soft_limit() {
        let o = Options::default(); // 2 drastic (+1), 10 soft
        assert_eq!(remaining_steps(Phase::LeastSquares, 3, &o), 0);
        assert_eq!(remaining_steps(Phase::Drastic, 1, &o), 3 + 10);
        assert_eq!(remaining_steps(Phase::Drastic, 3, &o), 1 + 10);
        assert_eq!(remaining_steps(Phase::Soft, 1, &o), 10);
        assert_eq!(remaining_steps(Phase::Soft, 10, &o), 1);
        assert_eq!(remaining_steps(Phase::Huber, 4, &o), 7);
        assert_eq!(remaining_steps(Phase::Snooping, 1, &o), 0);
    }

    /// Repeated measurements of one unknown: the simplest model the schedule can drive.
    struct Mean {
        obs: Vec<f64>,
        x: f64,
        groups: Vec<GroupInfo>,
    }

    impl Mean {
        fn new(obs: Vec<f64>) -> Self {
            let groups = vec![
                GroupInfo {
                    kind: GroupKind::Other,
                    components: 1,
                    ap: 1.0,
                    rays: 0
                };
                obs.len()
            ];
            Mean {
                obs,
                x: 0.0,
                groups,
            }
        }
    }

    impl Model for Mean {
        fn groups(&self) -> &[GroupInfo] {
            &self.groups
        }
        fn sigma_ref(&self) -> f64 {
            1.0
        }
        fn free_unknowns(&self) -> usize {
            1
        }
        fn length_scale(&self) -> f64 {
            1.0
        }
        fn residuals(&self, out: &mut [f64]) {
            for (o, l) in out.iter_mut().zip(&self.obs) {
                *o = l - self.x;
            }
        }
        fn step(
            &mut self,
            weights: &[f64],
            _p: &[f64],
            residuals: &mut [f64],
        ) -> Result<StepReport, ModelFailure> {
            let w: f64 = weights.iter().sum();
            let dx = weights
                .iter()
                .zip(residuals.iter())
                .map(|(w, v)| w * v)
                .sum::<f64>()
                / w;
            self.x += dx;
            self.residuals(residuals);
            Ok(StepReport {
                max_correction: dx.abs(),
                max_image_correction: 0.0,
                damped: false,
                relative_decrease: 1.0,
            })
        }
        fn resolved(&self, _p: &[f64]) -> Vec<bool> {
            vec![true]
        }
    }

    /// The mean watched as an image parameter would be: no point correction at all, and an
    /// image correction that shrinks a hundredfold per step (a block of fixed control points).
    struct HeldPoints {
        mean: Mean,
        image_correction: f64,
    }

    impl Model for HeldPoints {
        fn groups(&self) -> &[GroupInfo] {
            self.mean.groups()
        }
        fn sigma_ref(&self) -> f64 {
            self.mean.sigma_ref()
        }
        fn free_unknowns(&self) -> usize {
            self.mean.free_unknowns()
        }
        fn length_scale(&self) -> f64 {
            self.mean.length_scale()
        }
        fn residuals(&self, out: &mut [f64]) {
            self.mean.residuals(out)
        }
        fn step(
            &mut self,
            weights: &[f64],
            p: &[f64],
            residuals: &mut [f64],
        ) -> Result<StepReport, ModelFailure> {
            let report = self.mean.step(weights, p, residuals)?;
            let image_correction = self.image_correction;
            self.image_correction *= 0.01;
            Ok(StepReport {
                max_correction: 0.0,
                max_image_correction: image_correction,
                ..report
            })
        }
        fn resolved(&self, p: &[f64]) -> Vec<bool> {
            self.mean.resolved(p)
        }
    }

    #[test]
    fn moving_images_keep_a_run_without_point_corrections_going() {
        let run = |image_correction: f64, ls_max_iterations: usize| {
            let opts = Options {
                method: Method::LeastSquares,
                ls_max_iterations,
                ..Options::default()
            };
            let mut m = HeldPoints {
                mean: Mean::new(sample()),
                image_correction,
            };
            run_schedule(&mut m, &opts, &mut |_| ControlFlow::Continue(()))
        };
        // tolerance 1e-5 x length 1: corrections 1, 1e-2, 1e-4 keep it going, 1e-6 stops it
        let d = run(1.0, 10);
        assert_eq!(d.status, Status::Converged, "{:?}", d.message);
        assert_eq!(d.trace.len(), 4);
        assert!(d.trace.iter().all(|t| t.max_correction == 0.0));
        // images at rest: the points' test decides alone, after the first step as before
        let d = run(0.0, 10);
        assert_eq!((d.status, d.trace.len()), (Status::Converged, 1));
        // images still moving at the iteration limit
        let d = run(1.0, 3);
        assert_eq!((d.status, d.trace.len()), (Status::NotConverged, 3));
        // a correction that is not finite is a diverged run, as a point's is
        let d = run(f64::NAN, 10);
        assert_eq!(d.status, Status::Diverged, "{:?}", d.message);
    }

    fn sample() -> Vec<f64> {
        // Deterministic "noise" of sigma about 1 around 100, and one blunder of 25.
        let mut obs: Vec<f64> = (0..40)
            .map(|i| 100.0 + ((i * 37 % 17) as f64 - 8.0) / 4.9)
            .collect();
        obs[7] += 25.0;
        obs
    }

    #[test]
    fn final_weights_without_redundancy_are_a_failure_for_every_method() {
        // Lp flags relative to sigma_ref: residuals of about 100 sigma_ref flag every group,
        // which leaves no observation for sigma0 (redundancy 0 - 1 = -1).
        let obs: Vec<f64> = (0..12).map(|i| 100.0 * (i % 2) as f64).collect();
        let opts = Options {
            method: Method::Lp,
            lp_norm: 2.0,
            ..Options::default()
        };
        let mut m = Mean::new(obs.clone());
        let d = run_schedule(&mut m, &opts, &mut |_| ControlFlow::Continue(()));
        assert_eq!(d.status, Status::NoRedundancy, "{:?}", d.message);
        let message = d.message.unwrap_or_default();
        assert!(message.contains("redundancy n' - u = -1"), "{message}");
        assert!(message.contains("12 of 12 groups are flagged"), "{message}");
        assert!(d.gross.iter().all(|g| !g) && d.sigma0.is_finite() && d.redundancy > 0);
        // The same data with a method whose final weights keep enough observations ran.
        let mut m = Mean::new(obs);
        let opts = Options {
            method: Method::LeastSquares,
            ..Options::default()
        };
        let d = run_schedule(&mut m, &opts, &mut |_| ControlFlow::Continue(()));
        assert!(d.status.ran(), "{:?}", d.status);
    }

    #[test]
    fn exact_data_keep_every_weight() {
        // sigma0 = 0: without the floor u = 0/0 and every group would be rejected.
        let mut m = Mean::new(vec![2.5; 12]);
        let d = run_schedule(&mut m, &Options::default(), &mut |_| {
            ControlFlow::Continue(())
        });
        assert_eq!(d.status, Status::Converged);
        assert_eq!(d.sigma0, 0.0);
        assert!(d.gross.iter().all(|g| !g) && d.p.iter().all(|&p| p == 1.0));
        assert_eq!(m.x, 2.5);
    }

    #[test]
    fn least_squares_flags_nothing_and_danish_finds_the_blunder() {
        let opts = Options {
            method: Method::LeastSquares,
            ..Options::default()
        };
        let mut m = Mean::new(sample());
        let ls = run_schedule(&mut m, &opts, &mut |_| ControlFlow::Continue(()));
        assert_eq!(ls.status, Status::Converged);
        assert!(ls.gross.iter().all(|g| !g));
        assert!(ls.sigma0 > 3.0, "least squares sigma0 {}", ls.sigma0);

        let mut m = Mean::new(sample());
        let d = run_schedule(&mut m, &Options::default(), &mut |_| {
            ControlFlow::Continue(())
        });
        assert_eq!(d.status, Status::Converged);
        let flagged: Vec<usize> = (0..40).filter(|&i| d.gross[i]).collect();
        assert_eq!(flagged, vec![7]);
        assert!(
            d.sigma0 < 1.3 && d.sigma0 > 0.7,
            "danish sigma0 {}",
            d.sigma0
        );
        assert!((m.x - 100.0).abs() < 0.5);
        // Residual of the blunder estimates its size.
        assert!((d.residuals[7] - 25.0).abs() < 1.0);
        assert_eq!(d.redundancy, 39 - 1);
    }

    #[test]
    fn trace_follows_the_phases() {
        let mut m = Mean::new(sample());
        let d = run_schedule(&mut m, &Options::default(), &mut |_| {
            ControlFlow::Continue(())
        });
        let phases: Vec<Phase> = d.trace.iter().map(|t| t.phase).collect();
        let ls = phases
            .iter()
            .take_while(|&&p| p == Phase::LeastSquares)
            .count();
        let dr = phases[ls..]
            .iter()
            .take_while(|&&p| p == Phase::Drastic)
            .count();
        assert!((1..=3).contains(&ls));
        assert!((2..=3).contains(&dr));
        assert!(phases[ls + dr..].iter().all(|&p| p == Phase::Soft));
        let entering = d.trace[ls - 1].sigma0;
        let after_two = d.trace[ls + 1].sigma0;
        assert_eq!(dr == 3, after_two < 0.8 * entering);
        for (k, t) in d.trace.iter().enumerate() {
            let first = k == 0 || d.trace[k - 1].phase != t.phase;
            assert_eq!(t.iteration == 1, first);
        }
    }

    #[test]
    fn sigma0_excludes_rejected_groups_and_counts_redundancy() {
        let groups = vec![
            GroupInfo {
                kind: GroupKind::Image,
                components: 2,
                ap: 1.0,
                rays: 4
            };
            3
        ];
        let g = Groups {
            info: &groups,
            offsets: &[0, 2, 4, 6],
        };
        let v = [1.0, 1.0, 2.0, 0.0, 30.0, 30.0];
        let p = [1.0, 0.5, 0.01];
        let opts = Options::default();
        let (s, red) = g.sigma0(&v, &p, &opts, true, 1);
        assert_eq!(red, 3);
        assert!((s - ((2.0 + 0.5 * 4.0) / 3.0f64).sqrt()).abs() < 1e-15);
        let (s, _) = g.sigma0(&v, &p, &opts, false, 1);
        assert!((s - ((2.0 + 4.0) / 3.0f64).sqrt()).abs() < 1e-15);
    }

    #[test]
    fn lp_method_flags_relative_to_the_a_priori_sigma() {
        let opts = Options {
            method: Method::Lp,
            ..Options::default()
        };
        let mut m = Mean::new(sample());
        let d = run_schedule(&mut m, &opts, &mut |_| ControlFlow::Continue(()));
        assert!(d.trace.iter().any(|t| t.phase == Phase::Lp));
        let flagged: Vec<usize> = (0..40).filter(|&i| d.gross[i]).collect();
        assert_eq!(flagged, vec![7]);
    }

    /// A straight line y = a + b x: a linear model with exact redundancy numbers.
    struct Line {
        x: Vec<f64>,
        y: Vec<f64>,
        ab: [f64; 2],
        groups: Vec<GroupInfo>,
    }

    impl Line {
        fn new(x: Vec<f64>, y: Vec<f64>) -> Self {
            let groups = vec![
                GroupInfo {
                    kind: GroupKind::Other,
                    components: 1,
                    ap: 1.0,
                    rays: 0
                };
                x.len()
            ];
            Line {
                x,
                y,
                ab: [0.0, 0.0],
                groups,
            }
        }

        /// The inverse of the 2x2 normal matrix with weights w.
        fn inverse_normal(&self, w: &[f64]) -> [[f64; 2]; 2] {
            let (mut s0, mut s1, mut s2) = (0.0, 0.0, 0.0);
            for (xi, wi) in self.x.iter().zip(w) {
                s0 += wi;
                s1 += wi * xi;
                s2 += wi * xi * xi;
            }
            let det = s0 * s2 - s1 * s1;
            [[s2 / det, -s1 / det], [-s1 / det, s0 / det]]
        }
    }

    impl Model for Line {
        fn groups(&self) -> &[GroupInfo] {
            &self.groups
        }
        fn sigma_ref(&self) -> f64 {
            1.0
        }
        fn free_unknowns(&self) -> usize {
            2
        }
        fn length_scale(&self) -> f64 {
            // the extent of x: corrections below 1e-3 end the iterations
            100.0
        }
        fn residuals(&self, out: &mut [f64]) {
            for ((o, x), y) in out.iter_mut().zip(&self.x).zip(&self.y) {
                *o = y - self.ab[0] - self.ab[1] * x;
            }
        }
        fn step(
            &mut self,
            weights: &[f64],
            _p: &[f64],
            residuals: &mut [f64],
        ) -> Result<StepReport, ModelFailure> {
            let q = self.inverse_normal(weights);
            let (mut b0, mut b1) = (0.0, 0.0);
            for ((xi, wi), vi) in self.x.iter().zip(weights).zip(residuals.iter()) {
                b0 += wi * vi;
                b1 += wi * xi * vi;
            }
            let d = [q[0][0] * b0 + q[0][1] * b1, q[1][0] * b0 + q[1][1] * b1];
            self.ab = [self.ab[0] + d[0], self.ab[1] + d[1]];
            self.residuals(residuals);
            Ok(StepReport {
                max_correction: d[0].abs().max(d[1].abs()),
                max_image_correction: 0.0,
                damped: false,
                relative_decrease: 1.0,
            })
        }
        fn resolved(&self, _p: &[f64]) -> Vec<bool> {
            vec![true]
        }
        fn redundancy_numbers(&mut self, weights: &[f64]) -> Option<Vec<f64>> {
            let q = self.inverse_normal(weights);
            Some(
                self.x
                    .iter()
                    .zip(weights)
                    .map(|(&xi, &wi)| {
                        let h = q[0][0] + 2.0 * q[0][1] * xi + q[1][1] * xi * xi;
                        1.0 - wi * h
                    })
                    .collect(),
            )
        }
    }

    /// 30 points on y = 2 + 0.5 x with deterministic noise of sigma about 1, x from 0 to 29,
    /// and a leverage point at x = 120; blunders of the given sizes at the given indices.
    fn line(blunders: &[(usize, f64)]) -> Line {
        let mut x: Vec<f64> = (0..30).map(f64::from).collect();
        x.push(120.0);
        let mut y: Vec<f64> = x
            .iter()
            .enumerate()
            .map(|(i, xi)| 2.0 + 0.5 * xi + ((i * 37 % 17) as f64 - 8.0) / 4.9)
            .collect();
        for &(i, size) in blunders {
            y[i] += size;
        }
        Line::new(x, y)
    }

    fn flagged(a: &Adjustment) -> Vec<usize> {
        (0..a.gross.len()).filter(|&i| a.gross[i]).collect()
    }

    #[test]
    fn an_observer_that_breaks_stops_the_run_after_that_iteration() {
        let mut m = line(&[(3, 9.0), (17, -14.0), (25, 20.0)]);
        let mut seen = 0;
        let a = run_schedule(&mut m, &with_method(Method::Danish), &mut |t| {
            seen += 1;
            if t.phase == Phase::Drastic {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        });
        assert_eq!(a.status, Status::Interrupted);
        assert!(!a.status.ran());
        assert_eq!(a.status.name(), "interrupted");
        // the least-squares iterations and the first drastic one, then nothing more
        let ls = a
            .trace
            .iter()
            .filter(|t| t.phase == Phase::LeastSquares)
            .count();
        assert!(ls >= 1);
        assert_eq!(seen, ls + 1);
        assert_eq!(a.trace.len(), seen);
        assert_eq!(a.trace[ls].phase, Phase::Drastic);
        assert_eq!(
            a.message.as_deref(),
            Some("interrupted after drastic iteration 1")
        );
    }

    fn with_method(method: Method) -> Options {
        Options {
            method,
            ..Options::default()
        }
    }

    #[test]
    fn line_redundancy_numbers_add_up_to_n_minus_u() {
        let mut m = line(&[]);
        let w: Vec<f64> = (0..31).map(|i| 1.0 + (i % 3) as f64).collect();
        let r = m.redundancy_numbers(&w).unwrap();
        assert!((r.iter().sum::<f64>() - 29.0).abs() < 1e-12);
        assert!(r.iter().all(|&ri| (0.0..1.0).contains(&ri)));
        // the leverage point controls itself least
        let r = m.redundancy_numbers(&[1.0; 31]).unwrap();
        assert!((r.iter().sum::<f64>() - 29.0).abs() < 1e-12);
        assert!(r[30] < 0.25 && r[..30].iter().all(|&ri| ri > 0.85), "{r:?}");
    }

    #[test]
    fn every_method_flags_the_planted_blunder_and_nothing_else() {
        for method in Method::ALL {
            if method == Method::LeastSquares {
                continue;
            }
            let mut m = line(&[(12, 15.0)]);
            let a = run_schedule(&mut m, &with_method(method), &mut |_| {
                ControlFlow::Continue(())
            });
            // lp and l1 creep towards their vertex solution: 10 iterations do not settle them
            let slow = matches!(method, Method::Lp | Method::L1);
            let ok = a.status == Status::Converged || slow && a.status.ran();
            assert!(ok, "{method}: {:?} {:?}", a.status, a.message);
            assert_eq!(a.method, method);
            assert_eq!(flagged(&a), vec![12], "{method}: u {:?}", a.u);
            assert!(
                (m.ab[0] - 2.0).abs() < 1.0 && (m.ab[1] - 0.5).abs() < 0.05,
                "{method}"
            );
            assert!(
                a.sigma0 > 0.5 && a.sigma0 < 1.5,
                "{method}: sigma0 {}",
                a.sigma0
            );
        }
    }

    #[test]
    fn every_method_leaves_clean_data_alone() {
        for method in Method::ALL {
            let mut m = line(&[]);
            let a = run_schedule(&mut m, &with_method(method), &mut |_| {
                ControlFlow::Continue(())
            });
            let slow = matches!(method, Method::Lp | Method::L1);
            let ok = a.status == Status::Converged || slow && a.status.ran();
            assert!(ok, "{method}: {:?}", a.status);
            assert!(flagged(&a).is_empty(), "{method}: u {:?}", a.u);
        }
    }

    #[test]
    fn m_estimators_run_their_own_phase_after_least_squares() {
        let cases = [
            (Method::Huber, Phase::Huber),
            (Method::Tukey, Phase::Tukey),
            (Method::Cauchy, Phase::Cauchy),
            (Method::Igg3, Phase::Igg3),
            (Method::L1, Phase::L1),
        ];
        for (method, phase) in cases {
            let mut m = line(&[(5, 12.0)]);
            let a = run_schedule(&mut m, &with_method(method), &mut |_| {
                ControlFlow::Continue(())
            });
            let n_ls = a
                .trace
                .iter()
                .take_while(|t| t.phase == Phase::LeastSquares)
                .count();
            assert!((1..=3).contains(&n_ls), "{method}");
            assert!(a.trace[n_ls..].iter().all(|t| t.phase == phase), "{method}");
            assert!(a.trace.len() > n_ls, "{method}");
            let e = with_method(method).estimator().unwrap();
            for (g, &ug) in a.u.iter().enumerate() {
                assert_eq!(a.p[g], e.weight(ug), "{method} {g}");
            }
        }
    }

    #[test]
    fn danish_redundancy_fails_cleanly_without_redundancy_numbers() {
        for method in [Method::DanishRedundancy, Method::Snooping] {
            let mut m = Mean::new(sample());
            let a = run_schedule(&mut m, &with_method(method), &mut |_| {
                ControlFlow::Continue(())
            });
            assert_eq!(a.status, Status::Unsupported, "{method}");
            assert_eq!(a.status.name(), "unsupported");
            let msg = a.message.unwrap_or_default();
            assert!(msg.contains("redundancy numbers"), "{msg}");
            assert!(a.gross.iter().all(|g| !g));
            assert!(a.u.iter().all(|u| u.is_nan()));
        }
    }

    #[test]
    fn full_weight_scale_makes_u_independent_of_the_groups_own_weight() {
        // The leverage point (index 30) at weight factors from 1 down to the normal-equation
        // floor, the others at a fixed uneven pattern: sqrt(ap) v / d must stay the
        // standardized residual v / sqrt(rbar) that full weight gives.
        let others: Vec<f64> = (0..30).map(|i| [1.0, 0.4, 0.05][i % 3]).collect();
        let at = |w30: f64| {
            let mut m = line(&[(30, 12.0)]);
            let mut weights = others.clone();
            weights.push(w30);
            let mut v = vec![0.0; 31];
            m.residuals(&mut v);
            m.step(&weights, &weights, &mut v).unwrap();
            let rbar = m.redundancy_numbers(&weights).unwrap()[30];
            (v[30], rbar)
        };
        let (v1, r1) = at(1.0);
        let expect = v1 / r1.sqrt();
        assert!(expect.abs() > 1.0, "the blunder shows: {expect}");
        for w in [1.0, 0.3, 1e-3, 1e-6, 1e-10] {
            let (v, rbar) = at(w);
            let u = v / full_weight_scale(rbar, r1, w, 1e-6).unwrap();
            assert!(
                (u - expect).abs() < 1e-5 * expect.abs(),
                "w {w}: {u} vs {expect}"
            );
            // the literal standardization by the current rbar drifts with the weight
            if w < 1e-2 {
                assert!(
                    (v / rbar.sqrt() - expect).abs() > 0.1 * expect.abs(),
                    "w {w}"
                );
            }
        }
        // no redundancy, or a reduced group whose redundancy did not grow with its weight's
        // fall (the others lost their weight too): not testable
        assert_eq!(full_weight_scale(0.0, 0.5, 1.0, 0.1), None);
        assert_eq!(full_weight_scale(0.5, 0.5, 1e-10, 0.1), None);
        assert!(full_weight_scale(1.0 - 1e-10, 0.5, 1e-10, 0.1).is_some());
        // weak but present redundancy stays testable at its least-squares level
        assert!(full_weight_scale(0.008, 0.008, 1.0, 0.1).is_some());
        assert_eq!(full_weight_scale(0.0004, 0.008, 1.0, 0.1), None);
    }

    #[test]
    fn group_scale_uses_the_testable_components() {
        let share = 0.1;
        // at full weight, both components testable: u^2 = mean of v^2 / r
        let ls = [0.25, 0.5];
        let d = group_scale(&[0.3, 0.4], &[0.25, 0.5], &ls, 1.0, share);
        let r2: f64 = (0.09 + 0.16) / 2.0;
        let expect = (0.09 / 0.25 + 0.16 / 0.5) / 2.0;
        assert!((d - (r2 / expect).sqrt()).abs() < 1e-14);
        // the along-base component of a two-ray point has no redundancy: only the other counts
        let d = group_scale(&[1e-9, 0.4], &[0.0, 0.5], &[0.0, 0.5], 1.0, share);
        let u2 = (1e-18 + 0.16) / 2.0 / (d * d);
        assert!((u2 - 0.16 / 0.5).abs() < 1e-9, "{u2}");
        // nothing testable: the current redundancy standardizes
        let d = group_scale(&[0.2, 0.1], &[0.5, 0.25], &ls, 1e-10, share);
        let u2 = (0.04 + 0.01) / 2.0 / (d * d);
        assert!(
            (u2 - (0.04 / 0.5 + 0.01 / 0.25) / 2.0).abs() < 1e-12,
            "{u2}"
        );
        assert_eq!(group_scale(&[0.0, 0.0], &[0.5, 0.5], &ls, 1.0, share), 1.0);
    }

    /// The mean with redundancy numbers: r_i = 1 - w_i / sum(w).
    struct MeanWithRedundancy(Mean);

    impl Model for MeanWithRedundancy {
        fn groups(&self) -> &[GroupInfo] {
            self.0.groups()
        }
        fn sigma_ref(&self) -> f64 {
            self.0.sigma_ref()
        }
        fn free_unknowns(&self) -> usize {
            self.0.free_unknowns()
        }
        fn length_scale(&self) -> f64 {
            self.0.length_scale()
        }
        fn residuals(&self, out: &mut [f64]) {
            self.0.residuals(out)
        }
        fn step(
            &mut self,
            weights: &[f64],
            p: &[f64],
            residuals: &mut [f64],
        ) -> Result<StepReport, ModelFailure> {
            self.0.step(weights, p, residuals)
        }
        fn resolved(&self, p: &[f64]) -> Vec<bool> {
            self.0.resolved(p)
        }
        fn redundancy_numbers(&mut self, weights: &[f64]) -> Option<Vec<f64>> {
            let total: f64 = weights.iter().sum();
            Some(weights.iter().map(|w| 1.0 - w / total).collect())
        }
    }

    #[test]
    fn danish_redundancy_is_the_literal_method_at_uniform_redundancy() {
        // At least squares every measurement of the mean has the redundancy (n - 1) / n: the
        // block's mean. Scaled by it, the full-weight standardization gives the literal u as
        // long as the weights stay uniform; only the reduced blunder's u differs (its own
        // weight no longer moves it), and both methods flag it alone.
        let literal = run_schedule(&mut Mean::new(sample()), &Options::default(), &mut |_| {
            ControlFlow::Continue(())
        });
        let opts = with_method(Method::DanishRedundancy);
        let variant = run_schedule(
            &mut MeanWithRedundancy(Mean::new(sample())),
            &opts,
            &mut |_| ControlFlow::Continue(()),
        );
        assert_eq!(variant.status, Status::Converged, "{:?}", variant.message);
        assert_eq!(flagged(&variant), vec![7]);
        assert_eq!(flagged(&literal), vec![7]);
        assert_eq!(variant.trace.len(), literal.trace.len());
        // the first drastic weights come from least-squares residuals: the same for both
        let first = |a: &Adjustment| {
            let i = a
                .trace
                .iter()
                .position(|t| t.phase == Phase::Drastic)
                .unwrap();
            a.trace[i].sigma0
        };
        assert!((first(&variant) - first(&literal)).abs() < 1e-12 * first(&literal));
        // the blunder's u is its full-weight w-test: its residual from the mean of the others
        let n = 40.0;
        let others = (sample().iter().sum::<f64>() - sample()[7]) / (n - 1.0);
        let e = sample()[7] - others;
        let sigma0 = variant.trace.last().unwrap().sigma0;
        // full weight: residual e (n - 1) / n, redundancy (n - 1) / n; times sqrt(rbar). (The
        // soft weights of the others are 0.98 to 1, not 1: hence the tolerance.)
        let expect = e * ((n - 1.0) / n).sqrt() * ((n - 1.0) / n).sqrt() / sigma0;
        assert!(
            (variant.u[7] - expect).abs() < 1e-3 * expect,
            "{} vs {expect}",
            variant.u[7]
        );
        // rejected, the blunder no longer pulls: its residual is e in both
        assert!((literal.r[7] - e).abs() < 1e-3 * e && (variant.r[7] - e).abs() < 1e-3 * e);
    }

    #[test]
    fn danish_redundancy_finds_the_blunder_on_the_leverage_point() {
        // A blunder on the leverage point hides in its small residual: the literal u is small.
        let opts = with_method(Method::DanishRedundancy);
        let mut m = line(&[(30, 12.0)]);
        let a = run_schedule(&mut m, &opts, &mut |_| ControlFlow::Continue(()));
        assert_eq!(a.status, Status::Converged);
        assert_eq!(flagged(&a), vec![30], "u {:?}", a.u);
        let mut m = line(&[(30, 12.0)]);
        let d = run_schedule(&mut m, &Options::default(), &mut |_| {
            ControlFlow::Continue(())
        });
        assert!(flagged(&d) != vec![30], "literal danish {:?}", d.u);
    }

    #[test]
    fn snooping_removes_the_planted_blunders_one_per_round() {
        let mut m = line(&[(3, 9.0), (17, -14.0), (25, 20.0)]);
        let a = run_schedule(&mut m, &with_method(Method::Snooping), &mut |_| {
            ControlFlow::Continue(())
        });
        assert_eq!(a.status, Status::Converged, "{:?}", a.message);
        assert_eq!(flagged(&a), vec![3, 17, 25]);
        for g in [3, 17, 25] {
            assert_eq!(a.p[g], 0.0);
        }
        // `rejected` counts the removed groups: it grows by one per round, from 0 to 3
        let mut rejected: Vec<usize> = a.trace.iter().map(|t| t.rejected).collect();
        rejected.dedup();
        assert_eq!(rejected, vec![0, 1, 2, 3]);
        assert!(a
            .trace
            .iter()
            .all(|t| (t.phase == Phase::LeastSquares) == (t.rejected == 0)));
        // u is the w-test: below the critical value for every kept group
        for g in 0..a.u.len() {
            if !a.gross[g] {
                assert!(a.u[g] <= 3.29, "{g}: {}", a.u[g]);
            }
        }
        // the largest blunder went first: after round one only index 25 is out
        let mut m = line(&[(3, 9.0), (17, -14.0), (25, 20.0)]);
        let one = Options {
            snooping_max_rounds: 1,
            ..with_method(Method::Snooping)
        };
        let b = run_schedule(&mut m, &one, &mut |_| ControlFlow::Continue(()));
        assert_eq!(b.status, Status::NotConverged);
        assert_eq!(flagged(&b), vec![25]);
    }
}
