//! Essential-matrix LO-RANSAC: five-point hypotheses turned into poses by decomposition and
//! a cheirality test on the sample, MSAC on the Sampson error in pixels, local optimisation
//! (truncated loss; on every hypothesis within 10 % of the best cost) and final refinement
//! on the inliers (Cauchy loss) of `(R, t)` (|t| = 1) by Levenberg–Marquardt on the Sampson
//! error.

use super::five_point::five_point;
use super::Views;
use crate::lie::{hat, SO3};
use super::RansacSettings;
use crate::sampling::{sample_loop, MAX_BATCH};
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

/// A relative pose `x₂ = R x₁ + t` with |t| = 1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Motion {
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
}

impl Motion {
    pub fn essential(&self) -> Matrix3<f64> {
        hat(&self.t) * self.r
    }
}

/// The four motions of an essential matrix: `(R₁, ±t)`, `(R₂, ±t)`.
pub fn decompose_essential(e: &Matrix3<f64>) -> [Motion; 4] {
    let svd = e.svd(true, true);
    let mut u = svd.u.unwrap_or_else(Matrix3::identity);
    let mut vt = svd.v_t.unwrap_or_else(Matrix3::identity);
    // The singular values are sorted decreasingly, so the null directions are the last ones.
    if u.determinant() < 0.0 {
        u = -u;
    }
    if vt.determinant() < 0.0 {
        vt = -vt;
    }
    let w = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let r1 = u * w * vt;
    let r2 = u * w.transpose() * vt;
    let t = u.column(2).into_owned();
    [
        Motion { r: r1, t },
        Motion { r: r1, t: -t },
        Motion { r: r2, t },
        Motion { r: r2, t: -t },
    ]
}

/// Depths `(λ₁, λ₂)` along `f1` (camera 1) and `f2` (camera 2) of the closest points of the
/// two rays (`λ₂ f₂ ≈ λ₁ R f₁ + t`); `None` for parallel rays.
#[inline]
pub fn ray_depths(m: &Motion, f1: &Vector3<f64>, f2: &Vector3<f64>) -> Option<(f64, f64)> {
    let a = m.r * f1;
    let b = f2;
    let aa = a.dot(&a);
    let bb = b.dot(b);
    let ab = a.dot(b);
    let det = aa * bb - ab * ab;
    if det <= 1e-14 * aa * bb {
        return None;
    }
    let at = a.dot(&m.t);
    let bt = b.dot(&m.t);
    let l1 = (-at * bb + ab * bt) / det;
    let l2 = (aa * bt - ab * at) / det;
    Some((l1, l2))
}

/// Squared Sampson error in pixels² of one correspondence under `e`.
#[inline(always)]
pub fn sampson2(e: &Matrix3<f64>, v: &Views, i: usize) -> f64 {
    let (x1, x2) = (&v.x1[i], &v.x2[i]);
    let ex1 = e * x1;
    let etx2 = e.tr_mul(x2);
    let c = x2.dot(&ex1);
    let d = etx2.x * etx2.x * v.w1.0
        + etx2.y * etx2.y * v.w1.1
        + ex1.x * ex1.x * v.w2.0
        + ex1.y * ex1.y * v.w2.1;
    if d > 0.0 {
        c * c / d
    } else {
        f64::INFINITY
    }
}

/// Cost functions of the refinement.
#[derive(Clone, Copy)]
pub enum Loss<'a> {
    /// `Σ min(r², τ²)` over all points (τ² given).
    Truncated(f64),
    /// `Σ s² log(1 + r²/s²)` over the masked points (s² given): least squares that
    /// discounts the few outliers that fall inside the threshold by chance.
    Cauchy(&'a [bool], f64),
}

pub fn cost(v: &Views, m: &Motion, loss: Loss) -> f64 {
    let e = m.essential();
    match loss {
        Loss::Truncated(th2) => (0..v.len()).map(|i| sampson2(&e, v, i).min(th2)).sum(),
        Loss::Cauchy(mask, s2) => (0..v.len())
            .filter(|&i| mask[i])
            .map(|i| s2 * (sampson2(&e, v, i).min(1e18) / s2).ln_1p())
            .sum(),
    }
}

fn msac(v: &Views, e: &Matrix3<f64>, th2: f64, bound: f64) -> f64 {
    let mut c = 0.0;
    for i in 0..v.len() {
        c += sampson2(e, v, i).min(th2);
        if c > bound {
            return f64::INFINITY;
        }
    }
    c
}

