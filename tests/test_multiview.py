"""mambavo.multiview: the multi-frame bootstrap motion recovers known poses."""

import numpy as np
import pytest

from mambavo.eval.transforms import rotation_angle
from mambavo.multiview import multi_view_motion
from mambavo.vo_geometry import invert, project


K = np.array([320.0, 320.0, 319.5, 239.5])
W, H = 640, 480


def _yaw(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _turning_walk(frames=20, yaw_deg=1.5, step_m=0.01, noise_px=0.1, seed=0):
    """A camera turning about its vertical axis while it steps sideways (rotation-
    dominant: 1.5 deg of turn per 1 cm), seeing points 3-7 m away."""
    rng = np.random.default_rng(seed)
    T_wc = []
    for k in range(frames):
        T = np.eye(4)
        T[:3, :3] = _yaw(np.radians(yaw_deg * k))
        T[:3, 3] = [step_m * k, 0.0, 0.002 * k]
        T_wc.append(T)
    ang = rng.uniform(-0.9, 0.9 + np.radians(yaw_deg * frames), 3000)
    dist = rng.uniform(3.0, 7.0, 3000)
    X = np.stack([dist * np.sin(ang), rng.uniform(-1.5, 1.5, 3000), dist * np.cos(ang)], 1)
    uvs, ids = [], []
    for T in T_wc:
        uv, z = project(invert(T), X, K)
        u, v = uv[:, 0], uv[:, 1]
        vis = (z > 0.1) & (u > 0) & (u < W - 1) & (v > 0) & (v < H - 1)
        uv = uv[vis] + rng.normal(0.0, noise_px, (int(vis.sum()), 2))
        uvs.append(uv)
        ids.append(np.nonzero(vis)[0].astype(np.int64))
    return np.array(T_wc), uvs, ids


def _direction_error_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b),
                                              -1.0, 1.0))))


def test_recovers_the_poses_of_a_turning_walk():
    T_wc, uvs, ids = _turning_walk()
    mv = multi_view_motion(uvs, ids, K)
    assert mv is not None and mv.status in ("converged", "max_iterations")
    assert mv.final_cost < 0.05 * mv.initial_cost       # translation explains the tracks
    T_rel = np.array([invert(T) @ T_wc[0] for T in T_wc])   # T_cw relative to frame 0
    for k in range(len(T_wc)):
        err = np.degrees(rotation_angle(mv.T_cw[k, :3, :3] @ T_rel[k, :3, :3].T))
        assert err < 0.05, f"frame {k}: rotation {err:.3f} deg off"
    c_est = np.array([-T[:3, :3].T @ T[:3, 3] for T in mv.T_cw])
    c_true = np.array([-T[:3, :3].T @ T[:3, 3] for T in T_rel])
    assert np.linalg.norm(c_est[-1]) == pytest.approx(1.0)
    assert _direction_error_deg(c_est[-1], c_true[-1]) < 2.0
    # The whole path up to the free scale: every centre within 3 % of the last one's length.
    scale = np.linalg.norm(c_true[-1])
    assert np.max(np.linalg.norm(c_est * scale - c_true, axis=1)) < 0.03 * scale


def test_frames_that_do_not_chain_or_too_few_tracks_give_none():
    _, uvs, ids = _turning_walk(frames=6)
    broken = list(ids)
    broken[3] = ids[3] + 100_000          # frame 3 shares no track with its neighbours
    assert multi_view_motion(uvs, broken, K) is None
    assert multi_view_motion(uvs, ids, K, min_points=10**6) is None


def test_bad_input_is_a_value_error():
    _, uvs, ids = _turning_walk(frames=4)
    with pytest.raises(ValueError, match="uvs and ids"):
        multi_view_motion(uvs[:2], ids[:2], K)
    with pytest.raises(ValueError, match="uvs and ids"):
        multi_view_motion(uvs, ids[:3], K)


def test_several_starts_escape_the_local_minimum_where_translation_stands_in_for_rotation():
    # Real KLT tracks of the synthetic fr1/360-rate walk, seed 3 at 640x480, frames 0-23.
    # From the zero-translation start alone the solve ends with the last centre 47 deg off
    # (cost 1078); from the seven starts it keeps the lower minimum, 2 deg off (cost 781).
    cv2 = pytest.importorskip("cv2")
    from mambavo.config import Config
    from mambavo.data.synthetic import make_sequence
    from mambavo.frontends import Observations, make_matcher
    from mambavo.multiview import DEFAULT_STARTS

    seq = make_sequence(seed=3, num_frames=90, width=640, height=480, motion="rotation",
                        scene="boxes", noise=1.0, rates=(0.21, 0.73, 0.3))
    matcher = make_matcher(Config.from_preset("default").frontend)

    def gray(i):
        return cv2.cvtColor(seq[i].image, cv2.COLOR_RGB2GRAY)

    first = matcher.track(gray(0))
    matcher.accept()
    obs = [Observations.concat(first, matcher.make_keyframe())]
    for i in range(1, 24):
        obs.append(matcher.track(gray(i)))
        matcher.accept()
    T_rel = invert(seq.ground_truth.matrices[23]) @ seq.ground_truth.matrices[0]
    c_true = -T_rel[:3, :3].T @ T_rel[:3, 3]
    K_seq = np.asarray(seq.camera.intrinsics, float)

    def solve(starts):
        mv = multi_view_motion([o.uv for o in obs], [o.ids for o in obs], K_seq,
                               starts=starts)
        assert mv is not None
        return mv, _direction_error_deg(-mv.T_cw[-1, :3, :3].T @ mv.T_cw[-1, :3, 3], c_true)

    one, err_one = solve(DEFAULT_STARTS[:1])
    every, err_every = solve(DEFAULT_STARTS)
    assert err_one > 20.0
    assert err_every < 5.0
    assert every.final_cost < 0.9 * one.final_cost


def test_the_batch_solve_picks_the_planar_candidate_nearest_its_motion():
    # Odometry's planar decision (init.multi_view_decision_deg): of the two-view candidates,
    # the one whose translation direction is within the limit of the batch solve's over
    # the reference, the frames in between and this one; None where none is near it.
    from mambavo.data import Camera
    from mambavo.frontends.base import Observations
    from mambavo.odometry import Odometry, _Frame

    T_wc, uvs, ids = _turning_walk(frames=12)
    obs = [Observations(i, u, np.ones(len(i))) for u, i in zip(uvs, ids)]
    ref = dict(obs=obs[0])
    pend = [_Frame(k, k / 30.0, obs=o) for k, o in enumerate(obs[1:-1], start=1)]
    T_true = invert(T_wc[-1]) @ T_wc[0]                   # reference -> last frame

    def turned(T, deg):
        out = T.copy()
        out[:3, 3] = _yaw(np.radians(deg)) @ T[:3, 3]
        return out

    X, valid = np.zeros((1, 3)), np.ones(1, bool)
    right, wrong = (T_true, X, valid), (turned(T_true, 50.0), X, valid)
    camera = Camera(tuple(K), W, H)
    odo = Odometry(camera=camera)
    assert odo._candidate_by_multi_view(ref, pend, obs[-1], [wrong, right]) == 1
    assert odo._candidate_by_multi_view(ref, pend, obs[-1], [right, wrong]) == 0
    far = [(turned(T_true, 40.0), X, valid), (turned(T_true, -60.0), X, valid)]
    assert odo._candidate_by_multi_view(ref, pend, obs[-1], far) is None
    off = Odometry(camera=camera, init__multi_view_decision_deg=0)
    assert off._candidate_by_multi_view(ref, pend, obs[-1], [wrong, right]) is None
