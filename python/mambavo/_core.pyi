"""Type stub of the Rust extension `mambavo._core` (built from rust/ by maturin).

Every function takes float64, C-contiguous, finite numpy arrays. Batched inputs have a
leading N dimension; a single row without it is accepted and gives an unbatched result.
Length-1 batches broadcast against length-N ones. Bad input raises TypeError (not an array,
wrong dtype) or ValueError (shape, emptiness, contiguity, NaN/inf, non-unit quaternion,
scale or focal length <= 0), naming the argument. Conventions: docs/conventions.md.
"""

from __future__ import annotations

import os

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]

__version__: str

def so3_exp(phi: F64) -> F64: ...
def so3_log(q: F64) -> F64: ...
def so3_compose(a: F64, b: F64) -> F64: ...
def so3_inverse(q: F64) -> F64: ...
def so3_act(q: F64, points: F64) -> F64: ...
def so3_matrix(q: F64) -> F64: ...
def so3_from_matrix(matrices: F64) -> F64: ...
def so3_adjoint(q: F64) -> F64: ...
def so3_left_jacobian(tangent: F64) -> F64: ...
def so3_right_jacobian(tangent: F64) -> F64: ...
def so3_left_jacobian_inv(tangent: F64) -> F64: ...
def so3_right_jacobian_inv(tangent: F64) -> F64: ...
def se3_exp(xi: F64) -> F64: ...
def se3_log(pose: F64) -> F64: ...
def se3_compose(a: F64, b: F64) -> F64: ...
def se3_inverse(pose: F64) -> F64: ...
def se3_act(pose: F64, points: F64) -> F64: ...
def se3_matrix(pose: F64) -> F64: ...
def se3_adjoint(pose: F64) -> F64: ...
def se3_left_jacobian(tangent: F64) -> F64: ...
def se3_right_jacobian(tangent: F64) -> F64: ...
def se3_left_jacobian_inv(tangent: F64) -> F64: ...
def se3_right_jacobian_inv(tangent: F64) -> F64: ...
def sim3_exp(zeta: F64) -> F64: ...
def sim3_log(pose: F64) -> F64: ...
def sim3_compose(a: F64, b: F64) -> F64: ...
def sim3_inverse(pose: F64) -> F64: ...
def sim3_act(pose: F64, points: F64) -> F64: ...
def sim3_adjoint(pose: F64) -> F64: ...
def sim3_left_jacobian(tangent: F64) -> F64: ...
def sim3_right_jacobian(tangent: F64) -> F64: ...
def sim3_left_jacobian_inv(tangent: F64) -> F64: ...
def sim3_right_jacobian_inv(tangent: F64) -> F64: ...
def project_points(pose_cw: F64, intrinsics: F64, points: F64) -> list[F64]:
    """Returns [pixels (N,2), depth (N,), d_pose (N,2,6), d_point (N,2,3)]."""

def project_inverse_depth(
    host_pose_cw: F64,
    target_pose_cw: F64,
    host_intrinsics: F64,
    target_intrinsics: F64,
    host_pixels: F64,
    inverse_depth: F64,
) -> list[F64]:
    """Returns [pixels (N,2), depth (N,), homogeneous_z (N,), d_host (N,2,6),
    d_target (N,2,6), d_inverse_depth (N,2)]."""

def bundle_adjust(
    poses_cw: F64,
    intrinsics: F64,
    n_fixed: int,
    edge_points: npt.NDArray[np.int64],
    edge_frames: npt.NDArray[np.int64],
    targets: F64,
    weights: F64,
    huber: F64 | None = None,
    *,
    inverse_depth: F64 | None = None,
    point_hosts: npt.NDArray[np.int64] | None = None,
    host_pixels: F64 | None = None,
    points: F64 | None = None,
    max_iterations: int = 20,
    initial_lambda: float = 1e-4,
    function_tolerance: float = 1e-10,
    step_tolerance: float = 1e-12,
    min_depth: float = 1e-3,
    max_residual: float = ...,
    linear_solver: str = "auto",
    return_jacobians: bool = False,
    chord_threshold: float = 1e-2,
    weights_xy: F64 | None = None,
) -> dict:
    """Levenberg–Marquardt BA; see `mambavo.solvers.bundle_adjust` for the documented API.
    Returns poses_cw, inverse_depth or points, residuals, active, robust_weight,
    initial_cost, final_cost, iterations, chord_steps, status and, on request, d_host, d_target, d_point."""

