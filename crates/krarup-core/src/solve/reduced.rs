//! The reduced camera system: a symmetric matrix of 6x6 blocks (upper triangle stored by block
//! columns), solved by a dense or a sparse Cholesky factorisation.

use faer::linalg::solvers::{DenseSolveCore, Solve};
use faer::sparse::linalg::solvers::{Llt as SparseLlt, SymbolicLlt};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMat};
use faer::{Mat, Side};
use rayon::prelude::*;

/// Above this many unknowns the inverse is taken column block by column block.
const DENSE_INVERSE_LIMIT: usize = 3000;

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

/// Which factorisation (or iteration) solves the reduced system.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SolverKind {
    /// Dense Cholesky.
    Dense,
    /// Sparse Cholesky, symbolic analysis once.
    Sparse,
    /// Conjugate gradients preconditioned with the inverse diagonal blocks (Schur-Jacobi),
    /// stopped at a relative residual of `tolerance` (an inexact step) or `max_iterations`.
    Iterative {
        /// Relative residual at which to stop.
        tolerance: f64,
        /// Iteration limit.
        max_iterations: usize,
    },
}

enum Factor {
    Dense,
    Iterative {
        tolerance: f64,
        max_iterations: usize,
    },
    Sparse {
        symbolic: SymbolicSparseColMat<usize>,
        llt_symbolic: SymbolicLlt<usize>,
        /// For each scalar nonzero: its index in the flat block storage.
        source: Vec<usize>,
        values: Vec<f64>,
    },
}

/// A factorisation kept after its solve, for later solves with the same matrix.
enum Kept {
    Dense(faer::linalg::solvers::Llt<f64>),
    Sparse(SparseLlt<usize, f64>),
}

/// A solver for one block pattern: symbolic analysis once, numeric factorisation each call.
pub struct ReducedSolver {
    pattern: BlockPattern,
    factor: Factor,
    /// Conjugate-gradient iterations, summed over all solves.
    cg_iterations: usize,
    /// Whether a solve keeps its factorisation (see [`ReducedSolver::solve_kept`]).
    keep: bool,
    kept: Option<Kept>,
}

impl ReducedSolver {
    /// Prepare a solver; `sparse` selects the sparse Cholesky.
    pub fn new(pattern: BlockPattern, kind: SolverKind) -> Result<Self, String> {
        match kind {
            _ if pattern.n == 0 => {
                return Ok(ReducedSolver {
                    pattern,
                    factor: Factor::Dense,
                    cg_iterations: 0,
                    keep: false,
                    kept: None,
                })
            }
            SolverKind::Dense => {
                return Ok(ReducedSolver {
                    pattern,
                    factor: Factor::Dense,
                    cg_iterations: 0,
                    keep: false,
                    kept: None,
                })
            }
            SolverKind::Iterative {
                tolerance,
                max_iterations,
            } => {
                return Ok(ReducedSolver {
                    pattern,
                    factor: Factor::Iterative {
                        tolerance,
                        max_iterations,
                    },
                    cg_iterations: 0,
                    keep: false,
                    kept: None,
                })
            }
            SolverKind::Sparse => {}
        }
        let (symbolic, llt_symbolic, source) = sparse_structure(&pattern)?;
        let values = vec![0.0; source.len()];
        Ok(ReducedSolver {
            pattern,
            factor: Factor::Sparse {
                symbolic,
                llt_symbolic,
                source,
                values,
            },
            cg_iterations: 0,
            keep: false,
            kept: None,
        })
    }

    /// The block pattern.
    pub fn pattern(&self) -> &BlockPattern {
        &self.pattern
    }

    /// Conjugate-gradient iterations so far (iterative solver only).
    pub fn cg_iterations(&self) -> usize {
        self.cg_iterations
    }

