"""Binary bag-of-words place recognition, in the manner of DBoW2 (Gálvez-López & Tardós 2012).

* `Vocabulary`: a hierarchical vocabulary tree over 256-bit ORB descriptors. Each node is
  split into (at most) ``k`` clusters by *k-majority* (k-means under the Hamming distance:
  the centre of a cluster is its bitwise majority vote), seeded by k-means++, down to
  ``levels`` levels; the leaves are the words. A word's weight is its inverse document
  frequency ``idf = log(N / n_i)`` over the N training images. An image becomes a sparse
  TF-IDF vector, L1-normalised; two vectors score ``s = 1 - ½‖v - w‖₁ = Σ_i min(v_i, w_i)``
  in [0, 1].
* The hot paths run in Rust (``rust/bow.rs`` through `mambavo._core`): tree descent,
  TF-IDF, the L1 score, the inverted file and training (parallel, deterministic for any
  thread count). `mambavo.loop._reference` keeps the numpy versions as a test reference.
* Files: the compact binary ``.bin`` format (read and written in Rust, see
  ``docs/loop_closure.md``) and, for older files, ``.npz`` archives read with
  ``np.load(allow_pickle=False)``. A corrupt, truncated or foreign file raises
  ``ValueError`` naming the path.
* `BowDatabase`: an inverted file (word → entries with their weights) that scores a query
  against every entry sharing a word.
* `LoopDetector`: loop candidates as DBoW2 / ORB-SLAM select them — entries of the most
  recent keyframes (``min_keyframe_gap``) or seconds (``min_time_gap``) are excluded; a raw
  score is normalised by the score of the query to its best covisible neighbour (or, without
  covisibility, its previous keyframe(s)); a candidate is accepted only once
  ``consistency`` consecutive queries have produced candidates near each other (temporal
  consistency).
"""

from __future__ import annotations

import collections.abc
import hashlib
import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Tuple, Union

import numpy as np

from mambavo import _core
from mambavo.loop._util import check_int, check_real
from mambavo.loop.features import DESCRIPTOR_BYTES

__all__ = [
    "BowVector", "Vocabulary", "BowDatabase", "QueryResult", "LoopDetector", "LoopCandidate",
    "DetectionResult", "default_vocabulary", "DEFAULT_VOCABULARY_PATH", "BIN_MAGIC",
]

FORMAT = "mambavo-orb-vocabulary"
FORMAT_VERSION = 1
BIN_MAGIC = b"MVOVOCAB"
DEFAULT_VOCABULARY_PATH = Path(__file__).resolve().parent / "data" / "orb_vocabulary_k8_l5.bin"


def _check_descriptors(descriptors, name: str = "descriptors") -> np.ndarray:
    if not isinstance(descriptors, np.ndarray):
        raise TypeError(f"{name} must be a numpy array, got {type(descriptors).__name__}")
    if descriptors.dtype != np.uint8:
        raise TypeError(f"{name} must have dtype uint8, got {descriptors.dtype}")
    if descriptors.ndim != 2 or descriptors.shape[1] != DESCRIPTOR_BYTES:
        raise ValueError(f"{name} must have shape (N, {DESCRIPTOR_BYTES}), got {descriptors.shape}")
    return np.ascontiguousarray(descriptors)


@dataclass(frozen=True, eq=False)
class BowVector:
    """A sparse, L1-normalised TF-IDF vector: sorted ``words`` (int32) and positive
    ``weights`` (float64) summing to 1 (or both empty)."""

    words: np.ndarray
    weights: np.ndarray

    def __len__(self) -> int:
        return int(self.words.size)

    def arrays(self) -> Tuple[np.ndarray, np.ndarray]:
        """``(words int32, weights float64)``, contiguous (what the Rust core takes)."""
        w, v = self.words, self.weights
        if w.dtype != np.int32 or not w.flags.c_contiguous:
            w = np.ascontiguousarray(w, dtype=np.int32)
        if v.dtype != np.float64 or not v.flags.c_contiguous:
            v = np.ascontiguousarray(v, dtype=np.float64)
        return w, v

    def score(self, other: "BowVector") -> float:
        """DBoW2's L1 score ``1 - ½‖v - w‖₁`` in [0, 1]."""
        if not isinstance(other, BowVector):
            raise TypeError(f"other must be a BowVector, got {type(other).__name__}")
        return _core.bow_score(*self.arrays(), *other.arrays())


