"""KLT tracking accuracy against ground truth on a synthetic sequence: chained
frame-to-frame Lucas-Kanade drifts with the track's age; the affine anchor refinement
(``frontend.anchor_warp='affine'``) does not."""

import numpy as np
import pytest

from mambavo.config import Config
from mambavo.data.synthetic import make_sequence
from mambavo.frontends import make_matcher
from mambavo.frontends.base import MotionHint
from mambavo.vo_geometry import invert, project


@pytest.fixture(scope="module")
def turning_seq():
    # The rotation-heavy walk at TUM fr1/360's rates: the patches turn and shear.
    seq = make_sequence(seed=1, num_frames=40, width=320, height=240, motion="rotation",
                        scene="boxes", noise=1.0, rates=(0.21, 0.73, 0.3))
    return seq, [seq[i] for i in range(len(seq))]


def _errors_by_age(seq, frames, **overrides):
    """Median error (px) of the tracks' observations against the ground-truth projection
    of their first pixel, by age (frames since detection); a keyframe every 3 frames."""
    import cv2

    K = np.asarray(seq.camera.intrinsics)
    T_wc = seq.ground_truth.matrices
    kx = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
    m = make_matcher(Config.from_preset("default", **overrides).frontend)
    world, born, rows = {}, {}, []
    for j, f in enumerate(frames):
        gray = cv2.cvtColor(f.image, cv2.COLOR_RGB2GRAY)
        hint = None
        if j > 0:
            R = invert(T_wc[j])[:3, :3] @ T_wc[j - 1][:3, :3]
            hint = MotionHint(homography=kx @ R @ np.linalg.inv(kx))
        obs = m.track(gray, hint)
        m.accept()
        known = [k for k, i in enumerate(obs.ids.tolist()) if i in world]
        if known:
            X = np.array([world[i] for i in obs.ids[known].tolist()])
            uv, z = project(invert(T_wc[j]), X, K)
            # Visible and not occluded: the rendered depth agrees with the point's.
            px = np.clip(np.rint(uv).astype(int), 0, [gray.shape[1] - 1, gray.shape[0] - 1])
            vis = (z > 0) & (np.abs(f.depth[px[:, 1], px[:, 0]] - z) < 0.02 * z)
            for k, e, v in zip(known, np.linalg.norm(obs.uv[known] - uv, axis=1), vis):
                if v:
                    rows.append((j - born[int(obs.ids[k])], e))
        if j % 3 == 0:
            new = m.make_keyframe()
            px = np.rint(new.uv).astype(int)
            z = f.depth[px[:, 1], px[:, 0]]
            Xw = seq.camera.unproject(new.uv, z) @ T_wc[j][:3, :3].T + T_wc[j][:3, 3]
            for i, x, zz in zip(new.ids.tolist(), Xw, z):
                if np.isfinite(zz) and zz > 0:
                    world[i], born[i] = x, j
    r = np.array(rows)
    return {a: float(np.median(r[r[:, 0] == a, 1])) for a in (1, 12, 20)
            if np.any(r[:, 0] == a)}, len(r)


def test_chained_klt_drifts_and_the_affine_anchor_refinement_does_not(turning_seq):
    chained, n_chained = _errors_by_age(*turning_seq)
    affine, n_affine = _errors_by_age(*turning_seq, frontend__anchor_refine=True,
                                      frontend__anchor_warp="affine")
    # Measured: chained 0.37 / 2.5 / 2.4 px at ages 1 / 12 / 20, affine 0.33 / 0.43 / 0.63
    # (the translational anchor refinement: 0.26 / 0.96 / 1.29, keeping 38 % of the
    # observations).
    assert chained[12] > 1.2 and chained[20] > 1.2
    assert affine[12] < 0.7 and affine[20] < 0.9
    assert affine[20] < 0.5 * chained[20]
    # It keeps the tracks (a disagreement keeps the chained estimate, not drops it):
    # measured 90 % of the chained run's observations.
    assert n_affine > 0.8 * n_chained


def test_anchor_warp_config_is_validated():
    with pytest.raises(ValueError, match="anchor_warp"):
        Config.from_preset("default", frontend__anchor_warp="perspective")
    with pytest.raises(ValueError, match="anchor_neighbours"):
        Config.from_preset("default", frontend__anchor_neighbours=2)
    with pytest.raises(ValueError, match="anchor_tolerance_px"):
        Config.from_preset("default", frontend__anchor_tolerance_px=0)


def test_rust_anchor_refinement_recovers_a_shifted_patch_and_validates_its_input():
    from mambavo import _core

    rng = np.random.default_rng(0)
    import cv2

    base = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160)).astype(np.float32), (0, 0), 2.0)
    img = np.clip((base - base.mean()) * 3 + 128, 0, 255).astype(np.uint8)
    shift = np.array([2.3, -1.6])
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    # The current image: shifted, darker and lower in contrast (exposure).
    cur = cv2.warpAffine((0.6 * img + 30).astype(np.uint8), M, (160, 120),
                         flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    anchor_uv = np.array([[50.0, 40.0], [80.0, 60.0], [110.0, 70.0], [60.0, 80.0],
                          [90.0, 35.0], [120.0, 50.0]])
    truth = anchor_uv + shift
    guess = truth + np.array([1.1, -0.8])     # a drifted chained estimate
    idx = np.zeros(len(anchor_uv), np.int64)
    uv, ok = _core._klt_refine_affine([img], cur, idx, anchor_uv, guess)
    assert ok.all()
    assert np.abs(uv - truth).max() < 0.05, uv - truth
    with pytest.raises(TypeError, match="current"):
        _core._klt_refine_affine([img], cur.astype(np.float32), idx, anchor_uv, guess)
    with pytest.raises(ValueError, match="anchors\\[0\\]"):
        _core._klt_refine_affine([img[:, :100].copy()], cur, idx, anchor_uv, guess)
    with pytest.raises(ValueError, match="anchor_of"):
        _core._klt_refine_affine([img], cur, idx + 1, anchor_uv, guess)
    with pytest.raises(ValueError, match="guess"):
        _core._klt_refine_affine([img], cur, idx, anchor_uv, guess[:3])
    with pytest.raises(ValueError, match="win"):
        _core._klt_refine_affine([img], cur, idx, anchor_uv, guess, win=20)
    with pytest.raises(ValueError, match="finite"):
        bad = guess.copy()
        bad[0, 0] = np.nan
        _core._klt_refine_affine([img], cur, idx, anchor_uv, bad)
