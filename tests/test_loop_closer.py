"""The background loop closer: ATE reduction on a drifted loop, frames of reference, thread
errors, concurrency, bad input (mambavo.loop.closer)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from mambavo.eval.metrics import ate
from mambavo.eval.trajectory import Trajectory
from mambavo.eval.transforms import poses_to_matrices
from mambavo.loop import LoopCloser, LoopClosureConfig, LoopClosureError, LoopCorrection
from mambavo.loop import closer as closer_module
from mambavo.loop._util import matrix_to_sim3, sim3_to_matrix
from mambavo.loop.scenario import inject_drift, loop_scenario


@pytest.fixture(scope="module")
def drifted_loop():
    sc = loop_scenario(1.3)
    drift, scales = inject_drift(sc.matrices, yaw_deg_per_keyframe=0.4, scale_per_keyframe=1.01)
    frames = [sc.render(k) for k in range(len(sc))]
    return sc, drift, scales, frames


def ate_rmse(sc, poses_or_matrices):
    m = np.asarray(poses_or_matrices)
    if m.ndim == 2:
        m = poses_to_matrices(m)
    return ate(Trajectory(sc.matrices, sc.timestamps), Trajectory(m, sc.timestamps)).stats.rmse


def feed(cl, sc, drift, scales, frames):
    for k in range(len(sc)):
        img, depth = frames[k]
        cl.add_keyframe(k, float(sc.timestamps[k]), img, drift[k], depth_map=depth * scales[k])


def test_loop_closure_reduces_ate_of_a_drifted_loop(drifted_loop):
    sc, drift, scales, frames = drifted_loop
    with LoopCloser(sc.intrinsics) as cl:
        feed(cl, sc, drift, scales, frames)
        cl.flush()
        corr = cl.poll()
        assert cl.poll() is None  # taken
        loops = cl.loops
    before = ate_rmse(sc, drift)
    assert isinstance(corr, LoopCorrection)
    after = ate_rmse(sc, corr.poses)
    assert before > 0.2
    assert after < 0.02
    assert after < before / 10
    assert np.array_equal(corr.keyframe_indices, np.arange(len(sc)))
    assert len(loops) >= 10
    for c in loops:  # every loop is a true revisit with the right relative scale
        assert abs(((sc.angles[c.query_index] - sc.angles[c.match_index]) * 180 / np.pi) - 360) < 30
        assert c.scale == pytest.approx(scales[c.query_index] / scales[c.match_index], rel=0.02)
    # The keyframe scales undo the injected scale drift (relative to keyframe 0).
    assert corr.scales[0] == pytest.approx(1.0, abs=1e-12)  # the gauge
    # Depth units × scale correction ≈ constant: the injected 1 %/keyframe drift (×1.78 over the
    # run) is undone to within a few per cent.
    rel = corr.scales * scales
    assert scales[-1] > 1.7
    assert np.max(np.abs(np.log(rel))) < 0.06
    # The corrections map the drifted poses onto the corrected ones.
    for i in (0, 20, 58):
        p, sigma = corr.apply_to_pose(drift[i], i)
        assert np.allclose(poses_to_matrices(p[None]), poses_to_matrices(corr.poses[i][None]), atol=1e-9)
        assert sigma == pytest.approx(corr.scales[i], rel=1e-9)


def test_no_revisit_no_correction():
    sc = loop_scenario(0.75)
    drift, scales = inject_drift(sc.matrices)
    cl = LoopCloser(sc.intrinsics, threaded=False)
    for k in range(len(sc)):
        img, depth = sc.render(k)
        cl.add_keyframe(k, float(k), img, drift[k], depth_map=depth * scales[k])
    assert cl.loops == [] and cl.poll() is None and cl.epoch == 0
    cl.close()


def test_tracker_applying_corrections_as_they_come(drifted_loop):
    """Synchronous mode, the tracker polls after each keyframe and applies the tail correction
    to what it reports next (its poses and depths); the final map is corrected."""
    sc, drift, scales, frames = drifted_loop
    cl = LoopCloser(sc.intrinsics, threaded=False)
    acc = np.eye(4)  # the tracker's accumulated correction of its own frame
    epochs = []
    for k in range(len(sc)):
        img, depth = frames[k]
        m = acc @ sim3_to_matrix(np.concatenate([poses_of(drift[k]), [1.0]]))
        s = matrix_to_sim3(m)
        cl.add_keyframe(k, float(k), img, s[:7], depth_map=depth * scales[k] * s[7])
        corr = cl.poll()
        if corr is not None:
            assert corr.from_epoch == (epochs[-1] if epochs else 0)
            epochs.append(corr.epoch)
            acc = sim3_to_matrix(corr.tail) @ acc
    idx, poses, sc_scales = cl.keyframe_poses()
    assert len(epochs) >= 10 and epochs == sorted(epochs)
    assert ate_rmse(sc, poses) < ate_rmse(sc, drift) / 5
    cl.close()


def poses_of(matrix):
    from mambavo.loop._util import as_pose

    return as_pose(matrix)


def test_threaded_equals_synchronous_under_concurrent_polling(drifted_loop):
    sc, drift, scales, frames = drifted_loop
    sync = LoopCloser(sc.intrinsics, threaded=False)
    feed(sync, sc, drift, scales, frames)
    seen = []
    cl = LoopCloser(sc.intrinsics, on_correction=lambda c: seen.append(c.epoch))
    stop = threading.Event()
    polled = []
    errors = []

    def poller():
        while not stop.is_set():
            try:
                c = cl.poll()
                if c is not None:
                    polled.append(c)
                cl.keyframe_poses()
            except Exception as exc:  # recorded, asserted below
                errors.append(exc)
                return

    t = threading.Thread(target=poller)
    t.start()
    feed(cl, sc, drift, scales, frames)
    cl.flush()
    stop.set()
    t.join()
    cl.close()
    assert errors == []
    assert seen == list(range(1, sync.epoch + 1))
    assert np.array_equal(cl.keyframe_poses()[1], sync.keyframe_poses()[1])
    assert sum(1 for _ in polled) >= 1 and polled[-1].epoch <= cl.epoch


def test_worker_errors_surface(drifted_loop, monkeypatch):
    sc, drift, scales, frames = drifted_loop

    def boom(*args, **kwargs):
        raise ZeroDivisionError("injected failure")

    monkeypatch.setattr(closer_module, "make_keyframe", boom)
    cl = LoopCloser(sc.intrinsics)
    cl.add_keyframe(0, 0.0, frames[0][0], drift[0])
    with pytest.raises(LoopClosureError, match="injected failure") as info:
        cl.flush(timeout=30)
    assert isinstance(info.value.__cause__, ZeroDivisionError)
    with pytest.raises(LoopClosureError):
        cl.add_keyframe(1, 1.0, frames[1][0], drift[1])
    with pytest.raises(LoopClosureError):
        cl.poll()
    with pytest.raises(LoopClosureError):
        cl.close()
    assert not cl._thread.is_alive()


def test_callback_errors_surface(drifted_loop):
    sc, drift, scales, frames = drifted_loop

    def bad_callback(corr):
        raise KeyError("callback failed")

    cl = LoopCloser(sc.intrinsics, on_correction=bad_callback)
    feed(cl, sc, drift, scales, frames)
    with pytest.raises(LoopClosureError) as info:
        cl.close()
    assert isinstance(info.value.__cause__, KeyError)


def test_bad_input(drifted_loop):
    sc, drift, scales, frames = drifted_loop
    img = frames[0][0]
    with pytest.raises(ValueError, match="intrinsics"):
        LoopCloser([500.0, 500.0, 320.0])
    with pytest.raises(TypeError, match="config"):
        LoopCloser(sc.intrinsics, config={"n_features": 10})
    with pytest.raises(TypeError, match="on_correction"):
        LoopCloser(sc.intrinsics, on_correction=3)
    with pytest.raises(ValueError, match="robust"):
        LoopClosureConfig(robust="tukey")
    with LoopCloser(sc.intrinsics, threaded=False) as cl:
        with pytest.raises(TypeError, match="image"):
            cl.add_keyframe(0, 0.0, img.astype(np.float32), drift[0])
        with pytest.raises(ValueError, match="image"):
            cl.add_keyframe(0, 0.0, np.zeros((0, 0), np.uint8), drift[0])
        with pytest.raises(ValueError, match="pose"):
            cl.add_keyframe(0, 0.0, img, np.eye(3))
        with pytest.raises(ValueError, match="pose"):
            cl.add_keyframe(0, 0.0, img, np.full((4, 4), np.nan))
        with pytest.raises(TypeError, match="index"):
            cl.add_keyframe(0.5, 0.0, img, drift[0])
        with pytest.raises(ValueError, match="points2d"):
            cl.add_keyframe(0, 0.0, img, drift[0], depths=np.ones(4))
        with pytest.raises(ValueError, match="depths"):
            cl.add_keyframe(0, 0.0, img, drift[0], points2d=np.ones((4, 2)), depths=np.ones(3))
        with pytest.raises(ValueError, match="depth_map"):
            cl.add_keyframe(0, 0.0, img, drift[0], depth_map=np.ones((3, 3)))
        cl.add_keyframe(0, 0.0, img, drift[0])
        with pytest.raises(ValueError, match="index must increase"):
            cl.add_keyframe(0, 1.0, img, drift[0])
        # A featureless keyframe is fine (it just cannot close a loop).
        cl.add_keyframe(1, 1.0, np.zeros_like(img), drift[1])
    with pytest.raises(RuntimeError, match="closed"):
        cl.add_keyframe(2, 2.0, img, drift[2])
