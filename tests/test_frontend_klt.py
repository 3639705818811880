"""KLT tracking accuracy against ground truth on a synthetic sequence: chained
frame-to-frame Lucas-Kanade drifts with the track's age; the affine anchor refinement
(``frontend.anchor_warp='affine'``) does not."""

import numpy as np
import pytest

from mambavo.config import Config
from mambavo.data.synthetic import make_sequence
from mambavo.frontends import make_matcher
from mambavo.frontends.base import MotionHint, Observations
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


def test_anchor_rotations_are_the_rotation_homographies_of_each_anchor():
    from mambavo.frontends.klt import KLTMatcher
    import cv2

    from mambavo.vo_geometry import apply_homography, rotation_homography

    K = np.array([300.0, 310.0, 160.0, 120.0])
    m = KLTMatcher(Config.from_preset("default", frontend__anchor_refine=True,
                                      frontend__anchor_warp="affine",
                                      frontend__anchor_rotation=True).frontend)
    rng = np.random.default_rng(3)
    rotations = [cv2.Rodrigues(np.array([0.05, 0.6, -0.1]))[0], np.eye(3)]
    anchor_uv, uv, anchor_of = [], [], []
    for a, R in enumerate(rotations):
        src = rng.uniform([40, 40], [280, 200], (60, 2))
        dst = apply_homography(rotation_homography(R, K), src) + rng.normal(0, 0.2, (60, 2))
        dst[:6] += 25.0                                   # wrong tracks: left out
        anchor_uv.append(src), uv.append(dst), anchor_of.append(np.full(60, a))
    anchor_uv.append(rng.uniform(50, 150, (5, 2)))       # too few tracks: the identity
    uv.append(anchor_uv[-1] + 3.0), anchor_of.append(np.full(5, 2))
    base = cv2.GaussianBlur(rng.uniform(0, 255, (240, 320)).astype(np.float32), (0, 0), 2.0)
    img = np.clip((base - base.mean()) * 3 + 128, 0, 255).astype(np.uint8)
    m.track(img)
    m.accept()
    m.make_keyframe()
    with pytest.raises(ValueError, match="set_intrinsics"):
        m.track(img)
    m.set_intrinsics(K)
    H = m._anchor_rotations(np.concatenate(anchor_of), np.concatenate(anchor_uv),
                            np.concatenate(uv), 3)
    assert H.shape == (3, 3, 3)
    for a, R in enumerate(rotations):
        want = rotation_homography(R.T, K)                # current pixels -> anchor pixels
        probe = np.array([[60.0, 50.0], [250.0, 190.0], [160.0, 120.0]])
        err = np.abs(apply_homography(H[a], probe) - apply_homography(want, probe)).max()
        assert err < 0.3, err            # 0.2 px noise on 54 tracks: measured 0.14
    np.testing.assert_array_equal(H[2], np.eye(3))
    with pytest.raises(ValueError, match="K must be"):
        m.set_intrinsics([300.0, -1.0, 160.0, 120.0])


def test_anchored_observations_carry_their_appearance_residual(turning_seq):
    """Relative to the frame's median: ~1 for a typical track, 0 for a new detection
    (its own anchor); the final BA leaves tracks far above it out."""
    import cv2

    _, frames = turning_seq
    gray = [cv2.cvtColor(f.image, cv2.COLOR_RGB2GRAY) for f in frames[:6]]
    m = make_matcher(Config.from_preset("anchored").frontend)
    m.track(gray[0])
    m.accept()
    new = m.make_keyframe()
    assert new.appearance is not None and np.all(new.appearance == 0)
    for g in gray[1:]:
        obs = m.track(g)
        m.accept()
    app = obs.appearance
    assert app is not None and app.shape == (len(obs),)
    measured = app[np.isfinite(app)]
    assert len(measured) > 0.9 * len(obs)
    assert np.median(measured) == pytest.approx(1.0, abs=0.05)
    assert np.all(measured >= 0) and np.percentile(measured, 90) < 5
    # Without the anchor refinement there is no measure.
    plain = make_matcher(Config.from_preset("default").frontend)
    plain.track(gray[0])
    plain.accept()
    assert plain.make_keyframe().appearance is None
    assert plain.track(gray[1]).appearance is None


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
    uv, ok, zncc, resid = _core._klt_refine_affine([img], cur, idx, anchor_uv, guess)
    assert ok.all()
    assert np.abs(uv - truth).max() < 0.05, uv - truth
    # Gain and offset do not count: the windows correlate, and what is left is the
    # 8-bit rounding and interpolation (grey levels).
    assert zncc.shape == (6,) and np.all(zncc > 0.99), zncc
    assert np.all(resid < 2.0), resid
    # Rows that fail (here: every patch is "flat" for this gradient floor) have none.
    _, ok_f, zncc_f, resid_f = _core._klt_refine_affine([img], cur, idx, anchor_uv, guess,
                                                        min_eig=1e9)
    assert not ok_f.any() and np.all(np.isnan(zncc_f)) and np.all(np.isnan(resid_f))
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
    # The identity homography changes nothing; bad homographies are errors.
    uv_h, ok_h, _, _ = _core._klt_refine_affine([img], cur, idx, anchor_uv, guess,
                                          homographies=np.eye(3)[None])
    assert ok_h.all() and np.abs(uv_h - uv).max() < 1e-6
    with pytest.raises(ValueError, match="homographies"):
        _core._klt_refine_affine([img], cur, idx, anchor_uv, guess,
                                 homographies=np.tile(np.eye(3), (2, 1, 1)))
    with pytest.raises(ValueError, match="homographies"):
        _core._klt_refine_affine([img], cur, idx, anchor_uv, guess,
                                 homographies=np.zeros((1, 3, 2)))
    with pytest.raises(ValueError, match="homographies"):
        _core._klt_refine_affine([img], cur, idx, anchor_uv, guess,
                                 homographies=np.full((1, 3, 3), np.nan))


