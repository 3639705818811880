//! The per-edge arithmetic of the fused pass, on `LANES` edges at once.
//!
//! Inputs and outputs are structures of arrays (`[f64; LANES]` per quantity) and the body is
//! branch-free, so LLVM vectorises it across the lanes. `schur::linearize_chunk` gathers a
//! batch of edges (in `point_edges` order), calls [`edge_batch`] and scatters the results
//! into the point and pair sums. Same masking rules and the same operations per edge as
//! `linearize::linearize_edge` (the reference form); no fused multiply-adds are used, so every
//! instruction set gives bitwise the same result.

pub const LANES: usize = 8;
pub type Lane = [f64; LANES];

/// One batch of edges, ready for the arithmetic. The point in the observing camera is
/// `P = R q + t s`: world points have q = X, s = 1; inverse-depth points q = the host
/// bearing, s = ρ (the homogeneous form, as in `pose_jacobian`'s scale).
#[derive(Clone, Copy)]
pub struct BatchIn {
    pub q: [Lane; 3],
    pub s: Lane,
    /// Rotation, row-major.
    pub r: [Lane; 9],
    pub t: [Lane; 3],
    pub fx: Lane,
    pub fy: Lane,
    pub cx: Lane,
    pub cy: Lane,
    pub target: [Lane; 2],
    pub weight: [Lane; 2],
    pub huber: Lane,
    /// 1.0 where the edge may be active (lane used; for inverse depth: observed outside its
    /// host, ρ > 0), 0.0 otherwise.
    pub usable: Lane,
}

impl Default for BatchIn {
    fn default() -> Self {
        let z = [0.0; LANES];
        BatchIn {
            q: [z; 3],
            s: [1.0; LANES],
            r: [z; 9],
            t: [z; 3],
            fx: [1.0; LANES],
            fy: [1.0; LANES],
            cx: z,
            cy: z,
            target: [z; 2],
            weight: [z; 2],
            huber: [f64::INFINITY; LANES],
            usable: z,
        }
    }
}

/// What the pass needs of each edge. With `J_t` the target-pose Jacobian (2×6), `J_p` the
/// point Jacobian (2×D) and `W = diag(w ρ'(s))` the IRLS weights:
/// `c = J_pᵀ W J_p` (lower triangle, packed by columns), `g = J_pᵀ W r`, `u = J_tᵀ W J_p`
/// (column-major 6×D), `a = J_tᵀ W J_t` (lower triangle, packed by columns),
/// `gg = J_tᵀ W r`. Inactive lanes give c = g = u = 0 (their residual is still reported).
/// `a`, `gg` and the cost ½ ρ(s) are added into a [`PairSums`] instead.
pub struct BatchOut {
    pub active: [bool; LANES],
    pub finite: [bool; LANES],
    pub residual: [Lane; 2],
    pub robust: Lane,
    pub c: [Lane; 6],
    pub g: [Lane; 3],
    pub u: [Lane; 18],
}

/// Per-lane running sums of one pair's `a = J_tᵀ W J_t` (packed lower triangle), `gg` and
/// the cost; reduced over the lanes once per pair.
#[derive(Clone, Copy)]
pub struct PairSums {
    pub a: [Lane; 21],
    pub gg: [Lane; 6],
    pub cost: Lane,
}

impl PairSums {
    pub fn zero() -> Self {
        PairSums { a: [[0.0; LANES]; 21], gg: [[0.0; LANES]; 6], cost: [0.0; LANES] }
    }
}

impl Default for BatchOut {
    fn default() -> Self {
        let z = [0.0; LANES];
        BatchOut {
            active: [false; LANES],
            finite: [false; LANES],
            residual: [z; 2],
            robust: z,
            c: [z; 6],
            g: [z; 3],
            u: [z; 18],
        }
    }
}

