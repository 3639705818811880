"""The :class:`Trajectory` type: camera-to-world poses with optional timestamps."""

from __future__ import annotations

from typing import Optional, Union

import numpy as np

from .transforms import matrices_to_poses, poses_to_matrices

__all__ = ["Trajectory"]


class Trajectory:
    """Camera-to-world poses ``T_wc`` with optional timestamps (seconds).

    The 4x4 matrices are the stored representation, because KITTI files carry slightly
    non-orthonormal rotations that evo evaluates as they are; ``poses`` gives the
    ``[tx ty tz qx qy qz qw]`` rows. Instances are immutable.
    """

    def __init__(self, matrices: np.ndarray, timestamps: Optional[np.ndarray] = None,
                 name: str = ""):
        m = np.array(matrices, dtype=np.float64)
        if m.ndim == 3 and m.shape[1:] == (3, 4):
            m = np.concatenate([m, np.broadcast_to([[[0.0, 0.0, 0.0, 1.0]]], (len(m), 1, 4))], 1)
        if m.ndim != 3 or m.shape[1:] != (4, 4):
            raise ValueError(f"trajectory matrices must have shape (N, 4, 4), got {m.shape}")
        if len(m) == 0:
            raise ValueError("trajectory is empty")
        if not np.all(np.isfinite(m)):
            raise ValueError("trajectory contains non-finite values")
        m.setflags(write=False)
        self._m = m
        if timestamps is not None:
            ts = np.array(timestamps, dtype=np.float64).reshape(-1)
            if len(ts) != len(m):
                raise ValueError(f"{len(ts)} timestamps for {len(m)} poses")
            if not np.all(np.isfinite(ts)):
                raise ValueError("trajectory timestamps contain non-finite values")
            ts.setflags(write=False)
            self._t = ts
        else:
            self._t = None
        self.name = name
        self._poses: Optional[np.ndarray] = None

    @classmethod
    def from_poses(cls, poses: np.ndarray, timestamps: Optional[np.ndarray] = None,
                   name: str = "") -> "Trajectory":
        """Build from (N, 7) ``[tx ty tz qx qy qz qw]`` rows (quaternions are normalised)."""
        return cls(poses_to_matrices(poses), timestamps, name)

    @property
    def matrices(self) -> np.ndarray:
        """(N, 4, 4) camera-to-world matrices (read-only)."""
        return self._m

    @property
    def timestamps(self) -> Optional[np.ndarray]:
        """(N,) timestamps in seconds, or None (KITTI files)."""
        return self._t

    @property
    def poses(self) -> np.ndarray:
        """(N, 7) ``[tx ty tz qx qy qz qw]`` with ``qw >= 0`` (read-only)."""
        if self._poses is None:
            p = matrices_to_poses(self._m)
            p.setflags(write=False)
            self._poses = p
        return self._poses

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) camera centres in the world frame."""
        return self._m[:, :3, 3]

    @property
    def rotations(self) -> np.ndarray:
        """(N, 3, 3) camera-to-world rotations."""
        return self._m[:, :3, :3]

    @property
    def distances(self) -> np.ndarray:
        """(N,) path length travelled up to each pose."""
        steps = np.linalg.norm(np.diff(self.positions, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(steps)])

    @property
    def path_length(self) -> float:
        return float(self.distances[-1])

    def __len__(self) -> int:
        return len(self._m)

    def __getitem__(self, index: Union[int, slice, np.ndarray, list]) -> "Trajectory":
        """Sub-trajectory; an integer index gives a one-pose trajectory."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        ts = None if self._t is None else self._t[index]
        return Trajectory(self._m[index], ts, self.name)

    def transformed(self, rotation: np.ndarray, translation: np.ndarray,
                    scale: float = 1.0) -> "Trajectory":
        """Apply the similarity ``x -> s R x + t`` to the world frame.

        Camera rotations become ``R R_wc``; centres ``s R c + t`` (evo's order: scale the
        translations, then left-multiply by ``[R, t]``).
        """
        r = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
        t = np.asarray(translation, dtype=np.float64).reshape(3)
        m = np.array(self._m)
        m[:, :3, 3] *= scale
        g = np.eye(4)
        g[:3, :3] = r
        g[:3, 3] = t
        m = g @ m
        return Trajectory(m, self._t, self.name)

    def __repr__(self) -> str:
        span = ""
        if self._t is not None:
            span = f", {self._t[-1] - self._t[0]:.3f} s"
        name = f" {self.name!r}" if self.name else ""
        return f"<Trajectory{name}: {len(self)} poses, {self.path_length:.3f} m{span}>"
