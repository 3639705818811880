"""Vocabulary tree, BoW vectors, inverted-file database, loop detector (mambavo.loop.vocabulary)."""

from __future__ import annotations

import numpy as np
import pytest

from mambavo.loop import (
    DEFAULT_VOCABULARY_PATH, BowDatabase, BowVector, LoopDetector, Vocabulary, default_vocabulary, extract_orb,
)
from mambavo.loop.scenario import loop_scenario


@pytest.fixture(scope="module")
def descriptor_sets():
    sc = loop_scenario(1.0, 30.0)  # 13 views around the room
    return [extract_orb(sc.render(k)[0], 500).descriptors for k in range(len(sc))]


def dense(v: BowVector, n: int) -> np.ndarray:
    out = np.zeros(n)
    out[v.words] = v.weights
    return out


def test_training_is_deterministic_and_well_formed(descriptor_sets):
    a = Vocabulary.train(descriptor_sets, k=5, levels=3, seed=7)
    b = Vocabulary.train(descriptor_sets, k=5, levels=3, seed=7)
    c = Vocabulary.train(descriptor_sets, k=5, levels=3, seed=8)
    assert a.fingerprint == b.fingerprint
    assert a.fingerprint != c.fingerprint
    assert 50 < a.num_words <= 5 ** 3
    assert a.info["training_images"] == len(descriptor_sets)
    assert a.info["training_descriptors"] == sum(len(d) for d in descriptor_sets)
    # Every training descriptor lands on a leaf; IDF is log(N / n_i) > 0 except for words in every image.
    words = a.words_of(descriptor_sets[0])
    assert words.min() >= 0 and words.max() < a.num_words
    assert np.all(a.idf >= 0) and a.idf.max() <= np.log(len(descriptor_sets)) + 1e-12
    bows_a = [a.transform(d) for d in descriptor_sets]
    bows_b = [b.transform(d) for d in descriptor_sets]
    for x, y in zip(bows_a, bows_b):
        assert np.array_equal(x.words, y.words) and np.array_equal(x.weights, y.weights)


def test_score_is_the_l1_score(descriptor_sets):
    voc = Vocabulary.train(descriptor_sets, k=5, levels=3, seed=1)
    bows = [voc.transform(d) for d in descriptor_sets]
    for v in bows:
        assert v.weights.sum() == pytest.approx(1.0, abs=1e-12)
        assert np.all(np.diff(v.words) > 0) and np.all(v.weights > 0)
        assert v.score(v) == pytest.approx(1.0, abs=1e-12)
    for i in range(len(bows)):
        for j in range(len(bows)):
            s = bows[i].score(bows[j])
            ref = 1.0 - 0.5 * np.abs(dense(bows[i], voc.num_words) - dense(bows[j], voc.num_words)).sum()
            assert s == pytest.approx(ref, abs=1e-12)
            assert s == pytest.approx(bows[j].score(bows[i]), abs=1e-15)
    # Neighbouring views (30 degrees apart) are more alike than opposite ones.
    assert bows[0].score(bows[1]) > bows[0].score(bows[6])


def test_save_load_round_trip_gives_identical_scores(descriptor_sets, tmp_path):
    voc = Vocabulary.train(descriptor_sets, k=6, levels=3, seed=3, info={"note": "test"})
    path = voc.save(tmp_path / "v.npz")
    back = Vocabulary.load(path)
    assert back.fingerprint == voc.fingerprint and back.info["note"] == "test"
    for name in ("centroids", "children", "node_word", "idf"):
        assert np.array_equal(getattr(back, name), getattr(voc, name))
    b1 = [voc.transform(d) for d in descriptor_sets]
    b2 = [back.transform(d) for d in descriptor_sets]
    s1 = np.array([[x.score(y) for y in b1] for x in b1])
    s2 = np.array([[x.score(y) for y in b2] for x in b2])
    assert np.array_equal(s1, s2)
    # The file holds no pickled objects.
    with np.load(path, allow_pickle=False) as z:
        assert str(z["format"]) == "mambavo-orb-vocabulary"


def test_corrupt_vocabulary_files_raise_value_error(descriptor_sets, tmp_path):
    voc = Vocabulary.train(descriptor_sets[:4], k=4, levels=2, seed=0)
    good = voc.save(tmp_path / "good.npz")
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"this is not a zip archive at all")
    with pytest.raises(ValueError, match="garbage.npz"):
        Vocabulary.load(garbage)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError, match="truncated.npz"):
        Vocabulary.load(truncated)
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, format=np.array("something-else"), x=np.zeros(3))
    with pytest.raises(ValueError, match="foreign.npz"):
        Vocabulary.load(foreign)
    # A tree with a cycle / bad child index is rejected.
    with np.load(good, allow_pickle=False) as z:
        arrays = {n: z[n] for n in z.files}
    arrays["children"] = arrays["children"].copy()
    arrays["children"][1, 0] = 1
    broken = tmp_path / "broken.npz"
    np.savez(broken, **arrays)
    with pytest.raises(ValueError, match="broken.npz"):
        Vocabulary.load(broken)
    with pytest.raises(FileNotFoundError):
        Vocabulary.load(tmp_path / "missing.npz")


