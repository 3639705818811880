//! The LO-RANSAC loop of [`super::pnp_ransac`] (over [`crate::sampling::sample_loop`]) and
//! the pieces the two-view solvers share: the chance-consensus bound, the image area and
//! the line-spread degeneracy test.

use super::p3p::{p3p, Candidate};
use super::refine::{Correspondences, Loss};
use super::{PnpOptions, PnpResult, Status};
use crate::camera::Pinhole;
use crate::lie::{SE3, SO3};
use crate::sampling::{sample_loop, SampleBudget};
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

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

/// One sample's pose candidates scored ahead of the serial pass of [`solve_batched`]: the
/// MSAC cost (∞ above the bound it was scored with) and, under the bound, the locally
/// optimised pose and its cost.
struct Hypothesis {
    cost: f64,
    optimised: Option<(SE3, f64)>,
}

/// The P3P candidates of one sample, scored against `bound` (local optimisation on those
/// under it). Pure in its arguments, so samples can be scored in any order or in parallel.
fn hypotheses(
    data: &Correspondences,
    bearings: &[Vector3<f64>],
    points3d: &[Vector3<f64>],
    s: &[usize; 3],
    th2: f64,
    bound: f64,
) -> Vec<Hypothesis> {
    let mut candidates: Vec<Candidate> = Vec::with_capacity(4);
    p3p(&[bearings[s[0]], bearings[s[1]], bearings[s[2]]], &[points3d[s[0]], points3d[s[1]], points3d[s[2]]], &mut candidates);
    candidates
        .iter()
        .map(|c| {
            let cost = msac(data, &c.0, &c.1, th2, bound);
            if cost >= bound {
                return Hypothesis { cost, optimised: None };
            }
            // Local optimisation with the truncated loss.
            let model = to_se3(c);
            let lo = data.refine(&model, Loss::Truncated(th2), LO_ITERATIONS);
            let lo_cost = data.cost(&lo, Loss::Truncated(th2));
            let optimised = if lo_cost < cost { (lo, lo_cost) } else { (model, cost) };
            Hypothesis { cost, optimised: Some(optimised) }
        })
        .collect()
}

/// One sample at a time: the tracker's PnP problems (a few hundred points, mostly
/// inliers) end after a handful of samples, where a batch scored ahead would optimise
/// samples the serial loop never draws (measured: 0.2 ms a call serially, 0.5–4 ms with
/// batches of up to [`crate::sampling::MAX_BATCH`]).
const PNP_BATCH: usize = 1;

pub(super) fn solve(points3d: &[Vector3<f64>], pixels: &[Vector2<f64>], camera: &Pinhole, opts: &PnpOptions) -> PnpResult {
    solve_batched(points3d, pixels, camera, opts, PNP_BATCH)
}

/// PnP LO-RANSAC with `max_batch` samples scored ahead (the result does not depend on it).
pub(super) fn solve_batched(
    points3d: &[Vector3<f64>],
    pixels: &[Vector2<f64>],
    camera: &Pinhole,
    opts: &PnpOptions,
    max_batch: usize,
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

    let mut best: Option<SE3> = None;
    let budget = SampleBudget {
        confidence: opts.confidence,
        min_iterations: opts.min_iterations,
        max_iterations: opts.max_iterations,
        seed: opts.seed,
    };
    let iterations = sample_loop::<3, Vec<Hypothesis>>(
        n,
        &budget,
        max_batch,
        |idx, bound| hypotheses(&data, &bearings, points3d, idx, th2, bound),
        |sample, best_cost| {
            let mut kept = None;
            for h in sample {
                if h.cost >= *best_cost {
                    continue;
                }
                let Some((model, model_cost)) = h.optimised else { continue };
                *best_cost = model_cost;
                best = Some(model);
                kept = Some(inlier_mask(&data, &model, th2).iter().filter(|m| **m).count());
            }
            kept
        },
    );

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

    /// Scoring samples ahead in parallel batches must not change what PnP-RANSAC finds:
    /// the same pose bit for bit, the same inliers, score and number of samples as the
    /// one-sample-at-a-time loop, at any outlier rate.
    #[test]
    fn batched_pnp_equals_the_serial_loop() {
        let camera = Pinhole { fx: 500.0, fy: 500.0, cx: 320.0, cy: 240.0 };
        let truth = SE3 { rot: SO3::exp(&Vector3::new(0.1, -0.2, 0.05)), t: Vector3::new(0.3, -0.1, 0.5) };
        for (seed, outliers) in [(1u64, 0.0), (2, 0.3), (3, 0.6), (4, 0.8)] {
            let mut rng = crate::rng::SplitMix64::new(seed);
            let mut u = || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
            let n = 200;
            let (mut pts, mut pix) = (Vec::new(), Vec::new());
            for i in 0..n {
                let pc = Vector3::new(4.0 * u() - 2.0, 3.0 * u() - 1.5, 3.0 + 5.0 * u());
                let pw = truth.inverse().act(&pc);
                let mut q = Vector2::new(camera.fx * pc.x / pc.z + camera.cx, camera.fy * pc.y / pc.z + camera.cy);
                q += Vector2::new(u() - 0.5, u() - 0.5);
                if (i as f64) < outliers * n as f64 {
                    q = Vector2::new(640.0 * u(), 480.0 * u());
                }
                pts.push(pw);
                pix.push(q);
            }
            let opts = PnpOptions { threshold_px: 2.0, seed, ..Default::default() };
            let fit = |batch: usize| {
                let r = solve_batched(&pts, &pix, &camera, &opts, batch);
                (r.status, r.pose_cw, r.inliers, r.iterations, r.score.to_bits())
            };
            let serial = fit(1);
            assert_eq!(serial.0, Status::Success, "seed {seed}");
            for batch in [3, 128] {
                assert_eq!(fit(batch), serial, "seed {seed}, batch {batch}");
            }
        }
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
