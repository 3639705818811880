"""Linear triangulation over many views (the backward placement's intersection step)."""

from __future__ import annotations

import numpy as np

from mambavo.odometry import _triangulate_views
from mambavo.vo_geometry import project

K = np.array([250.0, 250.0, 160.0, 120.0])


def _pose(yaw: float, t) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = t
    return T


def _views(X, poses, ids, drop=()):
    out = []
    for v, T in enumerate(poses):
        uv, _ = project(T, X, K)
        keep = np.array([(v, i) not in drop for i in range(len(X))])
        out.append((T, ids[keep], uv[keep]))
    return out


def test_points_seen_by_several_views_are_recovered_exactly():
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-1, 1, 40), rng.uniform(-0.7, 0.7, 40),
                         rng.uniform(2, 5, 40)])
    ids = np.arange(100, 140)
    poses = [_pose(0.0, [0, 0, 0]), _pose(0.05, [-0.1, 0.0, 0.02]),
             _pose(0.1, [-0.2, 0.01, 0.0]), _pose(0.15, [-0.3, 0.0, 0.05])]
    # Track 100 is seen by view 0 only, track 101 by views 2 and 3 only.
    drop = {(1, 0), (2, 0), (3, 0), (0, 1), (1, 1)}
    Xt = _triangulate_views(ids[::-1].copy(), _views(X, poses, ids, drop), K)[::-1]
    assert np.all(np.isnan(Xt[0]))
    np.testing.assert_allclose(Xt[1:], X[1:], atol=1e-8)


def test_a_view_that_contradicts_a_point_rejects_it():
    X = np.array([[0.2, 0.1, 3.0], [-0.3, 0.2, 4.0]])
    ids = np.array([7, 9])
    poses = [_pose(0.0, [0, 0, 0]), _pose(0.05, [-0.2, 0, 0]), _pose(0.1, [-0.4, 0, 0])]
    views = _views(X, poses, ids)
    T, i, uv = views[2]
    uv = uv.copy()
    uv[1] += [15.0, 0.0]          # track 9 is off by 15 px in the third view
    views[2] = (T, i, uv)
    Xt = _triangulate_views(ids, views, K)
    np.testing.assert_allclose(Xt[0], X[0], atol=1e-8)
    assert np.all(np.isnan(Xt[1]))
