//! Two-view initialisation: relative pose from pixel correspondences of two pinhole views,
//! the choice between an essential matrix and a homography, triangulation, and a verdict on
//! whether the pair has enough parallax to initialise a map.
//!
//! [`relative_pose`]:
//! 1. **Essential matrix**: five-point LO-RANSAC (MSAC on the Sampson error in pixels,
//!    threshold τ = `threshold_px`), each hypothesis turned into the motion that puts its
//!    five sample points in front of both cameras; Levenberg–Marquardt on `(R, t)` with
//!    |t| = 1 as local optimisation (truncated loss, on every hypothesis within 10 % of the
//!    best MSAC cost) and final refinement on the inliers (Cauchy loss of scale τ/2, which
//!    discounts outliers that fall inside τ by chance).
//! 2. **Homography**: four-point LO-RANSAC (symmetric transfer error, threshold
//!    τ_H = τ √(5.99/3.84)), normalised DLT on the inliers; it draws at most as many
//!    samples as step 1 did (at least 200).
//! 3. **Model selection** as ORB-SLAM (Mur-Artal et al. 2015, §IV): with σ² = τ²/3.84 (so
//!    τ is the 95 % bound of a 1-dof error), `S_M = Σ_i Σ_views [d² < T_M] (Γ − d²)` with
//!    `T_E = 3.84σ²` on the point–epipolar-line distance, `T_H = 5.99σ²` on the transfer
//!    error and `Γ = 5.99σ²`; the homography is chosen when
//!    `R_H = S_H / (S_H + S_E) > homography_ratio` (0.45).
//! 4. **Motion**: the four decompositions of E, or the eight of H (Faugeras), each scored by
//!    triangulating the inliers; the one with most consistent points wins. It is
//!    *ambiguous* when the runner-up has more than 75 % as many.
//! 5. **Triangulation** of the inliers (linear, then Gauss–Newton in pixels). A point is
//!    *triangulated* when it lies in front of both cameras, reprojects within
//!    `max_reprojection_px` in both views and has a parallax ≥ `min_point_parallax_deg`;
//!    *consistent* when it reprojects well and is in front or too far to tell (parallax
//!    below 0.36°).
//! 6. **Verdict** `enough_parallax`: not ambiguous, at least `min_triangulated` triangulated
//!    points, at least 90 % of the inliers consistent, and a median parallax of the
//!    consistent inliers ≥ `min_parallax_deg`.
//!
//! The relative pose is `T_21` (`x₂ = R x₁ + t`, world = camera 1), stored as
//! `[tx ty tz qx qy qz qw]` with |t| = 1; points are in the frame of camera 1 in units of
//! the baseline. The translation direction is only meaningful when `enough_parallax`.

mod essential;
mod five_point;
mod homography;
mod triangulation;

pub use essential::{decompose_essential, Motion};
pub use five_point::five_point;
pub use homography::{decompose_homography, four_point};
pub use triangulation::{PointChecks, PointEstimate, Verdict, UNDECIDABLE_PARALLAX_DEG};

use crate::camera::Pinhole;
use crate::error::{Error, Result};
use crate::lie::{SE3, SO3};
use crate::pnp::ransac::{chance_inliers, image_area};
use crate::pnp::{check_camera, check_finite, check_options, Status};
use crate::sampling::SampleBudget;
use nalgebra::{Matrix3, Vector2, Vector3};

/// Correspondences in normalised coordinates `[x, y, 1]`, with the focal lengths that turn
/// their errors into pixels (`f`) and the inverse squares used by the Sampson error (`w`).
pub(crate) struct Views {
    pub x1: Vec<Vector3<f64>>,
    pub x2: Vec<Vector3<f64>>,
    pub f1: (f64, f64),
    pub f2: (f64, f64),
    pub w1: (f64, f64),
    pub w2: (f64, f64),
}

impl Views {
    fn new(p1: &[Vector2<f64>], p2: &[Vector2<f64>], k1: &Pinhole, k2: &Pinhole) -> Self {
        Views {
            x1: p1.iter().map(|p| k1.bearing(p.x, p.y)).collect(),
            x2: p2.iter().map(|p| k2.bearing(p.x, p.y)).collect(),
            f1: (k1.fx, k1.fy),
            f2: (k2.fx, k2.fy),
            w1: (1.0 / (k1.fx * k1.fx), 1.0 / (k1.fy * k1.fy)),
            w2: (1.0 / (k2.fx * k2.fx), 1.0 / (k2.fy * k2.fy)),
        }
    }

