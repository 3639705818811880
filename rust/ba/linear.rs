//! Sparse Cholesky of the reduced camera system for large problems (faer, AMD ordering,
//! symbolic factorisation computed once per problem, numeric one per step into reused
//! buffers). Small windows use the dense path in `schur::DenseStep`.

use super::problem::LinearSolver;
use super::schur::{Block, Structure};
use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::sparse::linalg::cholesky::{factorize_symbolic_cholesky, SymbolicCholesky, SymmetricOrdering};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, MatMut, Par, Side};

/// Free poses up to which `LinearSolver::Auto` uses the dense solver.
pub const DENSE_LIMIT: usize = 64;

/// Whether the reduced system of `st` is solved densely.
pub fn use_dense(st: &Structure, kind: LinearSolver) -> bool {
    match kind {
        LinearSolver::Dense => true,
        LinearSolver::Sparse => st.n_free == 0,
        LinearSolver::Auto => st.n_free <= DENSE_LIMIT,
    }
}

pub struct SparseSystem {
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    /// For each stored value: (flat block index, row, col in block).
    source: Vec<(u32, u8, u8)>,
    values: Vec<f64>,
    symbolic: SymbolicCholesky<usize>,
    l_values: Vec<f64>,
    buffer: MemBuffer,
}

impl SparseSystem {
    pub fn new(st: &Structure) -> Option<Self> {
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
                        source.push(((st.column_rows.offsets[b] + bi) as u32, r as u8, c as u8));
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
        Some(SparseSystem { col_ptr, row_idx, source, values, symbolic, l_values, buffer: MemBuffer::new(req) })
    }

    /// Writes δ with `S δ = −v` into `x` (S in flat block storage), or returns `None` when
    /// S is not positive definite.
    pub fn solve(&mut self, columns: &[Block], rhs: &[f64], x: &mut [f64]) -> Option<()> {
        let n = rhs.len();
        for (o, v) in x.iter_mut().zip(rhs) {
            *o = -v;
        }
        if n == 0 {
            return Some(());
        }
        for (v, &(b, r, c)) in self.values.iter_mut().zip(&self.source) {
            *v = columns[b as usize][(r as usize, c as usize)];
        }
        let sym = SymbolicSparseColMatRef::new_checked(n, n, &self.col_ptr, None, &self.row_idx);
        let a = SparseColMatRef::new(sym, &self.values);
        let llt = self
            .symbolic
            .factorize_numeric_llt(
                &mut self.l_values,
                a,
                Side::Lower,
                LltRegularization::default(),
                Par::Seq,
                MemStack::new(&mut self.buffer),
                Default::default(),
            )
            .ok()?;
        let rhs = MatMut::from_column_major_slice_mut(x, n, 1);
        llt.solve_in_place_with_conj(Conj::No, rhs, Par::Seq, MemStack::new(&mut self.buffer));
        x.iter().all(|v| v.is_finite()).then_some(())
    }
}
