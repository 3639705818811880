//! Homography LO-RANSAC in normalised camera coordinates (`x₂ ~ H x₁`): four-point DLT
//! hypotheses, MSAC on the symmetric transfer error in pixels, local optimisation by the
//! normalised DLT on the inliers; and the decomposition of a calibrated homography into its
//! (up to eight) motions (Faugeras & Lustman 1988).

use super::essential::Motion;
use super::RansacSettings;
use crate::sampling::{sample_loop, MAX_BATCH};
use super::five_point::null_space;
use super::Views;
use nalgebra::{Matrix3, SMatrix, SymmetricEigen, Vector2, Vector3};

/// Squared transfer errors (pixels²) of correspondence `i`: image 2 under `h`, image 1
/// under `hinv`.
#[inline(always)]
pub fn transfer2(h: &Matrix3<f64>, hinv: &Matrix3<f64>, v: &Views, i: usize) -> (f64, f64) {
    let (x1, x2) = (&v.x1[i], &v.x2[i]);
    let p = h * x1;
    let q = hinv * x2;
    let e2 = if p.z != 0.0 {
        let du = (p.x / p.z - x2.x) * v.f2.0;
        let dv = (p.y / p.z - x2.y) * v.f2.1;
        du * du + dv * dv
    } else {
        f64::INFINITY
    };
    let e1 = if q.z != 0.0 {
        let du = (q.x / q.z - x1.x) * v.f1.0;
        let dv = (q.y / q.z - x1.y) * v.f1.1;
        du * du + dv * dv
    } else {
        f64::INFINITY
    };
    (e1, e2)
}

fn msac(v: &Views, h: &Matrix3<f64>, hinv: &Matrix3<f64>, th2: f64, bound: f64) -> f64 {
    let mut c = 0.0;
    for i in 0..v.len() {
        let (e1, e2) = transfer2(h, hinv, v, i);
        c += e1.min(th2) + e2.min(th2);
        if c > bound {
            return f64::INFINITY;
        }
    }
    c
}

pub fn inlier_mask(v: &Views, h: &Matrix3<f64>, th2: f64) -> Vec<bool> {
    let Some(hinv) = h.try_inverse() else { return vec![false; v.len()] };
    (0..v.len())
        .map(|i| {
            let (e1, e2) = transfer2(h, &hinv, v, i);
            e1 < th2 && e2 < th2
        })
        .collect()
}

pub fn cost(v: &Views, h: &Matrix3<f64>, th2: f64) -> f64 {
    match h.try_inverse() {
        Some(hinv) => msac(v, h, &hinv, th2, f64::INFINITY),
        None => f64::INFINITY,
    }
}

fn dlt_rows(a: &Vector2<f64>, b: &Vector2<f64>) -> [[f64; 9]; 2] {
    let (x, y) = (a.x, a.y);
    let (u, w) = (b.x, b.y);
    [[0.0, 0.0, 0.0, -x, -y, -1.0, w * x, w * y, w], [x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, -u]]
}

fn cross2(a: &Vector2<f64>, b: &Vector2<f64>, c: &Vector2<f64>) -> f64 {
    (b - a).perp(&(c - a))
}

/// Homography through four correspondences; `None` when three points of one view are
/// (nearly) collinear.
pub fn four_point(p1: &[Vector2<f64>; 4], p2: &[Vector2<f64>; 4]) -> Option<Matrix3<f64>> {
    for p in [p1, p2] {
        let scale = (p[0] - p[2]).norm_squared().max((p[1] - p[3]).norm_squared());
        for (a, b, c) in [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)] {
            if cross2(&p[a], &p[b], &p[c]).abs() <= 1e-9 * scale {
                return None;
            }
        }
    }
    let mut rows = [[0.0; 9]; 8];
    for k in 0..4 {
        let r = dlt_rows(&p1[k], &p2[k]);
        rows[2 * k] = r[0];
        rows[2 * k + 1] = r[1];
    }
    let ns: [[f64; 9]; 1] = null_space::<8, 1>(&rows);
    let h = Matrix3::from_row_slice(&ns[0]);
    h.iter().all(|v| v.is_finite()).then_some(h)
}

