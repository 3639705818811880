//! Fused linearisation and Schur-complement elimination of the damped normal equations.
//!
//! Unknowns: free poses (6 each, left perturbation) and points (D = 1 inverse depth or
//! D = 3 world point). With `H = [[B, E], [Eᵀ, C]]`, `g = Jᵀ W r`, the points are eliminated:
//! `S = B − E C⁻¹ Eᵀ`, `v = g_p − E C⁻¹ g_k`, `S δp = −v`, `δk = −C⁻¹ (g_k + Eᵀ δp)`.
//!
//! One pass per point (`Linearization::compute`) evaluates every edge of the point (residual,
//! mask, robust weight, analytic Jacobians, kept only in registers) and accumulates the
//! λ-independent pieces: C_k, g_k, the E blocks of the point, and per (host, target) pair
//! `A = J_tᵀ W J_t` and `J_tᵀ W r`, from which B and g_p follow. A rejected step then only
//! redoes the λ-dependent elimination (`DenseStep` / `SparseStep`), not the linearisation.
//!
//! Parallelism is deterministic: points are cut into chunks whose size depends only on the
//! problem, per-point outputs are disjoint, per-pair partial sums are kept per chunk and
//! reduced in chunk order, and each column of a sparse S is accumulated by one task in a
//! fixed (point, edge) order. Small problems run the same chunks serially (rayon's overhead
//! is then larger than the work), so the result is bitwise independent of the thread count.

use super::problem::{Options, Problem};
use crate::camera::{pose_jacobian, RelativePose};
use crate::lie::SE3;
use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::cholesky::llt;
use faer::linalg::matmul::matmul;
use faer::{Accum, Conj, MatMut, MatRef, Par};
use nalgebra::{SMatrix, SVector, Vector2, Vector3, Vector6};
use rayon::prelude::*;
use crate::simd::with_avx2_twin;
use std::ops::Range;

pub type Block = SMatrix<f64, 6, 6>;

/// Edges below which the per-point passes run serially.
pub const PARALLEL_MIN_EDGES: usize = 20_000;
/// Whether a problem with this many edges runs its per-point passes on the rayon pool.
pub fn runs_parallel(n_edges: usize) -> bool {
    n_edges >= PARALLEL_MIN_EDGES && rayon::current_num_threads() > 1
}

/// Target number of edges per chunk of points (fixes the summation order).
const CHUNK_EDGES: usize = 2048;
const NONE: u32 = u32::MAX;

/// Compressed rows: `items[offsets[i]..offsets[i + 1]]` belong to row i.
#[derive(Clone, Debug, Default)]
pub struct Csr {
    pub offsets: Vec<usize>,
    pub items: Vec<usize>,
}

impl Csr {
    /// Rows `0..n_rows` from `(row, item)` entries, items in entry order within a row.
    pub fn group(n_rows: usize, entries: impl Iterator<Item = (usize, usize)> + Clone) -> Self {
        let mut offsets = vec![0; n_rows + 1];
        for (r, _) in entries.clone() {
            offsets[r + 1] += 1;
        }
        for i in 0..n_rows {
            offsets[i + 1] += offsets[i];
        }
        let mut cursor = offsets.clone();
        let mut items = vec![0; offsets[n_rows]];
        for (r, item) in entries {
            items[cursor[r]] = item;
            cursor[r] += 1;
        }
        Csr { offsets, items }
    }
    pub fn row(&self, i: usize) -> &[usize] {
        &self.items[self.offsets[i]..self.offsets[i + 1]]
    }
    pub fn range(&self, i: usize) -> Range<usize> {
        self.offsets[i]..self.offsets[i + 1]
    }
    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.offsets.len() - 1
    }
}

/// One edge as seen from its point: the edge, its pair, and the local indices (within the
/// point's `point_slots` row) of its target and host slots (`u32::MAX`: fixed pose / none).
#[derive(Clone, Copy, Debug)]
pub struct EdgeRef {
    pub edge: u32,
    pub pair: u32,
    pub target_slot: u32,
    pub host_slot: u32,
}

/// The fixed structure of a problem: which unknowns each edge and point touch, and the block
/// pattern of S (lower triangle, column by column).
#[derive(Clone, Debug)]
pub struct Structure {
    pub n_free: usize,
    pub n_fixed: usize,
    /// Edges of each point.
    pub point_edges: Csr,
    /// `point_edges.items` with their pair and local slots.
    pub point_edge_refs: Vec<EdgeRef>,
    /// Sorted free pose slots each point touches.
    pub point_slots: Csr,
    /// Points touching each slot.
    pub slot_points: Csr,
    /// Row slots (≥ the column) of each column's blocks, sorted.
    pub column_rows: Csr,
    /// Distinct (host, target) pose pairs of the edges, and each edge's pair.
    pub pairs: Vec<(usize, usize)>,
    pub edge_pair: Vec<usize>,
    /// Fixed chunks of points for the per-point passes.
    pub chunks: Vec<Range<usize>>,
    /// Whether the per-point passes run on the rayon pool.
    pub parallel: bool,
}

impl Structure {
    pub fn slot(&self, pose: usize) -> Option<usize> {
        pose.checked_sub(self.n_fixed)
    }