# Geometric solvers (rust/pnp/, rust/twoview.rs). Private: the documented API is
# mambavo.solvers (pnp_ransac, relative_pose, triangulate), which converts the inputs and
# wraps these dicts in dataclasses. Poses [tx ty tz qx qy qz qw]; intrinsics (4,)
# [fx fy cx cy]; scalar arguments are validated by the core (ValueError).
def _pnp_ransac(
    points3d: F64,
    points2d: F64,
    intrinsics: F64,
    threshold_px: float,
    confidence: float,
    max_iterations: int,
    min_iterations: int,
    min_inliers: int | None,
    seed: int,
    refine: bool,
) -> dict:
    """Returns {pose_cw (7,) world-to-camera (NaN on failure), inliers (N,) bool,
    num_inliers, iterations, score (MSAC cost, px²), status}."""

def _relative_pose(
    points1: F64,
    points2: F64,
    intrinsics: F64,
    intrinsics2: F64 | None,
    threshold_px: float,
    confidence: float,
    max_iterations: int,
    min_iterations: int,
    min_inliers: int | None,
    seed: int,
    refine: bool,
    homography_ratio: float,
    min_parallax_deg: float,
    min_point_parallax_deg: float,
    min_triangulated: int,
    max_reprojection_px: float | None,
) -> dict:
    """Returns {pose_21 (7,) x2 = R x1 + t with |t| = 1, model, inliers, num_inliers,
    points3d (N,3), triangulated, num_triangulated, parallax_deg, enough_parallax,
    ambiguous, score_essential, score_homography, homography_ratio, iterations, status}."""

def _triangulate(
    points1: F64,
    points2: F64,
    pose1_cw: F64,
    pose2_cw: F64,
    intrinsics: F64,
    intrinsics2: F64 | None,
    max_reprojection_px: float,
    min_parallax_deg: float,
    refine: bool,
) -> dict:
    """Returns {points3d (N,3) world, valid (N,) bool, parallax_deg, depth1, depth2,
    reprojection_px} (each (N,))."""

# --- pose graphs (rust/py/posegraph.rs); see mambavo.solvers.posegraph for the documented API
def optimize_pose_graph(
    poses: F64,
    edges_i: npt.NDArray[np.int64],
    edges_j: npt.NDArray[np.int64],
    measurements: F64,
    information: F64,
    fixed: npt.NDArray[np.int64],
    *,
    kind: str = "se3",
    robust: str | None = None,
    robust_threshold: float = 1.0,
    max_iterations: int = 100,
    initial_lambda: float = 1e-8,
    function_tolerance: float = 1e-10,
    gradient_tolerance: float = 0.0,
    step_tolerance: float = 1e-12,
    linear_solver: str = "auto",
    initialization: str = "given",
    information_policy: str = "reject",
    repair_floor: float = 1e-6,
) -> dict:
    """Returns poses, initial_cost, final_cost, iterations, accepted, status, edge_chi2,
    robust_weight, outliers and repaired."""

def pose_graph_cost(
    poses: F64,
    edges_i: npt.NDArray[np.int64],
    edges_j: npt.NDArray[np.int64],
    measurements: F64,
    information: F64,
    *,
    kind: str = "se3",
    robust: str | None = None,
    robust_threshold: float = 1.0,
) -> tuple[float, F64]:
    """Returns (½ Σ ρ(eᵀΩe), eᵀΩe per edge)."""

def read_g2o(path: str, *, information_policy: str = "reject", repair_floor: float = 1e-6) -> dict:
    """Returns kind, ids, poses, edges_ij, measurements, information, fixed, repaired."""

def write_g2o(
    path: str,
    kind: str,
    ids: npt.NDArray[np.int64],
    poses: F64,
    edges_i: npt.NDArray[np.int64],
    edges_j: npt.NDArray[np.int64],
    measurements: F64,
    information: F64,
    fixed: npt.NDArray[np.int64],
) -> None: ...

