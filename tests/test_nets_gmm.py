"""The Geometric Mamba Module (mambavo.nets.gmm): shapes, masks, causality, gradients."""

from dataclasses import replace

import pytest
import torch

from mambavo.nets import GMM, get_config, make_gmm
from mambavo.nets.config import GMMConfig


# The small networks are timed and compared on one thread (results do not depend on it).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


SMALL = GMMConfig(dim=16, heads=2, blocks=2, d_state=4, d_conv=3, expand=2, window=4)


def inputs(b, n, w, d, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    F = torch.randn(b, n, d, generator=g, dtype=dtype)
    H = torch.randn(b, n, d, generator=g, dtype=dtype)
    M = torch.randn(b, n, w, d, generator=g, dtype=dtype)
    return F, H, M


def small_gmm(dtype=torch.float64, seed=0, cfg=SMALL):
    torch.manual_seed(seed)
    return GMM(cfg).to(dtype)


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_output_shapes_for_every_preset(preset):
    cfg = get_config(preset)
    gmm = make_gmm(preset)
    d, w = cfg.token_dim, cfg.gmm.window
    n = 24 if preset == "paper" else cfg.k  # the paper preset is heavy on a CPU
    F, H, M = inputs(2, n, w, d)
    with torch.no_grad():
        H0 = gmm.init_history(F)
        out = gmm(F, H0, M)
    assert H0.shape == (2, n, d)
    assert out.delta.shape == (2, n, w + 1, 2)
    assert out.weight.shape == (2, n, w + 1, 2)
    assert out.tokens.shape == (2, n, w + 1, d)
    assert out.history.shape == out.history_hat.shape == out.matching.shape == (2, n, d)
    assert (out.weight > 0).all() and torch.isfinite(out.delta).all()


@pytest.mark.parametrize("w", [0, 1, 4])
def test_any_number_of_past_frames(w):
    gmm = small_gmm(torch.float32)
    F, H, M = inputs(1, 5, w, 16)
    out = gmm(F, H, M if w else None)
    assert out.delta.shape == (1, 5, w + 1, 2)


def test_padded_points_change_nothing_for_real_points():
    gmm = small_gmm()
    b, n, w, d = 2, 6, 4, 16
    F, H, M = inputs(b, n, w, d, torch.float64)
    edge = torch.rand(b, n, w + 1, generator=torch.Generator().manual_seed(1)) > 0.3
    edge[..., -1] = True
    ref = gmm(F, H, M, edge_mask=edge)
    # append 5 padded points full of garbage (and garbage edges)
    pad = 5
    Fp, Hp, Mp = inputs(b, pad, w, d, torch.float64, seed=9)
    F2 = torch.cat([F, 1e3 * Fp], 1)
    H2 = torch.cat([H, -1e3 * Hp], 1)
    M2 = torch.cat([M, 1e3 * Mp], 1)
    pm = torch.cat([torch.ones(b, n, dtype=torch.bool), torch.zeros(b, pad, dtype=torch.bool)],
                   1)
    e2 = torch.cat([edge, torch.ones(b, pad, w + 1, dtype=torch.bool)], 1)
    out = gmm(F2, H2, M2, point_mask=pm, edge_mask=e2)
    for name in ("delta", "weight", "tokens", "history", "history_hat", "matching"):
        a, r = getattr(out, name)[:, :n], getattr(ref, name)
        assert (a - r).abs().max().item() <= 1e-10, name
        assert getattr(out, name)[:, n:].abs().max().item() == 0.0, name
    # padded points interleaved with real ones: still no effect on the real ones
    perm = torch.randperm(n + pad, generator=torch.Generator().manual_seed(2))
    out_p = gmm(F2[:, perm], H2[:, perm], M2[:, perm], point_mask=pm[:, perm],
                edge_mask=e2[:, perm])
    inv = torch.argsort(perm)
    assert (out_p.delta[:, inv][:, :n] - ref.delta).abs().max().item() <= 1e-10


def test_masked_edges_leak_nothing():
    gmm = small_gmm()
    F, H, M = inputs(1, 4, 4, 16, torch.float64)
    edge = torch.ones(1, 4, 5, dtype=torch.bool)
    edge[0, 0, 1] = False
    edge[0, 2, [0, 3]] = False
    edge[0, 3, -1] = False  # point 3 is not observed in frame t
    ref = gmm(F, H, M, edge_mask=edge)
    M2 = M.clone()
    M2[~edge[..., :-1]] = 1e3
    F2 = F.clone()
    F2[0, 3] = -1e3
    out = gmm(F2, H, M2, edge_mask=edge)
    assert (out.delta - ref.delta).abs().max().item() <= 1e-10
    assert (out.history - ref.history).abs().max().item() <= 1e-10
    assert out.delta[~edge].abs().max().item() == 0.0
    assert out.weight[~edge].abs().max().item() == 0.0


def test_causal_over_the_window():
    """Edge (i, τ)'s outputs depend on H_{t−1} and M_σ for σ ≤ τ only."""
    gmm = small_gmm()
    F, H, M = inputs(1, 3, 4, 16, torch.float64)
    ref = gmm(F, H, M)
    for s in range(4):
        M2 = M.clone()
        M2[:, :, s:] = torch.randn_like(M2[:, :, s:]) * 3
        out = gmm(F, H, M2)
        for name in ("delta", "weight", "tokens"):
            a, r = getattr(out, name), getattr(ref, name)
            assert (a[:, :, :s] - r[:, :, :s]).abs().sum().item() <= 1e-12, (name, s)
            assert (a[:, :, s:] - r[:, :, s:]).abs().max().item() > 1e-6, (name, s)
    # the current frame's feature only reaches the last slot (and H_t)
    out = gmm(F * 2 + 1, H, M)
    assert (out.delta[:, :, :-1] - ref.delta[:, :, :-1]).abs().max().item() <= 1e-12
    assert (out.delta[:, :, -1] - ref.delta[:, :, -1]).abs().max().item() > 1e-6


def test_scan_paths_agree_in_the_gmm():
    gmm = small_gmm()
    F, H, M = inputs(2, 5, 4, 16, torch.float64)
    a = gmm(F, H, M, scan_mode="sequential")
    b = gmm(F, H, M, scan_mode="chunked")
    assert (a.delta - b.delta).abs().max().item() <= 1e-10
    assert (a.history - b.history).abs().max().item() <= 1e-10
    g32 = small_gmm(torch.float32)
    F, H, M = inputs(2, 5, 4, 16)
    a = g32(F, H, M, scan_mode="sequential")
    b = g32(F, H, M, scan_mode="parallel")
    assert (a.tokens - b.tokens).abs().max().item() <= 1e-5


def test_gradients_reach_every_parameter():
    cfg = replace(SMALL, fusion_kernel=3)
    gmm = small_gmm(torch.float32, cfg=cfg)
    F, H, M = inputs(2, 5, 4, 16)
    F.requires_grad_()
    H0 = gmm.init_history(F)
    out = gmm(F, H0, M)
    loss = out.delta.pow(2).sum() + out.weight.sum() + out.history.pow(2).sum()
    loss.backward()
    for name, p in gmm.named_parameters():
        assert p.grad is not None, name
        assert p.grad.abs().sum().item() > 0, name
    assert F.grad.abs().sum().item() > 0


def test_same_seed_same_outputs():
    F, H, M = inputs(1, 8, 10, 64)
    a, b, c = make_gmm("default", seed=5), make_gmm("default", seed=5), make_gmm("default", 6)
    with torch.no_grad():
        oa, ob, oc = a(F, H, M), b(F, H, M), c(F, H, M)
    assert torch.equal(oa.delta, ob.delta) and torch.equal(oa.history, ob.history)
    assert not torch.equal(oa.delta, oc.delta)
    state = torch.random.get_rng_state()
    make_gmm("default", seed=1)
    assert torch.equal(state, torch.random.get_rng_state())  # global RNG left alone


def test_bad_shapes_are_rejected():
    gmm = small_gmm(torch.float32)
    F, H, M = inputs(1, 3, 2, 16)
    with pytest.raises(ValueError):
        gmm(F, H[:, :2], M)
    with pytest.raises(ValueError):
        gmm(F, H, M, edge_mask=torch.ones(1, 3, 2, dtype=torch.bool))