    pub fn new(n_poses: usize, n_fixed: usize, n_points: usize, edges: &[(usize, usize, usize)]) -> Self {
        // edges: (point, host pose, target pose); host == target when there is one pose.
        let n_free = n_poses - n_fixed;
        let slot = |p: usize| p.checked_sub(n_fixed);
        // Compressed rows built by counting sorts (no per-point allocations: this runs on
        // every solve).
        let point_edges = Csr::group(n_points, edges.iter().enumerate().map(|(i, e)| (e.0, i)));
        let mut point_slots = Csr { offsets: Vec::with_capacity(n_points + 1), items: Vec::new() };
        point_slots.offsets.push(0);
        // `seen[s] == k`: slot s is already listed for point k.
        let mut seen = vec![usize::MAX; n_free];
        for k in 0..n_points {
            let start = point_slots.items.len();
            for &i in point_edges.row(k) {
                let (_, h, t) = edges[i];
                for pose in [h, t] {
                    if let Some(s) = slot(pose) {
                        if seen[s] != k {
                            seen[s] = k;
                            point_slots.items.push(s);
                        }
                    }
                }
            }
            point_slots.items[start..].sort_unstable();
            point_slots.offsets.push(point_slots.items.len());
        }
        let slot_points = Csr::group(n_free, (0..n_points).flat_map(|k| point_slots.row(k).iter().map(move |&s| (s, k))));
        // Block rows of each column: the diagonal, plus every slot seen with it by a point.
        let mut mark = vec![usize::MAX; n_free];
        let mut column_rows = Csr { offsets: Vec::with_capacity(n_free + 1), items: Vec::new() };
        column_rows.offsets.push(0);
        for b in 0..n_free {
            let start = column_rows.items.len();
            column_rows.items.push(b);
            mark[b] = b;
            for &pt in slot_points.row(b) {
                if column_rows.items.len() - start == n_free - b {
                    break; // every later slot is in already (dense windows get here fast)
                }
                for &a in point_slots.row(pt).iter().filter(|&&a| a > b) {
                    if mark[a] != b {
                        mark[a] = b;
                        column_rows.items.push(a);
                    }
                }
            }
            column_rows.items[start..].sort_unstable();
            column_rows.offsets.push(column_rows.items.len());
        }
        // Pairs: a dense (host, target) table instead of hashing each edge.
        let mut pair_of = vec![NONE; n_poses * n_poses];
        let mut pairs = Vec::new();
        let edge_pair: Vec<usize> = edges
            .iter()
            .map(|&(_, h, t)| {
                let cell = &mut pair_of[h * n_poses + t];
                if *cell == NONE {
                    *cell = pairs.len() as u32;
                    pairs.push((h, t));
                }
                *cell as usize
            })
            .collect();
        let mut point_edge_refs = Vec::with_capacity(edges.len());
        for k in 0..n_points {
            let slots = point_slots.row(k);
            let local = |pose: usize| {
                slot(pose).map_or(NONE, |s| slots.binary_search(&s).expect("slot of point") as u32)
            };
            for &ei in point_edges.row(k) {
                let (_, h, t) = edges[ei];
                point_edge_refs.push(EdgeRef {
                    edge: ei as u32,
                    pair: edge_pair[ei] as u32,
                    target_slot: local(t),
                    host_slot: if h != t { local(h) } else { NONE },
                });
            }
        }
        let per_chunk = (CHUNK_EDGES * n_points).div_ceil(edges.len().max(1)).max(16);
        let chunks = (0..n_points.div_ceil(per_chunk))
            .map(|c| c * per_chunk..((c + 1) * per_chunk).min(n_points))
            .collect();
        Structure {
            n_free,
            n_fixed,
            point_edges,
            point_edge_refs,
            point_slots,
            slot_points,
            column_rows,
            pairs,
            edge_pair,
            chunks,
            parallel: runs_parallel(edges.len()),
        }
    }

    /// Index of block (a, b), a ≥ b, within column b.
    pub fn block_index(&self, a: usize, b: usize) -> usize {
        let rows = self.column_rows.row(b);
        rows.binary_search(&a).expect("block in pattern")
    }

    /// Index of block (a, b), a ≥ b, in the flat block storage (`column_rows` order).
    pub fn flat_block(&self, a: usize, b: usize) -> usize {
        self.column_rows.offsets[b] + self.block_index(a, b)
    }
}

/// Runs `f` on every item, on the rayon pool when `parallel`. Items own disjoint outputs, so
/// the result does not depend on the schedule.
fn for_each<T: Send>(items: Vec<T>, parallel: bool, f: impl Fn(T) + Sync + Send) {
    if parallel {
        items.into_par_iter().for_each(f);
    } else {
        items.into_iter().for_each(f);
    }
}

/// Splits `s` into consecutive pieces ending at `ends` (absolute, increasing).
fn split_at_ends<T>(mut s: &mut [T], ends: impl Iterator<Item = usize>) -> Vec<&mut [T]> {
    let mut at = 0;
    let mut out = Vec::new();
    for end in ends {
        let (head, tail) = s.split_at_mut(end - at);
        out.push(head);
        s = tail;
        at = end;
    }
    out
}

/// Huber on the whitened squared norm s: returns (ρ(s), ρ'(s)).
#[inline]
fn huber(s: f64, delta: f64) -> (f64, f64) {
    if delta == f64::INFINITY {
        return (s, 1.0);
    }
    let r = s.sqrt();
    if r <= delta {
        (s, 1.0)
    } else {
        (2.0 * delta * r - delta * delta, delta / r)
    }
}

/// The lower triangle of a symmetric 6×6 block, column by column.
pub type Packed = [f64; 21];

fn unpack(p: &Packed) -> Block {
    let mut a = Block::zeros();
    let mut idx = 0;
    for c in 0..6 {
        for r in c..6 {
            a[(r, c)] = p[idx];
            a[(c, r)] = p[idx];
            idx += 1;
        }
    }
    a
}

/// Per chunk of points: per-pair (A packed, J_tᵀ W r) partial sums, cost, active edges.
type ChunkSums = (Vec<(Packed, Vector6<f64>)>, f64, usize);

/// The λ-independent pieces of the normal equations at one state, plus the per-edge
/// residual, mask and robust weight there (in `point_edges` order).
pub struct Linearization<const D: usize> {
    pub c: Vec<SMatrix<f64, D, D>>,
    pub g: Vec<SVector<f64, D>>,
    /// E blocks of each point, laid out like `Structure::point_slots.items`.
    pub e: Vec<SMatrix<f64, 6, D>>,
    pub residual: Vec<Vector2<f64>>,
    pub robust: Vec<f64>,
    pub active: Vec<bool>,
    /// Per chunk: per-pair (A, J_tᵀ W r) partial sums, cost and active count.
    partial: Vec<ChunkSums>,
    /// B in flat block storage (`column_rows` order, lower triangle) and g_p.
    pub b: Vec<Block>,
    pub gp: Vec<f64>,
    /// Relative poses of the pairs (world points: the camera's own rotation and translation).
    pub rel: Vec<RelativePose>,
    pub cost: f64,
    pub n_active: usize,
    /// C, E and B are from an earlier state (`swap_gradient`); `refresh` recomputes them.
    stale: bool,
}

/// What a pass reads besides the state.
pub struct Context<'a> {
    pub st: &'a Structure,
    pub problem: &'a Problem,
    pub opts: &'a Options,
    /// Inverse depth: host frame and host pixel of each point (empty for world points).
    pub host: &'a [usize],
    pub pixel: &'a [Vector2<f64>],
}

impl<const D: usize> Linearization<D> {
    pub fn new(st: &Structure) -> Self {
        let mut lin = Linearization {
            c: Vec::new(),
            g: Vec::new(),
            e: Vec::new(),
            residual: Vec::new(),
            robust: Vec::new(),
            active: Vec::new(),
            partial: Vec::new(),
            b: Vec::new(),
            gp: Vec::new(),
            rel: Vec::new(),
            cost: 0.0,
            n_active: 0,
            stale: false,
        };
        lin.reset(st);
        lin
    }

