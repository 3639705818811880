//! Schur-complement assembly of the damped normal equations and back-substitution.
//!
//! Unknowns: free poses (6 each, left perturbation) and points (D = 1 inverse depth or
//! D = 3 world point). With `H = [[B, E], [Eᵀ, C]]`, `g = Jᵀ W r`, the points are eliminated:
//! `S = B − E C⁻¹ Eᵀ`, `v = g_p − E C⁻¹ g_k`, `S δp = −v`, `δk = −C⁻¹ (g_k + Eᵀ δp)`.
//!
//! Parallelism is deterministic: per-point work runs in parallel with per-point outputs, and
//! each column of S is accumulated by one task in a fixed (point, edge) order, so the result is
//! bitwise independent of the thread count.

use super::linearize::EdgeLin;
use nalgebra::{SMatrix, SVector};
use rayon::prelude::*;

pub type Block = SMatrix<f64, 6, 6>;

/// Compressed rows: `items[offsets[i]..offsets[i + 1]]` belong to row i.
#[derive(Clone, Debug, Default)]
pub struct Csr {
    pub offsets: Vec<usize>,
    pub items: Vec<usize>,
}

impl Csr {
    pub fn from_lists(lists: Vec<Vec<usize>>) -> Self {
        let mut offsets = Vec::with_capacity(lists.len() + 1);
        offsets.push(0);
        let mut items = Vec::new();
        for l in lists {
            items.extend(l);
            offsets.push(items.len());
        }
        Csr { offsets, items }
    }
    pub fn row(&self, i: usize) -> &[usize] {
        &self.items[self.offsets[i]..self.offsets[i + 1]]
    }
    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.offsets.len() - 1
    }
}

/// The fixed structure of a problem: which unknowns each edge and point touch, and the block
/// pattern of S (lower triangle, column by column).
#[derive(Clone, Debug)]
pub struct Structure {
    pub n_free: usize,
    pub n_fixed: usize,
    /// Edges of each point.
    pub point_edges: Csr,
    /// Sorted free pose slots each point touches.
    pub point_slots: Csr,
    /// Points touching each slot.
    pub slot_points: Csr,
    /// Edges touching each slot.
    pub slot_edges: Csr,
    /// Row slots (≥ the column) of each column's blocks, sorted.
    pub column_rows: Csr,
}

impl Structure {
    pub fn slot(&self, pose: usize) -> Option<usize> {
        pose.checked_sub(self.n_fixed)
    }

    pub fn new(n_poses: usize, n_fixed: usize, n_points: usize, edges: &[(usize, usize, usize)]) -> Self {
        // edges: (point, host pose, target pose); host == target when there is one pose.
        let n_free = n_poses - n_fixed;
        let slot = |p: usize| p.checked_sub(n_fixed);
        let mut point_edges = vec![Vec::new(); n_points];
        let mut point_slots = vec![Vec::new(); n_points];
        let mut slot_edges = vec![Vec::new(); n_free];
        for (i, &(pt, h, t)) in edges.iter().enumerate() {
            point_edges[pt].push(i);
            for pose in [h, t] {
                if let Some(s) = slot(pose) {
                    point_slots[pt].push(s);
                }
            }
            if let Some(s) = slot(t) {
                slot_edges[s].push(i);
            }
            if h != t {
                if let Some(s) = slot(h) {
                    slot_edges[s].push(i);
                }
            }
        }
        let mut slot_points = vec![Vec::new(); n_free];
        let mut column_rows: Vec<Vec<usize>> = (0..n_free).map(|b| vec![b]).collect();
        for (pt, slots) in point_slots.iter_mut().enumerate() {
            slots.sort_unstable();
            slots.dedup();
            for (i, &b) in slots.iter().enumerate() {
                slot_points[b].push(pt);
                column_rows[b].extend_from_slice(&slots[i..]);
            }
        }
        for rows in column_rows.iter_mut() {
            rows.sort_unstable();
            rows.dedup();
        }
        Structure {
            n_free,
            n_fixed,
            point_edges: Csr::from_lists(point_edges),
            point_slots: Csr::from_lists(point_slots),
            slot_points: Csr::from_lists(slot_points),
            slot_edges: Csr::from_lists(slot_edges),
            column_rows: Csr::from_lists(column_rows),
        }
    }

    /// Index of block (a, b), a ≥ b, within column b.
    pub fn block_index(&self, a: usize, b: usize) -> usize {
        let rows = self.column_rows.row(b);
        rows.binary_search(&a).expect("block in pattern")
    }
}

/// What is kept of each point between assembly and back-substitution.
#[derive(Clone, Debug)]
pub struct PointSystem<const D: usize> {
    /// (C + damping)⁻¹, zero for a point with no active edge.
    pub c_inv: SMatrix<f64, D, D>,
    pub g: SVector<f64, D>,
    /// E_ak for each slot of `point_slots`, in the same order.
    pub e: Vec<SMatrix<f64, 6, D>>,
    /// Undamped diagonal of C (for the damping of the next try).
    pub c_diag: SVector<f64, D>,
}

fn point_jacobian<const D: usize>(lin: &EdgeLin) -> SMatrix<f64, 2, D> {
    // d_point is stored row-major 2×D.
    SMatrix::<f64, 2, D>::from_fn(|r, c| lin.d_point[r * D + c])
}

