//! The LO-RANSAC loop of [`super::pnp_ransac`] and the pieces the two-view solvers share:
//! the seeded sampler, the adaptive iteration count and the chance-consensus bound.

use super::p3p::{p3p, Candidate};
use super::refine::{Correspondences, Loss};
use super::{PnpOptions, PnpResult, Status};
use crate::camera::Pinhole;
use crate::lie::{SE3, SO3};
use crate::rng::SplitMix64;
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

/// The sampler of a RANSAC loop with seed `seed` (SplitMix64 with a salted state).
pub fn sampler(seed: u64) -> SplitMix64 {
    SplitMix64::new(seed ^ 0x6A09_E667_F3BC_C908)
}

/// Samples needed to draw one all-inlier sample of size `s` with probability `confidence`
/// when a fraction `w` of the data are inliers.
pub fn required_iterations(w: f64, s: i32, confidence: f64, max_iterations: usize) -> usize {
    if w >= 1.0 {
        return 1;
    }
    let p_good = w.powi(s);
    if p_good <= 0.0 {
        return max_iterations;
    }
    let k = (1.0 - confidence).ln() / (-p_good).ln_1p();
    if k.is_finite() && k < max_iterations as f64 {
        (k.ceil() as usize).max(1)
    } else {
        max_iterations
    }
}

/// The inlier count a model must reach to be told apart from chance: with `n`
/// correspondences that are all outliers, each one is an inlier of a wrong model with
/// probability `p_random`; a model fitted to a sample of `sample` points then has `sample`
/// inliers plus a Binomial(n − sample, p_random) number (taken as Poisson). Returns the
/// smallest count whose chance of being reached by any of `hypotheses` wrong models is
/// below 1 %, and at least `sample + 1`.
pub fn chance_inliers(n: usize, sample: usize, p_random: f64, hypotheses: usize) -> usize {
    let trials = n.saturating_sub(sample);
    let lambda = trials as f64 * p_random.clamp(0.0, 1.0);
    let target = 0.01 / hypotheses.max(1) as f64;
    // P(X ≥ m) = 1 − Σ_{j<m} e^{−λ} λ^j / j!
    let mut pmf = (-lambda).exp();
    let mut cdf = 0.0;
    let mut m = 0;
    while m < trials {
        cdf += pmf;
        m += 1;
        pmf *= lambda / m as f64;
        if 1.0 - cdf < target {
            break;
        }
    }
    (sample + m).max(sample + 1)
}

/// Area of the image in pixels, guessed from the principal point (assumed near the image
/// centre), and at least `fx × fy`.
pub fn image_area(k: &Pinhole) -> f64 {
    (2.0 * k.cx).max(k.fx) * (2.0 * k.cy).max(k.fy)
}

/// Root-mean-square distance of the points to their best-fitting line.
pub fn line_spread(points: impl Iterator<Item = Vector2<f64>> + Clone) -> f64 {
    let (mut n, mut mean) = (0.0, Vector2::zeros());
    for p in points.clone() {
        n += 1.0;
        mean += p;
    }
    if n < 2.0 {
        return 0.0;
    }
    mean /= n;
    let mut cov = Matrix2::zeros();
    for p in points {
        let d = p - mean;
        cov += d * d.transpose();
    }
    cov /= n;
    let (a, b, c) = (cov[(0, 0)], cov[(0, 1)], cov[(1, 1)]);
    let half_trace = 0.5 * (a + c);
    let root = (0.25 * (a - c) * (a - c) + b * b).sqrt();
    (half_trace - root).max(0.0).sqrt()
}

fn to_se3(c: &Candidate) -> SE3 {
    SE3 { rot: SO3::from_matrix(&c.0), t: c.1 }
}

/// MSAC cost of `(r, t)`, abandoned (returning ∞) as soon as it exceeds `bound`.
#[inline]
fn msac(data: &Correspondences, r: &Matrix3<f64>, t: &Vector3<f64>, th2: f64, bound: f64) -> f64 {
    let mut cost = 0.0;
    for i in 0..data.len() {
        cost += match data.residual(r, t, i) {
            Some((_, du, dv)) => (du * du + dv * dv).min(th2),
            None => th2,
        };
        if cost > bound {
            return f64::INFINITY;
        }
    }
    cost
}

fn inlier_mask(data: &Correspondences, pose: &SE3, th2: f64) -> Vec<bool> {
    let r = pose.rot.matrix();
    (0..data.len())
        .map(|i| data.residual(&r, &pose.t, i).is_some_and(|(_, du, dv)| du * du + dv * dv < th2))
        .collect()
}

/// Local optimisation steps run on every new best model, and final refinement steps.
const LO_ITERATIONS: usize = 10;
const FINAL_ITERATIONS: usize = 20;
/// Rounds of (refine on the inliers, re-select the inliers) at the end.
const FINAL_ROUNDS: usize = 3;

