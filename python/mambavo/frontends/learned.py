"""``learned``: the GIM semi-dense matcher (paper §3.1), behind the same protocol.

The networks (issue 6) are not merged yet, so constructing this front end raises a
``NotImplementedError`` that says so. When they land, this class wraps the semi-dense
matcher between the reference keyframe and the new frame and snaps the reference pixels
to the keyframe's tracked features, exactly like the descriptor front ends.
"""

from __future__ import annotations

from typing import Optional

from ..config import FrontendConfig

__all__ = ["LearnedMatcher", "LEARNED_UNAVAILABLE"]

LEARNED_UNAVAILABLE = (
    "the learned front end (GIM semi-dense matching, paper §3.1) needs the networks of "
    "issue 6, which are not part of this installation yet; use frontend='klt' (default), "
    "'orb' or 'sift'")


class LearnedMatcher:
    name = "learned"

    def __init__(self, config: Optional[FrontendConfig] = None):
        self.cfg = config or FrontendConfig(name="learned")
        raise NotImplementedError(LEARNED_UNAVAILABLE)