    /// Sizes every buffer for `st`, reusing the allocations (`compute` overwrites them all).
    pub fn reset(&mut self, st: &Structure) {
        // Only resized, not cleared: every pass overwrites them all before they are read
        // (zeroing the megabytes of a pooled workspace cost ~2 % of a window solve).
        fn fit<T: Clone>(v: &mut Vec<T>, n: usize, fill: T) {
            v.truncate(n);
            v.resize(n, fill);
        }
        let n_pe = st.point_edges.items.len();
        let n_pts = st.point_edges.rows();
        fit(&mut self.c, n_pts, SMatrix::zeros());
        fit(&mut self.g, n_pts, SVector::zeros());
        fit(&mut self.e, st.point_slots.items.len(), SMatrix::zeros());
        fit(&mut self.residual, n_pe, Vector2::zeros());
        fit(&mut self.robust, n_pe, 0.0);
        fit(&mut self.active, n_pe, false);
        self.partial.resize_with(st.chunks.len(), || (Vec::new(), 0.0, 0));
        for part in &mut self.partial {
            fit(&mut part.0, st.pairs.len(), ([0.0; 21], Vector6::zeros()));
        }
        fit(&mut self.b, st.column_rows.items.len(), Block::zeros());
        fit(&mut self.gp, 6 * st.n_free, 0.0);
        let identity = RelativePose { rotation: Default::default(), translation: Vector3::zeros(), adjoint: Block::zeros() };
        fit(&mut self.rel, st.pairs.len(), identity);
        self.cost = 0.0;
        self.n_active = 0;
        self.stale = false;
    }

    /// Bytes held by the buffers.
    pub fn heap_bytes(&self) -> usize {
        use std::mem::size_of_val;
        size_of_val(self.c.as_slice())
            + size_of_val(self.g.as_slice())
            + size_of_val(self.e.as_slice())
            + size_of_val(self.residual.as_slice())
            + size_of_val(self.robust.as_slice())
            + size_of_val(self.active.as_slice())
            + self.partial.iter().map(|p| size_of_val(p.0.as_slice())).sum::<usize>()
            + size_of_val(self.b.as_slice())
            + size_of_val(self.gp.as_slice())
            + size_of_val(self.rel.as_slice())
    }

    /// Linearises every edge at (`poses`, `x`) and accumulates the normal equations.
    pub fn compute(&mut self, ctx: &Context, poses: &[SE3], x: &[SVector<f64, D>]) {
        self.compute_with::<true>(ctx, poses, x);
    }

    /// Only the cost, the gradients (g_k, g_p) and the per-edge residual, mask and robust
    /// weight at (`poses`, `x`), for chord steps (`ba::run`): C, E and B keep what they held
    /// (stale; the frozen system lives in `DenseStep`).
    pub fn compute_gradient(&mut self, ctx: &Context, poses: &[SE3], x: &[SVector<f64, D>]) {
        self.compute_with::<false>(ctx, poses, x);
    }

    /// Takes `other`'s cost, gradients and per-edge state (`compute_gradient`'s outputs),
    /// leaving C, E and B as they are.
    pub fn swap_gradient(&mut self, other: &mut Self) {
        std::mem::swap(&mut self.g, &mut other.g);
        std::mem::swap(&mut self.gp, &mut other.gp);
        std::mem::swap(&mut self.residual, &mut other.residual);
        std::mem::swap(&mut self.robust, &mut other.robust);
        std::mem::swap(&mut self.active, &mut other.active);
        std::mem::swap(&mut self.rel, &mut other.rel);
        std::mem::swap(&mut self.cost, &mut other.cost);
        std::mem::swap(&mut self.n_active, &mut other.n_active);
        self.stale = true;
    }

    /// A full linearisation at (`poses`, `x`) if chord steps left C, E and B stale (the
    /// state must be the one of the last `swap_gradient`).
    pub fn refresh(&mut self, ctx: &Context, poses: &[SE3], x: &[SVector<f64, D>]) {
        if self.stale {
            self.compute(ctx, poses, x);
        }
    }

    fn compute_with<const FULL: bool>(&mut self, ctx: &Context, poses: &[SE3], x: &[SVector<f64, D>]) {
        let st = ctx.st;
        for (r, &(h, t)) in self.rel.iter_mut().zip(&st.pairs) {
            if D == 1 {
                *r = RelativePose::new(&poses[h], &poses[t]);
            } else {
                // World points: the adjoint is unused.
                r.rotation = poses[t].rot.matrix();
                r.translation = poses[t].t;
            }
        }
        let rel = &self.rel;
        let ends = || st.chunks.iter().map(|r| r.end);
        let items: Vec<_> = st
            .chunks
            .iter()
            .cloned()
            .zip(split_at_ends(&mut self.c, ends()))
            .zip(split_at_ends(&mut self.g, ends()))
            .zip(split_at_ends(&mut self.e, ends().map(|k| st.point_slots.offsets[k])))
            .zip(split_at_ends(&mut self.residual, ends().map(|k| st.point_edges.offsets[k])))
            .zip(split_at_ends(&mut self.robust, ends().map(|k| st.point_edges.offsets[k])))
            .zip(split_at_ends(&mut self.active, ends().map(|k| st.point_edges.offsets[k])))
            .zip(self.partial.iter_mut())
            .map(|(((((((r, c), g), e), res), rob), act), part)| (r, c, g, e, res, rob, act, part))
            .collect();
        for_each(items, st.parallel, |(range, c, g, e, res, rob, act, part)| {
            linearize_chunk_dispatch::<D, FULL>(ctx, x, rel, range, c, g, e, res, rob, act, part);
        });
        self.cost = self.partial.iter().map(|p| p.1).sum();
        self.n_active = self.partial.iter().map(|p| p.2).sum();
        self.assemble_poses::<FULL>(st);
        if FULL {
            self.stale = false;
        }
    }

