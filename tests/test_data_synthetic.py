import cv2
import numpy as np
import pytest

from mambavo.data import Camera, load_sequence
from mambavo.data.synthetic import (MOTIONS, Box, Scene, SyntheticSequence, look_rotation,
                                    make_sequence, random_trajectory)
from mambavo.eval import ate, read_tum
from mambavo.eval.transforms import poses_to_matrices, rotation_angle, se3_inverse

SMALL = dict(width=160, height=120, texture_size=128)


@pytest.fixture(scope="module")
def seq():
    return make_sequence(seed=11, num_frames=40, motion="fast", **SMALL)


def pose(position, yaw, pitch=0.0, roll=0.0):
    m = np.eye(4)
    m[:3, :3] = look_rotation(yaw, pitch, roll)
    m[:3, 3] = position
    return m


# --- brute-force reference ray caster (one ray at a time, planes of each box) -----------
def reference_depth(scene, origin, direction):
    best = np.inf
    lo, hi = scene.lo, scene.hi
    for a in range(3):  # room: exit through the wall the ray reaches first
        if direction[a] != 0:
            wall = hi[a] if direction[a] > 0 else lo[a]
            best = min(best, (wall - origin[a]) / direction[a])
    for box in scene.boxes:
        r = box.rotation
        o = r.T @ (origin - np.array(box.center))
        d = r.T @ direction
        for a in range(3):
            if d[a] == 0:
                continue
            for s in (-1, 1):
                t = (s * box.half[a] - o[a]) / d[a]
                p = o + t * d
                others = [b for b in range(3) if b != a]
                if t > 0 and all(abs(p[b]) <= box.half[b] + 1e-12 for b in others):
                    best = min(best, t)
    return best


def test_raycast_matches_brute_force(seq):
    scene, cam = seq.scene, seq.camera
    rng = np.random.default_rng(0)
    for i in (0, 17, 39):
        T = seq.matrices[i]
        _, depth = seq.render(i)
        u = rng.integers(0, cam.width, 150)
        v = rng.integers(0, cam.height, 150)
        for uu, vv in zip(u, v):
            ray = T[:3, :3] @ np.array([(uu - cam.cx) / cam.fx, (vv - cam.cy) / cam.fy, 1.0])
            assert depth[vv, uu] == pytest.approx(reference_depth(scene, T[:3, 3], ray),
                                                  rel=2e-5)


def test_depth_is_z_depth_and_pose_is_camera_to_world():
    scene = Scene((-5, -3, 0), (5, 3, 3), [Box((3.0, 1.0, 1.5), (0.5, 0.5, 0.5))],
                  texture_size=64)
    cam = Camera((100, 100, 80.0, 60.0), 160, 120)
    T = pose([0, 0, 1.5], yaw=0.0)  # looking along +x; image right is world -y
    _, depth = scene.render(cam, T)
    # The far wall x = 5 is 5 m away along the optical axis for every pixel that sees it
    # (z-depth, not ray length).
    assert np.allclose(depth[40:80, 85:135], 5.0, atol=1e-5)
    # The box (world y = +1, i.e. to the left) hides part of the wall: its front face is
    # 2.5 m away, seen left of the image centre.
    u = 80.0 + 100 * (-1.0 / 2.5)
    assert depth[60, int(round(u))] == pytest.approx(2.5, abs=1e-5)
    assert depth[60, 130] == pytest.approx(5.0, abs=1e-5)
    assert depth[60, 159] == pytest.approx(3.0 / ((159 - 80.0) / 100), rel=1e-5)  # side wall
    # Turned to look along +y (yaw 90 degrees): the wall y = 3 is 3 m away.
    _, depth2 = scene.render(cam, pose([0, 0, 1.5], yaw=np.pi / 2))
    assert np.allclose(depth2[55:65, 70:90], 3.0, atol=1e-5)
    # Pitched up by 30 degrees: the optical axis meets the ceiling z = 3 after
    # 1.5 / sin(30) = 3 m (at y = 2.6 < 3); on the axis z-depth equals that distance.
    _, depth3 = scene.render(cam, pose([0, 0, 1.5], yaw=np.pi / 2, pitch=np.radians(30)))
    assert depth3[60, 80] == pytest.approx(3.0, abs=1e-5)


