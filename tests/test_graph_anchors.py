"""Slid-out keyframes kept as fixed anchors of the window BA (``ba.anchor_keyframes``):
they hold the gauge (pose and scale) of the window, keep their own poses, and never
point at a slot that was released and reused."""

import numpy as np
import pytest

from mambavo.frontends.base import Observations
from mambavo.graph import PointFrameGraph
from mambavo.vo_geometry import invert, project

K = np.array([200.0, 200.0, 160.0, 120.0])


def _pose(tx: float, yaw: float = 0.0) -> np.ndarray:
    """T_cw of a camera at x = tx turned by ``yaw`` about y, looking along +z."""
    c, s = np.cos(yaw), np.sin(yaw)
    T_wc = np.eye(4)
    T_wc[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T_wc[0, 3] = tx
    return invert(T_wc)


def _scene(n=80, seed=0):
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-1.5, 1.5, n), rng.uniform(-1, 1, n), rng.uniform(3, 5, n)]


def _obs(T, X, ids):
    uv, _ = project(T, X, K)
    return Observations(ids, uv, np.ones(len(ids)))


def _graph_with_anchors(anchors: int):
    """Six keyframes along x, window 3: keyframes 0-2 slide out. Every point is seen by
    every keyframe and hosted (at its true depth) in keyframe 0."""
    X = _scene()
    ids = np.arange(len(X))
    poses = [_pose(0.1 * k, 0.02 * k) for k in range(6)]
    g = PointFrameGraph(K, window=3, anchor_keyframes=anchors)
    g.add_keyframe(0, 0.0, poses[0], _obs(poses[0], X, ids))
    g.add_points(0, np.arange(len(X)), 1.0 / X[:, 2])
    for k in range(1, 6):
        g.add_keyframe(k, float(k), poses[k], _obs(poses[k], X, ids))
    return g, X, poses


def test_slid_out_keyframes_become_anchors():
    g, _, _ = _graph_with_anchors(2)
    assert g.window_frames == [3, 4, 5]
    assert list(g.anchors) == [1, 2]           # the oldest anchor (0) was dropped
    g0, _, _ = _graph_with_anchors(0)
    assert g0.anchors == {}


@pytest.mark.parametrize("n_fixed_anchored", [0, 1])
def test_anchors_hold_the_gauge_and_stay_fixed(n_fixed_anchored):
    g, X, poses = _graph_with_anchors(2)
    anchor_poses = {f: g.history[f].T_cw.copy() for f in g.anchors}
    # Every window keyframe off by 2 cm and ~1 deg (also the would-be fixed ones), the
    # points' depths 5 % off: only the anchors know the true gauge.
    rng = np.random.default_rng(1)
    fixed = g.window_frames[:n_fixed_anchored]
    for f in g.window_frames:
        if f in fixed:
            continue
        T = g.keyframes[f].T_cw.copy()
        T[:3, 3] += rng.normal(0, 0.02, 3)
        a = rng.normal(0, 0.015, 3)
        Rx = np.array([[1, 0, 0], [0, np.cos(a[0]), -np.sin(a[0])],
                       [0, np.sin(a[0]), np.cos(a[0])]])
        T[:3, :3] = Rx @ T[:3, :3]
        g.set_pose(f, T)
    slots = g.lookup(np.arange(len(X)))
    g.inv_depth[slots] *= 1.05
    g._world_dirty = True
    rep = g.bundle_adjust(iterations=30, huber_px=100.0, outlier_px=100.0,
                          n_fixed_anchored=n_fixed_anchored, min_parallax_deg=None)
    assert rep.ok
    # Edges of the two anchors are part of the problem (3 window + 2 anchor frames; the
    # host's own observations are not edges).
    assert rep.num_edges == 4 * len(X)
    for k, f in enumerate(g.window_frames):
        np.testing.assert_allclose(g.keyframes[f].T_cw, poses[f], atol=1e-6)
    for f, T in anchor_poses.items():
        np.testing.assert_array_equal(g.history[f].T_cw, T)
    np.testing.assert_allclose(g.world_points(slots), X, atol=1e-5)


def test_without_anchors_the_window_keeps_its_own_gauge():
    g, X, poses = _graph_with_anchors(0)
    # The two oldest window keyframes are the gauge: scaling the whole window about the
    # first keyframe is a different, equally good solution, and the BA keeps it.
    g.rescale(1.3, about=poses[3])
    rep = g.bundle_adjust(iterations=10, huber_px=100.0, outlier_px=100.0,
                          min_parallax_deg=None)
    assert rep.ok and rep.num_edges == 2 * len(X)
    c4 = invert(g.keyframes[4].T_cw)[:3, 3] - invert(g.keyframes[3].T_cw)[:3, 3]
    c4_true = invert(poses[4])[:3, 3] - invert(poses[3])[:3, 3]
    np.testing.assert_allclose(np.linalg.norm(c4), 1.3 * np.linalg.norm(c4_true), rtol=1e-6)


def test_rescale_drops_the_anchors():
    g, _, poses = _graph_with_anchors(2)
    g.rescale(2.0)
    assert g.anchors == {}


def test_anchor_observations_of_released_slots_are_dropped():
    X = _scene(40)
    ids_a = np.arange(20)             # seen by keyframes 0 and 1 only
    ids_b = np.arange(20, 40)         # seen by every keyframe
    poses = [_pose(0.1 * k) for k in range(5)]
    g = PointFrameGraph(K, window=2, anchor_keyframes=3)
    both = np.r_[ids_a, ids_b]
    g.add_keyframe(0, 0.0, poses[0], _obs(poses[0], X[both], both))
    g.add_points(0, np.arange(40), 1.0 / X[both, 2])
    g.add_keyframe(1, 1.0, poses[1], _obs(poses[1], X[both], both))
    for k in (2, 3):
        g.add_keyframe(k, float(k), poses[k], _obs(poses[k], X[ids_b], ids_b))
    # Keyframes 0 and 1 slid out; tracks ids_a are seen by no window keyframe any more:
    # their slots were released, and the anchors no longer reference them.
    assert list(g.anchors) == [0, 1]
    for f in (0, 1):
        a = g.anchors[f]
        assert np.all(a.slots[:20] == -1) and np.all(a.slots[20:] >= 0)
    # New tracks reuse the released slots; the anchors must not see them as theirs.
    new_ids = np.arange(100, 120)
    Xn = _scene(20, seed=5)
    g.add_keyframe(4, 4.0, poses[4], Observations.concat(
        _obs(poses[4], X[ids_b], ids_b), _obs(poses[4], Xn, new_ids)))
    reused = g.lookup(new_ids)
    for a in g.anchors.values():
        assert not np.isin(a.slots, reused).any()
    prob = g._problem(anchors=True)
    assert set(prob["e_slot"].tolist()) <= set(g.lookup(ids_b).tolist())