    /// B and g_p from the pair sums: with `J_h = −J_t Ad(T_th)` the pair (h, t) contributes
    /// `B_tt += A`, `B_hh += Adᵀ A Ad`, `B_th −= A Ad`, `g_t += b`, `g_h −= Adᵀ b`
    /// (only g_p when not `FULL`).
    fn assemble_poses<const FULL: bool>(&mut self, st: &Structure) {
        if FULL {
            self.b.fill(Block::zeros());
        }
        self.gp.fill(0.0);
        let gp = &mut self.gp;
        let mut add_g = |slot: usize, v: &Vector6<f64>| {
            for i in 0..6 {
                gp[6 * slot + i] += v[i];
            }
        };
        for (p, &(h, t)) in st.pairs.iter().enumerate() {
            // World points have one pose per edge (h == t); inverse-depth self edges are
            // never active.
            let (sh, stt) = if h == t { (None, st.slot(t)) } else { (st.slot(h), st.slot(t)) };
            let ad = &self.rel[p].adjoint;
            let g = self.partial.iter().fold(Vector6::zeros(), |acc, part| acc + part.0[p].1);
            if let Some(s) = stt {
                add_g(s, &g);
            }
            if let Some(s) = sh {
                add_g(s, &-(ad.transpose() * g));
            }
            if !FULL {
                continue;
            }
            let mut packed = [0.0; 21];
            for part in &self.partial {
                for (o, v) in packed.iter_mut().zip(&part.0[p].0) {
                    *o += v;
                }
            }
            let a = unpack(&packed);
            if let Some(s) = stt {
                self.b[st.column_rows.offsets[s]] += a;
            }
            if let Some(s) = sh {
                let atad = ad.transpose() * a;
                self.b[st.column_rows.offsets[s]] += atad * ad;
            }
            if let (Some(sh), Some(stt)) = (sh, stt) {
                let cross = -(a * ad); // rows of t, columns of h
                if stt > sh {
                    self.b[st.flat_block(stt, sh)] += cross;
                } else {
                    self.b[st.flat_block(sh, stt)] += cross.transpose();
                }
            }
        }
    }
}

/// Edges of a point projected ahead of their Jacobians in `linearize_chunk`.
const PROJECTION_BLOCK: usize = 8;

with_avx2_twin! {
/// The fused per-point pass over one chunk of points (`FULL`: also C, E and the pairs' A;
/// otherwise only the cost and the gradients).
#[allow(clippy::too_many_arguments)]
fn linearize_chunk<const D: usize, const FULL: bool>(
    ctx: &Context,
    x: &[SVector<f64, D>],
    rel: &[RelativePose],
    range: Range<usize>,
    c_out: &mut [SMatrix<f64, D, D>],
    g_out: &mut [SVector<f64, D>],
    e_out: &mut [SMatrix<f64, 6, D>],
    res_out: &mut [Vector2<f64>],
    rob_out: &mut [f64],
    act_out: &mut [bool],
    part: &mut ChunkSums,
) {
    let (st, problem, opts) = (ctx.st, ctx.problem, ctx.opts);
    let (pairs, cost, n_active) = part;
    pairs.fill(([0.0; 21], Vector6::zeros()));
    *cost = 0.0;
    *n_active = 0;
    let slot0 = st.point_slots.offsets[range.start];
    let pe0 = st.point_edges.offsets[range.start];
    for k in range.clone() {
        let e = &mut e_out[st.point_slots.offsets[k] - slot0..st.point_slots.offsets[k + 1] - slot0];
        if FULL {
            e.fill(SMatrix::zeros());
        }
        let mut c = SMatrix::<f64, D, D>::zeros();
        let mut g = SVector::<f64, D>::zeros();
        let xk = x[k];
        let (host, bearing) = if D == 1 {
            let h = ctx.host[k];
            (h, problem.intrinsics[h].bearing(ctx.pixel[k].x, ctx.pixel[k].y))
        } else {
            (usize::MAX, Vector3::zeros())
        };
        let edges_of_k = st.point_edges.range(k);
        let mut block_start = edges_of_k.start;
        while block_start < edges_of_k.end {
            // The point in each camera of a block of its edges first: their divisions are
            // independent and pipeline, where one per edge ahead of the Jacobians would
            // serialise the pass on the divider's latency.
            let block = block_start..(block_start + PROJECTION_BLOCK).min(edges_of_k.end);
            block_start = block.end;
            let mut cam = [(Vector3::zeros(), 0.0); PROJECTION_BLOCK];
            for (slot, pe) in cam.iter_mut().zip(block.clone()) {
                let rp = &rel[st.point_edge_refs[pe].pair as usize];
                let p = if D == 1 {
                    rp.rotation * bearing + rp.translation * xk[0]
                } else {
                    rp.rotation * Vector3::new(xk[0], xk[1 % D], xk[2 % D]) + rp.translation
                };
                *slot = (p, 1.0 / p.z);
            }
            for (&(pc, iz), pe) in cam.iter().zip(block) {
                let er = st.point_edge_refs[pe];
                let edge = &problem.edges[er.edge as usize];
                let kt = &problem.intrinsics[edge.frame];
                let rp = &rel[er.pair as usize];
                let (scale, depth_ok) = if D == 1 {
                    let rho = xk[0];
                    (rho, host != edge.frame && rho > 0.0 && pc.z > 0.0 && pc.z / rho > opts.min_depth)
                } else {
                    (1.0, pc.z > opts.min_depth)
                };
                let (xn, yn) = (pc.x * iz, pc.y * iz);
                let residual = Vector2::new(kt.fx * xn + kt.cx - edge.target.x, kt.fy * yn + kt.cy - edge.target.y);
                let i = pe - pe0;
                let finite = residual.x.is_finite() && residual.y.is_finite();
                let too_far = opts.max_residual < f64::INFINITY && residual.norm() > opts.max_residual;
                if !(depth_ok && finite) || too_far {
                    res_out[i] = if finite { residual } else { Vector2::zeros() };
                    rob_out[i] = 0.0;
                    act_out[i] = false;
                    continue;
                }
                let whitened = edge.sqrt_info.map(|l| l * residual);
                let s = match whitened {
                    Some(rw) => rw.norm_squared(),
                    None => edge.weight.x * residual.x * residual.x + edge.weight.y * residual.y * residual.y,
                };
                let (rho_s, drho) = huber(s, edge.huber);
                res_out[i] = residual;
                rob_out[i] = drho;
                act_out[i] = true;
                *cost += 0.5 * rho_s;
                *n_active += 1;
                let (w0, w1) = (edge.weight.x * drho, edge.weight.y * drho);

                let jt = pose_jacobian(kt, &pc, scale);
                let (d00, d02, d11, d12) = (kt.fx * iz, -kt.fx * xn * iz, kt.fy * iz, -kt.fy * yn * iz);
                let jp: SMatrix<f64, 2, D> = if D == 1 {
                    let t = &rp.translation;
                    SMatrix::from_fn(|r, _| if r == 0 { d00 * t.x + d02 * t.z } else { d11 * t.y + d12 * t.z })
                } else {
                    let m = &rp.rotation;
                    SMatrix::from_fn(|r, cc| if r == 0 { d00 * m[(0, cc)] + d02 * m[(2, cc)] } else { d11 * m[(1, cc)] + d12 * m[(2, cc)] })
                };
                if let (Some(l), Some(rw)) = (edge.sqrt_info, whitened) {
                    // Full information: the whitened Jacobians are dense, so the zeros the
                    // diagonal path skips are not there.
                    let (jtw, jpw) = (l * jt, l * jp);
                    let (a, gg) = &mut pairs[er.pair as usize];
                    *gg += jtw.transpose() * (rw * drho);
                    g += jpw.transpose() * (rw * drho);
                    if !FULL {
                        continue;
                    }
                    let wjp = jpw * drho;
                    c += jpw.transpose() * wjp;
                    let u = jtw.transpose() * wjp;
                    if er.target_slot != NONE {
                        e[er.target_slot as usize] += u;
                    }
                    if er.host_slot != NONE {
                        e[er.host_slot as usize] -= rp.adjoint.transpose() * u;
                    }
                    let mut idx = 0;
                    for cc in 0..6 {
                        let (a0, a1) = (drho * jtw[(0, cc)], drho * jtw[(1, cc)]);
                        for r in cc..6 {
                            a[idx] += a0 * jtw[(0, r)] + a1 * jtw[(1, r)];
                            idx += 1;
                        }
                    }
                    continue;
                }
                let (a, gg) = &mut pairs[er.pair as usize];
                let j0 = jt.row(0).transpose();
                let j1 = jt.row(1).transpose();
                *gg += j0 * (w0 * residual.x) + j1 * (w1 * residual.y);
                // dπ/dP = [[fx/z, 0, −fx x/z], [0, fy/z, −fy y/z]]: its zeros are skipped (in
                // J_p, in A and in J_tᵀ W J_p), as `pose_jacobian`'s: J_t(0, 1) = J_t(1, 0) = 0.
                let mut wjp = jp;
                for cc in 0..D {
                    wjp[(0, cc)] *= w0;
                    wjp[(1, cc)] *= w1;
                }
                g += wjp.transpose() * residual;
                if !FULL {
                    continue;
                }
                c += jp.transpose() * wjp;
                let u = SMatrix::<f64, 6, D>::from_fn(|r, cc| match r {
                    0 => jt[(0, 0)] * wjp[(0, cc)],
                    1 => jt[(1, 1)] * wjp[(1, cc)],
                    _ => jt[(0, r)] * wjp[(0, cc)] + jt[(1, r)] * wjp[(1, cc)],
                }); // J_tᵀ W J_p, 6×D
                if er.target_slot != NONE {
                    e[er.target_slot as usize] += u;
                }
                if er.host_slot != NONE {
                    e[er.host_slot as usize] -= rp.adjoint.transpose() * u;
                }
                // The lower triangle only (A is symmetric), column by column; columns 0 and 1
                // have one term each and A(1, 0) = 0.
                let (a0, a1) = (w0 * jt[(0, 0)], w1 * jt[(1, 1)]);
                a[0] += a0 * jt[(0, 0)];
                for r in 2..6 {
                    a[r] += a0 * jt[(0, r)];
                }
                a[6] += a1 * jt[(1, 1)];
                for r in 2..6 {
                    a[5 + r] += a1 * jt[(1, r)];
                }
                let mut idx = 11;
                for cc in 2..6 {
                    let (a0, a1) = (w0 * jt[(0, cc)], w1 * jt[(1, cc)]);
                    for r in cc..6 {
                        a[idx] += a0 * jt[(0, r)] + a1 * jt[(1, r)];
                        idx += 1;
                    }
                }
            }
        }
        if D == 1 {
            if let Some(prior) = problem.depth_prior.get(k).filter(|d| d.weight > 0.0) {
                // ½ w (ρ − ρ₀)²: one more row of J with Jacobian 1 on the point.
                let r = xk[0] - prior.inverse_depth;
                if FULL {
                    c[(0, 0)] += prior.weight;
                }
                g[0] += prior.weight * r;
                *cost += 0.5 * prior.weight * r * r;
            }
        }
        if FULL {
            c_out[k - range.start] = c;
        }
        g_out[k - range.start] = g;
    }
}
twin linearize_chunk_fma, dispatch linearize_chunk_dispatch;
}

