//! The generic Gauss-Markov model: unknowns (some held fixed), observation groups of 1-3
//! components, a residual function with its Jacobian. Levelling and distance networks, and the
//! orientations of `crate::orient`, are all this model on the one schedule (docs/architecture.md, seam 1).

mod solver;

use faer::Mat;
use rayon::prelude::*;
use solver::{Normal, Rows};
use std::ops::ControlFlow;

use crate::robust::{
    run_schedule, Adjustment, GroupInfo, GroupKind, LinearSolver, Model, ModelFailure, Options,
    Status, StepReport, TraceEntry,
};

/// Above this many free unknowns the sparse Cholesky solves the normal equations.
pub const DENSE_LIMIT: usize = 1000;

/// Right-hand sides solved together for the statistics.
const BATCH: usize = 64;

/// Residuals v = observed - computed and their Jacobian dv/dx.
pub trait Residuals {
    /// Number of unknowns (free and fixed).
    fn unknowns(&self) -> usize;
    /// Number of scalar residual components.
    fn components(&self) -> usize;
    /// Residuals at `x` into `v`; with `jacobian`, also push (row, unknown, dv/dx) triplets
    /// (repeated entries add up).
    fn evaluate(
        &self,
        x: &[f64],
        v: &mut [f64],
        jacobian: Option<&mut Vec<(usize, usize, f64)>>,
    ) -> Result<(), String>;
    /// The factor that turns a correction of `unknown` into a length for the convergence test
    /// (1 for lengths; a distance for angles).
    fn correction_scale(&self, unknown: usize) -> f64 {
        let _ = unknown;
        1.0
    }
}

/// The linear case: v = l - A x, with A as triplets (row, column, value).
#[derive(Debug, Clone)]
pub struct LinearResiduals {
    /// Number of unknowns.
    pub unknowns: usize,
    /// The design matrix A as (row, column, value); repeated entries add up.
    pub design: Vec<(usize, usize, f64)>,
    /// The observed values l.
    pub observed: Vec<f64>,
}

impl Residuals for LinearResiduals {
    fn unknowns(&self) -> usize {
        self.unknowns
    }
    fn components(&self) -> usize {
        self.observed.len()
    }
    fn evaluate(
        &self,
        x: &[f64],
        v: &mut [f64],
        jacobian: Option<&mut Vec<(usize, usize, f64)>>,
    ) -> Result<(), String> {
        v.copy_from_slice(&self.observed);
        for &(r, c, a) in &self.design {
            v[r] -= a * x[c];
        }
        if let Some(j) = jacobian {
            j.extend(self.design.iter().map(|&(r, c, a)| (r, c, -a)));
        }
        Ok(())
    }
}

/// Why a network cannot be set up.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NetworkError {
    /// Shapes, indices or sigmas that do not fit together.
    #[error("invalid network: {0}")]
    Invalid(String),
    /// The residual function failed at the approximate values.
    #[error("the residual function failed: {0}")]
    Evaluation(String),
}

/// One observation group of a network.
#[derive(Debug, Clone, PartialEq)]
pub struct NetworkGroup {
    /// Kind (`GroupKind::Other` for networks).
    pub kind: GroupKind,
    /// Number of components (1 to 3).
    pub components: usize,
    /// A priori sigma of one component.
    pub sigma: f64,
    /// A label for reports (an identifier, such as "A-B").
    pub label: String,
}

/// A Gauss-Markov model on the schedule.
pub struct NetworkModel<R: Residuals> {
    residuals: R,
    x: Vec<f64>,
    names: Vec<String>,
    free: Vec<usize>,
    free_index: Vec<Option<usize>>,
    groups: Vec<GroupInfo>,
    row_group: Vec<usize>,
    sigma_ref: f64,
    length_scale: f64,
    sparse: bool,
    max_retries: usize,
}

fn failure(kind: Status, message: impl Into<String>) -> ModelFailure {
    ModelFailure {
        kind,
        message: message.into(),
    }
}

