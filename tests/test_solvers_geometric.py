"""PnP-RANSAC, relative pose and triangulation through the Python API (`mambavo.solvers`)."""

import numpy as np
import pytest

from mambavo.solvers import (
    PnPResult,
    RelativePoseResult,
    TriangulationResult,
    pnp_ransac,
    relative_pose,
    triangulate,
)

K = np.array([500.0, 480.0, 320.0, 240.0])
W, H = 640.0, 480.0


def quat_to_matrix(q):
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotvec_to_matrix(w):
    th = np.linalg.norm(w)
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def matrix_to_quat(r):
    # Shepperd, enough for the test rotations (|angle| < π).
    w = np.sqrt(max(0.0, 1 + np.trace(r))) / 2
    return np.array([(r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w), w])


def pose_vec(r, t):
    return np.concatenate([t, matrix_to_quat(r)])


def bearing(uv):
    return np.column_stack([(uv[:, 0] - K[2]) / K[0], (uv[:, 1] - K[3]) / K[1], np.ones(len(uv))])


def project(p):
    return np.column_stack([K[0] * p[:, 0] / p[:, 2] + K[2], K[1] * p[:, 1] / p[:, 2] + K[3]])


def pnp_problem(rng, n, outliers, sigma):
    r = rotvec_to_matrix(rng.uniform(-1.5, 1.5, 3))
    t = rng.uniform(-2, 2, 3)
    uv = rng.uniform([0, 0], [W, H], (n, 2))
    pc = bearing(uv) * rng.uniform(2, 8, (n, 1))
    world = (pc - t) @ r  # X = Rᵀ (P − t)
    pix = uv + sigma * rng.normal(size=(n, 2))
    no = int(round(outliers * n))
    pix[:no] = rng.uniform([0, 0], [W, H], (no, 2))
    return r, t, world, pix, np.arange(n) >= no


def rotation_angle(a, b):
    c = (np.trace(a.T @ b) - 1) / 2
    return np.arccos(np.clip(c, -1, 1))


# ---------------------------------------------------------------- PnP


def test_pnp_noise_free_is_exact():
    rng = np.random.default_rng(1)
    for n, outliers in [(4, 0.0), (30, 0.0), (200, 0.5)]:
        for seed in range(5):
            r, t, world, pix, inl = pnp_problem(rng, n, outliers, 0.0)
            res = pnp_ransac(world, pix, K, 2.0, seed=seed)
            assert isinstance(res, PnPResult) and res.success, res.status
            assert res.pose_cw.shape == (7,) and res.inliers.shape == (n,) and res.inliers.dtype == bool
            assert np.abs(quat_to_matrix(res.pose_cw[3:]) - r).max() < 1e-9
            assert np.abs(res.pose_cw[:3] - t).max() < 1e-9
            assert np.array_equal(res.inliers, inl)
            assert res.num_inliers == inl.sum() and res.iterations >= 1
            # MSAC: outliers cost τ² each, exact inliers nothing.
            assert abs(res.score - 4.0 * (n - inl.sum())) < 1e-9


def test_pnp_noisy_within_bounds_and_robust_at_50_percent_outliers():
    # N = 200, 50 % outliers, 1 px noise: success (rotation < 1°, camera centre < 10 cm) in
    # ≥ 99 % of 100 seeded trials.
    rng = np.random.default_rng(2)
    ok = 0
    errs = []
    for seed in range(100):
        r, t, world, pix, inl = pnp_problem(rng, 200, 0.5, 1.0)
        res = pnp_ransac(world, pix, K, 4.0, seed=seed)
        if not res.success:
            continue
        rr = quat_to_matrix(res.pose_cw[3:])
        er = rotation_angle(rr, r)
        ec = np.linalg.norm(-rr.T @ res.pose_cw[:3] + r.T @ t)
        errs.append((er, ec))
        ok += er < np.radians(1.0) and ec < 0.1
    assert ok >= 99, ok
    med = np.median(np.array(errs), axis=0)
    assert med[0] < np.radians(0.2) and med[1] < 0.03, med


