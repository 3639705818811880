"""Pose-graph optimisation and g2o files through the Python API (`mambavo.solvers`)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from conftest_data import shared_path
from mambavo import _core
from mambavo.solvers import G2oGraph, PoseGraphResult, optimize_pose_graph, pose_graph_cost, read_g2o, write_g2o

# GTSAM 4.3 Levenberg–Marquardt (defaults, prior on vertex 0) on parking-garage.g2o, scored on
# our objective ½ Σ eᵀΩe, e = log(Z⁻¹T_i⁻¹T_j): 0.634192401 (benches/compare_posegraph.py).
PARKING_GTSAM_COST = 0.634192401
PARKING_OUR_COST = 0.6341923996


def helix(per_lap=30, laps=2, radius=5.0, climb=1.0):
    a = 2 * np.pi * np.arange(per_lap * laps) / per_lap
    t = np.stack([radius * np.cos(a), radius * np.sin(a), climb * a / (2 * np.pi)], 1)
    yaw = a + np.pi / 2
    q = np.stack([np.zeros_like(a), np.zeros_like(a), np.sin(yaw / 2), np.cos(yaw / 2)], 1)
    return np.ascontiguousarray(np.concatenate([t, q], 1))


def noisy_graph(seed=0, per_lap=30, laps=2, sigma_t=0.02, sigma_r=0.005):
    """Odometry k→k+1 and loops k→k+per_lap with noisy measurements; start = chained odometry."""
    rng = np.random.default_rng(seed)
    truth = helix(per_lap, laps)
    n = len(truth)
    pairs = [(k, k + 1) for k in range(n - 1)] + [(k, k + per_lap) for k in range(n - per_lap)]
    ij = np.array(pairs, dtype=np.int64)
    rel = _core.se3_compose(_core.se3_inverse(truth[ij[:, 0]]), truth[ij[:, 1]])
    noise = np.concatenate([sigma_t * rng.standard_normal((len(ij), 3)), sigma_r * rng.standard_normal((len(ij), 3))], 1)
    z = _core.se3_compose(rel, _core.se3_exp(noise))
    info = np.diag([1 / sigma_t**2] * 3 + [1 / sigma_r**2] * 3)
    poses = [truth[0]]
    for k in range(n - 1):
        poses.append(_core.se3_compose(poses[-1], z[k]))
    return truth, np.array(poses), ij, z, np.ascontiguousarray(np.broadcast_to(info, (len(ij), 6, 6)))


def max_translation_error(a, b):
    return float(np.max(np.linalg.norm(a[:, :3] - b[:, :3], axis=1)))


# ------------------------------------------------------------------ optimisation
def test_noisy_loop_is_recovered_and_cost_is_consistent():
    truth, poses, ij, z, info = noisy_graph()
    res = optimize_pose_graph(poses, ij, z, info)
    assert isinstance(res, PoseGraphResult)
    assert res.status == "converged"
    assert res.poses.shape == poses.shape
    assert np.array_equal(res.poses[0], poses[0])  # the gauge
    assert max_translation_error(res.poses, truth) < max_translation_error(poses, truth) / 4
    assert res.final_cost < res.initial_cost
    cost, chi2 = pose_graph_cost(res.poses, ij, z, info)
    assert cost == pytest.approx(res.final_cost, rel=1e-12)
    assert np.allclose(chi2, res.edge_chi2, rtol=1e-9, atol=1e-15)
    assert res.initial_cost == pytest.approx(pose_graph_cost(poses, ij, z, info)[0], rel=1e-12)
    # A single (6, 6) information broadcasts.
    res2 = optimize_pose_graph(poses, ij, z, info[0])
    assert np.array_equal(res2.poses, res.poses)
    # Chordal start reaches the same minimum.
    res3 = optimize_pose_graph(poses, ij, z, info, initialization="chordal")
    assert res3.final_cost == pytest.approx(res.final_cost, rel=1e-9)


def test_deterministic_and_thread_safe():
    _, poses, ij, z, info = noisy_graph(seed=1)
    ref = optimize_pose_graph(poses, ij, z, info)
    out = [None] * 4

    def work(k):
        out[k] = optimize_pose_graph(poses, ij, z, info)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for r in out:
        assert np.array_equal(r.poses, ref.poses) and r.final_cost == ref.final_cost


def test_cauchy_rejects_a_false_loop():
    truth, poses, ij, z, info = noisy_graph(seed=2)
    ij_bad = np.vstack([ij, [[5, 20]]])  # opposite sides of the circle claimed to coincide
    z_bad = np.vstack([z, [[0, 0, 0, 0, 0, 0, 1.0]]])
    info_bad = np.concatenate([info, info[:1]])
    plain = optimize_pose_graph(poses, ij_bad, z_bad, info_bad)
    robust = optimize_pose_graph(poses, ij_bad, z_bad, info_bad, robust="cauchy")
    clean = optimize_pose_graph(poses, ij, z, info)
    assert max_translation_error(plain.poses, truth) > 1.0
    assert max_translation_error(robust.poses, clean.poses) < 0.02
    assert robust.outliers[-1] and robust.outliers.sum() == 1
    assert robust.robust_weight[-1] < 1e-4
    huber = optimize_pose_graph(poses, ij_bad, z_bad, info_bad, robust="huber", robust_threshold=2.0)
    assert huber.outliers[-1]


def test_sim3_kind_accepts_se3_rows_and_returns_scales():
    _, poses, ij, z, _ = noisy_graph(seed=3)
    info7 = np.eye(7) * 100.0
    res = optimize_pose_graph(poses, ij, z, info7, kind="sim3")
    assert res.poses.shape == (len(poses), 8)
    assert np.all(res.poses[:, 7] > 0)
    assert res.final_cost < res.initial_cost


# ------------------------------------------------------------------ bad inputs
@pytest.mark.parametrize(
    "change, exc, match",
    [
        (lambda a: a.update(poses=a["poses"][:, :6]), ValueError, "poses must have shape"),
        (lambda a: a["poses"].__setitem__((3, 6), 2.0), ValueError, "poses: row 3 has a quaternion"),
        (lambda a: a["poses"].__setitem__((2, 0), np.nan), ValueError, "poses must be finite; row 2"),
        (lambda a: a["measurements"].__setitem__((1, 2), np.inf), ValueError, "measurements must be finite"),
        (lambda a: a["edges_ij"].__setitem__((4, 1), 999), ValueError, r"edges_j must hold indices in \[0, 60\); entry 4"),
        (lambda a: a["edges_ij"].__setitem__((4, 1), a["edges_ij"][4, 0]), ValueError, "edge 4 joins .* to itself"),
        (lambda a: a.update(edges_ij=a["edges_ij"][:, 0]), ValueError, r"edges_ij must have shape \(E, 2\)"),
        (lambda a: a.update(edges_ij=a["edges_ij"].astype(float)), TypeError, "edges_ij must hold integer"),
        (lambda a: a["information"].__setitem__((7, 0, 0), -5.0), ValueError, "edge 7 .* not positive definite"),
        (lambda a: a["information"].__setitem__((7, 0, 1), 3.0), ValueError, "edge 7 .* not symmetric"),
        (lambda a: a.update(information=a["information"][:3]), ValueError, "one 6×6 matrix per edge"),
        (lambda a: a.update(information=np.eye(5)), ValueError, "information must have shape"),
        (lambda a: a.update(poses=[["a"] * 7] * 60), TypeError, "poses must hold real numbers"),
    ],
)
def test_bad_inputs_raise_clear_errors(change, exc, match):
    _, poses, ij, z, info = noisy_graph()
    args = dict(poses=poses.copy(), edges_ij=ij.copy(), measurements=z.copy(), information=info.copy())
    change(args)
    with pytest.raises(exc, match=match):
        optimize_pose_graph(args["poses"], args["edges_ij"], args["measurements"], args["information"])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(fixed=()), "fixed: at least one constant vertex"),
        (dict(fixed=(100,)), r"fixed must hold indices in \[0, 60\)"),
        (dict(kind="se2"), "kind must be 'se3' or 'sim3'"),
        (dict(robust="tukey"), "robust must be None, 'huber' or 'cauchy'"),
        (dict(robust="huber", robust_threshold=-1.0), "robust_threshold must be finite and > 0"),
        (dict(linear_solver="qr"), "linear_solver must be"),
        (dict(initialization="random"), "initialization must be"),
        (dict(information_policy="ignore"), "information_policy must be"),
        (dict(information_policy="repair", repair_floor=0.0), "repair floor must be in"),
        (dict(initial_lambda=-1.0), "initial_lambda: finite and >= 0"),
        (dict(max_iterations=-1), "max_iterations must be a non-negative integer"),
    ],
)
def test_bad_options_raise_clear_errors(kwargs, match):
    _, poses, ij, z, info = noisy_graph()
    with pytest.raises(ValueError, match=match):
        optimize_pose_graph(poses, ij, z, info, **kwargs)


def test_non_spd_information_can_be_repaired():
    _, poses, ij, z, info = noisy_graph()
    info = info.copy()
    info[[3, 11], 0, 0] = -1.0
    with pytest.raises(ValueError, match="edge 3 .* not positive definite"):
        optimize_pose_graph(poses, ij, z, info)
    res = optimize_pose_graph(poses, ij, z, info, information_policy="repair")
    assert res.repaired.tolist() == [3, 11]
    assert res.status == "converged"


# ------------------------------------------------------------------ g2o files
def test_g2o_round_trip(tmp_path):
    _, poses, ij, z, info = noisy_graph()
    path = tmp_path / "loop.g2o"
    write_g2o(path, poses, ij, z, info, ids=np.arange(10, 10 + len(poses)), fixed=(0, 4))
    g = read_g2o(path)
    assert isinstance(g, G2oGraph) and g.kind == "se3"
    assert g.ids.tolist() == list(range(10, 10 + len(poses)))
    assert np.array_equal(g.edges_ij, ij)
    assert g.fixed.tolist() == [0, 4]
    assert np.abs(g.poses - poses).max() < 1e-15
    assert np.abs(g.measurements - z).max() < 1e-15
    assert np.array_equal(g.information, info)
    # The graph object writes back identically.
    path2 = tmp_path / "again.g2o"
    write_g2o(path2, g)
    assert path.read_text() == path2.read_text()
    res = g.optimize()
    assert res.status == "converged"


def test_se2_files_read_and_write(tmp_path):
    path = tmp_path / "se2.g2o"
    path.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0.5\nEDGE_SE2 0 1 1 0 0.5 10 0 0 10 0 40\n")
    g = read_g2o(path)
    assert g.kind == "se2" and g.poses.shape == (2, 3) and g.information.shape == (1, 3, 3)
    write_g2o(tmp_path / "out.g2o", g)
    assert np.array_equal(read_g2o(tmp_path / "out.g2o").poses, g.poses)
    with pytest.raises(ValueError, match="only SE\\(3\\)"):
        g.optimize()


@pytest.mark.parametrize(
    "line, match",
    [
        ("VERTEX_SE3:QUAT 3 0 0 0 0 0 0", "line 4: VERTEX_SE3:QUAT needs 8 fields after the tag, got 7"),
        ("VERTEX_SE3:QUAT 3 0 0 zero 0 0 0 1", "line 4: field 4 \\('zero'\\) is not a number"),
        ("VERTEX_SE3:QUAT three 0 0 0 0 0 0 1", "line 4: field 1 \\('three'\\) is not an integer vertex id"),
        ("VERTEX_SE3:QUAT 3 0 0 0 0 0 0 0", "line 4: quaternion .* norm 0"),
        ("EDGE_SE3:QUAT 0 7 0 0 0 0 0 0 1 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1", "line 4: vertex id 7 is not defined"),
        ("EDGE_SE3:QUAT 0 1 0 0 0 0 0 0 1 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 -1 0 0 1 0 1", "line 4: information matrix is not positive definite"),
        ("BOGUS 1 2 3", "line 4: unknown record 'BOGUS'"),
    ],
)
def test_corrupt_g2o_line_names_the_line(tmp_path, line, match):
    path = tmp_path / "bad.g2o"
    head = ["VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1", "VERTEX_SE3:QUAT 1 1 0 0 0 0 0 1", "# a comment"]
    path.write_text("\n".join(head + [line, "EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1"]) + "\n")
    with pytest.raises(ValueError, match=match) as info:
        read_g2o(path)
    assert str(path) in str(info.value)


def test_missing_g2o_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_g2o(tmp_path / "nope.g2o")


def _file_information(path):
    """Upper-triangular information of every EDGE_SE3:QUAT line, and the lines' numbers."""
    rows, numbers = [], []
    with open(path) as f:
        for k, line in enumerate(f, 1):
            t = line.split()
            if t and t[0] == "EDGE_SE3:QUAT":
                rows.append([float(v) for v in t[10:31]])
                numbers.append(k)
    u = np.array(rows)
    m = np.zeros((len(u), 6, 6))
    iu = np.triu_indices(6)
    m[:, iu[0], iu[1]] = u
    m[:, iu[1], iu[0]] = u
    return m, numbers