/// The damped point block's Cholesky factor `L` (C + damping = L Lᵀ), inverted; zero for a
/// point with no active edge or a failed factorisation (its update is then zero).
#[inline]
fn point_factor_inverse<const D: usize>(c: &SMatrix<f64, D, D>, lambda: f64, abs_damping: f64) -> SMatrix<f64, D, D> {
    let mut damped = *c;
    let mut any = false;
    for i in 0..D {
        any |= c[(i, i)] > 0.0;
        damped[(i, i)] += lambda * c[(i, i)] + abs_damping;
    }
    if !any {
        return SMatrix::zeros();
    }
    if D == 1 {
        let d = damped[(0, 0)];
        return if d > 0.0 { SMatrix::from_element(1.0 / d.sqrt()) } else { SMatrix::zeros() };
    }
    let Some(ch) = damped.cholesky() else { return SMatrix::zeros() };
    let l = ch.l();
    l.solve_lower_triangular(&SMatrix::identity()).unwrap_or_else(SMatrix::zeros)
}

/// `Σ_a E_aᵀ δp_a` of point k.
#[inline]
fn e_transpose_dp<const D: usize>(st: &Structure, e: &[SMatrix<f64, 6, D>], k: usize, dpose: &[f64]) -> SVector<f64, D> {
    let mut t = SVector::<f64, D>::zeros();
    for (i, &s) in st.point_slots.row(k).iter().enumerate() {
        let d = Vector6::from_column_slice(&dpose[6 * s..6 * s + 6]);
        t += e[st.point_slots.offsets[k] + i].transpose() * d;
    }
    t
}

with_avx2_twin! {
/// Per point of `range`: `L⁻¹` (into `li`), `h = L⁻¹ g` and Ẽ's columns `E L⁻ᵀ` (into the
/// chunk's slices `h` and `et`, Ẽ column-major with `n` rows).
#[allow(clippy::too_many_arguments)]
fn reduce_points<const D: usize>(
    st: &Structure,
    lin: &Linearization<D>,
    lambda: f64,
    abs_damping: f64,
    n: usize,
    range: Range<usize>,
    et: &mut [f64],
    h: &mut [f64],
    li: &mut [SMatrix<f64, D, D>],
) {
    for k in range.clone() {
        let lk = k - range.start;
        let linv = point_factor_inverse::<D>(&lin.c[k], lambda, abs_damping);
        li[lk] = linv;
        let hk = linv * lin.g[k];
        h[D * lk..D * lk + D].copy_from_slice(hk.as_slice());
        let base = lk * D * n;
        for (i, &slot) in st.point_slots.row(k).iter().enumerate() {
            let el = lin.e[st.point_slots.offsets[k] + i] * linv.transpose();
            for cc in 0..D {
                let col = &mut et[base + cc * n + 6 * slot..base + cc * n + 6 * slot + 6];
                col.copy_from_slice(el.column(cc).as_slice());
            }
        }
    }
}
twin reduce_points_fma, dispatch reduce_points_dispatch;
}

