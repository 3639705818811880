"""ATE (absolute trajectory error) and RPE (relative pose error), computed as evo does.

Errors follow evo's definitions: the absolute error pose is ``E = P⁻¹ Q`` (estimate P,
reference Q, after association and alignment); the relative one is
``E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j)``. Translation errors are in the trajectories' unit.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple, Union

import numpy as np

from .associate import associate
from .io import read_trajectory
from .trajectory import Trajectory
from .transforms import rotation_angle, se3_inverse, umeyama

__all__ = [
    "ErrorStats",
    "Alignment",
    "APEResult",
    "RPEResult",
    "align_trajectory",
    "ate",
    "rpe",
    "RELATIONS",
    "ALIGNMENTS",
]

RELATIONS = ("translation", "angle_deg", "angle_rad", "rot_part", "full")
ALIGNMENTS = ("none", "se3", "sim3", "scale")
_UNITS = {"translation": "m", "angle_deg": "deg", "angle_rad": "rad", "rot_part": "",
          "full": ""}

TrajectoryLike = Union[Trajectory, str, "os.PathLike[str]", np.ndarray]


@dataclass(frozen=True)
class ErrorStats:
    """Summary statistics of an error array (``std`` is the population deviation)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float
    count: int

    @classmethod
    def from_errors(cls, errors: np.ndarray) -> "ErrorStats":
        e = np.asarray(errors, dtype=np.float64)
        if e.size == 0:
            raise ValueError("no errors to summarise")
        sq = e * e
        return cls(rmse=math.sqrt(float(np.mean(sq))), mean=float(np.mean(e)),
                   median=float(np.median(e)), std=float(np.std(e)), min=float(np.min(e)),
                   max=float(np.max(e)), sse=float(np.sum(sq)), count=int(e.size))

    def as_dict(self) -> Dict[str, float]:
        return {"rmse": self.rmse, "mean": self.mean, "median": self.median, "std": self.std,
                "min": self.min, "max": self.max, "sse": self.sse, "count": self.count}


