//! The block-sparse normal equations `(H + λ D) δ = −g` of a pose graph and their solvers:
//! dense Cholesky for small graphs, faer's sparse Cholesky otherwise. The sparse pattern is
//! fixed by the graph, so its symbolic factorisation (with an AMD ordering computed on the
//! vertex graph and expanded to the D×D blocks) is computed once and reused by every
//! numeric factorisation.

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::linalg::solvers::SolveCore;
use faer::perm::PermRef;
use faer::sparse::linalg::amd;
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, CholeskySymbolicParams, SymbolicCholesky, SymmetricOrdering,
};
use faer::sparse::linalg::SupernodalThreshold;
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, Mat, MatMut, Par, Side};
use nalgebra::{SMatrix, SVector};

/// Free-vertex scalar unknowns up to which `LinearSolver::Auto` uses the dense solver.
pub const DENSE_LIMIT: usize = 600;

/// Right-hand sides solved at once by the sparse solver (its scratch is sized for them).
const MAX_RHS: usize = 3;

/// Which linear solver handles the normal equations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum LinearSolver {
    /// Dense up to `DENSE_LIMIT` scalar unknowns, sparse above.
    #[default]
    Auto,
    Dense,
    Sparse,
}

/// Where an edge's Hessian contributions go.
#[derive(Clone, Copy, Debug)]
pub struct EdgeSlot {
    /// Free index of vertex i (None: fixed or unused).
    pub ki: Option<usize>,
    pub kj: Option<usize>,
    /// Off-diagonal block index; the block is stored as H[row, col] with row > col, and
    /// `i_is_row` says whether vertex i is the row.
    pub off: Option<(usize, bool)>,
}

/// The block pattern: free vertices, the lower off-diagonal blocks and each edge's slots.
pub struct Structure {
    pub n_free: usize,
    /// Free index of each vertex.
    pub var: Vec<Option<usize>>,
    /// Lower off-diagonal blocks (row, col), row > col, sorted by (col, row).
    pub off: Vec<(usize, usize)>,
    pub slots: Vec<EdgeSlot>,
}

impl Structure {
    /// `free[v]`: whether vertex v is optimised (not fixed and touched by an edge).
    pub fn new(free: &[bool], edges: &[(usize, usize)]) -> Self {
        let mut var = vec![None; free.len()];
        let mut n_free = 0;
        for (v, f) in free.iter().enumerate() {
            if *f {
                var[v] = Some(n_free);
                n_free += 1;
            }
        }
        let mut pairs: Vec<(usize, usize)> = edges
            .iter()
            .filter_map(|&(i, j)| match (var[i], var[j]) {
                (Some(a), Some(b)) if a != b => Some((a.max(b), a.min(b))),
                _ => None,
            })
            .collect();
        pairs.sort_unstable_by_key(|&(r, c)| (c, r));
        pairs.dedup();
        let slots = edges
            .iter()
            .map(|&(i, j)| {
                let (ki, kj) = (var[i], var[j]);
                let off = match (ki, kj) {
                    (Some(a), Some(b)) if a != b => {
                        let key = (a.max(b), a.min(b));
                        let idx = pairs
                            .binary_search_by_key(&(key.1, key.0), |&(r, c)| (c, r))
                            .expect("every free pair has a block");
                        Some((idx, a > b))
                    }
                    _ => None,
                };
                EdgeSlot { ki, kj, off }
            })
            .collect();
        Structure { n_free, var, off: pairs, slots }
    }
}

/// The assembled Gauss–Newton system in block form.
pub struct Normal<const D: usize> {
    pub diag: Vec<SMatrix<f64, D, D>>,
    pub off: Vec<SMatrix<f64, D, D>>,
    pub grad: Vec<SVector<f64, D>>,
}

impl<const D: usize> Normal<D> {
    pub fn zeros(st: &Structure) -> Self {
        Normal {
            diag: vec![SMatrix::zeros(); st.n_free],
            off: vec![SMatrix::zeros(); st.off.len()],
            grad: vec![SVector::zeros(); st.n_free],
        }
    }

