"""The numpy implementation of the vocabulary's hot paths, kept as a reference.

`mambavo.loop.vocabulary` runs these in Rust (`mambavo._core.BowVocabulary`,
`BowInvertedFile`, `bow_score`). The functions here are the original numpy versions; the
tests compare the two (scores to 1e-12) and ``benches/bench_loop.py`` times them side by
side. `train_tables` is the numpy k-majority trainer: it draws its random numbers from
numpy's generator, so its trees differ from the Rust trainer's for the same seed.

``python -m mambavo.loop._reference`` prints the numpy vs Rust timings quoted in
``docs/loop_closure.md`` (set ``OMP_NUM_THREADS=1``; ``RAYON_NUM_THREADS`` sets the Rust
training threads).
"""

from __future__ import annotations

from typing import Dict, List, Sequence, Tuple

import numpy as np

from mambavo.loop.features import DESCRIPTOR_BYTES, hamming_matrix

__all__ = ["words_of", "transform", "score", "database_scores", "NumpyInvertedFile", "train_tables", "compare"]

_BIG = np.int32(1 << 20)


def words_of(voc, descriptors: np.ndarray) -> np.ndarray:
    """Word id (N,) int32 of each descriptor by tree descent (numpy, level by level)."""
    d = np.ascontiguousarray(descriptors, dtype=np.uint8)
    padded = np.concatenate([voc.centroids, np.zeros((1, DESCRIPTOR_BYTES), np.uint8)])
    cur = np.zeros(len(d), np.int64)
    active = np.arange(len(d))
    pad = voc.num_nodes  # the zero row of padded
    for _ in range(voc.levels + 1):
        if not len(active):
            break
        ch = voc.children[cur[active]]
        inner = ch[:, 0] >= 0
        active, ch = active[inner], ch[inner]
        if not len(active):
            break
        cand = np.where(ch >= 0, ch, pad)
        dist = np.bitwise_count(np.bitwise_xor(
            d[active].view(np.uint64)[:, None, :], padded[cand].view(np.uint64)
        )).sum(axis=-1, dtype=np.int32)
        dist[ch < 0] = _BIG
        cur[active] = ch[np.arange(len(active)), np.argmin(dist, axis=1)]
    return voc.node_word[cur]


