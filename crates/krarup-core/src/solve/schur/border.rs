//! Parameters shared between images (the free camera parameters of self-calibration) as a
//! border of the reduced system: with the points eliminated,
//! [S Scg; Sgc Sgg] [dc; dg] = [rc; rg] is solved with one factorisation of S (K + 1
//! right-hand sides) and a dense K x K system M = Sgg - Sgc S^-1 Scg.

use faer::linalg::solvers::{DenseSolveCore, Solve};
use faer::{Mat, Side};
use rayon::prelude::*;

use super::super::reduced::{NotPositiveDefinite, ReducedSolver};
use super::{Eval, Projector, SchurModel};

/// The most shared parameters one observation depends on.
pub const MAX_SHARED: usize = crate::geometry::PARAMETERS;

/// The shared parameters an observation depends on (`start..start + count`) and the Jacobian
/// of its two image coordinates with respect to them.
#[derive(Debug, Clone, Copy)]
pub struct SharedJacobian {
    /// First shared index.
    pub start: usize,
    /// Number of shared parameters (contiguous).
    pub count: usize,
    /// d(x, y) / d(shared); the first `count` columns are used.
    pub d: [[f64; MAX_SHARED]; 2],
}

impl SharedJacobian {
    /// No shared parameters.
    pub const NONE: SharedJacobian = SharedJacobian {
        start: 0,
        count: 0,
        d: [[0.0; MAX_SHARED]; 2],
    };
}

/// Every slot's shared Jacobian, with as many columns as the widest camera has: a record of
/// [`MAX_SHARED`] columns (368 bytes) would be written by each evaluation and read whole by
/// every pass over the slots, while a COLMAP camera has at most 8 parameters.
#[derive(Debug, Clone, Default)]
pub struct SharedRows {
    width: usize,
    start: Vec<u32>,
    count: Vec<u32>,
    /// Per slot the row of x, then the row of y, `width` values each.
    d: Vec<f64>,
}

/// One slot's shared Jacobian, borrowed from [`SharedRows`]: `d[row]` has `count` values.
#[derive(Debug, Clone, Copy)]
pub struct SharedRow<'a> {
    /// First shared index.
    pub start: usize,
    /// Number of shared parameters (contiguous).
    pub count: usize,
    /// d(x, y) / d(shared).
    pub d: [&'a [f64]; 2],
}

impl SharedRows {
    /// Slot `s`'s shared Jacobian, `None` past the end (and always without shared parameters).
    #[inline(always)]
    pub fn get(&self, s: usize) -> Option<SharedRow<'_>> {
        let (&start, &count) = (self.start.get(s)?, self.count.get(s)?);
        let (w, c) = (self.width, count as usize);
        let d = &self.d[2 * w * s..2 * w * (s + 1)];
        Some(SharedRow {
            start: start as usize,
            count: c,
            d: [&d[..c], &d[w..w + c]],
        })
    }

    /// Slot `s`'s shared Jacobian; `s` must be a slot.
    #[inline(always)]
    pub fn row(&self, s: usize) -> SharedRow<'_> {
        self.get(s).expect("a slot of the shared Jacobians")
    }

    /// The shared Jacobians of slots `range`.
    pub fn rows(&self, range: std::ops::Range<usize>) -> impl Iterator<Item = SharedRow<'_>> {
        range.map(|s| self.row(s))
    }

    /// One slot per item of `along`, `width` columns each, filled in parallel by
    /// `fill(slot, item)`, which may also write its item (the slot's other Jacobians). A
    /// Jacobian wider than `width` would be a projector's error; it is cut to `width` rather
    /// than read past.
    pub fn fill_along<T: Send>(
        &mut self,
        width: usize,
        along: &mut [T],
        fill: impl Fn(usize, &mut T) -> SharedJacobian + Sync + Send,
    ) {
        let (n, width) = (along.len(), width.clamp(1, MAX_SHARED));
        self.width = width;
        self.start.resize(n, 0);
        self.count.resize(n, 0);
        self.d.resize(2 * width * n, 0.0);
        self.start
            .par_iter_mut()
            .zip(self.count.par_iter_mut())
            .zip(self.d.par_chunks_mut(2 * width))
            .zip(along.par_iter_mut())
            .enumerate()
            .for_each(|(s, (((start, count), d), item))| {
                let j = fill(s, item);
                debug_assert!(j.count <= width, "shared Jacobian wider than its store");
                let c = j.count.min(width);
                (*start, *count) = (j.start as u32, c as u32);
                let (d0, d1) = d.split_at_mut(width);
                d0[..c].copy_from_slice(&j.d[0][..c]);
                d1[..c].copy_from_slice(&j.d[1][..c]);
            });
    }

    /// No slots (no shared parameters).
    pub fn clear(&mut self) {
        self.start.clear();
        self.count.clear();
        self.d.clear();
    }
}

