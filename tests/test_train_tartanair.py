"""Training windows from TartanAir-layout folders: a synthetic sequence written in
TartanAir's conventions (640×480 at TartanAir's intrinsics, ``image_left/NNNNNN_left.png``,
``depth_left/NNNNNN_left_depth.npy`` z-depth in metres, ``pose_left.txt`` NED body poses)
comes back from :class:`~mambavo.train.data.WindowSampler` with the generator's poses, and
its depth-derived correspondences agree with the generator's exact ones."""

import cv2
import numpy as np
import pytest
import torch

from mambavo.data.camera import Camera
from mambavo.data.synthetic import SyntheticSequence, make_sequence
from mambavo.data.tartanair import TARTANAIR_INTRINSICS
from mambavo.eval.transforms import matrices_to_poses, poses_to_matrices
from mambavo.train.config import TrainConfig
from mambavo.train.data import WindowSampler
from mambavo.train.trainer import Trainer

W_IMG, H_IMG = 640, 480          # TartanAir's image size (its intrinsics are for it)
W_NET, H_NET = 64, 48            # the tiny preset's working resolution


def _tartanair_sequence(seed: int, frames: int) -> SyntheticSequence:
    """A synthetic sequence rendered by TartanAir's camera (fx = fy = 320, cx = 320,
    cy = 240 at 640×480)."""
    base = make_sequence(seed=seed, num_frames=frames, width=W_IMG, height=H_IMG,
                         hfov_deg=90.0, motion="slow")
    cam = Camera(TARTANAIR_INTRINSICS, W_IMG, H_IMG)
    return SyntheticSequence(base.scene, cam, base.matrices, base.timestamps, seed=seed)


def _to_ned(T_wc: np.ndarray) -> np.ndarray:
    """Camera-to-world (optical frame: x right, y down, z forward) → TartanAir's pose of the
    NED body (x forward, y right, z down) in a NED world, written out axis by axis (not
    with the reader's matrix): world axes x_ned = z, y_ned = x, z_ned = y; the body's
    forward/right/down axes are the camera's z/x/y axes."""
    out = np.zeros_like(T_wc)
    perm = [2, 0, 1]                                  # NED component k = our component perm[k]
    for n, T in enumerate(T_wc):
        R, t = T[:3, :3], T[:3, 3]
        fwd, right, down = R[:, 2], R[:, 0], R[:, 1]   # camera axes in our world
        out[n, :3, :3] = np.stack([fwd[perm], right[perm], down[perm]], 1)
        out[n, :3, 3] = t[perm]
        out[n, 3, 3] = 1.0
    return out


