"""Binary bag-of-words place recognition, in the manner of DBoW2 (Gálvez-López & Tardós 2012).

* `Vocabulary`: a hierarchical vocabulary tree over 256-bit ORB descriptors. Each node is
  split into (at most) ``k`` clusters by *k-majority* (k-means under the Hamming distance:
  the centre of a cluster is its bitwise majority vote), seeded by k-means++, down to
  ``levels`` levels; the leaves are the words. A word's weight is its inverse document
  frequency ``idf = log(N / n_i)`` over the N training images. An image becomes a sparse
  TF-IDF vector, L1-normalised; two vectors score ``s = 1 - ½‖v - w‖₁ = Σ_i min(v_i, w_i)``
  in [0, 1].
* Files are ``.npz`` archives read with ``np.load(allow_pickle=False)``; a corrupt or
  foreign file raises ``ValueError`` naming the path.
* `BowDatabase`: an inverted file (word → entries with their weights) that scores a query
  against every entry sharing a word.
* `LoopDetector`: loop candidates as DBoW2 / ORB-SLAM select them — entries of the most
  recent keyframes (``min_keyframe_gap``) or seconds (``min_time_gap``) are excluded; a raw
  score is normalised by the score of the query to its previous keyframe(s) (the best
  covisible neighbour); a candidate is accepted only once ``consistency`` consecutive
  queries have produced candidates near each other (temporal consistency).
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Tuple, Union

import numpy as np

from mambavo.loop._util import check_int, check_real
from mambavo.loop.features import DESCRIPTOR_BYTES, hamming_matrix

__all__ = [
    "BowVector", "Vocabulary", "BowDatabase", "QueryResult", "LoopDetector", "LoopCandidate",
    "DetectionResult", "default_vocabulary", "DEFAULT_VOCABULARY_PATH",
]

FORMAT = "mambavo-orb-vocabulary"
FORMAT_VERSION = 1
DEFAULT_VOCABULARY_PATH = Path(__file__).resolve().parent / "data" / "orb_vocabulary_k8_l5.npz"
_BIG = np.int32(1 << 20)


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

    def score(self, other: "BowVector") -> float:
        """DBoW2's L1 score ``1 - ½‖v - w‖₁`` in [0, 1]."""
        if not isinstance(other, BowVector):
            raise TypeError(f"other must be a BowVector, got {type(other).__name__}")
        _, ia, ib = np.intersect1d(self.words, other.words, assume_unique=True, return_indices=True)
        return float(np.minimum(self.weights[ia], other.weights[ib]).sum())


# --- training ------------------------------------------------------------------------------
def _majority(desc: np.ndarray) -> np.ndarray:
    """Bitwise majority vote of (M, 32) descriptors (ties give 0)."""
    bits = np.unpackbits(desc, axis=1)
    count = bits.sum(axis=0, dtype=np.int64)
    return np.packbits((2 * count > len(desc)).astype(np.uint8))


def _kmajority(desc: np.ndarray, k: int, rng: np.random.Generator, iterations: int) -> List[np.ndarray]:
    """Index arrays of the (non-empty) clusters of ``desc`` under k-majority."""
    m = len(desc)
    # k-means++ seeding on Hamming distances (D² sampling).
    centres = [desc[int(rng.integers(m))]]
    dmin = hamming_matrix(desc, centres[0][None])[:, 0].astype(np.float64)
    for _ in range(1, k):
        w = dmin * dmin
        total = w.sum()
        if total <= 0:
            break
        idx = int(np.searchsorted(np.cumsum(w), rng.random() * total, side="right"))
        idx = min(idx, m - 1)
        centres.append(desc[idx])
        dmin = np.minimum(dmin, hamming_matrix(desc, desc[idx][None])[:, 0])
    c = np.stack(centres)
    assign = None
    for _ in range(max(1, iterations)):
        new = np.argmin(hamming_matrix(desc, c), axis=1)
        if assign is not None and np.array_equal(new, assign):
            break
        assign = new
        for j in range(len(c)):
            members = desc[assign == j]
            if len(members):
                c[j] = _majority(members)
    assign = np.argmin(hamming_matrix(desc, c), axis=1)
    return [np.nonzero(assign == j)[0] for j in range(len(c)) if np.any(assign == j)]


