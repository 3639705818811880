"""The learned parts of MambaVO (paper §3.1–3.2), in torch.

* :mod:`.config`: :class:`NetConfig` and the presets ``'paper'`` and ``'default'``.
* :mod:`.encoders`: the context encoder (ViT, in place of DINOv2) and the CNN backbone.
* :mod:`.matcher`: the EfficientLoFTR-style semi-dense matcher, the spread top-k
  selection and the fusion F = ReLU(Conv1d(concat(G, C))) (eq. 4).
* :mod:`.gim`: the Geometric Initialization Module (without PnP).
* :mod:`.mamba`: the selective state-space block (torch scans; ``mamba_ssm`` on CUDA).
* :mod:`.gmm`: the Geometric Mamba Module (History Fusion, Mamba blocks, RefineHead, GRU).
* :mod:`.losses`: matcher supervision from dense ground-truth correspondences.

``make_gim`` / ``make_gmm`` build the modules of a preset with a seed, leaving the global
random state untouched::

    from mambavo.nets import make_gim, make_gmm
    gim, gmm = make_gim("default", seed=0), make_gmm("default", seed=0)
"""

from __future__ import annotations

from typing import Union

import torch

from .config import PRESETS, ContextConfig, GMMConfig, MatcherConfig, NetConfig, get_config
from .gim import GIM, GIMOutput, PairFeatures
from .gmm import GMM, GMMOutput, HistoryFusion, RefineHead
from .mamba import MambaBlock, MambaMixer, MambaStack, mamba_ssm_available, selective_scan
from .matcher import FeatureFusion, Matches, SemiDenseMatcher, select_spread

__all__ = ["NetConfig", "ContextConfig", "MatcherConfig", "GMMConfig", "PRESETS",
           "get_config", "GIM", "GIMOutput", "PairFeatures", "GMM", "GMMOutput",
           "HistoryFusion", "RefineHead", "MambaMixer", "MambaBlock", "MambaStack",
           "selective_scan", "mamba_ssm_available", "SemiDenseMatcher", "Matches",
           "select_spread", "FeatureFusion", "make_gim", "make_gmm"]


def _cfg(cfg: Union[str, NetConfig]) -> NetConfig:
    return get_config(cfg) if isinstance(cfg, str) else cfg


def make_gim(cfg: Union[str, NetConfig] = "default", seed: int = 0) -> GIM:
    """A :class:`GIM` of preset/config ``cfg`` initialised from ``seed``."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return GIM(_cfg(cfg))


def make_gmm(cfg: Union[str, NetConfig] = "default", seed: int = 0,
             scan_mode: str = "auto") -> GMM:
    """A :class:`GMM` of preset/config ``cfg`` initialised from ``seed``."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return GMM(_cfg(cfg).gmm, scan_mode=scan_mode)