/// Column panel width of the dense Schur product (the GEMM micro-kernel's n).
const PANEL: usize = 8;

/// Dense reduced system for small windows: `S = B − Ẽ Ẽᵀ`, `Ẽ_k = E_k L_k⁻ᵀ`, as column
/// panel products of the lower triangle, then an in-place Cholesky; all buffers
/// preallocated.
pub struct DenseStep<const D: usize> {
    n: usize,
    /// S, column-major n × n (lower triangle used).
    s: Vec<f64>,
    /// Ẽ, column-major n × D·M; entries outside the points' slots stay zero.
    et: Vec<f64>,
    /// `L_k⁻¹ g_k`, D per point.
    h: Vec<f64>,
    /// `L_k⁻¹` per point.
    linv: Vec<SMatrix<f64, D, D>>,
    v: Vec<f64>,
    /// `Ẽᵀ δp`, D per point.
    t: Vec<f64>,
    stack: MemBuffer,
    /// Whether `s` holds the Cholesky factor of the last `solve` (for `resolve`).
    factored: bool,
}

impl<const D: usize> DenseStep<D> {
    pub fn new(st: &Structure) -> Self {
        let mut step = DenseStep {
            n: 0,
            s: Vec::new(),
            et: Vec::new(),
            h: Vec::new(),
            linv: Vec::new(),
            v: Vec::new(),
            t: Vec::new(),
            stack: MemBuffer::new(StackReq::EMPTY),
            factored: false,
        };
        step.reset(st);
        step
    }

    /// Sizes the buffers for `st`, reusing the allocations; Ẽ is zeroed (`solve` writes only
    /// the points' slots).
    pub fn reset(&mut self, st: &Structure) {
        let n = 6 * st.n_free;
        let m = st.point_edges.rows();
        let req = StackReq::any_of(&[
            llt::factor::cholesky_in_place_scratch::<f64>(n, Par::Seq, Default::default()),
            llt::solve::solve_in_place_scratch::<f64>(n, 1, Par::Seq),
        ]);
        self.n = n;
        for (v, len) in [(&mut self.s, n * n), (&mut self.et, n * D * m), (&mut self.h, D * m), (&mut self.v, n), (&mut self.t, D * m)] {
            v.clear();
            v.resize(len, 0.0);
        }
        self.linv.clear();
        self.linv.resize(m, SMatrix::zeros());
        self.stack = MemBuffer::new(req);
        self.factored = false;
    }

    /// Bytes held by the buffers.
    pub fn heap_bytes(&self) -> usize {
        8 * (self.s.len() + self.et.len() + self.h.len() + self.v.len() + self.t.len())
            + std::mem::size_of_val(self.linv.as_slice())
    }

    /// Solves the damped system; returns `Some(δp)` into `dpose`, or `None` when S is not
    /// positive definite.
    pub fn solve(&mut self, st: &Structure, lin: &Linearization<D>, lambda: f64, abs_damping: f64, dpose: &mut [f64]) -> Option<()> {
        let n = self.n;
        if n == 0 {
            return Some(());
        }
        // Per point: L⁻¹, h = L⁻¹ g, and Ẽ's columns (disjoint per chunk).
        let ends = || st.chunks.iter().map(|r| r.end);
        let items: Vec<_> = st
            .chunks
            .iter()
            .cloned()
            .zip(split_at_ends(&mut self.et, ends().map(|k| n * D * k)))
            .zip(split_at_ends(&mut self.h, ends().map(|k| D * k)))
            .zip(split_at_ends(&mut self.linv, ends()))
            .map(|(((r, et), h), li)| (r, et, h, li))
            .collect();
        for_each(items, st.parallel, |(range, et, h, li)| {
            reduce_points_dispatch(st, lin, lambda, abs_damping, n, range, et, h, li);
        });
        // S (lower) = B + damping.
        self.s.fill(0.0);
        for b in 0..st.n_free {
            for (blk, &a) in lin.b[st.column_rows.range(b)].iter().zip(st.column_rows.row(b)) {
                for cc in 0..6 {
                    let col = 6 * b + cc;
                    let r0 = if a == b { cc } else { 0 };
                    for r in r0..6 {
                        self.s[col * n + 6 * a + r] = blk[(r, cc)];
                    }
                }
            }
        }
        for i in 0..n {
            let d = &mut self.s[i * n + i];
            *d += lambda * *d + abs_damping;
        }
        let m = lin.c.len();
        let et = MatRef::from_column_major_slice(&self.et, n, D * m);
        let mut s = MatMut::from_column_major_slice_mut(&mut self.s, n, n);
        // S −= Ẽ Ẽᵀ on the lower triangle, in column panels of PANEL (rows from the panel's
        // diagonal down): 58 % of the full product's work at n = 48, against 75 % for
        // faer's recursive triangular product (the strict upper part of each diagonal
        // block is computed too and never read).
        let mut c0 = 0;
        while c0 < n {
            let w = PANEL.min(n - c0);
            matmul(
                s.as_mut().submatrix_mut(c0, c0, n - c0, w),
                Accum::Add,
                et.subrows(c0, n - c0),
                et.subrows(c0, w).transpose(),
                -1.0,
                Par::Seq,
            );
            c0 += w;
        }
        // v = g_p − Ẽ h.
        self.v.copy_from_slice(&lin.gp);
        matmul(
            MatMut::from_column_major_slice_mut(&mut self.v, n, 1),
            Accum::Add,
            et,
            MatRef::from_column_major_slice(&self.h, D * m, 1),
            -1.0,
            Par::Seq,
        );
        self.factored = false;
        llt::factor::cholesky_in_place(s.as_mut(), Default::default(), Par::Seq, MemStack::new(&mut self.stack), Default::default())
            .ok()?;
        self.factored = true;
        self.solve_factored(dpose)
    }