impl<R: Residuals> NetworkModel<R> {
    /// A model with approximate values `x0`, `fixed` flags, unknown `names`, observation
    /// `groups` (their components in residual order) and the a priori sigma of unit weight
    /// (`None`: the smallest group sigma).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        residuals: R,
        x0: Vec<f64>,
        fixed: &[bool],
        names: Vec<String>,
        groups: &[NetworkGroup],
        sigma_ref: Option<f64>,
        length_scale: f64,
        options: &Options,
    ) -> Result<Self, NetworkError> {
        let u = residuals.unknowns();
        let bad = |m: String| Err(NetworkError::Invalid(m));
        if x0.len() != u || fixed.len() != u || names.len() != u {
            return bad(format!(
                "{u} unknowns, but {} approximate values, {} fixed flags and {} names",
                x0.len(),
                fixed.len(),
                names.len()
            ));
        }
        if let Some(i) = x0.iter().position(|v| !v.is_finite()) {
            return bad(format!(
                "the approximate value of '{}' is not finite",
                names[i]
            ));
        }
        let mut row_group = Vec::new();
        for (g, grp) in groups.iter().enumerate() {
            if !(1..=3).contains(&grp.components) {
                return bad(format!(
                    "group {g} ('{}') has {} components (1 to 3 allowed)",
                    grp.label, grp.components
                ));
            }
            if !(grp.sigma > 0.0) || !grp.sigma.is_finite() {
                return bad(format!(
                    "group {g} ('{}'): the sigma must be positive, got {}",
                    grp.label, grp.sigma
                ));
            }
            row_group.extend(std::iter::repeat_n(g, grp.components));
        }
        if row_group.len() != residuals.components() {
            return bad(format!(
                "the groups have {} components, the observations {}",
                row_group.len(),
                residuals.components()
            ));
        }
        let sigma_ref = match sigma_ref {
            Some(s) if s > 0.0 && s.is_finite() => s,
            Some(s) => return bad(format!("sigma_ref must be positive, got {s}")),
            None => groups.iter().map(|g| g.sigma).fold(f64::INFINITY, f64::min),
        };
        if !sigma_ref.is_finite() {
            return bad("there are no observation groups".into());
        }
        let infos = groups
            .iter()
            .map(|g| GroupInfo {
                kind: g.kind,
                components: g.components,
                ap: (sigma_ref / g.sigma).powi(2),
                rays: 0,
            })
            .collect();
        let mut free = Vec::new();
        let mut free_index = vec![None; u];
        for (i, &f) in fixed.iter().enumerate() {
            if !f {
                free_index[i] = Some(free.len());
                free.push(i);
            }
        }
        let sparse = match options.linear_solver {
            LinearSolver::Dense => false,
            LinearSolver::Sparse | LinearSolver::Iterative => true,
            LinearSolver::Auto => free.len() > DENSE_LIMIT,
        };
        let model = NetworkModel {
            residuals,
            x: x0,
            names,
            free,
            free_index,
            groups: infos,
            row_group,
            sigma_ref,
            length_scale: if length_scale > 0.0 {
                length_scale
            } else {
                1.0
            },
            sparse,
            max_retries: options.max_damping_retries,
        };
        let mut v = vec![0.0; model.row_group.len()];
        let mut jac = Vec::new();
        model
            .residuals
            .evaluate(&model.x, &mut v, Some(&mut jac))
            .map_err(NetworkError::Evaluation)?;
        for &(r, c, _) in &jac {
            if r >= v.len() || c >= u {
                return bad(format!(
                    "Jacobian entry ({r}, {c}) is outside {} rows and {u} unknowns",
                    v.len()
                ));
            }
        }
        Ok(model)
    }

    /// The unknowns at the current estimate (fixed ones unchanged).
    pub fn x(&self) -> &[f64] {
        &self.x
    }

    /// The names of the unknowns.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// The residual function.
    pub fn residual_function(&self) -> &R {
        &self.residuals
    }

    /// Whether the sparse Cholesky is used.
    pub fn is_sparse(&self) -> bool {
        self.sparse
    }

    fn rows(&self, weights: &[f64]) -> Result<(Vec<f64>, Rows), ModelFailure> {
        let n = self.row_group.len();
        let mut v = vec![0.0; n];
        let mut jac = Vec::new();
        self.residuals
            .evaluate(&self.x, &mut v, Some(&mut jac))
            .map_err(|e| {
                failure(
                    Status::Diverged,
                    format!("the residual function failed: {e}"),
                )
            })?;
        if let Some(&(r, c, _)) = jac.iter().find(|e| e.0 >= n || e.1 >= self.x.len()) {
            return Err(failure(
                Status::Diverged,
                format!(
                    "Jacobian entry ({r}, {c}) is outside {n} rows and {} unknowns",
                    self.x.len()
                ),
            ));
        }
        let mut entries: Vec<(usize, usize, f64)> = jac
            .into_iter()
            .filter_map(|(r, c, a)| {
                let fc = self.free_index[c]?;
                (a != 0.0).then_some((r, fc, a))
            })
            .collect();
        entries.sort_unstable_by_key(|&(r, c, _)| (r, c));
        let mut ptr = vec![0usize; n + 1];
        let mut merged: Vec<(usize, f64)> = Vec::with_capacity(entries.len());
        let mut last: Option<(usize, usize)> = None;
        for (r, c, a) in entries {
            if last == Some((r, c)) {
                if let Some(e) = merged.last_mut() {
                    e.1 += a;
                }
                continue;
            }
            last = Some((r, c));
            merged.push((c, a));
            ptr[r + 1] = merged.len();
        }
        for r in 0..n {
            ptr[r + 1] = ptr[r + 1].max(ptr[r]);
        }
        if merged.iter().any(|e| !e.1.is_finite()) || v.iter().any(|x| !x.is_finite()) {
            return Err(failure(
                Status::Diverged,
                "the residuals or the Jacobian are not finite",
            ));
        }
        let weight = self.row_group.iter().map(|&g| weights[g]).collect();
        Ok((
            v,
            Rows {
                ptr,
                entries: merged,
                weight,
            },
        ))
    }

    fn describe(&self, free: &[usize]) -> String {
        let mut names: Vec<&str> = free
            .iter()
            .take(8)
            .map(|&k| self.names[self.free[k]].as_str())
            .collect();
        if free.len() > 8 {
            names.push("...");
        }
        names.join(", ")
    }

    /// Factor the normal equations of `rows`, refusing a singular system with a message that
    /// names what is undetermined.
    fn normal(&self, rows: &Rows) -> Result<(Normal, solver::Factor), ModelFailure> {
        let n = self.free.len();
        let normal = Normal::assemble(rows, n).map_err(|k| {
            failure(
                Status::Singular,
                format!(
                    "the normal equations are singular: unknown '{}' appears in no observation \
                     (hold it fixed or observe it)",
                    self.names[self.free[k]]
                ),
            )
        })?;
        let singular = |z: &[f64]| {
            let big = z.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let involved: Vec<usize> = (0..n).filter(|&k| z[k].abs() > 0.1 * big).collect();
            failure(
                Status::Singular,
                format!(
                    "the normal equations are singular (a datum defect or too few observations): \
                     the observations do not determine a combination of {} \
                     (hold one of them fixed or add observations)",
                    self.describe(&involved)
                ),
            )
        };
        match normal.factor(0.0, self.sparse) {
            Ok(f) => {
                let (lambda, z) = normal.smallest_eigen(&f);
                if lambda < 1e-11 {
                    return Err(singular(&z));
                }
                Ok((normal, f))
            }
            Err(index) => match normal.factor(1e-10, self.sparse) {
                Ok(f) => Err(singular(&normal.smallest_eigen(&f).1)),
                Err(_) => Err(failure(
                    Status::Singular,
                    format!(
                        "the normal equations are singular{}",
                        index
                            .map(|k| format!(" at unknown '{}'", self.names[self.free[k]]))
                            .unwrap_or_default()
                    ),
                )),
            },
        }
    }

    fn weighted_ss(&self, weights: &[f64], v: &[f64]) -> f64 {
        v.iter()
            .zip(&self.row_group)
            .map(|(x, &g)| weights[g] * x * x)
            .sum()
    }

    /// Cofactor matrix Q_xx = (J^T W J)^-1 of the free unknowns (row-major, free order) with the
    /// normal-equation weights `weights` per group.
    pub fn cofactor(&self, weights: &[f64]) -> Result<Vec<f64>, ModelFailure> {
        let (_, rows) = self.rows(weights)?;
        let (normal, f) = self.normal(&rows)?;
        let n = self.free.len();
        let mut q = vec![0.0; n * n];
        for j in 0..n {
            let mut e = vec![0.0; n];
            e[j] = 1.0;
            f.solve(&mut e);
            for i in 0..n {
                q[i * n + j] = normal.scale[i] * e[i] * normal.scale[j];
            }
        }
        Ok(q)
    }

    /// Standard deviations sigma0 * sqrt(Q_xx,ii) of every unknown (0 for fixed ones).
    pub fn standard_deviations(
        &self,
        weights: &[f64],
        sigma0: f64,
    ) -> Result<Vec<f64>, ModelFailure> {
        let (_, rows) = self.rows(weights)?;
        let (normal, f) = self.normal(&rows)?;
        let mut sd = vec![0.0; self.x.len()];
        let n = self.free.len();
        let starts: Vec<usize> = (0..n).step_by(BATCH).collect();
        let diagonal: Vec<Vec<f64>> = starts
            .par_iter()
            .map(|&start| {
                let width = BATCH.min(n - start);
                let mut e = Mat::<f64>::zeros(n, width);
                for c in 0..width {
                    e[(start + c, c)] = 1.0;
                }
                f.solve_columns(&mut e);
                (0..width).map(|c| e[(start + c, c)]).collect()
            })
            .collect();
        for (k, q) in diagonal.into_iter().flatten().enumerate() {
            sd[self.free[k]] = sigma0 * normal.scale[k] * q.max(0.0).sqrt();
        }
        Ok(sd)
    }

    /// The redundancy numbers of every component (diagonal of Q_vv P).
    fn component_redundancy(&self, weights: &[f64]) -> Result<Vec<f64>, ModelFailure> {
        let (_, rows) = self.rows(weights)?;
        let (normal, f) = self.normal(&rows)?;
        let n = self.free.len();
        let m = rows.weight.len();
        let starts: Vec<usize> = (0..m).step_by(BATCH).collect();
        let out: Vec<Vec<f64>> = starts
            .par_iter()
            .map(|&start| {
                let width = BATCH.min(m - start);
                let mut z = Mat::<f64>::zeros(n, width);
                for c in 0..width {
                    for &(k, a) in rows.row(start + c) {
                        z[(k, c)] = a * normal.scale[k];
                    }
                }
                f.solve_columns(&mut z);
                (0..width)
                    .map(|c| {
                        let i = start + c;
                        let h: f64 = rows
                            .row(i)
                            .iter()
                            .map(|&(k, a)| a * normal.scale[k] * z[(k, c)])
                            .sum();
                        1.0 - rows.weight[i] * h
                    })
                    .collect()
            })
            .collect();
        let out: Vec<f64> = out.into_iter().flatten().collect();
        Ok(out)
    }
}

