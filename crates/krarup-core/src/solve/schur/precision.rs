//! Precision and reliability of the bundle, optional outputs (docs/precision.md): the cofactors
//! of the unknowns and the redundancy numbers, from the inverse of the reduced system on its
//! own sparsity pattern. With N = [U W; W^T V] and S = U - W V^-1 W^T:
//! Q_cc = S^-1, Q_cp = -S^-1 W V^-1, Q_pp = V^-1 + V^-1 W^T S^-1 W V^-1; each needs only the
//! blocks of S^-1 between images that share a point, which are the stored blocks of S.

use rayon::prelude::*;

use super::approximate::Approximation;
use super::{border, Eval, Projector, SchurModel, SharedRows};
use crate::robust::{GroupInfo, ModelFailure, Status};

/// Cofactors (inverse normal-equation blocks; times sigma0^2: covariances) and redundancy.
#[derive(Debug, Clone)]
pub struct Cofactors<const B: usize> {
    /// Q of each image's parameters, row-major; `None` for fixed images.
    pub images: Vec<Option<[[f64; B]; B]>>,
    /// Q of each object point (3 x 3 row-major); NaN for points not observed.
    pub points: Vec<[f64; 9]>,
    /// Q of the shared (camera) parameters, K x K row-major.
    pub shared: Vec<f64>,
    /// Per group: the sum over its components of diag(Q_vv P).
    pub redundancy: Vec<f64>,
    /// Per component, group after group (as the residuals): diag(Q_vv P).
    pub component_redundancy: Vec<f64>,
    /// Per group: the largest displacement of its object point caused by a bias of one unit
    /// (observation units) on one of its components.
    pub point_influence: Vec<f64>,
    /// `None`: exact; otherwise the local approximation's bounds and its measured error.
    pub approximation: Option<Approximation>,
}

/// What one point contributes: its cofactor, and per slot and control group (redundancy per
/// component, influence).
struct PointPart {
    q: [f64; 9],
    slots: Vec<([f64; 2], f64)>,
    control: Vec<([f64; 2], f64)>,
}

/// An observed centre's redundancy per axis and the largest displacement of the centre per
/// unit bias, from the cofactors `q` of its image (`None`: a fixed image, nothing to absorb).
pub(super) fn centre_reliability<const B: usize>(
    q: Option<&[[f64; B]; B]>,
    w: f64,
) -> ([f64; 3], f64) {
    match q {
        None => ([1.0; 3], 0.0),
        Some(q) => (
            std::array::from_fn(|a| 1.0 - w * q[a][a]),
            (0..3)
                .map(|a| w * (0..3).map(|r| q[r][a] * q[r][a]).sum::<f64>().sqrt())
                .fold(0.0, f64::max),
        ),
    }
}

/// Redundancy numbers per component, written group by group.
pub(super) struct ComponentRedundancy {
    offsets: Vec<usize>,
    pub values: Vec<f64>,
}

impl ComponentRedundancy {
    pub fn new(groups: &[GroupInfo]) -> Self {
        let mut offsets = Vec::with_capacity(groups.len() + 1);
        offsets.push(0);
        for g in groups {
            offsets.push(offsets[offsets.len() - 1] + g.components);
        }
        let values = vec![f64::NAN; offsets[groups.len()]];
        ComponentRedundancy { offsets, values }
    }

    /// Stores group `g`'s first components from `r` and returns their sum.
    pub fn set(&mut self, g: usize, r: &[f64]) -> f64 {
        let (a, b) = (self.offsets[g], self.offsets[g + 1]);
        self.values[a..b].copy_from_slice(&r[..b - a]);
        r[..b - a].iter().sum()
    }
}

impl<const B: usize, P: Projector<B>> SchurModel<B, P> {
    /// Cofactors and redundancy numbers at the current estimate with normal-equation weights
    /// `weights` (one per group, as `step` gets them). Needs a datum: a problem with gauge
    /// freedom (structure from motion) has no unique inverse and is refused.
    pub fn cofactors(&mut self, weights: &[f64]) -> Result<Cofactors<B>, ModelFailure> {
        let (evals, shared) = self.linearise_for_cofactors(weights)?;
        let sinv = self
            .solver
            .inverse_blocks(&self.block_buffer)
            .map_err(|_| ModelFailure {
                kind: Status::Singular,
                message: "the reduced normal equations are singular: no precision without a datum"
                    .to_string(),
            })?;
        self.exact_cofactors(weights, &evals, &shared, &sinv)
    }

