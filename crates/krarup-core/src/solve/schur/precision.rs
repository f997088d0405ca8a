//! Precision and reliability of the bundle, optional outputs (SPEC.md section 9): the cofactors
//! of the unknowns and the redundancy numbers, from the inverse of the reduced system on its
//! own sparsity pattern. With N = [U W; W^T V] and S = U - W V^-1 W^T:
//! Q_cc = S^-1, Q_cp = -S^-1 W V^-1, Q_pp = V^-1 + V^-1 W^T S^-1 W V^-1; each needs only the
//! blocks of S^-1 between images that share a point, which are the stored blocks of S.

use rayon::prelude::*;

use super::{Eval, Projector, SchurModel};
use crate::robust::{ModelFailure, Status};

/// Cofactors (inverse normal-equation blocks; times sigma0^2: covariances) and redundancy.
#[derive(Debug, Clone)]
pub struct Cofactors<const B: usize> {
    /// Q of each image's parameters, row-major; `None` for fixed images.
    pub images: Vec<Option<[[f64; B]; B]>>,
    /// Q of each object point (3 x 3 row-major); NaN for points not observed.
    pub points: Vec<[f64; 9]>,
    /// Per group: the sum over its components of diag(Q_vv P).
    pub redundancy: Vec<f64>,
    /// Per group: the largest displacement of its object point caused by a bias of one unit
    /// (observation units) on one of its components.
    pub point_influence: Vec<f64>,
}

/// What one point contributes: its cofactor, and per slot (redundancy, influence).
struct PointPart {
    q: [f64; 9],
    slots: Vec<(f64, f64)>,
    control: Vec<(f64, f64)>,
}