def test_determinism(seq):
    a = make_sequence(seed=11, num_frames=40, motion="fast", **SMALL)
    assert np.array_equal(a.matrices, seq.matrices)
    for i in (0, 23):
        ia, da = a.render(i)
        ib, db = seq.render(i)
        assert ia.tobytes() == ib.tobytes() and da.tobytes() == db.tobytes()
    b = make_sequence(seed=12, num_frames=40, motion="fast", **SMALL)
    assert not np.array_equal(b.matrices, seq.matrices)
    n1 = make_sequence(seed=5, num_frames=5, noise=3.0, blur=0.8, exposure=0.3, **SMALL)
    n2 = make_sequence(seed=5, num_frames=5, noise=3.0, blur=0.8, exposure=0.3, **SMALL)
    assert n1[4].image.tobytes() == n2[4].image.tobytes()
    assert n1[3].image.tobytes() != n1.render(3, effects=False)[0].tobytes()


def test_correspondences_reproject_exactly(seq):
    cam, scene = seq.camera, seq.scene
    for i, j in [(5, 9), (20, 35), (30, 10)]:
        c = seq.correspondences(i, j)
        assert c.valid.mean() > 0.2
        vv, uu = np.nonzero(c.valid)
        sel = np.random.default_rng(i).choice(len(uu), min(3000, len(uu)), replace=False)
        uu, vv = uu[sel], vv[sel]
        uj, vj = c.coords[vv, uu, 0], c.coords[vv, uu, 1]
        # Independent path: cast the rays of frame j through the target pixels.
        Tj, Ti = seq.matrices[j], seq.matrices[i]
        rays_j = np.stack([(uj - cam.cx) / cam.fx, (vj - cam.cy) / cam.fy, np.ones_like(uj)])
        zj, _ = scene.raycast(Tj[:3, 3], Tj[:3, :3] @ rays_j)
        assert np.allclose(zj, c.depth[vv, uu], rtol=1e-9)
        xw = Tj[:3, 3, None] + (Tj[:3, :3] @ rays_j) * zj
        xi = se3_inverse(Ti)[:3, :3] @ xw + se3_inverse(Ti)[:3, 3, None]
        back_u = cam.fx * xi[0] / xi[2] + cam.cx
        back_v = cam.fy * xi[1] / xi[2] + cam.cy
        assert np.max(np.abs(back_u - uu)) < 1e-6 and np.max(np.abs(back_v - vv)) < 1e-6
        assert np.allclose(xi[2], c.source_depth[vv, uu], rtol=1e-9)
        # Everything not valid is out of view or occluded.
        assert np.all(c.valid == (c.in_view & ~c.occluded))
    same = seq.correspondences(7, 7)
    assert same.valid.all() and np.allclose(same.flow, 0, atol=1e-9)


def test_occluded_pixels_are_flagged():
    # A pillar between the cameras and the far wall; the camera slides sideways, so wall
    # points seen from i next to the pillar are hidden behind it from j.
    scene = Scene((-6, -4, 0), (6, 4, 3), [Box((2.0, 0.0, 1.5), (0.3, 0.3, 1.5))],
                  texture_size=64)
    cam = Camera((100, 100, 79.5, 59.5), 160, 120)
    m = np.stack([pose([-2, 0.6, 1.5], 0.0), pose([-2, -0.6, 1.5], 0.0)])
    seq = SyntheticSequence(scene, cam, m, [0.0, 0.1])
    c = seq.correspondences(0, 1)
    assert c.occluded.sum() > 200 and c.valid.sum() > 5000
    vv, uu = np.nonzero(c.occluded)
    T0, T1 = m
    rng = np.random.default_rng(1)
    for k in rng.choice(len(uu), 40, replace=False):
        u, v = uu[k], vv[k]
        ray0 = T0[:3, :3] @ np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
        x = T0[:3, 3] + c.source_depth[v, u] * ray0
        d1 = x - T1[:3, 3]
        # Brute force: something is hit before the point on the way from camera 1.
        t = reference_depth(scene, T1[:3, 3], d1)
        assert t < 1 - 1e-6
    # And the unoccluded ones see their own point.
    vv, uu = np.nonzero(c.valid)
    for k in rng.choice(len(uu), 40, replace=False):
        u, v = uu[k], vv[k]
        ray0 = T0[:3, :3] @ np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
        x = T0[:3, 3] + c.source_depth[v, u] * ray0
        assert reference_depth(scene, T1[:3, 3], x - T1[:3, 3]) == pytest.approx(1.0, rel=1e-9)