/// Which parameters of each camera are shared unknowns: per camera its free parameter
/// indices (into the camera's own parameter list) and its first shared index.
#[derive(Debug, Clone, Default)]
pub struct SharedLayout {
    free: Vec<(Vec<usize>, usize)>,
}

impl SharedLayout {
    /// The layout of cameras with these free parameters, camera after camera.
    pub fn new(free_per_camera: Vec<Vec<usize>>) -> Self {
        let mut next = 0;
        let free = free_per_camera
            .into_iter()
            .map(|f| {
                let start = next;
                next += f.len();
                (f, start)
            })
            .collect();
        SharedLayout { free }
    }

    /// Number of shared parameters.
    pub fn count(&self) -> usize {
        self.free.iter().map(|(f, _)| f.len()).sum()
    }

    /// `camera.parameter` names, from the cameras' names and a parameter namer.
    pub fn names(
        &self,
        cameras: &[String],
        parameter: impl Fn(usize, usize) -> String,
    ) -> Vec<String> {
        let mut out = Vec::with_capacity(self.count());
        for (c, ((f, _), name)) in self.free.iter().zip(cameras).enumerate() {
            out.extend(f.iter().map(|&k| format!("{name}.{}", parameter(c, k))));
        }
        out
    }

    /// The shared values, read from each camera's parameters.
    pub fn values<'a>(&self, cameras: impl Iterator<Item = &'a [f64]>) -> Vec<f64> {
        self.free
            .iter()
            .zip(cameras)
            .flat_map(|((f, _), values)| f.iter().map(move |&k| values[k]))
            .collect()
    }

    /// Write the shared values into each camera's parameters.
    pub fn set<'a>(&self, values: &[f64], cameras: impl Iterator<Item = &'a mut [f64]>) {
        for ((f, start), params) in self.free.iter().zip(cameras) {
            for (a, &k) in f.iter().enumerate() {
                params[k] = values[start + a];
            }
        }
    }

    /// The shared Jacobian of an observation through `camera`, from its Jacobian with
    /// respect to all of that camera's parameters (`full` rows x and y).
    pub fn jacobian(&self, camera: usize, full: [&[f64]; 2]) -> SharedJacobian {
        let (free, start) = &self.free[camera];
        let mut out = SharedJacobian {
            start: *start,
            count: free.len(),
            ..SharedJacobian::NONE
        };
        for (a, &k) in free.iter().enumerate() {
            out.d[0][a] = full[0][k];
            out.d[1][a] = full[1][k];
        }
        out
    }

    /// The most shared parameters of one camera (the columns of a shared Jacobian).
    pub fn width(&self) -> usize {
        self.free.iter().map(|(f, _)| f.len()).max().unwrap_or(0)
    }

    /// Whether `camera` has free parameters.
    pub fn is_free(&self, camera: usize) -> bool {
        !self.free[camera].0.is_empty()
    }
}

/// An a priori value of a shared parameter, a weighted observation of it (one group).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SharedPrior {
    /// Index of the shared parameter.
    pub index: usize,
    /// The a priori value.
    pub value: f64,
    /// A priori weight of the group.
    pub ap: f64,
}

/// The border after the points are eliminated.
pub(super) struct BorderSystem {
    /// Scg, one column (length: reduced unknowns) per shared parameter.
    scg: Vec<Vec<f64>>,
    /// Sgg (damped), K x K row-major.
    sgg: Vec<f64>,
    /// Reduced right-hand side of the shared parameters.
    rg: Vec<f64>,
    /// Gradient of the shared parameters (for the predicted decrease).
    pub bg: Vec<f64>,
    /// Undamped diagonal of Hgg.
    pub hdiag: Vec<f64>,
}

