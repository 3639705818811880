"""The final bundle adjustment (mambavo.final_ba): known poses recovered from perturbed
starts, structured track errors left out by their appearance, disconnected frames left
out, the bounded history, and its use by Odometry.finish."""

import numpy as np
import pytest

from mambavo import Odometry
from mambavo.config import Config, FinalBAConfig
from mambavo.final_ba import TrackHistory, refine_poses
from mambavo.frontends.base import Observations


def so3_exp(phi):
    import cv2

    return cv2.Rodrigues(np.asarray(phi, np.float64).reshape(3, 1))[0]


K = np.array([300.0, 300.0, 160.0, 120.0])
W, H = 320, 240


def _pose_cw(R_wc, c):
    T = np.eye(4)
    T[:3, :3] = R_wc.T
    T[:3, 3] = -R_wc.T @ c
    return T


def _scene(frames=30, points=400, seed=0):
    """A camera turning 1 deg per frame about y while moving 3 cm per frame, points
    1.5-5 m ahead; each point is tracked over 12 consecutive frames (staggered starts)."""
    rng = np.random.default_rng(seed)
    T = [_pose_cw(so3_exp(np.array([0.0, np.radians(1.0) * k, 0.0])),
                  np.array([0.03 * k, 0.006 * k, 0.012 * k])) for k in range(frames)]
    start = rng.integers(0, frames - 11, points)
    X = np.empty((points, 3))
    for i, s in enumerate(start):
        # A point in view of its first frame, at depth 1.5-5.
        Twc = np.linalg.inv(T[s])
        uv = rng.uniform([20, 20], [W - 20, H - 20])
        ray = np.array([(uv[0] - K[2]) / K[0], (uv[1] - K[3]) / K[1], 1.0])
        X[i] = Twc[:3, :3] @ (ray * rng.uniform(1.5, 5.0)) + Twc[:3, 3]
    return np.array(T), X, start


def _observe(T, X, start, noise=0.3, seed=1, drift=None):
    """Per frame: the Observations of the points tracked there (track id = point)."""
    rng = np.random.default_rng(seed)
    per_frame = []
    for k, Tk in enumerate(T):
        ids = np.nonzero((start <= k) & (k < start + 12))[0]
        Pc = X[ids] @ Tk[:3, :3].T + Tk[:3, 3]
        uv = K[:2] * Pc[:, :2] / Pc[:, 2:3] + K[2:]
        uv += rng.normal(0.0, noise, uv.shape)
        app = np.ones(len(ids))
        if drift is not None:
            bad = np.isin(ids, drift)
            age = k - start[ids]
            # A track that slides along an edge: a coherent offset growing with its age,
            # and a residual far above the frame's median once it has grown.
            uv[bad, 0] += 0.4 * age[bad]
            app[bad & (age >= 4)] = 6.0
        per_frame.append(Observations(ids.astype(np.int64), uv, np.ones(len(ids)),
                                      appearance=app))
    return per_frame


def _history(per_frame, first=0):
    h = TrackHistory(1000)
    for k, obs in enumerate(per_frame):
        h.add(first + k, obs)
    return h


def _perturbed(T, seed=2, rot_deg=0.5, trans=0.05):
    rng = np.random.default_rng(seed)
    out = {}
    for k, Tk in enumerate(T):
        if k == 0:
            out[k] = Tk.copy()
            continue
        D = np.eye(4)
        D[:3, :3] = so3_exp(np.radians(rot_deg) * rng.normal(size=3) / np.sqrt(3))
        D[:3, 3] = trans * rng.normal(size=3) / np.sqrt(3)
        out[k] = D @ Tk
    return out


def _centre_error(T_true, T_est):
    """RMS camera-centre error after scaling the estimate's centres about the first
    (the gauge refine_poses keeps: the first pose and the start's scale)."""
    c = np.array([-Tk[:3, :3].T @ Tk[:3, 3] for Tk in T_true])
    e = np.array([-T_est[k][:3, :3].T @ T_est[k][:3, 3] for k in range(len(T_true))])
    d, f = c - c[0], e - e[0]
    s = np.sum(d * f) / np.sum(f * f)
    return float(np.sqrt(np.mean(np.sum((s * f - d) ** 2, axis=1))))