    /// The Jacobians at the current estimate, and the reduced system (S, Y = W V^-1, V^-1 and
    /// the border) built for `weights` without damping; refused without a datum.
    pub(super) fn linearise_for_cofactors(
        &mut self,
        weights: &[f64],
    ) -> Result<(Vec<Eval<B>>, SharedRows), ModelFailure> {
        if self.problem.gauge_freedom > 0 {
            return Err(ModelFailure {
                kind: Status::Singular,
                message: format!(
                    "precision and redundancy numbers need a datum; this problem has a gauge freedom of {} parameters",
                    self.problem.gauge_freedom
                ),
            });
        }
        let evals = self.evaluate_slots(&self.problem.params, &self.problem.points);
        let n_components = self.groups.iter().map(|g| g.components).sum();
        // The linear solve builds S, W^T, Y = W V^-1 and V^-1 for these weights.
        let shared = self.evaluate_shared(&self.problem.params, &self.problem.points);
        self.solve_corrections(&evals, &shared, weights, &vec![0.0; n_components], 0.0)?;
        Ok((evals, shared))
    }

    fn exact_cofactors(
        &self,
        weights: &[f64],
        evals: &[Eval<B>],
        shared: &SharedRows,
        sinv: &[f64],
    ) -> Result<Cofactors<B>, ModelFailure> {
        let pattern = self.solver.pattern();
        let bb = B * B;
        let k_all = self.n_shared;
        // With shared parameters: Q_cc = S^-1 + Z M^-1 Z^T, Q_cg = -Z M^-1, Q_gg = M^-1.
        let empty = border::BorderSolution {
            z: Vec::new(),
            m_inv: Vec::new(),
        };
        let solution = match (&self.border_solution, k_all) {
            (_, 0) => &empty,
            (Some(s), _) => s,
            (None, _) => {
                return Err(ModelFailure {
                    kind: Status::Singular,
                    message: "no bordered solve to take the cofactors from".to_string(),
                })
            }
        };
        let (z, m_inv) = (&solution.z, &solution.m_inv);
        let zm: Vec<Vec<f64>> = (0..k_all)
            .map(|a| {
                (0..pattern.n * B)
                    .map(|i| (0..k_all).map(|b| z[b][i] * m_inv[b * k_all + a]).sum())
                    .collect()
            })
            .collect();
        // Block (i, j) of Q_cc as a B x B array, from the upper-triangle storage of S^-1.
        let block = |i: u32, j: u32| -> [[f64; B]; B] {
            let (row, col, transpose) = if i <= j { (i, j, false) } else { (j, i, true) };
            let col = col as usize;
            let rows = &pattern.rows[pattern.col_ptr[col]..pattern.col_ptr[col + 1]];
            let k = pattern.col_ptr[col]
                + rows
                    .binary_search(&(row as usize))
                    .expect("images sharing a point share a block");
            let m = &sinv[k * bb..(k + 1) * bb];
            let (held_i, held_j) = (&self.held[i as usize], &self.held[j as usize]);
            let (i, j) = (i as usize * B, j as usize * B);
            std::array::from_fn(|r| {
                std::array::from_fn(|c| {
                    // A held parameter has no variance (its row of S^-1 is the identity's).
                    if held_i[r] || held_j[c] {
                        return 0.0;
                    }
                    let base = if transpose {
                        m[c * B + r]
                    } else {
                        m[r * B + c]
                    };
                    base + (0..k_all).map(|a| zm[a][i + r] * z[a][j + c]).sum::<f64>()
                })
            })
        };
        // Q_cg rows of image f (B x K).
        let qcg = |f: u32, r: usize, a: usize| -zm[a][f as usize * B + r];
        let n_obs = self.problem.observations.len();
        let wy = &self.wy_buffer;
        let vinv = &self.vinv_buffer;
        let parts: Vec<PointPart> = (0..self.problem.points.len())
            .into_par_iter()
            .map(|i| {
                if !self.active[i] {
                    return PointPart {
                        q: [f64::NAN; 9],
                        slots: Vec::new(),
                        control: Vec::new(),
                    };
                }
                let (s0, s1) = self.point_slots[i];
                let image = |s: usize| {
                    self.free[self.problem.observations[self.slot_obs[s] as usize].image as usize]
                };
                let vi = &vinv[i];
                // Yg = Hgp V^-1 (K x 3), from the shared Jacobians of the point's slots.
                let mut yg = vec![[0.0; 3]; k_all];
                if k_all > 0 {
                    let mut hgp = vec![[0.0; 3]; k_all];
                    for s in s0..s1 {
                        let (sh, e) = (shared.row(s), &evals[s]);
                        let w = weights[self.slot_obs[s] as usize];
                        for row in 0..2 {
                            for a in 0..sh.count {
                                for c in 0..3 {
                                    hgp[sh.start + a][c] += w * sh.d[row][a] * e.jp[row][c];
                                }
                            }
                        }
                    }
                    for (y, h) in yg.iter_mut().zip(&hgp) {
                        for c in 0..3 {
                            y[c] = h[0] * vi[c] + h[1] * vi[3 + c] + h[2] * vi[6 + c];
                        }
                    }
                }
                // X_a = sum_b Q_cc(ab) Y_b + Q_cg(a) Yg (B x 3); Q_cp of slot a is -X_a.
                let mut x = vec![[[0.0; 3]; B]; s1 - s0];
                // Xg = sum_b Q_gc(b) Y_b + Q_gg Yg (K x 3); Q_gp is -Xg.
                let mut xg = vec![[0.0; 3]; k_all];
                for a in s0..s1 {
                    let Some(fa) = image(a) else { continue };
                    for b in s0..s1 {
                        let Some(fb) = image(b) else { continue };
                        let m = block(fa, fb);
                        let y = &wy[b].1;
                        for r in 0..B {
                            for c in 0..3 {
                                x[a - s0][r][c] += (0..B).map(|k| m[r][k] * y[k][c]).sum::<f64>();
                            }
                        }
                    }
                    let y = &wy[a].1;
                    for g in 0..k_all {
                        for r in 0..B {
                            let q = qcg(fa, r, g);
                            for c in 0..3 {
                                x[a - s0][r][c] += q * yg[g][c];
                                xg[g][c] += q * y[r][c];
                            }
                        }
                    }
                }
                for g in 0..k_all {
                    for h in 0..k_all {
                        let q = m_inv[g * k_all + h];
                        for c in 0..3 {
                            xg[g][c] += q * yg[h][c];
                        }
                    }
                }
                let mut q = *vi;
                for a in s0..s1 {
                    if image(a).is_none() {
                        continue;
                    }
                    let y = &wy[a].1;
                    for r in 0..3 {
                        for c in 0..3 {
                            q[r * 3 + c] += (0..B).map(|k| y[k][r] * x[a - s0][k][c]).sum::<f64>();
                        }
                    }
                }
                for g in 0..k_all {
                    for r in 0..3 {
                        for c in 0..3 {
                            q[r * 3 + c] += yg[g][r] * xg[g][c];
                        }
                    }
                }
                let slots = (s0..s1)
                    .map(|a| {
                        let e: &Eval<B> = &evals[a];
                        let sh = shared.get(a);
                        let w = weights[self.slot_obs[a] as usize];
                        let fa = image(a);
                        let qcc = fa.map(|f| block(f, f));
                        let mut traces = [0.0; 2];
                        let mut influence: f64 = 0.0;
                        for row in 0..2 {
                            let trace = &mut traces[row];
                            let (jc, jp) = (&e.jc[row], &e.jp[row]);
                            // Q_pc jc + Q_pp jp + Q_pg jg: the point's response to this component.
                            let mut g = [0.0; 3];
                            for c in 0..3 {
                                g[c] = (0..3).map(|k| q[c * 3 + k] * jp[k]).sum::<f64>();
                            }
                            *trace += (0..3).map(|c| jp[c] * g[c]).sum::<f64>();
                            if let Some(qcc) = &qcc {
                                let xa = &x[a - s0];
                                let mut cross = [0.0; 3];
                                for c in 0..3 {
                                    cross[c] = -(0..B).map(|k| xa[k][c] * jc[k]).sum::<f64>();
                                    g[c] += cross[c];
                                }
                                *trace += 2.0 * (0..3).map(|c| cross[c] * jp[c]).sum::<f64>();
                                for r in 0..B {
                                    *trace +=
                                        jc[r] * (0..B).map(|k| qcc[r][k] * jc[k]).sum::<f64>();
                                }
                            }
                            if let Some(sh) = sh.filter(|sh| sh.count > 0) {
                                let jg = |t: usize| sh.d[row][t];
                                for t in 0..sh.count {
                                    let gt = sh.start + t;
                                    // jg Q_gg jg, jg Q_gp jp (twice), jc Q_cg jg (twice).
                                    for u in 0..sh.count {
                                        *trace += jg(t) * m_inv[gt * k_all + sh.start + u] * jg(u);
                                    }
                                    let qgp_jp: f64 = (0..3).map(|c| -xg[gt][c] * jp[c]).sum();
                                    *trace += 2.0 * jg(t) * qgp_jp;
                                    if let Some(f) = fa {
                                        let jc_qcg: f64 =
                                            (0..B).map(|r| jc[r] * qcg(f, r, gt)).sum();
                                        *trace += 2.0 * jc_qcg * jg(t);
                                    }
                                    for c in 0..3 {
                                        g[c] -= xg[gt][c] * jg(t);
                                    }
                                }
                            }
                            let norm = w * (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
                            influence = influence.max(norm);
                        }
                        ([1.0 - w * traces[0], 1.0 - w * traces[1]], influence)
                    })
                    .collect();
                let control = self
                    .point_control
                    .get(i)
                    .iter()
                    .map(|&cg| {
                        let w = weights[n_obs + cg as usize];
                        let axes: &[usize] = if self.problem.control[cg as usize].z {
                            &[2]
                        } else {
                            &[0, 1]
                        };
                        let mut red = [0.0; 2];
                        let mut influence: f64 = 0.0;
                        for (a, &k) in axes.iter().enumerate() {
                            red[a] = 1.0 - w * q[k * 3 + k];
                            let g: f64 = (0..3).map(|c| q[c * 3 + k].powi(2)).sum::<f64>();
                            influence = influence.max(w * g.sqrt());
                        }
                        (red, influence)
                    })
                    .collect();
                PointPart { q, slots, control }
            })
            .collect();
        let n_groups = self.groups.len();
        let mut redundancy = vec![f64::NAN; n_groups];
        let mut point_influence = vec![f64::NAN; n_groups];
        let mut per_component = ComponentRedundancy::new(&self.groups);
        for (i, part) in parts.iter().enumerate() {
            let (s0, _) = self.point_slots[i];
            for (k, &(r, g)) in part.slots.iter().enumerate() {
                let o = self.slot_obs[s0 + k] as usize;
                redundancy[o] = per_component.set(o, &r);
                point_influence[o] = g;
            }
            for (&cg, &(r, g)) in self.point_control.get(i).iter().zip(&part.control) {
                let o = n_obs + cg as usize;
                redundancy[o] = per_component.set(o, &r);
                point_influence[o] = g;
            }
        }
        for (k, prior) in self.problem.shared_priors.iter().enumerate() {
            let g = self.prior_group(k);
            let r = 1.0 - weights[g] * m_inv[prior.index * k_all + prior.index];
            redundancy[g] = per_component.set(g, &[r]);
        }
        // Observed centres: Q of the image's X0, Y0, Z0; the influence is on the centre.
        for (k, c) in self.problem.centres.iter().enumerate() {
            let g = self.centre_group(k);
            let w = weights[g];
            let q = self.free[c.image as usize].map(|f| block(f, f));
            let (r, influence) = centre_reliability(q.as_ref(), w);
            redundancy[g] = per_component.set(g, &r);
            point_influence[g] = influence;
        }
        let images = self.free.iter().map(|f| f.map(|f| block(f, f))).collect();
        Ok(Cofactors {
            images,
            points: parts.into_iter().map(|p| p.q).collect(),
            shared: m_inv.clone(),
            redundancy,
            component_redundancy: per_component.values,
            point_influence,
            approximation: None,
        })
    }
}

#[cfg(test)]
pub(super) mod tests {
    use faer::linalg::solvers::DenseSolveCore;
    use faer::{Mat, Side};

