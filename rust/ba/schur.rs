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
use crate::camera::RelativePose;
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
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
    /// Distinct (host, target) pose pairs of the edges, and each edge's pair.
    pub pairs: Vec<(usize, usize)>,
    pub edge_pair: Vec<usize>,
    pub pair_edges: Csr,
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
        for (pt, slots) in point_slots.iter_mut().enumerate() {
            slots.sort_unstable();
            slots.dedup();
            for &b in slots.iter() {
                slot_points[b].push(pt);
            }
        }
        // Block rows of each column: the diagonal, plus every slot seen with it by a point.
        let mut mark = vec![usize::MAX; n_free];
        let column_rows: Vec<Vec<usize>> = (0..n_free)
            .map(|b| {
                let mut rows = vec![b];
                mark[b] = b;
                for &pt in &slot_points[b] {
                    for &a in point_slots[pt].iter().filter(|&&a| a > b) {
                        if mark[a] != b {
                            mark[a] = b;
                            rows.push(a);
                        }
                    }
                }
                rows.sort_unstable();
                rows
            })
            .collect();
        let mut pair_index = std::collections::HashMap::new();
        let mut pairs = Vec::new();
        let mut pair_edges: Vec<Vec<usize>> = Vec::new();
        let edge_pair = edges
            .iter()
            .enumerate()
            .map(|(i, &(_, h, t))| {
                let idx = *pair_index.entry((h, t)).or_insert_with(|| {
                    pairs.push((h, t));
                    pair_edges.push(Vec::new());
                    pairs.len() - 1
                });
                pair_edges[idx].push(i);
                idx
            })
            .collect();
        Structure {
            n_free,
            n_fixed,
            point_edges: Csr::from_lists(point_edges),
            point_slots: Csr::from_lists(point_slots),
            slot_points: Csr::from_lists(slot_points),
            slot_edges: Csr::from_lists(slot_edges),
            column_rows: Csr::from_lists(column_rows),
            pairs,
            edge_pair,
            pair_edges: Csr::from_lists(pair_edges),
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
}

/// The points' blocks: per point C⁻¹ and g, and the E blocks laid out like
/// `Structure::point_slots.items` (E_ak for each slot a of point k).
#[derive(Clone, Debug)]
pub struct PointBlocks<const D: usize> {
    pub points: Vec<PointSystem<D>>,
    pub e: Vec<SMatrix<f64, 6, D>>,
}

impl<const D: usize> PointBlocks<D> {
    pub fn e_of(&self, st: &Structure, k: usize) -> &[SMatrix<f64, 6, D>] {
        &self.e[st.point_slots.offsets[k]..st.point_slots.offsets[k + 1]]
    }
}

fn point_jacobian<const D: usize>(lin: &EdgeLin) -> SMatrix<f64, 2, D> {
    // d_point is stored row-major 2×D.
    SMatrix::<f64, 2, D>::from_fn(|r, c| lin.d_point[r * D + c])
}

/// Per-point blocks (parallel over points). The host block of an inverse-depth edge uses
/// `J_h = −J_t Ad`, so `E_hk −= Adᵀ (J_tᵀ W J_p)`.
pub fn point_systems<const D: usize>(
    st: &Structure,
    lins: &[EdgeLin],
    rel: &[RelativePose],
    lambda: f64,
    abs_damping: f64,
) -> PointBlocks<D> {
    let mut e = vec![SMatrix::<f64, 6, D>::zeros(); st.point_slots.items.len()];
    let mut chunks: Vec<&mut [SMatrix<f64, 6, D>]> = Vec::with_capacity(st.point_slots.rows());
    let mut rest = e.as_mut_slice();
    for k in 0..st.point_slots.rows() {
        let (head, tail) = rest.split_at_mut(st.point_slots.row(k).len());
        chunks.push(head);
        rest = tail;
    }
    let points = chunks
        .into_par_iter()
        .enumerate()
        .map(|(k, e)| {
            let slots = st.point_slots.row(k);
            let mut c = SMatrix::<f64, D, D>::zeros();
            let mut g = SVector::<f64, D>::zeros();
            for &ei in st.point_edges.row(k) {
                let l = &lins[ei];
                if !l.active {
                    continue;
                }
                let jp = point_jacobian::<D>(l);
                let wjp = SMatrix::<f64, 2, D>::from_fn(|r, cc| jp[(r, cc)] * l.w[r]);
                c += jp.transpose() * wjp;
                g += wjp.transpose() * l.residual;
                let u = l.d_target.transpose() * wjp; // J_tᵀ W J_p, 6×D
                if let Some(s) = st.slot(l.target) {
                    e[slots.binary_search(&s).expect("slot of point")] += u;
                }
                if l.host != l.target {
                    if let Some(s) = st.slot(l.host) {
                        let ad = &rel[st.edge_pair[ei]].adjoint;
                        e[slots.binary_search(&s).expect("slot of point")] -= ad.transpose() * u;
                    }
                }
            }
            let mut damped = c;
            let mut any = false;
            for i in 0..D {
                any |= c[(i, i)] > 0.0;
                damped[(i, i)] += lambda * c[(i, i)] + abs_damping;
            }
            let c_inv = if any {
                damped.cholesky().map(|ch| ch.inverse()).unwrap_or_else(SMatrix::zeros)
            } else {
                SMatrix::zeros()
            };
            PointSystem { c_inv, g }
        })
        .collect();
    PointBlocks { points, e }
}