impl<R: Residuals> Model for NetworkModel<R> {
    fn groups(&self) -> &[GroupInfo] {
        &self.groups
    }
    fn sigma_ref(&self) -> f64 {
        self.sigma_ref
    }
    fn free_unknowns(&self) -> usize {
        self.free.len()
    }
    fn length_scale(&self) -> f64 {
        self.length_scale
    }
    fn residuals(&self, out: &mut [f64]) {
        if self.residuals.evaluate(&self.x, out, None).is_err() {
            out.iter_mut().for_each(|v| *v = f64::NAN);
        }
    }

    fn step(
        &mut self,
        weights: &[f64],
        _p: &[f64],
        residuals: &mut [f64],
    ) -> Result<StepReport, ModelFailure> {
        let (v, rows) = self.rows(weights)?;
        let before = self.weighted_ss(weights, &v);
        let (normal, gn) = self.normal(&rows)?;
        let n = self.free.len();
        // Scaled right-hand side: S J^T W (-v).
        let mut rhs = vec![0.0; n];
        for i in 0..rows.weight.len() {
            for &(c, a) in rows.row(i) {
                rhs[c] -= rows.weight[i] * a * v[i];
            }
        }
        for (r, s) in rhs.iter_mut().zip(&normal.scale) {
            *r *= s;
        }
        let mut trial = vec![0.0; v.len()];
        let mut lambda = 0.0;
        for attempt in 0..=self.max_retries {
            let mut dx = rhs.clone();
            if attempt == 0 {
                gn.solve(&mut dx);
            } else {
                match normal.factor(lambda, self.sparse) {
                    Ok(f) => f.solve(&mut dx),
                    Err(_) => {
                        lambda *= 10.0;
                        continue;
                    }
                }
            }
            let mut x = self.x.clone();
            let mut max_correction = 0.0f64;
            for (k, &i) in self.free.iter().enumerate() {
                let d = dx[k] * normal.scale[k];
                x[i] += d;
                max_correction = max_correction.max(d.abs() * self.residuals.correction_scale(i));
            }
            let ok = self.residuals.evaluate(&x, &mut trial, None).is_ok();
            let after = self.weighted_ss(weights, &trial);
            if ok && after.is_finite() && after <= before * (1.0 + 1e-10) + f64::MIN_POSITIVE {
                self.x = x;
                residuals.copy_from_slice(&trial);
                return Ok(StepReport {
                    max_correction,
                    max_image_correction: 0.0,
                    damped: attempt > 0,
                    relative_decrease: if before > 0.0 {
                        (before - after) / before
                    } else {
                        0.0
                    },
                });
            }
            lambda = if lambda == 0.0 { 1e-4 } else { lambda * 10.0 };
        }
        Err(failure(
            Status::Diverged,
            format!(
                "no step reduced the weighted sum of squares ({before:.6e}), even with damping"
            ),
        ))
    }

