"""SE(3) and Sim(3) pose-graph optimisation and g2o files, solved by the Rust core
(`rust/posegraph/`).

Vertices are poses ``T_i`` (camera-to-world, ``[tx ty tz qx qy qz qw]``, Sim(3) adds ``s``);
an edge ``(i, j)`` measures ``Z_ij ≈ T_i⁻¹ T_j`` with a symmetric positive definite
information ``Ω`` in the tangent order ``[ρ, φ]`` (Sim(3): ``[ρ, φ, σ]``). The error is
``e = log(Z⁻¹ T_i⁻¹ T_j)`` and the cost ``½ Σ ρ(eᵀ Ω e)`` (ρ the identity, Huber or Cauchy).
This is GTSAM's ``BetweenFactor<Pose3>`` objective when the information comes from a g2o file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Optional, Sequence, Union

import numpy as np

from mambavo import _core
from mambavo.solvers._convert import as_float64, as_index

#: Default kernel thresholds on the whitened error norm √(eᵀΩe): √χ²₀.₉₅ with 6 (SE(3)) and
#: 7 (Sim(3)) degrees of freedom.
DEFAULT_ROBUST_THRESHOLD = {"se3": float(np.sqrt(12.591587243743977)), "sim3": float(np.sqrt(14.067140449340169))}

_STORAGE = {"se3": (7, 6), "sim3": (8, 7)}


@dataclass(frozen=True)
class PoseGraphResult:
    """The optimised graph.

    ``poses`` (N, 7) or (N, 8); ``initial_cost`` / ``final_cost``: ``½ Σ ρ(eᵀΩe)`` at the
    given poses and at the result; ``iterations``: linear solves; ``accepted``: accepted
    steps; ``status``: "converged", "max_iterations" or "no_progress"; per edge
    ``edge_chi2`` (eᵀΩe), ``robust_weight`` (ρ′) and ``outliers`` (eᵀΩe above the kernel
    threshold squared); ``repaired``: indices of edges whose information was repaired.
    """

    poses: np.ndarray
    initial_cost: float
    final_cost: float
    iterations: int
    accepted: int
    status: str
    edge_chi2: np.ndarray
    robust_weight: np.ndarray
    outliers: np.ndarray
    repaired: np.ndarray


@dataclass(frozen=True)
class G2oGraph:
    """A g2o file as arrays. ``kind`` is "se3" (poses (N, 7), information (E, 6, 6)) or
    "se2" (poses (N, 3) ``[x y θ]``, information (E, 3, 3)); ``ids`` are the file's vertex
    ids, ``edges_ij`` (E, 2) vertex *indices*; ``fixed`` the FIX vertices (indices);
    ``repaired`` the edges whose information was repaired on reading."""

    kind: str
    ids: np.ndarray
    poses: np.ndarray
    edges_ij: np.ndarray
    measurements: np.ndarray
    information: np.ndarray
    fixed: np.ndarray
    repaired: np.ndarray

    def optimize(self, **kwargs) -> PoseGraphResult:
        """`optimize_pose_graph` on this graph; ``fixed`` defaults to the FIX vertices (or 0)."""
        if self.kind != "se3":
            raise ValueError(f"only SE(3) g2o graphs can be optimised, this one is {self.kind}")
        kwargs.setdefault("fixed", tuple(int(f) for f in self.fixed) or (0,))
        return optimize_pose_graph(self.poses, self.edges_ij, self.measurements, self.information, **kwargs)


def _edges(edges_ij) -> tuple[np.ndarray, np.ndarray]:
    e = as_index(edges_ij, "edges_ij")
    if e.ndim != 2 or e.shape[1] != 2:
        raise ValueError(f"edges_ij must have shape (E, 2), got {e.shape}")
    return np.ascontiguousarray(e[:, 0]), np.ascontiguousarray(e[:, 1])


def _fixed(fixed) -> np.ndarray:
    arr = np.asarray(fixed)
    if arr.size == 0:
        return np.zeros(0, np.int64)
    return as_index(np.atleast_1d(arr).ravel(), "fixed")


def _kind(kind: str) -> tuple[int, int]:
    if kind not in _STORAGE:
        raise ValueError(f"kind must be 'se3' or 'sim3', got {kind!r}")
    return _STORAGE[kind]


def _with_unit_scale(a: np.ndarray, storage: int) -> np.ndarray:
    """Sim(3) given as SE(3) rows: scale 1."""
    if storage == 8 and a.ndim == 2 and a.shape[1] == 7:
        return np.ascontiguousarray(np.concatenate([a, np.ones((a.shape[0], 1))], axis=1))
    return a


def _inputs(poses, edges_ij, measurements, information, kind):
    storage, dim = _kind(kind)
    poses = _with_unit_scale(as_float64(poses, "poses"), storage)
    measurements = _with_unit_scale(as_float64(measurements, "measurements"), storage)
    information = as_float64(information, "information")
    ei, ej = _edges(edges_ij)
    return poses, ei, ej, measurements, information


def _robust(robust, robust_threshold, kind):
    if robust is not None and robust not in ("huber", "cauchy"):
        raise ValueError(f"robust must be None, 'huber' or 'cauchy', got {robust!r}")
    if robust_threshold is None:
        robust_threshold = DEFAULT_ROBUST_THRESHOLD[kind]
    return robust, float(robust_threshold)


def optimize_pose_graph(
    poses,
    edges_ij,
    measurements,
    information,
    *,
    kind: str = "se3",
    fixed: Sequence[int] = (0,),
    robust: Optional[str] = None,
    robust_threshold: Optional[float] = None,
    max_iterations: int = 100,
    initial_lambda: float = 1e-8,
    function_tolerance: float = 1e-10,
    gradient_tolerance: float = 0.0,
    step_tolerance: float = 1e-12,
    linear_solver: str = "auto",
    initialization: str = "given",
    information_policy: str = "reject",
    repair_floor: float = 1e-6,
) -> PoseGraphResult:
    """Levenberg–Marquardt on an SE(3) or Sim(3) pose graph.

    Args:
        poses: (N, 7) SE(3) ``[t, q]`` or, for ``kind="sim3"``, (N, 8) ``[t, q, s]``
            (N, 7 rows get s = 1); camera-to-world ``T_i``.
        edges_ij: (E, 2) integer vertex indices ``(i, j)``.
        measurements: (E, 7) / (E, 8) relative poses ``Z_ij ≈ T_i⁻¹ T_j``.
        information: (E, D, D) or a single (D, D), D = 6 (SE(3)) or 7 (Sim(3)), symmetric
            positive definite, tangent order ``[ρ, φ]`` / ``[ρ, φ, σ]``.
        kind: "se3" or "sim3".
        fixed: vertices held constant (the gauge); at least one.
        robust: None, "huber" or "cauchy"; ``robust_threshold`` is the kernel's threshold on
            the whitened error norm √(eᵀΩe) (default √χ²₀.₉₅: 3.55 for SE(3), 3.75 for Sim(3)).
        max_iterations: linear solves, accepted or not.
        initial_lambda: initial damping, relative to the Hessian diagonal.
        function_tolerance, gradient_tolerance, step_tolerance: convergence on the relative
            cost decrease of an accepted step, the largest gradient entry, the largest step entry.
        linear_solver: "auto" (dense up to 600 unknowns), "dense" or "sparse".
        initialization: "given" (start at ``poses``) or "chordal" (chordal rotations and
            least-squares translations from the edges and the fixed vertices; robust to a poor
            start, not to false edges).
        information_policy: "reject" (a non-SPD information is an error) or "repair"
            (symmetrise and clamp its eigenvalues to ``repair_floor`` × the largest).

    Returns:
        A `PoseGraphResult`.
    """
    poses, ei, ej, measurements, information = _inputs(poses, edges_ij, measurements, information, kind)
    robust, threshold = _robust(robust, robust_threshold, kind)
    fixed_arr = _fixed(fixed)
    if initialization not in ("given", "chordal"):
        raise ValueError(f"initialization must be 'given' or 'chordal', got {initialization!r}")
    for name, v in (("max_iterations", max_iterations),):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {v!r}")
    out = _core.optimize_pose_graph(
        poses,
        ei,
        ej,
        measurements,
        information,
        fixed_arr,
        kind=kind,
        robust=robust,
        robust_threshold=threshold,
        max_iterations=int(max_iterations),
        initial_lambda=float(initial_lambda),
        function_tolerance=float(function_tolerance),
        gradient_tolerance=float(gradient_tolerance),
        step_tolerance=float(step_tolerance),
        linear_solver=linear_solver,
        initialization=initialization,
        information_policy=information_policy,
        repair_floor=float(repair_floor),
    )
    return PoseGraphResult(
        poses=out["poses"],
        initial_cost=out["initial_cost"],
        final_cost=out["final_cost"],
        iterations=out["iterations"],
        accepted=out["accepted"],
        status=out["status"],
        edge_chi2=out["edge_chi2"],
        robust_weight=out["robust_weight"],
        outliers=out["outliers"],
        repaired=out["repaired"],
    )


def pose_graph_cost(
    poses,
    edges_ij,
    measurements,
    information,
    *,
    kind: str = "se3",
    robust: Optional[str] = None,
    robust_threshold: Optional[float] = None,
) -> tuple[float, np.ndarray]:
    """The objective ``½ Σ ρ(eᵀΩe)`` at ``poses`` and the per-edge ``eᵀΩe`` (same inputs and
    conventions as `optimize_pose_graph`)."""
    poses, ei, ej, measurements, information = _inputs(poses, edges_ij, measurements, information, kind)
    robust, threshold = _robust(robust, robust_threshold, kind)
    return _core.pose_graph_cost(
        poses, ei, ej, measurements, information, kind=kind, robust=robust, robust_threshold=threshold
    )


def read_g2o(
    path: Union[str, os.PathLike],
    *,
    information_policy: str = "reject",
    repair_floor: float = 1e-6,
) -> G2oGraph:
    """Reads a g2o file (VERTEX_SE3:QUAT / EDGE_SE3:QUAT, VERTEX_SE2 / EDGE_SE2, FIX).

    A malformed line raises ``ValueError`` naming the path and the line number. Information
    matrices that are not symmetric positive definite raise (``information_policy="reject"``)
    or are repaired (``"repair"``: symmetrise, clamp the eigenvalues to ``repair_floor`` × the
    largest); ``G2oGraph.repaired`` lists the repaired edges.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such g2o file: {path!r}")
    out = _core.read_g2o(path, information_policy=information_policy, repair_floor=float(repair_floor))
    return G2oGraph(
        kind=out["kind"],
        ids=out["ids"],
        poses=out["poses"],
        edges_ij=out["edges_ij"],
        measurements=out["measurements"],
        information=out["information"],
        fixed=out["fixed"],
        repaired=out["repaired"],
    )


