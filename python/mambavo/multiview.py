"""Multi-frame bootstrap motion: batch bundle adjustment over a run of frames, started from
their chained rotation-only fits.

On rotation-dominant motion a pair of views separated by enough translation to triangulate
shares few tracks, and the two-view solver's candidate motions (essential matrix and the
homography's decomposition) fit the pair and a third view about equally well: their
translation directions can be 20-30 degrees off the truth and apart from each other
(synthetic fr1/360-rate walk at 640x480). All the frames in between see the same points
with small baselines each; solved together they pin the translation far better. The
problem is started as DPVO starts its first window: every camera centre at the reference's
(zero translation), each camera turned by the chained rotation-only fits of consecutive
frames, every point at one inverse depth in the frame that first sees it; and again from
six small constant-velocity translations along the camera axes, since from the first start
alone the solve can end in a local minimum where translation stands in for rotation. The
lowest final cost is kept.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from .solvers import bundle_adjust
from .vo_geometry import from_pose7, rotation_only_fit, to_pose7

__all__ = ["MultiViewMotion", "multi_view_motion", "DEFAULT_STARTS"]

#: Starting centre of the last frame (the reference's inverse depths are 1): all at the
#: reference, then 0.05 (about 3 deg of parallax at depth 1) along each camera axis. From
#: the first alone the solve can end in a local minimum where translation stands in for
#: rotation (synthetic fr1/360-rate seed 3 at 640x480: cost 280.6 and the direction 48 deg
#: off, where the start at the ground truth ends at 214.5 and 1.1 deg); the lowest final
#: cost of the seven is kept.
DEFAULT_STARTS = tuple([np.zeros(3)] + [sign * 0.05 * axis for axis in np.eye(3)
                                         for sign in (1.0, -1.0)])


@dataclass
class MultiViewMotion:
    """Poses ``T_cw`` (F, 4, 4) of the frames, the first the identity, the translation
    scaled so that the last camera centre is at distance 1; and what the solve did."""

    T_cw: np.ndarray
    points: int               # tracks seen in at least ``min_views`` frames
    initial_cost: float       # at the start that ended lowest
    final_cost: float
    status: str               # bundle adjustment status, or "no_translation"


def multi_view_motion(uvs: Sequence[np.ndarray], ids: Sequence[np.ndarray], K,
                      *, min_views: int = 3, min_common: int = 8, min_points: int = 30,
                      huber_px: float = 1.5, iterations: int = 50, min_active: float = 0.9,
                      starts: Sequence = DEFAULT_STARTS) -> Optional[MultiViewMotion]:
    """Relative poses of ``F`` frames from their tracks alone.

    Args:
        uvs, ids: per frame, the (N_k, 2) pixels and (N_k,) track ids of its observations
            (a track id names one scene point in every frame that sees it).
        K: pinhole ``[fx fy cx cy]``.
        min_views: tracks seen in fewer frames are left out.
        min_common: consecutive frames must share at least this many tracks (the chained
            rotation-only fit).
        min_points: fewer usable tracks than this: ``None``.
        huber_px, iterations: of the bundle adjustment (first pose fixed; the scale is
            left free and set afterwards).
        min_active: the share of the edges a solve must keep in front of the cameras.
        starts: the last frame's starting centres (see :data:`DEFAULT_STARTS`); the solve
            runs from each, and the lowest final cost is kept.

    Returns ``None`` when the frames do not chain, there are too few tracks or no solve
    keeps ``min_active`` of the edges in front of the cameras, else a
    :class:`MultiViewMotion`. Whether its translation is meaningful (parallax) is for the
    caller to judge: on a pure rotation it fits noise.
    """
    if len(uvs) != len(ids) or len(uvs) < 3:
        raise ValueError(f"uvs and ids must be two lists of the same length >= 3; got "
                         f"{len(uvs)} and {len(ids)}")
    K = np.asarray(K, np.float64)
    F = len(uvs)
    R = [np.eye(3)]
    for k in range(1, F):
        common, a, b = np.intersect1d(ids[k - 1], ids[k], return_indices=True)
        if len(common) < max(min_common, 3):
            return None
        R.append(rotation_only_fit(uvs[k - 1][a], uvs[k][b], K) @ R[-1])
    frame = np.concatenate([np.full(len(i), k) for k, i in enumerate(ids)])
    track = np.concatenate([np.asarray(i) for i in ids])
    pix = np.concatenate([np.asarray(u, np.float64) for u in uvs])
    _, point, views = np.unique(track, return_inverse=True, return_counts=True)
    if int(np.sum(views >= min_views)) < min_points:
        return None
    keep = views[point] >= min_views
    frame, pix = frame[keep], pix[keep]
    # Host: the first frame that sees the point (the edges are in frame order).
    _, first_edge, point = np.unique(track[keep], return_index=True, return_inverse=True)
    first = frame[first_edge]
    results = []
    for start in starts:
        start = np.asarray(start, np.float64).reshape(3)
        # Centres moving at constant velocity along ``start`` from the reference's (zero:
        # all at the reference's), the rotations those of the chain: T_cw = [R | -R c].
        poses = np.array([to_pose7(np.block([[r, (-r @ (start * k / (F - 1)))[:, None]],
                                             [np.zeros((1, 3)), 1.0]]))
                          for k, r in enumerate(R)])
        res = bundle_adjust(poses, K, point.astype(np.int64), frame.astype(np.int64), pix,
                            n_fixed=1, huber=float(huber_px),
                            inverse_depth=np.ones(len(first)),
                            point_hosts=first.astype(np.int64),
                            host_pixels=pix[first_edge], max_iterations=int(iterations))
        if np.isfinite(res.final_cost):
            results.append(res)
    # A start can also end with points behind the cameras, whose edges the solver masks and
    # no longer counts: compare costs only among the solves that keep (nearly) every edge.
    most = max((int(np.sum(r.active)) for r in results), default=0)
    results = [r for r in results if np.sum(r.active) >= max(min_active * len(point),
                                                               0.99 * most)]
    if not results:
        return None
    res = min(results, key=lambda r: r.final_cost)
    T = from_pose7(np.asarray(res.poses_cw))     # the first stays the identity (fixed)
    d = float(np.linalg.norm(T[-1, :3, 3]))      # = the last centre's distance
    status = str(res.status)
    if np.isfinite(d) and d > 1e-12:
        T[:, :3, 3] /= d
    else:
        status = "no_translation"
    return MultiViewMotion(T, len(first), float(res.initial_cost), float(res.final_cost),
                           status)