    /// The name of the method in use: dense, sparse or iterative.
    pub fn kind_name(&self) -> &'static str {
        match self.factor {
            Factor::Dense => "dense",
            Factor::Sparse { .. } => "sparse",
            Factor::Iterative { .. } => "iterative",
        }
    }

    /// Whether the sparse factorisation is used.
    pub fn is_sparse(&self) -> bool {
        matches!(self.factor, Factor::Sparse { .. })
    }

    /// Keep (or stop keeping) the factorisation of each later solve, so that
    /// [`ReducedSolver::solve_kept`] can apply its inverse; the iterative solver keeps none.
    pub fn keep_factorisation(&mut self, keep: bool) {
        self.keep = keep;
        if !keep {
            self.kept = None;
        }
    }

    /// Whether a kept factorisation is at hand.
    pub fn has_kept(&self) -> bool {
        self.kept.is_some()
    }

    /// Overwrite `rhs` with S^-1 rhs for the S of the last solve that kept its factorisation;
    /// false (and `rhs` unchanged) when there is none.
    pub fn solve_kept(&self, rhs: &mut [f64]) -> bool {
        let Some(kept) = &self.kept else {
            return false;
        };
        let mut x =
            faer::MatMut::from_column_major_slice_mut(rhs, self.pattern.n * self.pattern.b, 1);
        match kept {
            Kept::Dense(llt) => llt.solve_in_place(x.as_mut()),
            Kept::Sparse(llt) => llt.solve_in_place(x.as_mut()),
        }
        true
    }

    /// Solve S x = rhs for the blocks of S (row-major 6x6, upper triangle by block columns).
    pub fn solve(&mut self, blocks: &[f64], rhs: &[f64]) -> Result<Vec<f64>, NotPositiveDefinite> {
        let mut x = self.solve_many(blocks, &[rhs])?;
        Ok(x.pop().unwrap_or_default())
    }

    /// Solve S x = rhs for several right-hand sides with one factorisation.
    pub fn solve_many(
        &mut self,
        blocks: &[f64],
        rhs: &[&[f64]],
    ) -> Result<Vec<Vec<f64>>, NotPositiveDefinite> {
        if let Factor::Iterative {
            tolerance,
            max_iterations,
        } = self.factor
        {
            let mut out = Vec::with_capacity(rhs.len());
            for r in rhs {
                let (x, iterations) = pcg(&self.pattern, blocks, r, tolerance, max_iterations)?;
                self.cg_iterations += iterations;
                out.push(x);
            }
            return Ok(out);
        }
        let b = self.pattern.b;
        let n = self.pattern.n * b;
        let mut x = Mat::<f64>::zeros(n, rhs.len());
        for (j, r) in rhs.iter().enumerate() {
            for (i, &v) in r.iter().enumerate() {
                x[(i, j)] = v;
            }
        }
        match &mut self.factor {
            Factor::Dense => {
                let llt = dense_matrix(&self.pattern, blocks)
                    .llt(Side::Lower)
                    .map_err(dense_error)?;
                llt.solve_in_place(x.as_mut());
                if self.keep {
                    self.kept = Some(Kept::Dense(llt));
                }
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
                    .map_err(sparse_error)?;
                llt.solve_in_place(x.as_mut());
                if self.keep {
                    self.kept = Some(Kept::Sparse(llt));
                }
            }
            Factor::Iterative { .. } => {}
        }
        Ok((0..rhs.len())
            .map(|j| (0..n).map(|i| x[(i, j)]).collect())
            .collect())
    }

    /// The blocks of S^-1 on the pattern of S, in the layout of `blocks`: a dense inverse for
    /// small systems, otherwise sparse Cholesky solves against unit block columns, a few
    /// columns at a time in parallel (never the dense inverse of a large system).
    pub fn inverse_blocks(&self, blocks: &[f64]) -> Result<Vec<f64>, NotPositiveDefinite> {
        self.inverse_blocks_with(blocks, DENSE_INVERSE_LIMIT)
    }

    fn inverse_blocks_with(
        &self,
        blocks: &[f64],
        dense_limit: usize,
    ) -> Result<Vec<f64>, NotPositiveDefinite> {
        let pattern = &self.pattern;
        let b = pattern.b;
        let n = pattern.n * b;
        let mut out = vec![0.0; pattern.rows.len() * b * b];
        if n == 0 {
            return Ok(out);
        }
        let copy_column = |out: &mut [f64], x: &Mat<f64>, j: usize, first_col: usize| {
            for k in pattern.col_ptr[j]..pattern.col_ptr[j + 1] {
                let bi = pattern.rows[k];
                for r in 0..b {
                    for c in 0..b {
                        out[k * b * b + r * b + c] = x[(bi * b + r, first_col + c)];
                    }
                }
            }
        };
        if n <= dense_limit {
            let llt = dense_matrix(pattern, blocks)
                .llt(Side::Lower)
                .map_err(dense_error)?;
            let inverse = llt.inverse();
            for j in 0..pattern.n {
                copy_column(&mut out, &inverse, j, j * b);
            }
            return Ok(out);
        }
        let llt = self.sparse_factor(blocks)?;
        const COLUMNS: usize = 16;
        let chunks: Vec<(usize, Vec<f64>)> = (0..pattern.n)
            .step_by(COLUMNS)
            .collect::<Vec<_>>()
            .into_par_iter()
            .map(|j0| {
                let j1 = (j0 + COLUMNS).min(pattern.n);
                let mut x = Mat::<f64>::zeros(n, (j1 - j0) * b);
                for c in 0..(j1 - j0) * b {
                    x[(j0 * b + c, c)] = 1.0;
                }
                llt.solve_in_place(x.as_mut());
                let start = pattern.col_ptr[j0] * b * b;
                let mut part = vec![0.0; (pattern.col_ptr[j1] - pattern.col_ptr[j0]) * b * b];
                for j in j0..j1 {
                    for k in pattern.col_ptr[j]..pattern.col_ptr[j + 1] {
                        let bi = pattern.rows[k];
                        for r in 0..b {
                            for c in 0..b {
                                part[k * b * b - start + r * b + c] =
                                    x[(bi * b + r, (j - j0) * b + c)];
                            }
                        }
                    }
                }
                (start, part)
            })
            .collect();
        for (start, part) in chunks {
            out[start..start + part.len()].copy_from_slice(&part);
        }
        Ok(out)
    }
}

