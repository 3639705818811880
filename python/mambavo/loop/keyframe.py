"""The keyframe record shared by the loop closer, the verifier and the map."""

from __future__ import annotations

from dataclasses import dataclass, field
import numpy as np

from mambavo.loop._util import sim3_to_matrix, transform_points
from mambavo.loop.vocabulary import BowVector

__all__ = ["Keyframe", "backproject"]


def backproject(keypoints: np.ndarray, depths: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points ``d K⁻¹ [u, v, 1]`` (NaN rows where the depth is NaN)."""
    fx, fy, cx, cy = intrinsics
    kp = np.asarray(keypoints, np.float64)
    d = np.asarray(depths, np.float64)
    return np.stack([(kp[:, 0] - cx) / fx * d, (kp[:, 1] - cy) / fy * d, d], axis=1)


@dataclass(eq=False)
class Keyframe:
    """A keyframe of the loop-closure map.

    ``pose``: SE(3) camera-to-world ``[tx ty tz qx qy qz qw]`` (corrected by the last
    optimisation); ``scale``: the Sim(3) scale of the keyframe's local geometry (its depths
    are in units of ``scale`` × world units; 1 until a loop corrects it); ``keypoints`` (N, 2)
    float32, ``descriptors`` (N, 32) uint8, ``depths`` (N,) float32 in the keyframe's own units
    (NaN: unknown), ``colors`` (N, 3) uint8 RGB; ``bow``: its `BowVector`.
    """

    index: int
    timestamp: float
    pose: np.ndarray
    keypoints: np.ndarray
    descriptors: np.ndarray
    depths: np.ndarray
    colors: np.ndarray
    bow: BowVector
    scale: float = 1.0
    image_size: tuple = field(default=(0, 0))

    @property
    def sim3(self) -> np.ndarray:
        """``[t q s]``: maps local camera coordinates to the world."""
        return np.concatenate([self.pose, [self.scale]])

    def points_local(self, intrinsics) -> np.ndarray:
        return backproject(self.keypoints, self.depths, np.asarray(intrinsics, np.float64))

    def points_world(self, intrinsics) -> np.ndarray:
        """(N, 3) world points ``s R X + t`` of the keypoints (NaN rows: no depth)."""
        return transform_points(sim3_to_matrix(self.sim3), self.points_local(intrinsics))

    @property
    def has_depth(self) -> np.ndarray:
        return np.isfinite(self.depths) & (self.depths > 0)

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])
