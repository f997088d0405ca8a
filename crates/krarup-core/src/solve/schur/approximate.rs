//! The local approximation of the precision output for large blocks (docs/precision.md, "Large
//! blocks: the local approximation"). With the points eliminated, N^-1 = [S^-1, ...] and
//!
//! - a point: Q_pp ~ V_k^-1, its own normal block (the cameras treated as known);
//! - a free image: Q_cc ~ (S_jj)^-1, the inverse of its diagonal block of S (block Jacobi);
//! - the shared camera parameters: M^-1, exact (the bordered solve computes it anyway);
//! - a group: r ~ m - tr(P J_p V_k^-1 J_p^T), its hat-matrix diagonal without the camera part.
//!
//! Since (S^-1)_jj >= (S_jj)^-1 and Q_pp >= V^-1, every standard deviation is a lower bound;
//! the camera part of the hat diagonal is >= 0, so every redundancy number of an image or
//! control group is an upper bound. The error is measured on every run: a seeded sample of
//! image groups, of control groups, and of the points and images of the sampled image groups
//! gets its exact values from solves of S.

use super::super::reduced::SparseVector;
use super::super::small::times3;
use super::precision::{centre_reliability, Cofactors, ComponentRedundancy};
use super::{Eval, Projector, SchurModel, SharedRows};
use crate::robust::{ErrorSummary, ModelFailure, Status};

/// The seed of the sample of image groups whose exact redundancy numbers are computed.
pub const SAMPLE_SEED: u64 = 0x6b72_6172_7570_0005;

/// What the approximation states about itself: exact facts and the error measured on a sample.
#[derive(Debug, Clone)]
pub struct Approximation {
    /// The sampled image groups (observation indices, ascending).
    pub groups: Vec<usize>,
    /// Their exact redundancy numbers.
    pub exact_redundancy: Vec<f64>,
    /// r_approx - r_exact over the sampled groups (never negative).
    pub redundancy_error: ErrorSummary,
    /// The sampled control groups (group indices, ascending; up to a quarter of the sample).
    pub control_groups: Vec<usize>,
    /// r_approx - r_exact over the sampled control groups.
    pub control_redundancy_error: ErrorSummary,
    /// 1 - sd_approx / sd_exact over the coordinates of the sampled points (never negative).
    pub point_sd_error: ErrorSummary,
    /// 1 - sd_approx / sd_exact over the parameters of the sampled free images.
    pub image_sd_error: ErrorSummary,
    /// n - u: what the exact redundancy numbers add up to.
    pub redundancy_exact_sum: f64,
    /// The sum of the approximate redundancy numbers less n - u: their total overstatement,
    /// known exactly without the inverse.
    pub redundancy_overstatement_total: f64,
}

/// A deterministic generator for the sample (splitmix64).
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// `count` distinct indices of `0..n`, ascending (a partial Fisher-Yates shuffle).
    fn sample(&mut self, n: usize, count: usize) -> Vec<usize> {
        let mut order: Vec<usize> = (0..n).collect();
        let count = count.min(n);
        for i in 0..count {
            let j = i + (self.next() % (n - i) as u64) as usize;
            order.swap(i, j);
        }
        order.truncate(count);
        order.sort_unstable();
        order
    }
}

/// The sample: `count` distinct indices of `0..n` (all when n <= count), ascending, the
/// same on every run.
pub(super) fn sample_indices(n: usize, count: usize) -> Vec<usize> {
    SplitMix(SAMPLE_SEED).sample(n, count)
}

/// One quadratic form of the sample: the reduced row (images, then shared parameters).
struct ReducedRow {
    images: SparseVector,
    shared: Vec<f64>,
}

impl<const B: usize, P: Projector<B>> SchurModel<B, P> {
    /// The unknowns of the reduced system: free images times the unknowns per image.
    pub fn reduced_unknowns(&self) -> usize {
        self.solver.pattern().n * B
    }

