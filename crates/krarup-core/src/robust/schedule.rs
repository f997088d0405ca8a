//! The reweighting schedule of SPEC.md sections 4-8. It knows nothing about cameras: it drives
//! any [`Model`] that reports residuals per observation group and takes one weighted step.

use serde::Serialize;

use super::options::{Method, Options};
use super::weight::{lp_weight, WeightFunction};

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
    /// For image groups: image observations of the object point in the input (SPEC.md section 3).
    pub rays: usize,
}

/// What one weighted step reports back.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepReport {
    /// Largest correction to a coordinate of a resolved object point (object units).
    pub max_correction: f64,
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

/// An adjustment model that the schedule can drive (DESIGN.md, seam 1).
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
    /// Redundancy numbers at the current estimate with the normal-equation weights `weights`
    /// (as `step` gets them): per group, the sum over its components of the diagonal of
    /// Q_vv P, so that they add up to n - u. `None`: this model cannot compute them.
    fn redundancy_numbers(&mut self, weights: &[f64]) -> Option<Vec<f64>> {
        let _ = weights;
        None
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
}

impl Phase {
    /// The name used in traces.
    pub fn name(self) -> &'static str {
        match self {
            Phase::LeastSquares => "least_squares",
            Phase::Drastic => "drastic",
            Phase::Soft => "soft",
            Phase::Lp => "lp",
        }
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
        }
    }

    /// Whether the adjustment ran to its end (with or without converging).
    pub fn ran(self) -> bool {
        matches!(self, Status::Converged | Status::NotConverged)
    }
}

/// One line of the iteration trace (SPEC.md section 5).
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
    /// sigma0 with the final weights (SPEC.md section 7).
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

struct Groups<'a> {
    info: &'a [GroupInfo],
    offsets: Vec<usize>,
}

impl Groups<'_> {
    fn r(&self, v: &[f64]) -> Vec<f64> {
        self.info
            .iter()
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
        p.iter().filter(|&&x| x < bound).count()
    }

    /// sigma0 of SPEC.md section 4 and the redundancy; `weighted` includes p in the sum.
    fn sigma0(
        &self,
        v: &[f64],
        p: &[f64],
        opts: &Options,
        weighted: bool,
        free: usize,
    ) -> (f64, i64) {
        let mut sum = 0.0;
        let mut n = 0usize;
        for (g, info) in self.info.iter().enumerate() {
            if p[g] < opts.sigma0_min_weight {
                continue;
            }
            let comps = &v[self.offsets[g]..self.offsets[g + 1]];
            let ss: f64 = comps.iter().map(|x| x * x).sum();
            let w = if weighted { p[g] } else { 1.0 };
            sum += info.ap * w * ss;
            n += info.components;
        }
        let redundancy = n as i64 - free as i64;
        let sigma0 = if redundancy > 0 {
            (sum / redundancy as f64).sqrt()
        } else {
            f64::NAN
        };
        (sigma0, redundancy)
    }

    /// Standardized residuals u = m sqrt(ap) r / sigma0 and their weights.
    fn danish_weights(
        &self,
        r: &[f64],
        sigma0: f64,
        f: &WeightFunction,
        multiplier: Option<&Options>,
    ) -> (Vec<f64>, Vec<f64>) {
        let mut u = Vec::with_capacity(r.len());
        let mut p = Vec::with_capacity(r.len());
        for (g, info) in self.info.iter().enumerate() {
            let m = match multiplier {
                Some(o) if info.kind == GroupKind::Image => match info.rays {
                    2 => o.multiplier_two_rays,
                    3 => o.multiplier_three_rays,
                    _ => 1.0,
                },
                _ => 1.0,
            };
            let ug = m * info.ap.sqrt() * r[g] / sigma0;
            u.push(ug);
            p.push(f.weight(ug));
        }
        (u, p)
    }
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
}

enum Iteration {
    Converged,
    Continue,
}