    pub fn len(&self) -> usize {
        self.x1.len()
    }
}

/// Settings of one LO-RANSAC run (either model): its inlier threshold, the final
/// refinement's Cauchy scale and whether it runs, and the sample loop's budget.
pub(crate) struct RansacSettings {
    pub th2: f64,
    /// Scale² of the Cauchy loss of the final refinement.
    pub cauchy2: f64,
    pub refine: bool,
    pub budget: SampleBudget,
}

/// Which model gave the relative pose.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Model {
    Essential,
    Homography,
    None,
}

impl Model {
    pub fn as_str(&self) -> &'static str {
        match self {
            Model::Essential => "essential",
            Model::Homography => "homography",
            Model::None => "none",
        }
    }
}

/// Options of [`relative_pose`].
#[derive(Clone, Debug)]
pub struct TwoViewOptions {
    /// Inlier threshold τ on the Sampson error in pixels (> 0); ≈ 1.96 σ for pixel noise σ.
    pub threshold_px: f64,
    pub confidence: f64,
    /// Bounds on the samples of each of the two RANSACs.
    pub max_iterations: usize,
    pub min_iterations: usize,
    /// Inliers a model needs; `None`: [`chance_inliers`] (and at least 8).
    pub min_inliers: Option<usize>,
    pub seed: u64,
    /// Local optimisation is always on; this adds the final refinement on the inliers.
    pub refine: bool,
    /// ORB-SLAM's `R_H` threshold above which the homography is chosen.
    pub homography_ratio: f64,
    /// Median parallax (degrees) the verdict asks of the consistent inliers.
    pub min_parallax_deg: f64,
    /// Parallax (degrees) below which a point is not triangulated.
    pub min_point_parallax_deg: f64,
    /// Triangulated points the verdict asks for.
    pub min_triangulated: usize,
    /// Reprojection bound of a triangulated point in each view; `None`: 2 τ.
    pub max_reprojection_px: Option<f64>,
}

impl Default for TwoViewOptions {
    fn default() -> Self {
        TwoViewOptions {
            threshold_px: 2.0,
            confidence: 0.9999,
            max_iterations: 10_000,
            min_iterations: 0,
            min_inliers: None,
            seed: 0,
            refine: true,
            homography_ratio: 0.45,
            min_parallax_deg: 1.0,
            min_point_parallax_deg: 0.5,
            min_triangulated: 50,
            max_reprojection_px: None,
        }
    }
}

/// Result of [`relative_pose`].
#[derive(Clone, Debug)]
pub struct RelativePoseResult {
    pub status: Status,
    pub model: Model,
    /// `T_21` with |t| = 1; `None` unless `status` is `Success`.
    pub pose_21: Option<SE3>,
    /// Inliers of the chosen model.
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    /// Triangulated points in camera 1 (baseline units); NaN where not `triangulated`.
    pub points: Vec<Vector3<f64>>,
    pub triangulated: Vec<bool>,
    pub num_triangulated: usize,
    /// Median parallax of the consistent inliers, degrees (NaN when there are none).
    pub parallax_deg: f64,
    pub enough_parallax: bool,
    /// Another motion explains almost as many points.
    pub ambiguous: bool,
    pub score_essential: f64,
    pub score_homography: f64,
    /// `S_H / (S_H + S_E)`.
    pub homography_ratio: f64,
    /// Samples drawn by both RANSACs together.
    pub iterations: usize,
}

/// ORB-SLAM's chi-square bounds (1 and 2 degrees of freedom, 95 %).
const CHI2_1DOF: f64 = 3.84;
const CHI2_2DOF: f64 = 5.99;
/// A motion is ambiguous when the runner-up has more than this share of consistent points.
const AMBIGUITY: f64 = 0.75;
/// Scale of the Cauchy loss of the final refinement, relative to τ.
const CAUCHY_SCALE: f64 = 0.5;
/// Least sample budget of the homography RANSAC.
const H_MIN_BUDGET: usize = 200;
/// Share of the inliers that must be consistent for the verdict.
const MIN_CONSISTENT: f64 = 0.9;