/// What the cofactors need from the last bordered solve.
pub(super) struct BorderSolution {
    /// Z = S^-1 Scg, one column per shared parameter.
    pub z: Vec<Vec<f64>>,
    /// M^-1 = the cofactor block of the shared parameters, K x K row-major.
    pub m_inv: Vec<f64>,
}

impl BorderSystem {
    /// A held image parameter: its row of Scg is zero.
    pub fn hold(&mut self, index: usize) {
        for column in &mut self.scg {
            column[index] = 0.0;
        }
    }
}

type SlotProducts<const B: usize> = [([[f64; B]; 3], [[f64; 3]; B])];

impl<const B: usize, P: Projector<B>> SchurModel<B, P> {
    /// The shared Jacobian of every slot.
    pub(super) fn evaluate_shared(&self, params: &[[f64; B]], points: &[[f64; 3]]) -> SharedRows {
        let mut shared = SharedRows::default();
        if self.n_shared == 0 {
            return shared;
        }
        let frames = self.frames(params);
        let mut slots = vec![(); self.slot_obs.len()];
        shared.fill_along(self.projector.shared_width(), &mut slots, |s, _| {
            let image = self.slot_observed[s].0 as usize;
            self.projector.shared_jacobian_in(
                &frames[image],
                image,
                &params[image],
                &points[self.slot_point[s] as usize],
            )
        });
        shared
    }