/// Pose blocks `B` (lower triangle, per column of the pattern) and the pose gradient.
#[derive(Clone, Debug)]
pub struct PoseSystem {
    pub columns: Vec<Vec<Block>>,
    pub g: Vec<f64>,
}

/// Assembles B and g_p per (host, target) pair: with `J_h = −J_t Ad(T_th)` every edge of a
/// pair adds only `A = J_tᵀ W J_t` and `J_tᵀ W r`; the pair then contributes
/// `B_tt += A`, `B_hh += Adᵀ A Ad`, `B_th −= A Ad`, `g_h −= Adᵀ (J_tᵀ W r)`.
pub fn assemble_poses(st: &Structure, lins: &[EdgeLin], rel: &[RelativePose]) -> PoseSystem {
    // Edges are streamed in storage order (pairs interleave there, so walking a pair's
    // edges would miss the cache) in fixed-size chunks, each with its own per-pair sums,
    // reduced in chunk order: deterministic for any thread count.
    const CHUNK: usize = 2048;
    let n_pairs = st.pairs.len();
    let partial: Vec<Vec<(Block, SVector<f64, 6>)>> = lins
        .par_chunks(CHUNK)
        .enumerate()
        .map(|(c, chunk)| {
            let mut sums = vec![(Block::zeros(), SVector::<f64, 6>::zeros()); n_pairs];
            for (i, l) in chunk.iter().enumerate() {
                if !l.active {
                    continue;
                }
                let (a, g) = &mut sums[st.edge_pair[c * CHUNK + i]];
                // Two rank-1 updates on full 6×6 columns vectorise better than a triangle.
                let j0 = l.d_target.row(0).transpose();
                let j1 = l.d_target.row(1).transpose();
                let (w0, w1) = (l.w.x, l.w.y);
                *a += (w0 * j0) * j0.transpose() + (w1 * j1) * j1.transpose();
                *g += j0 * (w0 * l.residual.x) + j1 * (w1 * l.residual.y);
            }
            sums
        })
        .collect();
    let sums: Vec<(Block, SVector<f64, 6>)> = (0..n_pairs)
        .map(|p| {
            let mut a = Block::zeros();
            let mut g = SVector::<f64, 6>::zeros();
            for part in &partial {
                a += part[p].0;
                g += part[p].1;
            }
            (a, g)
        })
        .collect();
    let mut columns: Vec<Vec<Block>> =
        (0..st.n_free).map(|b| vec![Block::zeros(); st.column_rows.row(b).len()]).collect();
    let mut gp = vec![0.0; 6 * st.n_free];
    let mut add_g = |slot: usize, v: &SVector<f64, 6>| {
        for i in 0..6 {
            gp[6 * slot + i] += v[i];
        }
    };
    for (p, &(h, t)) in st.pairs.iter().enumerate() {
        let (a, g) = &sums[p];
        if h == t {
            // World points (one pose per edge); inverse-depth self edges are never active.
            if let Some(s) = st.slot(t) {
                columns[s][0] += a;
                add_g(s, g);
            }
            continue;
        }
        let ad = &rel[p].adjoint;
        let (sh, stt) = (st.slot(h), st.slot(t));
        if let Some(s) = stt {
            columns[s][0] += a;
            add_g(s, g);
        }
        if let Some(s) = sh {
            columns[s][0] += ad.transpose() * a * ad;
            add_g(s, &-(ad.transpose() * g));
        }
        if let (Some(sh), Some(stt)) = (sh, stt) {
            let cross = -(a * ad); // rows of t, columns of h
            if stt > sh {
                let i = st.block_index(stt, sh);
                columns[sh][i] += cross;
            } else {
                let i = st.block_index(sh, stt);
                columns[stt][i] += cross.transpose();
            }
        }
    }
    PoseSystem { columns, g: gp }
}

/// The reduced camera system as blocks of S per column (lower triangle) and the rhs v.
#[derive(Clone, Debug)]
pub struct Reduced {
    pub columns: Vec<Vec<Block>>,
    pub rhs: Vec<f64>,
}

fn damp(block: &mut Block, lambda: f64, abs_damping: f64) {
    for i in 0..6 {
        block[(i, i)] += lambda * block[(i, i)] + abs_damping;
    }
}

