"""Readers on the real development data in ../shared/data (skipped when it is absent).

Pose conventions are checked on the images themselves: with camera-to-world poses in
the optical frame, ORB matches between two frames must satisfy the epipolar constraint
of the ground-truth relative pose; the wrong conventions must not.
"""

import cv2
import numpy as np
import pytest

from conftest_data import shared_path
from mambavo.data import (ImageFolderSequence, KITTISequence, TartanAirSequence,
                          load_sequence)
from mambavo.data.kitti import read_kitti_calib
from mambavo.data.tartanair import _NED_TO_CAM
from mambavo.eval import read_kitti, read_trajectory, read_tum, se3_inverse


def epipolar_inliers(seq, i, j, Ti, Tj, tol=1.0):
    """Fraction of ORB matches within ``tol`` px of the epipolar lines of T_i, T_j."""
    fi, fj = seq[i], seq[j]
    orb = cv2.ORB_create(2000)
    ki, di = orb.detectAndCompute(cv2.cvtColor(fi.image, cv2.COLOR_RGB2GRAY), None)
    kj, dj = orb.detectAndCompute(cv2.cvtColor(fj.image, cv2.COLOR_RGB2GRAY), None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(di, dj)
    assert len(matches) > 100
    pi = np.array([ki[m.queryIdx].pt for m in matches])
    pj = np.array([kj[m.trainIdx].pt for m in matches])
    T_ji = se3_inverse(Tj) @ Ti  # camera i -> camera j
    r, t = T_ji[:3, :3], T_ji[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    k_inv = np.linalg.inv(seq.camera.K)
    F = k_inv.T @ tx @ r @ k_inv
    lines = np.c_[pi, np.ones(len(pi))] @ F.T
    dist = np.abs(np.sum(lines * np.c_[pj, np.ones(len(pj))], 1)) / \
        np.linalg.norm(lines[:, :2], axis=1)
    return float(np.mean(dist < tol))


# --- KITTI ---------------------------------------------------------------------------------
def test_kitti06():
    root = shared_path("sequences", "kitti06_0000-0050")
    seq = load_sequence(root)
    assert isinstance(seq, KITTISequence) and len(seq) == 51
    assert seq.camera.intrinsics == (707.0912, 707.0912, 601.8873, 183.1104)
    assert seq.camera.size == (1226, 370)
    same = load_sequence(root / "sequences" / "06")
    assert np.array_equal(same.ground_truth.matrices, seq.ground_truth.matrices)
    assert np.allclose(seq.timestamps[:3], [0.0, 0.1044989, 0.2077935])
    f = seq[50]
    assert f.image.shape == (370, 1226, 3) and seq[0].image.dtype == np.uint8
    gray = load_sequence(root, color="gray", stride=10)
    assert len(gray) == 6 and gray[1].image.shape == (370, 1226)
    # The car drives ~60 m forward: along the camera's +z (optical axis).
    rel = se3_inverse(seq.ground_truth.matrices[0]) @ seq.ground_truth.matrices[50]
    assert 55 < rel[2, 3] < 65 and abs(rel[0, 3]) < 3


def test_kitti_as_shipped_files():
    d = shared_path("sequences", "kitti06_0000-0050")
    seq_dir = d / "sequences" / "06"
    labelled = read_kitti_calib(seq_dir / "calib.txt")
    shipped = read_kitti_calib(seq_dir / "calib_as_shipped.txt")  # no "P0:" labels
    for key in ("P0", "P1"):
        assert np.array_equal(labelled[key], shipped[key])
    a = read_kitti(d / "poses" / "06.txt")
    b = read_kitti(d / "poses" / "poses_as_shipped.txt")  # no final newline
    assert len(a) == len(b) == 51 and np.array_equal(a.matrices, b.matrices)


def test_kitti_epipolar_geometry():
    seq = load_sequence(shared_path("sequences", "kitti06_0000-0050"))
    m = seq.ground_truth.matrices
    good = epipolar_inliers(seq, 10, 14, m[10], m[14])
    wrong = epipolar_inliers(seq, 10, 14, se3_inverse(m[10]), se3_inverse(m[14]))
    assert good > 0.2 and good > 2 * wrong


# --- TartanAir -----------------------------------------------------------------------------
def test_tartanair_189():
    root = shared_path("sequences", "tartanair_189")
    seq = load_sequence(root)
    assert isinstance(seq, TartanAirSequence) and len(seq) == 189
    assert seq.camera.intrinsics == (320, 320, 320, 240) and seq.camera.size == (640, 480)
    assert seq.timestamps[-1] == 188 and seq[0].depth is None
    derived = read_tum(root / "groundtruth_tum_DERIVED.txt")  # still NED
    assert np.array_equal(derived.timestamps, seq.timestamps)
    want = _NED_TO_CAM @ derived.matrices @ _NED_TO_CAM.T
    assert np.allclose(seq.ground_truth.matrices, want, atol=1e-8)


def test_tartanair_ned_to_camera_convention():
    seq = load_sequence(shared_path("sequences", "tartanair_189"))
    m = seq.ground_truth.matrices
    ned = _NED_TO_CAM.T @ m @ _NED_TO_CAM  # the raw file convention
    for i, j in [(50, 55), (100, 104)]:
        good = epipolar_inliers(seq, i, j, m[i], m[j])
        assert good > 0.4
        assert epipolar_inliers(seq, i, j, ned[i], ned[j]) < 0.1
        assert epipolar_inliers(seq, i, j, se3_inverse(m[i]), se3_inverse(m[j])) < 0.1


# --- HoloLens image folder -----------------------------------------------------------------
def test_hololens_000():
    root = shared_path("sequences", "hololens_000")
    seq = load_sequence(root)
    assert isinstance(seq, ImageFolderSequence) and len(seq) == 373
    assert seq.camera.size == (540, 360)
    assert np.allclose(seq.camera.intrinsics, (495.568, 495.482, 269.503, 169.194), atol=1e-3)
    assert seq[0].path.endswith("00003.jpg") and seq[372].path.endswith("00378.jpg")
    derived = read_tum(root / "groundtruth_tum_DERIVED.txt")
    assert np.array_equal(derived.timestamps, seq.timestamps)
    assert np.allclose(seq.ground_truth.positions, derived.positions, atol=1e-9)
    assert np.allclose(seq.ground_truth.rotations, derived.rotations, atol=1e-5)


def test_hololens_poses_are_camera_to_world():
    seq = load_sequence(shared_path("sequences", "hololens_000"))
    m = seq.ground_truth.matrices
    for i, j in [(100, 102), (200, 201)]:
        good = epipolar_inliers(seq, i, j, m[i], m[j])
        assert good > 0.4
        assert epipolar_inliers(seq, i, j, se3_inverse(m[i]), se3_inverse(m[j])) < 0.1


# --- trajectory files ----------------------------------------------------------------------
@pytest.mark.parametrize("name, fmt, n", [
    ("KITTI_00_gt.txt", "kitti", 4541), ("KITTI_00_ORB.txt", "kitti", 4541),
    ("KITTI_00_SPTAM.txt", "kitti", 4541), ("freiburg1_xyz-groundtruth.txt", "tum", 3000),
    ("freiburg1_xyz-rgbdslam.txt", "tum", 788), ("freiburg1_xyz-rgbdslam_drift.txt", "tum", 788),
    ("freiburg1_xyz-ORB_kf_mono.txt", "tum", 32), ("fr2_desk_groundtruth.txt", "tum", 20957),
    ("fr2_desk_ORB.txt", "tum", 2893), ("fr2_desk_ORB_kf_mono.txt", "tum", 157),
    ("V102_groundtruth.csv", "euroc", 16702), ("V102.txt", "tum", 807),
    ("pr746_V101/V101_gt.txt", "tum", 2895), ("pr746_V101/V101_openvins.txt", "tum", 2776),
])
def test_reference_trajectory_files(name, fmt, n):
    from mambavo.eval import detect_trajectory_format

    p = shared_path("trajectories", name)
    assert detect_trajectory_format(p) == fmt
    t = read_trajectory(p)
    assert len(t) == n and (t.timestamps is None) == (fmt == "kitti")
