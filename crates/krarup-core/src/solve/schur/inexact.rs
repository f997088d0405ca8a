//! Inexact steps for the reweighting phases (docs/method.md, "Inexact reweighting steps").
//!
//! The weights of a reweighting step are one iteration old and change again after it, so its
//! linear system need not be solved exactly: the reduced system of this linearisation and
//! these weights is solved by conjugate gradients with implicit products (S is never formed)
//! to a relative residual `step_tolerance`, preconditioned by the factorisation of the last
//! reduced system that was formed. The gradient is exact, so a converged estimate is the exact
//! solution for its weights; the points are back-substituted exactly.

use rayon::prelude::*;

use super::super::small::times3;
use super::{Eval, LinearStep, Projector, SchurModel};
use crate::robust::ModelFailure;
use std::time::Instant;

/// Conjugate-gradient iterations after which an inexact step is given up and the reduced
/// system formed and factorised (which also renews the preconditioner). On the BAL problems
/// one iteration costs a twentieth to a tenth of a formed system, and 2 to 7 are needed.
pub const INEXACT_MAX_CG: usize = 8;

/// Points per chunk of the sums over points: fixed by the problem alone (at most 64 chunks),
/// so that the sums, added in chunk order, do not depend on the threads.
fn point_chunks(n_points: usize) -> Vec<(usize, usize)> {
    let size = n_points.div_ceil(64).max(512);
    (0..n_points.div_ceil(size))
        .map(|c| (c * size, ((c + 1) * size).min(n_points)))
        .collect()
}