    use super::super::{
        Observation, PointControl, SchurProblem, SharedJacobian, SharedPrior, StepRule,
    };
    use super::*;
    use crate::geometry::{Calibration, FrameCamera};
    use crate::robust::{ErrorSummary, Model, Options};

    /// One calibrated camera for all images; `free` of its parameters are shared unknowns.
    pub(in crate::solve::schur) struct Calibrated {
        cal: Calibration,
        free: Vec<usize>,
    }

    impl Projector<6> for Calibrated {
        type Frame = ();
        fn frame(&self, _: usize, _: &[f64; 6]) {}
        fn project_in(&self, _: &(), _: usize, params: &[f64; 6], point: &[f64; 3]) -> [f64; 2] {
            self.cal.project(params, point)
        }
        fn project_in_with_jacobians(
            &self,
            _: &(),
            _: usize,
            params: &[f64; 6],
            point: &[f64; 3],
        ) -> ([f64; 2], [[f64; 6]; 2], [[f64; 3]; 2]) {
            let p = self.cal.project_with_jacobians(params, point).projection;
            (p.xy, p.d_orientation, p.d_point)
        }
        fn centre(&self, params: &[f64; 6]) -> [f64; 3] {
            [params[0], params[1], params[2]]
        }
        fn shared_count(&self) -> usize {
            self.free.len()
        }
        fn shared_values(&self) -> Vec<f64> {
            self.free.iter().map(|&k| self.cal.values[k]).collect()
        }
        fn set_shared(&mut self, values: &[f64]) {
            for (&k, &v) in self.free.iter().zip(values) {
                self.cal.values[k] = v;
            }
        }
        fn shared_jacobian_in(
            &self,
            _: &(),
            _: usize,
            params: &[f64; 6],
            point: &[f64; 3],
        ) -> SharedJacobian {
            let p = self.cal.project_with_jacobians(params, point);
            let mut out = SharedJacobian {
                start: 0,
                count: self.free.len(),
                ..SharedJacobian::NONE
            };
            for (a, &k) in self.free.iter().enumerate() {
                out.d[0][a] = p.d_camera[0][k];
                out.d[1][a] = p.d_camera[1][k];
            }
            out
        }
    }