    /// Hgg, Hcg and Hpg accumulated, the points eliminated; in fixed chunks of points, added in
    /// chunk order.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn border_system(
        &self,
        evals: &[Eval<B>],
        shared: &SharedRows,
        weights: &[f64],
        v: &[f64],
        lambda: f64,
        vinv: &[[f64; 9]],
        bpt: &[[f64; 3]],
        wy: &SlotProducts<B>,
    ) -> BorderSystem {
        let k_all = self.n_shared;
        let n_red = self.solver.pattern().n * B;
        let n_points = self.problem.points.len();
        // Fixed chunks of points summed in order: the result does not depend on the threads.
        // Each chunk holds its own K x n Hcg, so their number is bounded by memory too.
        let by_memory = (BORDER_PART_BYTES / (8 * k_all * n_red.max(1)).max(1)).max(1);
        let n_chunks = n_points.div_ceil(BORDER_CHUNK_POINTS).clamp(1, by_memory);
        let chunk_len = n_points.div_ceil(n_chunks).max(1);
        let parts: Vec<BorderPart> = (0..n_chunks)
            .into_par_iter()
            .map(|c| {
                let mut part = BorderPart::new(k_all, n_red);
                let points = c * chunk_len..((c + 1) * chunk_len).min(n_points);
                self.border_chunk(points, evals, shared, weights, vinv, bpt, wy, &mut part);
                part
            })
            .collect();
        let mut total = BorderPart::new(k_all, n_red);
        for part in &parts {
            total.add(part);
        }
        let BorderPart {
            scg,
            mut hgg,
            corr,
            mut bg,
            rcorr,
        } = total;
        for (k, prior) in self.problem.shared_priors.iter().enumerate() {
            let g = self.prior_group(k);
            let w = weights[g];
            hgg[prior.index * k_all + prior.index] += w;
            bg[prior.index] += w * v[self.offset_of(g)];
        }
        let hdiag: Vec<f64> = (0..k_all).map(|a| hgg[a * k_all + a]).collect();
        let mut sgg = hgg;
        for a in 0..k_all {
            sgg[a * k_all + a] += lambda * hdiag[a];
        }
        for (x, c) in sgg.iter_mut().zip(&corr) {
            *x -= c;
        }
        let rg = bg.iter().zip(&rcorr).map(|(b, c)| b - c).collect();
        BorderSystem {
            scg,
            sgg,
            rg,
            bg,
            hdiag,
        }
    }
    /// The border's share of the points in `points`, added to `part`.
    #[allow(clippy::too_many_arguments)]
    fn border_chunk(
        &self,
        points: std::ops::Range<usize>,
        evals: &[Eval<B>],
        shared: &SharedRows,
        weights: &[f64],
        vinv: &[[f64; 9]],
        bpt: &[[f64; 3]],
        wy: &SlotProducts<B>,
        part: &mut BorderPart,
    ) {
        let k_all = self.n_shared;
        let BorderPart {
            scg,
            hgg,
            corr,
            bg,
            rcorr,
        } = part;
        let mut hpg = vec![[0.0; 3]; k_all];
        let mut touched: Vec<usize> = Vec::new();
        let mut mark = vec![false; k_all];
        for i in points {
            if !self.active[i] {
                continue;
            }
            let (s0, s1) = self.point_slots[i];
            // The point's slots as slices; a fixed image's u32::MAX in `slot_free` has no column.
            let free = &self.slot_free[s0..s1];
            let slots = evals[s0..s1]
                .iter()
                .zip(shared.rows(s0..s1))
                .zip(&self.slot_obs[s0..s1])
                .zip(free);
            for (((e, sh), &k), &f) in slots {
                let w = weights[k as usize];
                let column = (f != u32::MAX).then(|| f as usize * B..(f as usize + 1) * B);
                for row in 0..2 {
                    let d = &sh.d[row][..sh.count];
                    for (a, &da) in d.iter().enumerate() {
                        let ga = w * da;
                        let ia = sh.start + a;
                        bg[ia] += ga * e.v[row];
                        let h_row = &mut hgg[ia * k_all + sh.start..][..sh.count];
                        for (x, &db) in h_row.iter_mut().zip(d) {
                            *x += ga * db;
                        }
                        for c in 0..3 {
                            hpg[ia][c] += ga * e.jp[row][c];
                        }
                        if let Some(column) = column.clone() {
                            for (x, &j) in scg[ia][column].iter_mut().zip(&e.jc[row]) {
                                *x += ga * j;
                            }
                        }
                    }
                }
                for a in sh.start..sh.start + sh.count {
                    if !mark[a] {
                        mark[a] = true;
                        touched.push(a);
                    }
                }
            }
            touched.sort_unstable();
            let vi = &vinv[i];
            for &a in &touched {
                let h = hpg[a];
                // Yg = Hgp V^-1 (a row of K x 3).
                let t = [
                    h[0] * vi[0] + h[1] * vi[3] + h[2] * vi[6],
                    h[0] * vi[1] + h[1] * vi[4] + h[2] * vi[7],
                    h[0] * vi[2] + h[1] * vi[5] + h[2] * vi[8],
                ];
                rcorr[a] += t[0] * bpt[i][0] + t[1] * bpt[i][1] + t[2] * bpt[i][2];
                for &b in &touched {
                    let hb = hpg[b];
                    corr[a * k_all + b] += t[0] * hb[0] + t[1] * hb[1] + t[2] * hb[2];
                }
                let column = &mut scg[a];
                for (&f, (_, y)) in free.iter().zip(&wy[s0..s1]) {
                    if f == u32::MAX {
                        continue;
                    }
                    let col = &mut column[f as usize * B..(f as usize + 1) * B];
                    for (x, yr) in col.iter_mut().zip(y) {
                        *x -= yr[0] * h[0] + yr[1] * h[1] + yr[2] * h[2];
                    }
                }
            }
            for &a in &touched {
                hpg[a] = [0.0; 3];
                mark[a] = false;
            }
            touched.clear();
        }
    }
}

/// Points per chunk of the border sums, and the most memory all chunks' Hcg may take.
const BORDER_CHUNK_POINTS: usize = 1024;
const BORDER_PART_BYTES: usize = 256 << 20;

/// One chunk's share of the border: Hcg reduced (per shared parameter, a row over the reduced
/// unknowns), Hgg, the point correction of Hgg, bg and the point correction of bg.
struct BorderPart {
    scg: Vec<Vec<f64>>,
    hgg: Vec<f64>,
    corr: Vec<f64>,
    bg: Vec<f64>,
    rcorr: Vec<f64>,
}

impl BorderPart {
    fn new(k_all: usize, n_red: usize) -> Self {
        BorderPart {
            scg: vec![vec![0.0; n_red]; k_all],
            hgg: vec![0.0; k_all * k_all],
            corr: vec![0.0; k_all * k_all],
            bg: vec![0.0; k_all],
            rcorr: vec![0.0; k_all],
        }
    }

