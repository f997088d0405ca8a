//! Inexact steps for the reweighting phases (docs/method.md, "Inexact reweighting steps").
//!
//! The weights of a reweighting step are one iteration old and change again after it, so its
//! linear system need not be solved exactly: the reduced system of this linearisation and
//! these weights is solved by conjugate gradients with implicit products (S is never formed)
//! to a relative residual `step_tolerance`, preconditioned by the factorisation of the last
//! reduced system that was formed. The gradient is exact, so a converged estimate is the exact
//! solution for its weights; the points are back-substituted exactly.
//!
//! Passes over the observations bound the cost: one for the right-hand side, one per
//! iteration; the points' corrections are summed along the iterations from what each product
//! computes anyway, so the back-substitution needs no pass of its own.

use rayon::prelude::*;

use super::super::small::times3;
use super::{Eval, LinearStep, Projector, SchurModel, SharedRows, SolverKind};
use crate::robust::ModelFailure;
use std::time::Instant;

/// Conjugate-gradient iterations after which an inexact step is given up and the reduced
/// system formed and factorised (which also renews the preconditioner). On the BAL problems
/// one iteration costs a twentieth to a tenth of a formed system, and 2 to 7 are needed.
pub const INEXACT_MAX_CG: usize = 8;

/// The cost of forming, factorising and solving the reduced system beyond an inexact step's
/// first pass, in conjugate-gradient iterations: the multiply-adds of the slots' W and Y
/// (15 B each), of the blocks' Y W^T (3 B^2 per slot pair) and of a dense factorisation
/// ((n B)^3 / 6), against a product's 4 B + 12 per slot, which take [`PRODUCT_SLOWNESS`] times
/// as long each. A sparse factorisation's cost is not known before it is done (its fill), and
/// on large blocks it is most of a formed step: infinite, so that the rule never renews it (on
/// the simulated 1,000- and 5,000-image aerial blocks, counting it as nothing made the Danish
/// schedule 12-18 % slower).
pub(super) fn form_cost(
    b: usize,
    slots: usize,
    pairs: usize,
    n_free: usize,
    kind: &SolverKind,
) -> f64 {
    let factor = match kind {
        SolverKind::Dense => ((n_free * b) as f64).powi(3) / 6.0,
        _ => return f64::INFINITY,
    };
    let form = (15 * b * slots + 3 * b * b * pairs) as f64 + factor;
    form / (PRODUCT_SLOWNESS * ((4 * b + 12) * slots.max(1)) as f64)
}

/// A product's multiply-adds stream the Jacobians from memory, those of a formed system work on
/// blocks in cache: timed on the three BAL problems (1 and 2 threads), a formed system beyond
/// the first pass cost 10.8 to 25 products, 1.56 to 1.59 times fewer than the count of
/// multiply-adds says.
const PRODUCT_SLOWNESS: f64 = 1.5;

/// When a reweighting step is formed instead of solved inexactly, which renews the
/// preconditioner. A step's conjugate-gradient iterations beyond those of a fresh
/// preconditioner are what the kept one's staleness costs; the next step is formed when that
/// cost, were it paid by every step the schedule may still take, would reach the cost of
/// forming. The least-squares factorisation carries the gross errors at full weight, so the
/// iterations a fresh one needs are taken as one until a reweighting step has been formed and
/// the step after it counted. Counted in iterations, not seconds, so that the path does not
/// depend on the machine.
#[derive(Debug, Clone)]
pub(super) struct Renewal {
    /// Forming, in conjugate-gradient iterations ([`form_cost`]).
    form_cost: f64,
    /// The most reweighting steps left, the next one included (set by the schedule).
    pub remaining: usize,
    /// Iterations of the last inexact step since the last formed one.
    last: Option<usize>,
    /// Iterations a fresh preconditioner needs.
    fresh: usize,
    /// Whether the next inexact step is the first after a formed reweighting step.
    counting_fresh: bool,
}

impl Renewal {
    pub fn new(form_cost: f64) -> Self {
        Renewal {
            form_cost,
            remaining: 0,
            last: None,
            fresh: 1,
            counting_fresh: false,
        }
    }

    /// Whether the next step should be formed.
    pub fn due(&self) -> bool {
        self.last.is_some_and(|k| {
            (k.saturating_sub(self.fresh) * self.remaining) as f64 >= self.form_cost
        })
    }

    /// A step was formed; `reweighting`: in a reweighting phase (least squares: weights one).
    pub fn formed(&mut self, reweighting: bool) {
        self.last = None;
        self.counting_fresh = reweighting;
        if !reweighting {
            self.fresh = 1;
        }
    }

