//! The RANSAC sample loop shared by PnP and the two-view solvers: the seeded sampler, the
//! adaptive iteration count, and samples scored ahead in parallel batches with results
//! identical to the one-sample-at-a-time loop.

use crate::rng::SplitMix64;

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

/// How many samples a loop draws: at least `min_iterations`, at most `max_iterations`,
/// and otherwise until one all-inlier sample has been drawn with probability
/// `confidence` (at the best model's inlier ratio so far).
#[derive(Clone, Copy, Debug)]
pub struct SampleBudget {
    pub confidence: f64,
    pub min_iterations: usize,
    pub max_iterations: usize,
    pub seed: u64,
}

/// Samples scored ahead per batch at most; the first batches are small because until a
/// good model is known every hypothesis passes the bound and is optimised.
pub const MAX_BATCH: usize = 128;
const FIRST_BATCH: usize = 8;
/// Below this many correspondences a batch is scored on the calling thread (the work per
/// sample is too small to pay for the hand-off).
const PARALLEL_MIN_POINTS: usize = 40;

/// Draws `K`-point samples of `n` correspondences, scores up to `max_batch` of them ahead
/// with `score(sample, best cost)` (pure, so in parallel), then hands them in sample order
/// to `take(scored, &mut best cost)`, which keeps a new best model and returns its inlier
/// count for the adaptive stopping rule. Returns the number of samples taken.
///
/// This is exactly the one-sample-at-a-time loop: a sample is scored against the best
/// cost at the start of its batch, never lower than the one the serial loop has when it
/// reaches the sample (the best cost only falls), and partial MSAC sums only grow, so every
/// hypothesis the serial loop keeps gets the same cost and local optimum here, and every one
/// it drops is dropped by `take`. Results do not depend on `max_batch` (1: the serial loop)
/// or the number of threads.
pub fn sample_loop<const K: usize, H: Send>(
    n: usize,
    budget: &SampleBudget,
    max_batch: usize,
    score: impl Fn(&[usize; K], f64) -> H + Sync,
    mut take: impl FnMut(&H, &mut f64) -> Option<usize>,
) -> usize {
    use rayon::prelude::*;
    let mut rng = sampler(budget.seed);
    let mut best_cost = f64::INFINITY;
    let mut needed = budget.max_iterations;
    let mut iterations = 0;
    let mut batch = FIRST_BATCH.min(max_batch.max(1));
    let go_on = |iterations: usize, needed: usize| {
        iterations < budget.max_iterations && (iterations < budget.min_iterations || iterations < needed)
    };
    while go_on(iterations, needed) {
        // The serial loop draws at most this many more samples before it stops.
        let left = budget.max_iterations.min(needed.max(budget.min_iterations)) - iterations;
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
                needed = required_iterations(k as f64 / n as f64, K as i32, budget.confidence, budget.max_iterations);
            }
        }
        batch = (2 * batch).min(max_batch.max(1));
    }
    iterations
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
}