    pub fn clear(&mut self) {
        self.diag.iter_mut().for_each(|m| m.fill(0.0));
        self.off.iter_mut().for_each(|m| m.fill(0.0));
        self.grad.iter_mut().for_each(|m| m.fill(0.0));
    }
}

/// Marquardt's damping `D = clamp(diag H, MIN_DIAGONAL, MAX_DIAGONAL)`.
pub const MIN_DIAGONAL: f64 = 1e-6;
pub const MAX_DIAGONAL: f64 = 1e32;

fn damping(h: f64, lambda: f64) -> f64 {
    lambda * h.clamp(MIN_DIAGONAL, MAX_DIAGONAL)
}

pub enum Solver {
    Dense,
    Sparse(Box<SparseSystem>),
}

pub struct SparseSystem {
    n: usize,
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    values: Vec<f64>,
    /// Off blocks of each block column, in row order (indices into `Structure::off`).
    col_blocks: Vec<Vec<usize>>,
    symbolic: SymbolicCholesky<usize>,
    l_values: Vec<f64>,
    buffer: MemBuffer,
}

/// A fill-reducing ordering of the vertex graph, expanded to D×D blocks (forward, inverse).
fn block_amd(st: &Structure, d: usize) -> Option<(Vec<usize>, Vec<usize>)> {
    let nb = st.n_free;
    let mut col_ptr = vec![0usize; nb + 1];
    for &(_, c) in &st.off {
        col_ptr[c + 1] += 1;
    }
    for b in 0..nb {
        col_ptr[b + 1] += col_ptr[b];
    }
    // `off` is sorted by (col, row): the rows of each column are already in order.
    let row_idx: Vec<usize> = st.off.iter().map(|&(r, _)| r).collect();
    let sym = SymbolicSparseColMatRef::new_checked(nb, nb, &col_ptr, None, &row_idx);
    let mut fwd = vec![0usize; nb];
    let mut inv = vec![0usize; nb];
    let mut mem = MemBuffer::try_new(amd::order_scratch::<usize>(nb, row_idx.len())).ok()?;
    amd::order(&mut fwd, &mut inv, sym, Default::default(), MemStack::new(&mut mem)).ok()?;
    let expand = |p: &[usize]| -> Vec<usize> {
        p.iter().flat_map(|&k| (0..d).map(move |c| d * k + c)).collect()
    };
    Some((expand(&fwd), expand(&inv)))
}

