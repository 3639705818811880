//! Absolute pose (PnP): a minimal P3P solver on bearing vectors and LO-RANSAC around it.
//!
//! Conventions (docs/conventions.md): the estimated pose is world-to-camera `T_cw`, so a
//! world point `X` is seen at `π(R X + t)`; it is stored as `[tx ty tz qx qy qz qw]`.
//! Refinement perturbs it on the left, `T_cw ← exp(δ) T_cw`, δ = [ρ, φ].
//!
//! The robust estimator ([`pnp_ransac`]):
//! 1. samples 3 correspondences (seeded, reproducible), solves P3P ([`p3p::p3p`]);
//! 2. scores every candidate by MSAC, `Σ min(‖r‖², τ²)` with `r` the reprojection error in
//!    pixels and τ = `threshold_px` (points behind the camera count τ²);
//! 3. on every new best model runs a local optimisation: Levenberg–Marquardt with the
//!    truncated loss on all points, kept when it lowers the MSAC cost;
//! 4. stops after `k = log(1 − confidence) / log(1 − w³)` samples (w: best inlier ratio),
//!    clamped to `[min_iterations, max_iterations]`;
//! 5. refines the pose by Gauss–Newton/LM on the inliers (`refine`) and re-selects them.
//!
//! Failures are statuses, not errors: too few points, no consensus (no model reaches the
//! inlier count that chance alone would not, see [`chance_inliers`]), or a degenerate
//! configuration (the inliers' pixels lie within τ of one image line, as they do when all
//! points are coplanar with the camera centre or collinear; the pose is then unconstrained
//! or ill-conditioned). A failed result carries no pose.

pub mod p3p;
pub mod ransac;
pub mod refine;

use crate::camera::Pinhole;
use crate::error::{Error, Result};
use crate::lie::SE3;
use nalgebra::{Vector2, Vector3};

pub use ransac::chance_inliers;

/// Outcome of a robust solve.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Status {
    /// A model was found and passed every check.
    Success,
    /// Fewer correspondences than the solver needs (4 for PnP: P3P gives up to four poses).
    TooFewPoints,
    /// No model reached the minimal number of inliers.
    NoConsensus,
    /// The configuration does not determine the model (see the module documentation).
    Degenerate,
}

impl Status {
    pub fn as_str(&self) -> &'static str {
        match self {
            Status::Success => "success",
            Status::TooFewPoints => "too_few_points",
            Status::NoConsensus => "no_consensus",
            Status::Degenerate => "degenerate",
        }
    }

    pub fn is_success(&self) -> bool {
        *self == Status::Success
    }
}

/// Options of [`pnp_ransac`].
#[derive(Clone, Debug)]
pub struct PnpOptions {
    /// Inlier threshold τ on the reprojection error, in pixels (> 0).
    pub threshold_px: f64,
    /// Probability of drawing at least one all-inlier sample, in (0, 1).
    pub confidence: f64,
    /// Upper bound on the number of samples (≥ 1).
    pub max_iterations: usize,
    /// Lower bound on the number of samples (≤ `max_iterations`).
    pub min_iterations: usize,
    /// Inliers a model needs to count as a consensus; `None`: [`chance_inliers`] (at least 4).
    pub min_inliers: Option<usize>,
    /// Seed of the sampler; the same seed and input give the same result.
    pub seed: u64,
    /// Final LM refinement of the pose on the inliers.
    pub refine: bool,
}

impl Default for PnpOptions {
    fn default() -> Self {
        PnpOptions {
            threshold_px: 4.0,
            confidence: 0.9999,
            max_iterations: 10_000,
            min_iterations: 0,
            min_inliers: None,
            seed: 0,
            refine: true,
        }
    }
}

/// Result of [`pnp_ransac`].
#[derive(Clone, Debug)]
pub struct PnpResult {
    pub status: Status,
    /// World-to-camera pose `T_cw`; `None` unless `status` is `Success`.
    pub pose_cw: Option<SE3>,
    /// Inlier mask of the returned pose (all false on failure).
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    /// Samples drawn.
    pub iterations: usize,
    /// MSAC cost `Σ min(‖r‖², τ²)` of the returned pose over all points, in px²
    /// (lower is better); that of the best model seen when the solve failed.
    pub score: f64,
}

pub(crate) fn check_options(
    threshold_px: f64,
    confidence: f64,
    max_iterations: usize,
    min_iterations: usize,
) -> Result<()> {
    if !(threshold_px.is_finite() && threshold_px > 0.0) {
        return Err(Error::invalid("threshold_px", format!("a finite value > 0, got {threshold_px}")));
    }
    if !(confidence > 0.0 && confidence < 1.0) {
        return Err(Error::invalid("confidence", format!("a value in (0, 1), got {confidence}")));
    }
    if max_iterations == 0 || max_iterations > 1_000_000 {
        return Err(Error::invalid(
            "max_iterations",
            format!("a value in [1, 1000000], got {max_iterations}"),
        ));
    }
    if min_iterations > max_iterations {
        return Err(Error::invalid(
            "min_iterations",
            format!("at most max_iterations ({max_iterations}), got {min_iterations}"),
        ));
    }
    Ok(())
}

pub(crate) fn check_camera(k: &Pinhole, name: &str) -> Result<()> {
    let ok = [k.fx, k.fy, k.cx, k.cy].iter().all(|v| v.is_finite()) && k.fx > 0.0 && k.fy > 0.0;
    if ok {
        Ok(())
    } else {
        Err(Error::invalid(name, "finite [fx fy cx cy] with fx > 0 and fy > 0"))
    }
}

pub(crate) fn check_finite<const D: usize>(
    rows: &[nalgebra::SVector<f64, D>],
    name: &str,
) -> Result<()> {
    match rows.iter().position(|r| !r.iter().all(|v| v.is_finite())) {
        Some(i) => Err(Error::invalid(name, format!("finite values; row {i} has NaN or inf"))),
        None => Ok(()),
    }
}

/// Robust world-to-camera pose from 3-D–2-D correspondences (pixels of a pinhole camera).
///
/// `Err` only for invalid arguments (non-finite data, mismatched lengths, `fx`/`fy` ≤ 0,
/// threshold ≤ 0, confidence outside (0, 1)); every geometric failure is a [`Status`].
pub fn pnp_ransac(
    points3d: &[Vector3<f64>],
    pixels: &[Vector2<f64>],
    camera: &Pinhole,
    opts: &PnpOptions,
) -> Result<PnpResult> {
    if points3d.len() != pixels.len() {
        return Err(Error::invalid(
            "points2d",
            format!("as many rows as points3d ({}), got {}", points3d.len(), pixels.len()),
        ));
    }
    check_finite(points3d, "points3d")?;
    check_finite(pixels, "points2d")?;
    check_camera(camera, "intrinsics")?;
    check_options(opts.threshold_px, opts.confidence, opts.max_iterations, opts.min_iterations)?;
    Ok(ransac::solve(points3d, pixels, camera, opts))
}
