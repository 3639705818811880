"""Mixed precision (``cfg.amp``) on CPU: the networks run under bfloat16 autocast, the
coordinate stages, sampling, PnP and BA do not, the losses and gradients stay close to the
float32 step, and checkpoint/resume is exact."""

import argparse
import csv

import numpy as np
import pytest
import torch
from torch import nn

import mambavo.nets.common as nets_common
from mambavo.geometry import se3_matrix
from mambavo.train.cli import add_arguments, config_from_args
from mambavo.train.config import TrainConfig
from mambavo.train.model import WindowModel
from mambavo.train.trainer import Trainer

LAYERS = (nn.Linear, nn.Conv1d, nn.Conv2d)


def _tiny(**over):
    base = dict(threads=1, data__val_sequences=0)
    base.update(over)
    return TrainConfig.from_preset("tiny", **base)


def _grads(model):
    return torch.cat([p.grad.reshape(-1) for p in model.parameters() if p.grad is not None])


def _cos(a, b):
    return float(torch.nn.functional.cosine_similarity(a.double(), b.double(), 0))


class _Spy:
    """Output dtypes of every Linear/Conv layer, the map/point dtypes of every bilinear
    sample, and whether the BA ran under autocast."""

    def __init__(self, model, monkeypatch):
        self.layers, self.samples, self.ba = {}, [], []
        for name, mod in model.named_modules():
            if isinstance(mod, LAYERS):
                mod.register_forward_hook(
                    lambda m, i, o, name=name: self.layers.setdefault(name, set()).add(o.dtype))
        model.ba.register_forward_pre_hook(
            lambda m, args: self.ba.append((torch.is_autocast_enabled("cpu"),
                                            {args[k].dtype for k in (0, 2, 7, 8)})))
        orig = nets_common.sample_bilinear

        def sample(fmap, batch, points, stride):
            self.samples.append((fmap.dtype, points.dtype))
            return orig(fmap, batch, points, stride)

        monkeypatch.setattr(nets_common, "sample_bilinear", sample)


def test_amp_step_on_cpu_runs_bfloat16_and_matches_fp32(tmp_path, monkeypatch):
    cfg = _tiny(steps=2, pretrain_steps=1)
    assert cfg.amp is False                                  # off unless asked for
    amp = Trainer(cfg.replace(amp=True), tmp_path / "amp", progress=False)
    spy = _Spy(amp.model, monkeypatch)
    fp32 = Trainer(cfg, tmp_path / "fp32", progress=False)
    assert amp.model.amp and not fp32.model.amp

    # step 0: GIM pre-training (matcher losses)
    r_bf = amp.train_step()
    g_bf = _grads(amp.model)
    n_bf16 = len(spy.layers)
    r_32 = fp32.train_step()
    g_32 = _grads(fp32.model)
    assert np.isfinite(r_bf["loss"]) and np.isfinite(r_bf["grad_norm"])
    assert torch.isfinite(g_bf).all()
    assert r_bf["loss"] == pytest.approx(r_32["loss"], rel=0.01), (r_bf["loss"], r_32["loss"])
    assert _cos(g_bf, g_32) > 0.98
    assert r_bf["loss"] != r_32["loss"]                      # it did run differently
    assert n_bf16 > 0 and all(d == {torch.bfloat16} for d in spy.layers.values())

    # step 1: joint (GIM + GMM + BA): every network layer in bfloat16, sampling in float32,
    # the BA outside autocast in float64
    spy.layers.clear()
    r_bf = amp.train_step()
    for key in ("loss", "loss_pose", "loss_match_hat", "grad_norm"):
        assert np.isfinite(r_bf[key]), key
    assert torch.isfinite(_grads(amp.model)).all()
    assert all(d == {torch.bfloat16} for d in spy.layers.values()), spy.layers
    for prefix in ("gim.matcher.backbone", "gim.matcher.transformer", "gim.context",
                   "gim.fusion", "gmm."):
        assert any(n.startswith(prefix) for n in spy.layers), prefix
    assert spy.samples and set(spy.samples) == {(torch.float32, torch.float32)}
    assert spy.ba and all(not on and d == {torch.float64} for on, d in spy.ba)


