"""DistributedDataParallel on CPU: 2 processes, gloo, tiny model, a few steps."""

import csv

import torch

from mambavo.train.config import TrainConfig
from mambavo.train.trainer import spawn_local


def test_ddp_gloo_two_processes_stay_in_sync(tmp_path):
    cfg = TrainConfig.from_preset("tiny", steps=3, threads=1, tap__grad_every=2,
                                  data__val_sequences=0)
    spawn_local(cfg, tmp_path, nprocs=2)
    a = torch.load(tmp_path / "rank0_params.pt", weights_only=True)
    b = torch.load(tmp_path / "rank1_params.pt", weights_only=True)
    assert a["step"] == b["step"] == 3
    assert torch.equal(a["params"], b["params"])          # gradients were all-reduced
    from mambavo.train.model import WindowModel

    init = torch.cat([p.detach().reshape(-1) for p in WindowModel.from_config(cfg).parameters()])
    assert not torch.equal(init, a["params"])             # and training moved them
    with open(tmp_path / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [0, 1, 2]     # rank 0 alone writes the log
    ck = torch.load(tmp_path / "model.pt", weights_only=True)
    flat = torch.cat([v.reshape(-1) for k, v in ck["model"].items()
                      if not k.startswith("_")])
    assert flat.numel() >= a["params"].numel()
