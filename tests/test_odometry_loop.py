"""The odometry with loop closure (MambaVO++): on a synthetic walk that revisits its start,
``Odometry(loop_closure=True)`` finds true loops only and lowers the ATE; without a revisit
it finds none and changes nothing."""

from __future__ import annotations

import numpy as np
import pytest

from mambavo.eval import ate
from mambavo.eval.trajectory import Trajectory
from mambavo.loop.scenario import loop_scenario
from mambavo.odometry import Odometry


def _track(sc, frames, **overrides):
    odo = Odometry(camera=sc.camera, **overrides)
    for k, (img, _) in enumerate(frames):
        r = odo.track(img, sc.timestamps[k])
        assert np.all(np.isfinite(r.pose))
    res = odo.finish()
    odo.close()
    return odo, res


@pytest.fixture(scope="module")
def revisit():
    sc = loop_scenario(laps=1.3, degrees_per_keyframe=3.0)      # 157 frames, 3 deg apart
    return sc, [sc.render(k) for k in range(len(sc))]


def test_loop_closure_finds_true_loops_and_lowers_the_ate(revisit):
    sc, frames = revisit
    gt = Trajectory(sc.matrices, sc.timestamps)
    _, plain = _track(sc, frames)
    odo, closed = _track(sc, frames, loop_closure=True)
    assert plain.placed.all() and closed.placed.all()
    a_plain = ate(gt, plain.trajectory, align="sim3").rmse
    a_closed = ate(gt, closed.trajectory, align="sim3").rmse
    loops = odo.loop_closer.loops
    assert closed.stats["loop_corrections"] >= 1 and len(loops) >= 3
    for lc in loops:                       # true loops: the two views look the same way
        d = np.degrees(sc.angles[lc.query_index] - sc.angles[lc.match_index]) % 360.0
        assert min(d, 360.0 - d) < 35.0, (lc.query_index, lc.match_index)
    # measured: 0.034 m without, 0.007 m with loop closure
    assert a_closed < 0.5 * a_plain, (a_plain, a_closed)
    assert np.all(np.isfinite(closed.trajectory.positions))


def test_no_revisit_no_loop_and_the_same_trajectory():
    sc = loop_scenario(laps=0.6, degrees_per_keyframe=3.0)
    frames = [sc.render(k) for k in range(len(sc))]
    _, plain = _track(sc, frames)
    odo, lc = _track(sc, frames, loop_closure=True)
    assert len(odo.loop_closer.loops) == 0 and "loop_corrections" not in lc.stats
    np.testing.assert_allclose(lc.trajectory.positions, plain.trajectory.positions, atol=1e-9)