    pub(in crate::solve::schur) fn camera(distortion: bool, free: &[usize]) -> Calibrated {
        let mut cal = Calibration::new(FrameCamera {
            principal_distance: 150.0,
            x0: 0.0,
            y0: 0.0,
        });
        if distortion {
            cal.values[3] = 3e-6;
            cal.values[4] = -2e-10;
            cal.values[6] = 2e-6;
        }
        Calibrated {
            cal,
            free: free.to_vec(),
        }
    }

    /// Four images over nine points, the first image fixed, control on three points; with
    /// `perturb` the observations are perturbed so that the estimate is not exact.
    pub(in crate::solve::schur) fn block(projector: &Calibrated, perturb: bool) -> SchurProblem<6> {
        let params = vec![
            [0.0, 0.0, 1000.0, 0.01, -0.02, 0.03],
            [600.0, 10.0, 1010.0, -0.02, 0.01, 0.0],
            [0.0, 600.0, 990.0, 0.0, 0.02, -0.01],
            [610.0, 590.0, 1000.0, 0.015, 0.0, 0.02],
        ];
        let mut points = Vec::new();
        for i in 0..3 {
            for j in 0..3 {
                points.push([i as f64 * 300.0, j as f64 * 300.0, (i * j) as f64 * 7.0]);
            }
        }
        let mut observations = Vec::new();
        for (im, p) in params.iter().enumerate() {
            for (k, x) in points.iter().enumerate() {
                if (im + k) % 4 == 3 {
                    continue;
                }
                let xy = projector.project(im, p, x);
                let e = if perturb {
                    0.003 * (((im * 7 + k * 3) % 5) as f64 - 2.0)
                } else {
                    0.0
                };
                observations.push(Observation {
                    image: im as u32,
                    point: k as u32,
                    xy: [xy[0] + e, xy[1] - 0.5 * e],
                    ap: if k % 3 == 0 { 0.5 } else { 1.0 },
                });
            }
        }
        let control = [
            (0, false),
            (0, true),
            (8, false),
            (8, true),
            (2, true),
            (6, true),
        ]
        .iter()
        .map(|&(k, z)| PointControl {
            point: k,
            z,
            given: points[k as usize],
            ap: 0.8,
        })
        .collect();
        SchurProblem {
            params,
            fixed: vec![true, false, false, false],
            fixed_parameters: Vec::new(),
            points,
            observations,
            control,
            centres: Vec::new(),
            shared_priors: Vec::new(),
            sigma_ref: 0.005,
            length_scale: Some(1000.0),
            gauge_freedom: 0,
            image_names: (0..4).map(|i| i.to_string()).collect(),
            point_names: (0..9).map(|i| i.to_string()).collect(),
        }
    }

