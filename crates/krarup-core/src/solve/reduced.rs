//! The reduced camera system: a symmetric matrix of 6x6 blocks (upper triangle stored by block
//! columns), solved by a dense or a sparse Cholesky factorisation.

use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::{Llt as SparseLlt, SymbolicLlt};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMat};
use faer::{Mat, Side};

/// The block pattern of the upper triangle: for block column j, the block rows i <= j.
#[derive(Debug, Clone)]
pub struct BlockPattern {
    /// Unknowns per block (rows and columns of each square block).
    pub b: usize,
    /// Number of block columns.
    pub n: usize,
    /// Start of each block column in `rows` (length n + 1).
    pub col_ptr: Vec<usize>,
    /// Block row of each stored block, ascending within a column.
    pub rows: Vec<usize>,
}

impl BlockPattern {
    /// Index of the diagonal block of column j (the last one of the column).
    pub fn diagonal(&self, j: usize) -> usize {
        self.col_ptr[j + 1] - 1
    }
}

/// Why the reduced system could not be solved.
#[derive(Debug)]
pub struct NotPositiveDefinite {
    /// The first scalar unknown at which the factorisation broke down, when known.
    pub index: Option<usize>,
}

enum Factor {
    Dense,
    Sparse {
        symbolic: SymbolicSparseColMat<usize>,
        llt_symbolic: SymbolicLlt<usize>,
        /// For each scalar nonzero: its index in the flat block storage.
        source: Vec<usize>,
        values: Vec<f64>,
    },
}

/// A solver for one block pattern: symbolic analysis once, numeric factorisation each call.
pub struct ReducedSolver {
    pattern: BlockPattern,
    factor: Factor,
}

impl ReducedSolver {
    /// Prepare a solver; `sparse` selects the sparse Cholesky.
    pub fn new(pattern: BlockPattern, sparse: bool) -> Result<Self, String> {
        if !sparse || pattern.n == 0 {
            return Ok(ReducedSolver {
                pattern,
                factor: Factor::Dense,
            });
        }
        let b = pattern.b;
        let n = pattern.n * b;
        let mut col_ptr = Vec::with_capacity(n + 1);
        let mut row_idx = Vec::new();
        let mut source = Vec::new();
        col_ptr.push(0usize);
        for bj in 0..pattern.n {
            for c in 0..b {
                for k in pattern.col_ptr[bj]..pattern.col_ptr[bj + 1] {
                    let bi = pattern.rows[k];
                    let last = if bi == bj { c + 1 } else { b };
                    for r in 0..last {
                        row_idx.push(bi * b + r);
                        source.push(k * b * b + r * b + c);
                    }
                }
                col_ptr.push(row_idx.len());
            }
        }
        let symbolic = SymbolicSparseColMat::new_checked(n, n, col_ptr, None, row_idx);
        let llt_symbolic = SymbolicLlt::try_new(symbolic.as_ref(), Side::Upper)
            .map_err(|e| format!("symbolic Cholesky failed: {e:?}"))?;
        let values = vec![0.0; source.len()];
        Ok(ReducedSolver {
            pattern,
            factor: Factor::Sparse {
                symbolic,
                llt_symbolic,
                source,
                values,
            },
        })
    }

    /// The block pattern.
    pub fn pattern(&self) -> &BlockPattern {
        &self.pattern
    }

    /// Whether the sparse factorisation is used.
    pub fn is_sparse(&self) -> bool {
        matches!(self.factor, Factor::Sparse { .. })
    }

    /// Solve S x = rhs for the blocks of S (row-major 6x6, upper triangle by block columns).
    pub fn solve(&mut self, blocks: &[f64], rhs: &[f64]) -> Result<Vec<f64>, NotPositiveDefinite> {
        let b = self.pattern.b;
        let n = self.pattern.n * b;
        let mut x = Mat::<f64>::zeros(n, 1);
        for (i, &v) in rhs.iter().enumerate() {
            x[(i, 0)] = v;
        }
        match &mut self.factor {
            Factor::Dense => {
                let mut m = Mat::<f64>::zeros(n, n);
                for bj in 0..self.pattern.n {
                    for k in self.pattern.col_ptr[bj]..self.pattern.col_ptr[bj + 1] {
                        let bi = self.pattern.rows[k];
                        for r in 0..b {
                            for c in 0..b {
                                let v = blocks[k * b * b + r * b + c];
                                m[(bi * b + r, bj * b + c)] = v;
                                m[(bj * b + c, bi * b + r)] = v;
                            }
                        }
                    }
                }
                let llt = m.llt(Side::Lower).map_err(|e| match e {
                    faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index } => {
                        NotPositiveDefinite { index: Some(index) }
                    }
                })?;
                llt.solve_in_place(x.as_mut());
            }
            Factor::Sparse {
                symbolic,
                llt_symbolic,
                source,
                values,
            } => {
                for (v, &k) in values.iter_mut().zip(source.iter()) {
                    *v = blocks[k];
                }
                let mat = SparseColMatRef::new(symbolic.as_ref(), values);
                let llt = SparseLlt::try_new_with_symbolic(llt_symbolic.clone(), mat, Side::Upper)
                    .map_err(|e| match e {
                        faer::sparse::linalg::LltError::Numeric(
                            faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot {
                                index,
                            },
                        ) => NotPositiveDefinite { index: Some(index) },
                        _ => NotPositiveDefinite { index: None },
                    })?;
                llt.solve_in_place(x.as_mut());
            }
        }
        Ok((0..n).map(|i| x[(i, 0)]).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example() -> (BlockPattern, Vec<f64>, Vec<f64>) {
        // Three blocks: (0,0), (0,1), (1,1), (2,2); diagonally dominant.
        let pattern = BlockPattern {
            b: 6,
            n: 3,
            col_ptr: vec![0, 1, 3, 4],
            rows: vec![0, 0, 1, 2],
        };
        let mut blocks = vec![[0.0; 36]; 4];
        for (k, b) in blocks.iter_mut().enumerate() {
            for r in 0..6 {
                for c in 0..6 {
                    b[r * 6 + c] = ((r * 7 + c * 3 + k) % 5) as f64 * 0.1;
                }
            }
        }
        for &k in &[0usize, 2, 3] {
            let b = &mut blocks[k];
            for r in 0..6 {
                for c in 0..r {
                    b[r * 6 + c] = b[c * 6 + r];
                }
                b[r * 6 + r] += 10.0;
            }
        }
        let rhs: Vec<f64> = (0..18).map(|i| i as f64 - 4.0).collect();
        (pattern, blocks.concat(), rhs)
    }

    #[test]
    fn dense_and_sparse_agree() {
        let (pattern, blocks, rhs) = example();
        let xd = ReducedSolver::new(pattern.clone(), false)
            .unwrap()
            .solve(&blocks, &rhs)
            .unwrap();
        let mut sparse = ReducedSolver::new(pattern, true).unwrap();
        let xs = sparse.solve(&blocks, &rhs).unwrap();
        let xs2 = sparse.solve(&blocks, &rhs).unwrap();
        for i in 0..18 {
            assert!((xd[i] - xs[i]).abs() < 1e-12);
            assert_eq!(xs[i], xs2[i]);
        }
    }

    #[test]
    fn indefinite_is_reported() {
        let (pattern, mut blocks, rhs) = example();
        blocks[3 * 36] = -50.0;
        assert!(ReducedSolver::new(pattern.clone(), false)
            .unwrap()
            .solve(&blocks, &rhs)
            .is_err());
        assert!(ReducedSolver::new(pattern, true)
            .unwrap()
            .solve(&blocks, &rhs)
            .is_err());
    }
}