def test_shipped_vocabulary():
    voc = default_vocabulary()
    assert DEFAULT_VOCABULARY_PATH.stat().st_size < 5e6
    assert voc.k == 8 and voc.levels == 5
    assert voc.num_words > 20_000
    assert voc.info["source"] == "mambavo.data.synthetic"
    assert default_vocabulary() is voc  # loaded once


def test_database_matches_brute_force_and_filters(descriptor_sets):
    voc = default_vocabulary()
    bows = [voc.transform(d) for d in descriptor_sets]
    db = BowDatabase(voc)
    for k, v in enumerate(bows):
        db.add(10 * k, v, timestamp=float(k))
    q = bows[3]
    s = db.scores(q)
    assert np.allclose(s, [q.score(v) for v in bows], atol=1e-12)
    hits = db.query(q, max_results=3)
    assert hits[0].key == 30 and hits[0].score == pytest.approx(1.0)
    assert [h.score for h in hits] == sorted([h.score for h in hits], reverse=True)
    assert all(h.key <= 20 for h in db.query(q, max_key=20))
    assert all(h.timestamp <= 1.0 for h in db.query(q, max_timestamp=1.0))
    with pytest.raises(ValueError, match="already"):
        db.add(0, q)


def test_detector_excludes_recent_keyframes_and_needs_consistency():
    voc = default_vocabulary()
    rng = np.random.default_rng(0)
    base = [rng.integers(0, 256, (400, 32), dtype=np.uint8) for _ in range(4)]
    det = LoopDetector(voc, min_keyframe_gap=3, consistency=2, consistency_window=1, min_normalized_score=0.2)
    bows = []
    prev = None
    # Keyframes 0..3 are four places; 4.. revisit them (same descriptors with a few bits flipped).
    for k in range(8):
        d = base[k % 4].copy()
        if k >= 4:
            flips = rng.integers(0, 400, 40)
            d[flips, rng.integers(0, 32, 40)] ^= np.uint8(1)
        # each keyframe shares half of its descriptors with the next, so the reference score is high
        if k > 0:
            d[:200] = prev[200:]
        prev = d
        bows.append(voc.transform(d))
    results = [det.detect(k, float(k), b) for k, b in enumerate(bows)]
    for r in results[:4]:
        assert r.candidates == ()  # nothing old enough
    assert all(c.match_key <= r.query_key - 3 for r in results for c in r.candidates)
    assert results[4].accepted == ()  # first sighting: consistency 1
    acc = [c for r in results for c in r.accepted]
    # the best accepted candidate is the same place; others are its neighbours (shared halves)
    assert acc and all(r.accepted[0].match_key == r.query_key - 4 for r in results if r.accepted)
    assert all(abs(c.query_key - 4 - c.match_key) <= 1 for c in acc)
    assert all(c.consistency >= 2 for c in acc)


def test_bad_input():
    voc = default_vocabulary()
    with pytest.raises(TypeError, match="descriptor_sets"):
        Vocabulary.train(np.zeros((10, 32), np.uint8))
    with pytest.raises(TypeError, match=r"descriptor_sets\[0\]"):
        Vocabulary.train([np.zeros((10, 32)), np.zeros((10, 32))])
    with pytest.raises(ValueError, match="at least 2 images"):
        Vocabulary.train([np.zeros((10, 32), np.uint8)])
    with pytest.raises(ValueError, match="k must be"):
        Vocabulary.train([np.zeros((1, 32), np.uint8)] * 2, k=1)
    with pytest.raises(ValueError, match="descriptors"):
        voc.transform(np.zeros((10, 31), np.uint8))
    with pytest.raises(TypeError, match="descriptors"):
        voc.transform(np.zeros((10, 32), np.int64))
    with pytest.raises(ValueError, match="image"):
        extract_orb(np.zeros((0, 0), np.uint8))
    with pytest.raises(TypeError, match="image"):
        extract_orb(np.zeros((64, 64), np.float32))
    assert len(extract_orb(np.zeros((64, 64), np.uint8))) == 0  # no features: not an error
    det = LoopDetector(voc)
    det.detect(5, 0.0, voc.transform(np.zeros((0, 32), np.uint8)))
    with pytest.raises(ValueError, match="key must increase"):
        det.detect(5, 1.0, voc.transform(np.zeros((0, 32), np.uint8)))
    with pytest.raises(TypeError, match="bow"):
        det.detect(6, 1.0, [1, 2])
    with pytest.raises(ValueError, match="min_keyframe_gap"):
        LoopDetector(voc, min_keyframe_gap=0)
    with pytest.raises(TypeError, match="vocabulary"):
        BowDatabase("vocab.npz")