def _rotation_error_deg(T_true, T_est):
    errs = []
    for k in range(len(T_true)):
        R = T_est[k][:3, :3] @ T_true[k][:3, :3].T
        errs.append(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    return float(np.max(errs))


def _anchored_ba_on_turns(seed, **sequence_kw):
    """``(odometry, finish() result, ground truth)`` of ``anchored_ba`` on the generator's
    rotation-heavy walk (90 frames at 640x480; ``rates=`` for other rates)."""
    from mambavo.data.synthetic import make_sequence

    seq = make_sequence(seed, 90, width=640, height=480, motion="rotation", scene="boxes",
                        noise=1.0, **sequence_kw)
    odo = Odometry(camera=seq.camera, preset="anchored_ba")
    for f in seq:
        odo.track(f.image, f.timestamp)
    return odo, odo.finish(), seq.ground_truth


def test_refine_poses_recovers_known_poses_from_a_perturbed_start():
    T, X, start = _scene()
    init = _perturbed(T)
    res = refine_poses(_history(_observe(T, X, start, noise=0.0)), init, K,
                       FinalBAConfig(frames=1000, iterations=50))
    assert res.status == "converged", res.summary()
    assert sorted(res.T_cw) == list(range(len(T)))
    assert res.final_cost < 1e-9 * res.initial_cost
    # Exact tracks: the poses (the start 5 cm and 0.5 deg off per frame) come back.
    assert _centre_error(T, init) > 0.03
    assert _centre_error(T, res.T_cw) < 1e-5 and _rotation_error_deg(T, res.T_cw) < 1e-4
    np.testing.assert_allclose(res.T_cw[0], init[0], atol=1e-12)   # the gauge stays
    # The scale is the start's: the centres' offsets from the first, least squares.
    c = lambda P: np.array([-P[k][:3, :3].T @ P[k][:3, 3] for k in range(len(T))])
    d_init, d_res = c(init) - c(init)[0], c(res.T_cw) - c(res.T_cw)[0]
    assert abs(np.sum(d_init * d_res) / np.sum(d_res * d_res) - 1.0) < 1e-9


def test_from_a_perturbed_start_the_noisy_solve_reaches_its_minimum_at_the_truth():
    T, X, start = _scene(seed=9)
    hist = _history(_observe(T, X, start, noise=0.3))
    cfg = FinalBAConfig(frames=1000, iterations=50)
    at_truth = refine_poses(hist, {k: Tk.copy() for k, Tk in enumerate(T)}, K, cfg)
    from_start = refine_poses(hist, _perturbed(T), K, cfg)
    assert from_start.initial_cost > 20 * at_truth.initial_cost
    assert from_start.final_cost == pytest.approx(at_truth.final_cost, rel=1e-6)
    # The same minimum: the same rotations, and the same centres up to the scale that
    # each takes back from its start.
    a = [at_truth.T_cw[k] for k in range(len(T))]
    assert _rotation_error_deg(a, from_start.T_cw) < 1e-4
    assert _centre_error(a, from_start.T_cw) < 1e-5


def test_tracks_with_a_large_appearance_residual_are_left_out():
    T, X, start = _scene(seed=3)
    rng = np.random.default_rng(4)
    drift = rng.choice(len(X), size=len(X) // 5, replace=False)
    per_frame = _observe(T, X, start, drift=drift)
    init = {k: Tk.copy() for k, Tk in enumerate(T)}
    kept = refine_poses(_history(per_frame), init, K, FinalBAConfig(frames=1000))
    every = refine_poses(_history(per_frame), init, K,
                         FinalBAConfig(frames=1000, appearance_ratio=0.0))
    assert kept.left_out > 0 and every.left_out == 0
    # Every observation of a sliding track goes, not only those after its residual grew.
    n_drift_obs = sum(int(np.isin(o.ids, drift).sum()) for o in per_frame)
    assert kept.left_out == n_drift_obs
    # The same solve as on the tracks without the sliding ones ...
    clean = [o.subset(~np.isin(o.ids, drift)) for o in per_frame]
    alone = refine_poses(_history(clean), init, K, FinalBAConfig(frames=1000))
    for k in range(len(T)):
        np.testing.assert_allclose(kept.T_cw[k], alone.T_cw[k], atol=1e-9)
    # ... where keeping them moves the centres away from the truth.
    e_kept, e_every = _centre_error(T, kept.T_cw), _centre_error(T, every.T_cw)
    assert e_every > 1.5 * e_kept, (e_kept, e_every)


def _restarted_history():
    """Five earlier frames whose tracks never meet the later ones' (a restarted bootstrap)
    before the scene's 30; the tracker's perturbed poses of the later ones but frame 12
    (not placed). Returns the scene's poses, the history and those poses."""
    T, X, start = _scene(seed=5)
    per_frame = _observe(T, X, start)
    early = [Observations(o.ids + 10_000, o.uv, o.weights, appearance=o.appearance)
             for o in per_frame[:5]]
    hist = TrackHistory(1000)
    for k, o in enumerate(early + per_frame):
        hist.add(k, o)
    init = {k + 5: Tk.copy() for k, Tk in enumerate(_perturbed(T, seed=6).values())}
    del init[12]
    return T, hist, init


def test_frames_not_linked_to_the_latest_and_unplaced_frames_are_left_out():
    T, hist, init = _restarted_history()
    for k in range(5):
        init[k] = T[k].copy()
    res = refine_poses(hist, init, K, FinalBAConfig(frames=1000))
    assert set(res.T_cw) == set(range(5, 5 + len(T))) - {12}, sorted(res.T_cw)
    T_est = [res.T_cw.get(k + 5, T[k]) for k in range(len(T))]
    assert _centre_error(T, T_est) < 3e-3


def test_too_little_to_solve_leaves_the_poses_alone():
    T, X, start = _scene(frames=14)
    per_frame = _observe(T, X, start)
    hist = _history(per_frame[:2])
    res = refine_poses(hist, {0: T[0], 1: T[1]}, K, FinalBAConfig(frames=10))
    assert res.T_cw == {} and res.status == "too_few_frames"
    # Nothing placed: nothing to refine.
    assert refine_poses(_history(per_frame), {}, K, FinalBAConfig(frames=10)).T_cw == {}


def test_a_solve_that_turns_a_frame_far_from_the_tracker_is_refused():
    T, X, start = _scene(seed=7)
    hist = _history(_observe(T, X, start))
    init = _perturbed(T, seed=8, rot_deg=12.0, trans=0.0)
    res = refine_poses(hist, init, K, FinalBAConfig(frames=1000))
    assert res.T_cw == {} and res.status.startswith("refused"), res.summary()


def _sim3_centre_error(T_true, T_est):
    """RMS camera-centre error after a similarity alignment of the estimate's centres."""
    P = np.array([-Tk[:3, :3].T @ Tk[:3, 3] for Tk in T_true])
    Q = np.array([-T_est[k][:3, :3].T @ T_est[k][:3, 3] for k in range(len(T_true))])
    mp, mq = P.mean(0), Q.mean(0)
    U, S, Vt = np.linalg.svd((P - mp).T @ (Q - mq))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / np.sum((Q - mq) ** 2)
    return float(np.sqrt(np.mean(np.sum((mp + s * (Q - mq) @ R.T - P) ** 2, axis=1))))


def test_global_start_places_the_frames_the_tracker_did_not():
    """A late bootstrap: the tracker placed frames 12-29 only. From the chained
    rotation-only fits the solve places frames 0-11 too, in the tracker's gauge."""
    T, X, start = _scene(seed=9)
    hist = _history(_observe(T, X, start))
    init = {k: T[k].copy() for k in range(12, len(T))}
    plain = refine_poses(hist, init, K, FinalBAConfig(frames=1000))
    assert set(plain.T_cw) == set(init)
    res = refine_poses(hist, init, K, FinalBAConfig(frames=1000, global_start=True))
    assert sorted(res.T_cw) == list(range(len(T))), res.summary()
    # 0.3 px of noise on a 0.87 m path: the solve's centres within 5 mm of the truth ...
    assert _sim3_centre_error(T, res.T_cw) < 5e-3
    # ... and in the tracker's gauge (a similarity onto its centres): no alignment needed.
    c_true = np.array([-T[k][:3, :3].T @ T[k][:3, 3] for k in range(len(T))])
    c_est = np.array([-res.T_cw[k][:3, :3].T @ res.T_cw[k][:3, 3] for k in range(len(T))])
    assert np.sqrt(np.mean(np.sum((c_est - c_true) ** 2, axis=1))) < 1e-2
    assert _rotation_error_deg(T, res.T_cw) < 0.3   # 0.3 px of noise


def test_global_start_recovers_from_a_tracker_start_in_another_minimum():
    """The tracker's frames turned 12 deg off: from its start the solve is refused (it
    would turn them back by more than 5 deg); the start from the chained rotation-only
    fits reaches the truth, at a lower cost."""
    T, X, start = _scene(seed=7)
    hist = _history(_observe(T, X, start))
    init = _perturbed(T, seed=8, rot_deg=12.0, trans=0.0)
    assert refine_poses(hist, init, K, FinalBAConfig(frames=1000)).T_cw == {}
    res = refine_poses(hist, init, K, FinalBAConfig(frames=1000, global_start=True))
    assert res.status.endswith("start)") and len(res.T_cw) == len(T), res.summary()
    assert _sim3_centre_error(T, res.T_cw) < 5e-3
    assert _rotation_error_deg(T, res.T_cw) < 0.3   # 0.3 px of noise


def test_global_start_leaves_out_frames_not_linked_to_the_latest():
    """Frames before a restarted bootstrap (no track shared with the later ones) stay
    out with the global start too; an unplaced frame among the linked ones is placed."""
    T, hist, init = _restarted_history()
    res = refine_poses(hist, init, K, FinalBAConfig(frames=1000, global_start=True))
    assert set(res.T_cw) == set(range(5, 5 + len(T))), sorted(res.T_cw)
    assert _sim3_centre_error(T, [res.T_cw[k + 5] for k in range(len(T))]) < 5e-3


def test_track_history_is_bounded_and_merges_a_frame_added_twice():
    h = TrackHistory(3)
    obs = lambda ids: Observations(np.asarray(ids, np.int64),
                                   np.zeros((len(ids), 2)), np.ones(len(ids)))
    for k in range(5):
        h.add(k, obs([k, k + 1]))
    assert len(h) == 3 and [f[0] for f in h.frames()] == [2, 3, 4]
    assert h.nbytes == 3 * 2 * (8 + 8 + 4)         # int64 id, 2 float32, float32
    h.add(4, obs([5, 6, 7]))               # a keyframe's new detections after its tracks
    ids = dict((i, ids) for i, ids, *_ in h.frames())[4]
    assert ids.tolist() == [4, 5, 6, 7]
    app = dict((i, a) for i, _, _, a, _ in h.frames())[4]
    assert np.all(np.isnan(app))           # not measured
    h.clear()
    assert len(h) == 0
    with pytest.raises(ValueError, match="max_frames"):
        TrackHistory(0)


@pytest.mark.parametrize("bad", [dict(frames=2), dict(frames=-1), dict(frames=1.5),
                                 dict(appearance_ratio=0.5), dict(iterations=0),
                                 dict(min_views=1), dict(huber_px=0.0),
                                 dict(global_start=1), dict(final_huber_px=-0.3),
                                 dict(final_huber_px=float("nan")),
                                 dict(track_cauchy_px=-0.1), dict(reweigh_left_out=1),
                                 dict(track_cauchy_px=float("nan")),
                                 dict(global_drift_deg=(float("nan"),)),
                                 dict(global_drift_deg=(45.0,)), dict(global_drift_deg="2"),
                                 dict(global_drift_deg=(True,))])
def test_bad_final_ba_config_is_rejected(bad):
    with pytest.raises(ValueError, match="final_ba|FinalBAConfig"):
        Config(final_ba=FinalBAConfig(**bad))
    with pytest.raises(ValueError):
        Odometry(camera=K, **{f"final_ba__{k}": v for k, v in bad.items()})


def test_finish_refines_the_trajectory_and_leaves_the_tracked_poses_alone():
    from mambavo.data.synthetic import make_sequence
    from mambavo.eval import ate

    seq = make_sequence(0, 90, width=320, height=240, motion="rotation", scene="boxes",
                        noise=1.0, rates=(0.21, 0.73, 0.3))
    frames = list(seq)
    tracked, results = {}, {}
    for preset in ("anchored", "anchored_ba"):
        odo = Odometry(camera=seq.camera, preset=preset)
        tracked[preset] = np.array([odo.track(f.image, f.timestamp).pose for f in frames])
        results[preset] = odo.finish()
        if preset == "anchored_ba":
            again = odo.finish()
    np.testing.assert_array_equal(tracked["anchored"], tracked["anchored_ba"])
    plain, refined = results["anchored"], results["anchored_ba"]
    assert "final_ba" not in plain.stats
    info = refined.stats["final_ba"]
    # Either start may win (session 23's bootstrap change made it the global start here).
    assert info["status"] in ("converged", "max_iterations", "converged (global start)",
                              "max_iterations (global start)"), info
    assert info["frames"] >= 80 and info["left_out"] > 0
    m = refined.trajectory.matrices
    assert np.all(np.isfinite(m)) and not np.allclose(m, plain.trajectory.matrices)
    np.testing.assert_allclose(again.trajectory.matrices, m)
    # The keyframes' poses are the refined trajectory's.
    row = refined.keyframe_indices
    np.testing.assert_allclose(refined.keyframes.matrices, m[row], atol=1e-9)
    gt = seq.ground_truth
    a_plain = ate(gt, plain.trajectory).rmse / gt.path_length
    a_ref = ate(gt, refined.trajectory).rmse / gt.path_length
    # Measured (session 15): 1.73 % -> 0.84 % of the path.
    assert a_ref < 0.01 and a_ref < 0.7 * a_plain, (a_plain, a_ref)


def test_anchored_ba_is_within_1_percent_on_the_fr360_rate_walk_at_640x480():
    """The rotation-heavy walk at TUM fr1/360's rates, seed 8 at 640x480: the anchored
    tracker 1.41 %, with the final BA 0.31 % of the path (session 15; docs/accuracy_history.md)."""
    from mambavo.eval import ate

    _, res, gt = _anchored_ba_on_turns(8, rates=(0.21, 0.73, 0.3))
    assert res.placed.all()
    assert ate(gt, res.trajectory).rmse / gt.path_length < 0.01
    assert res.stats.get("top_ups", 0) == 0      # 15-19 px per frame: no top-up


def test_anchored_ba_on_the_2_2_rad_s_turns_places_every_frame_within_1_percent():
    """The generator's rotation-heavy preset (2.2 rad/s yaw, 0.12 m/s), seed 0 at
    640x480: the tracker bootstraps only at frame 63 (reference 50) and, without the
    top-up and the global starts, places 40 of 90 frames (14.3 %); with them the final BA
    places all 90, 0.42-0.51 % of the path (sessions 17-19; docs/accuracy_history.md). Which start wins
    depends on the box's tracks: the global one on session 17's, the tracker's (its
    unplaced frames turned by the chained rotations) on session 19's."""
    from mambavo.eval import ate

    _, res, gt = _anchored_ba_on_turns(0)
    assert res.stats["top_ups"] > 0
    assert res.placed.all() and not res.not_placed
    assert res.stats["final_ba"]["frames"] == 90
    assert not res.stats["final_ba"]["status"].startswith("refused")
    assert res.stats["final_ba"]["placed_frames"] > 0     # the tracker had left them out
    assert ate(gt, res.trajectory).rmse / gt.path_length < 0.01


@pytest.mark.parametrize("width, height", [(640, 480), (320, 240)])
def test_the_initialisation_tops_up_after_the_same_turn_at_every_resolution(width, height):
    """``init.top_up_flow_rad`` is relative to the focal length: the 2.2 rad/s preset turns
    4.2 deg a frame, 28-48 px at 640x480 and 15-24 px at 320x240, and both top up while
    waiting for parallax (until session 25 the threshold was 25 px at every size, and at
    320x240 a run topped up 0-16 times instead of 47-66). With the threshold at 25 px'
    worth at 320x240 these 12 frames do not."""
    from mambavo.data.synthetic import make_sequence

    seq = make_sequence(2, 12, width=width, height=height, motion="rotation",
                        scene="boxes", noise=1.0)
    fx = seq.camera.intrinsics[0]

    def top_ups(**overrides):
        odo = Odometry(camera=seq.camera, preset="anchored_ba", **overrides)
        for f in seq:
            odo.track(f.image, f.timestamp)
        return odo.finish().stats.get("top_ups", 0)

    assert top_ups() >= 1          # 12 frames: 1 at 640x480, 5 at 320x240 (session 25)
    if width == 320:
        assert top_ups(init__top_up_flow_rad=25.0 / fx) == 0


def test_global_starts_run_only_while_the_history_holds_the_bootstrap(monkeypatch):
    """They guard against a wrong or late bootstrap: a history that began after the
    map's bootstrap (a long run) is solved from the tracker's start alone."""
    import mambavo.odometry as odometry_module
    from mambavo.data.synthetic import make_sequence

    seen = []
    real = odometry_module.refine_poses

    def spy(history, T_cw, K, cfg):
        seen.append((next(iter(history.frames()))[0], cfg.global_start))
        return real(history, T_cw, K, cfg)

    monkeypatch.setattr(odometry_module, "refine_poses", spy)
    seq = make_sequence(0, 90, width=320, height=240, motion="slow", scene="boxes",
                        noise=1.0)
    frames = list(seq)
    for history in (300, 20):
        odo = Odometry(camera=seq.camera, preset="anchored_ba",
                       final_ba__frames=history)
        for f in frames:
            odo.track(f.image, f.timestamp)
        res = odo.finish()
        assert res.placed.all()
        reference = res.stats["bootstraps"][-1]["reference"]
        first, global_starts = seen[-1]
        assert global_starts == (first <= reference), (history, first, reference)
    assert [g for _, g in seen] == [True, False]


def test_structure_tensors_weigh_the_final_ba_by_lucas_kanade_s_covariance():
    """Tracks of low-texture windows are noisier (Lucas-Kanade's covariance is
    sigma^2 M^-1): with each observation's structure tensor M in the history the solve
    weighs them down, and recovers the poses better than with all of them weighed alike."""
    T, X, start = _scene(seed=4, points=500)
    rng = np.random.default_rng(7)
    weak = rng.random(len(X)) < 0.4          # 40 % of the points: 5x the noise
    per_frame = []
    for obs in _observe(T, X, start, noise=0.0):
        w = weak[obs.ids]
        uv = obs.uv + rng.normal(0.0, 1.0, obs.uv.shape) * np.where(w, 1.5, 0.3)[:, None]
        m = np.where(w, 1.0 / 25.0, 1.0)[:, None] * np.array([900.0, 900.0, 0.0])
        per_frame.append((obs.ids, uv, m))
    cfg = FinalBAConfig(frames=1000, iterations=50)
    errors = {}
    for name, with_structure in (("alike", False), ("structure", True)):
        h = TrackHistory(1000)
        for k, (ids, uv, m) in enumerate(per_frame):
            h.add(k, Observations(ids, uv, np.ones(len(ids)),
                                  structure=m if with_structure else None))
        res = refine_poses(h, {k: Tk.copy() for k, Tk in enumerate(T)}, K, cfg)
        assert sorted(res.T_cw) == list(range(len(T))), res.summary()
        errors[name] = _centre_error(T, res.T_cw)
    assert errors["structure"] < 0.7 * errors["alike"], errors


def test_tracks_that_jump_and_stay_off_are_weighed_down_track_by_track():
    """A fifth of the tracks jump 0.8 px along x four frames after their anchor and stay
    there (what KLT's bad tracks do on the 2.2 rad/s preset: about 0.3 px off, then a
    0.5 px step; their appearance is normal, so nothing leaves them out). The per-track
    Cauchy reweighting (``track_cauchy_px``) recovers the centres much better than Huber
    alone, near the solve without those tracks; on clean tracks it changes little."""
    T, X, start = _scene(seed=8, points=500)
    rng = np.random.default_rng(9)
    jumper = rng.random(len(X)) < 0.2
    clean = _observe(T, X, start, noise=0.05, seed=10)
    jumped = []
    for k, obs in enumerate(clean):
        # Coherent, as the real ones are (along the image motion): random ones average out.
        off = jumper[obs.ids] & (k - start[obs.ids] >= 4)
        jumped.append(Observations(obs.ids, obs.uv + off[:, None] * np.array([0.8, 0.0]),
                                   obs.weights, appearance=obs.appearance))
    init = _perturbed(T, seed=11, rot_deg=0.2, trans=0.01)
    huber = FinalBAConfig(frames=1000, iterations=100, final_huber_px=0.3,
                          final_iterations=100)
    cauchy = FinalBAConfig(frames=1000, iterations=100, final_huber_px=0.3,
                           final_iterations=100, track_cauchy_px=0.1)
    res = {name: refine_poses(_history(obs), init, K, cfg)
           for name, obs, cfg in (("huber", jumped, huber), ("cauchy", jumped, cauchy),
                                  ("clean huber", clean, huber),
                                  ("clean cauchy", clean, cauchy))}
    for r in res.values():
        assert sorted(r.T_cw) == list(range(len(T))), r.summary()
    assert res["cauchy"].reweighted == 3 and res["huber"].reweighted == 0
    err = {name: _centre_error(T, r.T_cw) for name, r in res.items()}
    # Measured: 3.19 / 1.49 mm, clean 1.03 / 1.00 mm.
    assert err["cauchy"] < 0.6 * err["huber"], err
    assert err["cauchy"] < 1.7 * err["clean huber"], err
    assert err["clean cauchy"] < 1.1 * err["clean huber"], err


def test_the_reweighting_takes_back_the_tracks_the_appearance_filter_left_out():
    """``reweigh_left_out``: the tracks the appearance filter left out come back for the
    reweighting rounds. Accurate ones flagged by their appearance add their information;
    sliding ones (0.4 px more per frame) come back weighed down and do no harm."""
    T, X, start = _scene(seed=12, points=800)
    rng = np.random.default_rng(13)
    flagged = rng.choice(len(X), size=len(X) // 2, replace=False)
    init = _perturbed(T, seed=14, rot_deg=0.2, trans=0.01)
    cfg = FinalBAConfig(frames=1000, iterations=100, final_huber_px=0.3,
                        final_iterations=100, track_cauchy_px=0.1)
    back = FinalBAConfig(**{**cfg.__dict__, "reweigh_left_out": True})
    # Accurate tracks that only look unlike their anchor: half the points come back.
    accurate = []
    for obs in _observe(T, X, start, noise=0.1, seed=15):
        app = np.where(np.isin(obs.ids, flagged), 6.0, 1.0)
        accurate.append(Observations(obs.ids, obs.uv, obs.weights, appearance=app))
    kept, taken = (refine_poses(_history(accurate), init, K, c) for c in (cfg, back))
    for r in (kept, taken):
        assert sorted(r.T_cw) == list(range(len(T))), r.summary()
    assert kept.left_out > 0 and kept.reweighted == taken.reweighted == 3
    e_kept, e_taken = _centre_error(T, kept.T_cw), _centre_error(T, taken.T_cw)
    assert e_taken < 0.85 * e_kept, (e_kept, e_taken)
    # Sliding tracks (the appearance model of _observe): they come back weighed down.
    sliding = _observe(T, X, start, noise=0.1, seed=15, drift=flagged[: len(X) // 5])
    kept, taken = (refine_poses(_history(sliding), init, K, c) for c in (cfg, back))
    every = refine_poses(_history(sliding), init, K,
                         FinalBAConfig(**{**cfg.__dict__, "appearance_ratio": 0.0,
                                          "track_cauchy_px": 0.0}))
    for r in (kept, taken, every):
        assert sorted(r.T_cw) == list(range(len(T))), r.summary()
    e_kept, e_taken, e_every = (_centre_error(T, r.T_cw) for r in (kept, taken, every))
    # Measured: 1.25 / 1.06 / 1.29 mm.
    assert e_taken < 1.1 * e_kept and e_taken < e_every, (e_kept, e_taken, e_every)


def test_track_weights_are_the_cauchy_weights_of_each_track_s_mean_residual():
    from types import SimpleNamespace

    from mambavo.final_ba import _track_weights

    point = np.array([0, 0, 0, 1, 1, 1])
    residuals = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0],
                          [0.1, 0.0], [0.0, 0.1], [50.0, 50.0]])
    active = np.array([True, True, True, True, True, False])   # the 50 px edge is masked
    r = SimpleNamespace(residuals=residuals, active=active)
    # Track 1: mean whitened square 0.01 over its active edges, c = 0.1 -> 1 / (1 + 1);
    # relative to the median active edge's (track 0's 1).
    np.testing.assert_allclose(_track_weights(r, None, point, 2, 0.1),
                               [1, 1, 1, 0.5, 0.5, 0.5])
    # A 2x2 information scales the squares: 4x the information, 4x the square.
    info = np.tile([4.0, 4.0, 0.0], (6, 1))
    np.testing.assert_allclose(_track_weights(r, info, point, 2, 0.1),
                               [1, 1, 1, 0.2, 0.2, 0.2])
    assert _track_weights(SimpleNamespace(residuals=residuals, active=np.zeros(6, bool)),
                          None, point, 2, 0.1) is None


def test_the_history_keeps_structure_tensors_and_nan_where_not_measured():
    h = TrackHistory(10)
    m = np.array([[4.0, 1.0, 0.5], [2.0, 2.0, 0.0]])
    h.add(0, Observations(np.array([1, 2]), np.zeros((2, 2)), np.ones(2), structure=m))
    h.add(0, Observations(np.array([2, 3]), np.ones((2, 2)), np.ones(2)))   # 3 is new
    (_, ids, _, _, st), = h.frames()
    assert ids.tolist() == [1, 2, 3]
    np.testing.assert_allclose(st[:2], m)
    assert np.all(np.isnan(st[2]))
    with pytest.raises(ValueError, match="structure"):
        Observations(np.array([1, 2]), np.zeros((2, 2)), np.ones(2), structure=np.ones((2, 2)))


def _turns_and_final_ba_inputs(seed, monkeypatch):
    """``(odometry, finish() result, ground truth, refine_poses inputs)`` of
    :func:`_anchored_ba_on_turns`: the inputs (history, T_cw, K, config) let a test solve
    the same tracks again under other settings (the tracker does not depend on them)."""
    import mambavo.odometry as odometry_module

    inputs = []
    real = odometry_module.refine_poses

    def spy(history, T_cw, K, cfg):
        inputs.append((history, {k: v.copy() for k, v in T_cw.items()}, K, cfg))  # not views
        return real(history, T_cw, K, cfg)

    monkeypatch.setattr(odometry_module, "refine_poses", spy)
    odo, res, gt = _anchored_ba_on_turns(seed)
    return odo, res, gt, inputs[-1]


def _ate_of(r, gt):
    """ATE (Sim(3)) of a refine_poses result over every frame, relative to the path."""
    from mambavo.eval import ate
    from mambavo.final_ba import refined_trajectory

    trajectory = refined_trajectory(r, gt.timestamps)
    assert trajectory is not None, r.summary()
    return ate(gt, trajectory).rmse / gt.path_length


def test_structure_weights_and_the_tight_kernel_bring_a_2_2_rad_s_run_within_1_percent(
        monkeypatch):
    """Seed 3 of the 2.2 rad/s preset at 640x480, 0.28 % of the path with ``anchored_ba``:
    the final BA weighs each observation by its window's structure tensor
    (``frontend.structure_tensor``) and refines its winner under ``final_huber_px``
    (0.3 px). Without the track reweighting 0.29 %; the same tracks weighed alike then
    end at 0.52 %, and without the refinement at 1.70 % (session 19's tracks, with
    cornerSubPix off IPP; session 17's: 0.27 / 1.34 / 1.88 %; docs/accuracy_history.md)."""
    from dataclasses import replace

    from mambavo.eval import ate

    odo, res, gt, (history, T_cw, K, cfg) = _turns_and_final_ba_inputs(3, monkeypatch)
    assert odo.config.frontend.structure_tensor and odo.config.final_ba.final_huber_px == 0.3
    assert res.placed.all()
    assert ate(gt, res.trajectory).rmse / gt.path_length < 0.01
    alike = TrackHistory(history.max_frames)
    for i, ids, uv, app, st in history.frames():
        assert np.all(np.isfinite(st))            # KLT measured every observation
        alike.add(i, Observations(ids, uv.astype(np.float64), np.ones(len(ids)),
                                  appearance=app.astype(np.float64)))
    huber = replace(cfg, track_cauchy_px=0.0)
    assert _ate_of(refine_poses(history, T_cw, K, huber), gt) < 0.01
    assert _ate_of(refine_poses(alike, T_cw, K, huber), gt) > 0.0045
    assert _ate_of(refine_poses(history, T_cw, K, replace(huber, final_huber_px=0.0)),
                   gt) > 0.015


def test_the_track_reweighting_brings_a_2_2_rad_s_run_within_1_percent(monkeypatch):
    """Seed 8 of the 2.2 rad/s preset at 640x480: 0.87 % of the path with ``anchored_ba``
    and its per-track Cauchy reweighting (``track_cauchy_px`` 0.1 px), 1.81 % on the same
    tracks without it (session 19, tracks without IPP's cornerSubPix; docs/accuracy_history.md)."""
    from dataclasses import replace

    from mambavo.eval import ate

    odo, res, gt, (history, T_cw, K, cfg) = _turns_and_final_ba_inputs(8, monkeypatch)
    assert odo.config.final_ba.track_cauchy_px == 0.1
    assert res.placed.all() and res.stats["final_ba"]["reweighted"] == 3
    assert ate(gt, res.trajectory).rmse / gt.path_length < 0.0095
    without = refine_poses(history, T_cw, K, replace(cfg, track_cauchy_px=0.0))
    assert without.reweighted == 0
    assert _ate_of(without, gt) > 0.015


def test_the_left_out_tracks_back_in_the_reweighting_bring_seed_9_within_1_percent(
        monkeypatch):
    """Seed 9 of the 2.2 rad/s preset at 640x480: 0.63 % of the path with ``anchored_ba``,
    whose reweighting rounds take back the tracks the appearance filter left out
    (``reweigh_left_out``); 1.04 % on the same tracks without them (session 19, tracks
    without IPP's cornerSubPix; session 18's box, with it: 0.30 / 1.01 %; docs/accuracy_history.md)."""
    from dataclasses import replace

    from mambavo.eval import ate

    odo, res, gt, (history, T_cw, K, cfg) = _turns_and_final_ba_inputs(9, monkeypatch)
    assert odo.config.final_ba.reweigh_left_out
    assert res.placed.all() and res.stats["final_ba"]["left_out"] > 0
    assert ate(gt, res.trajectory).rmse / gt.path_length < 0.008
    without = refine_poses(history, T_cw, K, replace(cfg, reweigh_left_out=False))
    assert without.reweighted == 3
    assert _ate_of(without, gt) > 0.0095


def _captured_turns(name: str = "final_ba_turns_seed6.npz"):
    """``(history, T_cw, K, ground truth)``: the final BA's inputs of an ``anchored_ba``
    run on the 2.2 rad/s preset at 640x480 (``python benches/final_ba_inputs.py capture
    --seed N``). Seed 6's (the default) was captured in session 19 while the front end
    still ran cv2.cornerSubPix through IPP, whose code differs by CPU; seed 5's in
    session 20, after that change. Fixed tracks keep these tests independent of the front
    end (session 18's box and session 19's gave 0.30 and 0.88 % on seed 9 from the same
    frames); the final BA on fixed tracks is repeatable."""
    from pathlib import Path

    from mambavo.final_ba import read_inputs

    return read_inputs(Path(__file__).parent / "data" / name)


def test_track_history_round_trips_through_arrays():
    history, _, _, _ = _captured_turns()
    back = TrackHistory.from_arrays(history.to_arrays())
    assert back.max_frames == history.max_frames and len(back) == len(history) == 90
    for a, b in zip(history.frames(), back.frames()):
        assert a[0] == b[0]
        for x, y in zip(a[1:], b[1:]):
            np.testing.assert_array_equal(x, y)
    arrays = history.to_arrays()
    arrays["counts"] = arrays["counts"] + 1
    with pytest.raises(ValueError, match="counts"):
        TrackHistory.from_arrays(arrays)


def test_captured_turns_a_solve_s_masked_share_counts_only_edges_that_can_be_active(
        monkeypatch):
    """Seed 6 of the 2.2 rad/s preset (captured tracks): the solve from the tracker's
    start sends far points behind a camera, and with them 8 % of the edges leave the
    problem. Counted over every edge that makes 0.799 active (28 edges of 49,337 short of
    the fifth that ``_MIN_ACTIVE`` allows) and the global start's 0.789: both refused,
    the pipeline then kept the tracker's 7.6 %. Counted over the edges that can be
    active (a point's own host observation never is) it is 0.92, and the final BA ends
    at 0.86 % of the path (session 19)."""
    from dataclasses import replace

    import mambavo.final_ba as final_ba

    history, T_cw, K, gt = _captured_turns()
    cfg = Config.from_preset("anchored_ba").final_ba
    solves = []
    real = final_ba.bundle_adjust

    def spy(*args, **kw):
        solves.append((kw["point_hosts"], args[2], args[3], real(*args, **kw)))
        return solves[-1][-1]

    monkeypatch.setattr(final_ba, "bundle_adjust", spy)
    r = refine_poses(history, T_cw, K, cfg)
    monkeypatch.setattr(final_ba, "bundle_adjust", real)
    assert r.status == "converged" and r.reweighted == 3, r.summary()
    assert _ate_of(r, gt) < 0.01
    for host, edge_points, edge_frames, solve in solves[:2]:   # tracker's, global start
        active = np.asarray(solve.active, bool)
        informative = edge_frames != host[edge_points]
        assert np.mean(active) < final_ba._MIN_ACTIVE < 0.9 < np.mean(active[informative])
        assert not active[~informative].any()
    # The left-out tracks and the reweighting both matter on these tracks.
    assert _ate_of(refine_poses(history, T_cw, K, replace(cfg, reweigh_left_out=False)),
                   gt) > 0.02
    assert _ate_of(refine_poses(history, T_cw, K, replace(cfg, track_cauchy_px=0.0)),
                   gt) > 0.02


def test_drifted_global_starts_bring_a_run_the_tracker_never_initialised_within_1_percent():
    """Seed 5 of the 2.2 rad/s preset at 640x480 (captured tracks): the tracker never
    initialises (every pair reports the planar ambiguity), and the global start places
    all 90 frames. Its averaged rotations drift off the truth (median 1.1 deg, 3.2 at
    the end) and the solve from them ends at 4.49 % of the path. The start turned by a
    drift of +2 deg (``global_drift_deg``) ends at 0.42 %, with the lowest final cost of
    the three (165 against 268-269; -2 deg: 4.61 %), and wins (session 20)."""
    from dataclasses import replace

    history, T_cw, K, gt = _captured_turns("final_ba_turns_seed5.npz")
    assert not T_cw                                   # the tracker placed no frame
    cfg = Config.from_preset("anchored_ba").final_ba
    assert tuple(cfg.global_drift_deg) == (-2.0, 2.0)
    r = refine_poses(history, T_cw, K, cfg)
    assert r.hypotheses == 3 and r.status.endswith("(global start)"), r.summary()
    assert len(r.T_cw) == 90 and _ate_of(r, gt) < 0.006
    single = refine_poses(history, T_cw, K, replace(cfg, global_drift_deg=()))
    assert single.hypotheses == 1 and _ate_of(single, gt) > 0.03
    assert r.final_cost < 0.8 * single.final_cost