def _info_json(info: Optional[dict]) -> str:
    return json.dumps(dict(info or {}), sort_keys=True)


class Vocabulary:
    """A vocabulary tree. Build one with `Vocabulary.train`, or `Vocabulary.load` a file.

    Attributes: ``k`` (branching), ``levels`` (depth), ``centroids`` (num_nodes, 32) uint8
    (row 0, the root, is unused), ``children`` (num_nodes, k) int32 (−1: none), ``node_word``
    (num_nodes,) int32 (−1 for inner nodes), ``idf`` (num_words,) float64, ``info`` (a dict
    saying how it was trained). The tree is in breadth-first order with each node's children
    consecutive and the leaves numbered in node order (the layout `train` writes); the
    constructor checks it (``ValueError``).
    """

    def __init__(self, k: int, levels: int, centroids: np.ndarray, children: np.ndarray,
                 node_word: np.ndarray, idf: np.ndarray, info: Optional[dict] = None):
        k = check_int(k, "k")
        levels = check_int(levels, "levels")
        centroids = np.ascontiguousarray(centroids, dtype=np.uint8)
        children = np.ascontiguousarray(children, dtype=np.int32)
        node_word = np.ascontiguousarray(node_word, dtype=np.int32)
        idf = np.ascontiguousarray(idf, dtype=np.float64)
        if centroids.ndim != 2 or centroids.shape[1] != DESCRIPTOR_BYTES or centroids.shape[0] < 2:
            raise ValueError(f"centroids must have shape (num_nodes >= 2, 32), got {centroids.shape}")
        if children.shape != (centroids.shape[0], k):
            raise ValueError(f"children must have shape ({centroids.shape[0]}, {k}), got {children.shape}")
        if node_word.ndim != 1 or idf.ndim != 1:
            raise ValueError("node_word and idf must be 1-D")
        core = _core.BowVocabulary.from_arrays(k, levels, centroids, children.reshape(-1), node_word, idf,
                                               _info_json(info))
        self._set(core, centroids, children, node_word, idf, dict(info or {}))

    @classmethod
    def _from_core(cls, core, info: Optional[dict] = None) -> "Vocabulary":
        self = cls.__new__(cls)
        if info is None:
            text = core.info
            info = json.loads(text) if text else {}
            if not isinstance(info, dict):
                raise ValueError("info must be a JSON object")
        self._set(core, core.centroids(), core.children(), core.node_word(), core.idf(), info)
        return self

    def _set(self, core, centroids, children, node_word, idf, info) -> None:
        self._core = core
        self.k = int(core.k)
        self.levels = int(core.levels)
        self.centroids, self.children, self.node_word, self.idf = centroids, children, node_word, idf
        self.info = info
        words = np.nonzero(self.node_word >= 0)[0]
        self.word_node = np.empty(len(self.idf), np.int32)
        self.word_node[self.node_word[words]] = words
        for a in (self.centroids, self.children, self.node_word, self.idf, self.word_node):
            a.setflags(write=False)

    # --- properties -----------------------------------------------------------------------
    @property
    def num_words(self) -> int:
        return int(self.idf.size)

    @property
    def num_nodes(self) -> int:
        return int(self.centroids.shape[0])

    @property
    def fingerprint(self) -> str:
        """SHA-256 (hex, 16 characters) of the tree and weights: identifies a vocabulary."""
        h = hashlib.sha256()
        for a in (self.centroids, self.children, self.node_word, self.idf):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:16]

    def __repr__(self) -> str:
        return f"<Vocabulary k={self.k} levels={self.levels}: {self.num_words} words, {self.fingerprint}>"

    # --- training -----------------------------------------------------------------------------
    @classmethod
    def train(cls, descriptor_sets: Sequence[np.ndarray], k: int = 10, levels: int = 4, *, seed: int = 0,
              iterations: int = 10, info: Optional[dict] = None, threads: Optional[int] = None) -> "Vocabulary":
        """Trains a vocabulary from per-image descriptor arrays (each (N_i, 32) uint8).

        The tree is grown breadth first; a node with at most ``k`` distinct descriptors gets
        one leaf per distinct descriptor. The IDF weights count the images (documents) in
        which each word occurs. Runs in Rust, in parallel on ``threads`` threads (default:
        the rayon pool, ``RAYON_NUM_THREADS``); deterministic for a given ``seed`` whatever
        the number of threads.
        """
        k = check_int(k, "k", 2)
        levels = check_int(levels, "levels", 1)
        iterations = check_int(iterations, "iterations", 1)
        seed = check_int(seed, "seed", 0)
        if threads is not None:
            threads = check_int(threads, "threads", 1)
        if k > 255:
            raise ValueError(f"k must be <= 255, got {k}")
        if isinstance(descriptor_sets, np.ndarray) or not isinstance(descriptor_sets, (list, tuple)):
            raise TypeError("descriptor_sets must be a list of (N_i, 32) uint8 arrays, one per image")
        sets = [_check_descriptors(d, f"descriptor_sets[{i}]") for i, d in enumerate(descriptor_sets)]
        sets_nonempty = [d for d in sets if len(d)]
        if len(sets_nonempty) < 2:
            raise ValueError("training needs descriptors from at least 2 images")
        desc = np.ascontiguousarray(np.concatenate(sets_nonempty))
        offsets = np.concatenate([[0], np.cumsum([len(d) for d in sets_nonempty])]).astype(np.int64)
        meta = dict(info or {})
        meta.update({"training_images": len(sets_nonempty), "training_descriptors": int(len(desc)),
                     "seed": seed, "iterations": iterations})
        try:
            core = _core.BowVocabulary.train(desc, offsets, k, levels, seed, iterations, _info_json(meta), threads)
        except ValueError as exc:
            if "distinct" in str(exc):
                raise ValueError("training needs at least 2 distinct descriptors") from exc
            raise
        return cls._from_core(core, meta)

    # --- transform ------------------------------------------------------------------------------
    def words_of(self, descriptors: np.ndarray) -> np.ndarray:
        """Word id (N,) int32 of each descriptor: descend the tree to the closest child."""
        return self._core.words_of(_check_descriptors(descriptors))

    def transform(self, descriptors: np.ndarray) -> BowVector:
        """The L1-normalised TF-IDF `BowVector` of one image's descriptors."""
        words, weights = self._core.transform(_check_descriptors(descriptors))
        return BowVector(words, weights)

    def score(self, a: BowVector, b: BowVector) -> float:
        return a.score(b)

    # --- files -------------------------------------------------------------------------------------
    def save(self, path: Union[str, os.PathLike]) -> Path:
        """Writes the compact binary ``.bin`` format (Rust), or a compressed ``.npz`` (no
        pickled objects) when the path ends in ``.npz``."""
        p = Path(path)
        if p.suffix not in (".bin", ".npz"):
            raise ValueError(f"path must end in .bin or .npz, got {str(p)!r}")
        p.parent.mkdir(parents=True, exist_ok=True)
        if p.suffix == ".bin":
            self._core.save(p)
            return p
        np.savez_compressed(
            p, format=np.array(FORMAT), version=np.array(FORMAT_VERSION, np.int64),
            k=np.array(self.k, np.int64), levels=np.array(self.levels, np.int64),
            centroids=self.centroids, children=self.children, node_word=self.node_word,
            idf=self.idf, info=np.array(json.dumps(self.info, sort_keys=True)),
        )
        return p

    @classmethod
    def load(cls, path: Union[str, os.PathLike]) -> "Vocabulary":
        """Reads a file written by `save` (``.bin``, recognised by its magic bytes, or
        ``.npz``); a missing file raises ``FileNotFoundError``, a corrupt, truncated or
        foreign one ``ValueError`` naming the path."""
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"no such vocabulary file: {str(p)!r}")
        with open(p, "rb") as f:
            head = f.read(len(BIN_MAGIC))
        if head == BIN_MAGIC or p.suffix != ".npz":
            core = _core.BowVocabulary.load(p)  # ValueError naming the file
            try:
                return cls._from_core(core)
            except ValueError as exc:  # json.JSONDecodeError is a ValueError
                raise ValueError(f"{str(p)!r} is not a valid vocabulary file: bad info: {exc}") from exc
        return cls._load_npz(p)

    @classmethod
    def _load_npz(cls, p: Path) -> "Vocabulary":
        try:
            with np.load(p, allow_pickle=False) as z:
                names = set(z.files)
                need = {"format", "version", "k", "levels", "centroids", "children", "node_word", "idf", "info"}
                if not need <= names:
                    raise ValueError(f"missing arrays {sorted(need - names)}")
                if str(z["format"]) != FORMAT:
                    raise ValueError(f"format is {str(z['format'])!r}, not {FORMAT!r}")
                if int(z["version"]) != FORMAT_VERSION:
                    raise ValueError(f"unsupported version {int(z['version'])}")
                arrays = {n: z[n] for n in need}
            for name, dt in (("centroids", np.uint8), ("children", np.int32), ("node_word", np.int32), ("idf", np.float64)):
                if arrays[name].dtype != dt:
                    raise ValueError(f"{name} has dtype {arrays[name].dtype}, expected {np.dtype(dt)}")
            info = json.loads(str(arrays["info"]))
            return cls(int(arrays["k"]), int(arrays["levels"]), arrays["centroids"], arrays["children"],
                       arrays["node_word"], arrays["idf"], info)
        except (ValueError, TypeError, KeyError, OSError, EOFError, zipfile.BadZipFile) as exc:
            if isinstance(exc, FileNotFoundError):
                raise
            raise ValueError(f"{str(p)!r} is not a valid vocabulary file: {exc}") from exc