fn orb_score_essential(v: &Views, m: &Motion, t: f64, gamma: f64) -> f64 {
    let e = m.essential();
    let mut s = 0.0;
    for i in 0..v.len() {
        let ex1 = e * v.x1[i];
        let etx2 = e.tr_mul(&v.x2[i]);
        let c = v.x2[i].dot(&ex1);
        let c2 = c * c;
        let d2 = c2 / (ex1.x * ex1.x * v.w2.0 + ex1.y * ex1.y * v.w2.1);
        let d1 = c2 / (etx2.x * etx2.x * v.w1.0 + etx2.y * etx2.y * v.w1.1);
        for d in [d1, d2] {
            if d < t {
                s += gamma - d;
            }
        }
    }
    s
}

fn orb_score_homography(v: &Views, h: &Matrix3<f64>, t: f64, gamma: f64) -> f64 {
    let Some(hinv) = h.try_inverse() else { return 0.0 };
    let mut s = 0.0;
    for i in 0..v.len() {
        let (e1, e2) = homography::transfer2(h, &hinv, v, i);
        for d in [e1, e2] {
            if d < t {
                s += gamma - d;
            }
        }
    }
    s
}

struct Evaluation {
    consistent: usize,
    triangulated: usize,
}

fn evaluate(m: &Motion, v: &Views, mask: &[bool], checks: &PointChecks) -> Evaluation {
    let mut ev = Evaluation { consistent: 0, triangulated: 0 };
    for i in (0..v.len()).filter(|&i| mask[i]) {
        match checks.judge(&triangulation::triangulate_one(m, v, i, false)) {
            Verdict::Triangulated => {
                ev.triangulated += 1;
                ev.consistent += 1;
            }
            Verdict::Consistent => ev.consistent += 1,
            Verdict::Rejected => {}
        }
    }
    ev
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// The motions without near-duplicates (first occurrence kept).
fn distinct(motions: Vec<Motion>) -> Vec<Motion> {
    let mut out: Vec<Motion> = Vec::with_capacity(motions.len());
    for m in motions {
        if !out.iter().any(|o| (o.r - m.r).abs().max() < 1e-6 && o.t.dot(&m.t) > 1.0 - 1e-9) {
            out.push(m);
        }
    }
    out
}

fn check_lengths(p1: &[Vector2<f64>], p2: &[Vector2<f64>]) -> Result<()> {
    if p1.len() != p2.len() {
        return Err(Error::invalid(
            "points2",
            format!("as many rows as points1 ({}), got {}", p1.len(), p2.len()),
        ));
    }
    check_finite(p1, "points1")?;
    check_finite(p2, "points2")
}

fn check_positive(v: f64, name: &str) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(name, format!("a finite value > 0, got {v}")))
    }
}