def test_pnp_is_reproducible_and_accepts_lists_and_float32():
    rng = np.random.default_rng(3)
    _, _, world, pix, _ = pnp_problem(rng, 100, 0.4, 1.0)
    a = pnp_ransac(world, pix, K, seed=7)
    b = pnp_ransac(world.tolist(), pix.astype(np.float32), list(K), seed=7)
    c = pnp_ransac(world, pix, K, seed=7)
    assert np.array_equal(a.pose_cw, c.pose_cw) and np.array_equal(a.inliers, c.inliers)
    assert a.iterations == c.iterations
    assert b.success and np.abs(a.pose_cw - b.pose_cw).max() < 1e-3


def test_pnp_failures_are_statuses():
    rng = np.random.default_rng(4)
    for n in (1, 2, 3):
        _, _, world, pix, _ = pnp_problem(rng, n, 0.0, 0.0)
        res = pnp_ransac(world, pix, K)
        assert res.status == "too_few_points" and not res.success
        assert np.isnan(res.pose_cw).all() and not res.inliers.any()
    for seed in range(3):
        _, _, world, pix, _ = pnp_problem(rng, 200, 1.0, 0.0)
        res = pnp_ransac(world, pix, K, seed=seed)
        assert res.status == "no_consensus" and np.isnan(res.pose_cw).all()
    # Every point on a plane through the camera centre: the pixels are collinear.
    r = rotvec_to_matrix(np.array([0.2, -0.4, 0.3]))
    t = np.array([0.5, -0.2, 1.0])
    z = rng.uniform(2, 8, 100)
    x = rng.uniform(-0.6, 0.6, 100) * z
    pc = np.column_stack([x, 0.2 * x, z])
    world = (pc - t) @ r
    res = pnp_ransac(world, project(pc), K)
    assert res.status == "degenerate" and np.isnan(res.pose_cw).all()


# ---------------------------------------------------------------- two views


def two_view_problem(rng, n, outliers, sigma, baseline):
    r = rotvec_to_matrix(rng.uniform([-0.15, -0.25, -0.1], [0.15, 0.25, 0.1]))
    d = rng.uniform([-1, -0.5, -0.5], [1, 0.5, 0.5])
    t = d / np.linalg.norm(d) * baseline
    p1, uv1, uv2 = [], [], []
    while len(p1) < n:
        uv = rng.uniform([0, 0], [W, H], (n, 2))
        pc = bearing(uv) * rng.uniform(2, 8, (n, 1))
        p2 = pc @ r.T + t
        q = project(p2)
        keep = (p2[:, 2] > 0.1) & (q[:, 0] >= 0) & (q[:, 0] < W) & (q[:, 1] >= 0) & (q[:, 1] < H)
        p1 += list(pc[keep])
        uv1 += list(uv[keep])
        uv2 += list(q[keep])
    p1, uv1, uv2 = np.array(p1[:n]), np.array(uv1[:n]), np.array(uv2[:n])
    e = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ r
    no = int(round(outliers * n))
    for i in range(no):  # true outliers: at least 10 px from their epipolar line
        line = e @ bearing(uv1[i : i + 1])[0]
        while True:
            q = rng.uniform([0, 0], [W, H])
            dist = abs(bearing(q[None])[0] @ line) / np.hypot(line[0] / K[0], line[1] / K[1])
            if dist > 10:
                uv2[i] = q
                break
    uv1 = uv1 + sigma * rng.normal(size=uv1.shape)
    uv2 = uv2 + sigma * rng.normal(size=uv2.shape)
    return r, t, p1, uv1, uv2, np.arange(n) >= no


def test_relative_pose_noise_free_is_exact():
    rng = np.random.default_rng(5)
    for n, outliers in [(30, 0.0), (200, 0.4)]:
        for seed in range(3):
            r, t, p1, uv1, uv2, inl = two_view_problem(rng, n, outliers, 0.0, 0.5)
            res = relative_pose(uv1, uv2, K, seed=seed, min_triangulated=20)
            assert isinstance(res, RelativePoseResult) and res.success, res.status
            assert res.model == "essential" and res.enough_parallax and not res.ambiguous
            assert np.abs(quat_to_matrix(res.pose_21[3:]) - r).max() < 1e-9
            assert np.abs(res.pose_21[:3] - t / np.linalg.norm(t)).max() < 1e-9
            assert np.array_equal(res.inliers, inl)
            tri = res.triangulated
            assert tri.sum() == res.num_triangulated and tri.sum() >= 0.9 * inl.sum()
            assert np.allclose(res.points3d[tri] * np.linalg.norm(t), p1[tri], rtol=1e-7, atol=1e-9)
            assert np.isnan(res.points3d[~tri]).all()