/// Similarity moving the points' centroid to the origin and their mean distance to √2.
fn hartley(points: impl Iterator<Item = Vector2<f64>> + Clone) -> Matrix3<f64> {
    let (mut n, mut c) = (0.0, Vector2::zeros());
    for p in points.clone() {
        n += 1.0;
        c += p;
    }
    c /= n;
    let d: f64 = points.map(|p| (p - c).norm()).sum::<f64>() / n;
    let s = if d > 0.0 { std::f64::consts::SQRT_2 / d } else { 1.0 };
    Matrix3::new(s, 0.0, -s * c.x, 0.0, s, -s * c.y, 0.0, 0.0, 1.0)
}

/// Normalised DLT on the masked correspondences (least squares, at least 4).
pub fn dlt(v: &Views, mask: &[bool]) -> Option<Matrix3<f64>> {
    let sel = || (0..v.len()).filter(|&i| mask[i]);
    if sel().count() < 4 {
        return None;
    }
    let t1 = hartley(sel().map(|i| v.x1[i].xy()));
    let t2 = hartley(sel().map(|i| v.x2[i].xy()));
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for i in sel() {
        let a = (t1 * v.x1[i]).xy();
        let b = (t2 * v.x2[i]).xy();
        for r in dlt_rows(&a, &b) {
            let r = SMatrix::<f64, 9, 1>::from_column_slice(&r);
            ata.syger(1.0, &r, &r, 1.0);
        }
    }
    ata.fill_upper_triangle_with_lower_triangle();
    let eig = SymmetricEigen::new(ata);
    let k = eig.eigenvalues.imin();
    let hn = Matrix3::from_row_slice(eig.eigenvectors.column(k).as_slice());
    let h = t2.try_inverse()? * hn * t1;
    h.iter().all(|x| x.is_finite()).then_some(h)
}

pub struct HomographyFit {
    pub h: Option<Matrix3<f64>>,
    pub inliers: Vec<bool>,
    pub iterations: usize,
}

/// One sample's homography scored ahead of the serial pass of [`ransac_batched`]: its MSAC
/// cost (∞ above the bound it was scored with, or no model) and, under the bound, the
/// locally optimised homography and its cost.
struct Hypothesis {
    cost: f64,
    optimised: Option<(Matrix3<f64>, f64)>,
}

/// Pure in its arguments, so samples can be scored in any order or in parallel.
fn hypothesis(v: &Views, idx: &[usize; 4], th2: f64, bound: f64) -> Hypothesis {
    let none = Hypothesis { cost: f64::INFINITY, optimised: None };
    let Some(h) = four_point(&idx.map(|i| v.x1[i].xy()), &idx.map(|i| v.x2[i].xy())) else {
        return none;
    };
    let Some(hinv) = h.try_inverse() else { return none };
    let c = msac(v, &h, &hinv, th2, bound);
    if c >= bound {
        return Hypothesis { cost: c, optimised: None };
    }
    let mut model = h;
    let mut model_cost = c;
    // Local optimisation: re-fit on the inliers while that lowers the cost.
    for _ in 0..4 {
        let mask = inlier_mask(v, &model, th2);
        let Some(lo) = dlt(v, &mask) else { break };
        let lc = cost(v, &lo, th2);
        if lc < model_cost {
            model = lo;
            model_cost = lc;
        } else {
            break;
        }
    }
    Hypothesis { cost: c, optimised: Some((model, model_cost)) }
}

pub fn ransac(v: &Views, s: &RansacSettings) -> HomographyFit {
    ransac_batched(v, s, MAX_BATCH)
}

/// Four-point LO-RANSAC over `crate::sampling::sample_loop` (`max_batch` samples scored ahead;
/// the result does not depend on it).
pub(super) fn ransac_batched(v: &Views, s: &RansacSettings, max_batch: usize) -> HomographyFit {
    let n = v.len();
    let mut best: Option<Matrix3<f64>> = None;
    let iterations = sample_loop::<4, Hypothesis>(
        n,
        &s.budget,
        max_batch,
        |idx, best_cost| hypothesis(v, idx, s.th2, best_cost),
        |h, best_cost| {
            if h.cost >= *best_cost {
                return None;
            }
            let (model, model_cost) = h.optimised?;
            *best_cost = model_cost;
            best = Some(model);
            Some(inlier_mask(v, &model, s.th2).iter().filter(|b| **b).count())
        },
    );
    match best {
        Some(h) => {
            let mask = inlier_mask(v, &h, s.th2);
            HomographyFit { h: Some(h), inliers: mask, iterations }
        }
        None => HomographyFit { h: None, inliers: vec![false; n], iterations },
    }
}

