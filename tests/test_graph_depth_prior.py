"""The Point-Frame Graph keeps a depth input's measurement as a prior that moves with a
point when it is re-anchored (mambavo.graph, used by the window BA's depth prior)."""

import numpy as np

from mambavo.frontends.base import Observations
from mambavo.graph import PointFrameGraph
from mambavo.vo_geometry import project

K = np.array([200.0, 200.0, 160.0, 120.0])


def _pose(tx: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = -tx  # T_cw of a camera at x = tx looking along +z
    return T


def test_depth_prior_follows_a_reanchored_point():
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-1, 1, 30), rng.uniform(-0.7, 0.7, 30), rng.uniform(2, 4, 30)]
    ids = np.arange(30)
    poses = [_pose(0.0), _pose(0.1), _pose(0.2)]
    g = PointFrameGraph(K, window=2)

    def obs(T):
        uv, _ = project(T, X, K)
        return Observations(ids, uv, np.ones(len(ids)))

    z0 = X[:, 2]
    g.add_keyframe(0, 0.0, poses[0], obs(poses[0]), depths=1.05 * z0)  # measured 5 % far
    assert g.points_from_depth(0, 0.05, 80.0) == 30
    slots = g.lookup(ids)
    np.testing.assert_allclose(g.depth_prior[slots], 1 / (1.05 * z0))
    g.inv_depth[slots] = 1 / z0  # as if the BA had found the true depths
    g.add_keyframe(1, 1.0, poses[1], obs(poses[1]))
    assert g.add_keyframe(2, 2.0, poses[2], obs(poses[2])) == 0  # evicts keyframe 0
    assert np.all(g.host[slots] == 1)
    # The estimate moves to the new host exactly; so does the measured point (1.05 X seen
    # from the first camera at the origin), whose depth in keyframe 1 is its z.
    np.testing.assert_allclose(g.inv_depth[slots], 1 / X[:, 2])
    np.testing.assert_allclose(g.depth_prior[slots], 1 / (1.05 * X[:, 2]))
    np.testing.assert_allclose(g.world_points(slots), X, atol=1e-12)
