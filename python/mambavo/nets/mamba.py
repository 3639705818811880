"""The selective state-space (Mamba, Gu & Dao 2023) block in torch, with a sequential
reference scan, a fast chunked parallel scan, and the ``mamba_ssm`` CUDA kernel when
CUDA and that package are present (optional: ``pip install mambavo[gpu]``).

The selective scan (per channel c of d_inner, state size n), for τ = 1 … L:

    h_τ = exp(Δ_τ A) ⊙ h_{τ−1} + Δ_τ B_τ u_τ,      y_τ = C_τ · h_τ + D u_τ,

with input-dependent Δ_τ = softplus(W_Δ x_τ + b_Δ) ∈ R^{d_inner}, B_τ, C_τ ∈ R^n (the
"selection"), A = −exp(A_log) ∈ R^{d_inner×n}; the output is gated, y ⊙ SiLU(z). This is
``mamba_ssm``'s discretisation (zero-order hold on A, Euler on B), so every path computes
the same function.

Scan paths (:func:`selective_scan`, ``mode=``):

* ``'sequential'``: the reference recurrence, one step per position;
* ``'chunked'``: the sequence is cut into chunks of ``chunk_size`` positions; all chunks are
  scanned at once by a Hillis–Steele associative scan of the pairs (exp(ΔA), ΔBu) (⌈log₂
  chunk⌉ steps; only products of factors in (0, 1] and sums, so it is as stable as the
  recurrence), then the chunk-entry states are carried across the chunk boundaries;
* ``'parallel'``: ``'chunked'`` with one chunk;
* ``'cuda'``: ``mamba_ssm.ops.selective_scan_interface.selective_scan_fn``;
* ``'auto'``: ``'cuda'`` for CUDA float16/32/bfloat16 inputs when ``mamba_ssm`` imports,
  else ``'chunked'``.

Masking: at masked positions the input is zeroed before the causal convolution and Δ is
set to 0, so exp(ΔA) = 1 and ΔBu = 0: the state passes through unchanged and the masked
position's content (whatever it is) cannot reach any other position. Outputs at masked
positions are zero.
"""

from __future__ import annotations

import math
from typing import Callable, Optional, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .common import RMSNorm

__all__ = ["selective_scan", "mamba_ssm_available",
           "resolve_scan_mode", "MambaMixer", "MambaBlock", "MambaStack", "SCAN_MODES"]

SCAN_MODES = ("auto", "sequential", "chunked", "parallel", "cuda")
_CUDA_DTYPES = (torch.float16, torch.float32, torch.bfloat16)
_KERNEL: Optional[Callable] = None
_KERNEL_TRIED = False
_SLICE_ELEMENTS = 1 << 22


def _mamba_kernel() -> Optional[Callable]:
    """``mamba_ssm``'s ``selective_scan_fn``, or None where the package does not import."""
    global _KERNEL, _KERNEL_TRIED
    if not _KERNEL_TRIED:
        _KERNEL_TRIED = True
        try:
            from mamba_ssm.ops.selective_scan_interface import selective_scan_fn
        except (ImportError, OSError, RuntimeError):
            _KERNEL = None
        else:
            _KERNEL = selective_scan_fn
    return _KERNEL


def mamba_ssm_available() -> bool:
    """Whether the ``mamba_ssm`` CUDA kernels can be used (package imports and CUDA is up)."""
    return torch.cuda.is_available() and _mamba_kernel() is not None


def resolve_scan_mode(mode: str, u: Tensor, has_state: bool = False) -> str:
    """The concrete path ``mode`` takes for input ``u``."""
    if mode not in SCAN_MODES:
        raise ValueError(f"unknown scan mode {mode!r}; expected one of {SCAN_MODES}")
    if mode == "auto":
        if (u.is_cuda and u.dtype in _CUDA_DTYPES and not has_state
                and _mamba_kernel() is not None):
            return "cuda"
        return "chunked"
    if mode == "cuda":
        if _mamba_kernel() is None:
            raise RuntimeError("scan mode 'cuda' needs the mamba_ssm package "
                               "(pip install mambavo[gpu])")
        if not u.is_cuda or u.dtype not in _CUDA_DTYPES:
            raise RuntimeError("scan mode 'cuda' needs CUDA float16/float32/bfloat16 inputs")
        if has_state:
            raise RuntimeError("scan mode 'cuda' does not take an initial state")
    return mode


def _discretize(u: Tensor, delta: Tensor, A: Tensor, B: Tensor) -> Tuple[Tensor, Tensor]:
    """(exp(Δ A), Δ B u), each (L, b, d, n): time outermost, so that the scans slice
    contiguous blocks."""
    dt = delta.permute(2, 0, 1)                                     # (L, b, d)
    dA = torch.exp(dt[..., None] * A)
    dBu = (dt * u.permute(2, 0, 1))[..., None] * B.permute(2, 0, 1)[:, :, None, :]
    return dA, dBu


