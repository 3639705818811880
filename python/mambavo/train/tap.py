"""The Trending-Aware Penalty (TAP, §3.3, eq. 12–14).

* Gradient weighting parameter (eq. 12): g = ‖∇_θ L_pose‖₂ / ‖∇_θ L̂_match‖₂ over the
  parameters θ that both losses reach (the shared ones), recomputed every ``grad_every``
  iterations (50 in the paper) and held in between; L_match = g · L̂_match.
* Trend-based balance (eq. 13): Λ_match = exp(L_match^t / mean(L_match^{t−3…t})) from the
  current and the three previous iterations (``history`` = 4), Λ_pose the same for
  L_pose, Λ = Λ_match / Λ_pose: the loss that decreases more slowly is emphasised.
* Total (eq. 14): L = L_pose + Λ · L_match. g and Λ are coefficients (no gradient).

Ablations (the paper's Fig. 3): ``grad_weight=False`` (g = 1), ``history_balance=False``
(Λ = 1), or both.

The history holds L̂_match (before g): while g is constant — always within a 50-iteration
block — the ratio in eq. 13 is the same as with L_match; when g is recomputed this avoids an
artificial jump of Λ caused by the change of g alone. Before ``history`` iterations exist,
the mean is over those that do (so Λ = 1 at the first iteration).

With DistributedDataParallel pass ``all_reduce_mean`` (a function averaging a tensor over the
ranks): the gradients entering g and the loss values entering Λ are then those of the
global batch, so every rank uses the same g and Λ.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Callable, Dict, Iterable, List, Optional, Tuple

import torch
from torch import Tensor

__all__ = ["TrendingAwarePenalty", "gradient_norms", "trend_factor"]


def trend_factor(history: Iterable[float], eps: float = 1e-12) -> float:
    """exp(L^t / mean(history)) where ``history`` ends with the current value L^t
    (eq. 13)."""
    h = [float(v) for v in history]
    if not h:
        raise ValueError("trend_factor needs at least the current value")
    mean = sum(h) / len(h)
    if not math.isfinite(mean) or abs(mean) <= eps:
        return math.e
    return math.exp(h[-1] / mean)


def gradient_norms(loss_a: Tensor, loss_b: Tensor, params: List[Tensor],
                   all_reduce_mean: Optional[Callable[[Tensor], Tensor]] = None
                   ) -> Tuple[float, float, int]:
    """(‖∇loss_a‖, ‖∇loss_b‖, number of shared tensors) over the ``params`` that both
    losses reach. The graphs are kept (``retain_graph``) for the training backward."""
    params = [p for p in params if p.requires_grad]
    if not params:
        raise ValueError("gradient_norms needs parameters that require gradients")
    ga = torch.autograd.grad(loss_a, params, retain_graph=True, allow_unused=True)
    gb = torch.autograd.grad(loss_b, params, retain_graph=True, allow_unused=True)
    shared = [(a, b) for a, b in zip(ga, gb) if a is not None and b is not None]
    if not shared:
        return 0.0, 0.0, 0
    va = torch.cat([a.reshape(-1).double() for a, _ in shared])
    vb = torch.cat([b.reshape(-1).double() for _, b in shared])
    if all_reduce_mean is not None:
        va, vb = all_reduce_mean(va), all_reduce_mean(vb)
    return float(va.norm()), float(vb.norm()), len(shared)


class TrendingAwarePenalty:
    """Stateful TAP. Per iteration call :meth:`combine` with the two loss tensors.

    Args:
        grad_weight: use eq. 12 (else g = 1).
        history_balance: use eq. 13 (else Λ = 1).
        grad_every: iterations between recomputations of g (the paper: 50).
        history: iterations in the trend mean (the paper: 4, the current included).
        eps: guard of the divisions.
        all_reduce_mean: optional averaging over DDP ranks (see the module docstring).
    """

    def __init__(self, grad_weight: bool = True, history_balance: bool = True,
                 grad_every: int = 50, history: int = 4, eps: float = 1e-12,
                 all_reduce_mean: Optional[Callable[[Tensor], Tensor]] = None):
        for name, v in (("grad_every", grad_every), ("history", history)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if eps <= 0:
            raise ValueError(f"eps must be > 0, got {eps}")
        self.use_grad_weight = bool(grad_weight)
        self.use_history = bool(history_balance)
        self.grad_every = grad_every
        self.history = history
        self.eps = eps
        self.all_reduce_mean = all_reduce_mean
        self.g = 1.0
        self.pose_grad_norm = float("nan")
        self.match_grad_norm = float("nan")
        self.iteration = 0
        self._hist_pose: deque = deque(maxlen=history)
        self._hist_match: deque = deque(maxlen=history)

    @classmethod
    def from_config(cls, cfg, all_reduce_mean=None) -> "TrendingAwarePenalty":
        """From a :class:`~mambavo.train.config.TAPConfig`."""
        return cls(cfg.grad_weight, cfg.history_balance, cfg.grad_every, cfg.history,
                   cfg.eps, all_reduce_mean)

    # --- the parts -------------------------------------------------------------------------
    def due(self, iteration: Optional[int] = None) -> bool:
        """Whether g is recomputed at ``iteration`` (default: the current one)."""
        it = self.iteration if iteration is None else iteration
        return self.use_grad_weight and it % self.grad_every == 0

    def update_gradient_weight(self, l_pose: Tensor, l_match_hat: Tensor,
                               params: Iterable[Tensor]) -> float:
        """Recompute g = ‖∇L_pose‖ / ‖∇L̂_match‖ (eq. 12) over the shared parameters."""
        npose, nmatch, nshared = gradient_norms(l_pose, l_match_hat, list(params),
                                                self.all_reduce_mean)
        self.pose_grad_norm, self.match_grad_norm = npose, nmatch
        if nshared and nmatch > self.eps and math.isfinite(npose) and math.isfinite(nmatch):
            self.g = npose / nmatch
        return self.g

    def balance(self, pose_value: float, match_hat_value: float) -> Tuple[float, float, float]:
        """Push the iteration's loss values into the history and return
        (Λ_match, Λ_pose, Λ) of eq. 13."""
        self._hist_pose.append(float(pose_value))
        self._hist_match.append(float(match_hat_value))
        if not self.use_history:
            return 1.0, 1.0, 1.0
        lm = trend_factor(self._hist_match, self.eps)
        lp = trend_factor(self._hist_pose, self.eps)
        return lm, lp, lm / lp

    # --- one iteration ---------------------------------------------------------------------
    def combine(self, l_pose: Tensor, l_match_hat: Tensor,
                params: Optional[Iterable[Tensor]] = None) -> Tuple[Tensor, Dict[str, float]]:
        """L = L_pose + Λ · g · L̂_match (eq. 12–14) and the parts for the log.

        ``params``: the shared candidates (needed on the iterations where g is due)."""
        if not isinstance(l_pose, Tensor) or not isinstance(l_match_hat, Tensor):
            raise TypeError("l_pose and l_match_hat must be torch.Tensors")
        if self.due():
            if params is None:
                raise ValueError("params are needed to recompute the gradient weight")
            self.update_gradient_weight(l_pose, l_match_hat, params)
        vals = torch.stack([l_pose.detach().double(), l_match_hat.detach().double()])
        if self.all_reduce_mean is not None:
            vals = self.all_reduce_mean(vals)
        pose_v, match_v = float(vals[0]), float(vals[1])
        g = self.g if self.use_grad_weight else 1.0
        lam_m, lam_p, lam = self.balance(pose_v, match_v)
        l_match = l_match_hat * g                                   # eq. 12
        total = l_pose + lam * l_match                              # eq. 14
        self.iteration += 1
        return total, {"loss": pose_v + lam * g * match_v, "loss_pose": pose_v,
                       "loss_match_hat": match_v, "loss_match": g * match_v,
                       "grad_weight": g, "lambda_match": lam_m, "lambda_pose": lam_p,
                       "lambda": lam}

    # --- checkpoints -----------------------------------------------------------------------
    def state_dict(self) -> Dict[str, object]:
        return {"g": self.g, "iteration": self.iteration,
                "pose_grad_norm": self.pose_grad_norm, "match_grad_norm": self.match_grad_norm,
                "hist_pose": list(self._hist_pose), "hist_match": list(self._hist_match)}

    def load_state_dict(self, state: Dict[str, object]) -> None:
        self.g = float(state["g"])
        self.iteration = int(state["iteration"])
        self.pose_grad_norm = float(state["pose_grad_norm"])
        self.match_grad_norm = float(state["match_grad_norm"])
        self._hist_pose = deque((float(v) for v in state["hist_pose"]), maxlen=self.history)
        self._hist_match = deque((float(v) for v in state["hist_match"]), maxlen=self.history)