def write_g2o(
    path: Union[str, os.PathLike],
    graph: Union[G2oGraph, np.ndarray],
    edges_ij=None,
    measurements=None,
    information=None,
    *,
    ids=None,
    fixed: Sequence[int] = (),
    kind: Optional[str] = None,
) -> None:
    """Writes a g2o file: ``write_g2o(path, g2o_graph)`` or
    ``write_g2o(path, poses, edges_ij, measurements, information, ids=None, fixed=(), kind=None)``
    (kind "se3" for (N, 7) poses, "se2" for (N, 3); ids default to 0..N−1). Numbers are
    written in the shortest form that reads back to the same float64."""
    if isinstance(graph, G2oGraph):
        if edges_ij is not None or measurements is not None or information is not None:
            raise TypeError("give either a G2oGraph or the arrays, not both")
        kind, ids, poses = graph.kind, graph.ids, graph.poses
        edges_ij, measurements, information, fixed = graph.edges_ij, graph.measurements, graph.information, graph.fixed
    else:
        if edges_ij is None or measurements is None or information is None:
            raise TypeError("write_g2o needs poses, edges_ij, measurements and information")
        poses = as_float64(graph, "poses")
    poses = as_float64(poses, "poses")
    if kind is None:
        kind = "se2" if poses.ndim == 2 and poses.shape[1] == 3 else "se3"
    if kind not in ("se3", "se2"):
        raise ValueError(f"kind must be 'se3' or 'se2', got {kind!r}")
    n = poses.shape[0] if poses.ndim == 2 else 0
    ids = np.arange(n, dtype=np.int64) if ids is None else as_index(ids, "ids")
    ei, ej = _edges(edges_ij)
    fixed_arr = _fixed(fixed)
    _core.write_g2o(
        os.fspath(path),
        kind,
        ids,
        poses,
        ei,
        ej,
        as_float64(measurements, "measurements"),
        as_float64(information, "information"),
        fixed_arr,
    )
