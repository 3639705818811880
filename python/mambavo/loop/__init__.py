"""MambaVO++ loop closure: ORB bag-of-words place recognition, PnP loop verification with a
Sim(3) constraint, a background Sim(3) pose-graph correction, and map save/load with
relocalisation. See ``docs/loop_closure.md``.

Nothing is loaded at import time; the shipped vocabulary is read on first use
(`default_vocabulary`).
"""

from mambavo.loop.closer import LoopCloser, LoopClosureConfig, LoopClosureError, LoopCorrection, optimize_keyframe_graph
from mambavo.loop.covisibility import CovisibilityIndex
from mambavo.loop.features import Features, describe_points, extract_orb, hamming, match_descriptors
from mambavo.loop.keyframe import Keyframe
from mambavo.loop.map import KeyframeMap, RelocalisationResult, load_map, make_keyframe, write_ply
from mambavo.loop.verify import LoopConstraint, VerifyConfig, verify_loop
from mambavo.loop.vocabulary import (
    DEFAULT_VOCABULARY_PATH, BowDatabase, BowVector, DetectionResult, LoopCandidate, LoopDetector, QueryResult,
    Vocabulary, default_vocabulary,
)

__all__ = [
    "LoopCloser", "LoopClosureConfig", "LoopClosureError", "LoopCorrection", "optimize_keyframe_graph",
    "CovisibilityIndex",
    "Features", "describe_points", "extract_orb", "hamming", "match_descriptors", "Keyframe",
    "KeyframeMap", "RelocalisationResult", "load_map", "make_keyframe", "write_ply",
    "LoopConstraint", "VerifyConfig", "verify_loop",
    "DEFAULT_VOCABULARY_PATH", "BowDatabase", "BowVector", "DetectionResult", "LoopCandidate", "LoopDetector",
    "QueryResult", "Vocabulary", "default_vocabulary",
]
