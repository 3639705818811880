//! The sample loop shared by the essential-matrix and homography LO-RANSACs: their
//! settings, and samples scored ahead in parallel batches with results identical to the
//! one-sample-at-a-time loop.

use crate::pnp::ransac::{required_iterations, sampler};

/// Settings of one LO-RANSAC run (either model).
pub struct RansacSettings {
    pub th2: f64,
    /// Scale² of the Cauchy loss of the final refinement.
    pub cauchy2: f64,
    pub confidence: f64,
    pub min_iterations: usize,
    pub max_iterations: usize,
    pub seed: u64,
    pub refine: bool,
}

/// Samples scored ahead per batch at most; the first batches are small because until a
/// good model is known every hypothesis passes the bound and is optimised.
pub(super) const MAX_BATCH: usize = 128;
const FIRST_BATCH: usize = 8;
/// Below this many correspondences a batch is scored on the calling thread (the work per
/// sample is too small to pay for the hand-off).
const PARALLEL_MIN_POINTS: usize = 40;

/// The sample loop of the essential-matrix and homography LO-RANSACs: draws `K`-point
/// samples of `n` correspondences, scores up to `max_batch` of them ahead with
/// `score(sample, best cost)` (pure, so in parallel), then hands them in sample order to
/// `take(scored, &mut best cost)`, which keeps a new best model and returns its inlier
/// count for the adaptive stopping rule. Returns the number of samples taken.
///
/// This is exactly the one-sample-at-a-time loop: a sample is scored against the best
/// cost at the start of its batch, never lower than the one the serial loop has when it
/// reaches the sample (the best cost only falls), and partial MSAC sums only grow, so every
/// hypothesis the serial loop keeps gets the same cost and local optimum here, and every one
/// it drops is dropped by `take`. Results do not depend on `max_batch` (1: the serial loop)
/// or the number of threads.
pub(super) fn sample_loop<const K: usize, H: Send>(
    n: usize,
    s: &RansacSettings,
    max_batch: usize,
    score: impl Fn(&[usize; K], f64) -> H + Sync,
    mut take: impl FnMut(&H, &mut f64) -> Option<usize>,
) -> usize {
    use rayon::prelude::*;
    let mut rng = sampler(s.seed);
    let mut best_cost = f64::INFINITY;
    let mut needed = s.max_iterations;
    let mut iterations = 0;
    let mut batch = FIRST_BATCH.min(max_batch.max(1));
    let go_on = |iterations: usize, needed: usize| {
        iterations < s.max_iterations && (iterations < s.min_iterations || iterations < needed)
    };
    while go_on(iterations, needed) {
        // The serial loop draws at most this many more samples before it stops.
        let left = s.max_iterations.min(needed.max(s.min_iterations)) - iterations;
        let samples: Vec<[usize; K]> = (0..batch.min(left)).map(|_| rng.sample::<K>(n)).collect();
        let bound = best_cost;
        let scored: Vec<H> = if n >= PARALLEL_MIN_POINTS && samples.len() > 1 {
            samples.par_iter().map(|idx| score(idx, bound)).collect()
        } else {
            samples.iter().map(|idx| score(idx, bound)).collect()
        };
        for h in &scored {
            if !go_on(iterations, needed) {
                return iterations;
            }
            iterations += 1;
            if let Some(k) = take(h, &mut best_cost) {
                needed = required_iterations(k as f64 / n as f64, K as i32, s.confidence, s.max_iterations);
            }
        }
        batch = (2 * batch).min(max_batch.max(1));
    }
    iterations
}