    /// A chord step: the system of the last successful `solve` (its S factor, L_k⁻¹ and Ẽ)
    /// with the gradients of `lin` (`h = L⁻¹ g`, `v = g_p − Ẽ h`).
    /// `None` when there is no factor or the step is not finite.
    pub fn resolve(&mut self, st: &Structure, lin: &Linearization<D>, dpose: &mut [f64]) -> Option<()> {
        let n = self.n;
        if n == 0 {
            return Some(());
        }
        if !self.factored {
            return None;
        }
        let ends = || st.chunks.iter().map(|r| r.end);
        let items: Vec<_> = st.chunks.iter().cloned().zip(split_at_ends(&mut self.h, ends().map(|k| D * k))).collect();
        let linv = &self.linv;
        for_each(items, st.parallel, |(range, h)| {
            for k in range.clone() {
                let lk = k - range.start;
                let hk = linv[k] * lin.g[k];
                h[D * lk..D * lk + D].copy_from_slice(hk.as_slice());
            }
        });
        let m = lin.c.len();
        self.v.copy_from_slice(&lin.gp);
        matmul(
            MatMut::from_column_major_slice_mut(&mut self.v, n, 1),
            Accum::Add,
            MatRef::from_column_major_slice(&self.et, n, D * m),
            MatRef::from_column_major_slice(&self.h, D * m, 1),
            -1.0,
            Par::Seq,
        );
        self.solve_factored(dpose)
    }

    /// `δp = −S⁻¹ v` with the factor in `s`.
    fn solve_factored(&mut self, dpose: &mut [f64]) -> Option<()> {
        let n = self.n;
        let s = MatRef::from_column_major_slice(&self.s, n, n);
        for (x, v) in dpose.iter_mut().zip(&self.v) {
            *x = -v;
        }
        llt::solve::solve_in_place_with_conj(
            s,
            Conj::No,
            MatMut::from_column_major_slice_mut(dpose, n, 1),
            Par::Seq,
            MemStack::new(&mut self.stack),
        );
        dpose.iter().all(|v| v.is_finite()).then_some(())
    }

    /// `δk = −L⁻ᵀ (h_k + Ẽ_kᵀ δp)` (`Ẽ_kᵀ δp = L⁻¹ Σ_a E_aᵀ δp_a`), Ẽᵀ δp as one GEMV.
    pub fn back_substitute(&mut self, dpose: &[f64], dpoint: &mut [SVector<f64, D>]) {
        let n = self.n;
        let m = self.linv.len();
        if n == 0 {
            self.t.fill(0.0);
        } else {
            matmul(
                MatMut::from_column_major_slice_mut(&mut self.t, D * m, 1),
                Accum::Replace,
                MatRef::from_column_major_slice(&self.et, n, D * m).transpose(),
                MatRef::from_column_major_slice(dpose, n, 1),
                1.0,
                Par::Seq,
            );
        }
        for (k, out) in dpoint.iter_mut().enumerate() {
            let h = SVector::<f64, D>::from_column_slice(&self.h[D * k..D * k + D]);
            let t = SVector::<f64, D>::from_column_slice(&self.t[D * k..D * k + D]);
            *out = -(self.linv[k].transpose() * (h + t));
        }
    }
}

/// `gᵀδ` and `δᵀ diag(λ Hᵢᵢ + ε) δ` of a step.
pub fn model_terms<const D: usize>(
    lin: &Linearization<D>,
    st: &Structure,
    lambda: f64,
    abs_damping: f64,
    dpose: &[f64],
    dpoint: &[SVector<f64, D>],
) -> (f64, f64) {
    let mut gd = 0.0;
    let mut dd = 0.0;
    for s in 0..st.n_free {
        let b = &lin.b[st.column_rows.offsets[s]];
        for i in 0..6 {
            let d = dpose[6 * s + i];
            gd += lin.gp[6 * s + i] * d;
            dd += d * d * (lambda * b[(i, i)] + abs_damping);
        }
    }
    for (k, d) in dpoint.iter().enumerate() {
        for i in 0..D {
            gd += lin.g[k][i] * d[i];
            dd += d[i] * d[i] * (lambda * lin.c[k][(i, i)] + abs_damping);
        }
    }
    (gd, dd)
}

/// Sparse reduced system for large problems: S block by block (parallel over columns,
/// deterministic), in flat block storage (`column_rows` order).
pub struct SparseStep<const D: usize> {
    pub columns: Vec<Block>,
    pub rhs: Vec<f64>,
    c_inv: Vec<SMatrix<f64, D, D>>,
}

impl<const D: usize> SparseStep<D> {
    pub fn new(st: &Structure) -> Self {
        SparseStep {
            columns: vec![Block::zeros(); st.column_rows.items.len()],
            rhs: vec![0.0; 6 * st.n_free],
            c_inv: vec![SMatrix::zeros(); st.point_edges.rows()],
        }
    }

    /// Forms S and v for damping λ.
    pub fn reduce(&mut self, st: &Structure, lin: &Linearization<D>, lambda: f64, abs_damping: f64) {
        let items: Vec<_> =
            st.chunks.iter().cloned().zip(split_at_ends(&mut self.c_inv, st.chunks.iter().map(|r| r.end))).collect();
        for_each(items, st.parallel, |(range, out)| {
            for k in range.clone() {
                let l = point_factor_inverse::<D>(&lin.c[k], lambda, abs_damping);
                out[k - range.start] = l.transpose() * l;
            }
        });
        // v = g_p − Σ_k E_k C_k⁻¹ g_k.
        self.rhs.copy_from_slice(&lin.gp);
        for k in 0..self.c_inv.len() {
            let cg = self.c_inv[k] * lin.g[k];
            for (i, &s) in st.point_slots.row(k).iter().enumerate() {
                let d = lin.e[st.point_slots.offsets[k] + i] * cg;
                for r in 0..6 {
                    self.rhs[6 * s + r] -= d[r];
                }
            }
        }
        self.columns.copy_from_slice(&lin.b);
        let c_inv = &self.c_inv;
        let cols = split_at_ends(&mut self.columns, st.column_rows.offsets[1..].iter().copied());
        let items: Vec<_> = cols.into_iter().enumerate().collect();
        for_each(items, st.parallel, |(b, out)| {
            for i in 0..6 {
                out[0][(i, i)] += lambda * out[0][(i, i)] + abs_damping;
            }
            let rows = st.column_rows.row(b);
            for &k in st.slot_points.row(b) {
                let slots = st.point_slots.row(k);
                let e = &lin.e[st.point_slots.range(k)];
                let ib = slots.binary_search(&b).expect("slot of point");
                let f_b = e[ib] * c_inv[k];
                let mut cursor = 0;
                for (ia, &a) in slots.iter().enumerate().skip(ib) {
                    // Both lists are sorted: advance instead of searching.
                    while rows[cursor] != a {
                        cursor += 1;
                    }
                    out[cursor] -= e[ia] * f_b.transpose();
                }
            }
        });
    }