    /// An inexact step reached its tolerance in `iterations`.
    pub fn solved(&mut self, iterations: usize) {
        if self.counting_fresh {
            self.fresh = iterations.max(1);
            self.counting_fresh = false;
        }
        self.last = Some(iterations);
    }
}

/// Points per chunk of the sums over points: fixed by the problem alone (at most 64 chunks),
/// so that the sums, added in chunk order, do not depend on the threads.
fn chunk_size(n_points: usize) -> usize {
    n_points.div_ceil(64).max(512)
}

/// The blocks of `parts` added in order.
fn add_in_order<const B: usize>(parts: &[Vec<[f64; B]>], len: usize) -> Vec<[f64; B]> {
    let mut total = vec![[0.0; B]; len];
    for part in parts {
        for (t, p) in total.iter_mut().zip(part) {
            for a in 0..B {
                t[a] += p[a];
            }
        }
    }
    total
}

/// What the first pass leaves for the conjugate gradients. Per-point arrays are in slot order
/// (`point_order`), in chunks of [`chunk_size`].
struct InexactStart<const B: usize> {
    slot_weight: Vec<f64>,
    /// V^-1 (damped), b_p, V^-1 b_p and the undamped diagonal of V of each point.
    vinv: Vec<[f64; 9]>,
    bpt: Vec<[f64; 3]>,
    zb: Vec<[f64; 3]>,
    vdiag: Vec<[f64; 3]>,
    /// Per reduced unknown (the images' parameters, then the shared ones): the reduced
    /// right-hand side, the diagonal of U or Hgg (undamped, centres and priors included) and
    /// the weight of an observed centre or of a prior.
    rhs: Vec<f64>,
    diag_u: Vec<f64>,
    extra_weight: Vec<f64>,
    /// Reduced unknowns held fixed (rows of the identity).
    held: Vec<usize>,
}

/// Jc x for one slot.
#[inline(always)]
fn jc_times<const B: usize>(e: &Eval<B>, x: &[f64; B]) -> [f64; 2] {
    let (mut a, mut b) = (0.0, 0.0);
    for k in 0..B {
        a += e.jc[0][k] * x[k];
        b += e.jc[1][k] * x[k];
    }
    [a, b]
}