    /// Compare every cofactor block and redundancy number with the dense inverse of the whole
    /// normal matrix (unknowns: 3 free images, 9 points, then the shared parameters).
    fn check_against_dense(free: &[usize], priors: bool) {
        let projector = camera(true, free);
        let mut problem = block(&projector, true);
        if priors {
            problem.shared_priors = vec![SharedPrior {
                index: 0,
                value: 0.0,
                ap: 2.0,
            }];
        }
        let k_all = free.len();
        let mut model = SchurModel::new(
            problem.clone(),
            projector,
            &Options::default(),
            StepRule::GaussNewton,
        )
        .unwrap();
        let weights: Vec<f64> = model.groups.iter().map(|g| g.ap * 1.3).collect();
        let cof = model.cofactors(&weights).unwrap();

        let (nc, np) = (18, 27);
        let nu = nc + np + k_all;
        let n_obs = problem.observations.len();
        let rows = 2 * n_obs + 2 * 2 + 4 + problem.shared_priors.len();
        let mut a = Mat::<f64>::zeros(rows, nu);
        let mut w = vec![0.0; rows];
        for (k, o) in problem.observations.iter().enumerate() {
            let (image, point) = (o.image as usize, o.point as usize);
            let (_, jc, jp) = model.projector.project_with_jacobians(
                image,
                &problem.params[image],
                &problem.points[point],
            );
            let jg = model.projector.shared_jacobian(
                image,
                &problem.params[image],
                &problem.points[point],
            );
            for r in 0..2 {
                if image > 0 {
                    for c in 0..6 {
                        a[(2 * k + r, (image - 1) * 6 + c)] = jc[r][c];
                    }
                }
                for c in 0..3 {
                    a[(2 * k + r, nc + point * 3 + c)] = jp[r][c];
                }
                for t in 0..k_all {
                    a[(2 * k + r, nc + np + t)] = jg.d[r][t];
                }
                w[2 * k + r] = weights[k];
            }
        }
        let mut row = 2 * n_obs;
        for (g, c) in problem.control.iter().enumerate() {
            let axes: &[usize] = if c.z { &[2] } else { &[0, 1] };
            for &ax in axes {
                a[(row, nc + c.point as usize * 3 + ax)] = 1.0;
                w[row] = weights[n_obs + g];
                row += 1;
            }
        }
        for (k, prior) in problem.shared_priors.iter().enumerate() {
            a[(row, nc + np + prior.index)] = 1.0;
            w[row] = weights[n_obs + problem.control.len() + k];
            row += 1;
        }
        let mut n = Mat::<f64>::zeros(nu, nu);
        for i in 0..nu {
            for j in 0..nu {
                n[(i, j)] = (0..rows).map(|r| a[(r, i)] * w[r] * a[(r, j)]).sum::<f64>();
            }
        }
        let q = n.llt(Side::Lower).unwrap().inverse();
        let close = |x: f64, y: f64, scale: f64| (x - y).abs() <= 1e-7 * (scale + y.abs());
        for im in 1..4 {
            let qi = cof.images[im].unwrap();
            for r in 0..6 {
                for c in 0..6 {
                    let want = q[((im - 1) * 6 + r, (im - 1) * 6 + c)];
                    assert!(
                        close(qi[r][c], want, 1e-9),
                        "image {im} ({r},{c}): {} vs {want}",
                        qi[r][c]
                    );
                }
            }
        }
        assert!(cof.images[0].is_none());
        for p in 0..9 {
            for r in 0..3 {
                for c in 0..3 {
                    let want = q[(nc + p * 3 + r, nc + p * 3 + c)];
                    assert!(close(cof.points[p][r * 3 + c], want, 1e-6), "point {p}");
                }
            }
        }
        for s in 0..k_all {
            for t in 0..k_all {
                let want = q[(nc + np + s, nc + np + t)];
                assert!(
                    close(cof.shared[s * k_all + t], want, 0.0),
                    "shared ({s},{t})"
                );
            }
        }
        // Redundancy numbers: diag(I - A Q A^T P), summed per group; they add up to n - u.
        let aq = &a * &q;
        let redundancy_row =
            |r: usize| 1.0 - w[r] * (0..nu).map(|j| aq[(r, j)] * a[(r, j)]).sum::<f64>();
        let mut expected = Vec::new();
        for k in 0..n_obs {
            expected.push(redundancy_row(2 * k) + redundancy_row(2 * k + 1));
        }
        let mut row = 2 * n_obs;
        for c in &problem.control {
            let m = if c.z { 1 } else { 2 };
            expected.push((row..row + m).map(redundancy_row).sum());
            row += m;
        }
        for _ in &problem.shared_priors {
            expected.push(redundancy_row(row));
            row += 1;
        }
        for (g, (&got, &want)) in cof.redundancy.iter().zip(&expected).enumerate() {
            assert!((got - want).abs() < 1e-8, "group {g}: {got} vs {want}");
            assert!(got > -1e-9 && got <= model.groups[g].components as f64 + 1e-9);
        }
        let total: f64 = cof.redundancy.iter().sum();
        assert!((total - (rows - nu) as f64).abs() < 1e-7, "{total}");
        // and per component, in the order of the residuals
        assert_eq!(cof.component_redundancy.len(), row);
        for (r, &got) in cof.component_redundancy.iter().enumerate() {
            let want = redundancy_row(r);
            assert!((got - want).abs() < 1e-8, "component {r}: {got} vs {want}");
        }
        // Influence: the point displacement per unit bias, Q A^T P e_r restricted to the point.
        for k in 0..n_obs {
            let p = problem.observations[k].point as usize;
            let want = (0..2)
                .map(|r| {
                    let row = 2 * k + r;
                    (0..3)
                        .map(|c| (w[row] * aq[(row, nc + p * 3 + c)]).powi(2))
                        .sum::<f64>()
                        .sqrt()
                })
                .fold(0.0, f64::max);
            assert!(close(cof.point_influence[k], want, 1e-9), "influence {k}");
        }
    }