# --- structure-tensor information (frontend.structure_ratio) -------------------------------
def _edge_image(angle_deg: float, size: int = 81) -> np.ndarray:
    """A blurred straight step edge through the centre; its normal at ``angle_deg``."""
    import cv2

    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64) - size // 2
    a = np.radians(angle_deg)
    img = np.where(np.cos(a) * xx + np.sin(a) * yy > 0, 200.0, 40.0)
    return cv2.GaussianBlur(img.astype(np.uint8), (0, 0), 1.0)


@pytest.mark.parametrize("angle", [0.0, 30.0, 90.0, 135.0])
def test_structure_information_is_sure_across_an_edge_and_unsure_along_it(angle):
    from mambavo.frontends.base import structure_information

    img = _edge_image(angle)
    (ixx, iyy, ixy), = structure_information(img, np.array([[40.0, 40.0]]), 21, 4.0)
    info = np.array([[ixx, ixy], [ixy, iyy]])
    a = np.radians(angle)
    normal, along = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
    assert normal @ info @ normal > 0.99
    assert 0.01 - 1e-9 <= along @ info @ along < 0.05   # 0.01: the floor
    assert np.linalg.det(info) > 0


def test_structure_information_of_corners_and_flat_patches_is_isotropic():
    from mambavo.frontends.base import structure_information

    board = np.kron((np.indices((8, 8)).sum(axis=0) % 2) * 160 + 40,
                    np.ones((10, 10))).astype(np.uint8)
    flat = np.full((80, 80), 90, np.uint8)
    uv = np.array([[40.0, 40.0]])
    assert np.allclose(structure_information(board, uv, 21, 4.0), [[1.0, 1.0, 0.0]], atol=1e-6)
    assert np.allclose(structure_information(flat, uv, 21, 4.0), [[1.0, 1.0, 0.0]])
    # A larger ratio keeps more of the weak axis (a rasterised slanted edge has some).
    along = np.array([-np.sin(np.radians(10.0)), np.cos(np.radians(10.0))])
    weak = []
    for ratio in (4.0, 40.0):
        (ixx, iyy, ixy), = structure_information(_edge_image(10.0), uv, 21, ratio)
        weak.append(along @ np.array([[ixx, ixy], [ixy, iyy]]) @ along)
    assert weak[1] > 5 * weak[0]


def test_klt_observations_carry_the_structure_information():
    seq = make_sequence(seed=0, num_frames=3, width=160, height=120, motion="slow",
                        scene="boxes", noise=1.0)
    import cv2

    grays = [cv2.cvtColor(seq[i].image, cv2.COLOR_RGB2GRAY) for i in range(3)]
    iso = make_matcher(Config.from_preset("default").frontend)
    aniso = make_matcher(Config.from_preset("default", frontend__structure_ratio=4.0).frontend)
    for m in (iso, aniso):
        m.track(grays[0])
        m.accept()
        new = m.make_keyframe()
        obs = m.track(grays[1])
        assert len(obs) > 20
        if m is iso:
            assert new.information is None and obs.information is None
        else:
            assert new.information.shape == (len(new), 3)
            assert obs.information.shape == (len(obs), 3)
            det = obs.information[:, 0] * obs.information[:, 1] - obs.information[:, 2] ** 2
            assert np.all(det > 0) and np.any(obs.information[:, 1] < 0.5)
            both = Observations.concat(obs, new.subset(np.arange(len(new)) < 5))
            assert both.information.shape == (len(obs) + 5, 3)
    with pytest.raises(ValueError, match="information"):
        Observations(np.zeros(2, np.int64), np.zeros((2, 2)), np.ones(2), np.zeros((3, 3)))