pub fn inlier_mask(v: &Views, m: &Motion, th2: f64) -> Vec<bool> {
    let e = m.essential();
    (0..v.len()).map(|i| sampson2(&e, v, i) < th2).collect()
}

/// Orthonormal basis of the plane orthogonal to the unit vector `t`.
fn tangent_basis(t: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let axis = if t.x.abs() < 0.57 {
        Vector3::x()
    } else if t.y.abs() < 0.57 {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let b0 = t.cross(&axis).normalize();
    let b1 = t.cross(&b0);
    (b0, b1)
}

fn retract(m: &Motion, d: &SVector<f64, 5>, b: &(Vector3<f64>, Vector3<f64>)) -> Motion {
    let rot = SO3::exp(&Vector3::new(d[0], d[1], d[2])).matrix();
    let t = (m.t + b.0 * d[3] + b.1 * d[4]).normalize();
    Motion { r: rot * m.r, t }
}

/// Levenberg–Marquardt on the signed Sampson residuals `r = C/√D` over 5 parameters
/// (rotation on the left, translation on the unit sphere).
pub fn refine(v: &Views, m0: &Motion, loss: Loss, max_iterations: usize) -> Motion {
    let mut m = *m0;
    let mut cur = cost(v, &m, loss);
    let mut lambda = 1e-4;
    for _ in 0..max_iterations {
        let basis = tangent_basis(&m.t);
        let e = m.essential();
        let tx = hat(&m.t);
        let de: [Matrix3<f64>; 5] = [
            tx * hat(&Vector3::x()) * m.r,
            tx * hat(&Vector3::y()) * m.r,
            tx * hat(&Vector3::z()) * m.r,
            hat(&basis.0) * m.r,
            hat(&basis.1) * m.r,
        ];
        let mut h = SMatrix::<f64, 5, 5>::zeros();
        let mut g = SVector::<f64, 5>::zeros();
        let mut active = 0;
        for i in 0..v.len() {
            let (th2, on, s2) = match loss {
                Loss::Truncated(th2) => (th2, true, f64::INFINITY),
                Loss::Cauchy(mask, s2) => (f64::INFINITY, mask[i], s2),
            };
            if !on {
                continue;
            }
            let (x1, x2) = (&v.x1[i], &v.x2[i]);
            let ex1 = e * x1;
            let etx2 = e.tr_mul(x2);
            let c = x2.dot(&ex1);
            let d = etx2.x * etx2.x * v.w1.0
                + etx2.y * etx2.y * v.w1.1
                + ex1.x * ex1.x * v.w2.0
                + ex1.y * ex1.y * v.w2.1;
            if d <= 0.0 || c * c / d >= th2 {
                continue;
            }
            active += 1;
            let sd = d.sqrt();
            let r = c / sd;
            let mut j = SVector::<f64, 5>::zeros();
            for k in 0..5 {
                let dex1 = de[k] * x1;
                let detx2 = de[k].tr_mul(x2);
                let dc = x2.dot(&dex1);
                let dd = 2.0
                    * (etx2.x * detx2.x * v.w1.0
                        + etx2.y * detx2.y * v.w1.1
                        + ex1.x * dex1.x * v.w2.0
                        + ex1.y * dex1.y * v.w2.1);
                j[k] = dc / sd - 0.5 * c * dd / (d * sd);
            }
            // Iteratively reweighted: the Cauchy weight 1/(1 + r²/s²) (1 for the truncated loss).
            let w = 1.0 / (1.0 + r * r / s2);
            h.syger(w, &j, &j, 1.0);
            g += j * (w * r);
        }
        h.fill_upper_triangle_with_lower_triangle();
        if active < 5 || cur == 0.0 {
            break;
        }
        let mut accepted = false;
        let mut small = false;
        for _ in 0..8 {
            let mut a = h;
            for k in 0..5 {
                a[(k, k)] += lambda * h[(k, k)] + 1e-15;
            }
            let Some(ch) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let delta = -ch.solve(&g);
            let cand = retract(&m, &delta, &basis);
            let c = cost(v, &cand, loss);
            small = delta.norm() < 1e-15;
            if c <= cur {
                let decrease = cur - c;
                m = cand;
                cur = c;
                lambda = (lambda * 0.1).max(1e-10);
                accepted = true;
                small |= decrease <= 1e-16 * cur;
                break;
            }
            lambda *= 10.0;
            if small {
                break;
            }
        }
        if !accepted || small {
            break;
        }
    }
    m
}

/// Result of the essential-matrix RANSAC.
pub struct EssentialFit {
    pub motion: Option<Motion>,
    pub inliers: Vec<bool>,
    pub iterations: usize,
}


const LO_ITERATIONS: usize = 3;
/// Local optimisation runs on every hypothesis whose MSAC cost is within this factor of the
/// best one (not only on new bests): at high outlier rates the few all-inlier samples score
/// alike, and the best local optimum is not always reached from the best-scoring one.
const LO_WINDOW: f64 = 1.1;
const FINAL_ITERATIONS: usize = 20;

/// One essential-matrix hypothesis of a sample, evaluated ahead of the serial pass of
/// [`ransac_batched`]: its MSAC cost (∞ above the bound it was scored with) and, when that
/// cost was under the bound, the locally optimised motion and its cost (None: no motion
/// puts the sample in front of both cameras).
struct Hypothesis {
    cost: f64,
    optimised: Option<(Motion, f64)>,
}

/// The hypotheses of one sample, scored against `bound` (local optimisation on those
/// under it). Pure in its arguments, so samples can be scored in any order or in parallel.
fn hypotheses(v: &Views, idx: &[usize; 5], th2: f64, bound: f64) -> Vec<Hypothesis> {
    let q1 = idx.map(|i| v.x1[i]);
    let q2 = idx.map(|i| v.x2[i]);
    let mut es: Vec<Matrix3<f64>> = Vec::with_capacity(10);
    five_point(&q1, &q2, &mut es);
    es.iter()
        .map(|e| {
            let c = msac(v, e, th2, bound);
            if c >= bound {
                return Hypothesis { cost: c, optimised: None };
            }
            // The motion with all five sample points in front of both cameras.
            let m = decompose_essential(e).into_iter().find(|m| {
                (0..5).all(|k| ray_depths(m, &q1[k], &q2[k]).is_some_and(|(a, b)| a > 0.0 && b > 0.0))
            });
            let optimised = m.map(|m| {
                let lo = refine(v, &m, Loss::Truncated(th2), LO_ITERATIONS);
                let lo_cost = cost(v, &lo, Loss::Truncated(th2));
                if lo_cost < c {
                    (lo, lo_cost)
                } else {
                    (m, c)
                }
            });
            Hypothesis { cost: c, optimised }
        })
        .collect()
}

pub fn ransac(v: &Views, s: &RansacSettings) -> EssentialFit {
    ransac_batched(v, s, MAX_BATCH)
}

/// LO-RANSAC over [`sample_loop`] (`max_batch` samples scored ahead; the result does not
/// depend on it).
pub(super) fn ransac_batched(v: &Views, s: &RansacSettings, max_batch: usize) -> EssentialFit {
    let n = v.len();
    let mut best: Option<Motion> = None;
    let iterations = sample_loop::<5, Vec<Hypothesis>>(
        n,
        &s.budget,
        max_batch,
        |idx, best_cost| hypotheses(v, idx, s.th2, best_cost * LO_WINDOW),
        |sample, best_cost| {
            let mut kept = None;
            for h in sample {
                if h.cost >= *best_cost * LO_WINDOW {
                    continue;
                }
                let Some((model, mc)) = h.optimised else { continue };
                if mc >= *best_cost {
                    continue;
                }
                *best_cost = mc;
                best = Some(model);
                kept = Some(inlier_mask(v, &model, s.th2).iter().filter(|b| **b).count());
            }
            kept
        },
    );
    let Some(mut m) = best else {
        return EssentialFit { motion: None, inliers: vec![false; n], iterations };
    };
    let mut mask = inlier_mask(v, &m, s.th2);
    if s.refine {
        for _ in 0..3 {
            let r = refine(v, &m, Loss::Cauchy(&mask, s.cauchy2), FINAL_ITERATIONS);
            if cost(v, &r, Loss::Truncated(s.th2)) > cost(v, &m, Loss::Truncated(s.th2)) {
                break;
            }
            m = r;
            let new_mask = inlier_mask(v, &m, s.th2);
            let same = new_mask == mask;
            mask = new_mask;
            if same {
                break;
            }
        }
    }
    EssentialFit { motion: Some(m), inliers: mask, iterations }
}