def test_amp_coordinates_and_losses_close_to_fp32():
    cfg = _tiny()
    model = WindowModel.from_config(cfg)
    from mambavo.train.data import WindowSampler

    sampler = WindowSampler(cfg.data)
    for step in (0, 2):
        win = sampler.sample(step)
        T_wc = se3_matrix(win.poses_wc).numpy()
        T_cw = np.linalg.inv(T_wc) @ T_wc[0]
        # the true poses as the initialisation: PnP on a few untrained matches is chaotic
        # (a 1 px change of one match moves it by centimetres), the networks are not
        model._pnp = lambda allm, depth, K, seed: (T_cw, np.ones(len(T_cw) - 1, bool))
        res = {}
        for amp in (False, True):
            model.amp = amp
            model.zero_grad()
            L = model(win, "joint", cfg.loss, seed=step)
            (L["pose"] + L["match_hat"]).backward()
            with torch.no_grad():
                out = model.run(win, seed=step)
            res[amp] = (float(L["pose"].detach()), float(L["match_hat"].detach()), _grads(model), out)
        (p32, m32, g32, o32), (pbf, mbf, gbf, obf) = res[False], res[True]
        assert obf.poses_wc.dtype == torch.float64 and obf.refined.dtype == torch.float64
        ma, mb = o32.matcher.matches, obf.matcher.matches
        assert mb.p_t.dtype == torch.float32 and mb.p_r.dtype == torch.float32
        # sub-pixel coordinates, not rounded to bfloat16's grid (0.25 px at 32-64 px)
        pt = mb.p_t[mb.mask]
        assert (pt.to(torch.bfloat16).float() != pt).float().mean() > 0.5
        if torch.equal(ma.mask, mb.mask):
            # The fine stage's best reference pixel is an argmax over a 10 x 10 window: on
            # the untrained network a near-tie can flip under bfloat16 (seen for 1 match
            # in 20 with torch 2.16), so most, not all, must agree; where they agree the
            # sub-pixel targets must be close.
            same = (ma.p_r == mb.p_r).all(-1) & ma.mask
            assert float(same.sum()) >= 0.9 * float(ma.mask.sum())
            assert float((ma.p_t - mb.p_t)[same].norm(dim=-1).median()) < 0.05
        assert mbf == pytest.approx(m32, rel=0.1), (mbf, m32)
        assert pbf == pytest.approx(p32, rel=0.3), (pbf, p32)
        assert _cos(gbf, g32) > 0.95


def test_amp_checkpoint_and_resume(tmp_path):
    cfg = _tiny(steps=4, pretrain_steps=1, ckpt_every=1, amp=True)
    full = Trainer(cfg, tmp_path / "full", progress=False)
    full.train()
    part = Trainer(cfg, tmp_path / "part", progress=False)
    part.train(steps=2)
    ck = torch.load(tmp_path / "part" / "last.pt", weights_only=True)
    assert ck["step"] == 2 and ck["config"]["amp"] is True
    resumed = Trainer(TrainConfig.from_dict(ck["config"]), tmp_path / "part", resume=True,
                      progress=False)
    assert resumed.step == 2 and resumed.model.amp
    resumed.train()
    sa, sb = full.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert all(v.dtype == torch.float32 for v in sb.values() if v.is_floating_point())
    with open(tmp_path / "full" / "log.csv") as f1, open(tmp_path / "part" / "log.csv") as f2:
        r1, r2 = list(csv.DictReader(f1)), list(csv.DictReader(f2))
    assert len(r1) == 4 and [r["loss"] for r in r1] == [r["loss"] for r in r2]
    assert all(np.isfinite(float(r["loss"])) for r in r1)


def test_amp_options():
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert config_from_args(p.parse_args(["--out", "x"])).amp is False
    assert config_from_args(p.parse_args(["--out", "x", "--amp"])).amp is True
    assert config_from_args(p.parse_args(["--out", "x", "--preset", "paper"])).amp is True
    assert config_from_args(p.parse_args(["--out", "x", "--preset", "paper",
                                          "--no-amp"])).amp is False
    with pytest.raises(SystemExit):
        p.parse_args(["--out", "x", "--amp", "--no-amp"])


def test_amp_matcher_path_equals_the_matcher_in_float32():
    """The AMP path (layers under autocast, SemiDenseMatcher's coordinate stages cast to
    float32 with autocast off) gives the float32 matcher's output exactly when autocast
    itself is switched off: the casts change nothing for float32 maps."""
    import contextlib

    from mambavo.nets.losses import build_targets
    from mambavo.train.data import WindowSampler

    cfg = _tiny()
    model = WindowModel.from_config(cfg)
    win = WindowSampler(cfg.data).sample(0)
    targets = build_targets(win.corr_coords, win.corr_valid)
    model.amp = False
    ref = model._match(win.images, targets)
    model.amp = True
    model._autocast = lambda device: contextlib.nullcontext()
    got = model._match(win.images, targets)
    assert ref.matches.mask.any()
    for name in ("conf", "log_conf", "b", "i", "j", "fine_logp", "fine_pred"):
        assert torch.equal(getattr(ref, name), getattr(got, name)), name
    for name in ("p_r", "p_t", "conf", "mask"):
        assert torch.equal(getattr(ref.matches, name), getattr(got.matches, name)), name
    assert torch.equal(ref.fine0.data, got.fine0.data) and ref.coarse_hw == got.coarse_hw
