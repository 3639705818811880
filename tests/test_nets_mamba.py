"""The selective scan and the Mamba blocks (mambavo.nets.mamba)."""

import pytest
import torch

from mambavo.nets.mamba import (MambaStack, mamba_ssm_available, resolve_scan_mode,
                                selective_scan)

TORCH_PATHS = ("sequential", "chunked", "parallel", "auto")


# The small networks are timed and compared on one thread (results do not depend on it).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def naive_scan(u, delta, A, B, C, D=None, z=None, h0=None):
    """The recurrence written out element by element over time (the oracle)."""
    b, d, length = u.shape
    n = A.shape[1]
    h = torch.zeros(b, d, n, dtype=u.dtype) if h0 is None else h0.clone()
    ys = []
    for t in range(length):
        da = torch.exp(delta[:, :, t, None] * A[None])
        db = delta[:, :, t, None] * B[:, None, :, t]
        h = da * h + db * u[:, :, t, None]
        y = (h * C[:, None, :, t]).sum(-1)
        if D is not None:
            y = y + D[None] * u[:, :, t]
        if z is not None:
            y = y * torch.nn.functional.silu(z[:, :, t])
        ys.append(y)
    return torch.stack(ys, -1), h


def random_inputs(b, d, n, length, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(b, d, length, generator=g, dtype=dtype)
    delta = torch.nn.functional.softplus(torch.randn(b, d, length, generator=g, dtype=dtype))
    A = -torch.exp(torch.randn(d, n, generator=g, dtype=dtype))
    B = torch.randn(b, n, length, generator=g, dtype=dtype)
    C = torch.randn(b, n, length, generator=g, dtype=dtype)
    D = torch.randn(d, generator=g, dtype=dtype)
    z = torch.randn(b, d, length, generator=g, dtype=dtype)
    h0 = torch.randn(b, d, n, generator=g, dtype=dtype)
    return u, delta, A, B, C, D, z, h0


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-10)])
@pytest.mark.parametrize("shape", [(2, 3, 4, 1), (3, 5, 4, 12), (2, 4, 3, 37), (1, 2, 2, 130)])
@pytest.mark.parametrize("mode,chunk", [("sequential", 16), ("chunked", 1), ("chunked", 4),
                                        ("chunked", 16), ("parallel", 16), ("auto", 5)])
def test_scan_matches_recurrence(dtype, tol, shape, mode, chunk):
    u, delta, A, B, C, D, z, h0 = random_inputs(*shape, dtype)
    ref, h_ref = naive_scan(u, delta, A, B, C, D, z, h0)
    y, h = selective_scan(u, delta, A, B, C, D, z, mode=mode, chunk_size=chunk, h0=h0,
                          return_state=True)
    assert y.dtype == dtype and y.shape == u.shape and h.shape == h0.shape
    assert (y - ref).abs().max().item() <= tol
    assert (h - h_ref).abs().max().item() <= tol
    # without D, z and h0
    ref2, _ = naive_scan(u, delta, A, B, C)
    assert (selective_scan(u, delta, A, B, C, mode=mode, chunk_size=chunk) - ref2
            ).abs().max().item() <= tol


def test_scan_batch_slicing_is_invisible(monkeypatch):
    """Large batches are scanned in slices; the result must not depend on the slicing."""
    import mambavo.nets.mamba as mm

    u, delta, A, B, C, D, z, _ = random_inputs(7, 3, 4, 9, torch.float64)
    full = selective_scan(u, delta, A, B, C, D, z, mode="chunked", chunk_size=4)
    monkeypatch.setattr(mm, "_SLICE_ELEMENTS", 3 * 4 * 9 * 2)  # two batch rows a slice
    for mode in ("sequential", "chunked"):
        sliced = selective_scan(u, delta, A, B, C, D, z, mode=mode, chunk_size=4)
        assert (sliced - full).abs().max().item() <= 1e-12


def test_scan_gradients_agree_between_paths():
    inputs = [t.requires_grad_() for t in random_inputs(2, 3, 4, 11, torch.float64)[:7]]
    grads = {}
    for mode in ("sequential", "chunked"):
        for t in inputs:
            t.grad = None
        selective_scan(*inputs, mode=mode, chunk_size=4).pow(2).sum().backward()
        grads[mode] = [t.grad.clone() for t in inputs]
    for a, b in zip(grads["sequential"], grads["chunked"]):
        assert (a - b).abs().max().item() <= 1e-10


def test_scan_modes_resolve():
    u = torch.zeros(1, 1, 1)
    assert resolve_scan_mode("auto", u) == "chunked"  # CPU tensors never take the kernel
    with pytest.raises(ValueError):
        resolve_scan_mode("fastest", u)
    with pytest.raises(RuntimeError):
        resolve_scan_mode("cuda", u)  # CPU input (or no mamba_ssm): a clear error
    assert isinstance(mamba_ssm_available(), bool)


def make_stack(dtype=torch.float32, seed=0, **kw):
    torch.manual_seed(seed)
    return MambaStack(16, 2, d_state=4, d_conv=3, expand=2, **kw).to(dtype)


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-10)])
def test_stack_same_weights_same_outputs_on_every_path(dtype, tol):
    net = make_stack(dtype)
    x = torch.randn(3, 13, 16, dtype=dtype)
    mask = torch.rand(3, 13) > 0.3
    outs = [net(x, mask, scan_mode=m) for m in TORCH_PATHS]
    for o in outs[1:]:
        assert (o - outs[0]).abs().max().item() <= tol


@pytest.mark.parametrize("mode", ["sequential", "chunked"])
def test_stack_is_causal(mode):
    net = make_stack(torch.float64)
    x = torch.randn(2, 10, 16, dtype=torch.float64)
    y = net(x, scan_mode=mode)
    for tau in (0, 4, 8):
        x2 = x.clone()
        x2[:, tau + 1:] = torch.randn_like(x2[:, tau + 1:]) * 5
        y2 = net(x2, scan_mode=mode)
        assert (y2[:, :tau + 1] - y[:, :tau + 1]).abs().max().item() <= 1e-12
        assert (y2[:, tau + 1:] - y[:, tau + 1:]).abs().max().item() > 1e-3


def test_stack_masked_positions_leak_nothing():
    net = make_stack(torch.float64)
    x = torch.randn(2, 9, 16, dtype=torch.float64)
    mask = torch.ones(2, 9, dtype=torch.bool)
    mask[0, [2, 5]] = False
    mask[1, 0] = False
    y = net(x, mask)
    x2 = x.clone()
    x2[~mask] = torch.randn_like(x2[~mask]) * 100
    y2 = net(x2, mask)
    assert (y2 - y).abs().max().item() <= 1e-12
    assert y[~mask].abs().max().item() == 0.0


def test_stack_gradients_reach_every_parameter():
    net = make_stack()
    x = torch.randn(2, 7, 16, requires_grad=True)
    mask = torch.ones(2, 7, dtype=torch.bool)
    mask[1, -2:] = False
    net(x, mask).pow(2).sum().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert p.grad.abs().sum().item() > 0, name
    assert x.grad[1, -2:].abs().max().item() == 0.0


def test_stack_seeded_init_is_reproducible():
    x = torch.randn(1, 5, 16)
    a, b, c = make_stack(seed=3), make_stack(seed=3), make_stack(seed=4)
    assert torch.equal(a(x), b(x))
    assert not torch.equal(a(x), c(x))
