import cv2
import numpy as np
import pytest

from mambavo.data import Camera

RADTAN = Camera((458.654, 457.296, 367.215, 248.375), 752, 480, "radial-tangential",
                (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05))
RADTAN5 = Camera((517.3, 516.5, 318.6, 255.3), 640, 480, "radtan",
                 (0.2624, -0.9531, -0.0054, 0.0026, 1.1633))
FISHEYE = Camera((190.97847715128717, 190.9733070521226, 254.93170605935475,
                  256.8974428996504), 512, 512, "equidistant",
                 (0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202,
                  0.00020293673591811182))


def test_validation_and_aliases():
    c = Camera([500, 500, 320, 240], 640, 480)
    assert c.intrinsics == (500.0, 500.0, 320.0, 240.0) and not c.is_distorted
    assert RADTAN.distortion_model == "radtan" and FISHEYE.distortion_model == "equidistant"
    assert Camera((1, 1, 0, 0), 2, 2, "plumb_bob", (0, 0, 0, 0)).distortion_model == "none"
    assert np.allclose(c.K, [[500, 0, 320], [0, 500, 240], [0, 0, 1]])
    assert Camera.from_K(c.K, 640, 480) == c
    assert Camera.from_dict(RADTAN.to_dict()) == RADTAN
    for bad in [dict(intrinsics=(0, 1, 0, 0)), dict(intrinsics=(1, 1, 0)),
                dict(width=0), dict(distortion_model="poly9", distortion=(1,)),
                dict(distortion_model="radtan", distortion=(0.1, 0.2, 0.3)),
                dict(distortion_model="equidistant", distortion=(0.1, 0.1, 0.1, 0.1, 0.1)),
                dict(distortion_model="none", distortion=(0.1,))]:
        kw = dict(intrinsics=(1, 1, 0, 0), width=4, height=4) | bad
        with pytest.raises(ValueError):
            Camera(**kw)
    with pytest.raises(ValueError):
        Camera.from_K(np.array([[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]), 4, 4)


def test_resized_matches_cv2_resize_geometry():
    cam = Camera((300.0, 280.0, 319.5, 239.5), 640, 480)
    small = cam.resized(320, 240)
    assert small.fx == 150 and small.fy == 140 and small.cx == 159.5 and small.cy == 119.5
    # A bright pixel block at a known 3-D point lands where the resized camera projects it.
    img = np.zeros((480, 640), np.float32)
    x, y = 401, 97
    img[y - 2:y + 2, x - 2:x + 2] = 1.0  # centre at (x - 0.5, y - 0.5)
    out = cv2.resize(img, (320, 240), interpolation=cv2.INTER_AREA)
    vy, vx = np.nonzero(out > 0)
    w = out[vy, vx]
    centroid = np.array([np.sum(vx * w), np.sum(vy * w)]) / w.sum()
    point = cam.unproject(np.array([[x - 0.5, y - 0.5]]))
    assert np.allclose(small.project(point)[0], centroid, atol=1e-6)
    assert cam.resized(640, 480) == cam


@pytest.mark.parametrize("cam", [RADTAN, RADTAN5])
def test_radtan_projection_matches_opencv(cam):
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform(-0.6, 0.6, (100, 2)), np.ones((100, 1))], 1) * \
        rng.uniform(1, 5, (100, 1))
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, np.array(cam.distortion))
    assert np.allclose(cam.project(pts), ref.reshape(-1, 2), atol=1e-9)
    back = cam.unproject(cam.project(pts), pts[:, 2])
    assert np.allclose(back, pts, atol=1e-7)


def test_equidistant_projection_matches_opencv_fisheye():
    rng = np.random.default_rng(1)
    pts = np.concatenate([rng.uniform(-1.5, 1.5, (100, 2)), np.ones((100, 1))], 1)
    ref, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                       FISHEYE.K, np.array(FISHEYE.distortion))
    assert np.allclose(FISHEYE.project(pts), ref.reshape(-1, 2), atol=1e-9)
    assert np.allclose(FISHEYE.unproject(FISHEYE.project(pts)), pts, atol=1e-7)


@pytest.mark.parametrize("cam", [RADTAN, FISHEYE])
def test_undistortion_maps(cam):
    """Each pixel of the pinhole image samples the distorted image where the same ray
    lands, also when the output is resized in the same remap."""
    for target in (cam.pinhole(), cam.pinhole().resized(cam.width // 2, cam.height // 2)):
        und = cam.undistorter(target)
        rng = np.random.default_rng(2)
        u = rng.integers(target.width // 4, 3 * target.width // 4, 200)
        v = rng.integers(target.height // 4, 3 * target.height // 4, 200)
        rays = target.unproject(np.stack([u, v], 1).astype(float))
        expected = cam.project(rays)
        got = np.stack([und.map_x[v, u], und.map_y[v, u]], 1)
        assert np.allclose(got, expected, atol=2e-3)


def test_undistorter_on_an_image():
    cam = RADTAN
    # Render a distorted checkerboard analytically, undistort it, compare with the pinhole
    # rendering of the same board.
    def board(camera, distorted):
        v, u = np.mgrid[0:camera.height, 0:camera.width].astype(float)
        pix = np.stack([u.ravel(), v.ravel()], 1)
        rays = camera.unproject(pix) if distorted else camera.pinhole().unproject(pix)
        val = ((np.floor(rays[:, 0] * 8) + np.floor(rays[:, 1] * 8)) % 2) * 255
        return val.reshape(camera.height, camera.width).astype(np.uint8)

    raw = board(cam, True)
    und = cam.undistorter()(raw)
    ref = board(cam.pinhole(), False)
    inner = (slice(60, -60), slice(80, -80))

    # Away from square edges (constant 5x5 neighbourhood) the values must agree.
    kernel = np.ones((5, 5), np.uint8)
    flat = (cv2.erode(ref, kernel) == cv2.dilate(ref, kernel))[inner]

    def wrong(a):
        return np.mean(np.abs(a[inner].astype(int) - ref[inner])[flat] > 2)

    assert wrong(und) == 0 and wrong(raw) > 0.05
    with pytest.raises(ValueError):
        cam.undistorter()(np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError):
        cam.undistorter(cam)
