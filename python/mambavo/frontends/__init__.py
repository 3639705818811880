"""Feature front ends behind one :class:`Matcher` protocol.

======== ==============================================================================
name     front end
======== ==============================================================================
klt      Shi-Tomasi corners + pyramidal Lucas-Kanade, forward-backward checked (default)
orb      OpenCV ORB, ratio test + mutual check against the newest keyframe
sift     OpenCV SIFT, same matching
learned  GIM semi-dense matching, snapped to keyframe anchors (trained weights: mambavo/weights)
======== ==============================================================================

``make_matcher(config.frontend)`` builds one; ``MATCHERS`` is the registry.
"""

from __future__ import annotations

from typing import Callable, Dict, Optional

from ..config import FrontendConfig
from .base import Matcher, Observations, empty_observations

__all__ = ["Matcher", "Observations", "empty_observations", "make_matcher", "MATCHERS",
           "register_matcher"]


def _klt(cfg):
    from .klt import KLTMatcher

    return KLTMatcher(cfg)


def _orb(cfg):
    from .descriptor import ORBMatcher

    return ORBMatcher(cfg)


def _sift(cfg):
    from .descriptor import SIFTMatcher

    return SIFTMatcher(cfg)


def _learned(cfg):
    from .learned import LearnedMatcher

    return LearnedMatcher(cfg)


#: name -> factory taking a FrontendConfig.
MATCHERS: Dict[str, Callable[[FrontendConfig], Matcher]] = {
    "klt": _klt, "orb": _orb, "sift": _sift, "learned": _learned,
}


def register_matcher(name: str, factory: Callable[[FrontendConfig], Matcher]) -> None:
    """Add (or replace) a front end; ``factory(FrontendConfig) -> Matcher``."""
    MATCHERS[name] = factory


def make_matcher(config: Optional[FrontendConfig] = None) -> Matcher:
    cfg = config or FrontendConfig()
    if cfg.name not in MATCHERS:
        raise ValueError(f"unknown front end {cfg.name!r}; expected one of {tuple(MATCHERS)}")
    return MATCHERS[cfg.name](cfg)