def test_relative_pose_noisy_is_at_least_as_good_as_stated():
    # N = 200, 50 % outliers, 1 px noise: rotation < 1.5°, translation direction < 10° in
    # at least 49 of 50 trials.
    rng = np.random.default_rng(6)
    ok = 0
    for seed in range(50):
        r, t, _, uv1, uv2, _ = two_view_problem(rng, 200, 0.5, 1.0, 0.5)
        res = relative_pose(uv1, uv2, K, threshold_px=3.0, seed=seed)
        if res.success:
            er = rotation_angle(quat_to_matrix(res.pose_21[3:]), r)
            et = np.arccos(np.clip(res.pose_21[:3] @ t / np.linalg.norm(t), -1, 1))
            ok += er < np.radians(1.5) and et < np.radians(10)
    assert ok >= 49, ok


def test_relative_pose_verdicts_and_failures():
    rng = np.random.default_rng(7)
    # Pure rotation and a tiny baseline: never enough parallax.
    for baseline in (0.0, 0.005):
        _, _, _, uv1, uv2, _ = two_view_problem(rng, 200, 0.0, 0.5, baseline)
        res = relative_pose(uv1, uv2, K)
        assert not res.enough_parallax and res.model == "homography"
        if not res.success:
            assert res.status == "degenerate" and np.isnan(res.pose_21).all()
    # Fewer than five points, and all outliers.
    _, _, _, uv1, uv2, _ = two_view_problem(rng, 4, 0.0, 0.0, 0.5)
    assert relative_pose(uv1, uv2, K).status == "too_few_points"
    _, _, _, uv1, uv2, _ = two_view_problem(rng, 200, 1.0, 0.0, 0.5)
    res = relative_pose(uv1, uv2, K)
    assert res.status == "no_consensus" and not res.enough_parallax and np.isnan(res.pose_21).all()


def test_triangulate_is_exact_with_checks():
    rng = np.random.default_rng(8)
    r, t, p1, uv1, uv2, _ = two_view_problem(rng, 50, 0.0, 0.0, 0.5)
    r1 = rotvec_to_matrix(np.array([0.3, 0.1, -0.2]))
    t1 = np.array([1.0, 2.0, -0.5])
    world = (p1 - t1) @ r1
    pose1 = pose_vec(r1, t1)
    pose2 = pose_vec(r @ r1, r @ t1 + t)
    res = triangulate(uv1, uv2, pose1, pose2, K, min_parallax_deg=0.5)
    assert isinstance(res, TriangulationResult)
    assert np.allclose(res.points3d, world, atol=1e-8)
    assert np.allclose(res.depth1, p1[:, 2]) and (res.reprojection_px < 1e-6).all()
    assert np.array_equal(res.valid, res.parallax_deg >= 0.5)
    same = triangulate(uv1, uv1, pose1, pose1, K)
    assert not same.valid.any()


# ---------------------------------------------------------------- bad input

RNG = np.random.default_rng(9)
_, _, WORLD, PIX, _ = pnp_problem(RNG, 20, 0.0, 0.0)
POSE = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
POSE2 = np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])


def nan_at(a, i=0):
    a = np.array(a, dtype=float)
    a.flat[i] = np.nan
    return a


CALLS = {
    "pnp_ransac": (pnp_ransac, dict(points3d=WORLD, points2d=PIX, intrinsics=K)),
    "relative_pose": (relative_pose, dict(points1=PIX, points2=PIX + 1.0, intrinsics=K)),
    "triangulate": (
        triangulate,
        dict(points1=PIX, points2=PIX + 1.0, pose1_cw=POSE, pose2_cw=POSE2, intrinsics=K),
    ),
}