def warp_error(seq, i, j, mats, euclidean=False):
    """Mean |I_i - I_j(warp)| (grey levels) with the warp computed only from public outputs:
    depth, [t q] poses and K, read as documented (or wrongly, to show the difference)."""
    cam = seq.camera
    fi, fj = seq[i], seq[j]
    h, w = cam.height, cam.width
    v, u = np.mgrid[0:h, 0:w].astype(float)
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)])
    if euclidean:  # a wrong reading of depth (distance along the ray)
        rays = rays / np.linalg.norm(rays, axis=0)
    x = rays * fi.depth
    T = se3_inverse(mats[j]) @ mats[i]
    xj = np.einsum("ab,bhw->ahw", T[:3, :3], x) + T[:3, 3, None, None]
    mu = (cam.fx * xj[0] / xj[2] + cam.cx).astype(np.float32)
    mv = (cam.fy * xj[1] / xj[2] + cam.cy).astype(np.float32)
    warped = cv2.remap(fj.image, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    ok = seq.correspondences(i, j).valid
    diff = np.abs(warped.astype(int) - fi.image.astype(int)).mean(-1)
    return float(diff[ok].mean())


def test_poses_and_depth_follow_the_conventions(seq):
    mats = poses_to_matrices(seq.ground_truth.poses)  # through the [tx ty tz qx qy qz qw] rows
    for i, j in [(12, 15), (20, 24)]:
        good = warp_error(seq, i, j, mats)
        assert good < 2.5  # brightness constancy holds up to resampling and edges
        assert warp_error(seq, i, j, se3_inverse(mats)) > 3 * good  # read as T_cw: wrong
        assert warp_error(seq, i, j, mats, euclidean=True) > 1.3 * good  # ray length: wrong


def test_write_tum_round_trip(tmp_path, seq):
    short = SyntheticSequence(seq.scene, seq.camera, seq.matrices[:6], seq.timestamps[:6],
                              seed=1, noise=2.0)
    root = short.write_tum(tmp_path / "syn")
    back = load_sequence(root)
    assert back.format == "tum" and len(back) == 6 and back.camera == short.camera
    for k in (0, 5):
        img, depth = short.render(k)
        f = back[k]
        assert np.array_equal(f.image, img)
        assert np.allclose(f.depth, depth, atol=0.5 / 5000 + 1e-6)
        assert np.allclose(poses_to_matrices(f.pose[None])[0], short.matrices[k], atol=1e-9)
    gt = read_tum(root / "groundtruth.txt")
    assert np.allclose(gt.matrices, short.matrices, atol=1e-12)
    assert ate(gt, short.ground_truth, align="none").rmse < 1e-9


def test_write_tum_is_readable_by_evo(tmp_path, seq):
    evo_fi = pytest.importorskip("evo.tools.file_interface")
    short = SyntheticSequence(seq.scene, seq.camera, seq.matrices[:3], seq.timestamps[:3])
    root = short.write_tum(tmp_path / "syn")
    t = evo_fi.read_tum_trajectory_file(str(root / "groundtruth.txt"))
    assert np.allclose(np.array(t.poses_se3), short.matrices, atol=1e-12)


def test_motion_profiles_and_clearance():
    scene = Scene.random(2, "room", texture_size=64)
    fps = 30.0
    stats = {}
    for motion in MOTIONS:
        m = random_trajectory(scene, 150, seed=4, fps=fps, motion=motion, margin=0.4)
        assert scene.clearance(m[:, :3, 3]).min() >= 0.3
        r = m[:, :3, :3]
        rot = rotation_angle(np.swapaxes(r[:-1], 1, 2) @ r[1:]).mean() * fps
        speed = np.linalg.norm(np.diff(m[:, :3, 3], axis=0), axis=1).mean() * fps
        acc = np.linalg.norm(np.diff(m[:, :3, 3], 2, axis=0), axis=1).max() * fps * fps
        stats[motion] = (speed, rot)
        assert acc < 20  # smooth: bounded acceleration (m/s^2)
        assert np.allclose(r @ np.swapaxes(r, 1, 2), np.eye(3), atol=1e-12)
    assert stats["fast"][0] > 2 * stats["slow"][0]
    assert stats["rotation"][1] > 2 * stats["slow"][1]
    assert stats["rotation"][0] < stats["slow"][0]
    # Own rates keep the motion's shape: the rotation walk at TUM fr1/360's rates turns
    # about a third as fast and moves faster; rates=None is the preset exactly.
    m = random_trajectory(scene, 150, seed=4, fps=fps, motion="rotation", margin=0.4,
                          rates=(0.21, 0.73, 0.3))
    r = m[:, :3, :3]
    rot = rotation_angle(np.swapaxes(r[:-1], 1, 2) @ r[1:]).mean() * fps
    speed = np.linalg.norm(np.diff(m[:, :3, 3], axis=0), axis=1).mean() * fps
    assert rot < 0.6 * stats["rotation"][1] and speed > stats["rotation"][0]
    same = random_trajectory(scene, 150, seed=4, fps=fps, motion="rotation", margin=0.4,
                             rates=MOTIONS["rotation"])
    assert np.array_equal(same, random_trajectory(scene, 150, seed=4, fps=fps,
                                                  motion="rotation", margin=0.4))
    for bad in [(0.1, 0.2), (0.1, -1.0, 0.2), (0.1, float("nan"), 0.2)]:
        with pytest.raises(ValueError, match="rates must be"):
            random_trajectory(scene, 10, seed=4, motion="rotation", rates=bad)


def test_scene_kinds_and_validation():
    for kind in ("room", "corridor", "boxes"):
        s = Scene.random(3, kind, texture_size=64)
        assert np.all(s.hi > s.lo) and s.num_faces == 6 + 6 * len(s.boxes)
    corridor = Scene.random(3, "corridor", texture_size=64)
    size = corridor.hi - corridor.lo
    assert size[0] > 4 * size[1]
    with pytest.raises(ValueError):
        Scene.random(0, "cave")
    with pytest.raises(ValueError):
        Scene((0, 0, 0), (1, -1, 1))
    with pytest.raises(ValueError):
        Box((0, 0, 0), (1, 0, 1))
    with pytest.raises(ValueError):
        random_trajectory(Scene.random(0, texture_size=64), 10, seed=0, motion="teleport")
    with pytest.raises(ValueError, match="pinhole"):
        SyntheticSequence(Scene.random(0, texture_size=64),
                          Camera((1, 1, 0, 0), 4, 4, "radtan", (0.1, 0, 0, 0)), np.eye(4)[None],
                          [0.0])
    with pytest.raises(ValueError, match="inside the room"):
        outside = np.eye(4)[None].copy()
        outside[0, :3, 3] = 100.0
        SyntheticSequence(Scene.random(0, texture_size=64), Camera((1, 1, 0, 0), 4, 4),
                          outside, [0.0])


def test_effects(seq):
    clean, _ = seq.render(3, effects=False)
    blurry = SyntheticSequence(seq.scene, seq.camera, seq.matrices, seq.timestamps, blur=1.5)
    b, _ = blurry.render(3)
    lap = lambda im: cv2.Laplacian(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var()  # noqa
    assert lap(b) < 0.7 * lap(clean)
    lit = SyntheticSequence(seq.scene, seq.camera, seq.matrices, seq.timestamps, exposure=0.5,
                            seed=3)
    means = [lit.render(k)[0].mean() / seq.render(k, effects=False)[0].mean() for k in (0, 39)]
    assert abs(means[0] - means[1]) > 0.02
    f = seq[3]
    assert f.image.shape == (120, 160, 3) and f.depth.dtype == np.float32
    assert f.timestamp == pytest.approx(3 / 30) and len(seq) == 40 and seq.has_depth


def test_window_culling_is_exact():
    """Rendering culls boxes to screen windows; it must equal casting every ray at every
    box, also for cameras close to boxes (corners behind the camera plane)."""
    from mambavo.data.synthetic import _camera_rays

    scene = Scene.random(4, "boxes", texture_size=64)
    cam = Camera((120, 120, 79.5, 59.5), 160, 120)
    rng = np.random.default_rng(0)
    checked = 0
    while checked < 25:
        p = rng.uniform(scene.lo + 0.2, scene.hi - 0.2)
        if scene.clearance(p[None])[0] < 0.05:
            continue
        T = pose(p, rng.uniform(-np.pi, np.pi), rng.uniform(-0.8, 0.8), rng.uniform(-0.5, 0.5))
        _, depth = scene.render(cam, T)
        rays = _camera_rays(cam, np.float32).reshape(3, -1)
        full, _ = scene.raycast(p, (T[:3, :3].astype(np.float32) @ rays))
        assert np.array_equal(depth.reshape(-1), full)
        checked += 1


def test_photo_textures_from_matplotlib_samples():
    pytest.importorskip("matplotlib")
    from mambavo.data.synthetic import make_textures

    plain = make_textures(0, count=2, size=64)
    with_photos = make_textures(0, count=2, size=64, photo_textures=True)
    assert len(with_photos) > len(plain)
    for tex in with_photos:
        assert tex.shape == (64, 64, 3) and 0 <= tex.min() and tex.max() <= 1
        # Seamless: the wrap-around edge is no stronger than the interior.
        assert np.abs(tex[0] - tex[-1]).mean() <= np.abs(np.diff(tex, axis=0)).mean() * 3 + 1e-9
    seq = make_sequence(1, 2, width=80, height=60, photo_textures=True, texture_size=64)
    assert len(seq.scene._atlas.x0) > 8 and seq[1].image.std() > 5


def test_supersampling_averages_the_pixel_area_and_keeps_exact_depth():
    """``supersample=s``: each pixel is the mean of the s x s sub-pixel rays of a render at
    s times the resolution (a sensor integrates over the pixel), the depth the exact one at
    the pixel centre; bad values raise."""
    base = make_sequence(seed=5, num_frames=3, motion="rotation", scene="boxes", **SMALL)
    ss = SyntheticSequence(base.scene, base.camera, base.matrices, base.timestamps,
                           supersample=2)
    image, depth = ss.render(1, effects=False)
    plain, plain_depth = base.render(1, effects=False)
    assert np.array_equal(depth, plain_depth)
    cam = base.camera
    fine = Camera((2 * cam.fx, 2 * cam.fy, 2 * cam.cx + 0.5, 2 * cam.cy + 0.5),
                  2 * cam.width, 2 * cam.height)
    hi, _ = base.scene.render(fine, base.matrices[1])
    mean = hi.astype(np.float64).reshape(cam.height, 2, cam.width, 2, 3).mean(axis=(1, 3))
    assert np.abs(image - mean).max() <= 0.5 + 1e-9       # the mean, rounded to uint8
    assert np.abs(image.astype(int) - plain).mean() > 1.0  # point sampling aliases
    assert make_sequence(seed=5, num_frames=3, motion="rotation", scene="boxes",
                         supersample=2, **SMALL).render(1, effects=False)[0].tobytes() \
        == image.tobytes()
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="supersample"):
            SyntheticSequence(base.scene, cam, base.matrices, base.timestamps,
                              supersample=bad)
        with pytest.raises(ValueError, match="supersample"):
            base.scene.render(cam, base.matrices[0], supersample=bad)


def test_supersampling_removes_the_aliasing_that_biases_lucas_kanade():
    """Against the exact correspondences, one-frame pyramidal Lucas-Kanade on 2 x 2
    supersampled frames errs clearly less than on point-sampled ones (measured at
    320x240 on the 2.2 rad/s turn: median 0.16 -> 0.09 px, session 22)."""
    errors = {}
    for s in (1, 2):
        seq = make_sequence(seed=2, num_frames=8, width=320, height=240, motion="rotation",
                            scene="boxes", noise=1.0, supersample=s)
        grey = [cv2.cvtColor(seq.render(k)[0], cv2.COLOR_RGB2GRAY) for k in range(8)]
        e = []
        for k in range(0, 7, 2):
            p = cv2.goodFeaturesToTrack(grey[k], 300, 0.001, 7).reshape(-1, 2)
            corr = seq.correspondences(k, k + 1)
            u, v = np.rint(p).astype(int).T
            q, st, _ = cv2.calcOpticalFlowPyrLK(grey[k], grey[k + 1], p.reshape(-1, 1, 2),
                                                None, winSize=(21, 21), maxLevel=3)
            ok = (st.ravel() == 1) & corr.in_view[v, u] & ~corr.occluded[v, u]
            e.append(np.linalg.norm(q.reshape(-1, 2) - corr.coords[v, u], axis=1)[ok])
        errors[s] = float(np.median(np.concatenate(e)))
    assert errors[2] < 0.75 * errors[1], errors