def _write_tartanair(root, seq: SyntheticSequence, depth: bool = True) -> None:
    (root / "image_left").mkdir(parents=True)
    if depth:
        (root / "depth_left").mkdir()
    for i in range(len(seq)):
        image, d = seq.render(i)
        assert cv2.imwrite(str(root / "image_left" / f"{i:06d}_left.png"),
                           cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        if depth:
            np.save(root / "depth_left" / f"{i:06d}_left_depth.npy", d.astype(np.float32))
    np.savetxt(root / "pose_left.txt", matrices_to_poses(_to_ned(seq.matrices)), fmt="%.17g")


@pytest.fixture(scope="module")
def tartanair(tmp_path_factory):
    root = tmp_path_factory.mktemp("tartanair")
    seqs = {"abandonedfactory/Easy/P000": _tartanair_sequence(3, 8),
            "abandonedfactory/Easy/P001": _tartanair_sequence(4, 6)}
    for rel, seq in seqs.items():
        _write_tartanair(root / rel, seq)
    return root, list(seqs.values())


def _cfg(root, **over):
    base = dict(threads=1, data__val_sequences=0, data__source="tartanair",
                data__tartanair_root=str(root))
    base.update(over)
    return TrainConfig.from_preset("tiny", **base)


def test_tartanair_windows_have_the_generators_poses(tartanair):
    root, seqs = tartanair
    sampler = WindowSampler(_cfg(root).data)
    assert len(sampler.sequences) == 2                       # both trajectories found
    assert [len(s) for s in sampler.sequences] == [8, 6]
    cam = sampler.sequences[0].camera
    assert (cam.width, cam.height) == (W_NET, H_NET)
    assert np.allclose(cam.intrinsics, Camera(TARTANAIR_INTRINSICS, W_IMG, H_IMG)
                       .resized(W_NET, H_NET).intrinsics)
    for s, seq in enumerate(seqs):
        win = sampler.window(s, 1, 2)
        assert win.frames == (1, 3, 5)
        assert win.images.shape == (3, 3, H_NET, W_NET) and win.depth.shape == (H_NET, W_NET)
        got = poses_to_matrices(win.poses_wc.numpy())
        np.testing.assert_allclose(got, seq.matrices[[1, 3, 5]], atol=1e-6)
    # the NED conversion is not a no-op: the file's poses differ from ours
    raw = np.loadtxt(root / "abandonedfactory/Easy/P000/pose_left.txt")
    assert np.abs(poses_to_matrices(raw) - seqs[0].matrices).max() > 0.1
    # random windows: poses of the drawn frames
    for step in range(5):
        win = sampler.sample(step)
        got = poses_to_matrices(win.poses_wc.numpy())
        np.testing.assert_allclose(got, seqs[win.sequence].matrices[list(win.frames)],
                                   atol=1e-6)


def test_depth_correspondences_match_the_exact_ones(tartanair):
    root, seqs = tartanair
    sampler = WindowSampler(_cfg(root).data)
    seq = seqs[0]
    # the generator at the sampler's working resolution: same scene, poses, camera
    small = SyntheticSequence(seq.scene, sampler.sequences[0].camera, seq.matrices,
                              seq.timestamps)
    win = sampler.window(0, 0, 3)                            # frames 0, 3, 6
    _, exact_depth = small.render(0)
    rel = np.abs(win.depth.numpy() - exact_depth) / exact_depth
    assert np.median(rel) < 0.02                           # nearest-neighbour resized depth
    for k, j in enumerate(win.frames[1:]):
        exact = small.correspondences(0, j)
        valid = win.corr_valid[k].numpy()
        coords = win.corr_coords[k].numpy()
        both = valid & exact.valid
        flow = np.linalg.norm(exact.flow, axis=-1)[exact.valid]
        assert np.median(flow) > 1.0                       # the frames really moved
        err = np.linalg.norm(coords - exact.coords, axis=-1)[both]
        assert np.median(err) < 0.05, np.median(err)
        assert np.percentile(err, 99) < 0.5 and err.max() < 1.5
        # valid fraction: near the generator's (in view and not occluded)
        assert 0.7 < valid.mean() < 1.0
        assert abs(valid.mean() - exact.valid.mean()) < 0.02
        assert (valid & ~exact.valid).mean() < 0.01       # few false matches
        assert (exact.valid & ~valid).mean() < 0.02       # few dropped matches
        assert np.all(coords[~valid] == 0)


def test_tartanair_without_depth_is_an_error(tmp_path):
    seq = _tartanair_sequence(5, 4)
    _write_tartanair(tmp_path / "P000", seq, depth=False)
    sampler = WindowSampler(_cfg(tmp_path).data)
    with pytest.raises(ValueError, match="needs depth maps"):
        sampler.sample(0)
    with pytest.raises(FileNotFoundError):
        WindowSampler(_cfg(tmp_path / "nowhere").data)


def test_two_training_steps_on_tartanair(tartanair, tmp_path):
    root, _ = tartanair
    tr = Trainer(_cfg(root, steps=2), tmp_path, progress=False)
    rows = tr.train()
    assert len(rows) == 2 and tr.step == 2
    for r in rows:
        assert r["phase"] == "joint"
        for key in ("loss", "loss_pose", "loss_match_hat", "grad_norm"):
            assert np.isfinite(r[key]), (key, r)
        assert r["loss_pose"] > 0 and r["num_matches"] >= 0
    ck = torch.load(tmp_path / "model.pt", weights_only=True)
    assert ck["config"]["data"]["source"] == "tartanair" and ck["step"] == 2
