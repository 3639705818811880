"""Eq. 10 (pose) and eq. 11 (match) losses, the training config and the data helpers."""

import math

import numpy as np
import pytest
import torch

from mambavo.geometry import se3_compose, se3_exp
from mambavo.train.config import TrainConfig
from mambavo.train.data import correspondences_from_depth
from mambavo.train.losses import match_loss, pair_indices, pose_errors, pose_loss


def _random_poses(n, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return se3_exp(torch.randn(n, 6, generator=g, dtype=dtype) * 0.5)


def _rot_z(theta):
    return torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2)],
                        dtype=torch.float64)


def test_pose_loss_zero_at_ground_truth_and_gauge_invariant():
    gt = _random_poses(5, 0)
    assert float(pose_loss(gt, gt, eps=0.0)) == pytest.approx(0.0, abs=1e-12)
    # a common change of world frame leaves relative poses unchanged
    G = _random_poses(1, 1).expand(5, 7)
    assert float(pose_loss(se3_compose(G, gt), gt, eps=0.0)) == pytest.approx(0.0, abs=1e-9)
    pred = se3_compose(gt, se3_exp(torch.full((5, 6), 0.01, dtype=torch.float64)))
    assert float(pose_loss(pred, gt)) > 1e-3


def test_pose_loss_known_values():
    ident = torch.tensor([[0, 0, 0, 0, 0, 0, 1.0]] * 2, dtype=torch.float64)
    pred = ident.clone()
    pred[1, 0] = 0.3                                     # camera 1 moved 0.3 along x
    assert float(pose_loss(pred, ident, eps=0.0)) == pytest.approx(0.3)
    rot = torch.stack([ident[0], _rot_z(0.2)])
    assert float(pose_loss(rot, ident, eps=0.0)) == pytest.approx(0.2)
    # three frames, only frame 2 off by 0.1 m: pairs (0,2) and (1,2) -> 0.2 summed
    ident3 = torch.tensor([[0, 0, 0, 0, 0, 0, 1.0]] * 3, dtype=torch.float64)
    p3 = ident3.clone()
    p3[2, 1] = 0.1
    assert float(pose_loss(p3, ident3, eps=0.0)) == pytest.approx(0.2)
    assert float(pose_loss(p3, ident3, eps=0.0, reduction="mean")) == pytest.approx(0.2 / 3)
    assert float(pose_loss(p3, ident3, eps=0.0, pairs="ordered")) == pytest.approx(0.4)
    xi = pose_errors(p3, ident3)
    assert xi.shape == (3, 6)
    assert xi[2].tolist() == pytest.approx([0.0, 0.1, 0.0, 0.0, 0.0, 0.0])


def test_pose_loss_gradient_matches_finite_differences():
    gt = _random_poses(4, 2)
    base = se3_compose(gt, se3_exp(torch.randn(4, 6, dtype=torch.float64,
                                               generator=torch.Generator().manual_seed(3))
                                   * 0.1))
    xi = torch.zeros(4, 6, dtype=torch.float64, requires_grad=True)
    torch.autograd.gradcheck(lambda d: pose_loss(se3_compose(se3_exp(d), base), gt),
                             (xi,), eps=1e-6, atol=1e-6)