BAD = [
    ("pnp_ransac", "points3d", nan_at(WORLD), ValueError, "finite"),
    ("pnp_ransac", "points3d", np.inf * WORLD, ValueError, "finite"),
    ("pnp_ransac", "points3d", WORLD[:, :2], ValueError, "shape"),
    ("pnp_ransac", "points3d", WORLD[:0], ValueError, "empty"),
    ("pnp_ransac", "points2d", PIX[:19], ValueError, "points2d"),
    ("pnp_ransac", "points2d", PIX.T, ValueError, "shape"),
    ("pnp_ransac", "points2d", "abc", TypeError, "points2d"),
    ("pnp_ransac", "intrinsics", np.array([0.0, 500, 320, 240]), ValueError, "fx"),
    ("pnp_ransac", "intrinsics", np.array([500.0, -1, 320, 240]), ValueError, "fy"),
    ("pnp_ransac", "intrinsics", K[:3], ValueError, "shape"),
    ("pnp_ransac", "intrinsics", nan_at(K, 2), ValueError, "finite"),
    ("pnp_ransac", "threshold_px", 0.0, ValueError, "threshold_px"),
    ("pnp_ransac", "threshold_px", -2.0, ValueError, "threshold_px"),
    ("pnp_ransac", "threshold_px", float("nan"), ValueError, "threshold_px"),
    ("pnp_ransac", "threshold_px", "4", TypeError, "threshold_px"),
    ("pnp_ransac", "confidence", 1.0, ValueError, "confidence"),
    ("pnp_ransac", "max_iterations", 0, ValueError, "max_iterations"),
    ("pnp_ransac", "max_iterations", 10.5, TypeError, "max_iterations"),
    ("pnp_ransac", "min_iterations", 20_000, ValueError, "min_iterations"),
    ("pnp_ransac", "seed", -1, ValueError, "seed"),
    ("relative_pose", "points1", nan_at(PIX, 5), ValueError, "finite"),
    ("relative_pose", "points2", PIX[:10], ValueError, "points2"),
    ("relative_pose", "points2", PIX[:, :1], ValueError, "shape"),
    ("relative_pose", "intrinsics", np.array([500.0, 0, 320, 240]), ValueError, "fy"),
    ("relative_pose", "intrinsics2", np.array([-5.0, 500, 320, 240]), ValueError, "fx"),
    ("relative_pose", "threshold_px", 0.0, ValueError, "threshold_px"),
    ("relative_pose", "homography_ratio", 1.5, ValueError, "homography_ratio"),
    ("relative_pose", "max_reprojection_px", -1.0, ValueError, "max_reprojection_px"),
    ("triangulate", "points2", PIX[:5], ValueError, "points2"),
    ("triangulate", "points1", nan_at(PIX), ValueError, "finite"),
    ("triangulate", "pose1_cw", np.zeros(7), ValueError, "quaternion"),
    ("triangulate", "pose2_cw", POSE2[:6], ValueError, "shape"),
    ("triangulate", "intrinsics", np.array([0.0, 500, 320, 240]), ValueError, "fx"),
    ("triangulate", "max_reprojection_px", 0.0, ValueError, "max_reprojection_px"),
    ("triangulate", "min_parallax_deg", -1.0, ValueError, "min_parallax_deg"),
]


@pytest.mark.parametrize("name", sorted(CALLS))
def test_valid_calls_work(name):
    fn, kwargs = CALLS[name]
    fn(**kwargs)


@pytest.mark.parametrize("name,arg,value,exc,fragment", BAD, ids=[f"{b[0]}-{b[1]}-{i}" for i, b in enumerate(BAD)])
def test_bad_input_raises(name, arg, value, exc, fragment):
    fn, kwargs = CALLS[name]
    with pytest.raises(exc, match=fragment):
        fn(**{**kwargs, arg: value})


def test_core_layer_stays_strict():
    from mambavo import _core

    with pytest.raises(TypeError, match="float64"):
        _core._pnp_ransac(WORLD.astype(np.float32), PIX, K, 4.0, 0.99, 100, 0, None, 0, True)
    with pytest.raises(TypeError):
        _core._pnp_ransac(WORLD.tolist(), PIX, K, 4.0, 0.99, 100, 0, None, 0, True)
    with pytest.raises(ValueError, match="contiguous"):
        _core._relative_pose(PIX, np.repeat(PIX, 2, axis=0)[::2], K, None, 2.0, 0.99, 100, 0, None, 0, True, 0.45, 1.0, 0.5, 50, None)


