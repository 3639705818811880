"""The Rust vocabulary (rust/bow.rs via mambavo._core): parity with the numpy reference, the
``.bin`` format, determinism across thread counts, the ``mambavo vocab build`` command and
covisibility-normalised candidate scoring."""

from __future__ import annotations

import numpy as np
import pytest

from mambavo import _core
from mambavo.loop import (
    DEFAULT_VOCABULARY_PATH, BowDatabase, BowVector, LoopCloser, LoopDetector, Vocabulary, default_vocabulary,
    extract_orb,
)
from mambavo.loop import _reference as ref
from mambavo.loop.scenario import loop_scenario
from mambavo.loop.train_vocabulary import build_vocabulary


@pytest.fixture(scope="module")
def scenario():
    return loop_scenario(1.0, 30.0)  # 13 views around the room


@pytest.fixture(scope="module")
def descriptor_sets(scenario):
    return [extract_orb(scenario.render(k)[0], 500).descriptors for k in range(len(scenario))]


@pytest.fixture(scope="module")
def small_vocabulary(descriptor_sets):
    return Vocabulary.train(descriptor_sets, k=6, levels=3, seed=3, info={"note": "test"})


def clustered(n_images: int, per_image: int, seed: int = 0):
    """Descriptors around 300 random centres with a few flipped bits."""
    rng = np.random.default_rng(seed)
    centres = rng.integers(0, 256, (300, 32), dtype=np.uint8)
    out = []
    for _ in range(n_images):
        d = centres[rng.integers(0, 300, per_image)].copy()
        rows, cols = rng.integers(0, per_image, per_image * 2), rng.integers(0, 32, per_image * 2)
        d[rows, cols] ^= np.uint8(1) << rng.integers(0, 8, per_image * 2).astype(np.uint8)
        out.append(d)
    return out


@pytest.mark.parametrize("which", ["shipped", "small"])
def test_rust_matches_numpy_reference(which, descriptor_sets, small_vocabulary):
    voc = default_vocabulary() if which == "shipped" else small_vocabulary
    bows, refs = [], []
    for d in descriptor_sets:
        assert np.array_equal(voc.words_of(d), ref.words_of(voc, d))
        b = voc.transform(d)
        rw, rv = ref.transform(voc, d)
        assert b.words.dtype == np.int32 and np.array_equal(b.words, rw)
        np.testing.assert_allclose(b.weights, rv, rtol=0, atol=1e-12)
        bows.append(b)
        refs.append((rw, rv))
    for i, a in enumerate(bows):
        for j, b in enumerate(bows):
            assert abs(a.score(b) - ref.score(*refs[i], *refs[j])) <= 1e-12
    db = BowDatabase(voc)
    for k, b in enumerate(bows):
        db.add(k, b, float(k))
    for q in (0, 5, 12):
        np.testing.assert_allclose(db.scores(bows[q]), ref.database_scores(refs, *refs[q]), rtol=0, atol=1e-12)
        hits = db.query(bows[q], max_results=4, max_key=q - 2)
        brute = sorted(((-bows[q].score(bows[k]), k) for k in range(len(bows)) if k <= q - 2
                        and bows[q].score(bows[k]) > 0))[:4]
        assert [h.key for h in hits] == [k for _, k in brute]
    # Random descriptors (not ORB), and the empty image.
    rnd = np.random.default_rng(1).integers(0, 256, (700, 32), dtype=np.uint8)
    assert np.array_equal(voc.words_of(rnd), ref.words_of(voc, rnd))
    assert len(voc.transform(np.zeros((0, 32), np.uint8))) == 0


def test_bin_round_trip_gives_identical_scores(descriptor_sets, small_vocabulary, tmp_path):
    voc = small_vocabulary
    path = voc.save(tmp_path / "v.bin")
    assert path.read_bytes()[:8] == b"MVOVOCAB"
    back = Vocabulary.load(path)
    assert back.fingerprint == voc.fingerprint and back.info == voc.info and back.info["note"] == "test"
    for name in ("centroids", "children", "node_word", "idf"):
        assert np.array_equal(getattr(back, name), getattr(voc, name))
    b1 = [voc.transform(d) for d in descriptor_sets]
    b2 = [back.transform(d) for d in descriptor_sets]
    assert np.array_equal(np.array([[x.score(y) for y in b1] for x in b1]),
                          np.array([[x.score(y) for y in b2] for x in b2]))
    # .npz and .bin hold the same vocabulary; the shipped one is a .bin.
    assert Vocabulary.load(voc.save(tmp_path / "v.npz")).fingerprint == voc.fingerprint
    assert DEFAULT_VOCABULARY_PATH.suffix == ".bin"
    assert default_vocabulary().fingerprint == "598edf1decf0e6ad"  # unchanged by the conversion from .npz