pub(super) fn solve(
    points3d: &[Vector3<f64>],
    pixels: &[Vector2<f64>],
    camera: &Pinhole,
    opts: &PnpOptions,
) -> PnpResult {
    let n = points3d.len();
    let failure = |status: Status, iterations: usize, score: f64| PnpResult {
        status,
        pose_cw: None,
        inliers: vec![false; n],
        num_inliers: 0,
        iterations,
        score,
    };
    if n < 4 {
        return failure(Status::TooFewPoints, 0, f64::NAN);
    }
    let th2 = opts.threshold_px * opts.threshold_px;
    let p_random = (std::f64::consts::PI * th2 / image_area(camera)).min(1.0);
    let min_inliers = opts
        .min_inliers
        .unwrap_or_else(|| chance_inliers(n, 3, p_random, 4 * opts.max_iterations))
        .max(4);

    let data = Correspondences {
        points: points3d.iter().map(|p| [p.x, p.y, p.z]).collect(),
        normalized: pixels
            .iter()
            .map(|p| [(p.x - camera.cx) / camera.fx, (p.y - camera.cy) / camera.fy])
            .collect(),
        fx: camera.fx,
        fy: camera.fy,
    };
    let bearings: Vec<Vector3<f64>> =
        data.normalized.iter().map(|q| Vector3::new(q[0], q[1], 1.0)).collect();

    let mut rng = sampler(opts.seed);
    let mut candidates: Vec<Candidate> = Vec::with_capacity(4);
    let mut best: Option<SE3> = None;
    let mut best_cost = f64::INFINITY;
    let mut needed = opts.max_iterations;
    let mut iterations = 0;
    while iterations < opts.max_iterations
        && (iterations < opts.min_iterations || iterations < needed)
    {
        iterations += 1;
        let s = rng.sample::<3>(n);
        p3p(
            &[bearings[s[0]], bearings[s[1]], bearings[s[2]]],
            &[points3d[s[0]], points3d[s[1]], points3d[s[2]]],
            &mut candidates,
        );
        for c in &candidates {
            let cost = msac(&data, &c.0, &c.1, th2, best_cost);
            if cost >= best_cost {
                continue;
            }
            let mut model = to_se3(c);
            best_cost = cost;
            // Local optimisation with the truncated loss.
            let lo = data.refine(&model, Loss::Truncated(th2), LO_ITERATIONS);
            let lo_cost = data.cost(&lo, Loss::Truncated(th2));
            if lo_cost < best_cost {
                model = lo;
                best_cost = lo_cost;
            }
            best = Some(model);
            let inliers = inlier_mask(&data, &model, th2).iter().filter(|m| **m).count();
            needed = required_iterations(inliers as f64 / n as f64, 3, opts.confidence, opts.max_iterations);
        }
    }

    let Some(mut pose) = best else {
        // No sample gave a pose: collinear world points, or data that is all outliers.
        let status = if line_spread(pixels.iter().copied()) <= opts.threshold_px {
            Status::Degenerate
        } else {
            Status::NoConsensus
        };
        return failure(status, iterations, f64::NAN);
    };
    let mut mask = inlier_mask(&data, &pose, th2);
    if opts.refine {
        for _ in 0..FINAL_ROUNDS {
            let refined = data.refine(&pose, Loss::Subset(&mask), FINAL_ITERATIONS);
            let new_mask = inlier_mask(&data, &refined, th2);
            let better = data.cost(&refined, Loss::Truncated(th2)) <= data.cost(&pose, Loss::Truncated(th2));
            if !better {
                break;
            }
            pose = refined;
            let same = new_mask == mask;
            mask = new_mask;
            if same {
                break;
            }
        }
    }
    let score = data.cost(&pose, Loss::Truncated(th2));
    let num_inliers = mask.iter().filter(|m| **m).count();
    if num_inliers < min_inliers {
        return failure(Status::NoConsensus, iterations, score);
    }
    let spread = line_spread(pixels.iter().zip(&mask).filter(|(_, m)| **m).map(|(p, _)| *p));
    if spread <= opts.threshold_px {
        return failure(Status::Degenerate, iterations, score);
    }
    PnpResult { status: Status::Success, pose_cw: Some(pose), inliers: mask, num_inliers, iterations, score }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iteration_count_matches_the_formula() {
        // 50 % inliers, samples of 3, 99 %: log(0.01)/log(0.875) = 34.5.
        assert_eq!(required_iterations(0.5, 3, 0.99, 10_000), 35);
        assert_eq!(required_iterations(0.0, 3, 0.99, 123), 123);
        assert_eq!(required_iterations(1.0, 3, 0.99, 123), 1);
    }

    #[test]
    fn chance_bound_grows_with_the_expected_count() {
        assert_eq!(chance_inliers(100, 3, 0.0, 1000), 4);
        let low = chance_inliers(200, 3, 1e-4, 40_000);
        let high = chance_inliers(1000, 3, 1e-3, 40_000);
        assert!(low < high && low >= 5, "{low} {high}");
    }

    #[test]
    fn line_spread_of_collinear_points_is_zero() {
        let pts: Vec<Vector2<f64>> = (0..10).map(|i| Vector2::new(i as f64, 2.0 * i as f64 + 1.0)).collect();
        assert!(line_spread(pts.iter().copied()) < 1e-9);
        let square = [Vector2::new(0.0, 0.0), Vector2::new(2.0, 0.0), Vector2::new(0.0, 2.0), Vector2::new(2.0, 2.0)];
        assert!((line_spread(square.iter().copied()) - 1.0).abs() < 1e-12);
    }
}
