"""Covisibility from the tracker's map-point ids, for `LoopCloser.add_keyframe(covisible=...)`.

ORB-SLAM links two keyframes in its covisibility graph when they observe at least 15 common
map points. `CovisibilityIndex` does the same bookkeeping for a tracker whose map points are
identified by integer ids (track ids): record each keyframe's ids when it is handed to the
loop closer, and ask for the earlier keyframes that share enough of them with a new one.
"""

from __future__ import annotations

from collections import Counter
from typing import Dict, List

import numpy as np

from mambavo.loop._util import check_int

__all__ = ["CovisibilityIndex"]


def _ids(point_ids, name: str = "point_ids") -> np.ndarray:
    a = np.asarray(point_ids)
    if a.size == 0:
        return np.zeros(0, np.int64)
    if a.ndim != 1 or not np.issubdtype(a.dtype, np.integer):
        raise TypeError(f"{name} must be a 1-D array of integer map-point ids, got {a.dtype} of shape {a.shape}")
    return np.unique(a.astype(np.int64))


class CovisibilityIndex:
    """Keyframe index → the map points it observes, and the inverse.

    Args:
        min_shared: two keyframes are covisible when they share at least this many map
            points (ORB-SLAM: 15).
    """

    def __init__(self, min_shared: int = 15):
        self.min_shared = check_int(min_shared, "min_shared", 1)
        self._observers: Dict[int, List[int]] = {}
        self._keyframes: Dict[int, int] = {}

    def __len__(self) -> int:
        return len(self._keyframes)

    def __contains__(self, index) -> bool:
        return index in self._keyframes

    def add(self, index: int, point_ids) -> None:
        """Records that keyframe ``index`` observes the map points ``point_ids``."""
        index = check_int(index, "index")
        if index in self._keyframes:
            raise ValueError(f"keyframe {index} is already in the covisibility index")
        ids = _ids(point_ids)
        self._keyframes[index] = len(ids)
        for p in ids.tolist():
            self._observers.setdefault(p, []).append(index)

    def shared(self, point_ids) -> Dict[int, int]:
        """Recorded keyframe → number of the given map points it observes (0 omitted)."""
        counts: Counter = Counter()
        for p in _ids(point_ids).tolist():
            obs = self._observers.get(p)
            if obs:
                counts.update(obs)
        return dict(counts)

    def covisible(self, point_ids, min_shared=None) -> List[int]:
        """Recorded keyframes sharing at least ``min_shared`` (default: the index's) of the
        given map points, most shared first (ties: newer first)."""
        m = self.min_shared if min_shared is None else check_int(min_shared, "min_shared", 1)
        counts = self.shared(point_ids)
        return [k for k, c in sorted(counts.items(), key=lambda kc: (-kc[1], -kc[0])) if c >= m]