class Vocabulary:
    """A vocabulary tree. Build one with `Vocabulary.train`, or `Vocabulary.load` a file.

    Attributes: ``k`` (branching), ``levels`` (depth), ``centroids`` (num_nodes, 32) uint8
    (row 0, the root, is unused), ``children`` (num_nodes, k) int32 (−1: none), ``node_word``
    (num_nodes,) int32 (−1 for inner nodes), ``idf`` (num_words,) float64, ``info`` (a dict
    saying how it was trained).
    """

    def __init__(self, k: int, levels: int, centroids: np.ndarray, children: np.ndarray,
                 node_word: np.ndarray, idf: np.ndarray, info: Optional[dict] = None):
        self.k = int(k)
        self.levels = int(levels)
        self.centroids = np.ascontiguousarray(centroids, dtype=np.uint8)
        self.children = np.ascontiguousarray(children, dtype=np.int32)
        self.node_word = np.ascontiguousarray(node_word, dtype=np.int32)
        self.idf = np.ascontiguousarray(idf, dtype=np.float64)
        self.info = dict(info or {})
        self._validate()
        words = np.nonzero(self.node_word >= 0)[0]
        self.word_node = np.empty(len(self.idf), np.int32)
        self.word_node[self.node_word[words]] = words
        self._padded = np.concatenate([self.centroids, np.zeros((1, DESCRIPTOR_BYTES), np.uint8)])
        for a in (self.centroids, self.children, self.node_word, self.idf, self.word_node):
            a.setflags(write=False)

    def _validate(self) -> None:
        n = self.centroids.shape[0]
        if self.k < 2 or self.levels < 1:
            raise ValueError(f"vocabulary needs k >= 2 and levels >= 1, got k={self.k}, levels={self.levels}")
        if self.centroids.ndim != 2 or self.centroids.shape[1] != DESCRIPTOR_BYTES or n < 2:
            raise ValueError(f"centroids must have shape (num_nodes >= 2, 32), got {self.centroids.shape}")
        if self.children.shape != (n, self.k) or self.node_word.shape != (n,):
            raise ValueError("children / node_word do not match the number of nodes")
        ch = self.children
        if ch.min() < -1 or ch.max() >= n:
            raise ValueError("children index out of range")
        rows = np.arange(n)[:, None]
        if np.any((ch >= 0) & (ch <= rows)):
            raise ValueError("children must have larger indices than their parent (a tree in BFS order)")
        valid = ch[ch >= 0]
        if len(np.unique(valid)) != len(valid) or len(valid) != n - 1:
            raise ValueError("every node except the root must have exactly one parent")
        leaf = (ch < 0).all(axis=1)
        nw = self.node_word
        num_words = int(leaf.sum())
        if np.any(nw[~leaf] != -1) or not np.array_equal(np.sort(nw[leaf]), np.arange(num_words)):
            raise ValueError("node_word must number the leaves 0..W-1 and be -1 on inner nodes")
        if self.idf.shape != (num_words,) or not np.all(np.isfinite(self.idf)) or np.any(self.idf < 0):
            raise ValueError(f"idf must be {num_words} finite non-negative weights")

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
              iterations: int = 10, info: Optional[dict] = None) -> "Vocabulary":
        """Trains a vocabulary from per-image descriptor arrays (each (N_i, 32) uint8).

        The tree is grown breadth first; a node with at most ``k`` distinct descriptors gets
        one leaf per distinct descriptor. The IDF weights count the images (documents) in
        which each word occurs. Deterministic for a given ``seed``.
        """
        k = check_int(k, "k", 2)
        levels = check_int(levels, "levels", 1)
        iterations = check_int(iterations, "iterations", 1)
        seed = check_int(seed, "seed", 0)
        if isinstance(descriptor_sets, np.ndarray) or not isinstance(descriptor_sets, (list, tuple)):
            raise TypeError("descriptor_sets must be a list of (N_i, 32) uint8 arrays, one per image")
        sets = [_check_descriptors(d, f"descriptor_sets[{i}]") for i, d in enumerate(descriptor_sets)]
        sets_nonempty = [d for d in sets if len(d)]
        if len(sets_nonempty) < 2:
            raise ValueError("training needs descriptors from at least 2 images")
        desc = np.concatenate(sets_nonempty)
        if len(np.unique(desc, axis=0)) < 2:
            raise ValueError("training needs at least 2 distinct descriptors")
        rng = np.random.default_rng([seed, 41])
        centroids: List[np.ndarray] = [np.zeros(DESCRIPTOR_BYTES, np.uint8)]
        children: List[List[int]] = [[]]
        depth = [0]
        queue: List[Tuple[int, np.ndarray]] = [(0, np.arange(len(desc)))]
        head = 0
        while head < len(queue):
            node, members = queue[head]
            head += 1
            if depth[node] >= levels:
                continue
            sub = desc[members]
            uniq, first = np.unique(sub, axis=0, return_index=True)
            if len(uniq) <= 1:
                continue
            if len(uniq) <= k:
                inverse = np.unique(sub, axis=0, return_inverse=True)[1].reshape(-1)
                groups = [np.nonzero(inverse == j)[0] for j in range(len(uniq))]
                cents = [uniq[j] for j in range(len(uniq))]
                leaf_only = True
            else:
                groups = _kmajority(sub, k, rng, iterations)
                cents = [_majority(sub[g]) for g in groups]
                leaf_only = False
            for g, c in zip(groups, cents):
                child = len(centroids)
                centroids.append(c)
                children.append([])
                depth.append(depth[node] + 1)
                children[node].append(child)
                if not leaf_only:
                    queue.append((child, members[g]))
        n = len(centroids)
        ch = -np.ones((n, k), np.int32)
        for i, c in enumerate(children):
            ch[i, :len(c)] = c
        leaf = (ch < 0).all(axis=1)
        node_word = -np.ones(n, np.int32)
        node_word[leaf] = np.arange(int(leaf.sum()), dtype=np.int32)
        num_words = int(leaf.sum())
        provisional = cls(k, levels, np.stack(centroids), ch, node_word, np.zeros(num_words), info)
        docs = np.zeros(num_words, np.int64)
        for d in sets_nonempty:
            docs[np.unique(provisional.words_of(d))] += 1
        with np.errstate(divide="ignore"):
            idf = np.where(docs > 0, np.log(len(sets_nonempty) / np.maximum(docs, 1)), 0.0)
        meta = dict(info or {})
        meta.update({"training_images": len(sets_nonempty), "training_descriptors": int(len(desc)),
                     "seed": seed, "iterations": iterations})
        return cls(k, levels, provisional.centroids, ch, node_word, idf, meta)

    # --- transform ------------------------------------------------------------------------------
    def words_of(self, descriptors: np.ndarray) -> np.ndarray:
        """Word id (N,) int32 of each descriptor: descend the tree to the closest child."""
        d = _check_descriptors(descriptors)
        cur = np.zeros(len(d), np.int64)
        active = np.arange(len(d))
        pad = self.num_nodes  # the zero row of _padded
        for _ in range(self.levels + 1):
            if not len(active):
                break
            ch = self.children[cur[active]]
            inner = ch[:, 0] >= 0
            active, ch = active[inner], ch[inner]
            if not len(active):
                break
            cand = np.where(ch >= 0, ch, pad)
            dist = np.bitwise_count(np.bitwise_xor(
                d[active].view(np.uint64)[:, None, :], self._padded[cand].view(np.uint64)
            )).sum(axis=-1, dtype=np.int32)
            dist[ch < 0] = _BIG
            cur[active] = ch[np.arange(len(active)), np.argmin(dist, axis=1)]
        return self.node_word[cur]

    def transform(self, descriptors: np.ndarray) -> BowVector:
        """The L1-normalised TF-IDF `BowVector` of one image's descriptors."""
        d = _check_descriptors(descriptors)
        if len(d) == 0:
            return BowVector(np.zeros(0, np.int32), np.zeros(0))
        words, counts = np.unique(self.words_of(d), return_counts=True)
        w = counts / len(d) * self.idf[words]
        keep = w > 0
        words, w = words[keep].astype(np.int32), w[keep]
        total = w.sum()
        if total <= 0:
            return BowVector(np.zeros(0, np.int32), np.zeros(0))
        return BowVector(words, w / total)

    def score(self, a: BowVector, b: BowVector) -> float:
        return a.score(b)

    # --- files -------------------------------------------------------------------------------------
    def save(self, path: Union[str, os.PathLike]) -> Path:
        """Writes a compressed ``.npz`` (no pickled objects)."""
        p = Path(path)
        if p.suffix != ".npz":
            raise ValueError(f"path must end in .npz, got {str(p)!r}")
        p.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            p, format=np.array(FORMAT), version=np.array(FORMAT_VERSION, np.int64),
            k=np.array(self.k, np.int64), levels=np.array(self.levels, np.int64),
            centroids=self.centroids, children=self.children, node_word=self.node_word,
            idf=self.idf, info=np.array(json.dumps(self.info, sort_keys=True)),
        )
        return p

    @classmethod
    def load(cls, path: Union[str, os.PathLike]) -> "Vocabulary":
        """Reads a file written by `save`; a missing file raises ``FileNotFoundError``, a
        corrupt or foreign one ``ValueError`` naming the path."""
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"no such vocabulary file: {str(p)!r}")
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
        except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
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
    """An inverted file over `BowVector`s. Entries are identified by a unique integer
    ``key`` (the keyframe index) and carry a timestamp."""

    def __init__(self, vocabulary: Vocabulary):
        if not isinstance(vocabulary, Vocabulary):
            raise TypeError(f"vocabulary must be a Vocabulary, got {type(vocabulary).__name__}")
        self.vocabulary = vocabulary
        self._inv_entries: Dict[int, List[int]] = {}
        self._inv_weights: Dict[int, List[float]] = {}
        self.keys: List[int] = []
        self.timestamps: List[float] = []
        self.vectors: List[BowVector] = []
        self._slot: Dict[int, int] = {}
        self._arrays: Dict[int, Tuple[np.ndarray, np.ndarray]] = {}  # per-word array cache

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
        slot = len(self.keys)
        self._slot[key] = slot
        self.keys.append(key)
        self.timestamps.append(timestamp)
        self.vectors.append(bow)
        for w, v in zip(bow.words.tolist(), bow.weights.tolist()):
            self._inv_entries.setdefault(w, []).append(slot)
            self._inv_weights.setdefault(w, []).append(v)

    def scores(self, bow: BowVector) -> np.ndarray:
        """L1 scores (len(self),) of ``bow`` against every entry, by the inverted file."""
        if not isinstance(bow, BowVector):
            raise TypeError(f"bow must be a BowVector, got {type(bow).__name__}")
        ids, ws, qs = [], [], []
        for w, qv in zip(bow.words.tolist(), bow.weights.tolist()):
            e = self._inv_entries.get(w)
            if e:
                cached = self._arrays.get(w)
                if cached is None or len(cached[0]) != len(e):
                    cached = (np.asarray(e, np.int64), np.asarray(self._inv_weights[w]))
                    self._arrays[w] = cached
                ids.append(cached[0])
                ws.append(cached[1])
                qs.append(np.full(len(e), qv))
        if not ids:
            return np.zeros(len(self))
        mins = np.minimum(np.concatenate(ws), np.concatenate(qs))
        return np.bincount(np.concatenate(ids), weights=mins, minlength=len(self))

    def query(self, bow: BowVector, *, max_results: Optional[int] = None, min_score: float = 0.0,
              max_key: Optional[int] = None, max_timestamp: Optional[float] = None) -> List[QueryResult]:
        """Entries sorted by decreasing score (ties: smaller key first), keeping only those
        with ``key <= max_key`` and ``timestamp <= max_timestamp`` when given."""
        min_score = check_real(min_score, "min_score")
        if max_results is not None:
            max_results = check_int(max_results, "max_results", 1)
        s = self.scores(bow)
        keys = np.asarray(self.keys, np.int64)
        ts = np.asarray(self.timestamps, np.float64)
        ok = s > max(min_score, 0.0) if min_score <= 0 else s >= min_score
        if max_key is not None:
            ok &= keys <= check_int(max_key, "max_key")
        if max_timestamp is not None:
            ok &= ts <= check_real(max_timestamp, "max_timestamp")
        idx = np.nonzero(ok)[0]
        idx = idx[np.lexsort((keys[idx], -s[idx]))]
        if max_results is not None:
            idx = idx[:max_results]
        return [QueryResult(int(keys[i]), float(ts[i]), float(s[i])) for i in idx]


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
        reference_keyframes: the reference score is the best score against this many of the
            previous keyframes (ORB-SLAM's covisible neighbours, here by recency), unless
            `detect` is given ``covisible`` keys.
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
        if covisible is None:
            ref_keys = db.keys[-self.reference_keyframes:]
        else:
            ref_keys = [check_int(c, "covisible") for c in covisible if c in db]
        ref = max((bow.score(db.vector(c)) for c in ref_keys), default=float("nan"))
        result = DetectionResult(key, ref)
        if np.isfinite(ref) and ref >= self.min_reference_score:
            hits = db.query(bow, min_score=self.min_score, max_key=key - self.min_keyframe_gap,
                            max_timestamp=timestamp - self.min_time_gap if self.min_time_gap > 0 else None)
            hits = [h for h in hits if h.score / ref >= self.min_normalized_score][: self.max_candidates]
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
