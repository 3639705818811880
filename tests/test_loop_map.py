"""Map save/load (npz + PLY, no pickle) and relocalisation against a saved map."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mambavo.data.synthetic import look_rotation
from mambavo.loop import KeyframeMap, LoopCloser, Vocabulary, load_map
from mambavo.loop.scenario import loop_scenario


@pytest.fixture(scope="module")
def saved_map(tmp_path_factory):
    sc = loop_scenario(1.0, 12.0)
    cl = LoopCloser(sc.intrinsics)
    for k in range(len(sc)):
        img, depth = sc.render(k)
        cl.add_keyframe(k, float(k), img, sc.matrices[k], depth_map=depth)
    root = tmp_path_factory.mktemp("map")
    cl.save_map(root)
    cl.close()
    return sc, cl, root


def test_round_trip(saved_map):
    sc, cl, root = saved_map
    m = load_map(root)
    assert len(m) == len(cl.map) == len(sc)
    for a, b in zip(cl.map.keyframes, m.keyframes):
        assert a.index == b.index and a.timestamp == b.timestamp and a.scale == b.scale
        assert np.array_equal(a.pose, b.pose)
        assert np.array_equal(a.keypoints, b.keypoints) and np.array_equal(a.descriptors, b.descriptors)
        assert np.array_equal(a.depths, b.depths, equal_nan=True) and np.array_equal(a.colors, b.colors)
        assert np.array_equal(a.bow.words, b.bow.words) and np.array_equal(a.bow.weights, b.bow.weights)
    meta = json.loads((root / "map.json").read_text())
    assert meta["format"] == "mambavo-loop-map" and meta["num_keyframes"] == len(sc)
    with np.load(root / "points.npz", allow_pickle=False) as z:
        xyz, rgb = z["xyz"], z["rgb"]
    assert len(xyz) == meta["num_points"] > 5000 and rgb.dtype == np.uint8
    # Points lie on the scene's surfaces: inside the room (1 cm) and, depth edges being
    # filtered, never floating in free space near the camera path.
    lo, hi = sc.scene.lo - 0.01, sc.scene.hi + 0.01
    gap = np.abs(sc.scene.clearance(xyz))
    assert np.median(gap) < 3e-3 and np.percentile(gap, 99.5) < 0.01 and gap.max() < 0.03
    assert np.mean((xyz >= lo) & (xyz <= hi)) == 1.0
    ply = (root / "points.ply").read_bytes()
    header, body = ply.split(b"end_header\n", 1)
    assert f"element vertex {len(xyz)}".encode() in header and len(body) == 15 * len(xyz)
    rec = np.frombuffer(body, dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)])
    assert np.allclose(rec["xyz"], xyz, atol=1e-5) and np.array_equal(rec["rgb"], rgb)


def test_relocalise_against_saved_map(saved_map):
    sc, _, root = saved_map
    m = load_map(root)
    # A new view between keyframes 5 and 6, 10 cm off the circle.
    ang = np.radians(12.0 * 5.5)
    t = np.eye(4)
    t[:3, :3] = look_rotation(ang + 0.05, -0.08, 0.0)
    t[:3, 3] = [1.1 * np.cos(ang), 1.1 * np.sin(ang), 1.35]
    img, _ = sc.scene.render(sc.camera, t)
    res = m.relocalise(img)
    assert res.success and res.keyframe_index in (4, 5, 6, 7) and res.num_inliers >= 50
    from mambavo.eval.transforms import poses_to_matrices

    est = poses_to_matrices(res.pose[None])[0]
    assert np.linalg.norm(est[:3, 3] - t[:3, 3]) < 0.03
    ang_err = np.degrees(np.arccos(np.clip((np.trace(est[:3, :3].T @ t[:3, :3]) - 1) / 2, -1, 1)))
    assert ang_err < 0.5
    blank = m.relocalise(np.zeros((240, 320), np.uint8))
    assert not blank.success and blank.status == "too_few_features" and np.isnan(blank.pose).all()


def test_corrupt_or_mismatched_maps(saved_map, tmp_path):
    sc, cl, root = saved_map
    bad = tmp_path / "bad"
    cl.map.save(bad)
    (bad / "keyframes.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="keyframes.npz"):
        load_map(bad)
    (bad / "map.json").write_text('{"format": "other"}')
    with pytest.raises(ValueError, match="map.json"):
        load_map(bad)
    with pytest.raises(FileNotFoundError):
        load_map(tmp_path / "nothing")
    other = Vocabulary.train([kf.descriptors for kf in cl.map.keyframes[:4]], k=3, levels=2)
    with pytest.raises(ValueError, match="vocabulary"):
        KeyframeMap.load(root, vocabulary=other)
