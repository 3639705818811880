"""The global start of the final BA (mambavo.global_start): rotation averaging against a
drifting chain, essential-matrix rotations, and the linear known-rotation centres."""

import numpy as np
import pytest

from mambavo.global_start import (_so3_exp, _so3_log, average_rotations,
                                  essential_rotations, known_rotation_centres,
                                  turned_by_drift)

K = np.array([400.0, 400.0, 320.0, 240.0])


def _angle_deg(Ra, Rb):
    return float(np.degrees(np.linalg.norm(_so3_log(Ra @ Rb.T))))


def _walk(frames=40, seed=0):
    """A camera turning 3 deg per frame about y (and a little about x) while it moves
    1 cm per frame along a curve; R_cw and centres."""
    rng = np.random.default_rng(seed)
    R_wc = [_so3_exp(np.array([0.02 * np.sin(0.1 * k), np.radians(3.0) * k, 0.0]))
            for k in range(frames)]
    c = np.cumsum(0.01 * np.stack([np.ones(frames), 0.3 * np.sin(0.2 * np.arange(frames)),
                                   0.5 * np.ones(frames)], 1), axis=0)
    c += rng.normal(0, 1e-4, c.shape)
    return np.array([R.T for R in R_wc]), c


def _observations(R_cw, c, points=3000, seed=1, noise=0.0, life=10):
    """Points placed 2-6 m in front of a random frame, each seen from that frame for
    ``life`` frames (while in front and in the image)."""
    rng = np.random.default_rng(seed)
    F = len(R_cw)
    frame, point, uv = [], [], []
    X = np.empty((points, 3))
    for j in range(points):
        s = int(rng.integers(0, F - 3))
        ray = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.45, 0.45), 1.0])
        X[j] = c[s] + R_cw[s].T @ (ray * rng.uniform(2.0, 6.0))
        for k in range(s, min(F, s + life)):
            Pc = R_cw[k] @ (X[j] - c[k])
            if Pc[2] <= 0.1:
                break
            u = K[:2] * Pc[:2] / Pc[2] + K[2:]
            if not (0 <= u[0] < 640 and 0 <= u[1] < 480):
                break
            frame.append(k)
            point.append(j)
            uv.append(u + rng.normal(0, noise, 2))
    frame, point, uv = np.array(frame), np.array(point), np.array(uv)
    used, point = np.unique(point, return_inverse=True)
    return frame, point, uv, X[used]


def _bearings(uv):
    b = np.column_stack([(uv[:, 0] - K[2]) / K[0], (uv[:, 1] - K[3]) / K[1],
                         np.ones(len(uv))])
    return b / np.linalg.norm(b, axis=1, keepdims=True)


def test_so3_exp_and_log_are_inverse():
    w = np.array([[0.3, -0.2, 0.1], [1e-10, 0.0, 0.0], [0.0, 2.5, 0.5]])
    np.testing.assert_allclose(_so3_log(_so3_exp(w)), w, atol=1e-9)
    R = _so3_exp(w)
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", R, R), np.tile(np.eye(3), (3, 1, 1)),
                               atol=1e-12)


def test_averaging_removes_a_chain_drift_and_rejects_a_flipped_pair():
    R_true, _ = _walk()
    F = len(R_true)
    # Each consecutive step biased by 0.07 deg about one axis (a translation the
    # rotation-only fit ignores): over 2 deg after 40 frames.
    bias = _so3_exp(np.radians(0.07) * np.array([1.0, 0.0, 0.0]))
    R_chain = [R_true[0]]
    for k in range(1, F):
        R_chain.append(bias @ R_true[k] @ R_true[k - 1].T @ R_chain[-1])
    R_chain = np.array(R_chain)
    assert _angle_deg(R_chain[-1], R_true[-1]) > 2.0
    pairs = [(a, a + g, R_true[a + g] @ R_true[a].T) for g in (5, 10, 15)
             for a in range(F - g)]
    # A wrong decomposition (turned by 180 deg) among them.
    pairs.append((3, 13, _so3_exp(np.array([0.0, np.pi - 1e-3, 0.0])) @ pairs[0][2]))
    R = average_rotations(R_chain, pairs)
    err = max(_angle_deg(R[k], R_true[k]) for k in range(F))
    assert err < 0.15, err
    np.testing.assert_allclose(R[0], R_chain[0], atol=1e-12)   # the gauge stays


