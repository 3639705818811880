"""GMMRefiner (mambavo.refine): shapes, determinism, history state, masking, eviction, bad
input, and the shipped weights on exact synthetic correspondences."""

import numpy as np
import pytest
import torch

from mambavo.refine import GMMRefiner
from mambavo.train import TrainConfig, WindowModel
from mambavo.train.trainer import default_weights_path


# The small networks are timed and compared on one thread (results do not depend on it).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _checkpoint(path, corr_radius=2):
    base = TrainConfig.from_preset("tiny")
    over = {k: dict(v) for k, v in base.model.net_overrides.items()}
    over["gmm"]["corr_radius"] = corr_radius
    cfg = base.replace(model__net_overrides=over)
    model = WindowModel.from_config(cfg)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():   # non-trivial Δp and correlation embedding (zero-initialised)
        lin = model.gmm.head.delta[2]
        lin.weight.copy_(torch.randn(lin.weight.shape, generator=g))
        if model.gmm.corr_embed is not None:
            last = model.gmm.corr_embed.mlp[2]
            last.weight.copy_(0.3 * torch.randn(last.weight.shape, generator=g))
    torch.save({"format": 1, "step": 0, "config": cfg.to_dict(),
                "model": model.state_dict()}, path)
    return path


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return _checkpoint(tmp_path_factory.mktemp("refine") / "tiny.pt")


def _images(seed=0, n=4, h=48, w=64):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (h + 8, w + 8)).astype(np.float32)
    import cv2

    base = cv2.GaussianBlur(base, (5, 5), 1.0)
    return [np.clip(base[k:k + h, k:k + w], 0, 255).astype(np.uint8) for k in range(n)]


def _tracks(n=20, seed=1, h=48, w=64):
    rng = np.random.default_rng(seed)
    uv = np.c_[rng.uniform(4, w - 5, n), rng.uniform(4, h - 5, n)]
    return uv, np.arange(100, 100 + n)


def test_shapes_dtypes_and_empty(ckpt):
    r = GMMRefiner(ckpt)
    imgs = _images()
    uv, ids = _tracks()
    out, w = r.refine(imgs[0], imgs[1], uv, uv + 1.0, ids)
    assert out.shape == (20, 2) and out.dtype == np.float64
    assert w.shape == (20,) and np.all((w >= 0) & (w <= 1))
    assert np.all(np.isfinite(out)) and not np.allclose(out, uv + 1.0)
    assert np.all(np.abs(out - (uv + 1.0)) <= r.max_delta_px + 1e-9)
    assert r.num_tracks == 20
    e_uv, e_w = r.refine(imgs[0], imgs[2], np.zeros((0, 2)), np.zeros((0, 2)),
                         np.zeros(0, np.int64))
    assert e_uv.shape == (0, 2) and e_w.shape == (0,)


def test_deterministic_and_history_carried(ckpt):
    imgs = _images()
    uv, ids = _tracks()
    runs = []
    for _ in range(2):
        r = GMMRefiner(ckpt)
        runs.append([r.refine(imgs[0], imgs[k], uv, uv + 0.5 * k, ids) for k in (1, 2, 3)])
    for a, b in zip(*runs):
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    # the same frame with and without history differs; reset() forgets it
    r = GMMRefiner(ckpt)
    first = r.refine(imgs[0], imgs[1], uv, uv + 0.5, ids)
    again = r.refine(imgs[0], imgs[1], uv, uv + 0.5, ids)
    assert not np.allclose(first[0], again[0])
    r.reset()
    assert r.num_tracks == 0 and r.frame == 0
    fresh = r.refine(imgs[0], imgs[1], uv, uv + 0.5, ids)
    assert np.array_equal(first[0], fresh[0]) and np.array_equal(first[1], fresh[1])


def test_masked_observations_change_nothing(ckpt):
    imgs = _images()
    uv, ids = _tracks()
    ra, rb = GMMRefiner(ckpt), GMMRefiner(ckpt)
    a = ra.refine(imgs[0], imgs[1], uv, uv + 1.0, ids)
    bad_ref = np.r_[uv, [[10.0, 10.0], [np.nan, 5.0]]]
    bad_t = np.r_[uv + 1.0, [[500.0, 10.0], [12.0, 12.0]]]     # outside, non-finite ref
    b = rb.refine(imgs[0], imgs[1], bad_ref, bad_t, np.r_[ids, [7, 8]])
    assert np.allclose(b[0][:20], a[0], atol=1e-6) and np.allclose(b[1][:20], a[1], atol=1e-6)
    assert np.array_equal(b[0][20:], bad_t[20:]) and np.all(b[1][20:] == 0)
    assert rb.num_tracks == 20 and 7 not in rb.track_ids() and 8 not in rb.track_ids()


