"""ORB features (OpenCV) for place recognition and loop verification.

`extract_orb` detects FAST corners and computes rotated BRIEF descriptors, as ORB-SLAM
does; when the image is low in contrast (too few corners at ``fast_threshold``) it detects
again at ``min_fast_threshold`` — ORB-SLAM's per-cell fallback, here per image.
`describe_points` computes descriptors at given pixels (e.g. the tracker's own keypoints,
which carry depths). Descriptors are (N, 32) uint8 (256 bits); `hamming` and
`hamming_matrix` measure them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mambavo.loop._util import as_gray_image, as_real_array, check_int, check_real

__all__ = ["Features", "extract_orb", "describe_points", "hamming", "hamming_matrix", "match_descriptors"]

DESCRIPTOR_BYTES = 32


@dataclass(frozen=True, eq=False)
class Features:
    """ORB features of one image: ``keypoints`` (N, 2) float32 pixels ``(u, v)``,
    ``descriptors`` (N, 32) uint8, ``octaves`` (N,) int16, ``angles`` (N,) float32 degrees."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    octaves: np.ndarray
    angles: np.ndarray

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    @staticmethod
    def empty() -> "Features":
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, DESCRIPTOR_BYTES), np.uint8),
                        np.zeros(0, np.int16), np.zeros(0, np.float32))

    def concat(self, other: "Features") -> "Features":
        return Features(np.concatenate([self.keypoints, other.keypoints]),
                        np.concatenate([self.descriptors, other.descriptors]),
                        np.concatenate([self.octaves, other.octaves]),
                        np.concatenate([self.angles, other.angles]))


def _from_cv(kps, des) -> Features:
    if des is None or not kps:
        return Features.empty()
    return Features(
        np.array([k.pt for k in kps], np.float32).reshape(-1, 2),
        np.ascontiguousarray(des, dtype=np.uint8),
        np.array([k.octave for k in kps], np.int16),
        np.array([k.angle for k in kps], np.float32),
    )


def _orb(n_features: int, fast_threshold: int, scale_factor: float, n_levels: int):
    import cv2

    return cv2.ORB_create(nfeatures=n_features, scaleFactor=scale_factor, nlevels=n_levels,
                          edgeThreshold=19, patchSize=31, fastThreshold=fast_threshold)


def extract_orb(image, n_features: int = 1000, *, fast_threshold: int = 20, min_fast_threshold: int = 7,
                scale_factor: float = 1.2, n_levels: int = 8) -> Features:
    """ORB keypoints and descriptors of ``image`` (H×W or H×W×3 RGB, uint8).

    Detects at ``fast_threshold``; if that yields fewer than ``n_features // 2`` corners,
    detects again at ``min_fast_threshold`` (low-contrast images). Deterministic.
    """
    gray = as_gray_image(image)
    n_features = check_int(n_features, "n_features", 1)
    fast_threshold = check_int(fast_threshold, "fast_threshold", 1)
    min_fast_threshold = check_int(min_fast_threshold, "min_fast_threshold", 1)
    scale_factor = check_real(scale_factor, "scale_factor", 1.0, strict=True)
    n_levels = check_int(n_levels, "n_levels", 1)
    kps, des = _orb(n_features, fast_threshold, scale_factor, n_levels).detectAndCompute(gray, None)
    if len(kps) < n_features // 2 and min_fast_threshold < fast_threshold:
        kps, des = _orb(n_features, min_fast_threshold, scale_factor, n_levels).detectAndCompute(gray, None)
    return _from_cv(kps, des)


def describe_points(image, points2d, *, size: float = 31.0) -> tuple[np.ndarray, Features]:
    """ORB descriptors at given pixels ``points2d`` (N, 2) (orientation from the intensity
    centroid, pyramid level 0). Returns ``(kept, features)``: ``kept`` (N,) bool marks the
    points OpenCV could describe (not too close to the border), ``features`` their rows."""
    import cv2

    gray = as_gray_image(image)
    pts = as_real_array(points2d, "points2d", (None, 2))
    if len(pts) == 0:
        return np.zeros(0, bool), Features.empty()
    orb = _orb(max(len(pts), 1), 20, 1.2, 1)
    kps = []
    for i, (u, v) in enumerate(pts):
        kp = cv2.KeyPoint(float(u), float(v), float(size), -1.0, 0.0, 0, i)
        kps.append(kp)
    # Orientation as ORB defines it: compute() keeps a given angle, so first estimate it
    # from the intensity centroid of the patch.
    for kp in kps:
        kp.angle = _centroid_angle(gray, kp.pt)
    kps_out, des = orb.compute(gray, kps)
    kept = np.zeros(len(pts), bool)
    if des is None or not kps_out:
        return kept, Features.empty()
    ids = np.array([k.class_id for k in kps_out], np.int64)
    kept[ids] = True
    feats = _from_cv(kps_out, des)
    order = np.argsort(ids, kind="stable")
    return kept, Features(feats.keypoints[order], feats.descriptors[order], feats.octaves[order], feats.angles[order])


def _centroid_angle(gray: np.ndarray, pt, radius: int = 15) -> float:
    u, v = int(round(pt[0])), int(round(pt[1]))
    h, w = gray.shape
    y0, y1, x0, x1 = max(0, v - radius), min(h, v + radius + 1), max(0, u - radius), min(w, u + radius + 1)
    patch = gray[y0:y1, x0:x1].astype(np.float64)
    if patch.size == 0:
        return 0.0
    yy, xx = np.mgrid[y0 - v:y1 - v, x0 - u:x1 - u]
    inside = xx * xx + yy * yy <= radius * radius
    m01 = float((yy * patch)[inside].sum())
    m10 = float((xx * patch)[inside].sum())
    return float(np.degrees(np.arctan2(m01, m10)) % 360.0)


def _as_u64(d: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(d, dtype=np.uint8).view(np.uint64)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamming distances of (N, 32) descriptor arrays (broadcasting)."""
    return np.bitwise_count(np.bitwise_xor(_as_u64(a), _as_u64(b))).sum(axis=-1, dtype=np.int32)


def hamming_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) Hamming distances between (N, 32) and (M, 32) descriptors."""
    ua, ub = _as_u64(a), _as_u64(b)
    return np.bitwise_count(np.bitwise_xor(ua[:, None, :], ub[None, :, :])).sum(axis=-1, dtype=np.int32)


def match_descriptors(query: np.ndarray, train: np.ndarray, *, max_distance: int = 64,
                      ratio: float = 0.8) -> np.ndarray:
    """Nearest-neighbour matches (K, 2) ``[query_idx, train_idx]`` with Lowe's ratio test,
    a maximum Hamming distance and one match per train descriptor (the closest)."""
    import cv2

    max_distance = check_int(max_distance, "max_distance", 0)
    ratio = check_real(ratio, "ratio", 0.0, strict=True)
    if len(query) == 0 or len(train) < 2:
        return np.zeros((0, 2), np.int64)
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(np.ascontiguousarray(query, np.uint8),
                                                   np.ascontiguousarray(train, np.uint8), k=2)
    rows = []
    for m in knn:
        if len(m) < 2:
            continue
        best, second = m
        if best.distance <= max_distance and best.distance < ratio * second.distance:
            rows.append((best.queryIdx, best.trainIdx, best.distance))
    if not rows:
        return np.zeros((0, 2), np.int64)
    arr = np.array(rows, dtype=np.float64)
    order = np.lexsort((arr[:, 0], arr[:, 2]))  # closest first, ties by query index
    _, first = np.unique(arr[order, 1], return_index=True)
    keep = np.sort(order[first])
    return arr[keep, :2].astype(np.int64)