/// Relative pose of view 2 with respect to view 1 from pixel correspondences; see the
/// module documentation. `Err` only for invalid arguments.
pub fn relative_pose(
    pixels1: &[Vector2<f64>],
    pixels2: &[Vector2<f64>],
    k1: &Pinhole,
    k2: &Pinhole,
    opts: &TwoViewOptions,
) -> Result<RelativePoseResult> {
    check_lengths(pixels1, pixels2)?;
    check_camera(k1, "intrinsics")?;
    check_camera(k2, "intrinsics2")?;
    check_options(opts.threshold_px, opts.confidence, opts.max_iterations, opts.min_iterations)?;
    if !(opts.homography_ratio >= 0.0 && opts.homography_ratio <= 1.0) {
        return Err(Error::invalid("homography_ratio", "a value in [0, 1]"));
    }
    if !(opts.min_parallax_deg.is_finite() && opts.min_parallax_deg >= 0.0) {
        return Err(Error::invalid("min_parallax_deg", "a finite value ≥ 0"));
    }
    if !(opts.min_point_parallax_deg.is_finite() && opts.min_point_parallax_deg >= 0.0) {
        return Err(Error::invalid("min_point_parallax_deg", "a finite value ≥ 0"));
    }
    if let Some(r) = opts.max_reprojection_px {
        check_positive(r, "max_reprojection_px")?;
    }

    let n = pixels1.len();
    let mut result = RelativePoseResult {
        status: Status::TooFewPoints,
        model: Model::None,
        pose_21: None,
        inliers: vec![false; n],
        num_inliers: 0,
        points: vec![Vector3::repeat(f64::NAN); n],
        triangulated: vec![false; n],
        num_triangulated: 0,
        parallax_deg: f64::NAN,
        enough_parallax: false,
        ambiguous: false,
        score_essential: 0.0,
        score_homography: 0.0,
        homography_ratio: f64::NAN,
        iterations: 0,
    };
    if n < 5 {
        return Ok(result);
    }
    let v = Views::new(pixels1, pixels2, k1, k2);
    let th2 = opts.threshold_px * opts.threshold_px;
    let sigma2 = th2 / CHI2_1DOF;
    let th2_h = CHI2_2DOF * sigma2;

    // Chance consensus: a random point lies within τ of a given epipolar line with
    // probability ≈ 2τ·diagonal/area, within τ_H of a given point with π τ_H²/area.
    let area = image_area(k2);
    let diagonal = ((2.0 * k2.cx).max(k2.fx).powi(2) + (2.0 * k2.cy).max(k2.fy).powi(2)).sqrt();
    let p_e = (2.0 * opts.threshold_px * diagonal / area).min(1.0);
    let p_h = (std::f64::consts::PI * th2_h / area).min(1.0);
    let min_e = opts.min_inliers.unwrap_or_else(|| chance_inliers(n, 5, p_e, 10 * opts.max_iterations)).max(8);
    let min_h = opts.min_inliers.unwrap_or_else(|| chance_inliers(n, 4, p_h, opts.max_iterations)).max(8);

    let settings = |th2: f64, seed: u64| RansacSettings {
        th2,
        cauchy2: CAUCHY_SCALE * CAUCHY_SCALE * th2,
        refine: opts.refine,
        budget: SampleBudget {
            confidence: opts.confidence,
            min_iterations: opts.min_iterations,
            max_iterations: opts.max_iterations,
            seed,
        },
    };
    let ef = essential::ransac(&v, &settings(th2, opts.seed));
    // The homography only has to be found when it explains the data, which makes its
    // RANSAC stop early; otherwise it gets as many samples as the essential matrix took.
    let mut h_settings = settings(th2_h, opts.seed ^ 0x5DEE_CE66_D1CE_4E5B);
    h_settings.budget.max_iterations = opts.max_iterations.min(ef.iterations.max(H_MIN_BUDGET));
    h_settings.budget.min_iterations = opts.min_iterations.min(h_settings.budget.max_iterations);
    let hf = homography::ransac(&v, &h_settings);
    result.iterations = ef.iterations + hf.iterations;
    let e_inliers = ef.inliers.iter().filter(|b| **b).count();
    let h_inliers = hf.inliers.iter().filter(|b| **b).count();
    let e_ok = ef.motion.is_some() && e_inliers >= min_e;
    let h_ok = hf.h.is_some() && h_inliers >= min_h;
    if !e_ok && !h_ok {
        result.status = Status::NoConsensus;
        return Ok(result);
    }
    let gamma = CHI2_2DOF * sigma2;
    if let (true, Some(m)) = (e_ok, &ef.motion) {
        result.score_essential = orb_score_essential(&v, m, th2, gamma);
    }
    if let (true, Some(h)) = (h_ok, &hf.h) {
        result.score_homography = orb_score_homography(&v, h, th2_h, gamma);
    }
    let total = result.score_essential + result.score_homography;
    result.homography_ratio = if total > 0.0 { result.score_homography / total } else { f64::NAN };
    let use_h = h_ok && (!e_ok || result.homography_ratio > opts.homography_ratio);

    let (mask, candidates) = if use_h {
        let mut h = hf.h.unwrap_or_else(Matrix3::identity);
        let sign: f64 = (0..n).filter(|&i| hf.inliers[i]).map(|i| v.x2[i].dot(&(h * v.x1[i])).signum()).sum();
        if sign < 0.0 {
            h = -h;
        }
        result.model = Model::Homography;
        (hf.inliers.clone(), decompose_homography(&h))
    } else {
        let m = ef.motion.unwrap_or(Motion { r: Matrix3::identity(), t: Vector3::z() });
        result.model = Model::Essential;
        let mut c = vec![m];
        c.extend(decompose_essential(&m.essential()));
        (ef.inliers.clone(), c)
    };
    let candidates = distinct(candidates);
    result.num_inliers = mask.iter().filter(|b| **b).count();
    result.inliers = mask.clone();
    if candidates.is_empty() {
        // A homography that is a pure rotation: no translation direction.
        result.status = Status::Degenerate;
        return Ok(result);
    }
    let checks = PointChecks {
        max_reprojection_px: opts.max_reprojection_px.unwrap_or(2.0 * opts.threshold_px),
        min_parallax_deg: opts.min_point_parallax_deg,
    };
    let mut scored: Vec<(Evaluation, Motion)> =
        candidates.into_iter().map(|m| (evaluate(&m, &v, &mask, &checks), m)).collect();
    scored.sort_by_key(|s| std::cmp::Reverse((s.0.consistent, s.0.triangulated)));
    let best_consistent = scored[0].0.consistent;
    result.ambiguous =
        scored.len() > 1 && scored[1].0.consistent as f64 > AMBIGUITY * best_consistent as f64;
    let mut motion = scored[0].1;
    if use_h && opts.refine {
        let loss = essential::Loss::Cauchy(&mask, CAUCHY_SCALE * CAUCHY_SCALE * th2);
        motion = essential::refine(&v, &motion, loss, 20);
    }

    let mut parallaxes = Vec::new();
    let mut consistent = 0;
    for i in (0..n).filter(|&i| mask[i]) {
        let p = triangulation::triangulate_one(&motion, &v, i, true);
        match checks.judge(&p) {
            Verdict::Triangulated => {
                let p = p.expect("judged");
                result.points[i] = p.x;
                result.triangulated[i] = true;
                result.num_triangulated += 1;
                consistent += 1;
                parallaxes.push(p.parallax_deg);
            }
            Verdict::Consistent => {
                consistent += 1;
                parallaxes.push(p.map_or(0.0, |p| p.parallax_deg));
            }
            Verdict::Rejected => {}
        }
    }
    result.parallax_deg = median(parallaxes);
    result.pose_21 = Some(SE3 { rot: SO3::from_matrix(&motion.r), t: motion.t });
    result.status = Status::Success;
    result.enough_parallax = !result.ambiguous
        && result.num_triangulated >= opts.min_triangulated
        && consistent as f64 >= MIN_CONSISTENT * result.num_inliers as f64
        && result.parallax_deg >= opts.min_parallax_deg;
    Ok(result)
}