    #[test]
    fn cofactors_equal_the_dense_inverse_of_the_whole_system() {
        check_against_dense(&[], false);
    }

    #[test]
    fn cofactors_with_free_camera_parameters_equal_the_dense_inverse() {
        // principal distance, K1, K2, P1, with and without an a priori sigma on the first.
        check_against_dense(&[0, 3, 4, 6], false);
        check_against_dense(&[0, 3, 4, 6], true);
    }

    /// The local approximation against the exact cofactors (themselves checked against the
    /// dense inverse above): the bounds, the sum identity, and the measured error.
    fn check_approximation(free: &[usize], priors: bool) {
        let projector = camera(true, free);
        let mut problem = block(&projector, true);
        if priors {
            problem.shared_priors = vec![SharedPrior {
                index: 0,
                value: 0.0,
                ap: 2.0,
            }];
        }
        let mut model = SchurModel::new(
            problem.clone(),
            projector,
            &Options::default(),
            StepRule::GaussNewton,
        )
        .unwrap();
        let weights: Vec<f64> = model.groups.iter().map(|g| g.ap * 1.3).collect();
        let exact = model.cofactors(&weights).unwrap();
        let approx = model.approximate_cofactors(&weights, 1000).unwrap();
        assert!(exact.approximation.is_none());
        let a = approx.approximation.clone().unwrap();
        let n_obs = problem.observations.len();
        let n_control = problem.control.len();
        // Image and control groups: upper bounds; their sum is n - 3 * points.
        for g in 0..n_obs + n_control {
            assert!(
                approx.redundancy[g] >= exact.redundancy[g] - 1e-12,
                "group {g}: {} < {}",
                approx.redundancy[g],
                exact.redundancy[g]
            );
        }
        let components: usize = model.groups[..n_obs + n_control]
            .iter()
            .map(|g| g.components)
            .sum();
        // per component: they add up to each group's number
        let mut at = 0;
        for (g, info) in model.groups.iter().enumerate() {
            let parts = &approx.component_redundancy[at..at + info.components];
            assert!((parts.iter().sum::<f64>() - approx.redundancy[g]).abs() < 1e-12);
            at += info.components;
        }
        assert_eq!(at, approx.component_redundancy.len());
        let local: f64 = approx.redundancy[..n_obs + n_control].iter().sum();
        assert!(
            (local - (components - 3 * 9) as f64).abs() < 1e-9,
            "{local}"
        );
        // The overstatement is known exactly: the approximate sum less n - u.
        let exact_sum: f64 = exact.redundancy.iter().sum();
        assert!((a.redundancy_exact_sum - exact_sum).abs() < 1e-8);
        let approx_sum: f64 = approx.redundancy.iter().sum();
        assert!((a.redundancy_overstatement_total - (approx_sum - exact_sum)).abs() < 1e-8);
        // The sds are lower bounds; the shared parameters' are exact.
        for im in 1..4 {
            let (qa, qe) = (approx.images[im].unwrap(), exact.images[im].unwrap());
            for k in 0..6 {
                assert!(qa[k][k] <= qe[k][k] * (1.0 + 1e-12), "image {im} {k}");
            }
        }
        for p in 0..9 {
            for k in [0, 4, 8] {
                assert!(approx.points[p][k] <= exact.points[p][k] * (1.0 + 1e-12));
            }
        }
        for (x, y) in approx.shared.iter().zip(&exact.shared) {
            assert!((x - y).abs() <= 1e-12 * y.abs().max(1e-30));
        }
        // Everything sampled: the stated error is the true one.
        assert_eq!(a.groups, (0..n_obs).collect::<Vec<_>>());
        let mut true_errors = Vec::new();
        for (&g, &r) in a.groups.iter().zip(&a.exact_redundancy) {
            assert!((r - exact.redundancy[g]).abs() < 1e-9, "group {g}");
            true_errors.push(approx.redundancy[g] - exact.redundancy[g]);
        }
        let want = ErrorSummary::of(&true_errors);
        let e = a.redundancy_error;
        assert_eq!(e.count, n_obs);
        for (got, want) in [(e.mean, want.mean), (e.p95, want.p95), (e.max, want.max)] {
            assert!((got - want).abs() < 1e-9, "{got} vs {want}");
        }
        assert!(e.max > 1e-3, "the approximation should not be exact here");
        // Control groups: a quarter of the sample, here all six.
        assert_eq!(
            a.control_groups,
            (n_obs..n_obs + n_control).collect::<Vec<_>>()
        );
        let control_errors: Vec<f64> = a
            .control_groups
            .iter()
            .map(|&g| approx.redundancy[g] - exact.redundancy[g])
            .collect();
        let want = ErrorSummary::of(&control_errors);
        let c = a.control_redundancy_error;
        assert!((c.mean - want.mean).abs() < 1e-9 && (c.max - want.max).abs() < 1e-9);
        let point_errors: Vec<f64> = (0..9)
            .flat_map(|p| {
                let (qa, qe) = (approx.points[p], exact.points[p]);
                [0, 4, 8].map(|k| 1.0 - (qa[k] / qe[k]).sqrt())
            })
            .collect();
        let want = ErrorSummary::of(&point_errors);
        assert_eq!(a.point_sd_error.count, 27);
        assert!((a.point_sd_error.max - want.max).abs() < 1e-9);
        assert!((a.point_sd_error.mean - want.mean).abs() < 1e-9);
        let image_errors: Vec<f64> = (1..4)
            .flat_map(|im| {
                let (qa, qe) = (approx.images[im].unwrap(), exact.images[im].unwrap());
                (0..6).map(move |k| 1.0 - (qa[k][k] / qe[k][k]).sqrt())
            })
            .collect();
        let want = ErrorSummary::of(&image_errors);
        assert_eq!(a.image_sd_error.count, 18);
        assert!((a.image_sd_error.max - want.max).abs() < 1e-9);
        // No sample: the bounds still hold, nothing is measured.
        let unmeasured = model.approximate_cofactors(&weights, 0).unwrap();
        let u = unmeasured.approximation.unwrap();
        assert!(u.groups.is_empty() && u.redundancy_error.mean.is_nan());
        assert_eq!(unmeasured.redundancy, approx.redundancy);
    }