impl Solver {
    pub fn new<const D: usize>(st: &Structure, kind: LinearSolver) -> Option<Self> {
        let n = D * st.n_free;
        let dense = match kind {
            LinearSolver::Dense => true,
            LinearSolver::Sparse => false,
            LinearSolver::Auto => n <= DENSE_LIMIT,
        };
        if dense || n == 0 {
            return Some(Solver::Dense);
        }
        let mut col_blocks = vec![Vec::new(); st.n_free];
        for (idx, &(_, c)) in st.off.iter().enumerate() {
            col_blocks[c].push(idx);
        }
        let mut col_ptr = Vec::with_capacity(n + 1);
        let mut row_idx = Vec::new();
        col_ptr.push(0);
        for (b, blocks) in col_blocks.iter().enumerate() {
            for c in 0..D {
                row_idx.extend((c..D).map(|r| D * b + r));
                for &idx in blocks {
                    let a = st.off[idx].0;
                    row_idx.extend((0..D).map(|r| D * a + r));
                }
                col_ptr.push(row_idx.len());
            }
        }
        let (fwd, inv) = block_amd(st, D)?;
        let perm = PermRef::new_checked(&fwd, &inv, n);
        let sym = SymbolicSparseColMatRef::new_checked(n, n, &col_ptr, None, &row_idx);
        // The D×D blocks are dense: supernodes always pay off.
        let params = CholeskySymbolicParams {
            supernodal_flop_ratio_threshold: SupernodalThreshold::FORCE_SUPERNODAL,
            ..Default::default()
        };
        let symbolic =
            factorize_symbolic_cholesky(sym, Side::Lower, SymmetricOrdering::Custom(perm), params)
                .ok()?;
        let req = StackReq::any_of(&[
            symbolic.factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default()),
            symbolic.solve_in_place_scratch::<f64>(MAX_RHS, Par::Seq),
        ]);
        Some(Solver::Sparse(Box::new(SparseSystem {
            n,
            values: vec![0.0; row_idx.len()],
            l_values: vec![0.0; symbolic.len_val()],
            col_ptr,
            row_idx,
            col_blocks,
            symbolic,
            buffer: MemBuffer::try_new(req).ok()?,
        })))
    }

    pub fn is_sparse(&self) -> bool {
        matches!(self, Solver::Sparse(_))
    }

    /// Solves `(H + λ D) δ = −g`; `None` when the damped matrix is not positive definite.
    pub fn solve<const D: usize>(&mut self, st: &Structure, sys: &Normal<D>, lambda: f64) -> Option<Vec<f64>> {
        let mut x: Vec<f64> = sys.grad.iter().flat_map(|g| g.iter().map(|v| -v)).collect();
        self.solve_in_place(st, &sys.diag, &sys.off, lambda, &mut x, 1).then_some(x)
    }

    /// Overwrites the `ncols` column-major right-hand sides `rhs` with `(H + λ D)⁻¹ rhs`, `H`
    /// given by its blocks; false when the damped matrix is not positive definite or the
    /// result is not finite.
    pub fn solve_in_place<const D: usize>(
        &mut self,
        st: &Structure,
        diag: &[SMatrix<f64, D, D>],
        off: &[SMatrix<f64, D, D>],
        lambda: f64,
        rhs: &mut [f64],
        ncols: usize,
    ) -> bool {
        let n = D * st.n_free;
        debug_assert_eq!(rhs.len(), n * ncols);
        if n == 0 {
            return true;
        }
        match self {
            Solver::Dense => {
                let mut a = Mat::<f64>::zeros(n, n);
                for (b, m) in diag.iter().enumerate() {
                    for c in 0..D {
                        for r in 0..D {
                            a[(D * b + r, D * b + c)] = m[(r, c)];
                        }
                        a[(D * b + c, D * b + c)] += damping(m[(c, c)], lambda);
                    }
                }
                for (&(ra, cb), m) in st.off.iter().zip(off) {
                    for c in 0..D {
                        for r in 0..D {
                            a[(D * ra + r, D * cb + c)] = m[(r, c)];
                            a[(D * cb + c, D * ra + r)] = m[(r, c)];
                        }
                    }
                }
                let Ok(llt) = a.llt(Side::Lower) else { return false };
                llt.solve_in_place_with_conj(Conj::No, MatMut::from_column_major_slice_mut(rhs, n, ncols));
            }
            Solver::Sparse(s) => {
                let mut pos = 0;
                for (b, blocks) in s.col_blocks.iter().enumerate() {
                    let m = &diag[b];
                    for c in 0..D {
                        for r in c..D {
                            s.values[pos] = m[(r, c)];
                            pos += 1;
                        }
                        s.values[pos - (D - c)] += damping(m[(c, c)], lambda);
                        for &idx in blocks {
                            let o = &off[idx];
                            for r in 0..D {
                                s.values[pos] = o[(r, c)];
                                pos += 1;
                            }
                        }
                    }
                }
                debug_assert_eq!(pos, s.values.len());
                let sym = SymbolicSparseColMatRef::new_checked(s.n, s.n, &s.col_ptr, None, &s.row_idx);
                let a = SparseColMatRef::new(sym, &s.values);
                let Ok(llt) = s.symbolic.factorize_numeric_llt(
                    &mut s.l_values,
                    a,
                    Side::Lower,
                    LltRegularization::default(),
                    Par::Seq,
                    MemStack::new(&mut s.buffer),
                    Default::default(),
                ) else {
                    return false;
                };
                let mut solved = 0;
                while solved < ncols {
                    let k = (ncols - solved).min(MAX_RHS);
                    let cols = &mut rhs[n * solved..n * (solved + k)];
                    let x = MatMut::from_column_major_slice_mut(cols, n, k);
                    llt.solve_in_place_with_conj(Conj::No, x, Par::Seq, MemStack::new(&mut s.buffer));
                    solved += k;
                }
            }
        }
        rhs.iter().all(|v| v.is_finite())
    }
}