    /// The local approximation of [`SchurModel::cofactors`], with the exact values of `sample`
    /// image groups (seeded), of their points and of their images to state its error.
    pub fn approximate_cofactors(
        &mut self,
        weights: &[f64],
        sample: usize,
    ) -> Result<Cofactors<B>, ModelFailure> {
        let (evals, shared) = self.linearise_for_cofactors(weights)?;
        let k_all = self.n_shared;
        let n_free = self.solver.pattern().n;
        let mut image_of_free = vec![0usize; n_free];
        for (j, f) in self.free.iter().enumerate() {
            if let Some(f) = f {
                image_of_free[*f as usize] = j;
            }
        }
        // Block Jacobi: the inverse of each image's own diagonal block; held parameters have
        // no variance.
        let mut images_q = Vec::with_capacity(n_free);
        for (f, &image) in image_of_free.iter().enumerate() {
            let inverse = self
                .solver
                .diagonal_block_inverse(&self.block_buffer, f)
                .ok_or_else(|| ModelFailure {
                    kind: Status::Singular,
                    message: format!(
                        "the normal equations of image '{}' are singular with the points held (its rays do not fix it)",
                        self.problem.image_names[image]
                    ),
                })?;
            let held = &self.held[f];
            images_q.push(std::array::from_fn::<[f64; B], B, _>(|r| {
                std::array::from_fn(|c| {
                    if held[r] || held[c] {
                        0.0
                    } else {
                        inverse[r * B + c]
                    }
                })
            }));
        }
        let m_inv: Vec<f64> = match (&self.border_solution, k_all) {
            (_, 0) => Vec::new(),
            (Some(s), _) => s.m_inv.clone(),
            (None, _) => {
                return Err(ModelFailure {
                    kind: Status::Singular,
                    message: "no bordered solve to take the cofactors from".to_string(),
                })
            }
        };
        let n_obs = self.problem.observations.len();
        let n_groups = self.groups.len();
        let mut redundancy = vec![f64::NAN; n_groups];
        let mut point_influence = vec![f64::NAN; n_groups];
        let mut per_component = ComponentRedundancy::new(&self.groups);
        let vinv = &self.vinv_buffer;
        for (s, &o) in self.slot_obs.iter().enumerate() {
            let o = o as usize;
            let (e, w) = (&evals[s], weights[o]);
            let vi = &vinv[self.problem.observations[o].point as usize];
            let mut r = [0.0; 2];
            let mut influence: f64 = 0.0;
            for (row, jp) in e.jp.iter().enumerate() {
                let g = times3(vi, jp);
                r[row] = 1.0 - w * (0..3).map(|c| jp[c] * g[c]).sum::<f64>();
                influence = influence.max(w * norm3(&g));
            }
            redundancy[o] = per_component.set(o, &r);
            point_influence[o] = influence;
        }
        for (i, vi) in vinv.iter().enumerate() {
            if !self.active[i] {
                continue;
            }
            for &cg in self.point_control.get(i) {
                let g = n_obs + cg as usize;
                let axes = control_axes(self.problem.control[cg as usize].z);
                let w = weights[g];
                let mut r = [0.0; 2];
                for (k, &a) in axes.iter().enumerate() {
                    r[k] = 1.0 - w * vi[a * 4];
                }
                redundancy[g] = per_component.set(g, &r);
                point_influence[g] = axes
                    .iter()
                    .map(|&a| w * norm3(&[vi[a], vi[3 + a], vi[6 + a]]))
                    .fold(0.0, f64::max);
            }
        }
        for (k, c) in self.problem.centres.iter().enumerate() {
            let g = self.centre_group(k);
            let w = weights[g];
            let q = self.free[c.image as usize].map(|f| &images_q[f as usize]);
            let (r, influence) = centre_reliability(q, w);
            redundancy[g] = per_component.set(g, &r);
            point_influence[g] = influence;
        }
        for (k, prior) in self.problem.shared_priors.iter().enumerate() {
            let g = self.prior_group(k);
            let r = 1.0 - weights[g] * m_inv[prior.index * k_all + prior.index];
            redundancy[g] = per_component.set(g, &[r]);
        }
        // n - u, u = the unknowns: the points, the free image parameters, the shared ones.
        let components: usize = self.groups.iter().map(|g| g.components).sum();
        let held: usize = self.held.iter().flatten().filter(|&&h| h).count();
        let points = self.active.iter().filter(|&&a| a).count();
        let unknowns = 3 * points + n_free * B - held + k_all;
        let redundancy_exact_sum = components as f64 - unknowns as f64;
        let redundancy_overstatement_total = redundancy.iter().sum::<f64>() - redundancy_exact_sum;

        let measured = self.measure(weights, &evals, &shared, &images_q, &redundancy, sample)?;
        let approximation = Approximation {
            redundancy_exact_sum,
            redundancy_overstatement_total,
            ..measured
        };
        let mut images = vec![None; self.free.len()];
        for (f, q) in images_q.into_iter().enumerate() {
            images[image_of_free[f]] = Some(q);
        }
        let points = self
            .vinv_buffer
            .iter()
            .zip(&self.active)
            .map(|(v, &a)| if a { *v } else { [f64::NAN; 9] })
            .collect();
        Ok(Cofactors {
            images,
            points,
            shared: m_inv,
            redundancy,
            component_redundancy: per_component.values,
            point_influence,
            approximation: Some(approximation),
        })
    }