/// Options of [`triangulate`].
#[derive(Clone, Debug)]
pub struct TriangulationOptions {
    /// Reprojection bound in pixels in each view (> 0).
    pub max_reprojection_px: f64,
    /// Parallax (degrees, ≥ 0) below which a point is not valid.
    pub min_parallax_deg: f64,
    /// Gauss–Newton on the reprojection errors after the linear solution.
    pub refine: bool,
}

impl Default for TriangulationOptions {
    fn default() -> Self {
        TriangulationOptions { max_reprojection_px: 4.0, min_parallax_deg: 1.0, refine: true }
    }
}

/// Result of [`triangulate`]: per correspondence.
#[derive(Clone, Debug)]
pub struct Triangulation {
    /// World points (NaN where the linear system is singular).
    pub points: Vec<Vector3<f64>>,
    /// In front of both cameras, within `max_reprojection_px`, parallax ≥ `min_parallax_deg`.
    pub valid: Vec<bool>,
    pub parallax_deg: Vec<f64>,
    pub depth1: Vec<f64>,
    pub depth2: Vec<f64>,
    /// The larger of the two reprojection errors, pixels.
    pub reprojection_px: Vec<f64>,
}

/// Triangulates correspondences between two views with known world-to-camera poses.
pub fn triangulate(
    pixels1: &[Vector2<f64>],
    pixels2: &[Vector2<f64>],
    pose1_cw: &SE3,
    pose2_cw: &SE3,
    k1: &Pinhole,
    k2: &Pinhole,
    opts: &TriangulationOptions,
) -> Result<Triangulation> {
    check_lengths(pixels1, pixels2)?;
    check_camera(k1, "intrinsics")?;
    check_camera(k2, "intrinsics2")?;
    check_positive(opts.max_reprojection_px, "max_reprojection_px")?;
    if !(opts.min_parallax_deg.is_finite() && opts.min_parallax_deg >= 0.0) {
        return Err(Error::invalid("min_parallax_deg", "a finite value ≥ 0"));
    }
    let v = Views::new(pixels1, pixels2, k1, k2);
    let rel = pose2_cw.compose(&pose1_cw.inverse());
    let m = Motion { r: rel.rot.matrix(), t: rel.t };
    let to_world = pose1_cw.inverse();
    let checks = PointChecks { max_reprojection_px: opts.max_reprojection_px, min_parallax_deg: opts.min_parallax_deg };
    let n = pixels1.len();
    let mut out = Triangulation {
        points: Vec::with_capacity(n),
        valid: Vec::with_capacity(n),
        parallax_deg: Vec::with_capacity(n),
        depth1: Vec::with_capacity(n),
        depth2: Vec::with_capacity(n),
        reprojection_px: Vec::with_capacity(n),
    };
    for i in 0..n {
        let p = triangulation::triangulate_one(&m, &v, i, opts.refine);
        out.valid.push(checks.judge(&p) == Verdict::Triangulated);
        match p {
            Some(p) => {
                out.points.push(to_world.act(&p.x));
                out.parallax_deg.push(p.parallax_deg);
                out.depth1.push(p.depth1);
                out.depth2.push(p.depth2);
                out.reprojection_px.push(p.err1.max(p.err2).sqrt());
            }
            None => {
                out.points.push(Vector3::repeat(f64::NAN));
                out.parallax_deg.push(f64::NAN);
                out.depth1.push(f64::NAN);
                out.depth2.push(f64::NAN);
                out.reprojection_px.push(f64::NAN);
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn uniform(rng: &mut SplitMix64, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// `n` correspondences of a scene (planar or not) seen from two cameras, `outliers` of
    /// them replaced by random pixels, 0.5 px of noise on the rest.
    fn pair(seed: u64, n: usize, outliers: f64, planar: bool) -> (Vec<Vector2<f64>>, Vec<Vector2<f64>>, Pinhole) {
        let k = Pinhole { fx: 500.0, fy: 500.0, cx: 320.0, cy: 240.0 };
        let mut rng = SplitMix64::new(seed);
        let r = SO3::exp(&Vector3::new(0.02, -0.05, 0.01)).matrix();
        let t = Vector3::new(0.3, 0.05, 0.02);
        let (mut p1, mut p2) = (Vec::new(), Vec::new());
        while p1.len() < n {
            let x = uniform(&mut rng, -0.6, 0.6);
            let y = uniform(&mut rng, -0.45, 0.45);
            let z = if planar { 4.0 + 0.5 * x } else { uniform(&mut rng, 2.0, 8.0) };
            let x1 = Vector3::new(x * z, y * z, z);
            let x2 = r * x1 + t;
            let px = |q: &Vector3<f64>, rng: &mut SplitMix64| {
                Vector2::new(k.fx * q.x / q.z + k.cx + uniform(rng, -0.5, 0.5),
                             k.fy * q.y / q.z + k.cy + uniform(rng, -0.5, 0.5))
            };
            let a = px(&x1, &mut rng);
            let mut b = px(&x2, &mut rng);
            if uniform(&mut rng, 0.0, 1.0) < outliers {
                b = Vector2::new(uniform(&mut rng, 0.0, 640.0), uniform(&mut rng, 0.0, 480.0));
            }
            p1.push(a);
            p2.push(b);
        }
        (p1, p2, k)
    }

    /// Scoring samples ahead in parallel batches must not change what the LO-RANSAC
    /// finds: the same motion / homography bit for bit, the same inliers and the same
    /// number of samples as the one-sample-at-a-time loop, at any outlier rate.
    #[test]
    fn batched_ransac_equals_the_serial_loop() {
        for (seed, outliers, planar) in
            [(1, 0.2, false), (2, 0.6, false), (3, 0.8, false), (4, 0.3, true), (5, 0.75, true), (6, 0.0, false)]
        {
            let (p1, p2, k) = pair(seed, 180, outliers, planar);
            let v = Views::new(&p1, &p2, &k, &k);
            let s = RansacSettings {
                th2: 1.0,
                cauchy2: 0.25,
                refine: true,
                budget: SampleBudget { confidence: 0.999, min_iterations: 0, max_iterations: 3000, seed },
            };
            let sh = RansacSettings { th2: 1.56, ..s };
            // (motion, inliers, samples) of both models with `batch` samples scored ahead.
            let fits = |batch: usize| {
                let e = essential::ransac_batched(&v, &s, batch);
                let h = homography::ransac_batched(&v, &sh, batch);
                ((e.motion, e.inliers, e.iterations), (h.h, h.inliers, h.iterations))
            };
            let serial = fits(1);
            assert!(serial.0 .0.is_some(), "seed {seed}: no essential matrix");
            assert!(serial.1 .0.is_some(), "seed {seed}: no homography");
            for batch in [3, 128] {
                assert_eq!(fits(batch), serial, "seed {seed}, batch {batch}");
            }
            if outliers >= 0.6 {
                let (essential_samples, homography_samples) = (serial.0 .2, serial.1 .2);
                assert!(
                    essential_samples > 100 && homography_samples > 100,
                    "seed {seed}: {essential_samples} / {homography_samples} samples: too easy to test"
                );
            }
        }
    }
}