/// A right-hand side with few nonzeros: (unknown, value) pairs.
pub type SparseVector = Vec<(usize, f64)>;

impl ReducedSolver {
    /// r^T S^-1 r for each right-hand side, with one factorisation (solves a few columns at a
    /// time, in parallel): the quadratic forms that exact cofactors of single groups need.
    pub fn quadratic_forms(
        &mut self,
        blocks: &[f64],
        rhs: &[SparseVector],
    ) -> Result<Vec<f64>, NotPositiveDefinite> {
        let pattern = &self.pattern;
        let n = pattern.n * pattern.b;
        if n == 0 || rhs.is_empty() {
            return Ok(vec![0.0; rhs.len()]);
        }
        let dense_of = |r: &SparseVector| {
            let mut x = vec![0.0; n];
            for &(i, v) in r {
                x[i] += v;
            }
            x
        };
        let form = |r: &SparseVector, x: &dyn Fn(usize) -> f64| -> f64 {
            r.iter().map(|&(i, v)| v * x(i)).sum()
        };
        if let Factor::Iterative {
            tolerance,
            max_iterations,
        } = self.factor
        {
            let mut out = Vec::with_capacity(rhs.len());
            for r in rhs {
                let (x, iterations) =
                    pcg(pattern, blocks, &dense_of(r), tolerance, max_iterations)?;
                self.cg_iterations += iterations;
                out.push(form(r, &|i| x[i]));
            }
            return Ok(out);
        }
        const COLUMNS: usize = 16;
        let forms = |solve: &(dyn Fn(faer::MatMut<'_, f64>) + Sync)| -> Vec<f64> {
            rhs.par_chunks(COLUMNS)
                .flat_map_iter(|chunk| {
                    let mut x = Mat::<f64>::zeros(n, chunk.len());
                    for (c, r) in chunk.iter().enumerate() {
                        for &(i, v) in r {
                            x[(i, c)] += v;
                        }
                    }
                    solve(x.as_mut());
                    chunk
                        .iter()
                        .enumerate()
                        .map(|(c, r)| form(r, &|i| x[(i, c)]))
                        .collect::<Vec<_>>()
                })
                .collect()
        };
        if matches!(self.factor, Factor::Dense) {
            let llt = dense_matrix(pattern, blocks)
                .llt(Side::Lower)
                .map_err(dense_error)?;
            return Ok(forms(&|x| llt.solve_in_place(x)));
        }
        let llt = self.sparse_factor(blocks)?;
        Ok(forms(&|x| llt.solve_in_place(x)))
    }

    /// The sparse Cholesky factor of S, with the symbolic analysis of the sparse solver when
    /// it has one (the dense and iterative solvers analyse the pattern here).
    fn sparse_factor(&self, blocks: &[f64]) -> Result<SparseLlt<usize, f64>, NotPositiveDefinite> {
        let built;
        let (symbolic, llt_symbolic, source) = match &self.factor {
            Factor::Sparse {
                symbolic,
                llt_symbolic,
                source,
                ..
            } => (symbolic, llt_symbolic, source),
            _ => {
                built = sparse_structure(&self.pattern)
                    .map_err(|_| NotPositiveDefinite { index: None })?;
                (&built.0, &built.1, &built.2)
            }
        };
        let values: Vec<f64> = source.iter().map(|&k| blocks[k]).collect();
        let mat = SparseColMatRef::new(symbolic.as_ref(), &values);
        SparseLlt::try_new_with_symbolic(llt_symbolic.clone(), mat, Side::Upper)
            .map_err(sparse_error)
    }

    /// The inverse of the diagonal block of image `j` (row-major b x b), or `None` when that
    /// block is not positive definite: the block-Jacobi approximation of (S^-1)_jj.
    pub fn diagonal_block_inverse(&self, blocks: &[f64], j: usize) -> Option<Vec<f64>> {
        let b = self.pattern.b;
        let k = self.pattern.diagonal(j);
        let l = cholesky(&blocks[k * b * b..(k + 1) * b * b], b)?;
        let mut inverse = vec![0.0; b * b];
        let mut column = vec![0.0; b];
        for c in 0..b {
            column.fill(0.0);
            column[c] = 1.0;
            cholesky_solve(&l, b, &mut column);
            for r in 0..b {
                inverse[r * b + c] = column[r];
            }
        }
        Some(inverse)
    }
}

/// The scalar upper-triangle structure of a block pattern, its symbolic Cholesky, and for each
/// scalar nonzero its index in the flat block storage.
fn sparse_structure(
    pattern: &BlockPattern,
) -> Result<(SymbolicSparseColMat<usize>, SymbolicLlt<usize>, Vec<usize>), String> {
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
    Ok((symbolic, llt_symbolic, source))
}

/// The dense symmetric matrix of the blocks.
fn dense_matrix(pattern: &BlockPattern, blocks: &[f64]) -> Mat<f64> {
    let b = pattern.b;
    let n = pattern.n * b;
    let mut m = Mat::<f64>::zeros(n, n);
    for bj in 0..pattern.n {
        for k in pattern.col_ptr[bj]..pattern.col_ptr[bj + 1] {
            let bi = pattern.rows[k];
            for r in 0..b {
                for c in 0..b {
                    let v = blocks[k * b * b + r * b + c];
                    m[(bi * b + r, bj * b + c)] = v;
                    m[(bj * b + c, bi * b + r)] = v;
                }
            }
        }
    }
    m
}

fn dense_error(e: faer::linalg::cholesky::llt::factor::LltError) -> NotPositiveDefinite {
    match e {
        faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index } => {
            NotPositiveDefinite { index: Some(index) }
        }
    }
}