def test_rotation_flows_separate_rotation_from_parallax():
    # The monocular bootstrap's rotation check (init.rotation_ratio): what image motion is
    # left after compensating the best rotation-only fit, and after compensating a given
    # two-view rotation.
    from mambavo.vo_geometry import project, rotation_flows

    K = np.array([228.5, 228.5, 159.5, 119.5])
    rng = np.random.default_rng(3)
    X = np.c_[rng.uniform(-2, 2, 200), rng.uniform(-1.5, 1.5, 200), rng.uniform(3, 6, 200)]
    uv1, _ = project(np.eye(4), X, K)

    def rot_y(deg):
        a = np.radians(deg)
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    T = np.eye(4)
    T[:3, :3] = rot_y(10.0)
    uv2, _ = project(T, X, K)
    # A pure rotation: both residuals vanish with the true rotation ...
    r, e = rotation_flows(uv1, uv2, T[:3, :3], K)
    assert r < 1e-9 and e < 1e-9
    # ... and a rotation 3 degrees off leaves ~ f * 3 deg = 12 px.
    r, e = rotation_flows(uv1, uv2, rot_y(13.0), K)
    assert r < 1e-9 and 10.0 < e < 14.0
    # A real baseline: 0.3 m sideways at 3-6 m. The true rotation leaves the whole parallax
    # (f b / z: 11-23 px); a rotation-only fit absorbs most of it (the rotation-translation
    # coupling of a shallow scene) and leaves ~3 px. So a right motion over a shallow
    # scene trips the bootstrap check too: why it is capped (init.rotation_refusals) and
    # off by default.
    T[:3, 3] = [0.3, 0.0, 0.0]
    uv2, _ = project(T, X, K)
    r, e = rotation_flows(uv1, uv2, T[:3, :3], K)
    assert 2.0 < r < 5.0 and 11.0 < e < 23.0
    # Forward motion cannot be absorbed by a rotation: both see the radial flow.
    T[:3, 3] = [0.0, 0.0, 0.3]
    uv2, _ = project(T, X, K)
    r, e = rotation_flows(uv1, uv2, T[:3, :3], K)
    assert r > 0.5 * e > 1.0


def _turned_view(K, seed, n, rvec):
    """Points 2-6 m ahead, their pixels, and a camera turned by ``rvec`` (Rodrigues): X,
    uv1, T (world to turned camera), uv2."""
    import cv2

    from mambavo.vo_geometry import project

    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(2, 6, n)]
    uv1, _ = project(np.eye(4), X, K)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64))[0]
    return X, uv1, T, project(T, X, K)[0]


def test_rotation_only_fit_recovers_a_pure_rotation():
    # The backward placement's fallback for a frame that sees too few points: its rotation
    # from a rotation-only fit to the next frame's tracks.
    from mambavo.eval.transforms import rotation_angle
    from mambavo.vo_geometry import project, rotation_only_fit

    K = np.array([228.5, 228.5, 159.5, 119.5])
    X, uv1, T, uv2 = _turned_view(K, 5, 150, [0.02, -0.03, 0.01])
    R = rotation_only_fit(uv1, uv2, K)
    assert rotation_angle(R @ T[:3, :3].T) < 1e-9
    # A frame's worth of sideways translation (7 mm at 2-6 m) biases it by about t / z
    # (0.1 deg): the rotation-translation coupling, small over one frame.
    T[:3, 3] = [0.007, 0.0, 0.002]
    uv2, _ = project(T, X, K)
    R = rotation_only_fit(uv1, uv2, K)
    assert 0.03 < np.degrees(rotation_angle(R @ T[:3, :3].T)) < 0.2
    with pytest.raises(ValueError, match="uv2"):
        rotation_only_fit(uv1, uv2[:10], K)
    with pytest.raises(ValueError, match="at least 3"):
        rotation_only_fit(uv1[:2], uv2[:2], K)


def test_rotation_homography_maps_pixels_as_the_rotated_camera_sees_them():
    from mambavo.vo_geometry import apply_homography, rotation_homography

    K = np.array([228.5, 230.0, 159.5, 119.5])
    _, uv1, T, uv2 = _turned_view(K, 6, 50, [0.05, -0.08, 0.02])
    H = rotation_homography(T[:3, :3], K)
    assert np.abs(apply_homography(H, uv1) - uv2).max() < 1e-9
    assert np.allclose(rotation_homography(np.eye(3), K), np.eye(3))
    # A pixel the homography sends to infinity comes back non-finite, not as an error.
    H_inf = np.array([[1.0, 0, 0], [0, 1.0, 0], [1.0, 0, -10.0]])
    out = apply_homography(H_inf, np.array([[10.0, 5.0], [3.0, 4.0]]))
    assert not np.all(np.isfinite(out[0])) and np.all(np.isfinite(out[1]))