class KeyframeWindow:
    """Keyframe policy and sliding window of keyframe ids (rust/keyframe.rs): a frame is a
    keyframe when its parallax to the last keyframe exceeds ``parallax_px``, when none of
    the last ``max_skipped`` frames is one, or (optional) when the tracked fraction falls
    below ``min_tracked_ratio``. The window keeps the newest ``capacity`` keyframes."""

    def __init__(
        self,
        capacity: int = 10,
        parallax_px: float = 30.0,
        max_skipped: int = 3,
        min_tracked_ratio: float = 0.0,
    ) -> None: ...
    def decide(self, parallax_px: float, tracked_ratio: float = 1.0) -> tuple[bool, str]: ...
    def push(self, frame: int, is_keyframe: bool) -> int | None: ...
    def step(
        self, frame: int, parallax_px: float, tracked_ratio: float = 1.0
    ) -> tuple[bool, str, int | None]: ...
    def remove(self, frame: int) -> bool: ...
    def reset(self) -> None: ...
    def slot(self, frame: int) -> int | None: ...
    @property
    def keyframes(self) -> list[int]: ...
    @property
    def history(self) -> list[int]: ...
    @property
    def reference(self) -> int | None: ...
    @property
    def skipped(self) -> int: ...
    @property
    def capacity(self) -> int: ...
    def __len__(self) -> int: ...

def median_parallax(pixels_a: F64, pixels_b: F64) -> float:
    """Median of ‖b_i − a_i‖ over (N, 2) pixel arrays."""

# Place recognition (rust/bow.rs). Private: the documented API is mambavo.loop.vocabulary
# (Vocabulary, BowVector, BowDatabase), which wraps these. Descriptors are (N, 32) uint8
# (N may be 0); BoW vectors are (words int32 strictly increasing, weights float64).
U8 = npt.NDArray[np.uint8]
I32 = npt.NDArray[np.int32]
I64 = npt.NDArray[np.int64]

class BowVocabulary:
    @staticmethod
    def from_arrays(
        k: int, levels: int, centroids: U8, children: I32, node_word: I32, idf: F64, info: str
    ) -> BowVocabulary:
        """children: the (n, k) table flattened row-major (−1 for none), canonical layout."""
    @staticmethod
    def load(path: str | os.PathLike[str]) -> BowVocabulary:
        """Reads a `.bin` file; ValueError naming it when truncated, corrupt or foreign."""
    def save(self, path: str | os.PathLike[str]) -> None: ...
    def to_bytes(self) -> bytes: ...
    @staticmethod
    def from_bytes(data: bytes, name: str = "<bytes>") -> BowVocabulary: ...
    @staticmethod
    def train(
        descriptors: U8,
        offsets: I64,
        k: int,
        levels: int,
        seed: int = 0,
        iterations: int = 10,
        info: str = "",
        threads: int | None = None,
    ) -> BowVocabulary:
        """k-majority tree; image i is descriptors[offsets[i]:offsets[i+1]]; same result for
        any `threads`."""
    def words_of(self, descriptors: U8) -> I32: ...
    def transform(self, descriptors: U8) -> tuple[I32, F64]: ...
    @property
    def k(self) -> int: ...
    @property
    def levels(self) -> int: ...
    @property
    def num_nodes(self) -> int: ...
    @property
    def num_words(self) -> int: ...
    @property
    def info(self) -> str: ...
    def centroids(self) -> U8: ...
    def children(self) -> I32: ...
    def node_word(self) -> I32: ...
    def idf(self) -> F64: ...

class BowInvertedFile:
    def __init__(self, num_words: int) -> None: ...
    def add(self, key: int, timestamp: float, words: I32, weights: F64) -> int: ...
    def scores(self, words: I32, weights: F64) -> F64: ...
    def query(
        self,
        words: I32,
        weights: F64,
        max_results: int | None = None,
        min_score: float = 0.0,
        max_key: int | None = None,
        max_timestamp: float | None = None,
    ) -> tuple[I64, F64, F64]:
        """(keys, timestamps, scores), best first; ties: smaller key first."""
    @property
    def num_words(self) -> int: ...
    def __len__(self) -> int: ...

def bow_score(words_a: I32, weights_a: F64, words_b: I32, weights_b: F64) -> float:
    """DBoW2's L1 score Σ min(a_i, b_i)."""