fn sparse_error(e: faer::sparse::linalg::LltError) -> NotPositiveDefinite {
    match e {
        faer::sparse::linalg::LltError::Numeric(
            faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index },
        ) => NotPositiveDefinite { index: Some(index) },
        _ => NotPositiveDefinite { index: None },
    }
}

/// y = S x for the block upper triangle of the symmetric S.
fn multiply(pattern: &BlockPattern, blocks: &[f64], x: &[f64], y: &mut [f64]) {
    let b = pattern.b;
    y.iter_mut().for_each(|v| *v = 0.0);
    for j in 0..pattern.n {
        for k in pattern.col_ptr[j]..pattern.col_ptr[j + 1] {
            let i = pattern.rows[k];
            let m = &blocks[k * b * b..(k + 1) * b * b];
            for r in 0..b {
                let row = &m[r * b..(r + 1) * b];
                let mut s = 0.0;
                for c in 0..b {
                    s += row[c] * x[j * b + c];
                }
                y[i * b + r] += s;
                if i != j {
                    let xr = x[i * b + r];
                    for c in 0..b {
                        y[j * b + c] += row[c] * xr;
                    }
                }
            }
        }
    }
}

/// Lower Cholesky factor of a symmetric b x b matrix (row-major), or `None`.
fn cholesky(m: &[f64], b: usize) -> Option<Vec<f64>> {
    let mut l = vec![0.0; b * b];
    for i in 0..b {
        for j in 0..=i {
            let mut s = m[i * b + j];
            for k in 0..j {
                s -= l[i * b + k] * l[j * b + k];
            }
            if i == j {
                if !(s > 0.0) {
                    return None;
                }
                l[i * b + i] = s.sqrt();
            } else {
                l[i * b + j] = s / l[j * b + j];
            }
        }
    }
    Some(l)
}

