"""CI-sized end-to-end training: the loss decreases, checkpoints reload to identical
outputs, resuming equals an uninterrupted run, the CLI entry point works."""

import csv

import numpy as np
import pytest
import torch

from mambavo.train.config import TrainConfig
from mambavo.train.trainer import LOG_COLUMNS, Trainer, load_model, lr_factor


def _tiny(**over):
    base = dict(threads=1, data__val_sequences=0)
    base.update(over)
    return TrainConfig.from_preset("tiny", **base)


def _eval(trainer, steps):
    out = []
    with torch.no_grad():
        for s in steps:
            L = trainer.model(trainer.sampler.sample(s), "joint", trainer.cfg.loss, seed=s)
            out.append([float(L["pose"]), float(L["match_hat"])])
    return np.mean(out, 0)


def test_training_decreases_loss_and_checkpoint_reloads(tmp_path):
    cfg = _tiny(steps=24, data__val_sequences=1)
    tr = Trainer(cfg, tmp_path, progress=False)
    held_out = range(1000, 1006)            # windows never drawn by steps 0..23
    before = _eval(tr, held_out)
    rows = tr.train()
    after = _eval(tr, held_out)
    assert len(rows) == 24 and tr.step == 24
    assert after[0] < 0.8 * before[0], (before, after)     # pose loss (eq. 10)
    assert after[1] < 0.9 * before[1], (before, after)     # match loss (eq. 11)
    with open(tmp_path / "log.csv", newline="") as f:
        log = list(csv.DictReader(f))
    assert list(log[0]) == list(LOG_COLUMNS) and len(log) == 24
    assert all(float(r["lambda"]) > 0 and float(r["grad_weight"]) > 0 for r in log)
    assert log[-1]["val_ate"] != "" and np.isfinite(float(log[-1]["val_ate"]))
    # checkpoints: plain state dicts, weights_only loading, identical outputs
    for name in ("model.pt", "last.pt"):
        ck = torch.load(tmp_path / name, weights_only=True)
        assert ck["step"] == 24 and ck["config"]["preset"] == "tiny"
    model = load_model(tmp_path / "model.pt")
    window = tr.sampler.sample(2000)
    tr.model.eval()
    with torch.no_grad():
        a = tr.model.run(window, seed=5)
        b = model.run(window, seed=5)
    assert torch.equal(a.poses_wc, b.poses_wc)
    assert torch.equal(a.refined, b.refined) and torch.equal(a.weights, b.weights)
    assert not torch.equal(a.poses_wc, a.poses_wc_init)     # the BA moved the poses


def test_resume_equals_uninterrupted(tmp_path):
    cfg = _tiny(steps=6, pretrain_steps=2, ckpt_every=1, tap__grad_every=2,
                optim__warmup=2, optim__min_lr_ratio=0.1)
    full = Trainer(cfg, tmp_path / "full", progress=False)
    full.train()
    part = Trainer(cfg, tmp_path / "part", progress=False)
    part.train(steps=3)
    resumed = Trainer(cfg, tmp_path / "part", resume=True, progress=False)
    assert resumed.step == 3
    resumed.train()
    sa, sb = full.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert full.tap.state_dict() == resumed.tap.state_dict()
    with open(tmp_path / "full" / "log.csv") as f1, open(tmp_path / "part" / "log.csv") as f2:
        r1, r2 = list(csv.DictReader(f1)), list(csv.DictReader(f2))
    assert [r["loss"] for r in r1] == [r["loss"] for r in r2] and len(r1) == 6
    assert [r["phase"] for r in r1] == ["pretrain"] * 2 + ["joint"] * 4


def test_lr_schedule_and_bad_arguments(tmp_path):
    cfg = _tiny(steps=12, pretrain_steps=4, optim__warmup=2, optim__min_lr_ratio=0.1)
    f = [lr_factor(s, cfg) for s in range(12)]
    assert f[0] == pytest.approx(0.5) and f[1] == pytest.approx(1.0)       # pre-training
    assert f[3] == pytest.approx(0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * 1 / 2)))
    assert f[4] == pytest.approx(0.5) and f[5] == pytest.approx(1.0)       # joint warm-up
    assert f[11] == pytest.approx(0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * 5 / 6)))
    with pytest.raises(TypeError):
        Trainer({"steps": 3}, tmp_path)
    torch.save({"x": 1}, tmp_path / "bad.pt")
    with pytest.raises(ValueError):
        load_model(tmp_path / "bad.pt")


def test_cli_train_subcommand(tmp_path):
    from mambavo.cli import main

    rc = main(["train", "--preset", "tiny", "--steps", "2", "--out", str(tmp_path),
               "--threads", "1", "--no-progress", "--no-tap", "--set", "data__val_sequences=0"])
    assert rc == 0
    ck = torch.load(tmp_path / "model.pt", weights_only=True)
    assert ck["step"] == 2
    assert ck["config"]["tap"]["grad_weight"] is False
    assert ck["config"]["tap"]["history_balance"] is False
    rc = main(["train", "--preset", "tiny", "--steps", "3", "--out", str(tmp_path),
               "--threads", "1", "--no-progress", "--resume", "--no-tap",
               "--set", "data__val_sequences=0"])
    assert rc == 0 and torch.load(tmp_path / "last.pt", weights_only=True)["step"] == 3