    fn resolved(&self, _p: &[f64]) -> Vec<bool> {
        vec![true; self.free.len()]
    }

    fn redundancy_per_component(&mut self, weights: &[f64]) -> Option<Vec<f64>> {
        self.component_redundancy(weights).ok()
    }

    fn redundancy_numbers(&mut self, weights: &[f64]) -> Option<Vec<f64>> {
        let comps = self.component_redundancy(weights).ok()?;
        let mut out = vec![0.0; self.groups.len()];
        for (c, &g) in comps.iter().zip(&self.row_group) {
            out[g] += c;
        }
        Some(out)
    }
}

/// The outcome of a network adjustment.
#[derive(Debug, Clone)]
pub struct NetworkOutcome {
    /// Status, trace, residuals, weights and gross errors.
    pub adjustment: Adjustment,
    /// Names of the unknowns.
    pub names: Vec<String>,
    /// The adjusted unknowns.
    pub x: Vec<f64>,
    /// Which unknowns were held fixed.
    pub fixed: Vec<bool>,
    /// Standard deviations of the unknowns (0 for fixed; NaN when not computed).
    pub sd_x: Vec<f64>,
    /// Redundancy numbers per group with the final weights (NaN when not computed).
    pub redundancy_numbers: Vec<f64>,
    /// Group labels.
    pub labels: Vec<String>,
    /// Group kinds.
    pub kinds: Vec<GroupKind>,
    /// The a priori sigma of unit weight.
    pub sigma_ref: f64,
    /// Whether the sparse Cholesky solved the normal equations.
    pub sparse: bool,
    /// The options of the run.
    pub options: Options,
}

