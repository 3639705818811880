"""Place recognition and verification on synthetic sequences: the revisit is found, nothing else."""

from __future__ import annotations

import numpy as np
import pytest

from mambavo.loop import LoopDetector, VerifyConfig, default_vocabulary, make_keyframe, verify_loop
from mambavo.loop.scenario import loop_scenario

STEP_DEG = 8.0


def keyframes(sc):
    voc = default_vocabulary()
    out = []
    for k in range(len(sc)):
        img, depth = sc.render(k)
        out.append(make_keyframe(k, float(sc.timestamps[k]), img, sc.matrices[k], sc.intrinsics, voc, depth_map=depth))
    return out


def view_angle_deg(sc, i, j):
    """Angle between the optical axes of keyframes i and j."""
    zi, zj = sc.matrices[i][:3, 2], sc.matrices[j][:3, 2]
    return float(np.degrees(np.arccos(np.clip(zi @ zj, -1, 1))))


@pytest.fixture(scope="module")
def loop_kfs():
    sc = loop_scenario(1.3, STEP_DEG)
    return sc, keyframes(sc)


@pytest.fixture(scope="module")
def open_kfs():
    sc = loop_scenario(0.75, STEP_DEG)
    return sc, keyframes(sc)


def run_detector(kfs, **kw):
    det = LoopDetector(default_vocabulary(), **kw)
    return [det.detect(kf.index, kf.timestamp, kf.bow) for kf in kfs]


def test_revisit_is_found_and_only_true_loops_are_accepted(loop_kfs):
    sc, kfs = loop_kfs
    results = run_detector(kfs)
    accepted = [c for r in results for c in r.accepted]
    lap = int(round(360 / STEP_DEG))  # keyframe 45 is back at the start
    assert len(accepted) >= 8
    first = min(c.query_key for c in accepted)
    assert lap - 3 <= first <= lap + 3
    for c in accepted:
        # a true loop: the views overlap (FOV 70°) and the camera positions are close
        assert view_angle_deg(sc, c.query_key, c.match_key) < 35.0
        d = np.linalg.norm(sc.matrices[c.query_key][:3, 3] - sc.matrices[c.match_key][:3, 3])
        assert d < 0.5
        assert c.query_key - c.match_key >= 15
    # Every revisiting keyframe from the third consecutive sighting on finds its place.
    found = {c.query_key for c in accepted}
    assert len(found & set(range(lap + 2, len(sc)))) >= 0.8 * (len(sc) - lap - 2)


def test_no_revisit_gives_no_loop(open_kfs):
    _, kfs = open_kfs
    results = run_detector(kfs)
    assert sum(len(r.accepted) for r in results) == 0


def test_verification_rejects_every_false_candidate(open_kfs, loop_kfs):
    """With the appearance filters switched off (every old keyframe is a candidate), the
    geometric check alone must reject all false pairs and accept true ones."""
    for sc, kfs in (open_kfs, loop_kfs):
        results = run_detector(kfs, min_normalized_score=0.0, consistency=1, max_candidates=3, min_score=0.0)
        n_false = n_true_ok = n_true = 0
        for r in results:
            for c in r.candidates:
                res = verify_loop(kfs[c.query_key], kfs[c.match_key], sc.intrinsics)
                true = view_angle_deg(sc, c.query_key, c.match_key) < 30.0
                if true:
                    n_true += 1
                    n_true_ok += res.success
                else:
                    n_false += 1
                    assert not res.success, (c, res.status, res.num_inliers)
        assert n_false > 20
        if sc.matrices.shape[0] > 50:
            assert n_true >= 10 and n_true_ok >= 0.8 * n_true


def test_verification_recovers_known_sim3(loop_kfs):
    sc, _ = loop_kfs
    voc = default_vocabulary()
    q, c = 47, 2  # a revisit: second lap, 12 cm wider and 8 cm higher
    s_q, s_c = 1.3, 0.8  # the two keyframes' map scales (monocular scale drift)
    img_q, d_q = sc.render(q)
    img_c, d_c = sc.render(c)
    kq = make_keyframe(q, 0.0, img_q, sc.matrices[q], sc.intrinsics, voc, depth_map=d_q * s_q)
    kc = make_keyframe(c, 0.0, img_c, sc.matrices[c], sc.intrinsics, voc, depth_map=d_c * s_c)
    res = verify_loop(kq, kc, sc.intrinsics)
    assert res.success and res.num_inliers >= 100
    # Truth: X_q = s (R X_c + t) with s = s_q / s_c, R, t from the true relative pose.
    t_qc = np.linalg.inv(sc.matrices[q]) @ sc.matrices[c]
    s_true = s_q / s_c
    from mambavo.eval.transforms import quat_to_matrix

    r_est = quat_to_matrix(res.sim3_qc[3:7])
    ang = np.degrees(np.arccos(np.clip((np.trace(r_est.T @ t_qc[:3, :3]) - 1) / 2, -1, 1)))
    assert ang < 0.3
    assert res.scale == pytest.approx(s_true, rel=0.01)
    assert np.linalg.norm(res.sim3_qc[:3] - s_q * t_qc[:3, 3]) < 0.01 * s_q
    assert res.scale_spread < 0.02


def test_verification_with_tracker_points_only(loop_kfs):
    """No depth map: depths only at the tracker's own keypoints (described with ORB there)."""
    import cv2

    sc, _ = loop_kfs
    voc = default_vocabulary()
    kfs = []
    for k in (47, 2):
        img, depth = sc.render(k)
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        pts = cv2.goodFeaturesToTrack(gray, 400, 0.001, 6).reshape(-1, 2)
        z = depth[np.rint(pts[:, 1]).astype(int), np.rint(pts[:, 0]).astype(int)]
        kfs.append(make_keyframe(k, 0.0, img, sc.matrices[k], sc.intrinsics, voc, points2d=pts, depths=z))
    assert np.isnan(kfs[0].depths[:-400]).all()  # the detected ORB features carry no depth
    res = verify_loop(kfs[0], kfs[1], sc.intrinsics, VerifyConfig(min_inliers=20))
    assert res.success, res.status
    assert res.scale == pytest.approx(1.0, rel=0.02)


def test_verify_bad_input(loop_kfs):
    sc, kfs = loop_kfs
    with pytest.raises(TypeError, match="query"):
        verify_loop("kf", kfs[0], sc.intrinsics)
    with pytest.raises(ValueError, match="intrinsics"):
        verify_loop(kfs[1], kfs[0], [1.0, 2.0])
    with pytest.raises(ValueError, match="intrinsics"):
        verify_loop(kfs[1], kfs[0], [0.0, 1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="min_inliers"):
        VerifyConfig(min_inliers=2)
    with pytest.raises(ValueError, match="depth_map"):
        img, depth = sc.render(0)
        make_keyframe(0, 0.0, img, sc.matrices[0], sc.intrinsics, default_vocabulary(), depth_map=depth[:10])
    with pytest.raises(ValueError, match="points2d"):
        make_keyframe(0, 0.0, img, sc.matrices[0], sc.intrinsics, default_vocabulary(), depths=np.ones(3))