    /// The exact values of a seeded sample of image groups, of the points they observe and of
    /// the images they lie in, against the approximate ones (S x = b solves, one
    /// factorisation).
    fn measure(
        &mut self,
        weights: &[f64],
        evals: &[Eval<B>],
        shared: &SharedRows,
        images_q: &[[[f64; B]; B]],
        redundancy: &[f64],
        sample: usize,
    ) -> Result<Approximation, ModelFailure> {
        let observations = &self.problem.observations;
        let groups = sample_indices(observations.len(), sample);
        let mut slot_of = vec![0usize; observations.len()];
        for (s, &o) in self.slot_obs.iter().enumerate() {
            slot_of[o as usize] = s;
        }
        // A few points and images per sample: their sds cost 3 and B solves each.
        let mut points: Vec<usize> = groups
            .iter()
            .map(|&o| observations[o].point as usize)
            .collect();
        points.sort_unstable();
        points.dedup();
        points.truncate(sample.div_ceil(4));
        let mut images: Vec<usize> = groups
            .iter()
            .filter_map(|&o| self.free[observations[o].image as usize].map(|f| f as usize))
            .collect();
        images.sort_unstable();
        images.dedup();
        images.truncate(sample.div_ceil(8));

        // Control groups: few, with a larger error than image groups; sampled as well.
        let n_obs = observations.len();
        let control: Vec<usize> = sample_indices(self.problem.control.len(), sample.div_ceil(4))
            .into_iter()
            .filter(|&c| self.active[self.problem.control[c].point as usize])
            .collect();

        let mut rows = Vec::new();
        for &o in &groups {
            let s = slot_of[o];
            for row in 0..2 {
                rows.push(self.reduced_row(
                    weights,
                    evals,
                    shared,
                    Some((s, row)),
                    s,
                    evals[s].jp[row],
                ));
            }
        }
        for &i in &points {
            let s0 = self.point_slots[i].0;
            for c in 0..3 {
                let mut e = [0.0; 3];
                e[c] = 1.0;
                rows.push(self.reduced_row(weights, evals, shared, None, s0, e));
            }
        }
        for &c in &control {
            let point = self.problem.control[c].point as usize;
            let s0 = self.point_slots[point].0;
            for &axis in control_axes(self.problem.control[c].z) {
                let mut e = [0.0; 3];
                e[axis] = 1.0;
                rows.push(self.reduced_row(weights, evals, shared, None, s0, e));
            }
        }
        for &f in &images {
            for a in (0..B).filter(|&a| !self.held[f][a]) {
                rows.push(ReducedRow {
                    images: vec![(f * B + a, 1.0)],
                    shared: vec![0.0; self.n_shared],
                });
            }
        }
        let forms = self.reduced_forms(&rows)?;
        let mut forms = forms.into_iter();
        let mut exact_redundancy = Vec::with_capacity(groups.len());
        let mut redundancy_errors = Vec::with_capacity(groups.len());
        for &o in &groups {
            let camera_part =
                weights[o] * (forms.next().unwrap_or(0.0) + forms.next().unwrap_or(0.0));
            exact_redundancy.push(redundancy[o] - camera_part);
            redundancy_errors.push(camera_part);
        }
        let mut point_errors = Vec::new();
        for &i in &points {
            let vi = &self.vinv_buffer[i];
            for c in 0..3 {
                let exact = vi[c * 4] + forms.next().unwrap_or(0.0);
                point_errors.push(1.0 - (vi[c * 4] / exact).sqrt());
            }
        }
        let mut control_errors = Vec::with_capacity(control.len());
        for &c in &control {
            let w = weights[n_obs + c];
            let camera_part: f64 = control_axes(self.problem.control[c].z)
                .iter()
                .map(|_| forms.next().unwrap_or(0.0))
                .sum();
            control_errors.push(w * camera_part);
        }
        let mut image_errors = Vec::new();
        for &f in &images {
            for a in (0..B).filter(|&a| !self.held[f][a]) {
                let exact = forms.next().unwrap_or(f64::NAN);
                image_errors.push(1.0 - (images_q[f][a][a] / exact).sqrt());
            }
        }
        Ok(Approximation {
            groups,
            exact_redundancy,
            redundancy_error: ErrorSummary::of(&redundancy_errors),
            control_groups: control.iter().map(|&c| n_obs + c).collect(),
            control_redundancy_error: ErrorSummary::of(&control_errors),
            point_sd_error: ErrorSummary::of(&point_errors),
            image_sd_error: ErrorSummary::of(&image_errors),
            redundancy_exact_sum: f64::NAN,
            redundancy_overstatement_total: f64::NAN,
        })
    }