def _scan_sequential(dA: Tensor, dBu: Tensor, C: Tensor, h: Tensor) -> Tuple[Tensor, Tensor]:
    """dA, dBu (L, b, d, n); C (L, b, n); h (b, d, n) -> y (L, b, d), h_L."""
    ys = []
    for t in range(dA.shape[0]):
        h = dA[t] * h + dBu[t]
        ys.append(torch.einsum("bdn,bn->bd", h, C[t]))
    return torch.stack(ys, 0), h


def _assoc_scan(a: Tensor, x: Tensor, dim: int = 0) -> Tuple[Tensor, Tensor]:
    """Inclusive scan of (a, x) along ``dim`` under (a₁, x₁)∘(a₂, x₂) = (a₁a₂, a₂x₁ + x₂):
    returns (∏_{s≤t} a_s, h_t from h_0 = 0). Hillis–Steele, ⌈log₂ T⌉ steps."""
    t = a.shape[dim]
    k = 1
    while k < t:
        head, tail, prev = (slice(None),) * dim + (slice(0, k),), \
            (slice(None),) * dim + (slice(k, None),), (slice(None),) * dim + (slice(0, t - k),)
        x = torch.cat([x[head], torch.addcmul(x[tail], a[tail], x[prev])], dim)
        a = torch.cat([a[head], a[tail] * a[prev]], dim)
        k *= 2
    return a, x


def _scan_chunked(dA: Tensor, dBu: Tensor, C: Tensor, h: Tensor, chunk: int
                  ) -> Tuple[Tensor, Tensor]:
    """Chunked scan: every chunk of ``chunk`` positions is scanned at once (Hillis–Steele
    inside the chunks, all chunks in parallel), then the chunk-entry states are carried
    across the ⌈L / chunk⌉ chunk boundaries and added in: h = x_local + a_local h_entry."""
    length = dA.shape[0]
    t = min(chunk, length)
    pad = (-length) % t
    if pad:  # identity steps at the end: a = 1, x = 0
        dA = torch.cat([dA, dA.new_ones((pad,) + dA.shape[1:])], 0)
        dBu = torch.cat([dBu, dBu.new_zeros((pad,) + dBu.shape[1:])], 0)
    nc = dA.shape[0] // t
    a, x = _assoc_scan(dA.reshape((nc, t) + dA.shape[1:]),
                       dBu.reshape((nc, t) + dBu.shape[1:]), dim=1)
    entry = []
    for c in range(nc):
        entry.append(h)
        h = torch.addcmul(x[c, -1], a[c, -1], h)
    hs = torch.addcmul(x, a, torch.stack(entry, 0)[:, None])
    hs = hs.reshape((nc * t,) + hs.shape[2:])[:length]
    return torch.einsum("tbdn,tbn->tbd", hs, C), h


