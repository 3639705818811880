"""Training options added for the GMM: warm start, the correlation cue, the end-point term,
the w anchor and the matcher learning-rate scale."""

import numpy as np
import pytest
import torch

from mambavo.nets.common import FeatureMap
from mambavo.nets.gim import GIM, PairFeatures
from mambavo.nets.gmm import GMM
from mambavo.nets.config import GMMConfig
from mambavo.train.config import TrainConfig
from mambavo.train.model import WindowModel
from mambavo.train.trainer import Trainer, init_weights


# The small networks are timed and compared on one thread (results do not depend on it).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _tiny(corr=0, **over):
    base = TrainConfig.from_preset("tiny", threads=1, data__val_sequences=0)
    nets = {k: dict(v) for k, v in base.model.net_overrides.items()}
    nets["gmm"]["corr_radius"] = corr
    return base.replace(model__net_overrides=nets, **over)


def test_correlation_at_matches_explicit_dot_products():
    g = torch.Generator().manual_seed(0)
    fr = FeatureMap(torch.randn(1, 8, 12, 16, generator=g), 2.0)
    ft = FeatureMap(torch.randn(1, 8, 12, 16, generator=g), 2.0)
    feats = PairFeatures(fr, ft, ft)
    p_r = torch.tensor([[[5.0, 6.0], [10.3, 4.2]]])
    p_t = torch.tensor([[[7.5, 8.0], [12.0, 9.1]]])
    c = GIM.correlation_at(feats, p_r, p_t, 1, 1.5)
    assert c.shape == (1, 2, 9)
    a = fr.sample(p_r)[0, 1]
    b = ft.sample(p_t + torch.tensor([1.5, -1.5]))[0, 1]      # dx = +1, dy = -1: index 2
    assert torch.allclose(c[0, 1, 2], (a * b).sum() / 8 ** 0.5, atol=1e-5)
    m = GIM.correlation_at(feats, p_r, p_t, 1, 1.5, torch.tensor([[True, False]]))
    assert torch.equal(m[0, 1], torch.zeros(9)) and torch.allclose(m[0, 0], c[0, 0])
    with pytest.raises(ValueError, match="radius"):
        GIM.correlation_at(feats, p_r, p_t, -1, 1.0)


def test_correlation_embed_starts_neutral_and_respects_masks():
    torch.manual_seed(0)
    cfg = GMMConfig(dim=16, heads=2, blocks=1, d_state=4, window=2, corr_radius=1)
    gmm = GMM(cfg).double()
    g = torch.Generator().manual_seed(1)
    F = torch.randn(1, 5, 16, generator=g, dtype=torch.float64)
    H = torch.randn(1, 5, 16, generator=g, dtype=torch.float64)
    corr = torch.randn(1, 5, 9, generator=g, dtype=torch.float64)
    pm = torch.tensor([[True, True, True, True, False]])
    a = gmm(F, H, point_mask=pm)
    b = gmm(F, H, point_mask=pm, corr=corr)
    assert torch.allclose(a.delta, b.delta) and torch.allclose(a.history, b.history)
    with torch.no_grad():
        gmm.corr_embed.mlp[2].weight.normal_()
    c = gmm(F, H, point_mask=pm, corr=corr)
    assert not torch.allclose(a.delta, c.delta)
    corr2 = corr.clone()
    corr2[0, 4] = 100.0                                           # a padded point's corr
    d = gmm(F, H, point_mask=pm, corr=corr2)
    assert torch.equal(c.delta, d.delta) and torch.equal(c.weight, d.weight)
    with pytest.raises(ValueError, match="corr"):
        gmm(F, H, point_mask=pm, corr=corr[..., :4])