/// Run the schedule on a network model and collect its statistics with the final weights.
pub fn adjust_model<R: Residuals>(
    mut model: NetworkModel<R>,
    groups: &[NetworkGroup],
    fixed: &[bool],
    options: &Options,
    observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
) -> NetworkOutcome {
    let adjustment = run_schedule(&mut model, options, observer);
    let n = adjustment.p.len();
    let (mut sd_x, mut red) = (vec![f64::NAN; model.x.len()], vec![f64::NAN; n]);
    if adjustment.status.ran() {
        let (floor, ceiling) = (options.normal_weight_floor, options.normal_weight_ceiling);
        let weights: Vec<f64> = model
            .groups
            .iter()
            .zip(&adjustment.p)
            .map(|(g, &p)| g.ap * p.clamp(floor, ceiling))
            .collect();
        if let Ok(sd) = model.standard_deviations(&weights, adjustment.sigma0) {
            sd_x = sd;
        }
        if let Some(r) = model.redundancy_numbers(&weights) {
            red = r;
        }
    }
    NetworkOutcome {
        names: model.names.clone(),
        x: model.x.clone(),
        fixed: fixed.to_vec(),
        sd_x,
        redundancy_numbers: red,
        labels: groups.iter().map(|g| g.label.clone()).collect(),
        kinds: groups.iter().map(|g| g.kind).collect(),
        sigma_ref: model.sigma_ref,
        sparse: model.sparse,
        options: options.clone(),
        adjustment,
    }
}

/// Adjust a network: a residual function, approximate values, fixed flags, names and groups.
#[allow(clippy::too_many_arguments)]
pub fn adjust_network<R: Residuals>(
    residuals: R,
    x0: Vec<f64>,
    fixed: &[bool],
    names: Vec<String>,
    groups: &[NetworkGroup],
    sigma_ref: Option<f64>,
    length_scale: f64,
    options: &Options,
    observer: &mut dyn FnMut(&TraceEntry) -> ControlFlow<()>,
) -> Result<NetworkOutcome, NetworkError> {
    options.validate().map_err(NetworkError::Invalid)?;
    let model = NetworkModel::new(
        residuals,
        x0,
        fixed,
        names,
        groups,
        sigma_ref,
        length_scale,
        options,
    )?;
    Ok(adjust_model(model, groups, fixed, options, observer))
}

#[cfg(test)]
mod tests;