def selective_scan(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor,
                   D: Optional[Tensor] = None, z: Optional[Tensor] = None, *,
                   mode: str = "auto", chunk_size: int = 16, h0: Optional[Tensor] = None,
                   return_state: bool = False) -> Union[Tensor, Tuple[Tensor, Tensor]]:
    """The selective scan (see the module docstring).

    ``u``, ``delta`` (Δ, already positive), ``z``: (b, d, L); ``A``: (d, n); ``B``, ``C``:
    (b, n, L); ``D``: (d,); ``h0``: (b, d, n) initial state (torch paths only).
    Returns y (b, d, L), and the last state (b, d, n) with ``return_state``.
    """
    path = resolve_scan_mode(mode, u, h0 is not None)
    if path == "cuda":
        kernel = _mamba_kernel()
        out = kernel(u.contiguous(), delta.contiguous(), A.contiguous(), B.contiguous(),
                     C.contiguous(), None if D is None else D.contiguous(),
                     None if z is None else z.contiguous(), None, False, return_state)
        return out
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    b, d, length = u.shape
    n = A.shape[1]
    if h0 is None:
        h0 = u.new_zeros(b, d, n)
    chunk = length if path == "parallel" else chunk_size
    # The (L, b, d, n) intermediates are built for slices of the batch of at most
    # _SLICE_ELEMENTS elements: bounded memory, and no page-fault storm from huge
    # short-lived allocations on CPU.
    step = max(1, _SLICE_ELEMENTS // max(1, d * n * length))
    ys, hs = [], []
    for s in range(0, b, step):
        sl = slice(s, s + step)
        dA, dBu = _discretize(u[sl], delta[sl], A, B[sl])
        Ct = C[sl].permute(2, 0, 1)
        if path == "sequential":
            yy, hh = _scan_sequential(dA, dBu, Ct, h0[sl])
        else:
            yy, hh = _scan_chunked(dA, dBu, Ct, h0[sl], chunk)
        ys.append(yy)
        hs.append(hh)
    y = torch.cat(ys, 1).permute(1, 2, 0)                             # (b, d, L)
    h = torch.cat(hs, 0)
    if D is not None:
        y = y + D[None, :, None] * u
    if z is not None:
        y = y * F.silu(z)
    return (y, h) if return_state else y


class MambaMixer(nn.Module):
    """The Mamba mixer: in-projection to (x, z), depthwise causal Conv1d + SiLU on x, the
    input-dependent Δ, B, C from x, the selective scan, gating by SiLU(z), out-projection.

    ``forward(x (b, L, d_model), mask (b, L) bool | None) -> (b, L, d_model)``.
    """

    def __init__(self, d_model: int, d_state: int = 16, d_conv: int = 4, expand: int = 2,
                 dt_rank: Optional[int] = None, dt_min: float = 1e-3, dt_max: float = 0.1,
                 scan_mode: str = "auto", chunk_size: int = 16):
        super().__init__()
        self.d_model, self.d_state, self.d_conv = d_model, d_state, d_conv
        self.d_inner = expand * d_model
        self.dt_rank = dt_rank or math.ceil(d_model / 16)
        self.scan_mode, self.chunk_size = scan_mode, chunk_size
        di = self.d_inner
        self.in_proj = nn.Linear(d_model, 2 * di, bias=False)
        self.conv1d = nn.Conv1d(di, di, d_conv, groups=di, padding=d_conv - 1, bias=True)
        self.x_proj = nn.Linear(di, self.dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, di, bias=True)
        std = self.dt_rank ** -0.5
        nn.init.uniform_(self.dt_proj.weight, -std, std)
        dt = torch.exp(torch.rand(di) * (math.log(dt_max) - math.log(dt_min))
                       + math.log(dt_min)).clamp(min=1e-4)
        with torch.no_grad():
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))  # softplus⁻¹(dt)
        a = torch.arange(1, d_state + 1, dtype=torch.float32).repeat(di, 1)
        self.A_log = nn.Parameter(torch.log(a))
        self.D = nn.Parameter(torch.ones(di))
        self.out_proj = nn.Linear(di, d_model, bias=False)

    def forward(self, x: Tensor, mask: Optional[Tensor] = None, *,
                scan_mode: Optional[str] = None) -> Tensor:
        b, length, _ = x.shape
        xz = self.in_proj(x)
        xi, z = xz.chunk(2, -1)
        m = None if mask is None else mask[..., None].to(x.dtype)
        if m is not None:
            xi = xi * m
        xi = self.conv1d(xi.transpose(1, 2))[..., :length]            # causal: left pad
        xi = F.silu(xi)                                                # (b, di, L)
        dbc = self.x_proj(xi.transpose(1, 2))
        dt, Bm, Cm = torch.split(dbc, [self.dt_rank, self.d_state, self.d_state], -1)
        dt = F.softplus(self.dt_proj(dt))                              # Δ (b, L, di)
        if m is not None:
            dt = dt * m
        A = -torch.exp(self.A_log.to(x.dtype))
        y = selective_scan(xi, dt.transpose(1, 2), A, Bm.transpose(1, 2),
                           Cm.transpose(1, 2), self.D.to(x.dtype), z.transpose(1, 2),
                           mode=scan_mode or self.scan_mode, chunk_size=self.chunk_size)
        y = y.transpose(1, 2)
        if m is not None:
            y = y * m
        return self.out_proj(y)


class MambaBlock(nn.Module):
    """A vanilla Mamba block: x + Mixer(RMSNorm(x))."""

    def __init__(self, d_model: int, **kw):
        super().__init__()
        self.norm = RMSNorm(d_model)
        self.mixer = MambaMixer(d_model, **kw)

    def forward(self, x: Tensor, mask: Optional[Tensor] = None, *,
                scan_mode: Optional[str] = None) -> Tensor:
        return x + self.mixer(self.norm(x), mask, scan_mode=scan_mode)


class MambaStack(nn.Module):
    """``n_blocks`` Mamba blocks and a final RMSNorm (the B "Geometric Mamba Blocks" of
    eq. 7). ``forward(x (b, L, d), mask (b, L) | None) -> (b, L, d)``, causal along L;
    masked positions come out as zeros and influence nothing."""

    def __init__(self, d_model: int, n_blocks: int, **kw):
        super().__init__()
        self.blocks = nn.ModuleList(MambaBlock(d_model, **kw) for _ in range(n_blocks))
        self.norm = RMSNorm(d_model)

    def forward(self, x: Tensor, mask: Optional[Tensor] = None, *,
                scan_mode: Optional[str] = None) -> Tensor:
        if mask is not None:
            x = x * mask[..., None].to(x.dtype)
        for blk in self.blocks:
            x = blk(x, mask, scan_mode=scan_mode)
        x = self.norm(x)
        return x if mask is None else x * mask[..., None].to(x.dtype)