/// Solve L L^T z = r in place for one block.
fn cholesky_solve(l: &[f64], b: usize, z: &mut [f64]) {
    for i in 0..b {
        let mut s = z[i];
        for k in 0..i {
            s -= l[i * b + k] * z[k];
        }
        z[i] = s / l[i * b + i];
    }
    for i in (0..b).rev() {
        let mut s = z[i];
        for k in i + 1..b {
            s -= l[k * b + i] * z[k];
        }
        z[i] = s / l[i * b + i];
    }
}

/// Conjugate gradients on S x = rhs with the Schur-Jacobi preconditioner (the inverse of each
/// diagonal block of S); returns the solution and the iterations used.
fn pcg(
    pattern: &BlockPattern,
    blocks: &[f64],
    rhs: &[f64],
    tolerance: f64,
    max_iterations: usize,
) -> Result<(Vec<f64>, usize), NotPositiveDefinite> {
    let b = pattern.b;
    let n = pattern.n * b;
    let mut factors = Vec::with_capacity(pattern.n);
    for j in 0..pattern.n {
        let k = pattern.diagonal(j);
        let l = cholesky(&blocks[k * b * b..(k + 1) * b * b], b)
            .ok_or(NotPositiveDefinite { index: Some(j * b) })?;
        factors.push(l);
    }
    let precondition = |r: &[f64], z: &mut [f64]| {
        z.copy_from_slice(r);
        for (j, l) in factors.iter().enumerate() {
            cholesky_solve(l, b, &mut z[j * b..(j + 1) * b]);
        }
    };
    let dot = |a: &[f64], c: &[f64]| a.iter().zip(c).map(|(x, y)| x * y).sum::<f64>();
    let mut x = vec![0.0; n];
    let mut r = rhs.to_vec();
    let norm_rhs = dot(rhs, rhs).sqrt();
    if norm_rhs == 0.0 {
        return Ok((x, 0));
    }
    let mut z = vec![0.0; n];
    precondition(&r, &mut z);
    let mut p = z.clone();
    let mut rz = dot(&r, &z);
    let mut q = vec![0.0; n];
    for it in 1..=max_iterations {
        multiply(pattern, blocks, &p, &mut q);
        let pq = dot(&p, &q);
        if !(pq > 0.0) {
            return Err(NotPositiveDefinite { index: None });
        }
        let alpha = rz / pq;
        for i in 0..n {
            x[i] += alpha * p[i];
            r[i] -= alpha * q[i];
        }
        if dot(&r, &r).sqrt() <= tolerance * norm_rhs {
            return Ok((x, it));
        }
        precondition(&r, &mut z);
        let rz_new = dot(&r, &z);
        let beta = rz_new / rz;
        rz = rz_new;
        for i in 0..n {
            p[i] = z[i] + beta * p[i];
        }
    }
    Ok((x, max_iterations))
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
        let xd = ReducedSolver::new(pattern.clone(), SolverKind::Dense)
            .unwrap()
            .solve(&blocks, &rhs)
            .unwrap();
        let mut sparse = ReducedSolver::new(pattern, SolverKind::Sparse).unwrap();
        let xs = sparse.solve(&blocks, &rhs).unwrap();
        let xs2 = sparse.solve(&blocks, &rhs).unwrap();
        for i in 0..18 {
            assert!((xd[i] - xs[i]).abs() < 1e-12);
            assert_eq!(xs[i], xs2[i]);
        }
    }

    #[test]
    fn conjugate_gradients_agree_with_cholesky() {
        let (pattern, blocks, rhs) = example();
        let xd = ReducedSolver::new(pattern.clone(), SolverKind::Dense)
            .unwrap()
            .solve(&blocks, &rhs)
            .unwrap();
        let kind = SolverKind::Iterative {
            tolerance: 1e-14,
            max_iterations: 100,
        };
        let mut cg = ReducedSolver::new(pattern, kind).unwrap();
        let xi = cg.solve(&blocks, &rhs).unwrap();
        for i in 0..18 {
            assert!((xd[i] - xi[i]).abs() < 1e-10, "{i}: {} vs {}", xd[i], xi[i]);
        }
        assert!(cg.cg_iterations() >= 1 && cg.cg_iterations() <= 18);
    }

    #[test]
    fn inverse_blocks_are_those_of_the_dense_inverse() {
        let (pattern, blocks, _) = example();
        let full = dense_matrix(&pattern, &blocks)
            .llt(Side::Lower)
            .unwrap()
            .inverse();
        for kind in [SolverKind::Dense, SolverKind::Sparse] {
            let solver = ReducedSolver::new(pattern.clone(), kind).unwrap();
            for limit in [0, 1000] {
                let inv = solver.inverse_blocks_with(&blocks, limit).unwrap();
                for bj in 0..pattern.n {
                    for k in pattern.col_ptr[bj]..pattern.col_ptr[bj + 1] {
                        let bi = pattern.rows[k];
                        for r in 0..6 {
                            for c in 0..6 {
                                let want = full[(bi * 6 + r, bj * 6 + c)];
                                assert!((inv[k * 36 + r * 6 + c] - want).abs() < 1e-13);
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn indefinite_is_reported() {
        let (pattern, mut blocks, rhs) = example();
        blocks[3 * 36] = -50.0;
        assert!(ReducedSolver::new(pattern.clone(), SolverKind::Dense)
            .unwrap()
            .solve(&blocks, &rhs)
            .is_err());
        assert!(ReducedSolver::new(pattern, SolverKind::Sparse)
            .unwrap()
            .solve(&blocks, &rhs)
            .is_err());
    }

    #[test]
    fn quadratic_forms_and_diagonal_inverses_match_the_dense_inverse() {
        let (pattern, blocks, _) = example();
        let inverse = dense_matrix(&pattern, &blocks)
            .llt(Side::Lower)
            .unwrap()
            .inverse();
        let rhs: Vec<SparseVector> = vec![
            vec![(0, 1.0)],
            vec![(3, 0.5), (7, -2.0), (7, 0.5), (16, 1.0)],
            vec![(11, 1.0), (12, 1.0)],
        ];
        let want = |r: &SparseVector| {
            let mut x = [0.0; 18];
            for &(i, v) in r {
                x[i] += v;
            }
            (0..18)
                .map(|i| (0..18).map(|j| x[i] * inverse[(i, j)] * x[j]).sum::<f64>())
                .sum::<f64>()
        };
        for kind in [SolverKind::Dense, SolverKind::Sparse] {
            let mut solver = ReducedSolver::new(pattern.clone(), kind).unwrap();
            let got = solver.quadratic_forms(&blocks, &rhs).unwrap();
            for (g, r) in got.iter().zip(&rhs) {
                assert!(
                    (g - want(r)).abs() < 1e-12 * want(r).abs(),
                    "{g} vs {}",
                    want(r)
                );
            }
        }
        let solver = ReducedSolver::new(pattern.clone(), SolverKind::Dense).unwrap();
        let d = solver.diagonal_block_inverse(&blocks, 2).unwrap();
        // Block 2 is uncoupled: its diagonal inverse is the exact one.
        for r in 0..6 {
            for c in 0..6 {
                assert!((d[r * 6 + c] - inverse[(12 + r, 12 + c)]).abs() < 1e-14);
            }
        }
    }
}