def test_turned_by_drift_undoes_a_linear_drift_about_the_turning_axis():
    R_true, _ = _walk()
    F = len(R_true)
    # The walk turns 3 deg a frame about y: R_cw,k+1 R_cw,k^T turns about -y in camera
    # coordinates. A drift of 2 deg over the walk about that axis (with the turn) is what
    # turned_by_drift(-2) takes away again.
    drift = _so3_exp(np.radians(2.0) * (np.arange(F) / (F - 1))[:, None] * np.array([0, -1.0, 0]))
    R_drifted = np.einsum("nij,njk->nik", drift, R_true)
    assert _angle_deg(R_drifted[-1], R_true[-1]) == pytest.approx(2.0, abs=1e-9)
    R = turned_by_drift(R_drifted, -2.0)
    # The mean turning axis is -y up to the walk's small nod about x (0.03 deg left of
    # the 2 deg).
    err = [_angle_deg(R[k], R_true[k]) for k in range(F)]
    assert max(err) < 0.05, err
    np.testing.assert_allclose(R[0], R_drifted[0], atol=1e-12)   # the first frame stays
    steps = [_angle_deg(turned_by_drift(R_true, 3.0)[k], R_true[k]) for k in (0, F // 2, F - 1)]
    np.testing.assert_allclose(steps, [0.0, 3.0 * (F // 2) / (F - 1), 3.0], atol=1e-9)
    np.testing.assert_array_equal(turned_by_drift(R_true, 0.0), R_true)
    still = np.tile(np.eye(3), (5, 1, 1))                       # no turn: no axis
    np.testing.assert_array_equal(turned_by_drift(still, 2.0), still)


def test_essential_rotations_of_exact_tracks_are_the_true_relative_rotations():
    R_true, c = _walk(frames=20)
    frame, point, uv, _ = _observations(R_true, c, points=2000, life=20)
    ids = [point[frame == k] for k in range(len(R_true))]
    uvs = [uv[frame == k] for k in range(len(R_true))]
    pairs = essential_rotations(ids, uvs, K, gaps=(5, 10))
    assert len(pairs) >= 20
    err = [_angle_deg(R_ba, R_true[b] @ R_true[a].T) for a, b, R_ba in pairs]
    # Exact tracks, but 5-10 cm baselines at 2-6 m: the five-point minimal solutions of
    # the RANSAC (not refined on all inliers) are good to about 0.1 deg.
    assert np.median(err) < 0.1 and max(err) < 0.3, err


def test_known_rotation_centres_recover_the_trajectory_up_to_scale():
    R_true, c_true = _walk()
    frame, point, uv, X_true = _observations(R_true, c_true)
    res = known_rotation_centres(R_true, frame, point, _bearings(uv))
    assert res is not None
    c, X = res
    d_true = c_true - c_true[0]
    s = np.sum(d_true * c) / np.sum(c * c)
    assert s > 0                                   # the sign puts the points in front
    np.testing.assert_allclose(s * c, d_true, atol=1e-6)
    np.testing.assert_allclose(s * X, X_true - c_true[0], atol=1e-4)


def test_known_rotation_centres_with_noise_are_a_start_in_the_right_basin():
    """With 0.3 px of noise the algebraic solution weights far points too much (its error
    grows with their distance) and is a start, not an estimate: 18 % of the path off here
    (reweighting by 1/distance made it worse: 29-36 %); the bundle adjustment of the final
    BA does the rest."""
    R_true, c_true = _walk(seed=3)
    frame, point, uv, _ = _observations(R_true, c_true, seed=4, noise=0.3)
    c, _ = known_rotation_centres(R_true, frame, point, _bearings(uv))
    d_true = c_true - c_true[0]
    s = np.sum(d_true * c) / np.sum(c * c)
    path = np.sum(np.linalg.norm(np.diff(c_true, axis=0), axis=1))
    rms = np.sqrt(np.mean(np.sum((s * c - d_true) ** 2, axis=1)))
    assert rms < 0.25 * path, (rms, path)
    cos = np.sum(c * d_true) / np.linalg.norm(c) / np.linalg.norm(d_true)
    assert cos > 0.9, cos


def test_known_rotation_centres_of_nothing_is_none():
    R = np.tile(np.eye(3), (3, 1, 1))
    assert known_rotation_centres(R, np.zeros(0, int), np.zeros(0, int),
                                  np.zeros((0, 3))) is None


@pytest.mark.parametrize("frames", [1])
def test_averaging_a_single_frame_returns_it(frames):
    R = np.tile(np.eye(3), (frames, 1, 1))
    np.testing.assert_array_equal(average_rotations(R, []), R)


def test_rotation_angle_deg_is_the_angle_between_rotations_batched():
    from mambavo.vo_geometry import rotation_angle_deg

    axes = np.array([[0.0, 0.0, 1.0], [1.0, 2.0, -1.0], [-3.0, 0.5, 0.2]])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.radians([0.01, 37.0, 179.0])
    Ra = np.array([_so3_exp(a * u) for a, u in zip(angles, axes)])
    Rb = np.array([_so3_exp(np.array([0.3, -0.2, 0.1])) for _ in angles])
    # Ra Rb against Rb: the angle of Ra, whichever side the common rotation is on.
    np.testing.assert_allclose(rotation_angle_deg(Ra @ Rb, Rb), np.degrees(angles),
                               atol=1e-5)
    np.testing.assert_allclose(rotation_angle_deg(Ra), np.degrees(angles), atol=1e-5)
    assert float(rotation_angle_deg(Ra[1], Ra[1])) == pytest.approx(0.0, abs=1e-5)