@dataclass(frozen=True)
class Alignment:
    """The similarity ``x -> scale * rotation @ x + translation`` applied to the estimate."""

    method: str
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0

    @property
    def matrix(self) -> np.ndarray:
        """4x4 Sim(3) matrix ``[[s R, t], [0, 1]]``."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def as_dict(self) -> dict:
        return {"method": self.method, "rotation": self.rotation.tolist(),
                "translation": self.translation.tolist(), "scale": self.scale}


class _Result:
    """Shared accessors of :class:`APEResult` and :class:`RPEResult`."""

    stats: ErrorStats

    @property
    def rmse(self) -> float:
        return self.stats.rmse

    @property
    def mean(self) -> float:
        return self.stats.mean

    @property
    def median(self) -> float:
        return self.stats.median

    @property
    def std(self) -> float:
        return self.stats.std

    @property
    def min(self) -> float:
        return self.stats.min

    @property
    def max(self) -> float:
        return self.stats.max

    @property
    def num_pairs(self) -> int:
        return self.stats.count


@dataclass(frozen=True)
class APEResult(_Result):
    """Absolute trajectory error; ``gt``/``est`` are the associated (and aligned) poses."""

    errors: np.ndarray
    stats: ErrorStats
    relation: str
    unit: str
    alignment: Alignment
    gt: Trajectory
    est: Trajectory

    @property
    def timestamps(self) -> Optional[np.ndarray]:
        return self.est.timestamps

    def as_dict(self) -> dict:
        return {"metric": "ate", "relation": self.relation, "unit": self.unit,
                "pairs": self.num_pairs, **self.stats.as_dict(),
                "alignment": self.alignment.as_dict()}


@dataclass(frozen=True)
class RPEResult(_Result):
    """Relative pose error over index ``pairs`` (K, 2) of the associated trajectories."""

    errors: np.ndarray
    stats: ErrorStats
    relation: str
    unit: str
    delta: float
    delta_unit: str
    pairs: np.ndarray
    alignment: Alignment
    gt: Trajectory
    est: Trajectory

    @property
    def timestamps(self) -> Optional[np.ndarray]:
        """Estimate timestamps at the second pose of each pair (as evo stores them)."""
        ts = self.est.timestamps
        return None if ts is None else ts[self.pairs[:, 1]]

    def as_dict(self) -> dict:
        return {"metric": "rpe", "relation": self.relation, "unit": self.unit,
                "delta": self.delta, "delta_unit": self.delta_unit, "pairs": self.num_pairs,
                **self.stats.as_dict(), "alignment": self.alignment.as_dict()}


def _as_trajectory(x: TrajectoryLike, what: str) -> Trajectory:
    if isinstance(x, Trajectory):
        return x
    if isinstance(x, (str, os.PathLike)):
        return read_trajectory(x)
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 2 and a.shape[1] == 7:
        return Trajectory.from_poses(a, name=what)
    if a.ndim == 2 and a.shape[1] == 8:
        return Trajectory.from_poses(a[:, 1:], a[:, 0], name=what)
    raise ValueError(f"{what}: expected a Trajectory, a file path, or an (N, 7) / (N, 8) array "
                     f"of [t] tx ty tz qx qy qz qw rows; got shape {a.shape}")


def _check_choice(value: str, choices: Tuple[str, ...], what: str) -> None:
    if value not in choices:
        raise ValueError(f"unknown {what} {value!r}; expected one of {choices}")


def align_trajectory(est: Trajectory, gt: Trajectory, method: str = "sim3"
                     ) -> Tuple[Trajectory, Alignment]:
    """Align ``est`` to ``gt`` (same length, already associated) by Umeyama on positions.

    ``method``: ``'none'``, ``'se3'`` (rotation + translation), ``'sim3'`` (+ scale) or
    ``'scale'`` (scale only, as evo's ``-s`` without ``-a``).
    """
    _check_choice(method, ALIGNMENTS, "alignment")
    if len(est) != len(gt):
        raise ValueError(f"cannot align trajectories of {len(est)} and {len(gt)} poses")
    if method == "none":
        return est, Alignment("none")
    rot, t, s = umeyama(est.positions, gt.positions, with_scale=method in ("sim3", "scale"))
    if method == "scale":
        rot, t = np.eye(3), np.zeros(3)
    al = Alignment(method, rot, t, s)
    return est.transformed(rot, t, s), al


def _pose_errors(e: np.ndarray, relation: str) -> np.ndarray:
    if relation == "translation":
        return np.linalg.norm(e[:, :3, 3], axis=1)
    if relation == "angle_rad":
        return rotation_angle(e[:, :3, :3])
    if relation == "angle_deg":
        return np.rad2deg(rotation_angle(e[:, :3, :3]))
    if relation == "rot_part":
        return np.linalg.norm(e[:, :3, :3] - np.eye(3), axis=(1, 2))
    return np.linalg.norm(e - np.eye(4), axis=(1, 2))


def ate(gt: TrajectoryLike, est: TrajectoryLike, *, align: str = "sim3",
        relation: str = "translation", max_diff: float = 0.01, offset: float = 0.0
        ) -> APEResult:
    """Absolute trajectory error of ``est`` against ``gt`` (evo's ``evo_ape``).

    Trajectories are associated by timestamp (``max_diff`` seconds, evo's rule; equal
    lengths when either has no timestamps), the estimate is aligned (``align``: none,
    se3, sim3, scale), then ``relation`` is measured: ``translation`` (distance between
    camera centres), ``angle_deg``/``angle_rad`` (rotation angle of ``P⁻¹ Q``),
    ``rot_part`` (‖R_E − I‖_F) or ``full`` (‖E − I‖_F).
    """
    _check_choice(relation, RELATIONS, "relation")
    _check_choice(align, ALIGNMENTS, "alignment")
    gt_t = _as_trajectory(gt, "reference")
    est_t = _as_trajectory(est, "estimate")
    gt_a, est_a = associate(gt_t, est_t, max_diff=max_diff, offset=offset)
    est_al, al = align_trajectory(est_a, gt_a, align)
    if relation == "translation":
        errors = np.linalg.norm(est_al.positions - gt_a.positions, axis=1)
    else:
        errors = _pose_errors(se3_inverse(est_al.matrices) @ gt_a.matrices, relation)
    return APEResult(errors=errors, stats=ErrorStats.from_errors(errors), relation=relation,
                     unit=_UNITS[relation], alignment=al, gt=gt_a, est=est_al)


def _pairs_by_frames(n: int, delta: int, all_pairs: bool) -> np.ndarray:
    if all_pairs:
        i = np.arange(max(n - delta, 0))
        return np.stack([i, i + delta], 1)
    ids = np.arange(0, n, delta)
    return np.stack([ids[:-1], ids[1:]], 1)


def _pairs_by_path(positions: np.ndarray, delta: float, tol: float,
                   all_pairs: bool) -> np.ndarray:
    if all_pairs:
        dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0),
                                                               axis=1))])
        pairs = []
        for i in range(len(dist) - 1):
            ahead = dist[i + 1:] - dist[i]
            k = int(np.argmin(np.abs(ahead - delta)))
            if abs(ahead[k] - delta) <= tol:
                pairs.append((i, i + 1 + k))
        return np.array(pairs, dtype=np.int64).reshape(-1, 2)
    # evo accumulates step lengths one by one and restarts at each kept pose; a running
    # float sum (not a cumsum difference) keeps the same rounding at the thresholds.
    steps = np.linalg.norm(positions[1:] - positions[:-1], axis=1)
    ids = [0]
    acc = 0.0
    for i, step in enumerate(steps.tolist(), start=1):
        acc += step
        if acc >= delta:
            ids.append(i)
            acc = 0.0
    ids_a = np.array(ids, dtype=np.int64)
    return np.stack([ids_a[:-1], ids_a[1:]], 1)


def rpe(gt: TrajectoryLike, est: TrajectoryLike, *, delta: float = 1,
        delta_unit: str = "frames", relation: str = "translation", align: str = "none",
        max_diff: float = 0.01, offset: float = 0.0, all_pairs: bool = False,
        rel_delta_tol: float = 0.1, pairs_from_reference: bool = False) -> RPEResult:
    """Relative pose error (evo's ``evo_rpe``).

    Pairs are ``delta`` frames apart (``delta_unit='frames'``) or ``delta`` metres of
    travelled path (``'m'``), consecutive unless ``all_pairs``; like evo they are chosen on
    the estimate's poses unless ``pairs_from_reference``. ``align`` is applied to the
    estimate first (evo's ``-a``/``-as``); ``relation`` as in :func:`ate`.
    """
    _check_choice(relation, RELATIONS, "relation")
    _check_choice(align, ALIGNMENTS, "alignment")
    _check_choice(delta_unit, ("frames", "m"), "delta unit")
    if not delta > 0:
        raise ValueError(f"delta must be positive, got {delta}")
    if delta_unit == "frames" and float(delta) != int(delta):
        raise ValueError(f"delta must be an integer number of frames, got {delta}")
    gt_t = _as_trajectory(gt, "reference")
    est_t = _as_trajectory(est, "estimate")
    gt_a, est_a = associate(gt_t, est_t, max_diff=max_diff, offset=offset)
    est_al, al = align_trajectory(est_a, gt_a, align)
    base = gt_a if pairs_from_reference else est_al
    if delta_unit == "frames":
        pairs = _pairs_by_frames(len(base), int(delta), all_pairs)
    else:
        pairs = _pairs_by_path(base.positions, float(delta), float(delta) * rel_delta_tol,
                               all_pairs)
    if len(pairs) == 0:
        raise ValueError(f"delta = {delta} ({delta_unit}) gives no pose pairs over "
                         f"{len(base)} poses; try a smaller delta")
    q, p = gt_a.matrices, est_al.matrices
    i, j = pairs[:, 0], pairs[:, 1]
    q_rel = se3_inverse(q[i]) @ q[j]
    p_rel = se3_inverse(p[i]) @ p[j]
    e = se3_inverse(q_rel) @ p_rel
    errors = _pose_errors(e, relation)
    return RPEResult(errors=errors, stats=ErrorStats.from_errors(errors), relation=relation,
                     unit=_UNITS[relation], delta=float(delta), delta_unit=delta_unit,
                     pairs=pairs, alignment=al, gt=gt_a, est=est_al)
