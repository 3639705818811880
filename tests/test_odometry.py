"""The odometry: config, keyframe window, Point-Frame Graph, front ends, the tracker on
synthetic sequences (accuracy, bad input, loss and recovery, finish(), PLY) and the
`mambavo run` / `mambavo demo` commands. Real sequences: tests/test_odometry_real.py."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from mambavo import _core
from mambavo.config import Config, PRESETS
from mambavo.data import Camera
from mambavo.data.synthetic import make_sequence
from mambavo.eval import ate
from mambavo.eval.transforms import rotation_angle
from mambavo.frontends import Matcher, make_matcher
from mambavo.graph import read_ply, write_ply
from mambavo.odometry import STATUSES, Odometry
from mambavo.vo_geometry import from_pose7, invert, project

# --- shared sequences (rendered once per module) ------------------------------------------


@pytest.fixture(scope="module")
def slow_seq():
    seq = make_sequence(seed=3, num_frames=90, width=320, height=240, motion="slow",
                        scene="boxes", noise=1.0)
    return seq, [seq[i] for i in range(len(seq))]


@pytest.fixture(scope="module")
def fast_seq():
    seq = make_sequence(seed=1, num_frames=90, width=320, height=240, motion="fast",
                        scene="boxes", noise=1.0)
    return seq, [seq[i] for i in range(len(seq))]


@pytest.fixture(scope="module")
def rotation_seq():
    seq = make_sequence(seed=2, num_frames=90, width=320, height=240, motion="rotation",
                        scene="boxes", noise=1.0)
    return seq, [seq[i] for i in range(len(seq))]


@pytest.fixture(scope="module")
def short_seq(slow_seq):
    seq, frames = slow_seq
    return seq, frames[:45]


def _run(seq, frames, **overrides):
    odo = Odometry(camera=seq.camera, **overrides)
    results = [odo.track(f.image, f.timestamp) for f in frames]
    return odo, results, odo.finish()


def _assert_finite_results(results):
    for r in results:
        assert r.status in STATUSES
        assert r.pose.shape == (7,) and np.all(np.isfinite(r.pose))
        assert abs(np.linalg.norm(r.pose[3:]) - 1) < 1e-9


# --- config -----------------------------------------------------------------------------
def test_presets_and_overrides():
    for name in PRESETS:
        cfg = Config.from_preset(name)
        assert cfg.preset == name
        assert cfg.keyframe.window == 10 and cfg.keyframe.parallax_px == 30.0
        assert cfg.keyframe.max_skipped == 3
    cfg = Config.from_preset("fast", frontend="orb", ba__iterations=3,
                             keyframe={"window": 8}, refine="none")
    assert cfg.frontend.name == "orb" and cfg.ba.iterations == 3 and cfg.keyframe.window == 8
    assert Config.from_dict(cfg.to_dict()) == cfg
    assert cfg.replace(seed=4).seed == 4 and cfg.seed == 0


@pytest.mark.parametrize("kwargs", [
    dict(frontend="superglue"), dict(refine="magic"), dict(ba__iterations=0),
    dict(bogus=1), dict(keyframe__bogus=1), dict(nosection__x=1), dict(keyframe={"window": 1}),
    dict(frontend__win_size=8), dict(tracking__min_inliers=2), dict(ba__chord_threshold=-0.1),
    dict(init__planar_decision_frames=0),
    dict(ba__anchor_keyframes=-1), dict(ba__n_fixed_anchored=3), dict(ba__anchor_keyframes=1.5),
    dict(init__rotation_ratio=-1.0), dict(init__rotation_refusals=1.5),
    dict(init__consistency_deg=-5.0), dict(init__consistency_refusals=2.5),
    dict(frontend__structure_ratio=-1.0),
    dict(init__hint_flow_px=-1.0), dict(init__hint_flow_px=float("nan")),
    dict(init__multi_view_frames=-1), dict(init__multi_view_frames=2.5),
    dict(init__multi_view_decision_deg=-1.0), dict(init__multi_view_decision_deg=float("nan")),
    dict(init__multi_view_steady_frames=0), dict(init__multi_view_steady_frames=1.5),
    dict(frontend__anchor_rotation=1),
])
def test_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        Config.from_preset("default", **kwargs)
    with pytest.raises(ValueError, match="unknown preset"):
        Config.from_preset("turbo")


# --- keyframe window (Rust binding) -------------------------------------------------------
def test_keyframe_window_binding():
    w = _core.KeyframeWindow(capacity=3)
    assert w.decide(float("nan")) == (True, "first")
    w.push(0, True)
    assert w.step(1, 10.0) == (False, "none", None)
    assert w.step(2, 31.0) == (True, "parallax", None)
    for f in (3, 4, 5):
        assert not w.step(f, 0.0)[0]
    assert w.step(6, 0.0) == (True, "interval", None)
    assert w.step(7, 50.0) == (True, "parallax", 0)       # window of 3: 0 slides out
    assert w.keyframes == [2, 6, 7] and w.history == [0, 2, 6, 7]
    assert w.reference == 7 and len(w) == 3
    with pytest.raises(ValueError, match="increase"):
        w.push(7, False)
    with pytest.raises(ValueError):
        _core.KeyframeWindow(capacity=10, parallax_px=-1.0)
    a = np.zeros((3, 2))
    b = np.array([[3.0, 4.0], [0.0, 1.0], [10.0, 0.0]])
    assert _core.median_parallax(a, b) == 5.0
    with pytest.raises(ValueError):
        _core.median_parallax(a, b[:2])


# --- front ends ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["klt", "orb", "sift"])
def test_frontends_follow_the_protocol(name, short_seq):
    import cv2

    _, frames = short_seq
    m = make_matcher(Config.from_preset("default", frontend=name).frontend)
    assert isinstance(m, Matcher) and m.name == name
    gray = [cv2.cvtColor(f.image, cv2.COLOR_RGB2GRAY) for f in frames[:6]]
    assert len(m.track(gray[0])) == 0
    m.accept()
    new = m.make_keyframe()
    assert len(new) > 40 and len(np.unique(new.ids)) == len(new)
    obs = m.track(gray[3])
    assert len(obs) > 20
    assert np.all(np.isin(obs.ids, new.ids)) and len(np.unique(obs.ids)) == len(obs)
    assert np.all(obs.weights > 0) and np.all(np.isfinite(obs.uv))
    keep = np.ones(len(obs), bool)
    keep[::2] = False
    m.accept(keep)
    new2 = m.make_keyframe()
    assert not np.any(np.isin(new2.ids, new.ids))   # fresh ids for new features
    with pytest.raises(ValueError):
        m.track(gray[4])
        m.accept(np.ones(3, bool))
    m.reset()
    assert len(m.track(gray[5])) == 0


def test_gmm_refinement_in_the_tracker(short_seq):
    """refine="gmm": the shipped GMM refines every frame's observations (p + Δp, w); the
    tracker stays accurate (measured 0.31 % of the path with KLT on the 90-frame slow
    sequence, 0.28 % without the refinement)."""
    seq, frames = short_seq
    odo, results, res = _run(seq, frames, refine="gmm")
    _assert_finite_results(results)
    assert res.placed.all()
    rel = ate(seq.ground_truth, res.trajectory, align="sim3").rmse / \
        seq.ground_truth.path_length
    assert rel <= 0.02, f"ATE {100 * rel:.2f} % of the path"
    with pytest.raises(ValueError, match="weights"):
        Odometry(camera=seq.camera, refine="gmm", frontend__weights="/nonexistent.pt")


def _untrained_learned_matcher(tmp_path, monkeypatch):
    from mambavo.frontends import learned

    monkeypatch.setattr(learned, "default_weights_path", lambda: None)
    with pytest.warns(UserWarning, match="untrained"):
        return make_matcher(Config.from_preset("default", frontend="learned").frontend)


def test_learned_frontend_snaps_matches_to_keyframe_anchors(tmp_path, monkeypatch):
    m = _untrained_learned_matcher(tmp_path, monkeypatch)
    assert isinstance(m, Matcher) and m.name == "learned"
    m._scale = (2.0, 2.0)
    m._ref_ids = np.array([10, 11, 12, 13])
    m._ref_uv = np.array([[100.0, 50.0], [40.5, 60.2], [300.0, 200.0], [41.0, 61.0]])
    flow = np.array([3.0, -1.5])
    # Matches on the integer grid near anchors 0, 1 (twice: the closer serves), none near
    # anchor 2; anchor 3 competes with anchor 1 for the same match.
    p_r = np.array([[101.0, 50.0], [40.0, 60.0], [44.0, 60.0], [200.0, 10.0]])
    p_t = p_r + flow
    conf = np.array([0.5, 1.0, 0.25, 0.9])
    ids, uv, w = m._snap(p_r, p_t, conf)
    order = np.argsort(ids)
    ids, uv, w = ids[order], uv[order], w[order]
    assert ids.tolist() == [10, 11]
    np.testing.assert_allclose(uv, m._ref_uv[[0, 1]] + flow, atol=1e-12)
    np.testing.assert_allclose(w, [0.5 / 1.0, 1.0])


def test_learned_frontend_runs_in_the_tracker_without_weights(short_seq, monkeypatch):
    from mambavo.frontends import learned

    monkeypatch.setattr(learned, "default_weights_path", lambda: None)
    seq, frames = short_seq
    with pytest.warns(UserWarning, match="untrained"):
        odo = Odometry(camera=seq.camera, frontend="learned")
    results = [odo.track(f.image, f.timestamp) for f in frames[:6]]
    _assert_finite_results(results)
    res = odo.finish()
    assert len(res.trajectory) == 6
    with pytest.raises(ValueError, match="frontend.weights"):
        Odometry(camera=seq.camera, frontend="learned", frontend__weights="/nonexistent.pt")
    with pytest.raises(ValueError, match="net_preset"):
        Config.from_preset("default", frontend="learned", frontend__net_preset="huge")


# --- accuracy on synthetic sequences --------------------------------------------------------
def _accuracy(seq, frames, **overrides):
    odo, results, res = _run(seq, frames, **overrides)
    _assert_finite_results(results)
    a = ate(seq.ground_truth, res.trajectory, align="sim3")
    return res, a.rmse / seq.ground_truth.path_length


def test_structure_information_reaches_the_window_ba(slow_seq, monkeypatch):
    # frontend.structure_ratio: each KLT observation's 2x2 information goes to the window BA
    # as weights + weights_xy (the full-information path of the solver).
    import mambavo.solvers as solvers

    calls = []
    real = solvers.bundle_adjust

    def spy(*args, **kwargs):
        calls.append(kwargs.get("weights_xy") is not None)
        return real(*args, **kwargs)

    monkeypatch.setattr(solvers, "bundle_adjust", spy)
    res, rel = _accuracy(*slow_seq, frontend__structure_ratio=4.0)
    assert calls and all(calls)
    assert res.placed.all()
    assert rel <= 0.01, f"ATE {100 * rel:.2f} % of the path"


def test_slow_motion_ate_within_1_percent(slow_seq):
    res, rel = _accuracy(*slow_seq)
    assert res.placed.all()
    assert rel <= 0.01, f"ATE {100 * rel:.2f} % of the path"
    # The monocular bootstrap is reported: the two-view motion the map started from, with
    # a unit baseline, close to the true relative motion of that pair.
    (boot,) = res.stats["bootstraps"]
    assert 0 <= boot["reference"] < boot["frame"] < 90
    assert boot["parallax_deg"] >= 0.5 * Config().init.min_parallax_deg  # planar case: 0.5x
    T = from_pose7(np.asarray(boot["pose_21"]))
    M = slow_seq[0].ground_truth.matrices
    G = invert(M[boot["frame"]]) @ M[boot["reference"]]
    assert abs(np.linalg.norm(T[:3, 3]) - 1) < 1e-9
    assert np.degrees(rotation_angle(T[:3, :3] @ G[:3, :3].T)) < 0.5
    cos_t = T[:3, 3] @ G[:3, 3] / np.linalg.norm(G[:3, 3])
    assert np.degrees(np.arccos(min(1.0, cos_t))) < 10


def test_fast_motion_ate_within_1_percent(fast_seq):
    res, rel = _accuracy(*fast_seq)
    assert res.placed.all()
    assert rel <= 0.01, f"ATE {100 * rel:.2f} % of the path"


def test_bootstrap_rotation_check_refuses_a_wrong_two_view_motion():
    # init.rotation_ratio (off by default). fr1/360-rate seed 3, the default (chained) KLT:
    # without the check the bootstrap takes a motion whose rotation is 5.3 deg off; the
    # check refuses it (twice) and takes a later pair. In session 9 that pair was 1.8 deg
    # off (the run still ended at 15 % of the path: the check is no cure, hence off); on
    # session 19's tracks (cornerSubPix without IPP) it is 7.8 deg off, and no fr1/360-rate
    # seed 0-9 gets a better pair from it. With the Rust affine refinement the session-8
    # scenario of this test (slow seed 1) no longer produces a wrong motion to refuse.
    seq, frames = _fr360(3)

    def bootstrap_error(res):
        return _bootstrap_rotation_error_deg(seq, res.stats["bootstraps"][0])

    _, _, res_off = _run(seq, frames)
    odo, results, res = _run(seq, frames, init__rotation_ratio=4.0)
    _assert_finite_results(results)
    assert res_off.stats.get("rotation_refusals", 0) == 0
    assert res.stats["rotation_refusals"] > 0
    assert bootstrap_error(res_off) > 4.0
    first_off, first = res_off.stats["bootstraps"][0], res.stats["bootstraps"][0]
    assert (first["reference"], first["frame"]) != (first_off["reference"], first_off["frame"])
    assert res.placed.all()


def test_ba_anchor_keyframes_in_the_tracker(slow_seq):
    # Slid-out keyframes as fixed anchors of the window BA (ba.anchor_keyframes, off by
    # default): the tracker keeps them and stays as accurate.
    seq, frames = slow_seq
    odo, results, res = _run(seq, frames, ba__anchor_keyframes=4, ba__n_fixed_anchored=1)
    _assert_finite_results(results)
    assert len(odo.graph.anchors) == 4
    assert res.placed.all()
    rel = ate(seq.ground_truth, res.trajectory, align="sim3").rmse / seq.ground_truth.path_length
    assert rel <= 0.01, f"ATE {100 * rel:.2f} % of the path"


def test_frames_before_a_replaced_reference_are_placed_backwards():
    # A turning camera (TUM fr1/360's rates) that first sees a wall: the first reference
    # never gives a decidable pair (the planar ambiguity), is replaced at frame 25 once its
    # tracks run out, and the map starts from 25 -> 38. The 25 frames before it used to be
    # left unplaced (measured: 65/90 placed, ATE 7.9 % of the path with them pinned to the
    # first placed pose); placed backwards from the map they end at 1.3 %. Since session 13
    # the multi-frame bootstrap decides that first reference at frame 23 (1.72 % against
    # 1.16 % for this path on the current code); it is off here to keep the replaced
    # reference this test is about.
    seq = make_sequence(seed=0, num_frames=90, width=320, height=240, motion="rotation",
                        scene="boxes", noise=1.0, rates=(0.21, 0.73, 0.3))
    frames = [seq[i] for i in range(len(seq))]
    odo, results, res = _run(seq, frames, frontend__anchor_refine=True,
                             frontend__anchor_warp="affine", init__multi_view_frames=0)
    _assert_finite_results(results)
    (boot,) = res.stats["bootstraps"]
    assert boot["reference"] >= 20
    assert res.placed.all()
    a = ate(seq.ground_truth, res.trajectory, align="sim3")
    L = seq.ground_truth.path_length
    assert a.rmse / L <= 0.02, f"ATE {100 * a.rmse / L:.2f} % of the path"
    early = a.errors[:boot["reference"]]
    assert early.max() < 0.05 * L and np.all(np.isfinite(early))
    # They see too few points for PnP: turned from the frame after them.
    assert res.stats["turned_placements"] >= 20


def _fr360(seed):
    seq = make_sequence(seed=seed, num_frames=90, width=320, height=240, motion="rotation",
                        scene="boxes", noise=1.0, rates=(0.21, 0.73, 0.3))
    return seq, [seq[i] for i in range(len(seq))]


def _anchored_with_and_without(seed, **off_overrides):
    """The anchored preset on fr1/360-rate seed ``seed``, as it is and with
    ``off_overrides``: (seq, odometry, per-frame results, result, result without)."""
    seq, frames = _fr360(seed)
    _, _, off = _run(seq, frames, preset="anchored", **off_overrides)
    odo, results, res = _run(seq, frames, preset="anchored")
    return seq, odo, results, res, off


def _bootstrap_rotation_error_deg(seq, boot):
    M = seq.ground_truth.matrices
    G = invert(M[boot["frame"]]) @ M[boot["reference"]]
    R = from_pose7(np.asarray(boot["pose_21"]))[:3, :3]
    return float(np.degrees(rotation_angle(R @ G[:3, :3].T)))


def _relative_ate(seq, res):
    """ATE (Sim(3)) of a run as a fraction of the ground-truth path length."""
    return ate(seq.ground_truth, res.trajectory, align="sim3").rmse / seq.ground_truth.path_length


def test_a_clear_third_view_win_is_not_overruled_by_a_few_frame_batch_solve():
    # Fast motion, 2x2 supersampled, 320x240 seed 3 (session 22): at frame 3 the planar
    # candidates tie on the pair, the third-view test prefers the right one 5.7x, and the
    # batch solve over frames 0-3 took the other (rotation 10.4 deg and translation
    # direction 78 deg off; ATE 10.1 % of the path). Only a decision forced by the parallax
    # is checked by the batch solve now: 0.02 deg, ATE 0.21 %.
    seq = make_sequence(seed=3, num_frames=90, width=320, height=240, motion="fast",
                        scene="boxes", noise=1.0, supersample=2)
    odo = Odometry(camera=seq.camera)
    for k in range(8):
        f = seq[k]
        odo.track(f.image, f.timestamp)
    res = odo.finish()
    assert res.stats["planar_disambiguations"] == 1
    assert res.stats.get("multi_view_decisions", 0) == 0
    assert _bootstrap_rotation_error_deg(seq, res.stats["bootstraps"][0]) < 0.5


def test_anchored_preset_at_fr360_rates_within_1_percent():
    # TUM fr1/360's rates (0.73 rad/s, 0.21 m/s); measured 0.49 % (default preset 2.04 %).
    seq, frames = _fr360(1)
    _, results, res = _run(seq, frames, preset="anchored")
    _assert_finite_results(results)
    assert res.placed.all()
    rel = ate(seq.ground_truth, res.trajectory, align="sim3").rmse / seq.ground_truth.path_length
    assert rel <= 0.01, f"ATE {100 * rel:.2f} % of the path"


def test_planar_decision_waits_for_the_same_winner_three_frames_in_a_row():
    # fr1/360-rate seed 3, anchored preset: a wall in view, the two planar candidates score
    # within 2x of each other. Taking the better one at the first frame past 2 deg of
    # parallax takes a glitch's winner (measured: rotation 2.69 deg off, translation
    # direction 52 deg off, ATE 8.6 %); waiting until the same candidate has won 3 frames
    # in a row takes the right one 3 frames later (0.09 deg, 1.2 deg, ATE 0.94 %).
    seq, frames = _fr360(3)
    _, _, res_first = _run(seq, frames, preset="anchored", init__planar_decision_frames=1,
                           init__multi_view_decision_deg=0)
    assert _bootstrap_rotation_error_deg(seq, res_first.stats["bootstraps"][0]) > 2.0
    # The batch solve over the frames since the reference (init.multi_view_decision_deg)
    # corrects the glitch's winner even when it is taken at once (measured: 0.11 deg,
    # ATE 1.31 %).
    _, _, res_mv = _run(seq, frames, preset="anchored", init__planar_decision_frames=1)
    assert res_mv.stats["multi_view_decisions"] == 1
    assert _bootstrap_rotation_error_deg(seq, res_mv.stats["bootstraps"][0]) < 0.5
    assert _relative_ate(seq, res_mv) < 0.3 * _relative_ate(seq, res_first)
    odo, results, res = _run(seq, frames, preset="anchored")
    _assert_finite_results(results)
    assert res.stats["planar_disambiguations"] >= 1
    assert _bootstrap_rotation_error_deg(seq, res.stats["bootstraps"][0]) < 0.5
    assert res.placed.all()
    rel, rel_first = _relative_ate(seq, res), _relative_ate(seq, res_first)
    assert rel <= 0.015 and rel < 0.2 * rel_first, (rel, rel_first)


def _bootstrap_centre_error_deg(seq, boot):
    """Angle between the bootstrap's camera-centre direction and the ground truth's."""
    M = seq.ground_truth.matrices
    G = invert(M[boot["frame"]]) @ M[boot["reference"]]
    T = from_pose7(np.asarray(boot["pose_21"]))
    c, c_gt = -T[:3, :3].T @ T[:3, 3], -G[:3, :3].T @ G[:3, 3]
    cos = c @ c_gt / (np.linalg.norm(c) * np.linalg.norm(c_gt))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def test_bootstrap_waits_while_the_two_view_motion_jumps():
    # fr1/360-rate seed 4, anchored preset: frames 11-16 give two-view motions to frame 10
    # within 1-10 deg of the true direction, below the parallax threshold; frame 17 crosses
    # it with a motion 88 deg off (rotation 2 deg off). Taking it costs the first 36 frames
    # (measured ATE 5.89 %); refusing motions that disagree with the previous frame's by
    # more than init.consistency_deg (15) waits for a consistent one (measured 1.00 %).
    seq, _, results, res, off = _anchored_with_and_without(4, init__consistency_deg=0.0)
    assert _bootstrap_centre_error_deg(seq, off.stats["bootstraps"][0]) > 45.0
    _assert_finite_results(results)
    assert res.stats["consistency_refusals"] >= 1
    assert _bootstrap_centre_error_deg(seq, res.stats["bootstraps"][0]) < 15.0
    assert res.placed.all()
    rel, rel_off = _relative_ate(seq, res), _relative_ate(seq, off)
    assert rel <= 0.015 and rel < 0.4 * rel_off, (rel, rel_off)


def _initialising_track_errors(seq, n, **overrides):
    """Per initialising frame of the first ``n``: the fraction of the front end's tracks
    more than 2 px from the ground-truth projection of their first observation."""
    M, K = seq.ground_truth.matrices, seq.camera.intrinsics
    odo = Odometry(camera=seq.camera, **overrides)
    frames = [seq[i] for i in range(n)]
    seen, first, out = {}, {}, []
    track = odo.matcher.track

    def recording_track(gray, hint=None):
        seen["obs"] = track(gray, hint)
        return seen["obs"]

    odo.matcher.track = recording_track
    for i, f in enumerate(frames):
        seen.pop("obs", None)
        initialising = odo._state == "initialising"
        odo.track(f.image, f.timestamp)
        obs = seen.get("obs")
        if obs is not None and initialising:
            known = [(k, first[t]) for k, t in enumerate(obs.ids.tolist()) if t in first]
            if known:
                k_obs = np.array([k for k, _ in known])
                X = np.array([seq.camera.unproject(uv0[None], np.array([
                    frames[j].depth[int(round(uv0[1])), int(round(uv0[0]))]]))[0]
                    @ M[j][:3, :3].T + M[j][:3, 3] for _, (j, uv0) in known])
                uv, _ = project(invert(M[i]), X, K)
                out.append(float(np.mean(np.linalg.norm(uv - obs.uv[k_obs], axis=1) > 2.0)))
        for t, uv0 in zip(odo.matcher._ids.tolist(), np.asarray(odo.matcher._uv, float)):
            first.setdefault(t, (i, uv0))
    return np.array(out)


def test_initialisation_starts_the_front_end_from_the_last_turn():
    # The 2.2 rad/s preset, seed 3, anchored: frame 28 -> 29 moves the image by 25-40 px.
    # Lucas-Kanade started from zero motion left 69 % of the tracks 28-60 px off, yet
    # through the forward-backward check (the textures repeat), and the bootstrap took
    # them (measured ATE 20.6 % of the path). Started from the last pair's rotation
    # (init.hint_flow_px) the tracks stay right (measured: at most 4 % over 2 px).
    seq = make_sequence(seed=3, num_frames=90, width=320, height=240, motion="rotation",
                        scene="boxes", noise=1.0)
    off = _initialising_track_errors(seq, 30, preset="anchored", init__hint_flow_px=1e9)
    assert off.max() > 0.5
    on = _initialising_track_errors(seq, 30, preset="anchored")
    assert len(on) == 29 and on.max() <= 0.06, on   # frames 1-29, all still initialising


def test_immature_points_keep_the_map_fed_while_turning():
    # fr1/360-rate seed 6, anchored preset: from frame 67 the camera turns into a part of
    # the room the map has no points in, and new tracks get 0.1-0.45 deg of parallax, under
    # mapping.min_parallax_deg. Without immature points the PnP inliers fall from 366 to
    # 20 and the last frames end 17-48 mm off (measured 2.37 %); with them (the preset's
    # setting) they enter the window BA at the host's median depth (measured 0.87 %).
    seq, _, results, res, off = _anchored_with_and_without(6, mapping__immature_points=False)
    _assert_finite_results(results)
    assert res.placed.all()
    rel, rel_off = _relative_ate(seq, res), _relative_ate(seq, off)
    assert rel <= 0.01 and rel_off > 1.5 * rel, (rel, rel_off)


def test_non_keyframes_are_placed_between_their_two_keyframes():
    # fr1/360-rate seed 7, anchored preset: a non-keyframe's PnP pose is fitted to nearly
    # the same map as the next keyframe's, so their errors are alike, and the window BA
    # then corrects the keyframe. Blending the estimates from both keyframes by time
    # (keyframe.place_between) measured 0.89 % against 1.09 % from the keyframe before.
    seq, odo, results, res, off = _anchored_with_and_without(7, keyframe__place_between=False)
    _assert_finite_results(results)
    assert res.placed.all()
    rel, rel_off = _relative_ate(seq, res), _relative_ate(seq, off)
    assert rel <= 0.01 and rel < 0.92 * rel_off, (rel, rel_off)
    hist = odo.graph.history
    last_kf = max(hist)
    linked = [f for f in odo._frames if f.kind == "relative" and f.next_ref >= 0]
    assert len(linked) > 30
    for f in linked:
        assert f.ref < f.index < f.next_ref and f.next_ref in hist
    # After the last keyframe there is nothing to blend with.
    assert all(f.next_ref < 0 for f in odo._frames if f.index > last_kf)
    # The blend is the estimate from the keyframe before at its time, the next one's at
    # its time, and slerp/lerp in between.
    f = linked[0]
    T_a = f.T_rel @ hist[f.ref].T_cw
    T_b = f.T_rel_next @ hist[f.next_ref].T_cw
    for ts, want in ((hist[f.ref].timestamp, T_a), (hist[f.next_ref].timestamp, T_b)):
        g = dataclasses.replace(f, timestamp=ts)
        np.testing.assert_allclose(Odometry._relative_pose(g, hist), want, atol=1e-9)
    mid = dataclasses.replace(f, timestamp=0.5 * (hist[f.ref].timestamp +
                                                  hist[f.next_ref].timestamp))
    c_mid = invert(Odometry._relative_pose(mid, hist))[:3, 3]
    np.testing.assert_allclose(c_mid, 0.5 * (invert(T_a)[:3, 3] + invert(T_b)[:3, 3]),
                               atol=1e-9)


def test_backward_placement_turns_frames_that_see_no_points():
    # fr1/360-rate seed 8, anchored preset: the map starts at frame 17 and frames 0-16 share
    # under 10 map points each; placed by a rotation-only fit to the frame after them and
    # the map's first velocity, then by PnP on the points they triangulate (measured: 73/90
    # placed and 4.95 % without the fallback, 90/90 and 1.34 % with it, session 8;
    # session 10's preset: 0.71 %).
    seq, frames = _fr360(8)
    _, results, res = _run(seq, frames, preset="anchored")
    _assert_finite_results(results)
    assert res.stats["turned_placements"] > 0
    assert res.placed.all()
    rel = ate(seq.ground_truth, res.trajectory, align="sim3").rmse / seq.ground_truth.path_length
    assert rel <= 0.02, f"ATE {100 * rel:.2f} % of the path"


def test_multi_view_bootstrap_initialises_where_every_pair_stays_ambiguous():
    # fr1/360-rate seed 0 at 640x480, default preset: the two-view candidates of every pair
    # are 20-32 deg off the true translation direction and fit a third view equally well,
    # so the bootstrap waits until its reference is lost, again and again (0 of 90 frames
    # placed without init.multi_view_frames). The batch solve over frames 0-28 is 9 deg off.
    seq = make_sequence(seed=0, num_frames=90, width=640, height=480, motion="rotation",
                        scene="boxes", noise=1.0, rates=(0.21, 0.73, 0.3))
    frames = [seq[i] for i in range(40)]
    _, _, off = _run(seq, frames, init__multi_view_frames=0)
    assert not off.placed.any()
    assert off.stats.get("multi_view_bootstraps", 0) == 0
    _, results, res = _run(seq, frames)
    _assert_finite_results(results)
    assert res.stats["multi_view_bootstraps"] == 1
    assert res.placed.all()
    gt = seq.ground_truth[np.arange(len(frames))]
    rel = ate(gt, res.trajectory, align="sim3").rmse / gt.path_length
    assert rel <= 0.03, f"ATE {100 * rel:.2f} % of the path"


def test_multi_view_bootstrap_does_not_wait_for_twice_the_parallax():
    # Slow motion, 2x2 supersampled, 640x480 seed 1 (session 22): a wall fills the view and
    # the pair stays ambiguous at 1.0-1.6 deg of parallax for the reference's 40 frames.
    # The batch solve used to wait for 2x init.min_parallax_deg like the third-view test,
    # so the default preset placed no frame. Once the pair has stayed ambiguous at 1x for
    # init.multi_view_steady_frames frames in a row it initialises at frame 21 (rotation
    # 0.16 deg off; session 23 measured ATE 0.50 % over the 90 frames).
    seq = make_sequence(seed=1, num_frames=90, width=640, height=480, motion="slow",
                        scene="boxes", noise=1.0, supersample=2)
    frames = [seq[i] for i in range(24)]
    _, results, res = _run(seq, frames)
    _assert_finite_results(results)
    assert res.stats["multi_view_bootstraps"] == 1
    boot = res.stats["bootstraps"][0]
    assert boot["frame"] <= 22
    assert _bootstrap_rotation_error_deg(seq, boot) < 0.2
    assert res.placed.all()


def test_multi_view_bootstrap_below_twice_the_parallax_waits_for_a_steady_pair():
    # fr1/360's rates, 2x2 supersampled, 640x480 seed 5: while turning, the pair's parallax
    # jumps between 0.3 and 1.2 deg from frame to frame. A batch solve taken at the first
    # frame past 1 deg (frame 24, init.multi_view_steady_frames = 1) starts the map with a
    # translation direction 9 deg off (rotation 0.39 deg; session 23 measured ATE 2.31 %);
    # waiting for a steady pair keeps the bootstrap that the two-view solver makes at
    # frame 46 from a later reference (3.5 deg, 0.12 deg; 0.83 %).
    seq = make_sequence(seed=5, num_frames=90, width=640, height=480, motion="rotation",
                        scene="boxes", noise=1.0, rates=(0.21, 0.73, 0.3), supersample=2)
    frames = [seq[i] for i in range(48)]
    _, _, peak = _run(seq, frames, init__multi_view_steady_frames=1)
    assert peak.stats["multi_view_bootstraps"] == 1
    assert peak.stats["bootstraps"][0]["frame"] < 30
    assert _bootstrap_rotation_error_deg(seq, peak.stats["bootstraps"][0]) > 0.3
    _, results, res = _run(seq, frames)
    _assert_finite_results(results)
    assert res.stats.get("multi_view_bootstraps", 0) == 0
    assert res.stats["bootstraps"][0]["frame"] > 40
    assert _bootstrap_rotation_error_deg(seq, res.stats["bootstraps"][0]) < 0.2
    assert res.placed.all()


@pytest.mark.xfail(reason="rotation-heavy synthetic motion (2.2 rad/s yaw, 0.12 m/s): the "
                          "monocular tracker measured ATE 7.12 % of the path on this sequence "
                          "(session 12, OpenCV 5.1; 9.92 % in session 11, before "
                          "init.hint_flow_px); a track sees "
                          "only "
                          "~2.3 px of translation parallax against ~0.5 px of KLT error; "
                          "even batch BA on ideal tracks at KLT's noise ends at 1.1-2.9 % "
                          "(benches/monocular_floor.py; docs/odometry.md, known "
                          "limitations); not <= 1 % (at 640x480 that floor is 0.27-0.80 %; "
                          "there anchored_ba is within it on 9 of 10 seeds, session 20, "
                          "with tracks that no longer depend on the CPU's IPP kernels and "
                          "drift hypotheses for the final BA's global start; seeds 0, 3, 8 "
                          "and 9 and the captured tracks of seeds 5 and 6 are pinned in "
                          "tests/test_final_ba.py)",
                   strict=False)
def test_rotation_heavy_ate_within_1_percent(rotation_seq):
    res, rel = _accuracy(*rotation_seq)
    assert res.placed.all()
    assert rel <= 0.01, f"ATE {100 * rel:.2f} % of the path"


def test_rgbd_rotation_heavy_uses_the_depth_prior(rotation_seq):
    # With a depth input the window BA keeps a prior on each depth-made point's inverse depth
    # (mapping.depth_sigma). Without it the BA trades the sensor's depth for a better fit of
    # low-parallax noise and the camera centre freezes (measured 28.9 % of the path here).
    seq, frames = rotation_seq
    L = seq.ground_truth.path_length

    def run(**overrides):
        odo = Odometry(camera=seq.camera, **overrides)
        results = [odo.track(f.image, f.timestamp, depth=f.depth) for f in frames]
        _assert_finite_results(results)
        res = odo.finish()
        assert res.placed.all()
        return ate(seq.ground_truth, res.trajectory, align="sim3").rmse / L

    with_prior = run()
    without = run(mapping__depth_sigma=0.0)
    assert with_prior <= 0.04, f"ATE {100 * with_prior:.2f} % of the path"
    assert with_prior < 0.5 * without


def test_rgbd_depth_input_gives_metric_scale(short_seq):
    seq, frames = short_seq
    odo = Odometry(camera=seq.camera)
    for f in frames:
        odo.track(f.image, f.timestamp, depth=f.depth)
    res = odo.finish()
    assert res.placed.all()
    a = ate(seq.ground_truth, res.trajectory, align="se3")   # no scale: depth is metric
    assert a.rmse < 0.01 * max(seq.ground_truth.path_length, 0.1) + 0.005


# --- finish(), keyframes, point cloud, PLY ------------------------------------------------------
def test_finish_covers_every_frame_and_exports_ply(short_seq, tmp_path):
    seq, frames = short_seq
    odo, results, res = _run(seq, frames)
    assert len(res.trajectory) == len(frames) == res.num_frames
    assert np.allclose(res.trajectory.timestamps, [f.timestamp for f in frames])
    assert np.all(np.isfinite(res.trajectory.matrices))
    assert res.placed.all() and not res.not_placed
    assert any(r.is_keyframe for r in results)
    kf_idx, kf_poses = odo.keyframe_poses()
    assert np.array_equal(kf_idx, res.keyframe_indices) and len(kf_idx) >= 3
    # Keyframes have at most three non-keyframes between them (paper's rule) once tracking.
    tracking_kf = [r.index for r in results if r.is_keyframe]
    assert max(np.diff(tracking_kf)) <= 4
    assert len(res.points) > 100 and res.colors.dtype == np.uint8
    assert res.colors.shape == res.points.shape
    path = tmp_path / "map.ply"
    res.save_ply(path)
    pts, cols = read_ply(path)
    assert np.allclose(pts, res.points, atol=1e-5) and np.array_equal(cols, res.colors)
    odo.save_ply(tmp_path / "map2.ply")
    assert read_ply(tmp_path / "map2.ply")[0].shape == res.points.shape
    res.write_trajectory(tmp_path / "traj.txt")
    assert len((tmp_path / "traj.txt").read_text().strip().splitlines()) >= len(frames)
    # Early frames were bootstrapping: their final poses come from the map afterwards.
    assert results[0].status == "initialising"
    with pytest.raises(ValueError):
        write_ply(tmp_path / "bad.ply", np.zeros((3, 3)), np.zeros((2, 3)))


# --- bad input ----------------------------------------------------------------------------------
@pytest.fixture()
def tracking_odo(short_seq):
    seq, frames = short_seq
    odo = Odometry(camera=seq.camera)
    for f in frames[:30]:
        odo.track(f.image, f.timestamp)
    assert odo.status == "tracking"
    return odo, seq, frames


def _continues(odo, frames, start):
    out = [odo.track(f.image, f.timestamp) for f in frames[start:]]
    _assert_finite_results(out)
    assert all(r.placed for r in out[-5:]), [r.status for r in out]
    return out


def test_frame_of_another_size_is_rejected(tracking_odo):
    odo, seq, frames = tracking_odo
    with pytest.raises(ValueError, match="320x240"):
        odo.track(frames[30].image[:200, :300], frames[30].timestamp)
    _continues(odo, frames, 31)
    res = odo.finish()
    assert len(res.trajectory) == 45 and not res.placed[30]
    assert "invalid input" in next(r.reason for r in res.not_placed if r.index == 30)


def test_grey_frame_after_colour_and_the_reverse(short_seq):
    import cv2

    seq, frames = short_seq
    odo = Odometry(camera=seq.camera)
    for f in frames[:30]:
        odo.track(f.image, f.timestamp)
    with pytest.warns(UserWarning, match="grey"):
        r = odo.track(cv2.cvtColor(frames[30].image, cv2.COLOR_RGB2GRAY), frames[30].timestamp)
    assert r.placed
    _continues(odo, frames, 31)
    odo2 = Odometry(camera=seq.camera)
    for f in frames[:30]:
        odo2.track(cv2.cvtColor(f.image, cv2.COLOR_RGB2GRAY), f.timestamp)
    with pytest.warns(UserWarning, match="colour"):
        odo2.track(frames[30].image, frames[30].timestamp)
    _continues(odo2, frames, 31)


@pytest.mark.parametrize("value", [0, 255])
def test_all_black_or_white_frame(tracking_odo, value):
    odo, seq, frames = tracking_odo
    img = np.full_like(frames[30].image, value)
    r = odo.track(img, frames[30].timestamp)
    assert r.status == "lost" and not r.placed and np.all(np.isfinite(r.pose))
    assert "featureless" in r.message
    out = _continues(odo, frames, 31)
    assert out[0].placed, "the frame after a black frame is tracked from the last good one"
    res = odo.finish()
    assert odo.finish().stats["reinitialisations"] == 0
    assert [fr.index for fr in res.not_placed] == [30]
    a = ate(seq.ground_truth, res.trajectory, align="sim3")
    assert a.rmse < 0.02 * seq.ground_truth.path_length + 0.005


def test_depth_full_of_nan(tracking_odo):
    odo, seq, frames = tracking_odo
    d = np.full(frames[30].image.shape[:2], np.nan, np.float32)
    r = odo.track(frames[30].image, frames[30].timestamp, depth=d)
    assert r.placed
    with pytest.raises(ValueError, match="shape"):
        odo.track(frames[31].image, frames[31].timestamp, depth=d[:10])
    _continues(odo, frames, 32)


def test_decreasing_and_duplicate_timestamps(tracking_odo):
    odo, seq, frames = tracking_odo
    t = frames[29].timestamp
    with pytest.raises(ValueError, match="duplicate"):
        odo.track(frames[30].image, t)
    with pytest.raises(ValueError, match="decreasing"):
        odo.track(frames[30].image, t - 1.0)
    with pytest.raises(ValueError, match="finite"):
        odo.track(frames[30].image, float("nan"))
    with pytest.raises(TypeError):
        odo.track(frames[30].image, "now")
    _continues(odo, frames, 30)
    res = odo.finish()
    assert len(res.trajectory) == 45 and res.placed.all()
    assert len(res.rejected) == 4 and "duplicate" in res.rejected[0].reason


@pytest.mark.parametrize("camera", [
    [0.0, 100.0, 50.0, 50.0], [100.0, -1.0, 50.0, 50.0], [np.nan, 100.0, 50.0, 50.0],
    np.array([[0.0, 0, 50], [0, 100, 50], [0, 0, 1]]),
])
def test_intrinsics_must_be_positive(camera):
    with pytest.raises(ValueError):
        Odometry(camera=camera)
    with pytest.raises(ValueError):
        Camera((-5.0, 5.0, 1.0, 1.0), 10, 10)


def test_missing_camera_and_malformed_images(short_seq):
    seq, frames = short_seq
    with pytest.raises(ValueError, match="camera"):
        Odometry().track(frames[0].image)
    odo = Odometry(camera=list(seq.camera.intrinsics))      # size from the first frame
    odo.track(frames[0].image, frames[0].timestamp)
    for bad in (np.zeros((240, 320, 2), np.uint8), np.zeros((240, 320), np.int32),
                frames[1].image.astype(np.float64) * np.nan, "image"):
        with pytest.raises((ValueError, TypeError)):
            odo.track(bad)
    r = odo.track(frames[2].image.astype(np.float32) / 255.0)   # float in [0, 1] accepted
    assert r.status == "initialising"


# --- tracking loss and recovery -----------------------------------------------------------------
def test_tracking_loss_reinitialises_and_the_trajectory_continues(slow_seq):
    seq, frames = slow_seq
    other = make_sequence(seed=11, num_frames=50, width=320, height=240, motion="slow",
                          scene="boxes", noise=1.0)
    # 35 frames of one scene, then the camera "teleports" into another scene.
    stream = [(f.image, f.timestamp) for f in frames[:35]]
    t0 = frames[34].timestamp
    stream += [(other[i].image, t0 + (i + 1) / 30) for i in range(50)]
    odo = Odometry(camera=seq.camera)
    results = [odo.track(img, ts) for img, ts in stream]
    _assert_finite_results(results)
    statuses = [r.status for r in results]
    assert "lost" in statuses[35:] and "recovered" in statuses[35:]
    assert statuses[-1] == "tracking"
    res = odo.finish()
    assert res.stats["reinitialisations"] >= 1
    assert len(res.trajectory) == 85 and np.all(np.isfinite(res.trajectory.matrices))
    lost = [fr.index for fr in res.not_placed]
    assert all(35 <= i < 85 for i in lost)
    assert res.placed[:35].all() and res.placed[-10:].all()


# --- command line ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tum_folder(tmp_path_factory):
    seq = make_sequence(seed=3, num_frames=40, width=320, height=240, motion="slow",
                        scene="boxes", noise=1.0)
    root = tmp_path_factory.mktemp("seq") / "synthetic"
    seq.write_tum(root)
    return root


def test_cli_run_writes_trajectory_and_prints_ate(tum_folder, tmp_path, capsys):
    from mambavo.cli import main

    out = tmp_path / "traj.txt"
    rc = main(["run", str(tum_folder), "--out", str(out), "--quiet", "--plot",
               str(tmp_path / "p.png"), "--save-map", str(tmp_path / "map")])
    text = capsys.readouterr().out
    assert rc == 0
    assert "ATE (Sim(3)" in text and "RPE" in text
    assert len([l for l in out.read_text().splitlines() if not l.startswith("#")]) == 40
    assert (tmp_path / "p.png").stat().st_size > 0
    assert (tmp_path / "map" / "points.ply").is_file()
    rc = main(["run", str(tum_folder), "--out", str(tmp_path / "k.txt"), "--format",
               "kitti", "--quiet", "--stride", "2", "--max-frames", "15"])
    assert rc == 0
    assert len((tmp_path / "k.txt").read_text().splitlines()) == 15
    rc = main(["run", str(tum_folder), "--out", str(tmp_path / "l.txt"), "--quiet",
               "--loop-closure", "--save-map", str(tmp_path / "lmap")])
    assert rc == 0
    from mambavo.loop import load_map

    saved = load_map(tmp_path / "lmap" / "loop_map")
    assert len(saved.keyframes) >= 5        # every keyframe of the run went to the closer


def test_cli_run_skips_an_unreadable_image(tum_folder, tmp_path, capsys):
    import shutil

    from mambavo.cli import main

    root = tmp_path / "broken"
    shutil.copytree(tum_folder, root)
    images = sorted((root / "rgb").iterdir())
    bad = images[20]
    bad.write_bytes(bad.read_bytes()[:500])             # truncated PNG
    (images[25]).write_bytes(b"not an image")            # garbage
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(["run", str(root), "--out", str(tmp_path / "t.txt"), "--quiet"])
    cap = capsys.readouterr()
    assert rc == 0
    assert bad.name in cap.err and images[25].name in cap.err
    assert "not placed: frame 20" in cap.out and "not placed: frame 25" in cap.out
    lines = [l for l in (tmp_path / "t.txt").read_text().splitlines() if not l.startswith("#")]
    assert len(lines) == 40


def test_cli_errors(tmp_path, capsys):
    from mambavo.cli import main

    assert main(["run", str(tmp_path / "nope"), "--quiet"]) == 1
    assert "no such file" in capsys.readouterr().err
    (tmp_path / "notes.txt").write_text("hello")
    assert main(["run", str(tmp_path / "notes.txt"), "--quiet"]) == 1
    assert "not a sequence" in capsys.readouterr().err
    assert main(["run", str(tmp_path), "--quiet", "--stride", "0"]) != 0


def test_cli_demo(tmp_path, capsys):
    from mambavo.cli import main

    rc = main(["demo", "--quiet", "--frames", "60", "--out-dir", str(tmp_path)])
    text = capsys.readouterr().out
    assert rc == 0 and "ATE (Sim(3)" in text
    assert (tmp_path / "demo_trajectory.txt").is_file() and (tmp_path / "demo.png").is_file()