    #[test]
    fn the_local_approximation_bounds_the_exact_cofactors() {
        check_approximation(&[], false);
    }

    #[test]
    fn the_local_approximation_with_free_camera_parameters() {
        check_approximation(&[0, 3, 4, 6], false);
        check_approximation(&[0, 3, 4, 6], true);
    }

    #[test]
    fn a_sample_is_deterministic_and_distinct() {
        let a = super::super::approximate::sample_indices(1000, 256);
        assert_eq!(a, super::super::approximate::sample_indices(1000, 256));
        assert_eq!(a.len(), 256);
        assert!(a.windows(2).all(|w| w[0] < w[1]) && a[255] < 1000);
        assert_eq!(
            super::super::approximate::sample_indices(5, 256),
            vec![0, 1, 2, 3, 4]
        );
    }

    #[test]
    fn free_distortion_is_recovered_from_exact_observations() {
        let truth = camera(true, &[3, 4, 6]);
        let problem = block(&truth, false);
        let start = camera(false, &[3, 4, 6]);
        let mut model =
            SchurModel::new(problem, start, &Options::default(), StepRule::GaussNewton).unwrap();
        let mut v = vec![0.0; model.groups.iter().map(|g| g.components).sum()];
        model.residuals(&mut v);
        let weights: Vec<f64> = model.groups.iter().map(|g| g.ap).collect();
        let ones = vec![1.0; weights.len()];
        for _ in 0..6 {
            model.step(&weights, &ones, &mut v).unwrap();
        }
        let got = model.projector.shared_values();
        for (k, &want) in [3usize, 4, 6].iter().zip(&[3e-6, -2e-10, 2e-6]) {
            let g = got[[3usize, 4, 6].iter().position(|x| x == k).unwrap()];
            assert!((g - want).abs() < 1e-6 * want.abs(), "{k}: {g} vs {want}");
        }
        assert!(v.iter().all(|x| x.abs() < 1e-9), "residuals remain");
    }