/// The sum over chunks of what `add` adds to `len` zeroed blocks, chunks in parallel, their
/// partial sums added in chunk order.
fn chunked_sum<const B: usize>(
    chunks: &[(usize, usize)],
    len: usize,
    add: impl Fn((usize, usize), &mut [[f64; B]]) + Sync,
) -> Vec<[f64; B]> {
    let parts: Vec<Vec<[f64; B]>> = chunks
        .par_iter()
        .map(|&c| {
            let mut part = vec![[0.0; B]; len];
            add(c, &mut part);
            part
        })
        .collect();
    let mut total = vec![[0.0; B]; len];
    for part in &parts {
        for (t, p) in total.iter_mut().zip(part) {
            for a in 0..B {
                t[a] += p[a];
            }
        }
    }
    total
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
    /// The inexact step, or `None` when conjugate gradients did not reach the tolerance within
    /// `inexact_max_cg` ([`INEXACT_MAX_CG`]) iterations, or the system is not positive
    /// definite at this damping: the caller then forms the reduced system. Only for models
    /// without shared parameters.
    pub(super) fn inexact_corrections(
        &mut self,
        evals: &[Eval<B>],
        weights: &[f64],
        v: &[f64],
        lambda: f64,
    ) -> Result<Option<LinearStep<B>>, ModelFailure> {
        let t0 = Instant::now();
        let n_free = self.solver.pattern().n;
        let n = n_free * B;
        let slot_weight: Vec<f64> = self
            .slot_obs
            .par_iter()
            .map(|&k| weights[k as usize])
            .collect();
        let slot_free = &self.slot_free;
        let chunks = point_chunks(self.problem.points.len());
        // One pass, chunk by chunk: each point's block (V^-1 and b_p), and per free image the
        // gradient g, the reduced right-hand side and the diagonal of U from the image
        // observations, as [g | rhs | diag] of n_free blocks each.
        type PointPart = (Vec<[f64; 9]>, Vec<[f64; 3]>);
        let parts: Vec<Result<(Vec<[f64; B]>, PointPart), usize>> = chunks
            .par_iter()
            .map(|&(i0, i1)| {
                let mut out = vec![[0.0; B]; 3 * n_free];
                let (g, rest) = out.split_at_mut(n_free);
                let (r, d) = rest.split_at_mut(n_free);
                let (mut vinv, mut bpt) = (Vec::with_capacity(i1 - i0), Vec::new());
                bpt.reserve(i1 - i0);
                for i in i0..i1 {
                    let (vi, bp, _) = self.point_block(i, evals, weights, v, lambda).ok_or(i)?;
                    let zb = times3(&vi, &bp);
                    vinv.push(vi);
                    bpt.push(bp);
                    let (s0, s1) = self.point_slots[i];
                    for s in s0..s1 {
                        let f = slot_free[s];
                        if f == u32::MAX {
                            continue;
                        }
                        let (e, w) = (&evals[s], slot_weight[s]);
                        let jpz = jp_times(e, &zb);
                        let t = [e.v[0] - jpz[0], e.v[1] - jpz[1]];
                        let f = f as usize;
                        let (g, r, d) = (&mut g[f], &mut r[f], &mut d[f]);
                        for a in 0..B {
                            let (j0, j1) = (e.jc[0][a], e.jc[1][a]);
                            g[a] += w * (j0 * e.v[0] + j1 * e.v[1]);
                            r[a] += w * (j0 * t[0] + j1 * t[1]);
                            d[a] += w * (j0 * j0 + j1 * j1);
                        }
                    }
                }
                Ok((out, (vinv, bpt)))
            })
            .collect();
        let mut sums = vec![0.0; 3 * n];
        let (mut vinv, mut bpt) = (Vec::new(), Vec::new());
        for part in parts {
            let (out, (vi, bp)) = part.map_err(|i| self.singular_point(i))?;
            for (total, block) in sums.chunks_exact_mut(B).zip(&out) {
                for a in 0..B {
                    total[a] += block[a];
                }
            }
            vinv.extend(vi);
            bpt.extend(bp);
        }
        // Observed centres: weight on the first three parameters of their image (kept apart
        // from U's diagonal for the product below).
        let mut centre_weight = vec![0.0; n];
        for (k, c) in self.problem.centres.iter().enumerate() {
            let Some(f) = self.free[c.image as usize] else {
                continue;
            };
            let w = weights[self.centre_group(k)];
            for a in 0..3 {
                let (at, va) = (f as usize * B + a, v[self.centre_offset + 3 * k + a]);
                sums[at] += w * va;
                sums[n + at] += w * va;
                centre_weight[at] += w;
            }
        }
        let held: Vec<usize> = self
            .held
            .iter()
            .enumerate()
            .flat_map(|(f, h)| (0..B).filter(|&r| h[r]).map(move |r| f * B + r))
            .collect();
        for &at in &held {
            sums[at] = 0.0;
            sums[n + at] = 0.0;
        }
        let gradient = sums[..n].to_vec();
        let rhs = sums[n..2 * n].to_vec();
        // The diagonal of the product: damping of U and the centres.
        let diagonal: Vec<f64> = (0..n)
            .map(|k| lambda * (sums[2 * n + k] + centre_weight[k]) + centre_weight[k])
            .collect();
        // y = S x, with S = U + damping - W V^-1 W^T (held parameters: rows of the identity),
        // point by point: W^T x, V^-1, then W back, in one pass over the slots.
        let product = |x: &[f64], y: &mut [f64]| {
            let mut xb: Vec<[f64; B]> = x
                .chunks_exact(B)
                .map(|c| std::array::from_fn(|a| c[a]))
                .collect();
            for &at in &held {
                xb[at / B][at % B] = 0.0;
            }
            let sum = chunked_sum::<B>(&chunks, n_free, |(i0, i1), out| {
                let mut jx = Vec::new();
                for i in i0..i1 {
                    let (s0, s1) = self.point_slots[i];
                    jx.clear();
                    let mut u = [0.0; 3];
                    for s in s0..s1 {
                        let f = slot_free[s];
                        let (e, w) = (&evals[s], slot_weight[s]);
                        let t = if f == u32::MAX {
                            [0.0; 2]
                        } else {
                            jc_times(e, &xb[f as usize])
                        };
                        for (c, uc) in u.iter_mut().enumerate() {
                            *uc += w * (e.jp[0][c] * t[0] + e.jp[1][c] * t[1]);
                        }
                        jx.push(t);
                    }
                    let z = times3(&vinv[i], &u);
                    for (s, t) in (s0..s1).zip(&jx) {
                        let f = slot_free[s];
                        if f == u32::MAX {
                            continue;
                        }
                        let (e, w) = (&evals[s], slot_weight[s]);
                        let jz = jp_times(e, &z);
                        let d = [w * (t[0] - jz[0]), w * (t[1] - jz[1])];
                        let o = &mut out[f as usize];
                        for a in 0..B {
                            o[a] += e.jc[0][a] * d[0] + e.jc[1][a] * d[1];
                        }
                    }
                }
            });
            for (k, yk) in y.iter_mut().enumerate() {
                *yk = sum[k / B][k % B] + diagonal[k] * xb[k / B][k % B];
            }
            for &at in &held {
                y[at] = x[at];
            }
        };
        // Conjugate gradients from zero, preconditioned by the kept factorisation; the residual
        // is measured in the norm of the preconditioner (independent of parameter scales).
        let mut x = vec![0.0; n];
        let mut r = rhs;
        let mut z = r.clone();
        if !self.solver.solve_kept(&mut z) {
            return Ok(None);
        }
        let rz0 = dot(&r, &z);
        if !(rz0 >= 0.0) {
            return Ok(None);
        }
        let (mut p, mut rz, mut q) = (z.clone(), rz0, vec![0.0; n]);
        let target = self.step_tolerance * self.step_tolerance * rz0;
        let mut iterations = 0;
        let mut reached = rz0 == 0.0;
        while !reached && iterations < self.inexact_max_cg {
            iterations += 1;
            product(&p, &mut q);
            let pq = dot(&p, &q);
            if !(pq > 0.0) {
                break;
            }
            let alpha = rz / pq;
            for i in 0..n {
                x[i] += alpha * p[i];
                r[i] -= alpha * q[i];
            }
            z.copy_from_slice(&r);
            self.solver.solve_kept(&mut z);
            let rz_new = dot(&r, &z);
            if rz_new <= target {
                reached = true;
                break;
            }
            let beta = rz_new / rz;
            rz = rz_new;
            for i in 0..n {
                p[i] = z[i] + beta * p[i];
            }
        }
        self.timings.cg_iterations += iterations;
        if !reached {
            self.timings.schur += t0.elapsed().as_secs_f64();
            return Ok(None);
        }
        let dc = self.image_corrections(&x);
        // Points back-substituted; with them |J h|^2 in the weights, for the predicted decrease
        // 2 h^T g - h^T N h of the undamped model (for an exact step it equals the
        // h^T g + lambda h^T D h of the formed system).
        let n_obs = self.problem.observations.len();
        let free_of_slot = |s: usize| (slot_free[s] != u32::MAX).then_some(slot_free[s]);
        let xf: Vec<[f64; B]> = x
            .chunks_exact(B)
            .map(|c| std::array::from_fn(|a| c[a]))
            .collect();
        let per_point: Vec<([f64; 3], f64)> = (0..bpt.len())
            .into_par_iter()
            .map(|i| {
                if !self.active[i] {
                    return ([0.0; 3], 0.0);
                }
                let (s0, s1) = self.point_slots[i];
                let mut r = bpt[i];
                for s in s0..s1 {
                    if let Some(f) = free_of_slot(s) {
                        let (e, w) = (&evals[s], slot_weight[s]);
                        let t = jc_times(e, &xf[f as usize]);
                        for (c, rc) in r.iter_mut().enumerate() {
                            *rc -= w * (e.jp[0][c] * t[0] + e.jp[1][c] * t[1]);
                        }
                    }
                }
                let dp = times3(&vinv[i], &r);
                let mut quadratic = 0.0;
                for s in s0..s1 {
                    let (e, w) = (&evals[s], slot_weight[s]);
                    let mut t = jp_times(e, &dp);
                    if let Some(f) = free_of_slot(s) {
                        let jx = jc_times(e, &xf[f as usize]);
                        t = [t[0] + jx[0], t[1] + jx[1]];
                    }
                    quadratic += w * (t[0] * t[0] + t[1] * t[1]);
                }
                for &cg in self.point_control.get(i) {
                    let c = &self.problem.control[cg as usize];
                    let w = weights[n_obs + cg as usize];
                    quadratic += if c.z {
                        w * dp[2] * dp[2]
                    } else {
                        w * (dp[0] * dp[0] + dp[1] * dp[1])
                    };
                }
                (dp, quadratic)
            })
            .collect();
        let mut predicted = 0.0;
        for (i, (dp, quadratic)) in per_point.iter().enumerate() {
            predicted += 2.0 * (dp[0] * bpt[i][0] + dp[1] * bpt[i][1] + dp[2] * bpt[i][2]);
            predicted -= quadratic;
        }
        for k in 0..n {
            predicted += 2.0 * gradient[k] * x[k] - centre_weight[k] * x[k] * x[k];
        }
        self.timings.schur += t0.elapsed().as_secs_f64();
        self.timings.solves += 1;
        self.timings.inexact_steps += 1;
        self.vinv_buffer = vinv;
        Ok(Some(LinearStep {
            dc,
            dp: per_point.into_iter().map(|(dp, _)| dp).collect(),
            dg: Vec::new(),
            predicted,
            image_damping: lambda,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::small_bal;
    use super::super::{CentreObservation, PointControl, SchurModel, StepRule};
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

    #[test]
    fn an_inexact_step_solved_to_round_off_is_the_exact_step() {
        for extras in [false, true] {
            let mut m = model(extras);
            let n_components: usize = m.groups().iter().map(|g| g.components).sum();
            let mut v = vec![0.0; n_components];
            m.residuals(&mut v);
            let evals = m.evaluate_slots(&m.problem.params, &m.problem.points);
            let shared = m.evaluate_shared(&m.problem.params, &m.problem.points);
            let n = m.groups().len();
            let weights: Vec<f64> = (0..n).map(|k| 0.2 + (k % 7) as f64 * 0.3).collect();
            let lambda = 1e-3;
            let exact = m
                .solve_corrections(&evals, &shared, &weights, &v, lambda)
                .unwrap();
            // The kept preconditioner is that of other weights and another damping.
            let ones = vec![1.0; n];
            m.solve_corrections(&evals, &shared, &ones, &v, 0.1)
                .unwrap();
            m.step_tolerance = 1e-15;
            m.inexact_max_cg = 200;
            let inexact = m
                .inexact_corrections(&evals, &weights, &v, lambda)
                .unwrap()
                .expect("conjugate gradients converge");
            assert!(m.timings.cg_iterations > 2, "{:?}", m.timings);
            let close = |a: f64, b: f64, scale: f64| (a - b).abs() <= 1e-8 * scale;
            let dc_scale = exact
                .dc
                .iter()
                .flatten()
                .fold(0.0f64, |s, x| s.max(x.abs()));
            for (a, b) in exact.dc.iter().flatten().zip(inexact.dc.iter().flatten()) {
                assert!(close(*a, *b, dc_scale), "extras {extras}: dc {a} vs {b}");
            }
            let dp_scale = exact
                .dp
                .iter()
                .flatten()
                .fold(0.0f64, |s, x| s.max(x.abs()));
            for (a, b) in exact.dp.iter().flatten().zip(inexact.dp.iter().flatten()) {
                assert!(close(*a, *b, dp_scale), "extras {extras}: dp {a} vs {b}");
            }
            assert!(
                close(exact.predicted, inexact.predicted, exact.predicted),
                "extras {extras}: predicted {} vs {}",
                exact.predicted,
                inexact.predicted
            );
            if extras {
                assert_eq!(inexact.dc[3], [0.0; 9]);
                assert_eq!((inexact.dc[0][2], inexact.dc[1][6]), (0.0, 0.0));
            }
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
}
