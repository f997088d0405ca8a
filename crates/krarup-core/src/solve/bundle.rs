//! The bundle adjustment model: collinearity observations of the frame camera, control on the
//! object points, object points eliminated by the Schur complement.

use std::time::Instant;

use rayon::prelude::*;

use super::reduced::{BlockPattern, ReducedSolver, B};
use super::small::inverse_spd3;
use crate::problem::Block;
use crate::robust::{
    GroupInfo, GroupKind, LinearSolver, Model, ModelFailure, Options, Status, StepReport,
};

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
}

#[derive(Clone, Copy)]
struct ControlGroup {
    control: usize,
    point: usize,
    /// 0: XY, 1: Z.
    z: bool,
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

#[derive(Clone, Copy, Default)]
struct Eval {
    v: [f64; 2],
    jc: [[f64; 6]; 2],
    jp: [[f64; 3]; 2],
}

/// The bundle adjustment of a [`Block`], ready for the schedule.
pub struct BundleModel {
    block: Block,
    groups: Vec<GroupInfo>,
    control_groups: Vec<ControlGroup>,
    /// Reduced-system index of each image (None: fixed).
    free: Vec<Option<u32>>,
    /// Observations in slot order (sorted by point); slot s holds observation `slot_obs[s]`.
    slot_obs: Vec<u32>,
    /// Slots of each point (contiguous).
    point_slots: Vec<(usize, usize)>,
    /// Slots of each free image.
    image_slots: Lists,
    /// Control groups of each point (indices into `control_groups`).
    point_control: Lists,
    /// Slot pairs of each block of the reduced system.
    block_pairs: Lists,
    pair_slots: Vec<(u32, u32)>,
    solver: ReducedSolver,
    rays: Vec<usize>,
    active: Vec<bool>,
    length_scale: f64,
    resolve_bound: f64,
    max_retries: usize,
    control_offsets: Vec<usize>,
    timings: Timings,
}

impl BundleModel {
    /// Prepare the adjustment of `block` (check its geometry with [`Block::check_geometry`] first).
    pub fn new(block: Block, options: &Options) -> Result<Self, String> {
        let linear_solver = options.linear_solver;
        let rays = block.rays();
        let active: Vec<bool> = rays.iter().map(|&r| r > 0).collect();
        let mut groups: Vec<GroupInfo> = block
            .observations
            .iter()
            .map(|o| GroupInfo {
                kind: GroupKind::Image,
                components: 2,
                ap: (block.sigma_ref / o.sigma).powi(2),
                rays: rays[o.point.0 as usize],
            })
            .collect();
        let mut control_groups = Vec::new();
        for (ci, c) in block.control.iter().enumerate() {
            let point = c.point.0 as usize;
            if c.check || !active[point] {
                continue;
            }
            if let Some(s) = c.sigma_xy {
                control_groups.push(ControlGroup {
                    control: ci,
                    point,
                    z: false,
                });
                groups.push(GroupInfo {
                    kind: GroupKind::ControlXy,
                    components: 2,
                    ap: (block.sigma_ref / s).powi(2),
                    rays: 0,
                });
            }
            if let Some(s) = c.sigma_z {
                control_groups.push(ControlGroup {
                    control: ci,
                    point,
                    z: true,
                });
                groups.push(GroupInfo {
                    kind: GroupKind::ControlZ,
                    components: 1,
                    ap: (block.sigma_ref / s).powi(2),
                    rays: 0,
                });
            }
        }
        let mut next = 0u32;
        let free: Vec<Option<u32>> = block
            .images
            .iter()
            .map(|im| {
                (!im.fixed).then(|| {
                    next += 1;
                    next - 1
                })
            })
            .collect();
        let n_free = next as usize;
        let n_points = block.points.len();
        let by_point = Lists::build(
            n_points,
            block
                .observations
                .iter()
                .enumerate()
                .map(|(k, o)| (o.point.0 as usize, k as u32)),
        );
        let slot_obs = by_point.items.clone();
        let point_slots: Vec<(usize, usize)> = (0..n_points)
            .map(|i| (by_point.ptr[i], by_point.ptr[i + 1]))
            .collect();
        let image_of_slot = |s: usize| block.observations[slot_obs[s] as usize].image.0 as usize;
        let image_slots = Lists::build(
            n_free,
            (0..slot_obs.len())
                .filter_map(|s| free[image_of_slot(s)].map(|f| (f as usize, s as u32))),
        );
        let point_control = Lists::build(
            n_points,
            control_groups
                .iter()
                .enumerate()
                .map(|(k, c)| (c.point, k as u32)),
        );

        // Pairs of slots of one point in two free images: they make the blocks of the reduced system.
        let mut pairs: Vec<(u32, u32, u32, u32)> = Vec::new(); // (col, row, slot_row, slot_col)
        for &(start, end) in &point_slots {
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
        pairs.sort_unstable();
        // Every image needs its diagonal block even without observations (it is then singular).
        let mut col_ptr = vec![0usize; n_free + 1];
        let mut rows = Vec::new();
        let mut block_of_pair = Vec::with_capacity(pairs.len());
        let mut k = 0;
        for j in 0..n_free as u32 {
            let mut last_row = None;
            while k < pairs.len() && pairs[k].0 == j {
                if last_row != Some(pairs[k].1) {
                    rows.push(pairs[k].1 as usize);
                    last_row = Some(pairs[k].1);
                }
                block_of_pair.push(rows.len() - 1);
                k += 1;
            }
            if last_row != Some(j) {
                rows.push(j as usize);
            }
            col_ptr[j as usize + 1] = rows.len();
        }
        let block_pairs = Lists::build(
            rows.len(),
            block_of_pair
                .iter()
                .enumerate()
                .map(|(p, &b)| (b, p as u32)),
        );
        let pair_slots: Vec<(u32, u32)> = pairs.iter().map(|p| (p.2, p.3)).collect();
        let pattern = BlockPattern {
            n: n_free,
            col_ptr,
            rows,
        };
        let sparse = match linear_solver {
            LinearSolver::Dense => false,
            LinearSolver::Sparse => true,
            LinearSolver::Auto => {
                n_free > 100
                    && (pattern.rows.len() as f64) < 0.3 * (n_free * (n_free + 1) / 2) as f64
            }
        };
        let solver = ReducedSolver::new(pattern, sparse)?;
        let length_scale = block.length_scale();
        let mut control_offsets = Vec::with_capacity(control_groups.len());
        let mut at = 2 * block.observations.len();
        for c in &control_groups {
            control_offsets.push(at);
            at += if c.z { 1 } else { 2 };
        }
        Ok(BundleModel {
            block,
            groups,
            control_groups,
            free,
            slot_obs,
            point_slots,
            image_slots,
            point_control,
            block_pairs,
            pair_slots,
            solver,
            rays,
            active,
            length_scale,
            resolve_bound: options.sigma0_min_weight,
            max_retries: options.max_damping_retries,
            control_offsets,
            timings: Timings::default(),
        })
    }

    /// The block with the current estimate.
    pub fn block(&self) -> &Block {
        &self.block
    }

    /// Consume the model, returning the block with the adjusted values.
    pub fn into_block(self) -> Block {
        self.block
    }

    /// Image observations per point.
    pub fn rays(&self) -> &[usize] {
        &self.rays
    }

    /// Time spent so far.
    pub fn timings(&self) -> Timings {
        self.timings
    }

    /// Whether the reduced system is solved by the sparse Cholesky.
    pub fn is_sparse(&self) -> bool {
        self.solver.is_sparse()
    }

    /// For each control group (after the image groups): (control index, is height).
    pub fn control_group_sources(&self) -> Vec<(usize, bool)> {
        self.control_groups
            .iter()
            .map(|c| (c.control, c.z))
            .collect()
    }

    fn evaluate_slots(&self, orientations: &[[f64; 6]], points: &[[f64; 3]]) -> Vec<Eval> {
        let b = &self.block;
        self.slot_obs
            .par_iter()
            .map(|&k| {
                let o = &b.observations[k as usize];
                let im = &b.images[o.image.0 as usize];
                let cam = &b.cameras[im.camera.0 as usize].model;
                let pr = cam.project_with_jacobians(
                    &orientations[o.image.0 as usize],
                    &points[o.point.0 as usize],
                );
                Eval {
                    v: [o.xy[0] - pr.xy[0], o.xy[1] - pr.xy[1]],
                    jc: pr.d_orientation,
                    jp: pr.d_point,
                }
            })
            .collect()
    }

    fn residuals_at(&self, orientations: &[[f64; 6]], points: &[[f64; 3]], out: &mut [f64]) {
        let b = &self.block;
        let n_obs = b.observations.len();
        out[..2 * n_obs]
            .par_chunks_mut(2)
            .zip(b.observations.par_iter())
            .for_each(|(v, o)| {
                let im = &b.images[o.image.0 as usize];
                let cam = &b.cameras[im.camera.0 as usize].model;
                let xy = cam.project(
                    &orientations[o.image.0 as usize],
                    &points[o.point.0 as usize],
                );
                v[0] = o.xy[0] - xy[0];
                v[1] = o.xy[1] - xy[1];
            });
        let mut at = 2 * n_obs;
        for c in &self.control_groups {
            let given = &b.control[c.control].xyz;
            let x = &points[c.point];
            if c.z {
                out[at] = given[2] - x[2];
                at += 1;
            } else {
                out[at] = given[0] - x[0];
                out[at + 1] = given[1] - x[1];
                at += 2;
            }
        }
    }

    fn weighted_ss(&self, weights: &[f64], v: &[f64]) -> f64 {
        let mut at = 0;
        let mut sum = 0.0;
        for (g, w) in self.groups.iter().zip(weights) {
            let ss: f64 = v[at..at + g.components].iter().map(|x| x * x).sum();
            sum += w * ss;
            at += g.components;
        }
        sum
    }

    /// One linear solve with damping `lambda`: returns the corrections (images, points).
    fn solve_corrections(
        &mut self,
        evals: &[Eval],
        weights: &[f64],
        v: &[f64],
        lambda: f64,
    ) -> Result<(Vec<[f64; 6]>, Vec<[f64; 3]>), ModelFailure> {
        let t0 = Instant::now();
        let n_obs = self.block.observations.len();
        let slot_weight = |s: usize| weights[self.slot_obs[s] as usize];
        // Point blocks V, right-hand sides b_p, and V^-1.
        let point_blocks: Vec<Result<([f64; 9], [f64; 3]), usize>> = (0..self.block.points.len())
            .into_par_iter()
            .map(|i| {
                if !self.active[i] {
                    return Ok(([0.0; 9], [0.0; 3]));
                }
                let (s0, s1) = self.point_slots[i];
                let mut m = [0.0; 9];
                let mut bp = [0.0; 3];
                for s in s0..s1 {
                    let (e, w) = (&evals[s], slot_weight(s));
                    for r in 0..2 {
                        for a in 0..3 {
                            bp[a] += w * e.jp[r][a] * e.v[r];
                            for c in 0..3 {
                                m[a * 3 + c] += w * e.jp[r][a] * e.jp[r][c];
                            }
                        }
                    }
                }
                for &cg in self.point_control.get(i) {
                    let c = &self.control_groups[cg as usize];
                    let g = n_obs + cg as usize;
                    let at = self.control_offsets[cg as usize];
                    let w = weights[g];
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
                for a in 0..3 {
                    m[a * 4] *= 1.0 + lambda;
                }
                inverse_spd3(&m).map(|inv| (inv, bp)).ok_or(i)
            })
            .collect();
        let mut vinv = Vec::with_capacity(point_blocks.len());
        let mut bpt = Vec::with_capacity(point_blocks.len());
        for (i, r) in point_blocks.into_iter().enumerate() {
            match r {
                Ok((m, b)) => {
                    vinv.push(m);
                    bpt.push(b);
                }
                Err(_) => {
                    return Err(ModelFailure {
                        kind: Status::Singular,
                        message: format!("the normal equations of point '{}' are singular (its rays and control do not fix it)", self.block.points[i].name),
                    })
                }
            }
        }
        // Per slot: W = w Jc^T Jp (6x3) and Y = W V^-1.
        let point_of_slot =
            |s: usize| self.block.observations[self.slot_obs[s] as usize].point.0 as usize;
        let wy: Vec<([f64; 18], [f64; 18])> = (0..self.slot_obs.len())
            .into_par_iter()
            .map(|s| {
                let (e, w) = (&evals[s], slot_weight(s));
                let mut wm = [0.0; 18];
                for a in 0..6 {
                    for c in 0..3 {
                        wm[a * 3 + c] = w * (e.jc[0][a] * e.jp[0][c] + e.jc[1][a] * e.jp[1][c]);
                    }
                }
                let vi = &vinv[point_of_slot(s)];
                let mut y = [0.0; 18];
                for a in 0..6 {
                    for c in 0..3 {
                        y[a * 3 + c] = wm[a * 3] * vi[c]
                            + wm[a * 3 + 1] * vi[3 + c]
                            + wm[a * 3 + 2] * vi[6 + c];
                    }
                }
                (wm, y)
            })
            .collect();
        // Reduced blocks S_ij = U_ij - sum Y_a W_b^T.
        let pattern = self.solver.pattern();
        let n_blocks = pattern.rows.len();
        let diag_of: Vec<bool> = (0..pattern.n)
            .flat_map(|j| {
                (pattern.col_ptr[j]..pattern.col_ptr[j + 1])
                    .map(move |k| k + 1 == pattern.col_ptr[j + 1])
            })
            .collect();
        let blocks: Vec<[f64; 36]> = (0..n_blocks)
            .into_par_iter()
            .map(|k| {
                let mut s = [0.0; 36];
                let mut u = [0.0; 36];
                for &p in self.block_pairs.get(k) {
                    let (a, b) = self.pair_slots[p as usize];
                    let (a, b) = (a as usize, b as usize);
                    let ya = &wy[a].1;
                    let wb = &wy[b].0;
                    for r in 0..6 {
                        for c in 0..6 {
                            s[r * 6 + c] -= ya[r * 3] * wb[c * 3]
                                + ya[r * 3 + 1] * wb[c * 3 + 1]
                                + ya[r * 3 + 2] * wb[c * 3 + 2];
                        }
                    }
                    if a == b {
                        let (e, w) = (&evals[a], slot_weight(a));
                        for r in 0..6 {
                            for c in 0..6 {
                                u[r * 6 + c] +=
                                    w * (e.jc[0][r] * e.jc[0][c] + e.jc[1][r] * e.jc[1][c]);
                            }
                        }
                    }
                }
                if diag_of[k] {
                    for r in 0..6 {
                        u[r * 7] *= 1.0 + lambda;
                    }
                    for (x, y) in s.iter_mut().zip(u.iter()) {
                        *x += y;
                    }
                }
                s
            })
            .collect();
        let rhs: Vec<f64> = (0..pattern.n)
            .into_par_iter()
            .flat_map_iter(|j| {
                let mut g = [0.0; 6];
                for &s in self.image_slots.get(j) {
                    let s = s as usize;
                    let (e, w) = (&evals[s], slot_weight(s));
                    let y = &wy[s].1;
                    let bp = &bpt[point_of_slot(s)];
                    for (a, ga) in g.iter_mut().enumerate() {
                        *ga += w * (e.jc[0][a] * e.v[0] + e.jc[1][a] * e.v[1])
                            - (y[a * 3] * bp[0] + y[a * 3 + 1] * bp[1] + y[a * 3 + 2] * bp[2]);
                    }
                }
                g
            })
            .collect();
        let t1 = Instant::now();
        let x = self.solver.solve(&blocks, &rhs).map_err(|e| {
            let which = e.index.map(|i| {
                let f = i / B;
                let image = self.free.iter().position(|&x| x == Some(f as u32)).unwrap_or(0);
                format!(" (at the orientation of image '{}')", self.block.images[image].name)
            });
            ModelFailure {
                kind: Status::Singular,
                message: format!("the reduced normal equations are singular{}: the datum or the geometry is insufficient", which.unwrap_or_default()),
            }
        })?;
        let t2 = Instant::now();
        let dc: Vec<[f64; 6]> = self
            .free
            .iter()
            .map(|f| match f {
                Some(f) => {
                    let f = *f as usize;
                    [
                        x[f * 6],
                        x[f * 6 + 1],
                        x[f * 6 + 2],
                        x[f * 6 + 3],
                        x[f * 6 + 4],
                        x[f * 6 + 5],
                    ]
                }
                None => [0.0; 6],
            })
            .collect();
        let dp: Vec<[f64; 3]> = (0..self.block.points.len())
            .into_par_iter()
            .map(|i| {
                if !self.active[i] {
                    return [0.0; 3];
                }
                let mut r = bpt[i];
                let (s0, s1) = self.point_slots[i];
                for (s, pair) in wy.iter().enumerate().take(s1).skip(s0) {
                    let image = self.block.observations[self.slot_obs[s] as usize].image.0 as usize;
                    if self.free[image].is_none() {
                        continue;
                    }
                    let d = &dc[image];
                    let w = &pair.0;
                    for (c, rc) in r.iter_mut().enumerate() {
                        *rc -= (0..6).map(|a| w[a * 3 + c] * d[a]).sum::<f64>();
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
        let t3 = Instant::now();
        self.timings.schur += (t1 - t0).as_secs_f64() + (t3 - t2).as_secs_f64();
        self.timings.factorization += (t2 - t1).as_secs_f64();
        self.timings.solves += 1;
        Ok((dc, dp))
    }
}

impl Model for BundleModel {
    fn groups(&self) -> &[GroupInfo] {
        &self.groups
    }

    fn sigma_ref(&self) -> f64 {
        self.block.sigma_ref
    }

    fn free_unknowns(&self) -> usize {
        6 * self.solver.pattern().n + 3 * self.active.iter().filter(|&&a| a).count()
    }

    fn length_scale(&self) -> f64 {
        self.length_scale
    }

    fn residuals(&self, out: &mut [f64]) {
        let orientations: Vec<[f64; 6]> =
            self.block.images.iter().map(|im| im.orientation).collect();
        let points: Vec<[f64; 3]> = self.block.points.iter().map(|p| p.xyz).collect();
        self.residuals_at(&orientations, &points, out);
    }

    fn step(
        &mut self,
        weights: &[f64],
        p: &[f64],
        residuals: &mut [f64],
    ) -> Result<StepReport, ModelFailure> {
        let t0 = Instant::now();
        let orientations: Vec<[f64; 6]> =
            self.block.images.iter().map(|im| im.orientation).collect();
        let points: Vec<[f64; 3]> = self.block.points.iter().map(|p| p.xyz).collect();
        let evals = self.evaluate_slots(&orientations, &points);
        self.residuals_at(&orientations, &points, residuals);
        self.timings.evaluation += t0.elapsed().as_secs_f64();
        let before = self.weighted_ss(weights, residuals);
        let resolved = self.resolved(p);
        let mut lambda = 0.0;
        let mut trial = vec![0.0; residuals.len()];
        for attempt in 0..=self.max_retries {
            let (dc, dp) = self.solve_corrections(&evals, weights, residuals, lambda)?;
            let new_o: Vec<[f64; 6]> = orientations
                .iter()
                .zip(&dc)
                .map(|(o, d)| std::array::from_fn(|k| o[k] + d[k]))
                .collect();
            let new_p: Vec<[f64; 3]> = points
                .iter()
                .zip(&dp)
                .map(|(x, d)| std::array::from_fn(|k| x[k] + d[k]))
                .collect();
            let t = Instant::now();
            self.residuals_at(&new_o, &new_p, &mut trial);
            self.timings.evaluation += t.elapsed().as_secs_f64();
            let after = self.weighted_ss(weights, &trial);
            if after.is_finite() && after <= before * (1.0 + 1e-10) + f64::MIN_POSITIVE {
                let max_correction = dp
                    .iter()
                    .zip(&resolved)
                    .filter(|(_, &r)| r)
                    .map(|(d, _)| d[0].abs().max(d[1].abs()).max(d[2].abs()))
                    .fold(0.0, f64::max);
                for (im, o) in self.block.images.iter_mut().zip(new_o) {
                    im.orientation = o;
                }
                for (pt, x) in self.block.points.iter_mut().zip(new_p) {
                    pt.xyz = x;
                }
                residuals.copy_from_slice(&trial);
                return Ok(StepReport {
                    max_correction,
                    damped: attempt > 0,
                });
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

    fn resolved(&self, p: &[f64]) -> Vec<bool> {
        let n_obs = self.block.observations.len();
        let bound = self.resolve_bound;
        (0..self.block.points.len())
            .map(|i| {
                let (s0, s1) = self.point_slots[i];
                let images = (s0..s1)
                    .filter(|&s| p[self.slot_obs[s] as usize] >= bound)
                    .count();
                let (mut xy, mut z) = (false, false);
                for &cg in self.point_control.get(i) {
                    if p[n_obs + cg as usize] >= bound {
                        if self.control_groups[cg as usize].z {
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
}