/// Jp z for one slot.
#[inline(always)]
fn jp_times<const B: usize>(e: &Eval<B>, z: &[f64; 3]) -> [f64; 2] {
    std::array::from_fn(|r| e.jp[r][0] * z[0] + e.jp[r][1] * z[1] + e.jp[r][2] * z[2])
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

impl<const B: usize, P: Projector<B>> SchurModel<B, P> {
    /// The first pass of an inexact step, over the Jacobians `evals`: each point's block and
    /// the reduced right-hand side. Fails on a singular point.
    fn inexact_start(
        &self,
        evals: &[Eval<B>],
        shared: &SharedRows,
        weights: &[f64],
        v: &[f64],
        lambda: f64,
    ) -> Result<InexactStart<B>, ModelFailure> {
        let n_free = self.solver.pattern().n;
        let n = n_free * B;
        let k_all = self.n_shared;
        let n_points = self.problem.points.len();
        let size = chunk_size(n_points);
        let slot_weight: Vec<f64> = self
            .slot_obs
            .par_iter()
            .map(|&k| weights[k as usize])
            .collect();
        let mut vinv = vec![[0.0; 9]; n_points];
        let mut bpt = vec![[0.0; 3]; n_points];
        let mut zb = vec![[0.0; 3]; n_points];
        let mut vdiag = vec![[0.0; 3]; n_points];
        let slot_free = &self.slot_free;
        // Per chunk: [rhs | diag] of n_free blocks each, from the image observations, and
        // [rhs | diag] of the shared parameters.
        type Part<const B: usize> = (Vec<[f64; B]>, Vec<f64>);
        let parts: Vec<Result<Part<B>, usize>> = self
            .point_order
            .par_chunks(size)
            .zip(vinv.par_chunks_mut(size))
            .zip(bpt.par_chunks_mut(size))
            .zip(zb.par_chunks_mut(size))
            .zip(vdiag.par_chunks_mut(size))
            .map(|((((order, vinv), bpt), zb), vdiag)| {
                let mut out = vec![[0.0; B]; 2 * n_free];
                let mut out_g = vec![0.0; 2 * k_all];
                let (r, d) = out.split_at_mut(n_free);
                let (rg, dg) = out_g.split_at_mut(k_all);
                for (q, &i) in order.iter().enumerate() {
                    let i = i as usize;
                    let (vi, bp, diag) = self.point_block(i, evals, weights, v, lambda).ok_or(i)?;
                    let z = times3(&vi, &bp);
                    (vinv[q], bpt[q], zb[q], vdiag[q]) = (vi, bp, z, diag);
                    let (s0, s1) = self.point_slots[i];
                    let slots = evals[s0..s1]
                        .iter()
                        .zip(&slot_free[s0..s1])
                        .zip(&slot_weight[s0..s1]);
                    for (s, ((e, &f), &w)) in (s0..).zip(slots) {
                        let jpz = jp_times(e, &z);
                        let t = [e.v[0] - jpz[0], e.v[1] - jpz[1]];
                        // A fixed image's u32::MAX is past the end.
                        if let (Some(r), Some(d)) = (r.get_mut(f as usize), d.get_mut(f as usize)) {
                            for a in 0..B {
                                let (j0, j1) = (e.jc[0][a], e.jc[1][a]);
                                r[a] += w * (j0 * t[0] + j1 * t[1]);
                                d[a] += w * (j0 * j0 + j1 * j1);
                            }
                        }
                        // Without shared parameters `shared` is empty.
                        if let Some(sh) = shared.get(s) {
                            for a in 0..sh.count {
                                let (j0, j1) = (sh.d[0][a], sh.d[1][a]);
                                rg[sh.start + a] += w * (j0 * t[0] + j1 * t[1]);
                                dg[sh.start + a] += w * (j0 * j0 + j1 * j1);
                            }
                        }
                    }
                }
                Ok((out, out_g))
            })
            .collect();
        let parts = parts
            .into_iter()
            .collect::<Result<Vec<_>, usize>>()
            .map_err(|i| self.singular_point(i))?;
        let (blocks, shared_parts): (Vec<_>, Vec<_>) = parts.into_iter().unzip();
        let total = add_in_order(&blocks, 2 * n_free);
        let mut total_g = vec![0.0; 2 * k_all];
        for g in &shared_parts {
            for (t, x) in total_g.iter_mut().zip(g) {
                *t += x;
            }
        }
        // Unknowns: the n reduced image parameters, then the k_all shared ones.
        let (rhs_c, diag_c) = total.split_at(n_free);
        let (rhs_g, diag_g) = total_g.split_at(k_all);
        let mut rhs: Vec<f64> = rhs_c.iter().flatten().chain(rhs_g).copied().collect();
        let mut diag_u: Vec<f64> = diag_c.iter().flatten().chain(diag_g).copied().collect();
        // Observed centres (weight on the first three parameters of their image) and priors of
        // shared parameters: kept apart from the diagonal for the product.
        let mut extra_weight = vec![0.0; n + k_all];
        for (k, c) in self.problem.centres.iter().enumerate() {
            let Some(f) = self.free[c.image as usize] else {
                continue;
            };
            let w = weights[self.centre_group(k)];
            for a in 0..3 {
                let (at, va) = (f as usize * B + a, v[self.centre_offset + 3 * k + a]);
                rhs[at] += w * va;
                extra_weight[at] += w;
            }
        }
        for (k, prior) in self.problem.shared_priors.iter().enumerate() {
            let g = self.prior_group(k);
            let w = weights[g];
            rhs[n + prior.index] += w * v[self.offset_of(g)];
            extra_weight[n + prior.index] += w;
        }
        let held: Vec<usize> = self
            .held
            .iter()
            .enumerate()
            .flat_map(|(f, h)| (0..B).filter(|&r| h[r]).map(move |r| f * B + r))
            .collect();
        for &at in &held {
            rhs[at] = 0.0;
        }
        for (d, w) in diag_u.iter_mut().zip(&extra_weight) {
            *d += w;
        }
        Ok(InexactStart {
            slot_weight,
            vinv,
            bpt,
            zb,
            vdiag,
            rhs,
            diag_u,
            extra_weight,
            held,
        })
    }

    /// The inexact step, or `None` when conjugate gradients did not reach the tolerance within
    /// `inexact_max_cg` ([`INEXACT_MAX_CG`]) iterations, or the system is not positive
    /// definite at this damping, or no formed system is kept to precondition it: the caller
    /// then forms the reduced system. Shared parameters (`shared`, empty without them) are
    /// unknowns of the conjugate gradients after the images' reduced ones.
    pub(super) fn inexact_corrections(
        &mut self,
        evals: &[Eval<B>],
        shared: &SharedRows,
        weights: &[f64],
        v: &[f64],
        lambda: f64,
    ) -> Result<Option<LinearStep<B>>, ModelFailure> {
        let t0 = Instant::now();
        let k_all = self.n_shared;
        if !self.solver.has_kept() || (k_all > 0 && self.border_solution.is_none()) {
            return Ok(None);
        }
        let start = self.inexact_start(evals, shared, weights, v, lambda)?;
        let n_free = self.solver.pattern().n;
        let n = n_free * B;
        let n_all = n + k_all;
        let n_points = self.problem.points.len();
        let size = chunk_size(n_points);
        let InexactStart {
            slot_weight,
            vinv,
            bpt,
            zb,
            vdiag,
            rhs,
            diag_u,
            extra_weight,
            held,
        } = start;
        let slot_free = &self.slot_free;
        // The diagonal of the product: damping, the centres and the priors.
        let diagonal: Vec<f64> = (0..n_all)
            .map(|k| lambda * diag_u[k] + extra_weight[k])
            .collect();
        // y = S x for the reduced system (held parameters: rows of the identity), point by
        // point: W^T x, V^-1, then W back, in one pass over the slots. Each point's V^-1 W^T x
        // goes to `zx`, for the back-substitution.
        let product = |x: &[f64], y: &mut [f64], zx: &mut [[f64; 3]]| {
            let mut xb: Vec<[f64; B]> = x[..n]
                .chunks_exact(B)
                .map(|c| std::array::from_fn(|a| c[a]))
                .collect();
            for &at in &held {
                xb[at / B][at % B] = 0.0;
            }
            let xg = &x[n..];
            let parts: Vec<(Vec<[f64; B]>, Vec<f64>)> = self
                .point_order
                .par_chunks(size)
                .zip(vinv.par_chunks(size))
                .zip(zx.par_chunks_mut(size))
                .map(|((order, vinv), zx)| {
                    let mut out = vec![[0.0; B]; n_free];
                    let mut out_g = vec![0.0; k_all];
                    let mut jx = Vec::new();
                    for ((&i, vinv), zx) in order.iter().zip(vinv).zip(zx.iter_mut()) {
                        let (s0, s1) = self.point_slots[i as usize];
                        // The point's slots as slices: no bounds checks in the loops below. A fixed
                        // image's u32::MAX is past the end of `xb` and `out`; without shared
                        // parameters `shared` is empty.
                        let (evals, free, slot_weight) =
                            (&evals[s0..s1], &slot_free[s0..s1], &slot_weight[s0..s1]);
                        jx.clear();
                        let mut u = [0.0; 3];
                        for (s, ((e, &f), &w)) in
                            (s0..).zip(evals.iter().zip(free).zip(slot_weight))
                        {
                            let mut t = match xb.get(f as usize) {
                                Some(xf) => jc_times(e, xf),
                                None => [0.0; 2],
                            };
                            if let Some(sh) = shared.get(s) {
                                for a in 0..sh.count {
                                    let g = xg[sh.start + a];
                                    t[0] += sh.d[0][a] * g;
                                    t[1] += sh.d[1][a] * g;
                                }
                            }
                            for (c, uc) in u.iter_mut().enumerate() {
                                *uc += w * (e.jp[0][c] * t[0] + e.jp[1][c] * t[1]);
                            }
                            jx.push(t);
                        }
                        let z = times3(vinv, &u);
                        *zx = z;
                        let slots = evals.iter().zip(free).zip(slot_weight).zip(&jx);
                        for (s, (((e, &f), &w), t)) in (s0..).zip(slots) {
                            let jz = jp_times(e, &z);
                            let d = [w * (t[0] - jz[0]), w * (t[1] - jz[1])];
                            if let Some(o) = out.get_mut(f as usize) {
                                for a in 0..B {
                                    o[a] += e.jc[0][a] * d[0] + e.jc[1][a] * d[1];
                                }
                            }
                            if let Some(sh) = shared.get(s) {
                                for a in 0..sh.count {
                                    out_g[sh.start + a] += sh.d[0][a] * d[0] + sh.d[1][a] * d[1];
                                }
                            }
                        }
                    }
                    (out, out_g)
                })
                .collect();
            let (blocks, shared_parts): (Vec<_>, Vec<_>) = parts.into_iter().unzip();
            let sum = add_in_order(&blocks, n_free);
            for (k, yk) in y[..n].iter_mut().enumerate() {
                *yk = sum[k / B][k % B] + diagonal[k] * xb[k / B][k % B];
            }
            for (a, yg) in y[n..].iter_mut().enumerate() {
                *yg = shared_parts.iter().map(|g| g[a]).sum::<f64>() + diagonal[n + a] * xg[a];
            }
            for &at in &held {
                y[at] = x[at];
            }
        };
        // The preconditioner: the inverse of the last formed reduced system, with a border
        // [S C; C^T G] by blocks from the kept factorisation of S, Z = S^-1 C and
        // M^-1 = (G - C^T Z)^-1: y_g = M^-1 (r_g - Z^T r_c), y_c = S^-1 r_c - Z y_g.
        let precondition = |z: &mut [f64]| {
            let (zc, zg) = z.split_at_mut(n);
            let Some(border) = self.border_solution.as_ref().filter(|_| k_all > 0) else {
                return self.solver.solve_kept(zc);
            };
            let c: Vec<f64> = (0..k_all).map(|a| zg[a] - dot(&border.z[a], zc)).collect();
            if !self.solver.solve_kept(zc) {
                return false;
            }
            for a in 0..k_all {
                zg[a] = (0..k_all).map(|b| border.m_inv[a * k_all + b] * c[b]).sum();
            }
            for (za, &ya) in border.z.iter().zip(zg.iter()) {
                for (x, zi) in zc.iter_mut().zip(za) {
                    *x -= zi * ya;
                }
            }
            true
        };
        // Conjugate gradients from zero, preconditioned by the kept factorisation; the residual
        // is measured in the norm of the preconditioner (independent of parameter scales).
        // Along with x, each point's V^-1 W^T x is summed from the products' V^-1 W^T p.
        let mut x = vec![0.0; n_all];
        let mut wx = vec![[0.0; 3]; n_points];
        let mut zp = vec![[0.0; 3]; n_points];
        let mut r = rhs.clone();
        let mut z = r.clone();
        if !precondition(&mut z) {
            return Ok(None);
        }
        let rz0 = dot(&r, &z);
        if !(rz0 >= 0.0) {
            return Ok(None);
        }
        let (mut p, mut rz, mut q) = (z.clone(), rz0, vec![0.0; n_all]);
        let target = self.step_tolerance * self.step_tolerance * rz0;
        let mut iterations = 0;
        let mut reached = rz0 == 0.0;
        while !reached && iterations < self.inexact_max_cg {
            iterations += 1;
            product(&p, &mut q, &mut zp);
            let pq = dot(&p, &q);
            if !(pq > 0.0) {
                break;
            }
            let alpha = rz / pq;
            for i in 0..n_all {
                x[i] += alpha * p[i];
                r[i] -= alpha * q[i];
            }
            wx.par_iter_mut().zip(&zp).for_each(|(w, z)| {
                for c in 0..3 {
                    w[c] += alpha * z[c];
                }
            });
            z.copy_from_slice(&r);
            precondition(&mut z);
            let rz_new = dot(&r, &z);
            if rz_new <= target {
                reached = true;
                break;
            }
            let beta = rz_new / rz;
            rz = rz_new;
            for i in 0..n_all {
                p[i] = z[i] + beta * p[i];
            }
        }
        self.timings.cg_iterations += iterations;
        if reached {
            self.renewal.solved(iterations);
        }
        if !reached {
            self.timings.schur += t0.elapsed().as_secs_f64();
            return Ok(None);
        }
        // The points: dp = V^-1 b_p - V^-1 W^T x. The predicted decrease of the undamped model,
        // 2 h^T g - h^T N h, from the damped system's rows: they give N_d h = (g - r, b_p), r
        // the reduced system's residual, so that 2 h^T g - h^T N h = h_c^T (g + r) + h_p^T b_p
        // + lambda h^T D h, D the diagonal damped (r is orthogonal to x in conjugate gradients,
        // so the term vanishes but for round-off). The gradient of the images' and the shared
        // parameters is the reduced right-hand side plus W V^-1 b_p, and x^T W V^-1 b_p = sum
        // over points of b_p . V^-1 W^T x, so that with h_p^T b_p the points give
        // b_p . V^-1 b_p: no pass for g.
        let mut predicted = 0.0;
        let mut dp = vec![[0.0; 3]; n_points];
        let mut vinv_by_point = vec![[0.0; 9]; n_points];
        for (q, &i) in self.point_order.iter().enumerate() {
            let d: [f64; 3] = std::array::from_fn(|c| zb[q][c] - wx[q][c]);
            for c in 0..3 {
                predicted += bpt[q][c] * zb[q][c] + lambda * vdiag[q][c] * d[c] * d[c];
            }
            dp[i as usize] = d;
            vinv_by_point[i as usize] = vinv[q];
        }
        for k in 0..n_all {
            predicted += x[k] * (rhs[k] + r[k]) + lambda * diag_u[k] * x[k] * x[k];
        }
        self.timings.schur += t0.elapsed().as_secs_f64();
        self.timings.solves += 1;
        self.timings.inexact_steps += 1;
        self.vinv_buffer = vinv_by_point;
        if k_all > 0 {
            self.border_stale = Some((weights.to_vec(), lambda));
        }
        Ok(Some(LinearStep {
            dc: self.image_corrections(&x[..n]),
            dp,
            dg: x[n..].to_vec(),
            predicted,
            image_damping: lambda,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::small_bal;
    use super::super::{CentreObservation, PointControl, Projector, SchurModel, StepRule};
    use crate::robust::{Model, Options};
    use crate::solve::BalProjector;

    /// The small BAL block as it is, or with a held image, two held parameters, control on
    /// three points and an observed centre (every term of the reduced system).
    fn model(extras: bool) -> SchurModel<9, BalProjector> {
        let mut problem = small_bal().into_problem();
        if extras {
            problem.fixed[3] = true;
            problem.fixed_parameters = vec![(0, 2), (1, 6)];
            problem.control = [(0, false), (0, true), (7, true), (12, false)]
                .iter()
                .map(|&(point, z)| PointControl {
                    point,
                    z,
                    given: [0.1, -0.2, 0.3],
                    ap: 4.0,
                })
                .collect();
            problem.centres = vec![CentreObservation {
                image: 1,
                given: [0.01, 0.2, -0.01],
                ap: 9.0,
            }];
        }
        let options = Options {
            reweighting_tolerance: 0.1,
            ..Options::default()
        };
        SchurModel::new(
            problem,
            BalProjector,
            &options,
            StepRule::LevenbergMarquardt,
        )
        .unwrap()
    }

    /// The model `m` with its residuals, Jacobians and uneven weights.
    #[allow(clippy::type_complexity)]
    fn linearise<const B: usize, P: Projector<B>>(
        m: SchurModel<B, P>,
    ) -> (
        SchurModel<B, P>,
        Vec<f64>,
        Vec<super::Eval<B>>,
        super::SharedRows,
        Vec<f64>,
    ) {
        let n_components: usize = m.groups().iter().map(|g| g.components).sum();
        let mut v = vec![0.0; n_components];
        m.residuals(&mut v);
        let evals = m.evaluate_slots(&m.problem.params, &m.problem.points);
        let shared = m.evaluate_shared(&m.problem.params, &m.problem.points);
        let n = m.groups().len();
        let weights: Vec<f64> = (0..n).map(|k| 0.2 + (k % 7) as f64 * 0.3).collect();
        (m, v, evals, shared, weights)
    }

    /// The model of `model(extras)`, linearised.
    #[allow(clippy::type_complexity)]
    fn linearised(
        extras: bool,
    ) -> (
        SchurModel<9, BalProjector>,
        Vec<f64>,
        Vec<super::Eval<9>>,
        super::SharedRows,
        Vec<f64>,
    ) {
        linearise(model(extras))
    }

    /// The largest absolute value of `x`.
    fn largest<'a>(x: impl Iterator<Item = &'a f64>) -> f64 {
        x.fold(0.0, |s, a| s.max(a.abs()))
    }

    /// The formed step of `m` and its inexact step solved to round-off (preconditioned by the
    /// system of other weights and another damping), checked to be the same: the corrections
    /// of the images, the points and the shared parameters, and the predicted decrease.
    fn exact_and_inexact<const B: usize, P: Projector<B>>(
        m: SchurModel<B, P>,
        case: &str,
    ) -> (super::LinearStep<B>, super::LinearStep<B>) {
        let (mut m, v, evals, shared, weights) = linearise(m);
        let n = m.groups().len();
        let lambda = 1e-3;
        let exact = m
            .solve_corrections(&evals, &shared, &weights, &v, lambda)
            .unwrap();
        let ones = vec![1.0; n];
        m.solve_corrections(&evals, &shared, &ones, &v, 0.1)
            .unwrap();
        m.step_tolerance = 1e-15;
        m.inexact_max_cg = 200;
        let inexact = m
            .inexact_corrections(&evals, &shared, &weights, &v, lambda)
            .unwrap()
            .expect("conjugate gradients converge");
        assert!(m.timings.cg_iterations > 2, "{case}: {:?}", m.timings);
        let scale = largest(exact.dc.iter().flatten());
        for (x, y) in exact.dc.iter().flatten().zip(inexact.dc.iter().flatten()) {
            assert!((x - y).abs() <= 1e-8 * scale, "{case}: dc {x} vs {y}");
        }
        let scale = largest(exact.dp.iter().flatten());
        for (x, y) in exact.dp.iter().flatten().zip(inexact.dp.iter().flatten()) {
            assert!((x - y).abs() <= 1e-8 * scale, "{case}: dp {x} vs {y}");
        }
        // Shared parameters of very different scales: each to its own.
        assert_eq!(exact.dg.len(), inexact.dg.len());
        for (x, y) in exact.dg.iter().zip(&inexact.dg) {
            assert!(
                (x - y).abs() <= 1e-8 * x.abs().max(1e-12),
                "{case}: dg {x} vs {y}"
            );
        }
        assert!(
            (exact.predicted - inexact.predicted).abs() <= 1e-8 * exact.predicted,
            "{case}: predicted {} vs {}",
            exact.predicted,
            inexact.predicted
        );
        (exact, inexact)
    }

    #[test]
    fn an_inexact_step_solved_to_round_off_is_the_exact_step() {
        for extras in [false, true] {
            let (_, inexact) = exact_and_inexact(model(extras), &format!("extras {extras}"));
            if extras {
                assert_eq!(inexact.dc[3], [0.0; 9]);
                assert_eq!((inexact.dc[0][2], inexact.dc[1][6]), (0.0, 0.0));
            }
        }
    }

    #[test]
    fn an_inexact_step_with_shared_parameters_solved_to_round_off_is_the_exact_step() {
        use super::super::precision::tests::{block, camera};
        use super::super::SharedPrior;
        for priors in [false, true] {
            let projector = camera(true, &[0, 3, 4, 6]);
            let mut problem = block(&projector, true);
            problem.fixed_parameters = vec![(2, 5)];
            if priors {
                // On the principal distance, 150: a weight the estimate can feel.
                problem.shared_priors = vec![SharedPrior {
                    index: 0,
                    value: 150.5,
                    ap: 2.0,
                }];
            }
            let options = Options {
                reweighting_tolerance: 0.1,
                ..Options::default()
            };
            let m = SchurModel::new(problem, projector, &options, StepRule::LevenbergMarquardt)
                .unwrap();
            let (exact, inexact) = exact_and_inexact(m, &format!("priors {priors}"));
            assert_eq!(exact.dg.len(), 4);
            // Image 0 is fixed, parameter 5 of image 2 held.
            assert_eq!((inexact.dc[0], inexact.dc[2][5]), ([0.0; 6], 0.0));
        }
    }

    /// The decrease of the weighted sum of squares that the linearisation predicts for the
    /// corrections `h`: sum of w (|v|^2 - |v - J h|^2) over every group.
    fn linear_decrease(
        m: &SchurModel<9, BalProjector>,
        weights: &[f64],
        v: &[f64],
        dc: &[[f64; 9]],
        dp: &[[f64; 3]],
    ) -> f64 {
        let change = |w: f64, v: &[f64], jh: &[f64]| -> f64 {
            v.iter()
                .zip(jh)
                .map(|(a, b)| w * (a * a - (a - b) * (a - b)))
                .sum()
        };
        let p = &m.problem;
        let mut total = 0.0;
        for (k, o) in p.observations.iter().enumerate() {
            let (image, point) = (o.image as usize, o.point as usize);
            let (_, jc, jp) =
                m.projector
                    .project_with_jacobians(image, &p.params[image], &p.points[point]);
            let jh: Vec<f64> = (0..2)
                .map(|r| {
                    (0..9).map(|a| jc[r][a] * dc[image][a]).sum::<f64>()
                        + (0..3).map(|a| jp[r][a] * dp[point][a]).sum::<f64>()
                })
                .collect();
            total += change(weights[k], &v[2 * k..2 * k + 2], &jh);
        }
        let n_obs = p.observations.len();
        for (k, (c, &at)) in p.control.iter().zip(&m.control_offsets).enumerate() {
            let d = &dp[c.point as usize];
            let w = weights[n_obs + k];
            total += if c.z {
                change(w, &v[at..at + 1], &d[2..3])
            } else {
                change(w, &v[at..at + 2], &d[..2])
            };
        }
        for (k, c) in p.centres.iter().enumerate() {
            let at = m.centre_offset + 3 * k;
            let w = weights[m.centre_group(k)];
            total += change(w, &v[at..at + 3], &dc[c.image as usize][..3]);
        }
        total
    }

    #[test]
    fn an_unfinished_inexact_step_predicts_the_decrease_of_its_own_corrections() {
        for extras in [false, true] {
            let (mut m, v, evals, shared, weights) = linearised(extras);
            let ones = vec![1.0; m.groups().len()];
            m.solve_corrections(&evals, &shared, &ones, &v, 0.1)
                .unwrap();
            // Damped or not, the predicted decrease is that of the linearisation itself.
            let lambda = 1e-3;
            m.step_tolerance = 0.9;
            m.inexact_max_cg = 1;
            let step = m
                .inexact_corrections(&evals, &shared, &weights, &v, lambda)
                .unwrap()
                .expect("one iteration reaches a loose tolerance");
            let direct = linear_decrease(&m, &weights, &v, &step.dc, &step.dp);
            assert!(direct > 0.0, "extras {extras}: {direct}");
            assert!(
                (step.predicted - direct).abs() <= 1e-9 * direct,
                "extras {extras}: predicted {} vs {direct}",
                step.predicted
            );
            // Far from the exact step: the residual of the reduced system counts.
            m.step_tolerance = 1e-15;
            m.inexact_max_cg = 200;
            let exact = m
                .inexact_corrections(&evals, &shared, &weights, &v, lambda)
                .unwrap()
                .unwrap();
            assert!(
                (exact.predicted - step.predicted).abs() > 1e-6 * exact.predicted,
                "extras {extras}: one iteration gave the exact step"
            );
        }
    }

    #[test]
    fn a_step_that_conjugate_gradients_cannot_finish_forms_the_reduced_system() {
        let mut m = model(false);
        let n = m.groups().len();
        let mut v = vec![0.0; 2 * n];
        m.residuals(&mut v);
        let ones = vec![1.0; n];
        // Least squares: exact, and its factorisation is kept.
        m.step(&ones, &ones, &mut v).unwrap();
        assert_eq!((m.timings.solves, m.timings.inexact_steps), (1, 0));
        let weights: Vec<f64> = (0..n)
            .map(|k| if k % 5 == 0 { 0.01 } else { 1.0 })
            .collect();
        m.set_step_tolerance(0.1);
        m.step(&weights, &weights, &mut v).unwrap();
        assert_eq!((m.timings.solves, m.timings.inexact_steps), (2, 1));
        // One iteration to a tolerance no iteration reaches: given up, the system formed.
        m.set_step_tolerance(1e-15);
        m.inexact_max_cg = 1;
        let before = m.timings.cg_iterations;
        m.step(&weights, &weights, &mut v).unwrap();
        assert_eq!((m.timings.solves, m.timings.inexact_steps), (3, 1));
        assert_eq!(m.timings.cg_iterations, before + 1);
    }

    #[test]
    fn a_stale_preconditioner_is_renewed_when_the_remaining_steps_would_pay_for_it() {
        let mut m = model(false);
        let cost = m.renewal.form_cost;
        assert!(cost > 1.0 && cost.is_finite(), "{cost}");
        let n = m.groups().len();
        let mut v = vec![0.0; 2 * n];
        m.residuals(&mut v);
        let ones = vec![1.0; n];
        m.step(&ones, &ones, &mut v).unwrap();
        let weights: Vec<f64> = (0..n)
            .map(|k| if k % 5 == 0 { 0.01 } else { 1.0 })
            .collect();
        m.set_step_tolerance(0.1);
        m.set_remaining_steps(1);
        m.step(&weights, &weights, &mut v).unwrap();
        let k = m.timings.cg_iterations;
        assert_eq!(m.timings.inexact_steps, 1);
        assert!(k > 1, "{k} iterations: nothing to save");
        // One step left: k - 1 iterations saved do not pay for forming; the step is inexact.
        assert!(((k - 1) as f64) < cost);
        m.step(&weights, &weights, &mut v).unwrap();
        assert_eq!((m.timings.solves, m.timings.inexact_steps), (3, 2));
        // Enough steps left that the same saving on each pays for it: the next step is formed.
        let k = m.timings.cg_iterations - k;
        m.set_remaining_steps((cost / (k - 1) as f64).ceil() as usize);
        let before = m.timings.cg_iterations;
        m.step(&weights, &weights, &mut v).unwrap();
        assert_eq!((m.timings.solves, m.timings.inexact_steps), (4, 2));
        assert_eq!(m.timings.cg_iterations, before);
        // The next step is inexact with the renewed preconditioner, its iterations those of a
        // fresh one: the same saving no longer counts, and the step after it is inexact too.
        m.step(&weights, &weights, &mut v).unwrap();
        assert_eq!((m.timings.solves, m.timings.inexact_steps), (5, 3));
        let fresh = m.timings.cg_iterations - before;
        assert!(
            fresh < k,
            "a renewed preconditioner took {fresh} iterations, the stale one {k}"
        );
        m.step(&weights, &weights, &mut v).unwrap();
        assert_eq!((m.timings.solves, m.timings.inexact_steps), (6, 4));
    }
}