fn weighted(m: &SMatrix<f64, 2, 6>, w: &nalgebra::Vector2<f64>) -> SMatrix<f64, 2, 6> {
    let mut out = *m;
    for c in 0..6 {
        out[(0, c)] *= w.x;
        out[(1, c)] *= w.y;
    }
    out
}

/// Per-point blocks (parallel over points).
pub fn point_systems<const D: usize>(
    st: &Structure,
    lins: &[EdgeLin],
    lambda: f64,
    abs_damping: f64,
) -> Vec<PointSystem<D>> {
    (0..st.point_edges.rows())
        .into_par_iter()
        .map(|k| {
            let slots = st.point_slots.row(k);
            let mut c = SMatrix::<f64, D, D>::zeros();
            let mut g = SVector::<f64, D>::zeros();
            let mut e = vec![SMatrix::<f64, 6, D>::zeros(); slots.len()];
            for &ei in st.point_edges.row(k) {
                let l = &lins[ei];
                if !l.active {
                    continue;
                }
                let jp = point_jacobian::<D>(l);
                let wjp = SMatrix::<f64, 2, D>::from_fn(|r, cc| jp[(r, cc)] * l.w[r]);
                c += jp.transpose() * wjp;
                g += wjp.transpose() * l.residual;
                for (pose, jpose) in l.pose_jacobians() {
                    if let Some(s) = st.slot(pose) {
                        let idx = slots.binary_search(&s).expect("slot of point");
                        e[idx] += jpose.transpose() * wjp;
                    }
                }
            }
            let c_diag = c.diagonal();
            let mut damped = c;
            let mut any = false;
            for i in 0..D {
                any |= c_diag[i] > 0.0;
                damped[(i, i)] += lambda * c_diag[i] + abs_damping;
            }
            let c_inv = if any {
                damped.cholesky().map(|ch| ch.inverse()).unwrap_or_else(SMatrix::zeros)
            } else {
                SMatrix::zeros()
            };
            PointSystem { c_inv, g, e, c_diag }
        })
        .collect()
}

/// The reduced camera system: blocks of S per column (lower triangle) and the rhs v.
#[derive(Clone, Debug)]
pub struct Reduced {
    pub columns: Vec<Vec<Block>>,
    pub rhs: Vec<f64>,
}

/// Assembles S and v (parallel over columns, deterministic).
pub fn reduce<const D: usize>(
    st: &Structure,
    lins: &[EdgeLin],
    points: &[PointSystem<D>],
    lambda: f64,
    abs_damping: f64,
) -> Reduced {
    let cols: Vec<(Vec<Block>, SVector<f64, 6>)> = (0..st.n_free)
        .into_par_iter()
        .map(|b| {
            let rows = st.column_rows.row(b);
            let mut blocks = vec![Block::zeros(); rows.len()];
            let mut v = SVector::<f64, 6>::zeros();
            let find = |a: usize| rows.binary_search(&a).expect("block in pattern");
            for &ei in st.slot_edges.row(b) {
                let l = &lins[ei];
                if !l.active {
                    continue;
                }
                let jb = if st.slot(l.target) == Some(b) { &l.d_target } else { &l.d_host };
                let wjb = weighted(jb, &l.w);
                v += wjb.transpose() * l.residual;
                // Row poses a ≥ b among the edge's own poses.
                for (pose, ja) in l.pose_jacobians() {
                    if let Some(a) = st.slot(pose) {
                        if a >= b {
                            blocks[find(a)] += ja.transpose() * wjb;
                        }
                    }
                }
            }
            // Damping on the undamped B diagonal.
            let diag = blocks[0].diagonal();
            for i in 0..6 {
                blocks[0][(i, i)] += lambda * diag[i] + abs_damping;
            }
            // Schur complement: S_ab −= E_ak C_k⁻¹ E_bkᵀ, and v_b −= E_bk C_k⁻¹ g_k.
            for &k in st.slot_points.row(b) {
                let p = &points[k];
                let slots = st.point_slots.row(k);
                let ib = slots.binary_search(&b).expect("slot of point");
                let f_b = p.e[ib] * p.c_inv; // 6×D
                v -= f_b * p.g;
                for (ia, &a) in slots.iter().enumerate().skip(ib) {
                    blocks[find(a)] -= p.e[ia] * f_b.transpose();
                }
            }
            (blocks, v)
        })
        .collect();
    let mut rhs = Vec::with_capacity(6 * st.n_free);
    let mut columns = Vec::with_capacity(st.n_free);
    for (blocks, v) in cols {
        rhs.extend_from_slice(v.as_slice());
        columns.push(blocks);
    }
    Reduced { columns, rhs }
}

/// Point updates from the pose update (parallel over points).
pub fn back_substitute<const D: usize>(st: &Structure, points: &[PointSystem<D>], dpose: &[f64]) -> Vec<SVector<f64, D>> {
    (0..points.len())
        .into_par_iter()
        .map(|k| {
            let p = &points[k];
            let mut rhs = p.g;
            for (i, &s) in st.point_slots.row(k).iter().enumerate() {
                let d = SVector::<f64, 6>::from_column_slice(&dpose[6 * s..6 * s + 6]);
                rhs += p.e[i].transpose() * d;
            }
            -(p.c_inv * rhs)
        })
        .collect()
}
