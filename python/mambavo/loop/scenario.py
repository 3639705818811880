"""Synthetic loop scenarios for tests, benchmarks and demos of the loop closer.

`loop_scenario` renders (with `mambavo.data.synthetic.Scene`) a camera that walks around a
circle in a furnished room, looking outwards, for ``laps`` laps: with ``laps > 1`` it
revisits its start (a loop), with ``laps < 1`` it never does. `inject_drift` turns the
ground truth into what a monocular odometry would report: a yaw bias per keyframe and a
scale that grows by a factor per keyframe (the depths of keyframe k are then in units of
that keyframe's scale).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np

from mambavo.loop._util import check_int, check_real

__all__ = ["LoopScenario", "loop_scenario", "inject_drift"]


@dataclass
class LoopScenario:
    """``matrices`` (N, 4, 4) true camera-to-world poses, ``timestamps`` (N,), ``angles``
    (N,) the camera's angle on the circle (radians, unwrapped), and the ``scene`` /
    ``camera`` to render them (`render`)."""

    scene: object
    camera: object
    matrices: np.ndarray
    timestamps: np.ndarray
    angles: np.ndarray

    @property
    def intrinsics(self) -> np.ndarray:
        return np.array(self.camera.intrinsics, np.float64)

    def __len__(self) -> int:
        return len(self.matrices)

    def render(self, k: int) -> Tuple[np.ndarray, np.ndarray]:
        """``(rgb uint8 H×W×3, depth float32 H×W)`` of keyframe ``k``."""
        return self.scene.render(self.camera, self.matrices[k])


def loop_scenario(laps: float = 1.3, degrees_per_keyframe: float = 8.0, *, radius: float = 1.0,
                  width: int = 320, height: int = 240, hfov_deg: float = 70.0, seed: int = 0) -> LoopScenario:
    """A circular walk of ``laps`` laps, one keyframe every ``degrees_per_keyframe``, 1 s apart."""
    from mambavo.data.camera import Camera
    from mambavo.data.synthetic import Box, Scene, look_rotation

    laps = check_real(laps, "laps", 0.0, strict=True)
    step = check_real(degrees_per_keyframe, "degrees_per_keyframe", 0.0, strict=True)
    check_int(seed, "seed", 0)
    boxes = [Box((2.3, 1.6, 0.4), (0.4, 0.4, 0.4)), Box((-2.4, -1.7, 0.5), (0.35, 0.45, 0.5), 0.4),
             Box((-2.2, 1.8, 0.3), (0.5, 0.3, 0.3)), Box((0.6, -2.0, 0.6), (0.5, 0.3, 0.6), 0.2),
             Box((2.5, -0.6, 1.4), (0.25, 0.5, 0.25))]
    scene = Scene((-3.0, -2.5, 0.0), (3.0, 2.5, 2.8), boxes, seed=seed)
    f = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    camera = Camera((f, f, (width - 1) / 2, (height - 1) / 2), width, height)
    n = int(np.floor(laps * 360.0 / step)) + 1
    a = np.radians(step) * np.arange(n)
    m = np.zeros((n, 4, 4))
    for k, ang in enumerate(a):
        lap = ang / (2 * np.pi)  # later laps run 12 cm wider and 8 cm higher: no exact revisit
        r = radius + 0.12 * lap
        m[k, :3, :3] = look_rotation(ang + 0.05 * lap, -0.1 + 0.05 * np.sin(3 * ang), 0.02 * lap)
        m[k, :3, 3] = [r * np.cos(ang), r * np.sin(ang), 1.3 + 0.08 * lap + 0.05 * np.sin(2 * ang)]
        m[k, 3, 3] = 1.0
    return LoopScenario(scene, camera, m, np.arange(n, dtype=np.float64), a)


def inject_drift(matrices: np.ndarray, *, yaw_deg_per_keyframe: float = 0.4, scale_per_keyframe: float = 1.01,
                 noise_t: float = 0.0, noise_r_deg: float = 0.0, seed: int = 0) -> Tuple[np.ndarray, np.ndarray]:
    """Drifted odometry ``(matrices (N, 4, 4), scales (N,))`` from true camera-to-world poses:
    each relative motion is rotated by a constant yaw bias (about the world vertical at the
    camera) and its translation multiplied by the running scale ``scale_per_keyframe**k``
    (plus optional Gaussian noise). ``scales[k]`` is keyframe k's map scale: its depths are
    ``scales[k]`` × the true ones."""
    m = np.asarray(matrices, np.float64)
    rng = np.random.default_rng(seed)
    n = len(m)
    out = np.zeros_like(m)
    out[0] = m[0]
    scales = np.ones(n)
    yaw = np.radians(yaw_deg_per_keyframe)
    cz, sz = np.cos(yaw), np.sin(yaw)
    r_bias_world = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    for k in range(n - 1):
        rel = np.linalg.inv(m[k]) @ m[k + 1]
        s = scale_per_keyframe ** k
        r_rel, t_rel = rel[:3, :3], rel[:3, 3] * s
        r_new = r_bias_world @ out[k][:3, :3] @ r_rel  # yaw bias about the world vertical
        if noise_r_deg > 0:
            w = np.radians(noise_r_deg) * rng.standard_normal(3)
            th = np.linalg.norm(w)
            kx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / max(th, 1e-12)
            r_new = r_new @ (np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx)
        u, _, vt = np.linalg.svd(r_new)  # keep it a rotation to machine precision
        out[k + 1, :3, :3] = u @ vt
        out[k + 1, :3, 3] = out[k][:3, 3] + out[k][:3, :3] @ (t_rel + noise_t * rng.standard_normal(3))
        out[k + 1, 3, 3] = 1.0
        scales[k + 1] = scale_per_keyframe ** (k + 1)
    return out, scales