def test_init_weights_warm_start(tmp_path):
    plain = WindowModel.from_config(_tiny(corr=0))
    path = tmp_path / "plain.pt"
    torch.save({"model": plain.state_dict(), "config": _tiny().to_dict()}, path)
    model = WindowModel.from_config(_tiny(corr=1, seed=5))
    missing = init_weights(model, path)
    assert missing and all(k.startswith("gmm.corr_embed.") for k in missing)
    for k, v in plain.state_dict().items():
        assert torch.equal(model.state_dict()[k], v)
    bad = {k: v for k, v in plain.state_dict().items()}
    key = next(k for k in bad if k.endswith("weight") and bad[k].ndim == 2)
    bad[key] = torch.zeros(3, 3)
    torch.save({"model": bad}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="shape"):
        init_weights(model, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="init_from"):
        init_weights(model, tmp_path / "none.pt")


def test_extra_losses_and_frozen_matcher(tmp_path):
    cfg = _tiny(corr=1, steps=3, loss__epe_weight=0.5, loss__weight_anchor=1.0,
                optim__matcher_lr_scale=0.0)
    tr = Trainer(cfg, tmp_path, progress=False)
    before = {k: v.clone() for k, v in tr.model.state_dict().items()}
    L = tr.model(tr.sampler.sample(0), "joint", cfg.loss)
    assert {"epe_loss", "w_anchor"} <= set(L)
    assert float(L["epe_loss"].detach()) > 0 and L["epe_loss"].requires_grad
    rows = tr.train()
    assert all(np.isfinite(float(r["loss_epe"])) for r in rows)
    after = tr.model.state_dict()
    matcher = [k for k in before if k.startswith("gim.matcher.")]
    assert matcher and all(torch.equal(before[k], after[k]) for k in matcher)
    assert not torch.equal(before["gmm.corr_embed.mlp.2.weight"],
                           after["gmm.corr_embed.mlp.2.weight"])
    with pytest.raises(ValueError, match="epe_weight"):
        _tiny(loss__epe_weight=-1.0)
    with pytest.raises(ValueError, match="matcher_lr_scale"):
        _tiny(optim__matcher_lr_scale=-0.1)


def test_observation_noise_only_in_training_mode():
    cfg = _tiny(corr=1, model__obs_noise_px=2.0)
    model = WindowModel.from_config(cfg)
    from mambavo.train.data import WindowSampler

    win = WindowSampler(cfg.data, seed=0).sample(0)
    with torch.no_grad():
        model.eval()
        a = model.run(win, seed=1)
        b = model.run(win, seed=1)
        model.train()
        c = model.run(win, seed=1)
        d = model.run(win, seed=1)
    assert torch.equal(a.p_init, b.p_init)                 # eval: no noise
    assert torch.equal(c.p_init, d.p_init)                 # noise is a function of seed
    diff = (c.p_init - a.p_init).norm(dim=-1)[a.edge_mask]
    assert float(diff.max()) > 0.1 and float(diff.max()) <= 2.0 * 3 * 2 ** 0.5 + 1e-6
    with pytest.raises(ValueError, match="obs_noise_px"):
        _tiny(model__obs_noise_px=-1.0)


def test_cli_init_and_stop_at(tmp_path):
    from mambavo.cli import main

    first = tmp_path / "a"
    rc = main(["train", "--preset", "tiny", "--steps", "6", "--stop-at", "2", "--out",
               str(first), "--threads", "1", "--no-progress", "--set",
               "data__val_sequences=0"])
    assert rc == 0
    ck = torch.load(first / "model.pt", weights_only=True)
    assert ck["step"] == 2 and ck["config"]["steps"] == 6
    second = tmp_path / "b"
    rc = main(["train", "--preset", "tiny", "--steps", "1", "--out", str(second),
               "--init", str(first / "model.pt"), "--threads", "1", "--no-progress",
               "--set", "data__val_sequences=0", "--set", "optim__lr=1e-12"])
    assert rc == 0
    a = torch.load(first / "model.pt", weights_only=True)["model"]
    b = torch.load(second / "model.pt", weights_only=True)["model"]
    key = "gim.matcher.transformer.layers.0.0.q_agg.weight"
    key = key if key in a else next(k for k in a if k.startswith("gim.matcher."))
    assert torch.allclose(a[key], b[key], atol=1e-6)          # warm-started, lr ~ 0