    fn add(&mut self, other: &BorderPart) {
        for (a, b) in self.scg.iter_mut().zip(&other.scg) {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
        let pairs = [
            (&mut self.hgg, &other.hgg),
            (&mut self.corr, &other.corr),
            (&mut self.bg, &other.bg),
            (&mut self.rcorr, &other.rcorr),
        ];
        for (a, b) in pairs {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
    }
}

/// Why the bordered system could not be solved.
pub(super) enum BorderFailure {
    /// The reduced system of the images.
    Reduced(NotPositiveDefinite),
    /// The system of the shared parameters (they are not determined).
    Shared,
}

/// Solve the bordered system: the corrections of the free images (flat) and of the shared
/// parameters, with Z and M^-1 for the cofactors.
pub(super) fn solve_bordered(
    solver: &mut ReducedSolver,
    blocks: &[f64],
    rhs: &[f64],
    border: &BorderSystem,
) -> Result<(Vec<f64>, Vec<f64>, BorderSolution), BorderFailure> {
    let k_all = border.rg.len();
    let mut columns: Vec<&[f64]> = vec![rhs];
    columns.extend(border.scg.iter().map(|c| c.as_slice()));
    let mut solved = solver
        .solve_many(blocks, &columns)
        .map_err(BorderFailure::Reduced)?;
    let x0 = solved.remove(0);
    let z = solved;
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
    let mut m = Mat::<f64>::zeros(k_all, k_all);
    let mut rhs_g = Mat::<f64>::zeros(k_all, 1);
    for a in 0..k_all {
        for b in 0..k_all {
            m[(a, b)] = border.sgg[a * k_all + b] - dot(&border.scg[a], &z[b]);
        }
        rhs_g[(a, 0)] = border.rg[a] - dot(&border.scg[a], &x0);
    }
    // Symmetrise against rounding before the Cholesky factorisation.
    for a in 0..k_all {
        for b in 0..a {
            let mean = 0.5 * (m[(a, b)] + m[(b, a)]);
            m[(a, b)] = mean;
            m[(b, a)] = mean;
        }
    }
    let llt = m.llt(Side::Lower).map_err(|_| BorderFailure::Shared)?;
    llt.solve_in_place(rhs_g.as_mut());
    let dg: Vec<f64> = (0..k_all).map(|a| rhs_g[(a, 0)]).collect();
    let mut dc = x0;
    for (b, zb) in z.iter().enumerate() {
        for (x, zi) in dc.iter_mut().zip(zb) {
            *x -= zi * dg[b];
        }
    }
    let inv = llt.inverse();
    let m_inv = (0..k_all * k_all)
        .map(|i| inv[(i / k_all, i % k_all)])
        .collect();
    Ok((dc, dg, BorderSolution { z, m_inv }))
}

#[cfg(test)]
mod tests {
    use super::{SharedJacobian, SharedRows};

    #[test]
    fn shared_rows_keep_each_slots_own_columns() {
        // Cameras of 0, 2 and 3 shared parameters in a store of width 3.
        let jacobian = |s: usize| {
            let mut j = SharedJacobian {
                start: 10 * s,
                count: s,
                ..SharedJacobian::NONE
            };
            for a in 0..s {
                j.d[0][a] = (s * 100 + a) as f64;
                j.d[1][a] = -((s * 100 + a) as f64);
            }
            j
        };
        let mut rows = SharedRows::default();
        let mut slots = vec![0usize; 4];
        rows.fill_along(3, &mut slots, |s, item| {
            *item = s + 1;
            jacobian(s)
        });
        assert_eq!(slots, [1, 2, 3, 4]);
        for s in 0..4 {
            let want = jacobian(s);
            let row = rows.get(s).unwrap();
            let count = s.min(3);
            assert_eq!((row.start, row.count), (want.start, count));
            assert_eq!(row.d[0], &want.d[0][..count]);
            assert_eq!(row.d[1], &want.d[1][..count]);
        }
        // The widest slot fills its record; past the end there is none.
        assert!(rows.get(4).is_none());
        rows.clear();
        assert!(rows.get(0).is_none());
    }
}