def test_corrupt_truncated_and_foreign_bin_files(small_vocabulary, tmp_path):
    good = small_vocabulary.save(tmp_path / "good.bin").read_bytes()
    cases = {
        "empty.bin": b"",
        "short.bin": good[:20],
        "truncated.bin": good[: len(good) // 2],
        "lastbyte.bin": good[:-1],
        "trailing.bin": good + b"\0",
        "flipped.bin": good[:200] + bytes([good[200] ^ 0x04]) + good[201:],
        "version.bin": good[:8] + (7).to_bytes(4, "little") + good[12:],
        "garbage.bin": b"this is not a vocabulary file at all, just some text" * 3,
    }
    small_vocabulary.save(tmp_path / "foreign.npz")
    cases["npz_renamed.bin"] = (tmp_path / "foreign.npz").read_bytes()
    for name, data in cases.items():
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(ValueError, match=name.replace(".", r"\.")):
            Vocabulary.load(p)
    # A foreign file with any other suffix is tried as .bin and rejected by its magic.
    other = tmp_path / "image.png"
    other.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    with pytest.raises(ValueError, match="image.png.*magic"):
        Vocabulary.load(other)
    with pytest.raises(FileNotFoundError):
        Vocabulary.load(tmp_path / "missing.bin")
    with pytest.raises(ValueError, match="must end in"):
        small_vocabulary.save(tmp_path / "v.txt")


def test_training_is_deterministic_across_thread_counts():
    sets = clustered(10, 2000)  # 20,000 descriptors: the root node takes the parallel paths
    prints = {Vocabulary.train(sets, k=8, levels=3, seed=5, threads=t).fingerprint for t in (1, 2, 3)}
    assert len(prints) == 1
    assert Vocabulary.train(sets, k=8, levels=3, seed=5).fingerprint in prints
    assert Vocabulary.train(sets, k=8, levels=3, seed=6, threads=2).fingerprint not in prints
    with pytest.raises(ValueError, match="threads"):
        Vocabulary.train(sets, k=8, levels=3, threads=0)


def test_core_bad_input():
    voc = default_vocabulary()
    with pytest.raises(ValueError, match="increasing"):
        _core.bow_score(np.array([3, 1], np.int32), np.array([0.5, 0.5]), np.zeros(0, np.int32), np.zeros(0))
    with pytest.raises(TypeError, match="words"):
        _core.bow_score(np.array([1, 3], np.int64), np.array([0.5, 0.5]), np.zeros(0, np.int32), np.zeros(0))
    with pytest.raises(ValueError, match="equal length"):
        _core.bow_score(np.array([1, 3], np.int32), np.array([0.5]), np.zeros(0, np.int32), np.zeros(0))
    db = BowDatabase(voc)
    with pytest.raises(ValueError, match="word ids"):
        db.add(0, BowVector(np.array([voc.num_words], np.int32), np.array([1.0])))
    with pytest.raises(TypeError, match="descriptors"):
        voc.words_of(np.zeros((4, 32), np.float32))
    with pytest.raises(ValueError, match="canonical|consecutive"):
        ch = voc.children.copy()
        ch[0, [0, 1]] = ch[0, [1, 0]]
        Vocabulary(voc.k, voc.levels, voc.centroids, ch, voc.node_word, voc.idf)
    with pytest.raises(ValueError, match="distinct"):
        Vocabulary.train([np.zeros((5, 32), np.uint8)] * 2, k=4, levels=2)


def _write_images(folder, scenario, n):
    import cv2

    folder.mkdir()
    for k in range(n):
        cv2.imwrite(str(folder / f"{k:03d}.png"), scenario.render(k)[0])


def test_cli_builds_a_vocabulary_from_a_folder(scenario, tmp_path, capsys):
    from mambavo.cli import main

    _write_images(tmp_path / "imgs", scenario, 6)
    out = tmp_path / "voc.bin"
    rc = main(["vocab", "build", str(tmp_path / "imgs"), "--out", str(out), "--k", "5", "--levels", "3",
               "--max-features", "300", "--seed", "2"])
    assert rc == 0, capsys.readouterr().err
    voc = Vocabulary.load(out)
    assert voc.k == 5 and voc.levels == 3 and voc.info["images"] == 6 and voc.info["orb_features"] == 300
    # Files and folders mix; the same inputs and seed give the same vocabulary.
    files = sorted((tmp_path / "imgs").glob("*.png"))
    same = build_vocabulary([files[0], tmp_path / "imgs"], k=5, levels=3, seed=2, max_features=300)
    assert same.info["images"] == 7
    again = build_vocabulary([tmp_path / "imgs"], k=5, levels=3, seed=2, max_features=300)
    assert again.fingerprint == voc.fingerprint
    # Errors are messages and exit status 2, not tracebacks.
    assert main(["vocab", "build", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    assert "nothing" in capsys.readouterr().err


def test_empty_image_and_too_few_features(tmp_path, capsys):
    import cv2

    from mambavo.cli import main

    blank = tmp_path / "blank"
    blank.mkdir()
    for k in range(3):
        cv2.imwrite(str(blank / f"{k}.png"), np.full((120, 160), 128, np.uint8))
    with pytest.raises(ValueError, match="too few features"):
        build_vocabulary([blank])
    assert main(["vocab", "build", str(blank), "--out", str(tmp_path / "v.bin")]) == 2
    assert "too few features" in capsys.readouterr().err
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty.png"):
        build_vocabulary([empty, empty])
    with pytest.raises(ValueError, match="image"):
        extract_orb(np.zeros((0, 0), np.uint8))
    closer = LoopCloser([100.0, 100.0, 80.0, 60.0], threaded=False)
    with pytest.raises(ValueError, match="image"):
        closer.add_keyframe(0, 0.0, np.zeros((0, 0), np.uint8), np.eye(4))
    # An image without features is not an error for the closer: it just finds no loop.
    closer.add_keyframe(0, 0.0, np.zeros((60, 80), np.uint8), np.eye(4))
    assert closer.stats["keyframes"] == 1 and closer.loops == []


def test_covisible_normalisation_and_exclusion():
    voc = default_vocabulary()
    rng = np.random.default_rng(0)
    place = [rng.integers(0, 256, (400, 32), dtype=np.uint8) for _ in range(3)]

    def noisy(d):
        d = d.copy()
        d[rng.integers(0, 400, 60), rng.integers(0, 32, 60)] ^= np.uint8(1)
        return voc.transform(d)

    # Keys 0, 1: place A; 2..9: place B; 10: place A again; 11: place C.
    bows = {0: noisy(place[0]), 1: noisy(place[0])}
    bows.update({k: noisy(place[1]) for k in range(2, 10)})
    bows[10] = noisy(place[0])
    det = LoopDetector(voc, min_keyframe_gap=3, consistency=1, min_normalized_score=0.5)
    for k in range(10):
        det.detect(k, float(k), bows[k])
    q = bows[10]
    # Without covisibility the reference is keyframe 9 (another place): a low score, so the
    # revisit of place A normalises to well above 1.
    r_prev = det.detect(10, 10.0, q, add=False)
    assert r_prev.reference_score == pytest.approx(q.score(bows[9]))
    assert r_prev.candidates and r_prev.candidates[0].match_key in (0, 1)
    # With covisible keyframe 1 (it shares map points with 10) the reference is its score,
    # and keyframe 1 itself is no candidate; 0 still is.
    r_cov = det.detect(10, 10.0, q, add=False, covisible=[1, 9])
    assert r_cov.reference_score == pytest.approx(max(q.score(bows[1]), q.score(bows[9])))
    assert [c.match_key for c in r_cov.candidates][:1] == [0]
    assert all(c.match_key not in (1, 9) for c in r_cov.candidates)
    assert r_cov.candidates[0].normalized_score == pytest.approx(q.score(bows[0]) / r_cov.reference_score)
    # Unknown covisible keys fall back to the previous keyframe.
    r_unknown = det.detect(10, 10.0, q, add=False, covisible=[42])
    assert r_unknown.reference_score == pytest.approx(r_prev.reference_score)
    with pytest.raises(TypeError, match="covisible"):
        det.detect(10, 10.0, q, covisible="1, 9")
    with pytest.raises(TypeError, match="covisible"):
        det.detect(10, 10.0, q, covisible=[1.5])


def test_loop_closer_passes_covisible_to_the_detector(monkeypatch):
    closer = LoopCloser([100.0, 100.0, 80.0, 60.0], threaded=False)
    seen = []
    real = closer.detector.detect

    def spy(key, timestamp, bow, **kw):
        seen.append(kw.get("covisible"))
        return real(key, timestamp, bow, **kw)

    monkeypatch.setattr(closer.detector, "detect", spy)
    img = np.random.default_rng(0).integers(0, 256, (60, 80), dtype=np.uint8)
    closer.add_keyframe(0, 0.0, img, np.eye(4))
    closer.add_keyframe(1, 1.0, img, np.eye(4), covisible=np.array([0]))
    closer.add_keyframe(2, 2.0, img, np.eye(4), covisible=[1, 0, 1])
    assert seen == [None, (0,), (0, 1)]
    with pytest.raises(TypeError, match="covisible"):
        closer.add_keyframe(3, 3.0, img, np.eye(4), covisible=3)


def test_covisibility_index():
    from mambavo.loop import CovisibilityIndex

    cov = CovisibilityIndex(min_shared=3)
    cov.add(0, np.arange(0, 10))
    cov.add(1, np.arange(5, 15))
    cov.add(2, [100, 101])
    assert cov.shared(np.arange(8, 20)) == {0: 2, 1: 7}
    assert cov.covisible(np.arange(8, 20)) == [1]
    assert cov.covisible(np.arange(8, 20), min_shared=1) == [1, 0]
    assert cov.covisible([]) == [] and len(cov) == 3 and 2 in cov
    with pytest.raises(ValueError, match="already"):
        cov.add(1, [1])
    with pytest.raises(TypeError, match="point_ids"):
        cov.add(3, np.zeros(3))
    with pytest.raises(ValueError, match="min_shared"):
        CovisibilityIndex(0)
