//! The reduced camera system `S δ = −v`: dense Cholesky for small windows, sparse Cholesky
//! (faer, AMD ordering, symbolic factorisation computed once per problem) for large ones.

use super::problem::LinearSolver;
use super::schur::{blocks_to_dense, Reduced, Structure};
use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::sparse::linalg::cholesky::{factorize_symbolic_cholesky, SymbolicCholesky, SymmetricOrdering};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::linalg::solvers::SolveCore;
use faer::{Conj, Mat, MatMut, Par, Side};

/// Free poses up to which `LinearSolver::Auto` uses the dense solver.
pub const DENSE_LIMIT: usize = 64;

pub enum ReducedSolver {
    Dense,
    Sparse(Box<SparseSystem>),
}

pub struct SparseSystem {
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    /// For each stored value: (column slot, block index in the column, row, col in block).
    source: Vec<(u32, u32, u8, u8)>,
    values: Vec<f64>,
    symbolic: SymbolicCholesky<usize>,
    l_values: Vec<f64>,
    buffer: MemBuffer,
}

impl ReducedSolver {
    pub fn new(st: &Structure, kind: LinearSolver) -> Option<Self> {
        let dense = match kind {
            LinearSolver::Dense => true,
            LinearSolver::Sparse => false,
            LinearSolver::Auto => st.n_free <= DENSE_LIMIT,
        };
        if dense || st.n_free == 0 {
            return Some(ReducedSolver::Dense);
        }
        let n = 6 * st.n_free;
        let mut col_ptr = Vec::with_capacity(n + 1);
        let mut row_idx = Vec::new();
        let mut source = Vec::new();
        col_ptr.push(0);
        for b in 0..st.n_free {
            let rows = st.column_rows.row(b);
            for c in 0..6 {
                for (bi, &a) in rows.iter().enumerate() {
                    let r0 = if a == b { c } else { 0 };
                    for r in r0..6 {
                        row_idx.push(6 * a + r);
                        source.push((b as u32, bi as u32, r as u8, c as u8));
                    }
                }
                col_ptr.push(row_idx.len());
            }
        }
        let sym = SymbolicSparseColMatRef::new_checked(n, n, &col_ptr, None, &row_idx);
        let symbolic =
            factorize_symbolic_cholesky(sym, Side::Lower, SymmetricOrdering::Amd, Default::default()).ok()?;
        let req = StackReq::any_of(&[
            symbolic.factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default()),
            symbolic.solve_in_place_scratch::<f64>(1, Par::Seq),
        ]);
        let l_values = vec![0.0; symbolic.len_val()];
        let values = vec![0.0; row_idx.len()];
        Some(ReducedSolver::Sparse(Box::new(SparseSystem {
            col_ptr,
            row_idx,
            source,
            values,
            symbolic,
            l_values,
            buffer: MemBuffer::new(req),
        })))
    }

    /// Returns δ with `S δ = −v` for a dense S, or `None` when S is not positive definite.
    pub fn solve_dense(s: Mat<f64>, rhs: &[f64]) -> Option<Vec<f64>> {
        let n = rhs.len();
        let mut x: Vec<f64> = rhs.iter().map(|v| -v).collect();
        if n == 0 {
            return Some(x);
        }
        let llt = s.llt(Side::Lower).ok()?;
        llt.solve_in_place_with_conj(Conj::No, MatMut::from_column_major_slice_mut(&mut x, n, 1));
        x.iter().all(|v| v.is_finite()).then_some(x)
    }

    /// Returns δ with `S δ = −v` from the block form (sparse solver), or `None` when S is
    /// not positive definite.
    pub fn solve_blocks(&mut self, st: &Structure, red: &Reduced) -> Option<Vec<f64>> {
        let n = 6 * st.n_free;
        let mut x: Vec<f64> = red.rhs.iter().map(|v| -v).collect();
        if n == 0 {
            return Some(x);
        }
        match self {
            ReducedSolver::Dense => return Self::solve_dense(blocks_to_dense(st, &red.columns), &red.rhs),
            ReducedSolver::Sparse(sys) => {
                for (v, &(b, bi, r, c)) in sys.values.iter_mut().zip(&sys.source) {
                    *v = red.columns[b as usize][bi as usize][(r as usize, c as usize)];
                }
                let sym = SymbolicSparseColMatRef::new_checked(n, n, &sys.col_ptr, None, &sys.row_idx);
                let a = SparseColMatRef::new(sym, &sys.values);
                let stack = MemStack::new(&mut sys.buffer);
                let llt = sys
                    .symbolic
                    .factorize_numeric_llt(
                        &mut sys.l_values,
                        a,
                        Side::Lower,
                        LltRegularization::default(),
                        Par::Seq,
                        stack,
                        Default::default(),
                    )
                    .ok()?;
                let rhs = MatMut::from_column_major_slice_mut(&mut x, n, 1);
                llt.solve_in_place_with_conj(Conj::No, rhs, Par::Seq, MemStack::new(&mut sys.buffer));
            }
        }
        x.iter().all(|v| v.is_finite()).then_some(x)
    }
}