_DEFAULT: Dict[str, Vocabulary] = {}


def default_vocabulary() -> Vocabulary:
    """The shipped vocabulary (loaded once, on first use)."""
    v = _DEFAULT.get("v")
    if v is None:
        v = Vocabulary.load(DEFAULT_VOCABULARY_PATH)
        _DEFAULT["v"] = v
    return v


# --- database ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class QueryResult:
    """One database hit: the entry's ``key`` (keyframe index), ``timestamp`` and ``score``."""

    key: int
    timestamp: float
    score: float


class BowDatabase:
    """An inverted file over `BowVector`s (in Rust: `mambavo._core.BowInvertedFile`).
    Entries are identified by a unique integer ``key`` (the keyframe index) and carry a
    timestamp."""

    def __init__(self, vocabulary: Vocabulary):
        if not isinstance(vocabulary, Vocabulary):
            raise TypeError(f"vocabulary must be a Vocabulary, got {type(vocabulary).__name__}")
        self.vocabulary = vocabulary
        self._inv = _core.BowInvertedFile(vocabulary.num_words)
        self.keys: List[int] = []
        self.timestamps: List[float] = []
        self.vectors: List[BowVector] = []
        self._slot: Dict[int, int] = {}

    def __len__(self) -> int:
        return len(self.keys)

    def __contains__(self, key) -> bool:
        return key in self._slot

    def vector(self, key: int) -> BowVector:
        return self.vectors[self._slot[key]]

    def add(self, key: int, bow: BowVector, timestamp: float = 0.0) -> None:
        key = check_int(key, "key")
        timestamp = check_real(timestamp, "timestamp")
        if not isinstance(bow, BowVector):
            raise TypeError(f"bow must be a BowVector, got {type(bow).__name__}")
        if key in self._slot:
            raise ValueError(f"key {key} is already in the database")
        self._inv.add(key, timestamp, *bow.arrays())
        self._slot[key] = len(self.keys)
        self.keys.append(key)
        self.timestamps.append(timestamp)
        self.vectors.append(bow)

    def scores(self, bow: BowVector) -> np.ndarray:
        """L1 scores (len(self),) of ``bow`` against every entry, by the inverted file."""
        if not isinstance(bow, BowVector):
            raise TypeError(f"bow must be a BowVector, got {type(bow).__name__}")
        return self._inv.scores(*bow.arrays())

    def query(self, bow: BowVector, *, max_results: Optional[int] = None, min_score: float = 0.0,
              max_key: Optional[int] = None, max_timestamp: Optional[float] = None) -> List[QueryResult]:
        """Entries sorted by decreasing score (ties: smaller key first), keeping only those
        with ``key <= max_key`` and ``timestamp <= max_timestamp`` when given, and a score
        ``>= min_score`` (``> 0`` when ``min_score <= 0``)."""
        if not isinstance(bow, BowVector):
            raise TypeError(f"bow must be a BowVector, got {type(bow).__name__}")
        min_score = check_real(min_score, "min_score")
        if max_results is not None:
            max_results = check_int(max_results, "max_results", 1)
        if max_key is not None:
            max_key = check_int(max_key, "max_key")
        if max_timestamp is not None:
            max_timestamp = check_real(max_timestamp, "max_timestamp")
        keys, ts, s = self._inv.query(*bow.arrays(), max_results, min_score, max_key, max_timestamp)
        return [QueryResult(k, t, v) for k, t, v in zip(keys.tolist(), ts.tolist(), s.tolist())]


