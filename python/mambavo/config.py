"""The one configuration of the odometry: nested dataclasses and named presets.

Every script and the command line build their settings from here, so no flag is copied::

    from mambavo.config import Config

    cfg = Config.from_preset("default")                         # the paper's settings
    cfg = Config.from_preset("fast", frontend="orb")            # a front end by name
    cfg = Config.from_preset("accurate", ba__iterations=12)     # section__field = value
    cfg = Config.from_preset("default", keyframe={"window": 8}) # a section from a mapping
    cfg2 = cfg.replace(refine="none")

Overrides: a top-level field (``refine``, ``loop_closure``, ``seed``), a whole section
(a dataclass instance or a mapping of its fields), ``section__field=value``, or the
shortcut ``frontend="klt" | "orb" | "sift" | "learned"`` (the front end's name). Unknown
names and invalid values raise ``ValueError`` naming them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any, Callable, Dict, Mapping, Optional, Tuple

__all__ = [
    "Config", "FrontendConfig", "InitConfig", "TrackingConfig", "KeyframeConfig",
    "MappingConfig", "BAConfig", "FinalBAConfig", "PRESETS", "FRONTENDS", "REFINEMENTS",
]

FRONTENDS = ("klt", "orb", "sift", "learned")
REFINEMENTS = ("none", "gmm")


def _check(cond: bool, name: str, expected: str, value: Any) -> None:
    if not cond:
        raise ValueError(f"config {name}: expected {expected}, got {value!r}")


def _positive(obj: Any, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        _check(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0,
               f"{type(obj).__name__}.{n}", "a number > 0", v)


def _non_negative(obj: Any, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        _check(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
               and v >= 0, f"{type(obj).__name__}.{n}", "a finite number >= 0", v)


def _integers(obj: Any, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        _check(isinstance(v, int) and not isinstance(v, bool), f"{type(obj).__name__}.{n}",
               "an integer", v)


@dataclass
class FrontendConfig:
    """Feature front end (``mambavo.frontends``)."""

    #: ``klt`` (Shi-Tomasi + pyramidal Lucas-Kanade), ``orb``, ``sift`` or ``learned`` (GIM).
    name: str = "klt"
    #: Features kept per keyframe (tracked + newly detected).
    max_features: int = 1000
    #: Minimum distance between features in pixels.
    min_distance: int = 8
    #: Shi-Tomasi quality level (relative to the strongest corner).
    quality: float = 0.005
    #: Lucas-Kanade window (pixels, odd) and pyramid levels above the image.
    win_size: int = 21
    pyramid_levels: int = 4
    #: Forward-backward consistency threshold of KLT tracks (pixels).
    fb_threshold: float = 1.0
    #: KLT: normalise each image's mean and contrast (robust to exposure changes).
    normalise: bool = True
    #: KLT: refine each track against the keyframe image it was detected in (no drift;
    #: with ``anchor_warp='affine'``: the ``anchored`` preset).
    anchor_refine: bool = False
    #: KLT anchor refinement: ``"none"`` (translational Lucas-Kanade between the two
    #: images; a track whose refinement disagrees with the chained estimate by more than
    #: ``fb_threshold`` is dropped) or ``"affine"`` (the anchor patch is first warped by the
    #: local affine motion of the track's ``anchor_neighbours`` nearest tracks and both
    #: patches are normalised to a common mean and contrast; where the refinement disagrees
    #: by more than ``anchor_tolerance_px`` the chained estimate is kept). See
    #: docs/odometry.md, known limitations, for what each does to the accuracy.
    anchor_warp: str = "none"
    anchor_neighbours: int = 8
    anchor_tolerance_px: float = 1.5
    #: KLT with ``anchor_warp='affine'``: warp each anchor patch by the camera's rotation
    #: between its anchor image and the current frame (the homography ``K R^T K^-1`` of a
    #: rotation-only fit of that anchor's tracks) and a local affine correction of what the
    #: rotation leaves, instead of the local affine motion alone. Under rotation the image
    #: motion is projective; an affine warp leaves its second-order part as a bias of the
    #: registration that grows with the turn since the anchor. Off: it lowers that bias and
    #: helps the real sequences, but the rotation-heavy synthetic rows do not follow
    #: (docs/odometry.md, known limitations, item 13).
    anchor_rotation: bool = False
    #: Lowe's ratio test of descriptor matching (ORB, SIFT).
    ratio: float = 0.8
    #: Border (pixels) inside which features are not kept.
    border: int = 8
    #: Refine new corners to sub-pixel accuracy (cv2.cornerSubPix).
    subpixel: bool = True
    #: KLT: give each observation the 2x2 information of its patch's structure tensor
    #: over the tracking window (``frontends.base.structure_information``): the weak axis
    #: (along an edge, where a track slides) gets ``structure_ratio * lambda_min /
    #: lambda_max`` of the strong axis's, at most 1. 0: isotropic information.
    structure_ratio: float = 0.0
    #: KLT: attach each observation's structure tensor over the tracking window
    #: (``Observations.structure``), by which the final BA weighs it (``final_ba``): a
    #: window of low texture or on an edge tracks worse (Lucas-Kanade's covariance).
    structure_tensor: bool = False
    #: ``learned``: checkpoint path ("" = the shipped ``mambavo/weights/default.pt``),
    #: network preset (``mambavo.nets.config``) and torch device ("cpu", "cuda:0", ...).
    weights: str = ""
    net_preset: str = "default"
    device: str = "cpu"
    #: ``learned``: coarse match confidence threshold (lower than the matcher's own 0.2:
    #: PnP-RANSAC removes the extra outliers, and more matches keep the tracks alive).
    match_threshold: float = 0.05

    def validate(self) -> None:
        _check(self.name in FRONTENDS, "frontend.name", f"one of {FRONTENDS}", self.name)
        _integers(self, "max_features", "min_distance", "win_size", "pyramid_levels", "border")
        _positive(self, "max_features", "min_distance", "quality", "win_size", "fb_threshold")
        _integers(self, "anchor_neighbours")
        _positive(self, "anchor_tolerance_px")
        _check(self.anchor_warp in ("none", "affine"), "frontend.anchor_warp",
               "'none' or 'affine'", self.anchor_warp)
        _check(self.anchor_neighbours >= 3, "frontend.anchor_neighbours", "an integer >= 3",
               self.anchor_neighbours)
        _check(isinstance(self.anchor_rotation, bool), "frontend.anchor_rotation",
               "True or False", self.anchor_rotation)
        _check(isinstance(self.structure_tensor, bool), "frontend.structure_tensor",
               "True or False", self.structure_tensor)
        _non_negative(self, "pyramid_levels", "border", "structure_ratio")
        _check(self.win_size % 2 == 1 and self.win_size >= 5, "frontend.win_size",
               "an odd integer >= 5", self.win_size)
        _check(0 < self.ratio <= 1, "frontend.ratio", "a number in (0, 1]", self.ratio)
        _check(self.quality < 1, "frontend.quality", "a number in (0, 1)", self.quality)
        _check(self.net_preset in ("default", "paper"), "frontend.net_preset",
               "'default' or 'paper'", self.net_preset)
        _check(isinstance(self.weights, str), "frontend.weights", "a path string", self.weights)
        _check(isinstance(self.device, str) and bool(self.device), "frontend.device",
               "a torch device string", self.device)
        _check(0.0 <= self.match_threshold < 1.0, "frontend.match_threshold",
               "a number in [0, 1)", self.match_threshold)


@dataclass
class InitConfig:
    """Monocular bootstrap by the two-view solver."""

    #: Median parallax (degrees) the two-view solver must report.
    min_parallax_deg: float = 1.0
    #: Triangulated points the bootstrap needs.
    min_triangulated: int = 50
    #: Sampson-error threshold of the essential/homography RANSAC (pixels).
    threshold_px: float = 1.0
    #: Frames to wait for parallax before the reference frame is replaced.
    max_frames: int = 40
    #: Common tracks below which the reference frame is replaced.
    min_tracks: int = 60
    #: A two-view motion is refused while its own rotation leaves more image motion than
    #: ``rotation_ratio`` x that of the best rotation-only fit + ``rotation_slack_px``: its
    #: translation then stands in for rotation (small baselines; measured on synthetic
    #: bootstraps: wrong motions at 8-12x, right ones at 0.9-4x), for at most
    #: ``rotation_refusals`` frames per reference. 0 (default) turns the check off: on the
    #: default KLT it was neutral to mixed (docs/odometry.md, known limitations); with
    #: ``frontend.anchor_warp='affine'`` it removes that option's slow-seed failure.
    rotation_ratio: float = 0.0
    rotation_slack_px: float = 2.0
    rotation_refusals: int = 10
    #: The planar two-fold ambiguity is decided by the third-view test (PnP error of two
    #: frames in between) only when one candidate scores under half the other; past this
    #: parallax (degrees) the better one is taken anyway (0: never): waiting longer loses
    #: the reference's tracks, and a glitch then decides. Measured with the affine KLT
    #: anchors on fr1/360-rate seeds 0-9 at 2 deg: seed 3 11.4 -> 0.91 %, seed 1 1.51 ->
    #: 0.55 %, the others within 0.7 % (docs/odometry.md, known limitations).
    planar_decision_deg: float = 0.0
    #: Frames in a row that the same candidate must win past ``planar_decision_deg``.
    planar_decision_frames: int = 1
    #: A two-view motion is refused while the direction of its camera centre differs by
    #: more than this (degrees) from the previous frame's two-view motion to the same
    #: reference, for at most ``consistency_refusals`` frames per reference: near the
    #: parallax threshold, noise can make the solver jump to a wrong motion (the
    #: rotation-translation ambiguity of small baselines) for one frame, while a real
    #: motion changes direction smoothly. 0 turns the check off.
    consistency_deg: float = 15.0
    consistency_refusals: int = 10
    #: While initialising there is no pose to predict the next frame from, so the front
    #: end starts from the last pair's rotation-only motion once that moves the image by
    #: more than this (median, pixels). Lucas-Kanade started from zero motion (4 pyramid
    #: levels, 21 px window) leaves 1-2 % of its tracks wrong below 25 px of motion but
    #: 17 % (up to all of them) at 25-30 px, wrong tracks that pass the forward-backward
    #: check on repetitive textures (synthetic 2.2 rad/s turns); below this the start
    #: stays at zero motion, where it is reliable. 0: always the last pair's motion (a
    #: large value: never).
    hint_flow_px: float = 15.0
    #: Where the planar test cannot decide between the two-view candidates, take the
    #: motion of a batch bundle adjustment over every frame since the reference, started
    #: from their chained rotation-only fits (mambavo.multiview): on rotation-dominant
    #: motion the pair alone leaves the translation direction 20-30 deg off. Only once the
    #: reference is this many frames old (0: never): over fewer frames the solve has the
    #: pair's ambiguity too (at 10, with one start only: 50-70 deg off on two of ten
    #: seeds; docs/odometry.md, known limitations, item 12).
    multi_view_frames: int = 20
    #: Below twice ``min_parallax_deg`` (where the third-view test does not run yet) the
    #: batch solve above runs only once the pair has stayed ambiguous at or above
    #: ``min_parallax_deg`` for this many frames in a row: slow motion facing a wall keeps
    #: the pair at 1-1.6 deg for the reference's whole life (supersampled slow seed 1: no
    #: frame placed), while on turns the pair's parallax jumps by 2-3x from frame to frame
    #: and a solve taken at one of its peaks is worse than waiting (session 23,
    #: docs/odometry.md, known limitations, item 13 (c)).
    multi_view_steady_frames: int = 3
    #: When the third-view test above decides the planar two-fold ambiguity only because
    #: the parallax forces it (``planar_decision_deg``, no clear win), the batch solve over
    #: the frames since the reference (as ``multi_view_frames``) checks it: the candidate
    #: whose translation direction is within this many degrees of the solve's wins (0: the
    #: third-view test only). On synthetic fr1/360-rate seeds 0-9 the solve's direction was
    #: 0.1-3 deg off the truth at every ambiguous pair but one, 8 deg, where the candidates
    #: were 15-24 deg off; the forced third-view test took a candidate 54 deg off on one
    #: seed. A clear win (2x) is not checked: over a few frames the solve can be the one
    #: that is wrong (session 22, docs/odometry.md, known limitations, item 13 (c)).
    multi_view_decision_deg: float = 15.0
    #: While waiting for parallax with the image moving more than ``top_up_flow_rad`` per
    #: frame (the median flow of the last pair's rotation-only fit divided by the focal
    #: length fx, about the turn per frame in radians), a frame that keeps fewer tracks
    #: than ``top_up_tracks`` detects new features (0: never). Otherwise only the
    #: reference's tracks are followed, and on fast turns they leave the view within a few
    #: frames: consecutive frames then share as few as 11 tracks (synthetic 2.2 rad/s
    #: preset, 640x480: 17-50 px per frame), too few for the final BA to link them
    #: (``final_ba.global_start``). Slower (fr1/360-rate turns at 640x480 reach 15-20
    #: px) it does nothing: the bootstrap's outcomes there are sensitive to any change of
    #: the tracked set. 0.0547 is 25 px at fx = 457 px (640x480, 70 deg field of view);
    #: relative to the focal length because the tracks leave the view after a given turn
    #: whatever the resolution (until session 25 it was 25 px at every size, and at
    #: 320x240 the 2.2 rad/s preset's 15-24 px a frame seldom topped up; docs/odometry.md,
    #: known limitations, item 15).
    top_up_tracks: int = 0
    top_up_flow_rad: float = 0.0547

    def validate(self) -> None:
        _integers(self, "min_triangulated", "max_frames", "min_tracks", "top_up_tracks")
        _non_negative(self, "top_up_tracks", "top_up_flow_rad")
        _positive(self, "min_parallax_deg", "min_triangulated", "threshold_px", "max_frames",
                  "min_tracks")
        _non_negative(self, "rotation_ratio", "rotation_slack_px", "rotation_refusals",
                      "planar_decision_deg", "consistency_deg", "consistency_refusals")
        _integers(self, "rotation_refusals", "planar_decision_frames", "consistency_refusals")
        _positive(self, "planar_decision_frames")
        _non_negative(self, "hint_flow_px")
        _integers(self, "multi_view_frames", "multi_view_steady_frames")
        _non_negative(self, "multi_view_frames", "multi_view_decision_deg")
        _positive(self, "multi_view_steady_frames")


@dataclass
class TrackingConfig:
    """Per-frame pose: PnP-RANSAC on the map points, and the loss rules."""

    #: PnP-RANSAC inlier threshold (pixels).
    pnp_threshold_px: float = 3.0
    #: Inliers below which a frame is not placed (tracking is lost).
    min_inliers: int = 20
    #: Consecutive frames without a pose after which the map is re-initialised.
    max_lost_frames: int = 4
    #: When PnP fails but the tracks to the reference keyframe are good, place the frame
    #: by the two-view solver (scale from the shared map points or the recent motion).
    two_view_recovery: bool = True
    #: Epipolar (Sampson) threshold in pixels for tracks without a map point.
    epipolar_threshold_px: float = 3.0
    #: Frames whose grey levels vary less than this (std) are featureless (black/white).
    min_image_std: float = 2.0

    def validate(self) -> None:
        _integers(self, "min_inliers", "max_lost_frames")
        _positive(self, "pnp_threshold_px", "min_inliers", "max_lost_frames",
                  "epipolar_threshold_px")
        _non_negative(self, "min_image_std")
        _check(self.min_inliers >= 6, "tracking.min_inliers", "an integer >= 6",
               self.min_inliers)


@dataclass
class KeyframeConfig:
    """Keyframe policy and window (paper §4): parallax > 30 px, or none of the last 3."""

    parallax_px: float = 30.0
    max_skipped: int = 3
    #: Optional extra rule: keyframe when fewer than this fraction of the last keyframe's
    #: features are tracked (0 disables it; the paper has only the two rules above).
    min_tracked_ratio: float = 0.0
    #: Measure the parallax after removing the rotation (a turn on the spot has none).
    rotation_compensated: bool = False
    #: Keyframes in the sliding window (W).
    window: int = 10
    #: Place a non-keyframe from both keyframes around it: its tracking-time pose relative
    #: to the keyframe before it and relative to the next keyframe's tracking-time pose,
    #: blended by time. Both were fitted to nearly the same map, so the next keyframe's
    #: error is largely the frame's own, and the window BA then corrects the keyframe
    #: (False: relative to the keyframe before it only, as DPVO keeps it).
    place_between: bool = True

    def validate(self) -> None:
        _integers(self, "max_skipped", "window")
        _positive(self, "parallax_px", "max_skipped")
        _check(self.window >= 3, "keyframe.window", "an integer >= 3", self.window)
        _check(0 <= self.min_tracked_ratio <= 1, "keyframe.min_tracked_ratio",
               "a number in [0, 1]", self.min_tracked_ratio)


@dataclass
class MappingConfig:
    """Point creation (triangulation) and pruning."""

    #: Parallax (degrees) a track needs between its host and a later keyframe.
    min_parallax_deg: float = 0.5
    #: Reprojection error bound of a new point in both views (pixels).
    max_reprojection_px: float = 3.0
    #: Tracks without enough parallax become points at the host's median depth, refined
    #: by the window BA (DPVO's initialisation); they keep the rotation through turns.
    immature_points: bool = False
    #: BA weight of an immature point's observations, relative to a mature one's.
    immature_weight: float = 0.1
    #: A depth input is trusted within this range (metres).
    min_depth: float = 0.05
    max_depth: float = 80.0
    #: Relative standard deviation of a depth input: points made from depth keep a prior on
    #: their inverse depth in the window BA (0: depth only initialises points).
    depth_sigma: float = 0.02

    def validate(self) -> None:
        _positive(self, "min_parallax_deg", "max_reprojection_px", "min_depth", "max_depth",
                  "immature_weight")
        _non_negative(self, "depth_sigma")
        _check(self.max_depth > self.min_depth, "mapping.max_depth", "> mapping.min_depth",
               self.max_depth)


@dataclass
class BAConfig:
    """Window bundle adjustment (Rust, `mambavo.solvers.bundle_adjust`)."""

    #: Levenberg-Marquardt iterations per keyframe.
    iterations: int = 6
    #: Huber threshold on the whitened residual (pixels).
    huber_px: float = 1.5
    #: Oldest window keyframes held fixed (2 fixes the monocular gauge: pose and scale).
    n_fixed: int = 2
    #: Edges with a residual above this after BA are removed (pixels).
    outlier_px: float = 3.0
    #: Run a short BA on each new keyframe before triangulating its new points.
    refine_before_triangulation: bool = True
    #: The solver's chord steps (`bundle_adjust(chord_threshold=...)`); off here: with the
    #: window's few iterations they made rotation-heavy monocular runs worse (seeds 1/2:
    #: 18-20 % of the path instead of 7.5 %) and moved the real and slow/fast results by
    #: at most 0.02 m (session 5).
    chord_threshold: float = 0.0
    #: Keyframes that slid out of the window and stay in its BA as fixed poses, with their
    #: observations of the window's points (DPVO keeps edges to frames behind its
    #: optimisation window the same way): the scale then rests on more than the two
    #: oldest window keyframes. Off by default: measured on the development set
    #: (4 anchors, 1 window keyframe fixed) tartanair 0.145 -> 0.119 m, kitti06 0.043 ->
    #: 0.036 m, hololens 0.233 -> 0.235 m, synthetic slow/fast unchanged, rotation-heavy
    #: seeds better on 8 of 10 but the median not (docs/odometry.md), so not yet a default.
    anchor_keyframes: int = 0
    #: Window keyframes held fixed besides the anchors when there are any (0, 1 or 2).
    n_fixed_anchored: int = 1

    def validate(self) -> None:
        _integers(self, "iterations", "n_fixed", "anchor_keyframes", "n_fixed_anchored")
        _positive(self, "iterations", "huber_px", "outlier_px")
        _non_negative(self, "chord_threshold")
        _check(self.n_fixed in (1, 2), "ba.n_fixed", "1 or 2", self.n_fixed)
        _non_negative(self, "anchor_keyframes")
        _check(self.n_fixed_anchored in (0, 1, 2), "ba.n_fixed_anchored", "0, 1 or 2",
               self.n_fixed_anchored)


@dataclass
class FinalBAConfig:
    """Bundle adjustment over every recent frame's tracks when the trajectory is read
    (``Odometry.finish``; ``mambavo.final_ba``). The window BA sees keyframes only, and
    a non-keyframe is placed relative to them; on rotation-dominant motion each frame adds
    little translation, and the frames between keyframes hold most of the constraints.
    Observations that carry a structure tensor (``frontend.structure_tensor``) are
    weighed by it."""

    #: The last this many frames are refined (their tracks kept in a bounded history);
    #: 0: off.
    frames: int = 0
    #: Levenberg-Marquardt iterations.
    iterations: int = 50
    #: Huber threshold on the residual (pixels).
    huber_px: float = 1.5
    #: A track with an observation whose patch differs from its anchor's (the front end's
    #: appearance residual, ``Observations.appearance``; KLT's anchor refinement gives
    #: it) by more than this many times its frame's median is left out: a corner formed by
    #: an occluding edge over the background slides along the edge, a structured error
    #: the BA would fit instead of averaging out. 0 keeps every track.
    appearance_ratio: float = 2.0
    #: Tracks seen in fewer frames are left out.
    min_views: int = 3
    #: Also solve from a global start (``mambavo.global_start``: averaged rotations, then
    #: the centres they make linear) and keep the lower cost; the frames the tracker did
    #: not place (a late bootstrap) join the problem and are placed by it. Only while the
    #: history holds the map's bootstrap (``Odometry``): that is what it guards against.
    global_start: bool = False
    #: Further Levenberg-Marquardt iterations for the lowest-cost solve when it stopped
    #: at ``iterations`` (0: none).
    final_iterations: int = 0
    #: Huber threshold of those further iterations (pixels; 0: ``huber_px``). Tighter
    #: than ``huber_px``, they run whether or not the solve had converged: the winner's
    #: minimum refined under a kernel near KLT's sub-pixel noise, where the structured
    #: errors of a few tenths of a pixel (corners on occluding edges, slow drift) no
    #: longer count in full. Solved under the tight kernel from the start, the same
    #: problem ends in other minima (fr1/360-rate seed 8: 4.7 % instead of 0.3 %).
    final_huber_px: float = 0.0
    #: Then a few rounds of reweighting each track by a Cauchy kernel of this scale
    #: (pixels) on its RMS residual (0: off). A KLT track that goes wrong mostly jumps
    #: about half a pixel a few frames after its anchor and stays there, consistent with
    #: itself: under Huber it still pulls with a constant force, under this its weight
    #: falls as its residual grows (``mambavo.final_ba``).
    track_cauchy_px: float = 0.0
    #: The reweighting rounds also take the tracks that ``appearance_ratio`` left out
    #: (triangulated at the solution first): the filter keeps the choice between the
    #: starts steady, the weights then keep a bad track from pulling.
    reweigh_left_out: bool = False
    #: With ``global_start``, more global starts: the averaged rotations turned about
    #: their mean turning axis by a drift growing linearly to each of these angles
    #: (degrees) over the history (``mambavo.global_start.turned_by_drift``). On fast
    #: turns their error is mostly such a drift (the chain's bias), and a start whose slow
    #: rotation error is 1 deg too large ends in another minimum (synthetic 2.2 rad/s
    #: seed 5: the averaged rotations 1.1 deg off, 4.49 % of the path; with the true
    #: rotations' slow part 0.48 %). Each start is refined through every stage and the
    #: lowest final cost wins: each costs a solve, up to three times ``finish``'s time.
    global_drift_deg: Tuple[float, ...] = ()

    def validate(self) -> None:
        _integers(self, "frames", "iterations", "min_views", "final_iterations")
        _non_negative(self, "final_iterations")
        for name in ("global_start", "reweigh_left_out"):
            _check(isinstance(getattr(self, name), bool), f"final_ba.{name}", "a bool",
                   getattr(self, name))
        _non_negative(self, "frames", "appearance_ratio", "final_huber_px", "track_cauchy_px")
        d = self.global_drift_deg
        _check(isinstance(d, (tuple, list)) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            and abs(v) <= 30 for v in d), "final_ba.global_drift_deg",
            "a tuple of finite numbers within +-30 (degrees)", d)
        _positive(self, "iterations", "huber_px")
        _check(self.frames == 0 or self.frames >= 3, "final_ba.frames", "0 (off) or >= 3",
               self.frames)
        _check(self.min_views >= 2, "final_ba.min_views", "an integer >= 2", self.min_views)
        _check(self.appearance_ratio == 0 or self.appearance_ratio >= 1,
               "final_ba.appearance_ratio", "0 (off) or a number >= 1", self.appearance_ratio)


def merge_overrides(obj: Any, overrides: Mapping[str, Any], sections: Mapping[str, type],
                    what: str, *, shorthands: Optional[Mapping[str, str]] = None,
                    coerce: Optional[Callable[[str, Dict[str, Any]], Dict[str, Any]]] = None
                    ) -> Dict[str, Any]:
    """The fields of the dataclass ``obj`` (sections copied) with ``overrides`` applied: a
    top-level field, a whole section (an instance or a mapping of its fields), a section
    given by a string (``shorthands[section]`` names the field it sets, e.g. ``frontend=
    "orb"``) or ``section__field=value``. ``coerce(section, changes)`` may convert values
    before they are set. Unknown names raise ``ValueError`` naming them (``what`` says
    which configuration). Shared by :class:`Config` and the training configuration."""
    shorthands = shorthands or {}
    values = {f.name: getattr(obj, f.name) for f in fields(obj)}
    values = {k: (dataclasses.replace(v) if is_dataclass(v) else v) for k, v in values.items()}
    nested: Dict[str, Dict[str, Any]] = {}
    for key, value in overrides.items():
        if "__" in key:
            section, sub = key.split("__", 1)
            if section not in sections:
                raise ValueError(f"unknown {what} section {section!r} in {key!r}; "
                                 f"expected one of {tuple(sections)}")
            nested.setdefault(section, {})[sub] = value
        elif key in sections:
            cls_ = sections[key]
            if isinstance(value, cls_):
                values[key] = dataclasses.replace(value)
            elif key in shorthands and isinstance(value, str):
                nested.setdefault(key, {})[shorthands[key]] = value
            elif isinstance(value, Mapping):
                nested.setdefault(key, {}).update(value)
            else:
                raise ValueError(f"{what} {key}: expected a {cls_.__name__} or a mapping "
                                 f"of its fields, got {value!r}")
        elif key in values:
            values[key] = value
        else:
            raise ValueError(f"unknown {what} option {key!r}; expected one of "
                             f"{tuple(values)} or section__field")
    for section, changes in nested.items():
        names = {f.name for f in fields(sections[section])}
        for sub in changes:
            if sub not in names:
                raise ValueError(f"unknown option {section}.{sub}; {section} has "
                                 f"{tuple(sorted(names))}")
        if coerce is not None:
            changes = coerce(section, changes)
        values[section] = dataclasses.replace(values[section], **changes)
    return values


_SECTIONS: Dict[str, type] = {
    "frontend": FrontendConfig,
    "init": InitConfig,
    "tracking": TrackingConfig,
    "keyframe": KeyframeConfig,
    "mapping": MappingConfig,
    "ba": BAConfig,
    "final_ba": FinalBAConfig,
}


@dataclass
class Config:
    """The whole odometry configuration. Build it with :meth:`from_preset`."""

    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    init: InitConfig = field(default_factory=InitConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    keyframe: KeyframeConfig = field(default_factory=KeyframeConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    ba: BAConfig = field(default_factory=BAConfig)
    final_ba: FinalBAConfig = field(default_factory=FinalBAConfig)
    #: ``none`` (robust BA with the matcher's weights) or ``gmm`` (the Geometric Mamba
    #: Module's refinement with the shipped or ``frontend.weights`` checkpoint).
    refine: str = "none"
    #: MambaVO++ loop closure (``mambavo.loop.LoopCloser`` in a background thread).
    loop_closure: bool = False
    #: Seed of every random choice (RANSAC): same input and seed, same output.
    seed: int = 0
    #: The preset this configuration was built from (informational).
    preset: str = "default"

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        for name, cls in _SECTIONS.items():
            section = getattr(self, name)
            _check(isinstance(section, cls), name, cls.__name__, section)
            section.validate()
        _check(self.refine in REFINEMENTS, "refine", f"one of {REFINEMENTS}", self.refine)
        _check(isinstance(self.loop_closure, bool), "loop_closure", "a bool", self.loop_closure)
        _check(isinstance(self.seed, int) and not isinstance(self.seed, bool) and self.seed >= 0,
               "seed", "an integer >= 0", self.seed)

    # --- construction ---------------------------------------------------------------------
    @classmethod
    def from_preset(cls, name: str = "default", **overrides: Any) -> "Config":
        """The named preset (see :data:`PRESETS`) with ``overrides`` applied."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; expected one of {tuple(PRESETS)}")
        cfg = PRESETS[name]()
        cfg.preset = name
        return cfg.replace(**overrides) if overrides else cfg

    def replace(self, **overrides: Any) -> "Config":
        """A copy with ``overrides`` applied (same rules as :meth:`from_preset`)."""
        return Config(**merge_overrides(self, overrides, _SECTIONS, "config",
                                        shorthands={"frontend": "name"}))

    # --- conversion -----------------------------------------------------------------------
    def to_dict(self) -> Dict[str, Any]:
        """Plain nested mapping (JSON-serialisable)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Config":
        """Inverse of :meth:`to_dict` (missing fields take the defaults)."""
        d = dict(d)
        preset = d.pop("preset", "default")
        cfg = cls.from_preset(preset if preset in PRESETS else "default")
        return cfg.replace(**d)


def _default() -> Config:
    return Config()


def _fast() -> Config:
    """Fewer features, smaller windows, fewer BA iterations."""
    return Config(
        frontend=FrontendConfig(max_features=500, min_distance=12, win_size=15,
                                pyramid_levels=3, subpixel=False),
        ba=BAConfig(iterations=4, refine_before_triangulation=False),
    )


def _accurate() -> Config:
    """More features, tighter thresholds, more BA iterations."""
    return Config(
        frontend=FrontendConfig(max_features=1500, min_distance=6, fb_threshold=0.7),
        tracking=TrackingConfig(pnp_threshold_px=2.5),
        ba=BAConfig(iterations=10, huber_px=1.2),
    )


def _anchored() -> Config:
    """Drift-free KLT: each track refined against its anchor keyframe's patch, warped by
    the local affine motion of its neighbours (the Rust core's ``_klt_refine_affine``);
    the planar two-fold ambiguity decided at 2 deg of parallax once the same candidate has
    won 3 frames in a row; immature points (tracks without the parallax to triangulate
    enter the window BA at the host's median depth), which keep the map fed while the
    camera turns. Measured (session 10, OpenCV 5.1, the shared 2-core box): tartanair
    0.048 m, kitti06 0.026 m, hololens 0.442 m against the default's 0.141 / 0.043 /
    0.416 m, and within 1 % on 6 of 10 rotation-heavy sequences at TUM fr1/360's rates
    (the default: 1), at a lower frame rate (README, accuracy; docs/accuracy_history.md)."""
    return Config(
        frontend=FrontendConfig(anchor_refine=True, anchor_warp="affine"),
        init=InitConfig(planar_decision_deg=2.0, planar_decision_frames=3),
        mapping=MappingConfig(immature_points=True),
    )


def _anchored_ba() -> Config:
    """``anchored`` and the final bundle adjustment over the last 300 frames' tracks when the
    trajectory is read (``final_ba``; ``Odometry.finish``): the poses that ``track``
    returns are ``anchored``'s (but for the tracks ``init.top_up_tracks`` adds on fast
    turns while initialising), the trajectory of ``finish`` is refined. Measured
    (session 15, the shared 2-core box): within 1 % on all 10 rotation-heavy sequences
    at TUM fr1/360's rates at 640x480 (``anchored``: 8), better on slow motion at
    640x480, mixed at 320x240 (README, accuracy; docs/accuracy_history.md). Session 17,
    with the 0.3 px refinement: 7 of 10 seeds of the 2.2 rad/s preset at 640x480 and
    every slow and fast synthetic run at both sizes within 1 %; with the structure
    weights 6 of 10 (seeds 1 / 9 at 1.18 / 1.01 %), better on average and on the real
    and fr1/360-rate rows. Session 18, with the per-track reweighting
    (``track_cauchy_px`` 0.1): 7 of 10, lower on 56 of the 62 synthetic runs; with the
    left-out tracks back in it (``reweigh_left_out``) 8 of 10, and 9 of 10 at fr1/360's
    rates at 320x240. Session 20, with starts whose rotations carry a drift of -2 / +2
    deg (``global_drift_deg``): 9 of 10 at 640x480 (seed 5 4.49 -> 0.42 %), the other
    synthetic and the real rows unchanged, ``finish`` up to 5.6x slower on those runs."""
    cfg = _anchored()
    # 300: 13.5 s in finish() with the global start (the bootstrap in the history) and
    # ~8 MiB of history (640x480, structure tensors included); 1,000 frames took 80 s.
    # The track reweighting adds 20 iterations there (34 -> 54; session 18). The drift
    # hypotheses 16.5 -> 25.2 s on a 300-frame slow run (session 20).
    cfg.final_ba = FinalBAConfig(frames=300, global_start=True, final_iterations=250,
                                 final_huber_px=0.3, track_cauchy_px=0.1,
                                 reweigh_left_out=True, global_drift_deg=(-2.0, 2.0))
    # Fast turns while initialising: keep consecutive frames linked for the final BA.
    cfg.init.top_up_tracks = 600
    # The final BA weighs each observation by its window's structure tensor.
    cfg.frontend.structure_tensor = True
    return cfg


#: Named presets: functions returning a fresh :class:`Config`.
PRESETS = {"default": _default, "fast": _fast, "accurate": _accurate,
           "anchored": _anchored, "anchored_ba": _anchored_ba}


def preset_names() -> Tuple[str, ...]:
    return tuple(PRESETS)


def describe(cfg: Optional[Config] = None) -> str:
    """One line per option, for logs."""
    cfg = cfg or Config()
    lines = []
    for k, v in cfg.to_dict().items():
        if isinstance(v, dict):
            lines.extend(f"{k}.{kk} = {vv!r}" for kk, vv in v.items())
        else:
            lines.append(f"{k} = {v!r}")
    return "\n".join(lines)
