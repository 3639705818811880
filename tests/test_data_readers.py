"""Sequence readers on small fixtures written by the tests: every format, distortion
models, options and bad-data cases."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from mambavo.data import (Camera, EuRoCSequence, ImageFolderSequence, KITTISequence,
                          SevenScenesSequence, TartanAirSequence, TUMRGBDSequence,
                          VideoSequence, detect_format, load_sequence, save_calibration)
from mambavo.data.tartanair import ned_to_camera
from mambavo.eval import Trajectory, write_tum
from mambavo.eval.transforms import poses_to_matrices

W, H = 64, 48


def write_image(path: Path, seed: int, gray=False, size=(W, H)):
    rng = np.random.default_rng(seed)
    shape = (size[1], size[0]) if gray else (size[1], size[0], 3)
    img = rng.integers(0, 256, shape, dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)
    return img


def random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.normal(size=(n, 3)), rng.normal(size=(n, 4))], 1)


def rows(m):
    return "\n".join(" ".join(f"{v:.17g}" for v in r) for r in m) + "\n"


# --- TUM RGB-D -----------------------------------------------------------------------------
def make_tum(root: Path, n=5, size=(W, H)):
    stamps = 1305031102.0 + np.arange(n) / 30
    lines_rgb, lines_d = ["# color images", "# timestamp filename"], ["# depth"]
    for k, t in enumerate(stamps):
        write_image(root / "rgb" / f"{t:.6f}.png", k, size=size)
        d = np.full((size[1], size[0]), 5000 + 100 * k, np.uint16)
        (root / "depth").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / "depth" / f"{t + 0.004:.6f}.png"), d)
        lines_rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        lines_d.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(lines_rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(lines_d) + "\n")
    gt_t = stamps[0] - 0.1 + np.arange(0, 0.5, 0.01)
    write_tum(root / "groundtruth.txt", Trajectory.from_poses(random_poses(len(gt_t)), gt_t))
    return stamps


def test_tum(tmp_path):
    stamps = make_tum(tmp_path)
    seq = load_sequence(tmp_path)
    assert isinstance(seq, TUMRGBDSequence) and detect_format(tmp_path) == "tum"
    assert len(seq) == 5 and np.allclose(seq.timestamps, np.round(stamps, 6))
    assert seq.camera.intrinsics == (525.0, 525.0, 319.5, 239.5)  # TUM's default
    f = seq[2]
    assert f.image.shape == (H, W, 3) and f.image.dtype == np.uint8
    assert f.depth.dtype == np.float32 and np.allclose(f.depth, (5000 + 200) / 5000)
    # Per-frame ground truth: the nearest mocap pose within 0.01 s.
    gt = seq.ground_truth
    k = int(np.argmin(np.abs(gt.timestamps - f.timestamp)))
    assert np.allclose(f.pose, gt.poses[k])
    bgr = cv2.imread(f.path)
    assert np.array_equal(f.image, bgr[..., ::-1])
    assert len(list(seq)) == 5 and seq[-1].index == 4


def test_tum_calibration_file_and_published_cameras(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    make_tum(root, n=2, size=(640, 480))
    seq = load_sequence(root)
    assert seq.camera.distortion_model == "radtan" and seq.camera.fx == 517.306408
    und = load_sequence(root, undistort=True, resize=(320, 240))
    assert und.camera == seq.camera.pinhole().resized(320, 240)
    assert und[0].image.shape == (240, 320, 3) and und[0].depth.shape == (240, 320)
    save_calibration(root / "calibration.yaml", Camera((500, 500, 320, 240), 640, 480))
    assert load_sequence(root).camera.fx == 500
    assert load_sequence(root, intrinsics=[400, 400, 320, 240]).camera.fx == 400


def test_tum_bad_data(tmp_path):
    make_tum(tmp_path)
    txt = (tmp_path / "rgb.txt").read_text().splitlines()
    (tmp_path / "rgb.txt").write_text("\n".join(txt[:3] + ["1305031102.1"] + txt[3:]) + "\n")
    with pytest.raises(ValueError, match=r"rgb\.txt:4: malformed rgb\.txt line"):
        load_sequence(tmp_path)
    swapped = txt[:2] + [txt[3], txt[2]] + txt[4:]
    (tmp_path / "rgb.txt").write_text("\n".join(swapped) + "\n")
    with pytest.raises(ValueError, match=r"rgb\.txt:4: timestamps not increasing"):
        load_sequence(tmp_path)
    (tmp_path / "rgb.txt").write_text("\n".join(txt) + "\n")
    first = tmp_path / txt[2].split()[1]
    first.unlink()
    with pytest.raises(FileNotFoundError, match=first.name):
        load_sequence(tmp_path, intrinsics=[500, 500, 32, 24])
    write_image(first, 0)
    last = tmp_path / txt[-1].split()[1]
    last.write_bytes(b"not a png")
    seq = load_sequence(tmp_path)
    with pytest.raises(ValueError, match=rf"{last.name}: unreadable"):
        seq[len(seq) - 1]
    gt = (tmp_path / "groundtruth.txt").read_text().splitlines()
    gt[5] = "1305031102.2 1 2 3"
    (tmp_path / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    with pytest.raises(ValueError, match=r"groundtruth\.txt:6: malformed TUM pose line"):
        load_sequence(tmp_path)


# --- EuRoC ---------------------------------------------------------------------------------
SENSOR = """sensor_type: camera
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 20
resolution: [64, 48]
camera_model: pinhole
intrinsics: [45.8654, 45.7296, 36.7215, 24.8375]
distortion_model: {model}
distortion_coefficients: {coeffs}
"""


def make_euroc(root: Path, n=4, model="radial-tangential",
               coeffs="[-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]"):
    cam = root / "mav0" / "cam0"
    ns = 1403715273262142976 + np.arange(n, dtype=np.int64) * 50_000_000
    lines = ["#timestamp [ns],filename"]
    for k, t in enumerate(ns):
        write_image(cam / "data" / f"{t}.png", k, gray=True)
        lines.append(f"{t},{t}.png")
    (cam / "data.csv").write_text("\n".join(lines) + "\n")
    (cam / "sensor.yaml").write_text(SENSOR.format(model=model, coeffs=coeffs))
    gt_dir = root / "mav0" / "state_groundtruth_estimate0"
    gt_dir.mkdir(parents=True)
    gt_ns = ns[0] - 20_000_000 + np.arange(60, dtype=np.int64) * 5_000_000
    body = random_poses(len(gt_ns), 3)
    with open(gt_dir / "data.csv", "w") as f:
        f.write("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
                "q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1]\n")
        for t, p in zip(gt_ns, body):
            f.write(f"{t}," + ",".join(f"{v:.17g}" for v in (*p[:3], p[6], *p[3:6], 0.1))
                    + "\n")
    return ns, gt_ns, body


def test_euroc(tmp_path):
    ns, gt_ns, body = make_euroc(tmp_path)
    for path in (tmp_path, tmp_path / "mav0"):
        seq = load_sequence(path)
        assert isinstance(seq, EuRoCSequence) and len(seq) == 4
    assert np.allclose(seq.timestamps, ns / 1e9)
    assert seq.camera.distortion_model == "radtan" and seq.camera.size == (64, 48)
    assert seq.T_BS[0, 3] == pytest.approx(-0.0216401454975)
    # Ground truth is carried from the body (IMU) to the camera: T_WC = T_WB T_BS.
    want = poses_to_matrices(body) @ seq.T_BS
    assert np.allclose(seq.ground_truth.matrices, want)
    f = seq[1]
    assert f.image.shape == (48, 64, 3)
    k = int(np.argmin(np.abs(gt_ns / 1e9 - f.timestamp)))
    assert np.allclose(poses_to_matrices(f.pose[None])[0], want[k])
    g = load_sequence(tmp_path, color="gray", undistort=True)
    assert g[0].image.shape == (48, 64) and not g.camera.is_distorted
    assert not np.array_equal(g[0].image, load_sequence(tmp_path, color="gray")[0].image)


def test_euroc_fisheye_and_bad_data(tmp_path):
    make_euroc(tmp_path, model="equidistant", coeffs="[0.0034, 0.0007, -0.0020, 0.0002]")
    seq = load_sequence(tmp_path, undistort=True, resize=(32, 24))
    assert seq.raw_camera.distortion_model == "equidistant"
    assert seq[0].image.shape == (24, 32, 3)
    csv = tmp_path / "mav0" / "cam0" / "data.csv"
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join([lines[0], lines[2], lines[1]] + lines[3:]) + "\n")
    with pytest.raises(ValueError, match=r"data\.csv:3: timestamps not increasing"):
        load_sequence(tmp_path)
    csv.write_text("\n".join(lines[:2] + ["1403715273312142976"] + lines[3:]) + "\n")
    with pytest.raises(ValueError, match=r"data\.csv:3: malformed"):
        load_sequence(tmp_path)


# --- KITTI ---------------------------------------------------------------------------------
CALIB = ("P0: 50 0 32 0 0 50 24 0 0 0 1 0\nP1: 50 0 32 -27 0 50 24 0 0 0 1 0\n"
         "P2: 50 0 32 3 0 50 24 0.01 0 0 1 0.002\nP3: 50 0 32 -24 0 50 24 0 0 0 1 0\n"
         "Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")


def make_kitti(root: Path, seq="00", n=4, labelled=True):
    d = root / "sequences" / seq
    for k in range(n):
        write_image(d / "image_0" / f"{k:06d}.png", k, gray=True)
        write_image(d / "image_2" / f"{k:06d}.png", 10 + k)
    calib = CALIB if labelled else "\n".join(l.split(":", 1)[1].strip()
                                             for l in CALIB.splitlines()) + "\n"
    (d / "calib.txt").write_text(calib)
    (d / "times.txt").write_text("".join(f"{0.1 * k:.6e}\n" for k in range(n)))
    m = poses_to_matrices(random_poses(n, 5))
    (root / "poses").mkdir(exist_ok=True)
    (root / "poses" / f"{seq}.txt").write_text(rows(m[:, :3].reshape(n, 12)))
    return m


def test_kitti_layouts(tmp_path):
    m = make_kitti(tmp_path)
    for path, kw in [(tmp_path, {}), (tmp_path, {"sequence": "00"}),
                     (tmp_path, {"sequence": 0}), (tmp_path / "sequences" / "00", {})]:
        seq = load_sequence(path, **kw)
        assert isinstance(seq, KITTISequence) and len(seq) == 4
        assert seq.camera.intrinsics == (50, 50, 32, 24)
        assert np.allclose(seq.ground_truth.matrices, m)
        assert np.allclose(seq.timestamps, [0, 0.1, 0.2, 0.3])
    assert seq[0].image.shape == (H, W, 3)
    make_kitti(tmp_path, "01")
    with pytest.raises(ValueError, match="choose one"):
        load_sequence(tmp_path)
    assert len(load_sequence(tmp_path, sequence="01")) == 4


def test_kitti_colour_camera_offset_and_unlabelled_calib(tmp_path):
    m = make_kitti(tmp_path, labelled=False)
    seq = load_sequence(tmp_path, camera_id=2)
    assert seq.camera.intrinsics == (50, 50, 32, 24)
    # P2 = K [I | t] with t = K^-1 P2[:, 3]: cam2 = cam0 shifted by -t in cam0's frame.
    t = np.linalg.solve(np.array([[50, 0, 32], [0, 50, 24], [0, 0, 1.0]]), [3, 0.01, 0.002])
    offset = np.eye(4)
    offset[:3, 3] = -t
    assert np.allclose(seq.ground_truth.matrices, m @ offset)
    assert seq[0].image.shape == (H, W, 3)


def test_kitti_bad_data(tmp_path):
    make_kitti(tmp_path)
    d = tmp_path / "sequences" / "00"
    (d / "times.txt").write_text("0\n0.1\n0.1\n0.3\n")
    with pytest.raises(ValueError, match=r"times\.txt:3: timestamps not increasing"):
        load_sequence(tmp_path)
    (d / "times.txt").write_text("0\n0.1\n0.2\n")
    with pytest.raises(ValueError, match=r"times\.txt: 3 timestamps for 4 images"):
        load_sequence(tmp_path)
    (d / "times.txt").write_text("0\n0.1\n0.2\n0.3\n")
    p = tmp_path / "poses" / "00.txt"
    lines = p.read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:11])
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"00\.txt:3: malformed KITTI pose line"):
        load_sequence(tmp_path)
    p.write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(ValueError, match="2 poses for 4 images"):
        load_sequence(tmp_path)
    p.unlink()
    assert load_sequence(tmp_path).ground_truth is None
    (d / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(ValueError, match=r"calib\.txt:1: P0 must have 12 values"):
        load_sequence(tmp_path)


# --- TartanAir -----------------------------------------------------------------------------
def test_tartanair(tmp_path):
    n = 3
    for k in range(n):
        write_image(tmp_path / "image_left" / f"{k:06d}_left.png", k, size=(64, 48))
    (tmp_path / "depth_left").mkdir()
    np.save(tmp_path / "depth_left" / "000001_left_depth.npy", np.full((48, 64), 2.5, np.float32))
    # Frame 1: body yawed 90 degrees in NED (forward = east), 1 m north, 2 m east, 3 m down.
    s = np.sin(np.pi / 4)
    ned = np.array([[0, 0, 0, 0, 0, 0, 1], [1, 2, 3, 0, 0, s, s], [0, 0, 0, 0, 0, 0, 1.0]])
    (tmp_path / "pose_left.txt").write_text(rows(ned))
    seq = load_sequence(tmp_path)
    assert isinstance(seq, TartanAirSequence) and len(seq) == 3
    assert seq.camera.intrinsics == (320, 320, 320, 240)
    assert np.allclose(seq.timestamps, [0, 1, 2])
    m = seq.ground_truth.matrices
    assert np.allclose(m[0], np.eye(4))
    # World axes become optical axes too: x = east, y = down, z = north.
    assert np.allclose(m[1, :3, 3], [2, 3, 1])
    assert np.allclose(m[1, :3, 2], [1, 0, 0])  # optical axis (forward) points east
    assert np.allclose(m[1, :3, 1], [0, 1, 0])  # image down is world down
    assert np.allclose(ned_to_camera(poses_to_matrices(ned)), m)
    assert seq[0].depth is None and np.allclose(seq[1].depth, 2.5)
    (tmp_path / "pose_left.txt").write_text(rows(ned[:2]))
    with pytest.raises(ValueError, match="2 poses for 3 images"):
        load_sequence(tmp_path)
    (tmp_path / "pose_left.txt").write_text(rows(ned[:1]) + "1 2 3\n" + rows(ned[2:]))
    with pytest.raises(ValueError, match=r"pose_left\.txt:2: malformed TartanAir pose line"):
        load_sequence(tmp_path)


# --- 7-Scenes ------------------------------------------------------------------------------
def test_seven_scenes(tmp_path):
    rng = np.random.default_rng(0)
    mats = poses_to_matrices(random_poses(3, 7))
    for k, m in zip((0, 1, 3), mats):  # frame numbers need not be contiguous
        write_image(tmp_path / f"frame-{k:06d}.color.png", k)
        noisy = m.copy()
        noisy[:3, :3] += rng.normal(scale=2e-4, size=(3, 3))  # as in the real files
        (tmp_path / f"frame-{k:06d}.pose.txt").write_text(rows(noisy))
        d = np.full((H, W), 1500, np.uint16)
        d[0, 0] = 65535
        cv2.imwrite(str(tmp_path / f"frame-{k:06d}.depth.png"), d)
    with pytest.raises(ValueError, match="camera-intrinsics.txt"):
        load_sequence(tmp_path)
    seq = load_sequence(tmp_path, intrinsics=[532, 532, 32, 24])
    assert isinstance(seq, SevenScenesSequence) and detect_format(tmp_path) == "7scenes"
    assert seq.timestamps.tolist() == [0, 1, 3]
    r = seq.ground_truth.rotations
    assert np.allclose(r @ np.swapaxes(r, 1, 2), np.eye(3), atol=1e-12)
    assert np.allclose(seq.ground_truth.matrices, mats, atol=1e-3)
    f = seq[1]
    assert f.depth[0, 0] == 0 and f.depth[1, 1] == pytest.approx(1.5)
    (tmp_path / "camera-intrinsics.txt").write_text("585 0 32\n0 585 24\n0 0 1\n")
    assert load_sequence(tmp_path).camera.fx == 585
    (tmp_path / "frame-000003.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1\n0 0 0 1\n")
    with pytest.raises(ValueError, match=r"frame-000003\.pose\.txt:3: malformed pose row"):
        load_sequence(tmp_path)
    (tmp_path / "frame-000003.pose.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"frame-000003\.pose\.txt"):
        load_sequence(tmp_path)


# --- image folders and video -------------------------------------------------------------
def test_image_folder_layouts(tmp_path):
    mats = poses_to_matrices(random_poses(3, 8))
    names = ["img2.png", "img10.png", "img1.jpg"]  # natural order: img1, img2, img10
    for k, name in enumerate(names):
        write_image(tmp_path / "images" / name, k)
    (tmp_path / "K.txt").write_text("50 0 31.5\n0 51 23.5\n0 0 1\n")
    (tmp_path / "poses.txt").write_text(rows(mats.reshape(3, 16)))
    seq = load_sequence(tmp_path)
    assert isinstance(seq, ImageFolderSequence) and detect_format(tmp_path) == "images"
    assert [Path(seq[i].path).name for i in range(3)] == ["img1.jpg", "img2.png", "img10.png"]
    assert seq.camera == Camera((50, 51, 31.5, 23.5), W, H)
    assert np.allclose(seq.ground_truth.matrices, mats)
    assert np.allclose(seq[2].pose, seq.ground_truth.poses[2])
    assert load_sequence(tmp_path / "images").camera.fx == 50  # K.txt one folder up
    (tmp_path / "images" / "times.txt").write_text("0.5\n0.6\n0.7\n")
    assert np.allclose(load_sequence(tmp_path).timestamps, [0.5, 0.6, 0.7])
    (tmp_path / "images" / "times.txt").write_text("0.5\n0.5\n0.7\n")
    with pytest.raises(ValueError, match=r"times\.txt:2: timestamps not increasing"):
        load_sequence(tmp_path)
    (tmp_path / "images" / "times.txt").unlink()
    assert np.allclose(load_sequence(tmp_path, fps=10).timestamps, [0, 0.1, 0.2])
    # Options: sub-range, stride, resize, grey.
    sub = load_sequence(tmp_path, start=1, stride=2, resize=(32, 24), color="gray")
    assert len(sub) == 1 and sub[0].image.shape == (24, 32)
    assert sub.camera == Camera((50, 51, 31.5, 23.5), W, H).resized(32, 24)
    assert np.allclose(sub.ground_truth.matrices, mats[1:2])


def test_image_folder_bad_data(tmp_path):
    for k in range(3):
        write_image(tmp_path / f"{k:05d}.png", k)
    with pytest.raises(ValueError, match="no calibration found"):
        load_sequence(tmp_path)
    save_calibration(tmp_path / "calibration.json", Camera((50, 50, 32, 24), W, H))
    mats = poses_to_matrices(random_poses(3, 9)).reshape(3, 16)
    lines = rows(mats).splitlines()
    (tmp_path / "poses.txt").write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(ValueError, match="2 poses for 3 images"):
        load_sequence(tmp_path)
    (tmp_path / "poses.txt").write_text("\n".join([lines[0], "1 0 0", lines[2]]) + "\n")
    with pytest.raises(ValueError, match=r"poses\.txt:2: malformed pose line"):
        load_sequence(tmp_path)
    bad = mats.copy()
    bad[1, :3] = [5, 0, 0]
    (tmp_path / "poses.txt").write_text(rows(bad))
    with pytest.raises(ValueError, match=r"poses\.txt:2: .*not a rotation"):
        load_sequence(tmp_path)
    (tmp_path / "poses.txt").unlink()
    write_image(tmp_path / "00003.png", 3, size=(32, 24))
    seq = load_sequence(tmp_path)
    with pytest.raises(ValueError, match=r"00003\.png: image is 32x24"):
        seq[3]
    with pytest.raises(IndexError):
        seq[4]
    with pytest.raises(ValueError, match="at most one"):
        load_sequence(tmp_path, intrinsics=[1, 1, 1, 1], camera=seq.camera)


def test_video(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (W, H))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    frames = []
    for k in range(6):
        img = np.zeros((H, W, 3), np.uint8)
        img[:, : 8 * (k + 1)] = 200  # a bar that grows: frames are distinguishable
        frames.append(img)
        writer.write(img)
    writer.release()
    (tmp_path / "clip.yaml").write_text("intrinsics: [50, 50, 32, 24]\nwidth: 64\nheight: 48\n")
    with VideoSequence(path) as seq:
        assert detect_format(path) == "video" and len(seq) == 6
        assert seq.camera.fx == 50 and np.allclose(seq.timestamps, np.arange(6) / 10)
        seq_frames = [f.image for f in seq]
        bars = [int(np.sum(f[H // 2, :, 0] > 100)) for f in seq_frames]
        assert bars == [8, 16, 24, 32, 40, 48]
        assert np.array_equal(seq[2].image, seq_frames[2])  # random access seeks
    sub = load_sequence(path, start=3)
    assert len(sub) == 3 and int(np.sum(sub[0].image[H // 2, :, 0] > 100)) == 32
    mats = poses_to_matrices(random_poses(5, 1)).reshape(5, 16)
    (tmp_path / "poses.txt").write_text(rows(mats))
    with pytest.raises(ValueError, match="5 poses for 6 frames"):
        load_sequence(path)


def test_detection_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_sequence(tmp_path / "nothing")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(ValueError, match="cannot detect"):
        load_sequence(tmp_path)
    with pytest.raises(ValueError, match="not a sequence folder"):
        load_sequence(tmp_path / "notes.txt")
    with pytest.raises(ValueError, match="unknown sequence format"):
        load_sequence(tmp_path, format="colmap")
    with pytest.raises(ValueError, match="color"):
        ImageFolderSequence(tmp_path, color="hsv")


def test_euroc_intrinsics_override_without_sensor_yaml(tmp_path):
    make_euroc(tmp_path)
    (tmp_path / "mav0" / "cam0" / "sensor.yaml").unlink()
    with pytest.raises(ValueError, match="no calibration found"):
        load_sequence(tmp_path)
    seq = load_sequence(tmp_path, intrinsics=[40, 40, 32, 24])
    assert seq.camera == Camera((40, 40, 32, 24), W, H) and np.allclose(seq.T_BS, np.eye(4))


def test_resized_depth_is_sampled_at_pixel_centres(tmp_path):
    # A 1/4 downscale: output pixel (u, v) covers source pixels 4u..4u+3, centre 4u+1.5;
    # nearest-neighbour depth must come from 4u+2 (OpenCV's INTER_NEAREST took 4u).
    from mambavo.data.synthetic import make_sequence

    seq = make_sequence(seed=4, num_frames=2, width=320, height=240, motion="slow")
    root = seq.write_tum(tmp_path / "tum")
    full = load_sequence(root)[0].depth
    small = load_sequence(root, resize=(80, 60))[0].depth
    assert small.shape == (60, 80)
    expect = full[2::4, 2::4]
    both = np.isfinite(expect) & np.isfinite(small) & (expect > 0)
    assert both.mean() > 0.9
    np.testing.assert_array_equal(small[both], expect[both])