# --- loop detection ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class LoopCandidate:
    """A loop candidate: the query keyframe ``query_key``, the earlier ``match_key``, the raw
    and normalised scores, and ``consistency`` (consecutive consistent queries)."""

    query_key: int
    match_key: int
    score: float
    normalized_score: float
    consistency: int


@dataclass(frozen=True)
class DetectionResult:
    """Outcome of one `LoopDetector.detect`: ``reference_score`` (score to the previous
    keyframe(s); NaN when there was none), ``candidates`` (all that passed the score tests,
    best first) and ``accepted`` (those that are also temporally consistent)."""

    query_key: int
    reference_score: float
    candidates: Tuple[LoopCandidate, ...] = field(default_factory=tuple)
    accepted: Tuple[LoopCandidate, ...] = field(default_factory=tuple)


def _check_covisible(covisible) -> frozenset:
    """The covisible keys as a set of ints (empty for None); TypeError / ValueError naming
    ``covisible``."""
    if covisible is None:
        return frozenset()
    if isinstance(covisible, (str, bytes)) or not isinstance(covisible, (collections.abc.Iterable, np.ndarray)):
        raise TypeError(f"covisible must be an iterable of keyframe indices, got {type(covisible).__name__}")
    arr = np.asarray(list(covisible) if not isinstance(covisible, np.ndarray) else covisible)
    if arr.size and (arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"covisible must hold integer keyframe indices, got {arr.dtype} of shape {arr.shape}")
    return frozenset(int(c) for c in arr.tolist())