impl<M: Model> Runner<'_, M> {
    fn groups(&self) -> Groups<'_> {
        Groups {
            info: &self.groups,
            offsets: self.offsets.clone(),
        }
    }

    /// One iteration with literal weights `p`; records the trace line.
    fn iterate(
        &mut self,
        phase: Phase,
        iteration: usize,
        p: &[f64],
        observer: &mut dyn FnMut(&TraceEntry),
    ) -> Result<Iteration, ModelFailure> {
        let (floor, ceiling) = (
            self.opts.normal_weight_floor,
            self.opts.normal_weight_ceiling,
        );
        let weights: Vec<f64> = self
            .groups
            .iter()
            .zip(p)
            .map(|(g, &pg)| g.ap * pg.clamp(floor, ceiling))
            .collect();
        let step = self.model.step(&weights, p, &mut self.v)?;
        let (sigma0, redundancy) =
            self.groups()
                .sigma0(&self.v, p, &self.opts, self.opts.sigma0_weighted, self.free);
        if redundancy <= 0 {
            return Err(ModelFailure {
                kind: Status::NoRedundancy,
                message: format!("redundancy n' - u = {redundancy} is not positive: too few observations keep a weight of at least {}", self.opts.sigma0_min_weight),
            });
        }
        if !sigma0.is_finite() || !step.max_correction.is_finite() {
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
            rejected: Groups::count_below(p, self.opts.sigma0_min_weight),
            max_correction: step.max_correction,
            damped: step.damped,
        };
        observer(&entry);
        self.trace.push(entry);
        let stalled = self.opts.function_tolerance > 0.0
            && step.relative_decrease < self.opts.function_tolerance;
        Ok(if step.max_correction < self.tolerance || stalled {
            Iteration::Converged
        } else {
            Iteration::Continue
        })
    }

    fn least_squares(
        &mut self,
        iterations: usize,
        observer: &mut dyn FnMut(&TraceEntry),
    ) -> Result<bool, ModelFailure> {
        let ones = vec![1.0; self.groups.len()];
        for i in 1..=iterations {
            if let Iteration::Converged = self.iterate(Phase::LeastSquares, i, &ones, observer)? {
                return Ok(true);
            }
        }
        Ok(false)
    }

    fn danish(&mut self, observer: &mut dyn FnMut(&TraceEntry)) -> Result<bool, ModelFailure> {
        self.least_squares(self.opts.ls_iterations, observer)?;
        let drastic = self.opts.drastic();
        let entering = self.sigma0;
        let mut planned = self.opts.drastic_iterations;
        let mut i = 1;
        while i <= planned {
            let r = self.groups().r(&self.v);
            let (_, p) =
                self.groups()
                    .danish_weights(&r, self.sigma0, &drastic, Some(&self.opts.clone()));
            self.iterate(Phase::Drastic, i, &p, observer)?;
            if i == self.opts.drastic_iterations
                && self.sigma0 < (1.0 - self.opts.drastic_extra_decrease) * entering
            {
                planned += 1;
            }
            i += 1;
        }
        let soft = self.opts.soft();
        for i in 1..=self.opts.soft_max_iterations {
            let r = self.groups().r(&self.v);
            let (_, p) = self.groups().danish_weights(&r, self.sigma0, &soft, None);
            if let Iteration::Converged = self.iterate(Phase::Soft, i, &p, observer)? {
                return Ok(true);
            }
        }
        Ok(false)
    }

    fn lp(&mut self, observer: &mut dyn FnMut(&TraceEntry)) -> Result<bool, ModelFailure> {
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

/// Run the schedule of `opts.method` on `model`, calling `observer` after every iteration.
pub fn run_schedule<M: Model>(
    model: &mut M,
    opts: &Options,
    observer: &mut dyn FnMut(&TraceEntry),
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
    };
    let outcome = match opts.method {
        Method::LeastSquares => runner.least_squares(opts.ls_max_iterations, observer),
        Method::Danish => runner.danish(observer),
        Method::Lp => runner.lp(observer),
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
    let failed = !status.ran() || !runner.sigma0.is_finite();
    let (u, p, gross, sigma0, redundancy) = match opts.method {
        // A failed run has no final weights: it flags nothing and reports the state it reached.
        _ if failed => {
            let p = vec![1.0; n];
            let (s, red) = g.sigma0(&runner.v, &p, opts, false, runner.free);
            (vec![f64::NAN; n], p, vec![false; n], s, red)
        }
        Method::LeastSquares => {
            let u: Vec<f64> = runner
                .groups
                .iter()
                .zip(&r)
                .map(|(gi, &rg)| gi.ap.sqrt() * rg / runner.sigma0)
                .collect();
            let p = vec![1.0; n];
            let (s, red) = g.sigma0(&runner.v, &p, opts, true, runner.free);
            (u, p, vec![false; n], s, red)
        }
        Method::Danish => {
            // SPEC.md section 7: final weights from the final residuals with the soft function.
            let (u, p) = g.danish_weights(&r, runner.sigma0, &opts.soft(), None);
            let gross: Vec<bool> = p.iter().map(|&x| x < opts.flag_below).collect();
            let (s, red) = g.sigma0(&runner.v, &p, opts, opts.sigma0_weighted, runner.free);
            (u, p, gross, s, red)
        }
        Method::Lp => {
            // SPEC.md section 8: flags by section 7's rule relative to sigma_ref; sigma0 is the
            // least-squares sigma0 of the groups not flagged.
            let (u, p) = g.danish_weights(&r, sigma_ref, &opts.soft(), None);
            let gross: Vec<bool> = p.iter().map(|&x| x < opts.flag_below).collect();
            let kept: Vec<f64> = gross.iter().map(|&fl| if fl { 0.0 } else { 1.0 }).collect();
            let (s, red) = g.sigma0(&runner.v, &kept, opts, false, runner.free);
            (u, p, gross, s, red)
        }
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
                damped: false,
                relative_decrease: 1.0,
            })
        }
        fn resolved(&self, _p: &[f64]) -> Vec<bool> {
            vec![true]
        }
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
    fn least_squares_flags_nothing_and_danish_finds_the_blunder() {
        let opts = Options {
            method: Method::LeastSquares,
            ..Options::default()
        };
        let mut m = Mean::new(sample());
        let ls = run_schedule(&mut m, &opts, &mut |_| {});
        assert_eq!(ls.status, Status::Converged);
        assert!(ls.gross.iter().all(|g| !g));
        assert!(ls.sigma0 > 3.0, "least squares sigma0 {}", ls.sigma0);

        let mut m = Mean::new(sample());
        let d = run_schedule(&mut m, &Options::default(), &mut |_| {});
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
        let d = run_schedule(&mut m, &Options::default(), &mut |_| {});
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
            offsets: vec![0, 2, 4, 6],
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
        let d = run_schedule(&mut m, &opts, &mut |_| {});
        assert!(d.trace.iter().any(|t| t.phase == Phase::Lp));
        let flagged: Vec<usize> = (0..40).filter(|&i| d.gross[i]).collect();
        assert_eq!(flagged, vec![7]);
    }
}