def test_match_loss_known_values():
    pred = torch.zeros(1, 2, dtype=torch.float64)
    gt = torch.tensor([[3.0, 4.0]], dtype=torch.float64)
    ones = torch.ones(1, 2, dtype=torch.float64)
    assert float(match_loss(pred, gt, ones, eps=0.0)) == pytest.approx(5.0)
    w = torch.tensor([[4.0, 1.0]], dtype=torch.float64)
    assert float(match_loss(pred, gt, w, eps=0.0)) == pytest.approx(math.sqrt(52.0))
    # normalised: w / mean(w) = (1.6, 0.4)
    assert float(match_loss(pred, gt, w, normalize_weights=True, eps=0.0)) == \
        pytest.approx(math.sqrt(1.6 * 9 + 0.4 * 16))
    # two edges, the second invalid / too far
    pred2 = torch.zeros(2, 2, dtype=torch.float64)
    gt2 = torch.tensor([[3.0, 4.0], [30.0, 40.0]], dtype=torch.float64)
    w2 = torch.ones(2, 2, dtype=torch.float64)
    assert float(match_loss(pred2, gt2, w2, eps=0.0)) == pytest.approx(55.0)
    assert float(match_loss(pred2, gt2, w2, torch.tensor([True, False]), eps=0.0)) == \
        pytest.approx(5.0)
    assert float(match_loss(pred2, gt2, w2, max_error=10.0, eps=0.0)) == pytest.approx(5.0)
    assert float(match_loss(pred2, gt2, w2, reduction="mean", eps=0.0)) == pytest.approx(27.5)


def test_match_loss_gradients():
    pred = torch.tensor([[1.0, 2.0], [0.5, -1.0]], dtype=torch.float64, requires_grad=True)
    gt = torch.tensor([[0.0, 0.0], [2.0, 1.0]], dtype=torch.float64)
    w = torch.tensor([[0.3, 0.9], [0.6, 0.2]], dtype=torch.float64, requires_grad=True)
    torch.autograd.gradcheck(lambda p, ww: match_loss(p, gt, ww), (pred, w))
    torch.autograd.gradcheck(lambda p, ww: match_loss(p, gt, ww, normalize_weights=True),
                             (pred, w))
    match_loss(pred, gt, w).backward()
    assert (w.grad > 0).all()          # unnormalised: every w is pushed down
    with pytest.raises(ValueError):
        match_loss(pred, gt[:1], w)
    with pytest.raises(TypeError):
        match_loss(pred.tolist(), gt, w)


def test_pair_indices():
    i, j = pair_indices(3)
    assert list(zip(i.tolist(), j.tolist())) == [(0, 1), (0, 2), (1, 2)]
    assert pair_indices(3, "ordered")[0].numel() == 6
    with pytest.raises(ValueError):
        pair_indices(3, "all")


def test_correspondences_from_depth_match_the_synthetic_generator():
    from mambavo.data.synthetic import make_sequence

    seq = make_sequence(seed=3, num_frames=6, width=64, height=48)
    (_, d0), (_, d4) = seq.render(0), seq.render(4)
    exact = seq.correspondences(0, 4)
    c = seq.camera
    coords, ok = correspondences_from_depth(d0, d4, seq.matrices[0], seq.matrices[4],
                                            (c.fx, c.fy, c.cx, c.cy))
    both = ok & exact.valid
    assert both.sum() > 0.6 * exact.valid.sum()
    assert np.abs(coords[both] - exact.coords[both]).max() < 1e-6


def test_config_presets_overrides_and_round_trip():
    cfg = TrainConfig.from_preset("tiny", steps=5, optim__lr=1e-3, tap={"grad_weight": False})
    assert (cfg.steps, cfg.optim.lr, cfg.tap.grad_weight) == (5, 1e-3, False)
    back = TrainConfig.from_dict(cfg.to_dict())
    assert back.to_dict() == cfg.to_dict() and back.preset == "tiny"
    net = cfg.net_config()
    assert net.gmm.dim == 16 and net.k == 16 and net.gmm.window >= cfg.data.window - 1
    assert TrainConfig.from_preset("default").net_config().gmm.dim == 64
    for bad in ({"steps": -1}, {"optim__lr": 0.0}, {"tap__grad_every": 0},
                {"data__width": 100}, {"device": "tpu"}, {"nonsense": 1},
                {"optim__nonsense": 1}):
        with pytest.raises(ValueError):
            TrainConfig.from_preset("tiny", **bad)
    with pytest.raises(ValueError):
        TrainConfig.from_preset("huge")
