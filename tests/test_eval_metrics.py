import numpy as np
import pytest

from mambavo.eval import ErrorStats, Trajectory, align_trajectory, ate, rpe
from mambavo.eval.transforms import quat_to_matrix


def smooth_traj(n=200, seed=0, stamps=True):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 10, n)
    pos = np.stack([np.sin(t), np.cos(0.7 * t), 0.1 * t], 1) * 3
    ang = 0.3 * t
    q = np.stack([np.zeros(n), np.zeros(n), np.sin(ang / 2), np.cos(ang / 2)], 1)
    q += rng.normal(scale=0.01, size=q.shape)
    return Trajectory.from_poses(np.concatenate([pos, q], 1), t if stamps else None)


def similarity(traj, s, seed=1):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    r = quat_to_matrix(q / np.linalg.norm(q))
    return traj.transformed(r, rng.normal(size=3), s)


def test_stats():
    st = ErrorStats.from_errors(np.array([3.0, 4.0]))
    assert st.rmse == pytest.approx(np.sqrt(12.5)) and st.mean == 3.5 and st.median == 3.5
    assert st.std == 0.5 and st.min == 3 and st.max == 4 and st.sse == 25 and st.count == 2
    with pytest.raises(ValueError):
        ErrorStats.from_errors(np.array([]))


def test_ate_alignment_modes():
    gt = smooth_traj()
    est = similarity(gt, 0.5)
    assert ate(gt, est, align="sim3").rmse == pytest.approx(0, abs=1e-9)
    assert ate(gt, est, align="sim3").alignment.scale == pytest.approx(2.0)
    assert ate(gt, est, align="se3").rmse > 0.1
    assert ate(gt, similarity(gt, 1.0), align="se3").rmse == pytest.approx(0, abs=1e-9)
    assert ate(gt, similarity(gt, 1.0), align="none").rmse > 0.1
    r = ate(gt, similarity(gt, 1.0), align="se3", relation="angle_deg")
    assert r.rmse == pytest.approx(0, abs=1e-6) and r.unit == "deg"
    assert ate(gt, gt, align="none", relation="full").rmse == pytest.approx(0, abs=1e-12)
    assert ate(gt, gt, align="scale").alignment.scale == pytest.approx(1.0)


def test_ate_translation_error_value():
    gt = smooth_traj(stamps=False)
    m = np.array(gt.matrices)
    m[:, 0, 3] += 0.2  # a constant offset: all errors 0.2 without alignment
    r = ate(gt, Trajectory(m), align="none")
    assert r.rmse == pytest.approx(0.2) and r.max == pytest.approx(0.2)
    assert r.num_pairs == len(gt)
    assert ate(gt, Trajectory(m), align="se3").rmse == pytest.approx(0, abs=1e-9)


def test_rotation_error_is_angle_of_relative_rotation():
    gt = smooth_traj(stamps=False)
    m = np.array(gt.matrices)
    m[:, :3, :3] = m[:, :3, :3] @ quat_to_matrix([np.sin(0.05), 0, 0, np.cos(0.05)])
    r = ate(gt, Trajectory(m), align="none", relation="angle_rad")
    assert np.allclose(r.errors, 0.1)
    assert ate(gt, Trajectory(m), align="none", relation="rot_part").rmse > 0


def test_rpe_is_invariant_to_a_rigid_change_of_world():
    gt = smooth_traj()
    est = similarity(gt, 1.0)
    r = rpe(gt, est, delta=5)
    assert r.rmse == pytest.approx(0, abs=1e-9)
    assert r.pairs[0].tolist() == [0, 5] and r.num_pairs == (len(gt) - 1) // 5
    all_pairs = rpe(gt, est, delta=5, all_pairs=True)
    assert all_pairs.num_pairs == len(gt) - 5
    assert rpe(gt, est, delta=3, relation="angle_deg").rmse == pytest.approx(0, abs=1e-6)


def test_rpe_by_distance_uses_the_estimate_path():
    gt = smooth_traj()
    r = rpe(gt, gt, delta=1.0, delta_unit="m")
    d = gt.distances
    for i, j in r.pairs:
        assert d[j] - d[i] >= 1.0 - 1e-12
        assert d[j - 1] - d[i] < 1.0
    ra = rpe(gt, gt, delta=1.0, delta_unit="m", all_pairs=True)
    assert np.all(np.abs(d[ra.pairs[:, 1]] - d[ra.pairs[:, 0]] - 1.0) <= 0.1)
    with pytest.raises(ValueError, match="no pose pairs"):
        rpe(gt, gt, delta=1e6, delta_unit="m")


def test_rpe_error_value():
    gt = smooth_traj(stamps=False)
    m = np.array(gt.matrices)
    # Drift: each pose moved by 1 cm more than the previous along world x.
    m[:, 0, 3] += 0.01 * np.arange(len(m))
    r = rpe(gt, Trajectory(m), delta=1)
    assert np.allclose(r.errors, 0.01)


def test_inputs_and_validation(tmp_path):
    gt = smooth_traj()
    rows = np.column_stack([gt.timestamps, gt.poses])
    assert ate(rows, rows, align="none").rmse == pytest.approx(0, abs=1e-12)
    assert ate(gt.poses, gt.poses, align="none").num_pairs == len(gt)
    with pytest.raises(ValueError, match="expected a Trajectory"):
        ate(np.zeros((3, 5)), gt)
    with pytest.raises(ValueError, match="unknown relation"):
        ate(gt, gt, relation="bogus")
    with pytest.raises(ValueError, match="unknown alignment"):
        ate(gt, gt, align="sim2")
    with pytest.raises(ValueError, match="integer"):
        rpe(gt, gt, delta=1.5)
    with pytest.raises(ValueError, match="positive"):
        rpe(gt, gt, delta=0)
    with pytest.raises(ValueError):
        align_trajectory(gt, gt[:5])


def test_results_serialise():
    gt = smooth_traj()
    r = ate(gt, gt)
    d = r.as_dict()
    assert d["pairs"] == len(gt) and d["alignment"]["method"] == "sim3"
    assert np.allclose(r.alignment.matrix, np.eye(4), atol=1e-9)
    assert rpe(gt, gt).as_dict()["delta_unit"] == "frames"
    assert len(r.timestamps) == len(gt)
