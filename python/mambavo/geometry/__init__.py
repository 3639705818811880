"""Differentiable torch Lie groups and projection, following docs/conventions.md.

SO(3) ``[qx qy qz qw]``, SE(3) ``[t, q]`` (7), Sim(3) ``[t, q, s]`` (8); tangents translation
first (se(3) ``[ρ, φ]``, sim(3) ``[ρ, φ, σ]``). The Rust twin is ``rust/lie.rs`` and
``rust/camera.rs``.
"""

from . import projection, se3, sim3, so3
from .projection import *  # noqa: F403 (each module's __all__ is its public API)
from .se3 import *  # noqa: F403
from .sim3 import *  # noqa: F403
from .so3 import *  # noqa: F403

__all__ = [*so3.__all__, *se3.__all__, *sim3.__all__, *projection.__all__]
