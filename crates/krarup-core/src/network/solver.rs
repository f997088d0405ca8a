//! Normal equations of a Gauss-Markov model: assembly from Jacobian triplets, Jacobi scaling,
//! dense or sparse Cholesky (faer), and the diagnosis of a singular system.

use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::{Llt as SparseLlt, SymbolicLlt};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMat};
use faer::{Mat, Side};

/// Normal equations N (upper triangle, compressed columns) over the free unknowns, scaled to
/// unit diagonal: N_s = S N S with S = diag(1 / sqrt(N_ii)).
pub(crate) struct Normal {
    pub n: usize,
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    values: Vec<f64>,
    /// S, the scaling.
    pub scale: Vec<f64>,
}

/// A factorisation of N_s + lambda I.
pub(crate) enum Factor {
    Dense(faer::linalg::solvers::Llt<f64>),
    Sparse(SparseLlt<usize, f64>),
}

impl Factor {
    /// Solve for every column of `rhs` at once.
    pub fn solve_columns(&self, rhs: &mut Mat<f64>) {
        match self {
            Factor::Dense(l) => l.solve_in_place(rhs.as_mut()),
            Factor::Sparse(l) => l.solve_in_place(rhs.as_mut()),
        }
    }

    pub fn solve(&self, rhs: &mut [f64]) {
        let mut x = Mat::<f64>::zeros(rhs.len(), 1);
        for (i, &v) in rhs.iter().enumerate() {
            x[(i, 0)] = v;
        }
        match self {
            Factor::Dense(l) => l.solve_in_place(x.as_mut()),
            Factor::Sparse(l) => l.solve_in_place(x.as_mut()),
        }
        for (i, v) in rhs.iter_mut().enumerate() {
            *v = x[(i, 0)];
        }
    }
}

/// Rows of the Jacobian over the free unknowns: (free column, value), with the row's weight.
pub(crate) struct Rows {
    pub ptr: Vec<usize>,
    pub entries: Vec<(usize, f64)>,
    pub weight: Vec<f64>,
}

impl Rows {
    pub fn row(&self, i: usize) -> &[(usize, f64)] {
        &self.entries[self.ptr[i]..self.ptr[i + 1]]
    }
}

impl Normal {
    /// N = J^T W J over `n` free unknowns; `None` in `zero` names a free unknown with N_ii = 0.
    pub fn assemble(rows: &Rows, n: usize) -> Result<Normal, usize> {
        let mut upper: Vec<(usize, usize, f64)> = Vec::new();
        let mut diag = vec![0.0; n];
        for i in 0..rows.weight.len() {
            let w = rows.weight[i];
            let r = rows.row(i);
            for &(a, va) in r {
                diag[a] += w * va * va;
                for &(b, vb) in r {
                    if a <= b {
                        upper.push((b, a, w * va * vb));
                    }
                }
            }
        }
        if let Some(k) = diag.iter().position(|&d| !(d > 0.0)) {
            return Err(k);
        }
        upper.sort_unstable_by_key(|&(c, r, _)| (c, r));
        let scale: Vec<f64> = diag.iter().map(|d| 1.0 / d.sqrt()).collect();
        let mut col_ptr = vec![0usize; n + 1];
        let mut row_idx = Vec::new();
        let mut values: Vec<f64> = Vec::new();
        let mut last: Option<(usize, usize)> = None;
        for (c, r, v) in upper {
            let sv = v * scale[c] * scale[r];
            if last == Some((c, r)) {
                if let Some(x) = values.last_mut() {
                    *x += sv;
                }
                continue;
            }
            last = Some((c, r));
            row_idx.push(r);
            values.push(sv);
            col_ptr[c + 1] = row_idx.len();
        }
        for c in 0..n {
            col_ptr[c + 1] = col_ptr[c + 1].max(col_ptr[c]);
        }
        Ok(Normal {
            n,
            col_ptr,
            row_idx,
            values,
            scale,
        })
    }

    /// Factor N_s + lambda I, dense or sparse; `Err(index)` at a non-positive pivot.
    pub fn factor(&self, lambda: f64, sparse: bool) -> Result<Factor, Option<usize>> {
        let n = self.n;
        if !sparse {
            let mut m = Mat::<f64>::zeros(n, n);
            for c in 0..n {
                for k in self.col_ptr[c]..self.col_ptr[c + 1] {
                    let r = self.row_idx[k];
                    let v = self.values[k] + if r == c { lambda } else { 0.0 };
                    m[(r, c)] = v;
                    m[(c, r)] = v;
                }
            }
            return m.llt(Side::Lower).map(Factor::Dense).map_err(|e| match e {
                faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index } => {
                    Some(index)
                }
            });
        }
        let symbolic = SymbolicSparseColMat::new_checked(
            n,
            n,
            self.col_ptr.clone(),
            None,
            self.row_idx.clone(),
        );
        let values: Vec<f64> = (0..n)
            .flat_map(|c| (self.col_ptr[c]..self.col_ptr[c + 1]).map(move |k| (c, k)))
            .map(|(c, k)| self.values[k] + if self.row_idx[k] == c { lambda } else { 0.0 })
            .collect();
        let llt_symbolic =
            SymbolicLlt::try_new(symbolic.as_ref(), Side::Upper).map_err(|_| None)?;
        let mat = SparseColMatRef::new(symbolic.as_ref(), &values);
        SparseLlt::try_new_with_symbolic(llt_symbolic, mat, Side::Upper)
            .map(Factor::Sparse)
            .map_err(|_| None)
    }

    /// y = N_s x.
    pub fn multiply(&self, x: &[f64]) -> Vec<f64> {
        let mut y = vec![0.0; self.n];
        for c in 0..self.n {
            for k in self.col_ptr[c]..self.col_ptr[c + 1] {
                let r = self.row_idx[k];
                y[r] += self.values[k] * x[c];
                if r != c {
                    y[c] += self.values[k] * x[r];
                }
            }
        }
        y
    }

    /// The smallest eigenvalue of N_s (an upper estimate, by inverse iteration with `factor`)
    /// and its eigenvector: a direction that the observations do not determine when the value
    /// is near zero.
    pub fn smallest_eigen(&self, factor: &Factor) -> (f64, Vec<f64>) {
        let mut z: Vec<f64> = (0..self.n)
            .map(|i| 1.0 + 0.5 * ((i as f64 + 1.0) * 12.9898).sin())
            .collect();
        let mut lambda = f64::INFINITY;
        for _ in 0..12 {
            let norm = z.iter().map(|v| v * v).sum::<f64>().sqrt();
            if !(norm > 0.0) || !norm.is_finite() {
                break;
            }
            z.iter_mut().for_each(|v| *v /= norm);
            let nz = self.multiply(&z);
            lambda = z.iter().zip(&nz).map(|(a, b)| a * b).sum::<f64>();
            factor.solve(&mut z);
        }
        let norm = z.iter().map(|v| v * v).sum::<f64>().sqrt();
        if norm > 0.0 && norm.is_finite() {
            z.iter_mut().for_each(|v| *v /= norm);
        }
        (lambda, z)
    }
}