def test_structure_tensor_is_the_mean_squared_gradient_over_the_window():
    from mambavo.frontends.base import structure_tensor

    x = np.arange(80, dtype=np.float32)
    ramp = np.tile(2.0 * x, (60, 1))                 # dI/dx = 2, dI/dy = 0
    np.testing.assert_allclose(structure_tensor(ramp, np.array([[40.0, 30.0]]), 21),
                               [[4.0, 0.0, 0.0]], atol=1e-4)
    np.testing.assert_allclose(structure_tensor(ramp.T.copy(), np.array([[30.0, 40.0]]), 21),
                               [[0.0, 4.0, 0.0]], atol=1e-4)
    diag = np.add.outer(2.0 * np.arange(60, dtype=np.float32), 2.0 * x)   # I = 2x + 2y
    np.testing.assert_allclose(structure_tensor(diag, np.array([[40.0, 30.0]]), 21),
                               [[4.0, 4.0, 4.0]], atol=1e-4)
    assert structure_tensor(ramp, np.zeros((0, 2)), 21).shape == (0, 3)


def test_klt_observations_carry_their_structure_tensor_when_asked(turning_seq):
    import cv2

    _, frames = turning_seq
    gray = [cv2.cvtColor(f.image, cv2.COLOR_RGB2GRAY) for f in frames[:3]]
    m = make_matcher(Config.from_preset("anchored", frontend__structure_tensor=True).frontend)
    m.track(gray[0])
    m.accept()
    new = m.make_keyframe()
    obs = m.track(gray[1])
    for o in (new, obs):
        assert o.structure is not None and o.structure.shape == (len(o), 3)
        assert np.all(np.isfinite(o.structure)) and np.all(o.structure[:, :2] > 0)
        # positive semi-definite
        assert np.all(o.structure[:, 0] * o.structure[:, 1] >= o.structure[:, 2] ** 2 - 1e-6)
    plain = make_matcher(Config.from_preset("anchored").frontend)
    plain.track(gray[0])
    plain.accept()
    assert plain.make_keyframe().structure is None
    with pytest.raises(ValueError, match="structure_tensor"):
        Config.from_preset("anchored", frontend__structure_tensor=1)


def test_klt_tracks_do_not_depend_on_opencv_s_ipp_kernels(turning_seq):
    """IPP picks its code by instruction set; cv2.cornerSubPix's IPP path differs from
    OpenCV's own by up to 3e-5 px, which on fast turns grew into other trajectories on
    another CPU. The front end runs it without IPP (``corner_subpixel``): its tracks are
    bit for bit the same with IPP on or off, and the caller's setting is kept."""
    import cv2

    from mambavo.frontends.base import corner_subpixel

    seq, frames = turning_seq
    grays = [cv2.cvtColor(f.image, cv2.COLOR_RGB2GRAY) for f in frames[:12]]
    pts = cv2.goodFeaturesToTrack(grays[0], 300, 0.01, 8).astype(np.float32)
    before = cv2.ipp.useIPP()
    runs = []
    try:
        for ipp in (True, False):
            cv2.ipp.setUseIPP(ipp)
            # Without the wrapper IPP shows (this box: 3e-5 px on some corners); where the
            # build has no IPP both runs are OpenCV's own and equal.
            plain = cv2.cornerSubPix(grays[0], pts.copy(), (3, 3), (-1, -1),
                                     (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.03))
            wrapped = corner_subpixel(grays[0], pts.copy())
            assert cv2.ipp.useIPP() == ipp                # the setting is restored
            m = make_matcher(Config.from_preset("anchored_ba").frontend)
            obs = []
            for j, g in enumerate(grays):
                obs.append(m.track(g, None))
                m.accept()
                if j % 3 == 0:
                    m.make_keyframe()
            runs.append((plain, wrapped, obs))
    finally:
        cv2.ipp.setUseIPP(before)
    (_, w_on, obs_on), (p_off, w_off, obs_off) = runs
    np.testing.assert_array_equal(w_on, w_off)
    np.testing.assert_array_equal(w_off, p_off)
    assert sum(len(o.ids) for o in obs_on) > 500
    for a, b in zip(obs_on, obs_off):
        np.testing.assert_array_equal(a.ids, b.ids)
        np.testing.assert_array_equal(a.uv, b.uv)
