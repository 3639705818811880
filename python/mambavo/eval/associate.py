"""Timestamp association, following evo's ``sync`` module rule for rule."""

from __future__ import annotations

from typing import Tuple

import numpy as np

from .trajectory import Trajectory

__all__ = ["match_timestamps", "associate"]


def match_timestamps(stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float = 0.01,
                     offset_2: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
    """Indices ``(i1, i2)`` pairing each stamp of ``stamps_1`` with its nearest stamp in
    ``stamps_2 + offset_2``, kept when ``|Δt| <= max_diff``.

    Same rule as evo's ``matching_time_indices``: one match per entry of ``stamps_1``
    (entries of ``stamps_2`` may be used twice); on a tie the earlier stamp wins; an
    unsorted ``stamps_2`` falls back to a linear search.
    """
    s1 = np.asarray(stamps_1, dtype=np.float64)
    s2 = np.asarray(stamps_2, dtype=np.float64) + offset_2
    if len(s1) == 0 or len(s2) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    if not np.all(np.diff(s2) >= 0):
        best = np.empty(len(s1), dtype=np.int64)
        gap = np.empty(len(s1))
        step = max(1, 2_000_000 // len(s2))  # bound the temporary |s2 - s1| block
        for a in range(0, len(s1), step):
            diffs = np.abs(s2[None, :] - s1[a:a + step, None])
            best[a:a + step] = np.argmin(diffs, axis=1)
            gap[a:a + step] = diffs[np.arange(len(diffs)), best[a:a + step]]
        keep = gap <= max_diff
        return np.nonzero(keep)[0].astype(np.int64), best[keep]

    # Vectorised form of evo's per-stamp loop; the comparisons are the same.
    in_range = (s1 >= s2[0] - max_diff) & (s1 <= s2[-1] + max_diff)
    idx = np.searchsorted(s2, s1, side="right")
    idx = np.minimum(idx, len(s2) - 1)
    diff_ub = s2[idx] - s1
    diff_lb = np.where(idx > 0, s1 - s2[np.maximum(idx - 1, 0)], np.inf)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    keep = in_range & (take_ub | take_lb)
    best = np.where(take_ub, idx, idx - 1)
    return np.nonzero(keep)[0].astype(np.int64), best[keep].astype(np.int64)


def associate(gt: Trajectory, est: Trajectory, max_diff: float = 0.01,
              offset: float = 0.0) -> Tuple[Trajectory, Trajectory]:
    """Pair the poses of two trajectories in time, as evo's ``associate_trajectories``.

    The shorter trajectory is matched into the longer one (ties: ``est`` is the shorter),
    so none of its poses is used twice. ``offset`` is added to ``est``'s stamps for the
    matching only. Trajectories without timestamps must have equal lengths and are
    returned unchanged.
    """
    if gt.timestamps is None or est.timestamps is None:
        if len(gt) != len(est):
            raise ValueError(
                f"cannot associate trajectories without timestamps of different lengths "
                f"({len(gt)} and {len(est)} poses): {gt.name or 'reference'}, "
                f"{est.name or 'estimate'}")
        return gt, est
    est_longer = len(est) > len(gt)
    short, long_ = (gt, est) if est_longer else (est, gt)
    i_short, i_long = match_timestamps(short.timestamps, long_.timestamps, max_diff,
                                       offset if est_longer else -offset)
    if len(i_short) == 0:
        raise ValueError(
            f"found no matching timestamps between {gt.name or 'reference'} and "
            f"{est.name or 'estimate'} with max. time diff {max_diff} s and offset {offset} s")
    short, long_ = short[i_short], long_[i_long]
    return (short, long_) if est_longer else (long_, short)