impl<const B: usize, P: Projector<B>> SchurModel<B, P> {
    /// Cofactors and redundancy numbers at the current estimate with normal-equation weights
    /// `weights` (one per group, as `step` gets them). Needs a datum: a problem with gauge
    /// freedom (structure from motion) has no unique inverse and is refused.
    pub fn cofactors(&mut self, weights: &[f64]) -> Result<Cofactors<B>, ModelFailure> {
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
        self.solve_corrections(&evals, weights, &vec![0.0; n_components], 0.0)?;
        let sinv = self
            .solver
            .inverse_blocks(&self.block_buffer)
            .map_err(|_| ModelFailure {
                kind: Status::Singular,
                message: "the reduced normal equations are singular: no precision without a datum"
                    .to_string(),
            })?;
        let pattern = self.solver.pattern();
        let bb = B * B;
        // Block (i, j) of S^-1 as a B x B array, from the upper-triangle storage.
        let block = |i: u32, j: u32| -> [[f64; B]; B] {
            let (row, col, transpose) = if i <= j { (i, j, false) } else { (j, i, true) };
            let col = col as usize;
            let rows = &pattern.rows[pattern.col_ptr[col]..pattern.col_ptr[col + 1]];
            let k = pattern.col_ptr[col]
                + rows
                    .binary_search(&(row as usize))
                    .expect("images sharing a point share a block");
            let m = &sinv[k * bb..(k + 1) * bb];
            std::array::from_fn(|r| {
                std::array::from_fn(|c| {
                    if transpose {
                        m[c * B + r]
                    } else {
                        m[r * B + c]
                    }
                })
            })
        };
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
                // X_a = sum_b S^-1_{ab} Y_b (B x 3); Q_cp of slot a is -X_a.
                let mut x = vec![[[0.0; 3]; B]; s1 - s0];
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
                }
                let mut q = vinv[i];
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
                let slots = (s0..s1)
                    .map(|a| {
                        let e: &Eval<B> = &evals[a];
                        let w = weights[self.slot_obs[a] as usize];
                        let qcc = image(a).map(|f| block(f, f));
                        let mut trace = 0.0;
                        let mut influence: f64 = 0.0;
                        for row in 0..2 {
                            let (jc, jp) = (&e.jc[row], &e.jp[row]);
                            // Q_pc jc + Q_pp jp: the point's response to this component.
                            let mut g = [0.0; 3];
                            for c in 0..3 {
                                g[c] = (0..3).map(|k| q[c * 3 + k] * jp[k]).sum::<f64>();
                            }
                            trace += (0..3).map(|c| jp[c] * g[c]).sum::<f64>();
                            if let Some(qcc) = &qcc {
                                let xa = &x[a - s0];
                                let mut cross = [0.0; 3];
                                for c in 0..3 {
                                    cross[c] = -(0..B).map(|k| xa[k][c] * jc[k]).sum::<f64>();
                                    g[c] += cross[c];
                                }
                                trace += 2.0 * (0..3).map(|c| cross[c] * jp[c]).sum::<f64>();
                                for r in 0..B {
                                    trace += jc[r] * (0..B).map(|k| qcc[r][k] * jc[k]).sum::<f64>();
                                }
                            }
                            let norm = w * (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
                            influence = influence.max(norm);
                        }
                        (2.0 - w * trace, influence)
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
                        let mut red = 0.0;
                        let mut influence: f64 = 0.0;
                        for &k in axes {
                            red += 1.0 - w * q[k * 3 + k];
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
        for (i, part) in parts.iter().enumerate() {
            let (s0, _) = self.point_slots[i];
            for (k, &(r, g)) in part.slots.iter().enumerate() {
                let o = self.slot_obs[s0 + k] as usize;
                redundancy[o] = r;
                point_influence[o] = g;
            }
            for (&cg, &(r, g)) in self.point_control.get(i).iter().zip(&part.control) {
                redundancy[n_obs + cg as usize] = r;
                point_influence[n_obs + cg as usize] = g;
            }
        }
        let images = self.free.iter().map(|f| f.map(|f| block(f, f))).collect();
        Ok(Cofactors {
            images,
            points: parts.into_iter().map(|p| p.q).collect(),
            redundancy,
            point_influence,
        })
    }
}

#[cfg(test)]
mod tests {
    use faer::linalg::solvers::DenseSolveCore;
    use faer::{Mat, Side};

    use super::super::{Observation, PointControl, SchurProblem, StepRule};
    use super::*;
    use crate::geometry::FrameCamera;
    use crate::robust::Options;

    struct Frame(FrameCamera);

    impl Projector<6> for Frame {
        fn project(&self, _: usize, params: &[f64; 6], point: &[f64; 3]) -> [f64; 2] {
            self.0.project(params, point)
        }
        fn project_with_jacobians(
            &self,
            _: usize,
            params: &[f64; 6],
            point: &[f64; 3],
        ) -> ([f64; 2], [[f64; 6]; 2], [[f64; 3]; 2]) {
            let p = self.0.project_with_jacobians(params, point);
            (p.xy, p.d_orientation, p.d_point)
        }
        fn centre(&self, params: &[f64; 6]) -> [f64; 3] {
            [params[0], params[1], params[2]]
        }
    }

    /// Four images over nine points, the first image fixed, control on three points; the
    /// observations are perturbed so that the estimate is not exact.
    fn block() -> SchurProblem<6> {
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
        let camera = Frame(FrameCamera {
            principal_distance: 150.0,
            x0: 0.0,
            y0: 0.0,
        });
        let mut observations = Vec::new();
        for (im, p) in params.iter().enumerate() {
            for (k, x) in points.iter().enumerate() {
                if (im + k) % 4 == 3 {
                    continue;
                }
                let xy = camera.project(im, p, x);
                let e = 0.003 * (((im * 7 + k * 3) % 5) as f64 - 2.0);
                observations.push(Observation {
                    image: im as u32,
                    point: k as u32,
                    xy: [xy[0] + e, xy[1] - 0.5 * e],
                    ap: if k % 3 == 0 { 0.5 } else { 1.0 },
                });
            }
        }
        let control = [(0, false), (0, true), (8, false), (8, true), (2, true)]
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
            points,
            observations,
            control,
            sigma_ref: 0.005,
            length_scale: Some(1000.0),
            gauge_freedom: 0,
            image_names: (0..4).map(|i| i.to_string()).collect(),
            point_names: (0..9).map(|i| i.to_string()).collect(),
        }
    }

    #[test]
    fn cofactors_equal_the_dense_inverse_of_the_whole_system() {
        let problem = block();
        let mut model = SchurModel::new(
            problem.clone(),
            Frame(FrameCamera {
                principal_distance: 150.0,
                x0: 0.0,
                y0: 0.0,
            }),
            &Options::default(),
            StepRule::GaussNewton,
        )
        .unwrap();
        let weights: Vec<f64> = model.groups.iter().map(|g| g.ap * 1.3).collect();
        let cof = model.cofactors(&weights).unwrap();

        // The whole design matrix: 3 free images (6 each), then 9 points (3 each).
        let (nc, np) = (18, 27);
        let n_obs = problem.observations.len();
        let rows = 2 * n_obs + 2 * 2 + 3;
        let mut a = Mat::<f64>::zeros(rows, nc + np);
        let mut w = vec![0.0; rows];
        for (k, o) in problem.observations.iter().enumerate() {
            let (_, jc, jp) = model.projector.project_with_jacobians(
                o.image as usize,
                &problem.params[o.image as usize],
                &problem.points[o.point as usize],
            );
            for r in 0..2 {
                if o.image > 0 {
                    for c in 0..6 {
                        a[(2 * k + r, (o.image as usize - 1) * 6 + c)] = jc[r][c];
                    }
                }
                for c in 0..3 {
                    a[(2 * k + r, nc + o.point as usize * 3 + c)] = jp[r][c];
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
        let mut n = Mat::<f64>::zeros(nc + np, nc + np);
        for i in 0..nc + np {
            for j in 0..nc + np {
                n[(i, j)] = (0..rows).map(|r| a[(r, i)] * w[r] * a[(r, j)]).sum::<f64>();
            }
        }
        let q = n.llt(Side::Lower).unwrap().inverse();
        let close = |x: f64, y: f64| (x - y).abs() <= 1e-8 * (1.0 + y.abs());
        for im in 1..4 {
            let qi = cof.images[im].unwrap();
            for r in 0..6 {
                for c in 0..6 {
                    let want = q[((im - 1) * 6 + r, (im - 1) * 6 + c)];
                    assert!(close(qi[r][c], want), "image {im} ({r},{c})");
                }
            }
        }
        assert!(cof.images[0].is_none());
        for p in 0..9 {
            for r in 0..3 {
                for c in 0..3 {
                    let want = q[(nc + p * 3 + r, nc + p * 3 + c)];
                    assert!(close(cof.points[p][r * 3 + c], want), "point {p}");
                }
            }
        }
        // Redundancy numbers: diag(I - A Q A^T P), summed per group; they add up to n - u.
        let aq = &a * &q;
        let redundancy_row =
            |r: usize| 1.0 - w[r] * (0..nc + np).map(|j| aq[(r, j)] * a[(r, j)]).sum::<f64>();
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
        for (g, (&got, &want)) in cof.redundancy.iter().zip(&expected).enumerate() {
            assert!((got - want).abs() < 1e-9, "group {g}: {got} vs {want}");
            assert!(got > -1e-12 && got <= model.groups[g].components as f64 + 1e-12);
        }
        let total: f64 = cof.redundancy.iter().sum();
        assert!((total - (rows - nc - np) as f64).abs() < 1e-8, "{total}");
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
            assert!(close(cof.point_influence[k], want), "influence {k}");
        }
    }

    #[test]
    fn gauge_freedom_is_refused() {
        let mut problem = block();
        problem.gauge_freedom = 7;
        problem.control.clear();
        problem.fixed = vec![false; 4];
        let camera = Frame(FrameCamera {
            principal_distance: 150.0,
            x0: 0.0,
            y0: 0.0,
        });
        let mut model =
            SchurModel::new(problem, camera, &Options::default(), StepRule::GaussNewton).unwrap();
        let weights: Vec<f64> = model.groups.iter().map(|g| g.ap).collect();
        let err = model.cofactors(&weights).unwrap_err();
        assert_eq!(err.kind, Status::Singular);
        assert!(err.message.contains("datum"), "{}", err.message);
    }
}