def test_cubicle_repair_and_reject():
    path = shared_path("solvers", "g2o", "cubicle.g2o")
    m, numbers = _file_information(path)
    defective = np.array([np.linalg.eigvalsh(x)[0] <= 0 for x in m])
    assert defective.sum() == 5021  # as the data README says
    first = numbers[int(np.argmax(defective))]
    with pytest.raises(ValueError, match=f"line {first}: information matrix is not positive definite"):
        read_g2o(path)
    g = read_g2o(path, information_policy="repair")
    assert np.array_equal(g.repaired, np.flatnonzero(defective))
    # The rule touched exactly the defective matrices ...
    assert np.array_equal(g.information[~defective], m[~defective])
    # ... and made each SPD with its eigenvalues clamped to 1e-6 of the largest.
    rep = g.information[defective]
    assert np.allclose(rep, np.swapaxes(rep, 1, 2))
    ev = np.linalg.eigvalsh(rep)
    assert np.all(ev[:, 0] >= 1e-6 * ev[:, -1] * (1 - 1e-6))
    orig = np.linalg.eigvalsh(m[defective])
    assert np.allclose(ev[:, -1], orig[:, -1], rtol=1e-9)
    np.linalg.cholesky(rep)
    # The repaired graph optimises.
    res = g.optimize(max_iterations=5)
    assert np.isfinite(res.final_cost) and res.final_cost < res.initial_cost


def test_parking_garage_reaches_the_expected_cost(tmp_path):
    path = shared_path("solvers", "g2o", "parking-garage.g2o")
    g = read_g2o(path)
    assert g.poses.shape == (1661, 7) and g.edges_ij.shape == (6275, 2)
    res = g.optimize()
    assert res.status == "converged"
    assert res.initial_cost == pytest.approx(8363.601948120006, rel=1e-12)  # GTSAM's initial error
    assert res.final_cost == pytest.approx(PARKING_OUR_COST, rel=1e-9)
    assert res.final_cost <= PARKING_GTSAM_COST * (1 + 1e-6)
    chordal = g.optimize(initialization="chordal")
    assert chordal.final_cost == pytest.approx(res.final_cost, rel=1e-9)
    # Round trip of a real file.
    write_g2o(tmp_path / "pg.g2o", g)
    again = read_g2o(tmp_path / "pg.g2o")
    assert np.abs(again.poses - g.poses).max() < 1e-15
    assert np.array_equal(again.information, g.information)