def test_state_of_unseen_tracks_is_evicted(ckpt):
    imgs = _images(n=4)
    r = GMMRefiner(ckpt, max_age=2)
    uv, ids = _tracks(10)
    r.refine(imgs[0], imgs[1], uv, uv, ids)                 # frame 1: ids 100..109
    uv2, ids2 = _tracks(6, seed=5)
    ids2 = ids2 + 1000
    r.refine(imgs[0], imgs[2], uv2, uv2, ids2)              # frame 2: others only
    assert set(r.track_ids()) == set(ids) | set(ids2)
    r.refine(imgs[0], imgs[3], uv2, uv2, ids2)              # frame 3: ids unseen for 2
    assert set(r.track_ids()) == set(ids2)
    # bounded memory: fresh ids every frame never exceed max_age frames' worth
    for k in range(8):
        u, i = _tracks(5, seed=10 + k)
        r.refine(imgs[0], imgs[1 + k % 3], u, u, i + 10_000 * (k + 1))
        assert r.num_tracks <= 2 * 6


def test_checkpoint_without_correlation(tmp_path):
    r = GMMRefiner(_checkpoint(tmp_path / "plain.pt", corr_radius=0))
    imgs = _images()
    uv, ids = _tracks()
    out, w = r.refine(imgs[0], imgs[1], uv, uv, ids)
    assert out.shape == (20, 2) and np.all(np.isfinite(out)) and w.shape == (20,)


def test_bad_input(ckpt, tmp_path):
    r = GMMRefiner(ckpt)
    imgs = _images()
    uv, ids = _tracks()
    with pytest.raises(ValueError, match="gray_ref and gray_t"):
        r.refine(imgs[0], imgs[1][:40], uv, uv, ids)
    with pytest.raises(ValueError, match="gray_t"):
        r.refine(imgs[0], np.dstack([imgs[1]] * 3), uv, uv, ids)
    with pytest.raises(TypeError, match="gray_ref"):
        r.refine(imgs[0].tolist(), imgs[1], uv, uv, ids)
    with pytest.raises(TypeError, match="gray_t"):
        r.refine(imgs[0], imgs[1].astype(np.int32), uv, uv, ids)
    with pytest.raises(ValueError, match="uv_t"):
        r.refine(imgs[0], imgs[1], uv, uv[:5], ids)
    with pytest.raises(ValueError, match="uv_ref"):
        r.refine(imgs[0], imgs[1], uv[:, :1], uv, ids)
    with pytest.raises(ValueError, match="unique"):
        r.refine(imgs[0], imgs[1], uv, uv, np.zeros(20, np.int64))
    with pytest.raises(TypeError, match="track_ids"):
        r.refine(imgs[0], imgs[1], uv, uv, ids.astype(float))
    with pytest.raises(ValueError, match="weights"):
        GMMRefiner(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="max_age"):
        GMMRefiner(ckpt, max_age=0)
    with pytest.raises(ValueError, match="work_size"):
        GMMRefiner(ckpt, work_size=(50, 64))
    assert r.num_tracks == 0 and r.frame == 0     # rejected calls change no state


@pytest.mark.skipif(not default_weights_path().is_file(), reason="no shipped weights")
def test_shipped_weights_refine_noisy_and_keep_exact_correspondences():
    """Measured with the shipped weights (320x240, 2 x 3 frames): exact correspondences
    come back 0.77 px off on average (the refinement is not a no-op on exact input),
    σ = 2 px noisy ones go from 2.5 to 1.7 px. The test bounds the first and asks the
    second to improve by at least 15 %."""
    from mambavo.data.synthetic import make_sequence

    seq = make_sequence(seed=4000, num_frames=4, width=320, height=240, motion="slow",
                        scene="room", noise=1.0)
    gray = [seq[i].image if seq[i].image.ndim == 2 else
            seq[i].image.mean(-1).astype(np.uint8) for i in range(4)]
    ys, xs = np.mgrid[12:228:14, 12:308:14]
    uv0 = np.c_[xs.ravel(), ys.ravel()].astype(np.float64)
    ids = np.arange(len(uv0))
    rng = np.random.default_rng(0)
    exact, before, after = [], [], []
    for sigma in (0.0, 2.0):
        r = GMMRefiner()
        for j in (1, 2, 3):
            c = seq.correspondences(0, j)
            ui, vi = uv0[:, 0].astype(int), uv0[:, 1].astype(int)
            gt, ok = c.coords[vi, ui], c.valid[vi, ui]
            obs = gt[ok] + sigma * rng.normal(size=(int(ok.sum()), 2))
            out, w = r.refine(gray[0], gray[j], uv0[ok], obs, ids[ok])
            assert np.all(np.isfinite(out)) and np.all((w >= 0) & (w <= 1))
            err = np.linalg.norm(out - gt[ok], axis=1).mean()
            if sigma == 0.0:
                exact.append(err)
            else:
                before.append(np.linalg.norm(obs - gt[ok], axis=1).mean())
                after.append(err)
    assert np.mean(exact) < 1.0, exact
    assert np.mean(after) < 0.85 * np.mean(before), (before, after)