class LoopDetector:
    """Place recognition over a stream of keyframes (DBoW2 / ORB-SLAM candidate selection).

    Args:
        vocabulary: the `Vocabulary`.
        min_keyframe_gap: entries whose key is within this many keys of the query are not
            candidates (keys are keyframe indices, increasing).
        min_time_gap: nor are those less than this many seconds older than the query.
        min_score: raw L1 score a candidate needs.
        min_normalized_score: score / reference score a candidate needs (DBoW2's α).
        min_reference_score: below this reference score the query is skipped (the previous
            keyframe is too unlike the current one to normalise by).
        reference_keyframes: without covisibility, the reference score is the best score
            against this many of the previous keyframes (covisible neighbours by recency).
            When `detect` is given ``covisible`` keys (keyframes that share map points with
            the query, ORB-SLAM's covisibility), the reference is the best score against
            those of them that are in the database, and they are never candidates; when
            none of them is in the database it falls back to the previous keyframes.
        consistency: consecutive queries whose candidates must agree before one is accepted.
        consistency_window: candidates of consecutive queries agree when their keys differ by
            at most this much.
        max_candidates: best candidates kept per query.
    """

    def __init__(self, vocabulary: Vocabulary, *, min_keyframe_gap: int = 15, min_time_gap: float = 0.0,
                 min_score: float = 0.01, min_normalized_score: float = 0.6, min_reference_score: float = 0.005,
                 reference_keyframes: int = 1, consistency: int = 3, consistency_window: int = 3,
                 max_candidates: int = 5):
        self.database = BowDatabase(vocabulary)
        self.vocabulary = vocabulary
        self.min_keyframe_gap = check_int(min_keyframe_gap, "min_keyframe_gap", 1)
        self.min_time_gap = check_real(min_time_gap, "min_time_gap", 0.0)
        self.min_score = check_real(min_score, "min_score", 0.0)
        self.min_normalized_score = check_real(min_normalized_score, "min_normalized_score", 0.0)
        self.min_reference_score = check_real(min_reference_score, "min_reference_score", 0.0)
        self.reference_keyframes = check_int(reference_keyframes, "reference_keyframes", 1)
        self.consistency = check_int(consistency, "consistency", 1)
        self.consistency_window = check_int(consistency_window, "consistency_window", 0)
        self.max_candidates = check_int(max_candidates, "max_candidates", 1)
        self._groups: List[Tuple[int, int]] = []  # (match key, consistency) of the last query

    def reset_consistency(self) -> None:
        self._groups = []

    def detect(self, key: int, timestamp: float, bow: BowVector, *, add: bool = True,
               covisible: Optional[Iterable[int]] = None) -> DetectionResult:
        """Queries the database with keyframe ``key`` and then (``add``) inserts it."""
        key = check_int(key, "key")
        timestamp = check_real(timestamp, "timestamp")
        if not isinstance(bow, BowVector):
            raise TypeError(f"bow must be a BowVector, got {type(bow).__name__}")
        db = self.database
        if db.keys and key <= db.keys[-1]:
            raise ValueError(f"key must increase: got {key} after {db.keys[-1]}")
        covis = _check_covisible(covisible)
        ref_keys = [c for c in covis if c in db and c != key]
        if not ref_keys:
            ref_keys = db.keys[-self.reference_keyframes:]
        ref = max((bow.score(db.vector(c)) for c in ref_keys), default=float("nan"))
        result = DetectionResult(key, ref)
        if np.isfinite(ref) and ref >= self.min_reference_score:
            hits = db.query(bow, min_score=self.min_score, max_key=key - self.min_keyframe_gap,
                            max_timestamp=timestamp - self.min_time_gap if self.min_time_gap > 0 else None)
            hits = [h for h in hits if h.score / ref >= self.min_normalized_score and h.key not in covis]
            hits = hits[: self.max_candidates]
            cands, groups = [], []
            for h in hits:
                prev = [c for k_, c in self._groups if abs(k_ - h.key) <= self.consistency_window]
                n = 1 + max(prev, default=0)
                groups.append((h.key, n))
                cands.append(LoopCandidate(key, h.key, h.score, h.score / ref, n))
            self._groups = groups
            accepted = tuple(c for c in cands if c.consistency >= self.consistency)
            result = DetectionResult(key, ref, tuple(cands), accepted)
        else:
            self._groups = []
        if add:
            db.add(key, bow, timestamp)
        return result
