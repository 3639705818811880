"""The Geometric Mamba Module (§3.2, Fig. 4).

Per window, for N points (map points of the Point-Frame Graph) and the W + 1 frames
τ = t−W … t, with token width D:

* History Fusion (eq. 5–6): M̂_t^i = F_t^i + CrossAttention(F_t^i, H_{t−1}) — each point's
  matching feature F_t^i attends to the history tokens H_{t−1} of all (valid) points — then
  {M_t^i} = Conv1d(concat_i M̂_t^i) over the edge axis (kernel ``fusion_kernel``, 1 by
  default: a per-edge linear map, so no point leaks into another).
* Geometric Mamba Blocks (eq. 7): B Mamba blocks over each point's sequence
  [H_{t−1}^i, M_{t−W}^i, …, M_t^i]; outputs: the refined matching tokens M_τ^i (positions
  1 … W+1) and Ĥ_t^i (the output at the point's last valid position, the one whose causal
  context is the whole window).
* RefineHead (eq. 8): two MLPs, Δp_τ^i ∈ R² and w_τ^i = sigmoid(·) ∈ (0, 1)² per edge.
* History update (eq. 9): H_t = GRU(Ĥ_t, H_{t−1}).

Masks: ``point_mask`` (B, N) marks real points (False: padding), ``edge_mask`` (B, N, W+1)
the edges (i, τ) that exist. Masked edges and points produce zeros and cannot change any
other output. Tokens are built from features sampled at arbitrary pixels
(:meth:`mambavo.nets.gim.GIM.tokens_at`), so the GMM refines matches of any front end.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import torch
from torch import Tensor, nn

from .common import MultiHeadAttention
from .config import GMMConfig
from .mamba import MambaStack

__all__ = ["HistoryFusion", "RefineHead", "CorrelationEmbed", "GMM", "GMMOutput"]


class HistoryFusion(nn.Module):
    """Eq. 5–6. ``forward(F_t (B, N, D), H_prev (B, N, D), query_mask (B, N),
    key_mask (B, N)) -> M_t (B, N, D)`` (zeros where ``query_mask`` is False)."""

    def __init__(self, dim: int, heads: int, kernel: int = 1):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, heads)
        self.conv = nn.Conv1d(dim, dim, kernel, padding=kernel // 2)

    def forward(self, F_t: Tensor, H_prev: Tensor, query_mask: Tensor, key_mask: Tensor
                ) -> Tensor:
        qm = query_mask[..., None].to(F_t.dtype)
        kv = H_prev * key_mask[..., None].to(H_prev.dtype)
        m_hat = F_t + self.attn(self.norm_q(F_t), self.norm_kv(kv), key_mask)   # eq. 5
        m_hat = m_hat * qm
        m = self.conv(m_hat.transpose(1, 2)).transpose(1, 2)                   # eq. 6
        return m * qm


class RefineHead(nn.Module):
    """Eq. 8: ``forward(M (..., D)) -> (Δp (..., 2), w (..., 2))`` from two MLPs; w is a
    sigmoid, so positive and bounded (as DPVO's/DROID's confidence weights). Δp is the MLP
    output times ``delta_scale`` (1: the plain MLP; > 1 lets Δp reach pixels faster)."""

    def __init__(self, dim: int, hidden: int, delta_scale: float = 1.0):
        super().__init__()
        self.delta_scale = float(delta_scale)
        self.delta = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, 2))
        self.weight = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, 2))
        with torch.no_grad():  # start near Δp = 0
            self.delta[2].weight.mul_(0.1)
            self.delta[2].bias.zero_()

    def forward(self, m: Tensor) -> Tuple[Tensor, Tensor]:
        d = self.delta(m)
        return (d * self.delta_scale if self.delta_scale != 1.0 else d), \
            torch.sigmoid(self.weight(m))


class CorrelationEmbed(nn.Module):
    """The optional correlation cue (``GMMConfig.corr_radius`` > 0; not in the paper).

    ``forward(corr (..., S)) -> (..., D)``: softmax of the S = (2r+1)² correlations, its
    expected offset (in units of the grid radius) and its peak, through a 2-layer MLP. The
    last layer starts at zero, so an untrained embedding leaves F_t unchanged."""

    def __init__(self, radius: int, dim: int):
        super().__init__()
        self.radius = int(radius)
        side = 2 * self.radius + 1
        r = torch.arange(-self.radius, self.radius + 1, dtype=torch.float32) / max(
            self.radius, 1)
        dy, dx = torch.meshgrid(r, r, indexing="ij")
        self.register_buffer("offsets", torch.stack([dx, dy], -1).reshape(side * side, 2),
                             persistent=False)
        self.mlp = nn.Sequential(nn.Linear(side * side + 3, dim), nn.GELU(),
                                 nn.Linear(dim, dim))
        with torch.no_grad():
            self.mlp[2].weight.zero_()
            self.mlp[2].bias.zero_()

    def forward(self, corr: Tensor) -> Tensor:
        p = torch.softmax(corr, -1)
        mean = p @ self.offsets.to(p.dtype)
        peak = p.amax(-1, keepdim=True)
        return self.mlp(torch.cat([p, mean, peak], -1))


@dataclass
class GMMOutput:
    """GMM outputs for a window (τ = t−W … t along axis 2).

    ``delta`` (B, N, W+1, 2): Δp_τ^i in pixels; ``weight`` (B, N, W+1, 2): w_τ^i;
    ``tokens`` (B, N, W+1, D): refined matching tokens M_τ^i (store them in the graph and
    pass the last W as ``M_past`` next time); ``history`` (B, N, D): H_t;
    ``history_hat`` (B, N, D): Ĥ_t; ``matching`` (B, N, D): M_t from History Fusion.
    """

    delta: Tensor
    weight: Tensor
    tokens: Tensor
    history: Tensor
    history_hat: Tensor
    matching: Tensor


class GMM(nn.Module):
    """The Geometric Mamba Module (see the module docstring).

    ``forward(F_t, H_prev, M_past=None, *, point_mask=None, edge_mask=None,
    scan_mode=None) -> GMMOutput`` with ``F_t`` (B, N, D) the fused matching features of
    the current frame's edges (eq. 4), ``H_prev`` (B, N, D) = H_{t−1}, ``M_past``
    (B, N, W', D) the matching tokens of the W' previous frames (oldest first; W' may be
    0 … W), ``point_mask`` (B, N), ``edge_mask`` (B, N, W'+1) (last column: frame t),
    ``corr`` (B, N, (2r+1)²) the optional local correlation of frame t's edges
    (:meth:`mambavo.nets.gim.GIM.correlation_at`; used only when ``cfg.corr_radius`` > 0,
    ignored otherwise).
    :meth:`init_history` gives H for a point's first frame.
    """

    def __init__(self, cfg: GMMConfig, scan_mode: str = "auto", chunk_size: int = 16):
        super().__init__()
        self.cfg = cfg
        d = cfg.dim
        self.init_proj = nn.Linear(d, d)
        self.fusion = HistoryFusion(d, cfg.heads, cfg.fusion_kernel)
        self.history_embed = nn.Parameter(torch.zeros(d))
        self.mamba = MambaStack(d, cfg.blocks, d_state=cfg.d_state, d_conv=cfg.d_conv,
                                expand=cfg.expand, scan_mode=scan_mode,
                                chunk_size=chunk_size)
        self.head = RefineHead(d, cfg.head_hidden or d, cfg.delta_scale)
        self.gru = nn.GRUCell(d, d)
        # optional, created last so that the paper's modules keep their initialisation
        self.corr_embed = (CorrelationEmbed(cfg.corr_radius, d) if cfg.corr_radius > 0
                           else None)

    def init_history(self, F: Tensor, mask: Optional[Tensor] = None) -> Tensor:
        """H for the first frame of the points, from their matching features F (B, N, D)
        ("initialised from the matching features in GIM", §3.2)."""
        h = torch.tanh(self.init_proj(F))
        return h if mask is None else h * mask[..., None].to(h.dtype)

    def forward(self, F_t: Tensor, H_prev: Tensor, M_past: Optional[Tensor] = None, *,
                point_mask: Optional[Tensor] = None, edge_mask: Optional[Tensor] = None,
                scan_mode: Optional[str] = None, corr: Optional[Tensor] = None
                ) -> GMMOutput:
        b, n, d = F_t.shape
        if d != self.cfg.dim or H_prev.shape != F_t.shape:
            raise ValueError(f"F_t and H_prev must be (B, N, {self.cfg.dim}), got "
                             f"{tuple(F_t.shape)} and {tuple(H_prev.shape)}")
        if M_past is None:
            M_past = F_t.new_zeros(b, n, 0, d)
        w = M_past.shape[2]
        if M_past.shape != (b, n, w, d):
            raise ValueError(f"M_past must be (B, N, W', D), got {tuple(M_past.shape)}")
        dev = F_t.device
        pm = (torch.ones(b, n, dtype=torch.bool, device=dev) if point_mask is None
              else point_mask.to(torch.bool))
        em = (torch.ones(b, n, w + 1, dtype=torch.bool, device=dev) if edge_mask is None
              else edge_mask.to(torch.bool))
        if em.shape != (b, n, w + 1):
            raise ValueError(f"edge_mask must be (B, N, {w + 1}), got {tuple(em.shape)}")
        em = em & pm[..., None]
        cur = em[..., -1]
        if corr is not None and self.corr_embed is not None:
            side = 2 * self.corr_embed.radius + 1
            if corr.shape != (b, n, side * side):
                raise ValueError(f"corr must be (B, N, {side * side}), got "
                                 f"{tuple(corr.shape)}")
            F_t = F_t + self.corr_embed(corr.to(F_t.dtype)) * cur[..., None].to(F_t.dtype)
        m_t = self.fusion(F_t, H_prev, cur, pm)                              # (B, N, D)
        h_tok = (H_prev + self.history_embed) * pm[..., None].to(F_t.dtype)
        seq = torch.cat([h_tok[:, :, None], M_past, m_t[:, :, None]], 2)     # (B, N, W+2, D)
        seq_mask = torch.cat([pm[..., None], em], 2)
        out = self.mamba(seq.reshape(b * n, w + 2, d), seq_mask.reshape(b * n, w + 2),
                         scan_mode=scan_mode).reshape(b, n, w + 2, d)        # eq. 7
        tokens = out[:, :, 1:]
        pos = torch.arange(w + 2, device=dev)
        last = torch.where(seq_mask, pos, torch.zeros_like(pos)).amax(-1)    # (B, N)
        h_hat = torch.gather(out, 2, last[..., None, None].expand(b, n, 1, d))[:, :, 0]
        delta, weight = self.head(tokens)                                    # eq. 8
        emf = em[..., None].to(delta.dtype)
        h_t = self.gru(h_hat.reshape(b * n, d), H_prev.reshape(b * n, d)).reshape(b, n, d)
        h_t = h_t * pm[..., None].to(h_t.dtype)                              # eq. 9
        return GMMOutput(delta * emf, weight * emf, tokens * emf, h_t, h_hat, m_t)