    /// The point-major summation (small reduced systems) and the block-by-block summation
    /// (large ones) are two orders of the same sums: the same step, cofactors and redundancy.
    #[test]
    fn point_major_and_block_major_summation_agree() {
        let projector = camera(true, &[0, 3]);
        let problem = block(&projector, true);
        let mut by_point = SchurModel::new(
            problem.clone(),
            camera(true, &[0, 3]),
            &Options::default(),
            StepRule::GaussNewton,
        )
        .unwrap();
        let mut by_block = SchurModel::new(
            problem,
            projector,
            &Options::default(),
            StepRule::GaussNewton,
        )
        .unwrap();
        assert!(
            by_point.point_major.is_some(),
            "a small system is summed by points"
        );
        by_block.point_major = None;
        let weights: Vec<f64> = (0..by_point.groups.len())
            .map(|k| 0.2 + (k % 7) as f64 * 0.15)
            .collect();
        let ones = vec![1.0; weights.len()];
        let n: usize = by_point.groups.iter().map(|g| g.components).sum();
        let (mut v1, mut v2) = (vec![0.0; n], vec![0.0; n]);
        by_point.residuals(&mut v1);
        by_block.residuals(&mut v2);
        by_point.step(&weights, &ones, &mut v1).unwrap();
        by_block.step(&weights, &ones, &mut v2).unwrap();
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * (1.0 + a.abs().max(b.abs()));
        for (a, b) in by_point.problem.params.iter().zip(&by_block.problem.params) {
            assert!(
                a.iter().zip(b).all(|(x, y)| close(*x, *y)),
                "{a:?} vs {b:?}"
            );
        }
        for (a, b) in by_point.problem.points.iter().zip(&by_block.problem.points) {
            assert!(
                a.iter().zip(b).all(|(x, y)| close(*x, *y)),
                "{a:?} vs {b:?}"
            );
        }
        let (c1, c2) = (
            by_point.cofactors(&weights).unwrap(),
            by_block.cofactors(&weights).unwrap(),
        );
        for (a, b) in c1.redundancy.iter().zip(&c2.redundancy) {
            assert!(close(*a, *b), "redundancy {a} vs {b}");
        }
    }

    #[test]
    fn gauge_freedom_is_refused() {
        let projector = camera(false, &[]);
        let mut problem = block(&projector, true);
        problem.gauge_freedom = 7;
        problem.control.clear();
        problem.fixed = vec![false; 4];
        let mut model = SchurModel::new(
            problem,
            projector,
            &Options::default(),
            StepRule::GaussNewton,
        )
        .unwrap();
        let weights: Vec<f64> = model.groups.iter().map(|g| g.ap).collect();
        let err = model.cofactors(&weights).unwrap_err();
        assert_eq!(err.kind, Status::Singular);
        assert!(err.message.contains("datum"), "{}", err.message);
    }
}
