"""The loop-closure map: keyframes (poses, timestamps, ORB features with depths, BoW
vectors) and coloured points; saving, loading and relocalisation against it.

Map directory format (version 1, no pickle anywhere; read with ``np.load(allow_pickle=False)``):

* ``map.json``: ``{"format": "mambavo-loop-map", "version": 1, "intrinsics": [fx, fy, cx,
  cy], "vocabulary": <fingerprint>, "num_keyframes", "num_points"}``.
* ``keyframes.npz``: per keyframe ``index`` (K,) int64, ``timestamp`` (K,) float64, ``pose``
  (K, 7) camera-to-world ``[t q]``, ``scale`` (K,) (Sim(3) scale of its depths),
  ``image_size`` (K, 2) ``[width, height]``; features of all keyframes concatenated, keyframe
  k owning rows ``feature_offsets[k]:feature_offsets[k+1]``: ``keypoints`` (F, 2) float32
  pixels, ``descriptors`` (F, 32) uint8 ORB, ``depths`` (F,) float32 (NaN unknown, in the
  keyframe's units), ``colors`` (F, 3) uint8 RGB; BoW vectors likewise by ``bow_offsets``:
  ``bow_words`` (B,) int32, ``bow_weights`` (B,) float64.
* ``points.npz``: ``xyz`` (P, 3) float64 world points, ``rgb`` (P, 3) uint8, ``keyframe``
  (P,) int64 (the keyframe index each point was lifted from).
* ``points.ply``: the same points as a binary little-endian PLY (float x, y, z; uchar red,
  green, blue), for viewers such as MeshLab or CloudCompare.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Union

import numpy as np

from mambavo.eval.transforms import matrix_to_quat, quat_to_matrix
from mambavo.loop._util import as_gray_image, as_intrinsics, as_pose, as_real_array, check_int, check_real
from mambavo.loop.features import describe_points, extract_orb, match_descriptors
from mambavo.loop.keyframe import Keyframe
from mambavo.loop.verify import VerifyConfig
from mambavo.loop.vocabulary import BowDatabase, BowVector, Vocabulary, default_vocabulary

__all__ = ["KeyframeMap", "RelocalisationResult", "load_map", "make_keyframe", "write_ply", "MAP_FORMAT"]

MAP_FORMAT = "mambavo-loop-map"
MAP_VERSION = 1


def _colors_at(image: np.ndarray, kp: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    u = np.clip(np.rint(kp[:, 0]).astype(np.int64), 0, w - 1)
    v = np.clip(np.rint(kp[:, 1]).astype(np.int64), 0, h - 1)
    px = image[v, u]
    if image.ndim == 2:
        px = np.repeat(px[:, None], 3, axis=1)
    return np.ascontiguousarray(px[:, :3], dtype=np.uint8)


def make_keyframe(index: int, timestamp: float, image: np.ndarray, pose, intrinsics, vocabulary: Vocabulary, *,
                  points2d=None, depths=None, points3d=None, depth_map=None, n_features: int = 1000) -> Keyframe:
    """Builds a `Keyframe`: ORB features of ``image`` (their BoW vector from ``vocabulary``),
    depths for them from ``depth_map`` (H×W, in the keyframe's units, ≤ 0 / NaN = unknown),
    plus ORB descriptors at the tracker's own points ``points2d`` (M, 2) with ``depths`` (M,)
    or world ``points3d`` (M, 3), which carry depths. See `mambavo.loop.LoopCloser.add_keyframe`."""
    gray = as_gray_image(image)
    as_intrinsics(intrinsics)
    p = as_pose(pose)
    feats = extract_orb(image, n_features)
    d = np.full(len(feats), np.nan, np.float32)
    if depth_map is not None:
        dm = as_real_array(depth_map, "depth_map", allow_nan=True)
        if dm.shape != gray.shape:
            raise ValueError(f"depth_map must have the image's shape {gray.shape}, got {dm.shape}")
        if len(feats):
            import cv2

            u = np.clip(np.rint(feats.keypoints[:, 0]).astype(np.int64), 0, gray.shape[1] - 1)
            v = np.clip(np.rint(feats.keypoints[:, 1]).astype(np.int64), 0, gray.shape[0] - 1)
            z = dm[v, u]
            # Corners often sit on depth edges: drop depths whose 5×5 neighbourhood spans
            # more than 3 % of the depth (the nearest pixel may belong to either surface).
            clean = np.where(np.isfinite(dm) & (dm > 0), dm, 0.0).astype(np.float32)
            kernel = np.ones((5, 5), np.uint8)
            hi = cv2.dilate(clean, kernel)[v, u]
            lo = cv2.erode(np.where(clean > 0, clean, np.float32(np.inf)), kernel)[v, u]
            ok = np.isfinite(z) & (z > 0) & (hi - lo <= 0.03 * z)
            # Away from edges, bilinear interpolation at the sub-pixel keypoint.
            kp = feats.keypoints.astype(np.float32)
            z = np.where(ok, cv2.remap(clean, kp[:, :1], kp[:, 1:2], cv2.INTER_LINEAR,
                                       borderMode=cv2.BORDER_REPLICATE)[:, 0], np.nan)
            d = np.where(ok, z, np.nan).astype(np.float32)
    bow = vocabulary.transform(feats.descriptors)
    if points2d is not None:
        pts = as_real_array(points2d, "points2d", (None, 2))
        if depths is not None and points3d is not None:
            raise ValueError("give depths or points3d for points2d, not both")
        if depths is not None:
            z = as_real_array(depths, "depths", (len(pts),), allow_nan=True)
        elif points3d is not None:
            xw = as_real_array(points3d, "points3d", (len(pts), 3), allow_nan=True)
            r = quat_to_matrix(p[3:7])
            z = ((xw - p[:3]) @ r)[:, 2]
        else:
            raise ValueError("points2d needs depths (M,) or points3d (M, 3)")
        z = np.where(np.isfinite(z) & (z > 0), z, np.nan)
        kept, extra = describe_points(image, pts)
        feats = feats.concat(extra)
        d = np.concatenate([d, z[kept].astype(np.float32)])
    elif depths is not None or points3d is not None:
        raise ValueError("depths / points3d need points2d (the pixels they belong to)")
    colors = _colors_at(image if image.ndim == 3 else gray, feats.keypoints)
    return Keyframe(index=check_int(index, "index"), timestamp=check_real(timestamp, "timestamp"), pose=p,
                    keypoints=feats.keypoints, descriptors=feats.descriptors, depths=d, colors=colors, bow=bow,
                    scale=1.0, image_size=(gray.shape[1], gray.shape[0]))


@dataclass(frozen=True)
class RelocalisationResult:
    """``pose``: (7,) camera-to-world ``[t q]`` of the query image (NaN unless ``success``);
    ``keyframe_index``: the map keyframe it was registered to; ``num_inliers``, ``score``
    (BoW score of that keyframe); ``status``: "success", "too_few_features", "no_candidate"
    or "not_verified"."""

    success: bool
    pose: np.ndarray
    keyframe_index: int
    num_inliers: int
    score: float
    status: str


class KeyframeMap:
    """Keyframes of a run, with a BoW database over them. ``intrinsics`` ``[fx fy cx cy]``."""

    def __init__(self, intrinsics, vocabulary: Optional[Vocabulary] = None):
        self.intrinsics = as_intrinsics(intrinsics)
        self.vocabulary = default_vocabulary() if vocabulary is None else vocabulary
        if not isinstance(self.vocabulary, Vocabulary):
            raise TypeError(f"vocabulary must be a Vocabulary, got {type(self.vocabulary).__name__}")
        self.keyframes: List[Keyframe] = []
        self._slot: Dict[int, int] = {}
        self.database = BowDatabase(self.vocabulary)

    def __len__(self) -> int:
        return len(self.keyframes)

    def __getitem__(self, index: int) -> Keyframe:
        return self.keyframes[self._slot[index]]

    def __contains__(self, index) -> bool:
        return index in self._slot

    def slot(self, index: int) -> int:
        return self._slot[index]

    def add(self, kf: Keyframe) -> None:
        if not isinstance(kf, Keyframe):
            raise TypeError(f"kf must be a Keyframe, got {type(kf).__name__}")
        if kf.index in self._slot:
            raise ValueError(f"keyframe {kf.index} is already in the map")
        if self.keyframes and kf.index <= self.keyframes[-1].index:
            raise ValueError(f"keyframe indices must increase: {kf.index} after {self.keyframes[-1].index}")
        self._slot[kf.index] = len(self.keyframes)
        self.keyframes.append(kf)
        self.database.add(kf.index, kf.bow, kf.timestamp)

    @property
    def indices(self) -> np.ndarray:
        return np.array([kf.index for kf in self.keyframes], np.int64)

    @property
    def poses(self) -> np.ndarray:
        return np.array([kf.pose for kf in self.keyframes]).reshape(-1, 7)

    @property
    def timestamps(self) -> np.ndarray:
        return np.array([kf.timestamp for kf in self.keyframes], np.float64)

    def points(self):
        """``(xyz (P, 3), rgb (P, 3) uint8, keyframe (P,))``: every keyframe feature with a
        depth, lifted to the world through the keyframe's (corrected) Sim(3) pose."""
        xyz, rgb, owner = [], [], []
        for kf in self.keyframes:
            ok = kf.has_depth
            xyz.append(kf.points_world(self.intrinsics)[ok])
            rgb.append(kf.colors[ok])
            owner.append(np.full(int(ok.sum()), kf.index, np.int64))
        if not xyz:
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.int64)
        return np.concatenate(xyz), np.concatenate(rgb), np.concatenate(owner)

    # --- files ---------------------------------------------------------------------------------
    def save(self, directory: Union[str, os.PathLike]) -> Path:
        """Writes the map directory described in the module docstring."""
        root = Path(directory)
        root.mkdir(parents=True, exist_ok=True)
        kfs = self.keyframes
        f_off = np.cumsum([0] + [len(kf) for kf in kfs]).astype(np.int64)
        b_off = np.cumsum([0] + [len(kf.bow) for kf in kfs]).astype(np.int64)

        def cat(get, shape, dtype):
            parts = [get(kf) for kf in kfs]
            return np.concatenate(parts).astype(dtype) if parts else np.zeros(shape, dtype)

        np.savez_compressed(
            root / "keyframes.npz",
            index=np.array([kf.index for kf in kfs], np.int64),
            timestamp=np.array([kf.timestamp for kf in kfs], np.float64),
            pose=self.poses.astype(np.float64), scale=np.array([kf.scale for kf in kfs], np.float64),
            image_size=np.array([kf.image_size for kf in kfs], np.int64).reshape(-1, 2),
            feature_offsets=f_off, bow_offsets=b_off,
            keypoints=cat(lambda kf: kf.keypoints, (0, 2), np.float32),
            descriptors=cat(lambda kf: kf.descriptors, (0, 32), np.uint8),
            depths=cat(lambda kf: kf.depths, (0,), np.float32),
            colors=cat(lambda kf: kf.colors, (0, 3), np.uint8),
            bow_words=cat(lambda kf: kf.bow.words, (0,), np.int32),
            bow_weights=cat(lambda kf: kf.bow.weights, (0,), np.float64),
        )
        xyz, rgb, owner = self.points()
        np.savez_compressed(root / "points.npz", xyz=xyz, rgb=rgb, keyframe=owner)
        write_ply(root / "points.ply", xyz, rgb)
        meta = {"format": MAP_FORMAT, "version": MAP_VERSION, "intrinsics": self.intrinsics.tolist(),
                "vocabulary": self.vocabulary.fingerprint, "num_keyframes": len(kfs), "num_points": int(len(xyz))}
        (root / "map.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
        return root

    @classmethod
    def load(cls, directory: Union[str, os.PathLike], vocabulary: Optional[Vocabulary] = None) -> "KeyframeMap":
        """Reads a map directory; ``vocabulary`` must be the one the map was built with
        (default: the shipped one). Corrupt files raise ``ValueError`` naming the file."""
        root = Path(directory)
        meta_path = root / "map.json"
        if not meta_path.is_file():
            raise FileNotFoundError(f"no map at {str(root)!r} (map.json missing)")
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            if meta.get("format") != MAP_FORMAT or meta.get("version") != MAP_VERSION:
                raise ValueError(f"format {meta.get('format')!r} version {meta.get('version')!r} is not "
                                 f"{MAP_FORMAT!r} version {MAP_VERSION}")
        except (ValueError, UnicodeDecodeError) as exc:
            raise ValueError(f"{str(meta_path)!r} is not a valid map description: {exc}") from exc
        m = cls(meta["intrinsics"], vocabulary)
        if meta.get("vocabulary") != m.vocabulary.fingerprint:
            raise ValueError(f"the map at {str(root)!r} was built with vocabulary {meta.get('vocabulary')!r}, "
                             f"not {m.vocabulary.fingerprint!r}")
        path = root / "keyframes.npz"
        try:
            with np.load(path, allow_pickle=False) as z:
                a = {n: z[n] for n in z.files}
            n = len(a["index"])
            f_off, b_off = a["feature_offsets"], a["bow_offsets"]
            if a["pose"].shape != (n, 7) or f_off.shape != (n + 1,) or b_off.shape != (n + 1,):
                raise ValueError("inconsistent keyframe array shapes")
            if np.any(np.diff(f_off) < 0) or f_off[-1] != len(a["keypoints"]) or np.any(np.diff(b_off) < 0) \
                    or b_off[-1] != len(a["bow_words"]):
                raise ValueError("inconsistent offsets")
            if a["descriptors"].dtype != np.uint8 or a["descriptors"].shape[1:] != (32,):
                raise ValueError("descriptors must be (F, 32) uint8")
            for i in range(n):
                f0, f1, b0, b1 = f_off[i], f_off[i + 1], b_off[i], b_off[i + 1]
                words = a["bow_words"][b0:b1].astype(np.int32)
                if len(words) and (words.min() < 0 or words.max() >= m.vocabulary.num_words):
                    raise ValueError("BoW word out of the vocabulary's range")
                m.add(Keyframe(index=int(a["index"][i]), timestamp=float(a["timestamp"][i]),
                               pose=a["pose"][i].astype(np.float64), keypoints=a["keypoints"][f0:f1],
                               descriptors=a["descriptors"][f0:f1], depths=a["depths"][f0:f1],
                               colors=a["colors"][f0:f1], bow=BowVector(words, a["bow_weights"][b0:b1]),
                               scale=float(a["scale"][i]), image_size=tuple(int(v) for v in a["image_size"][i])))
        except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            if isinstance(exc, FileNotFoundError):
                raise
            raise ValueError(f"{str(path)!r} is not a valid keyframe file: {exc}") from exc
        return m

    # --- relocalisation ---------------------------------------------------------------------------
    def relocalise(self, image, *, top_k: int = 5, n_features: int = 1000,
                   config: VerifyConfig = VerifyConfig()) -> RelocalisationResult:
        """Camera-to-world pose of ``image`` in this map: BoW query for the ``top_k`` most
        similar keyframes, ORB matching against each one's features with depth, PnP-RANSAC
        (Rust) against their world points; the keyframe with the most inliers (at least
        ``config.min_inliers``) wins."""
        from mambavo.solvers import pnp_ransac

        top_k = check_int(top_k, "top_k", 1)
        feats = extract_orb(image, n_features)
        fail = lambda status, idx=-1, n=0, s=float("nan"): RelocalisationResult(  # noqa: E731
            False, np.full(7, np.nan), idx, n, s, status)
        if len(feats) < config.min_matches:
            return fail("too_few_features")
        bow = self.vocabulary.transform(feats.descriptors)
        hits = self.database.query(bow, max_results=top_k)
        if not hits:
            return fail("no_candidate")
        best = None
        for h in hits:
            kf = self[h.key]
            has = np.nonzero(kf.has_depth)[0]
            if len(has) < config.min_matches:
                continue
            mt = match_descriptors(feats.descriptors, kf.descriptors[has], max_distance=config.max_hamming,
                                   ratio=config.ratio)
            if len(mt) < config.min_matches:
                continue
            xw = kf.points_world(self.intrinsics)[has[mt[:, 1]]]
            res = pnp_ransac(xw, feats.keypoints[mt[:, 0]].astype(np.float64), self.intrinsics,
                             config.threshold_px, seed=config.seed)
            if res.success and res.num_inliers >= config.min_inliers and (best is None or res.num_inliers > best[1].num_inliers):
                best = (h, res)
        if best is None:
            return fail("not_verified", hits[0].key, 0, hits[0].score)
        h, res = best
        r_cw = quat_to_matrix(res.pose_cw[3:7])
        r_wc = r_cw.T
        pose = np.concatenate([-r_wc @ res.pose_cw[:3], matrix_to_quat(r_wc)])
        return RelocalisationResult(True, pose, h.key, int(res.num_inliers), h.score, "success")


def load_map(directory: Union[str, os.PathLike], vocabulary: Optional[Vocabulary] = None) -> KeyframeMap:
    """`KeyframeMap.load`."""
    return KeyframeMap.load(directory, vocabulary)


def write_ply(path: Union[str, os.PathLike], xyz: np.ndarray, rgb: np.ndarray) -> Path:
    """Binary little-endian PLY of points (float32 x y z) with uchar colours."""
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    rgb = np.asarray(rgb).reshape(-1, 3)
    if len(xyz) != len(rgb):
        raise ValueError(f"{len(xyz)} points but {len(rgb)} colours")
    rec = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rec["r"], rec["g"], rec["b"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    header = ("ply\nformat binary_little_endian 1.0\ncomment mambavo loop-closure map\n"
              f"element vertex {len(xyz)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    p = Path(path)
    with open(p, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.tobytes())
    return p