/// `v = g_p − Σ_k E_k C_k⁻¹ g_k`.
fn reduced_rhs<const D: usize>(st: &Structure, g: &[f64], blocks: &PointBlocks<D>) -> Vec<f64> {
    let mut v = g.to_vec();
    for (k, p) in blocks.points.iter().enumerate() {
        let cg = p.c_inv * p.g;
        let e = blocks.e_of(st, k);
        for (i, &s) in st.point_slots.row(k).iter().enumerate() {
            let d = e[i] * cg;
            for r in 0..6 {
                v[6 * s + r] -= d[r];
            }
        }
    }
    v
}

/// Sparse path: S block by block (parallel over columns, deterministic).
pub fn reduce_blocks<const D: usize>(
    st: &Structure,
    poses: PoseSystem,
    blocks: &PointBlocks<D>,
    lambda: f64,
    abs_damping: f64,
) -> Reduced {
    let rhs = reduced_rhs(st, &poses.g, blocks);
    let columns: Vec<Vec<Block>> = poses
        .columns
        .into_par_iter()
        .enumerate()
        .map(|(b, mut out)| {
            damp(&mut out[0], lambda, abs_damping);
            let rows = st.column_rows.row(b);
            for &k in st.slot_points.row(b) {
                let p = &blocks.points[k];
                let e = blocks.e_of(st, k);
                let slots = st.point_slots.row(k);
                let ib = slots.binary_search(&b).expect("slot of point");
                let f_b = e[ib] * p.c_inv;
                let mut cursor = 0;
                for (ia, &a) in slots.iter().enumerate().skip(ib) {
                    // Both lists are sorted: advance instead of searching.
                    while rows[cursor] != a {
                        cursor += 1;
                    }
                    out[cursor] -= e[ia] * f_b.transpose();
                }
            }
            out
        })
        .collect();
    Reduced { columns, rhs }
}

/// The symmetric dense matrix of lower-triangle blocks.
pub fn blocks_to_dense(st: &Structure, columns: &[Vec<Block>]) -> Mat<f64> {
    let n = 6 * st.n_free;
    let mut s = Mat::<f64>::zeros(n, n);
    for (b, blocks) in columns.iter().enumerate() {
        for (blk, &a) in blocks.iter().zip(st.column_rows.row(b)) {
            for c in 0..6 {
                for r in 0..6 {
                    s[(6 * a + r, 6 * b + c)] = blk[(r, c)];
                    s[(6 * b + c, 6 * a + r)] = blk[(r, c)];
                }
            }
        }
    }
    s
}

/// Dense path: `S = B − Ẽ Ẽᵀ` with `Ẽ_k = E_k L_k`, `C_k⁻¹ = L_k L_kᵀ`, as one matrix product.
pub fn reduce_dense<const D: usize>(
    st: &Structure,
    poses: PoseSystem,
    blocks: &PointBlocks<D>,
    lambda: f64,
    abs_damping: f64,
) -> (Mat<f64>, Vec<f64>) {
    let n = 6 * st.n_free;
    let rhs = reduced_rhs(st, &poses.g, blocks);
    let mut columns = poses.columns;
    for blocks in columns.iter_mut() {
        damp(&mut blocks[0], lambda, abs_damping);
    }
    let mut s = blocks_to_dense(st, &columns);
    let mut e_tilde = Mat::<f64>::zeros(n, D * blocks.points.len());
    for (k, p) in blocks.points.iter().enumerate() {
        let Some(l) = p.c_inv.cholesky().map(|c| c.l()) else { continue };
        let e = blocks.e_of(st, k);
        for (i, &slot) in st.point_slots.row(k).iter().enumerate() {
            let el = e[i] * l;
            for c in 0..D {
                for r in 0..6 {
                    e_tilde[(6 * slot + r, D * k + c)] = el[(r, c)];
                }
            }
        }
    }
    matmul(s.as_mut(), Accum::Add, e_tilde.as_ref(), e_tilde.transpose(), -1.0, Par::Seq);
    (s, rhs)
}

/// Point updates from the pose update (parallel over points).
pub fn back_substitute<const D: usize>(st: &Structure, blocks: &PointBlocks<D>, dpose: &[f64]) -> Vec<SVector<f64, D>> {
    (0..blocks.points.len())
        .into_par_iter()
        .map(|k| {
            let p = &blocks.points[k];
            let e = blocks.e_of(st, k);
            let mut rhs = p.g;
            for (i, &s) in st.point_slots.row(k).iter().enumerate() {
                let d = SVector::<f64, 6>::from_column_slice(&dpose[6 * s..6 * s + 6]);
                rhs += e[i].transpose() * d;
            }
            -(p.c_inv * rhs)
        })
        .collect()
}
