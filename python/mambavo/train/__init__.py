"""Training of GIM and GMM through the differentiable BA (paper §3.3).

* :mod:`.config`: :class:`TrainConfig` and the presets ``default``, ``tiny``, ``paper``.
* :mod:`.losses`: pose loss (eq. 10), w-weighted match loss (eq. 11), GIM pre-training
  (the LoFTR-family losses of :mod:`mambavo.nets.losses`).
* :mod:`.tap`: the Trending-Aware Penalty (eq. 12–14) with its ablation switches.
* :mod:`.data`: training windows from synthetic sequences or TartanAir.
* :mod:`.model`: :class:`WindowModel`, GIM → PnP → GMM → differentiable BA on a window.
* :mod:`.trainer`: :class:`Trainer` (AdamW, schedule, clipping, AMP on CUDA, checkpoints,
  resume, CSV log, validation ATE, DDP via ``torchrun``); ``mambavo train`` on the CLI.
"""

from .config import TrainConfig
from .losses import match_loss, pose_loss
from .model import WindowModel
from .tap import TrendingAwarePenalty
from .trainer import Trainer, default_weights_path, load_model, validate

__all__ = ["TrainConfig", "Trainer", "WindowModel", "TrendingAwarePenalty", "pose_loss",
           "match_loss", "load_model", "validate", "default_weights_path"]