    /// `δk = −C_k⁻¹ (g_k + Σ_a E_aᵀ δp_a)`.
    pub fn back_substitute(&self, st: &Structure, lin: &Linearization<D>, dpose: &[f64], dpoint: &mut [SVector<f64, D>]) {
        let items: Vec<_> =
            st.chunks.iter().cloned().zip(split_at_ends(dpoint, st.chunks.iter().map(|r| r.end))).collect();
        for_each(items, st.parallel, |(range, out)| {
            for k in range.clone() {
                let t = e_transpose_dp(st, &lin.e, k, dpose);
                out[k - range.start] = -(self.c_inv[k] * (lin.g[k] + t));
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ba::linearize::linearize_edge;
    use crate::ba::problem::Points;
    use crate::ba::synthetic;
    use nalgebra::DMatrix;

    /// The normal equations `H = Jᵀ W J`, `g = Jᵀ W r` assembled densely from the reference
    /// per-edge linearisation (unknowns: free poses, then points).
    fn reference(problem: &Problem, st: &Structure, opts: &Options, d: usize) -> (DMatrix<f64>, Vec<f64>, f64, Vec<bool>) {
        let n6 = 6 * st.n_free;
        let size = n6 + d * problem.points.len();
        let mut h = DMatrix::<f64>::zeros(size, size);
        let mut g = vec![0.0; size];
        let mut cost = 0.0;
        let mut active = Vec::new();
        for (e, &(_, host, _)) in problem.edges.iter().zip(&crate::ba::edge_poses(problem)) {
            let rel = (d == 1).then(|| RelativePose::new(&problem.poses[host], &problem.poses[e.frame]));
            let lin = linearize_edge(&problem.poses, problem, &problem.points, e, rel.as_ref(), opts);
            active.push(lin.active);
            if !lin.active {
                continue;
            }
            cost += lin.cost;
            let mut j = DMatrix::<f64>::zeros(2, size);
            if let Some(s) = st.slot(e.frame) {
                for r in 0..2 {
                    for c in 0..6 {
                        j[(r, 6 * s + c)] += lin.d_target[(r, c)];
                    }
                }
            }
            if let (Some(rel), Some(s)) = (rel.as_ref(), st.slot(host)) {
                let dh = -(lin.d_target * rel.adjoint);
                for r in 0..2 {
                    for c in 0..6 {
                        j[(r, 6 * s + c)] += dh[(r, c)];
                    }
                }
            }
            for r in 0..2 {
                for c in 0..d {
                    j[(r, n6 + d * e.point + c)] = lin.d_point[r * d + c];
                }
            }
            let w = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![lin.w.x, lin.w.y]));
            h += j.transpose() * &w * &j;
            let gr = j.transpose() * &w * nalgebra::DVector::from_vec(vec![lin.residual.x, lin.residual.y]);
            for (o, v) in g.iter_mut().zip(gr.iter()) {
                *o += v;
            }
        }
        (h, g, cost, active)
    }

    fn check<const D: usize>(problem: &Problem, opts: &Options) {
        let st = crate::ba::structure(problem);
        let (host, pixel, x) = crate::ba::start_state::<D>(problem);
        let ctx = Context { st: &st, problem, opts, host, pixel };
        let mut fast = Linearization::<D>::new(&st);
        fast.compute(&ctx, &problem.poses, &x);

        let (h, g, cost, active) = reference(problem, &st, opts, D);
        let n6 = 6 * st.n_free;
        let (h_scale, g_scale) = (h.amax(), g.iter().fold(0.0f64, |m, v| m.max(v.abs())));
        let close_to = |scale: f64| move |a: f64, b: f64, what: &str| {
            assert!((a - b).abs() <= 1e-12 * scale, "{what}: {a} vs {b}");
        };
        let (close, close_g) = (close_to(h_scale), close_to(g_scale));
        assert!((fast.cost - cost).abs() <= 1e-12 * cost, "cost {} vs {}", fast.cost, cost);
        let n_masked = active.iter().filter(|a| !**a).count();
        assert!(n_masked > 0 && 3 * n_masked < active.len(), "{n_masked} of {} edges masked", active.len());
        for (pe, er) in st.point_edge_refs.iter().enumerate() {
            assert_eq!(fast.active[pe], active[er.edge as usize], "mask of edge {}", er.edge);
        }
        for k in 0..problem.points.len() {
            for a in 0..D {
                close_g(fast.g[k][a], g[n6 + D * k + a], "g_k");
                for b in 0..D {
                    close(fast.c[k][(a, b)], h[(n6 + D * k + a, n6 + D * k + b)], "C_k");
                }
            }
            for (i, &slot) in st.point_slots.row(k).iter().enumerate() {
                let e = &fast.e[st.point_slots.offsets[k] + i];
                for r in 0..6 {
                    for c in 0..D {
                        close(e[(r, c)], h[(6 * slot + r, n6 + D * k + c)], "E");
                    }
                }
            }
        }
        for b in 0..st.n_free {
            for (blk, &a) in fast.b[st.column_rows.range(b)].iter().zip(st.column_rows.row(b)) {
                for r in 0..6 {
                    for c in 0..6 {
                        close(blk[(r, c)], h[(6 * a + r, 6 * b + c)], "B");
                    }
                }
            }
            for r in 0..6 {
                close_g(fast.gp[6 * b + r], g[6 * b + r], "g_p");
            }
        }
    }

    /// A window with Huber outliers, a point pushed behind its cameras and a residual cap, so
    /// that every masking rule and both robust branches occur, with diagonal and full
    /// information edges.
    fn awkward(world: bool) -> (Problem, Options) {
        let (_, mut start) = synthetic::window(6, 40, 2, 1.0, 0.2, 7);
        for e in start.edges.iter_mut() {
            e.huber = 2.0;
            e.weight = Vector2::new(0.5 + (e.point % 3) as f64, 1.5);
            // Every third edge with a full information (the whitened path).
            if e.frame % 3 == 1 {
                e.sqrt_info = Some(nalgebra::Matrix2::new(1.2, -0.7, 0.0, 0.4 + 0.1 * (e.point % 4) as f64));
            }
        }
        if let Points::InverseDepth { inverse_depth, .. } = &mut start.points {
            inverse_depth[3] = -0.5;
            inverse_depth[5] = 1e6;
        }
        let mut p = if world { synthetic::to_world(&start) } else { start };
        if let Points::World(x) = &mut p.points {
            x[7] = -x[7] * 50.0;
        }
        // A minimum depth inside the scene's depth range masks the nearest observations.
        (p, Options { max_residual: 40.0, min_depth: 3.0, ..Default::default() })
    }

    #[test]
    fn fused_pass_equals_the_reference_normal_equations_inverse_depth() {
        let (p, opts) = awkward(false);
        check::<1>(&p, &opts);
    }

    #[test]
    fn fused_pass_equals_the_reference_normal_equations_world_points() {
        let (p, opts) = awkward(true);
        check::<3>(&p, &opts);
    }
}