/// Motions `(R, t/|t|)` of a calibrated homography `H ∝ R + t nᵀ/d` (normalised
/// coordinates): eight candidates, or none when its singular values are (nearly) equal —
/// a pure rotation, whose translation direction is undefined. `h` must be scaled with the
/// sign that makes `x₂ᵀ H x₁ > 0` on its inliers.
pub fn decompose_homography(h: &Matrix3<f64>) -> Vec<Motion> {
    let svd = h.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else { return Vec::new() };
    let s = u.determinant() * vt.determinant();
    let (d1, d2, d3) = (svd.singular_values[0], svd.singular_values[1], svd.singular_values[2]);
    if d3 <= 0.0 || d1 / d3 < 1.0 + 1e-5 {
        return Vec::new();
    }
    let den = d1 * d1 - d3 * d3;
    let a1 = ((d1 * d1 - d2 * d2) / den).sqrt();
    let a3 = ((d2 * d2 - d3 * d3) / den).sqrt();
    let mut out = Vec::with_capacity(8);
    for (e1, e3) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
        let (x1, x3) = (e1 * a1, e3 * a3);
        // d' = +d2.
        let st = (d1 - d3) * x1 * x3 / d2;
        let ct = (d1 * x3 * x3 + d3 * x1 * x1) / d2;
        let rp = Matrix3::new(ct, 0.0, -st, 0.0, 1.0, 0.0, st, 0.0, ct);
        let tp = Vector3::new(x1, 0.0, -x3) * (d1 - d3);
        out.push(Motion { r: u * rp * vt * s, t: (u * tp).normalize() });
        // d' = −d2.
        let sp = (d1 + d3) * x1 * x3 / d2;
        let cp = (d3 * x1 * x1 - d1 * x3 * x3) / d2;
        let rp = Matrix3::new(cp, 0.0, sp, 0.0, -1.0, 0.0, sp, 0.0, -cp);
        let tp = Vector3::new(x1, 0.0, x3) * (d1 + d3);
        out.push(Motion { r: u * rp * vt * s, t: (u * tp).normalize() });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lie::SO3;

    #[test]
    fn decomposition_contains_the_true_motion() {
        for (w, t, n) in [
            (Vector3::new(0.1, -0.2, 0.05), Vector3::new(0.3, 0.1, -0.1), Vector3::new(0.1, -0.2, 1.0)),
            (Vector3::new(-0.3, 0.1, 0.2), Vector3::new(-0.5, 0.4, 0.2), Vector3::new(0.5, 0.3, -1.0)),
        ] {
            let r = SO3::exp(&w).matrix();
            let n = n.normalize();
            let d = 3.0;
            let h = r + t * n.transpose() / d;
            for scale in [1.0, 2.5] {
                let cands = decompose_homography(&(h * scale));
                assert_eq!(cands.len(), 8);
                let tn = t.normalize();
                let best = cands
                    .iter()
                    .map(|m| (m.r - r).abs().max() + (m.t - tn).abs().max())
                    .fold(f64::INFINITY, f64::min);
                assert!(best < 1e-9, "{best}");
                for m in &cands {
                    assert!((m.r.determinant() - 1.0).abs() < 1e-9);
                    assert!((m.r.transpose() * m.r - Matrix3::identity()).abs().max() < 1e-9);
                }
            }
        }
    }

    #[test]
    fn four_points_give_the_exact_homography() {
        let h = Matrix3::new(1.1, 0.05, 0.2, -0.03, 0.95, -0.1, 0.02, 0.01, 1.0);
        let p1 = [Vector2::new(0.1, 0.2), Vector2::new(-0.4, 0.3), Vector2::new(0.5, -0.5), Vector2::new(-0.2, -0.3)];
        let p2 = p1.map(|p| {
            let q = h * Vector3::new(p.x, p.y, 1.0);
            Vector2::new(q.x / q.z, q.y / q.z)
        });
        let est = four_point(&p1, &p2).unwrap();
        let est = est / est[(2, 2)];
        assert!((est - h).abs().max() < 1e-10);
    }
}