    /// The reduced row t = a_c - W V^-1 a_p (and a_g - Hgp V^-1 a_p for the shared
    /// parameters) of a row with point part `jp` on the point of slot `slot`, and camera part
    /// row `row` of the slot `own` (None: no camera part). a^T N^-1 a = a_p^T V^-1 a_p +
    /// t^T Sfull^-1 t.
    #[allow(clippy::too_many_arguments)]
    fn reduced_row(
        &self,
        weights: &[f64],
        evals: &[Eval<B>],
        shared: &SharedRows,
        own: Option<(usize, usize)>,
        slot: usize,
        jp: [f64; 3],
    ) -> ReducedRow {
        let point = self.problem.observations[self.slot_obs[slot] as usize].point as usize;
        let (s0, s1) = self.point_slots[point];
        let mut images = Vec::with_capacity((s1 - s0) * B);
        for s in s0..s1 {
            let image = self.problem.observations[self.slot_obs[s] as usize].image as usize;
            let Some(f) = self.free[image] else { continue };
            let (f, y) = (f as usize, &self.wy_buffer[s].1);
            for a in (0..B).filter(|&a| !self.held[f][a]) {
                let mut value = -(y[a][0] * jp[0] + y[a][1] * jp[1] + y[a][2] * jp[2]);
                if let Some((own, row)) = own {
                    if own == s {
                        value += evals[s].jc[row][a];
                    }
                }
                images.push((f * B + a, value));
            }
        }
        let mut tg = vec![0.0; self.n_shared];
        if self.n_shared > 0 {
            // Hgp V^-1 a_p, then a_g.
            let mut hgp = vec![[0.0; 3]; self.n_shared];
            for s in s0..s1 {
                let (sh, e) = (shared.row(s), &evals[s]);
                let w = weights[self.slot_obs[s] as usize];
                for r in 0..2 {
                    for a in 0..sh.count {
                        for c in 0..3 {
                            hgp[sh.start + a][c] += w * sh.d[r][a] * e.jp[r][c];
                        }
                    }
                }
            }
            let g = times3(&self.vinv_buffer[point], &jp);
            for (t, h) in tg.iter_mut().zip(&hgp) {
                *t = -(h[0] * g[0] + h[1] * g[1] + h[2] * g[2]);
            }
            if let Some((own, row)) = own {
                let sh = shared.row(own);
                for a in 0..sh.count {
                    tg[sh.start + a] += sh.d[row][a];
                }
            }
        }
        ReducedRow { images, shared: tg }
    }

    /// t^T Sfull^-1 t for each reduced row: with the border, Sfull^-1 = [S^-1 + Z M^-1 Z^T,
    /// -Z M^-1; -M^-1 Z^T, M^-1], so t^T Sfull^-1 t = tc^T S^-1 tc + d^T M^-1 d with
    /// d = Z^T tc - tg.
    fn reduced_forms(&mut self, rows: &[ReducedRow]) -> Result<Vec<f64>, ModelFailure> {
        let rhs: Vec<SparseVector> = rows.iter().map(|r| r.images.clone()).collect();
        let mut forms = self
            .solver
            .quadratic_forms(&self.block_buffer, &rhs)
            .map_err(|_| ModelFailure {
                kind: Status::Singular,
                message: "the reduced normal equations are singular: no precision without a datum"
                    .to_string(),
            })?;
        let k_all = self.n_shared;
        if k_all > 0 {
            let Some(solution) = &self.border_solution else {
                return Err(ModelFailure {
                    kind: Status::Singular,
                    message: "no bordered solve to take the cofactors from".to_string(),
                });
            };
            for (form, row) in forms.iter_mut().zip(rows) {
                let d: Vec<f64> = (0..k_all)
                    .map(|a| {
                        row.images
                            .iter()
                            .map(|&(i, v)| solution.z[a][i] * v)
                            .sum::<f64>()
                            - row.shared[a]
                    })
                    .collect();
                *form += (0..k_all)
                    .map(|a| {
                        d[a] * (0..k_all)
                            .map(|b| solution.m_inv[a * k_all + b] * d[b])
                            .sum::<f64>()
                    })
                    .sum::<f64>();
            }
        }
        Ok(forms)
    }
}

/// The coordinates a control group observes: Z, or X and Y.
fn control_axes(z: bool) -> &'static [usize] {
    if z {
        &[2]
    } else {
        &[0, 1]
    }
}

fn norm3(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}