def transform(voc, descriptors: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(words int32, weights float64): the L1-normalised TF-IDF vector (numpy)."""
    d = np.ascontiguousarray(descriptors, dtype=np.uint8)
    if len(d) == 0:
        return np.zeros(0, np.int32), np.zeros(0)
    words, counts = np.unique(words_of(voc, d), return_counts=True)
    w = counts / len(d) * voc.idf[words]
    keep = w > 0
    words, w = words[keep].astype(np.int32), w[keep]
    total = w.sum()
    if total <= 0:
        return np.zeros(0, np.int32), np.zeros(0)
    return words, w / total


def score(words_a, weights_a, words_b, weights_b) -> float:
    """DBoW2's L1 score Σ min(a_i, b_i) (numpy)."""
    _, ia, ib = np.intersect1d(words_a, words_b, assume_unique=True, return_indices=True)
    return float(np.minimum(weights_a[ia], weights_b[ib]).sum())


def database_scores(entries: Sequence[Tuple[np.ndarray, np.ndarray]], words: np.ndarray,
                    weights: np.ndarray) -> np.ndarray:
    """Scores of a query against entries (words, weights) by an inverted file (numpy)."""
    inv: Dict[int, Tuple[List[int], List[float]]] = {}
    for slot, (ew, ev) in enumerate(entries):
        for w, v in zip(ew.tolist(), ev.tolist()):
            e = inv.setdefault(w, ([], []))
            e[0].append(slot)
            e[1].append(v)
    ids, ws, qs = [], [], []
    for w, qv in zip(words.tolist(), weights.tolist()):
        e = inv.get(w)
        if e:
            ids.append(np.asarray(e[0], np.int64))
            ws.append(np.asarray(e[1]))
            qs.append(np.full(len(e[0]), qv))
    if not ids:
        return np.zeros(len(entries))
    mins = np.minimum(np.concatenate(ws), np.concatenate(qs))
    return np.bincount(np.concatenate(ids), weights=mins, minlength=len(entries))


class NumpyInvertedFile:
    """The numpy inverted file of the original `BowDatabase` (per-word array cache)."""

    def __init__(self):
        self._entries: Dict[int, List[int]] = {}
        self._weights: Dict[int, List[float]] = {}
        self._arrays: Dict[int, Tuple[np.ndarray, np.ndarray]] = {}
        self.keys: List[int] = []

    def add(self, key: int, words: np.ndarray, weights: np.ndarray) -> None:
        slot = len(self.keys)
        self.keys.append(key)
        for w, v in zip(words.tolist(), weights.tolist()):
            self._entries.setdefault(w, []).append(slot)
            self._weights.setdefault(w, []).append(v)

    def scores(self, words: np.ndarray, weights: np.ndarray) -> np.ndarray:
        ids, ws, qs = [], [], []
        for w, qv in zip(words.tolist(), weights.tolist()):
            e = self._entries.get(w)
            if e:
                cached = self._arrays.get(w)
                if cached is None or len(cached[0]) != len(e):
                    cached = (np.asarray(e, np.int64), np.asarray(self._weights[w]))
                    self._arrays[w] = cached
                ids.append(cached[0])
                ws.append(cached[1])
                qs.append(np.full(len(e), qv))
        if not ids:
            return np.zeros(len(self.keys))
        mins = np.minimum(np.concatenate(ws), np.concatenate(qs))
        return np.bincount(np.concatenate(ids), weights=mins, minlength=len(self.keys))

    def query(self, words, weights, max_results: int, min_score: float, max_key: int) -> List[Tuple[int, float]]:
        s = self.scores(words, weights)
        keys = np.asarray(self.keys, np.int64)
        idx = np.nonzero((s >= min_score) & (keys <= max_key))[0]
        idx = idx[np.lexsort((keys[idx], -s[idx]))][:max_results]
        return [(int(keys[i]), float(s[i])) for i in idx]


def _majority(desc: np.ndarray) -> np.ndarray:
    bits = np.unpackbits(desc, axis=1)
    count = bits.sum(axis=0, dtype=np.int64)
    return np.packbits((2 * count > len(desc)).astype(np.uint8))


def _kmajority(desc: np.ndarray, k: int, rng: np.random.Generator, iterations: int) -> List[np.ndarray]:
    m = len(desc)
    centres = [desc[int(rng.integers(m))]]
    dmin = hamming_matrix(desc, centres[0][None])[:, 0].astype(np.float64)
    for _ in range(1, k):
        w = dmin * dmin
        total = w.sum()
        if total <= 0:
            break
        idx = min(int(np.searchsorted(np.cumsum(w), rng.random() * total, side="right")), m - 1)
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


def train_tables(desc: np.ndarray, k: int, levels: int, seed: int = 0,
                 iterations: int = 10) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The numpy trainer's tree: (centroids (n, 32) uint8, children (n, k) int32,
    node_word (n,) int32), breadth first, without IDF."""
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
        uniq, inverse = np.unique(sub, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        if len(uniq) <= 1:
            continue
        if len(uniq) <= k:
            groups = [np.nonzero(inverse == j)[0] for j in range(len(uniq))]
            cents = list(uniq)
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
    return np.stack(centroids), ch, node_word


def _best_ms(fn, repeat: int = 7, number: int = 1) -> float:
    import time

    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t) / number)
    return best * 1e3


def compare(train_images: int = 120, db_size: int = 2000) -> List[Tuple[str, float, float]]:
    """(step, numpy ms, Rust ms) on ORB features of synthetic frames (320×240, 1,000
    features), with the shipped vocabulary; training (k = 8, L = 5) on ``train_images``
    frames."""
    import time

    from mambavo.loop.features import extract_orb
    from mambavo.loop.scenario import loop_scenario
    from mambavo.loop.vocabulary import BowDatabase, Vocabulary, default_vocabulary

    voc = default_vocabulary()
    sc = loop_scenario(1.3)
    frames = [extract_orb(sc.render(k % len(sc))[0], 1000).descriptors for k in range(min(len(sc), 60))]
    d = frames[0]
    rows = []
    rows.append((f"transform ({len(d)} descriptors)", _best_ms(lambda: transform(voc, d)),
                 _best_ms(lambda: voc.transform(d), number=20)))
    a, b = voc.transform(frames[0]), voc.transform(frames[1])
    rows.append(("score (one pair)", _best_ms(lambda: score(a.words, a.weights, b.words, b.weights), number=200),
                 _best_ms(lambda: a.score(b), number=200)))
    bows = [voc.transform(f) for f in frames]
    for n in (60, db_size):
        ref_db, db = NumpyInvertedFile(), BowDatabase(voc)
        for i in range(n):
            v = bows[i % len(bows)]
            ref_db.add(i, v.words, v.weights)
            db.add(i, v, float(i))
        q = bows[7]
        rows.append((f"query top-5 ({n} entries)",
                     _best_ms(lambda: ref_db.query(q.words, q.weights, 5, 0.01, n - 15), number=5),
                     _best_ms(lambda: db.query(q, max_results=5, min_score=0.01, max_key=n - 15), number=20)))
    sets = [extract_orb(sc.render(k % len(sc))[0], 1000).descriptors for k in range(train_images)]
    desc = np.concatenate(sets)
    t = time.perf_counter()
    train_tables(desc, 8, 5, seed=0)
    t_np = (time.perf_counter() - t) * 1e3
    t = time.perf_counter()
    Vocabulary.train(sets, 8, 5, seed=0)
    t_rs = (time.perf_counter() - t) * 1e3
    rows.append((f"train k=8 L=5 ({len(desc)} descriptors, tree only for numpy)", t_np, t_rs))
    return rows


if __name__ == "__main__":
    import os

    print(f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, RAYON_NUM_THREADS={os.environ.get('RAYON_NUM_THREADS')}")
    print(f"{'step':<62} {'numpy ms':>10} {'Rust ms':>10} {'speed-up':>9}")
    for name, t_np, t_rs in compare():
        print(f"{name:<62} {t_np:>10.3f} {t_rs:>10.3f} {t_np / t_rs:>8.1f}x")