/// The arithmetic of a batch; `D` = 1 (inverse depth: J_p = dπ/dP · t) or 3 (world point:
/// J_p = dπ/dP · R).
#[inline(always)]
pub fn edge_batch<const D: usize>(inp: &BatchIn, out: &mut BatchOut, sums: &mut PairSums, min_depth: f64, max_residual: f64) {
    for l in 0..LANES {
        let (q0, q1, q2, s) = (inp.q[0][l], inp.q[1][l], inp.q[2][l], inp.s[l]);
        let r = |i: usize| inp.r[i][l];
        let px = r(0) * q0 + r(1) * q1 + r(2) * q2 + inp.t[0][l] * s;
        let py = r(3) * q0 + r(4) * q1 + r(5) * q2 + inp.t[1][l] * s;
        let pz = r(6) * q0 + r(7) * q1 + r(8) * q2 + inp.t[2][l] * s;
        // Inverse depth: depth = P_z / ρ in the target, ρ > 0 checked by `usable`.
        let depth_ok = pz > 0.0 && if D == 1 { pz / s > min_depth } else { pz > min_depth };
        let iz = 1.0 / pz;
        let (xn, yn) = (px * iz, py * iz);
        let (fx, fy) = (inp.fx[l], inp.fy[l]);
        let rx = fx * xn + inp.cx[l] - inp.target[0][l];
        let ry = fy * yn + inp.cy[l] - inp.target[1][l];
        let finite = rx.is_finite() && ry.is_finite();
        let norm = (rx * rx + ry * ry).sqrt();
        let active = inp.usable[l] != 0.0 && depth_ok && finite && norm <= max_residual;
        out.active[l] = active;
        out.finite[l] = finite;
        out.residual[0][l] = rx;
        out.residual[1][l] = ry;

        // Huber on the whitened squared norm (δ = ∞: plain least squares).
        let (wx, wy, delta) = (inp.weight[0][l], inp.weight[1][l], inp.huber[l]);
        let sw = wx * rx * rx + wy * ry * ry;
        let root = sw.sqrt();
        let inside = root <= delta;
        let rho = if inside { sw } else { 2.0 * delta * root - delta * delta };
        let drho = if inside { 1.0 } else { delta / root };
        out.robust[l] = drho;
        // Inactive lanes are computed on zeros (weights 0, finite stand-ins for 1/z, x, y,
        // r), so their contributions are exact zeros and every sum below is unconditional.
        let keep = |v: f64| if active { v } else { 0.0 };
        sums.cost[l] += keep(0.5 * rho);
        let (w0, w1) = (keep(wx * drho), keep(wy * drho));
        let (iz, xn, yn, s) = (keep(iz), keep(xn), keep(yn), keep(s));
        let (rx, ry) = (keep(rx), keep(ry));

        // J_t rows (pose_jacobian): [a, 0, −a x, −fx x y, fx (1 + x²), −fx y] and
        // [0, b, −b y, −fy (1 + y²), fy x y, fy x].
        let (a, b) = (fx * s * iz, fy * s * iz);
        let j0 = [a, 0.0, -a * xn, -fx * xn * yn, fx * (1.0 + xn * xn), -fx * yn];
        let j1 = [0.0, b, -b * yn, -fy * (1.0 + yn * yn), fy * xn * yn, fy * xn];
        // J_p rows: dπ/dP = [[fx/z, 0, −fx x/z], [0, fy/z, −fy y/z]] times R (D = 3) or t.
        let (ax, ay) = (fx * iz, fy * iz);
        let mut p0 = [0.0; 3];
        let mut p1 = [0.0; 3];
        if D == 1 {
            let (t0, t1, t2) = (inp.t[0][l], inp.t[1][l], inp.t[2][l]);
            p0[0] = ax * t0 - ax * xn * t2;
            p1[0] = ay * t1 - ay * yn * t2;
        } else {
            for cc in 0..3 {
                p0[cc] = ax * r(cc) - ax * xn * r(6 + cc);
                p1[cc] = ay * r(3 + cc) - ay * yn * r(6 + cc);
            }
        }
        let mut wp0 = [0.0; 3];
        let mut wp1 = [0.0; 3];
        for cc in 0..D {
            wp0[cc] = w0 * p0[cc];
            wp1[cc] = w1 * p1[cc];
        }
        let mut idx = 0;
        for cc in 0..D {
            for rr in cc..D {
                out.c[idx][l] = p0[rr] * wp0[cc] + p1[rr] * wp1[cc];
                idx += 1;
            }
            out.g[cc][l] = wp0[cc] * rx + wp1[cc] * ry;
            // u = J_tᵀ W J_p; J_t[0][1] = J_t[1][0] = 0.
            out.u[6 * cc][l] = j0[0] * wp0[cc];
            out.u[6 * cc + 1][l] = j1[1] * wp1[cc];
            for rr in 2..6 {
                out.u[6 * cc + rr][l] = j0[rr] * wp0[cc] + j1[rr] * wp1[cc];
            }
        }
        let mut idx = 0;
        for cc in 0..6 {
            let (a0, a1) = (w0 * j0[cc], w1 * j1[cc]);
            for rr in cc..6 {
                sums.a[idx][l] += a0 * j0[rr] + a1 * j1[rr];
                idx += 1;
            }
        }
        let (er0, er1) = (w0 * rx, w1 * ry);
        for rr in 0..6 {
            sums.gg[rr][l] += j0[rr] * er0 + j1[rr] * er1;
        }
    }
}
