"""Procedural synthetic sequences with exact depth, poses and correspondences.

A scene is the inside of an axis-aligned room (a corridor is a long narrow room) with
boxes in it (each may be turned about the vertical axis). Surfaces carry procedural,
seamlessly tiling textures with mip levels, and fixed Lambertian shading, so a surface
point looks the same from every frame (brightness constancy, up to the optional
exposure change and noise). Images are rendered by analytic ray casting in vectorised
numpy: depth is exact, not rasterised.

Conventions: the world is z-up; the camera optical frame is x right, y down, z forward;
poses are camera-to-world ``T_wc`` (``[tx ty tz qx qy qz qw]``); depth is the z-depth
in metres; pixel centres are at integer coordinates. Everything is a pure function of
the seed (frame ``k``'s noise uses the generator ``default_rng([seed, k])``).

Example::

    from mambavo.data.synthetic import make_sequence
    seq = make_sequence(seed=0, num_frames=100, motion="fast")
    frame = seq[10]                      # Frame(image, depth, pose, ...)
    corr = seq.correspondences(10, 14)   # dense target pixels, validity, occlusion
    seq.write_tum("out/synthetic_0")     # rgb/, depth/, rgb.txt, groundtruth.txt, ...
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..eval.trajectory import Trajectory
from ..eval.transforms import matrices_to_poses
from .camera import Camera
from .sequence import Frame

__all__ = [
    "Box", "Scene", "SyntheticSequence", "Correspondences", "make_sequence",
    "random_trajectory", "make_textures", "look_rotation", "SCENE_KINDS", "MOTIONS",
]

SCENE_KINDS = ("room", "corridor", "boxes")
# Control-point spacing 0.5 s; speeds per second: (translation m, yaw rad, pitch/roll rad).
MOTIONS = {
    "slow": (0.30, 0.35, 0.10),
    "fast": (1.20, 1.00, 0.30),
    "rotation": (0.12, 2.20, 0.50),
}
_BIG = np.float32(1e30)  # "no hit" depth; larger than any scene
# Edges of a box whose corners are ordered by the sign bits (x, y, z) -> 4 x + 2 y + z.
_BOX_EDGES = [(i, i | bit) for bit in (1, 2, 4) for i in range(8) if not i & bit]


# --- geometry -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Box:
    """A box with ``center`` (3), ``half`` sizes (3) and ``yaw`` (radians, about +z)."""

    center: Tuple[float, float, float]
    half: Tuple[float, float, float]
    yaw: float = 0.0

    def __post_init__(self) -> None:
        c = tuple(float(v) for v in self.center)
        h = tuple(float(v) for v in self.half)
        if len(c) != 3 or len(h) != 3 or min(h) <= 0:
            raise ValueError(f"box needs a 3-D center and positive half sizes, got {c}, {h}")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "half", h)
        object.__setattr__(self, "yaw", float(self.yaw))

    @property
    def rotation(self) -> np.ndarray:
        """Box-to-world rotation (about z)."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def corners(self) -> np.ndarray:
        """(8, 3) world coordinates of the corners."""
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        return (signs * np.array(self.half)) @ self.rotation.T + np.array(self.center)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Euclidean distance of (N, 3) points to the box (0 inside)."""
        local = (np.asarray(points, float) - np.array(self.center)) @ self.rotation
        excess = np.maximum(np.abs(local) - np.array(self.half), 0.0)
        return np.linalg.norm(excess, axis=1)


def look_rotation(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world rotation of a camera looking along heading ``yaw`` (from +x towards
    +y) in the z-up world, then pitched (positive: up) and rolled about its optical axis."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    # Level camera: x right, y down (world -z), z forward.
    level = np.array([[sy, 0.0, cy], [-cy, 0.0, sy], [0.0, -1.0, 0.0]])
    cp, sp = np.cos(pitch), np.sin(pitch)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cp, sp], [0.0, -sp, cp]])  # +pitch tilts z up
    cr, sr = np.cos(roll), np.sin(roll)
    rz = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return level @ rx @ rz


# --- textures ----------------------------------------------------------------------------------
def _periodic_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Smooth value noise in [0, 1] on a ``cells`` x ``cells`` lattice, tiling with period
    ``size``."""
    grid = rng.random((cells, cells))
    x = np.arange(size) * (cells / size)
    i0 = np.floor(x).astype(int)
    f = x - i0
    f = f * f * (3 - 2 * f)
    i1 = (i0 + 1) % cells
    g0 = grid[i0][:, i0] * (1 - f)[None, :] + grid[i0][:, i1] * f[None, :]
    g1 = grid[i1][:, i0] * (1 - f)[None, :] + grid[i1][:, i1] * f[None, :]
    return g0 * (1 - f)[:, None] + g1 * f[:, None]


def _fbm(rng: np.random.Generator, size: int, base: int = 4, octaves: int = 6) -> np.ndarray:
    out = np.zeros((size, size))
    amp, total = 1.0, 0.0
    cells = base
    for _ in range(octaves):
        if cells > size:
            break
        out += amp * _periodic_noise(rng, size, cells)
        total += amp
        amp *= 0.55
        cells *= 2
    return out / total


def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` random colours (RGB in [0, 1]) of one hue family plus contrast."""
    import colorsys

    h = rng.random()
    cols = []
    for _ in range(n):
        hh = (h + rng.normal(0, 0.08)) % 1.0
        cols.append(colorsys.hsv_to_rgb(hh, rng.uniform(0.15, 0.8), rng.uniform(0.25, 0.95)))
    return np.array(cols)


def _texture(rng: np.random.Generator, kind: str, size: int) -> np.ndarray:
    """One seamless ``size`` x ``size`` RGB texture in [0, 1]."""
    yy, xx = np.mgrid[0:size, 0:size] / size
    noise = _fbm(rng, size)
    fine = _fbm(rng, size, base=32, octaves=4)
    c = _palette(rng, 3)
    if kind == "noise":
        grain = _fbm(rng, size, base=64, octaves=3)
        a = np.clip((0.6 * noise + 0.4 * fine - 0.5) * 3.0 + 0.5, 0, 1)
        img = c[0] * a[..., None] + c[1] * (1 - a[..., None])
        img *= (0.6 + 0.8 * grain)[..., None]
    elif kind == "bricks":
        rows = int(rng.choice([8, 16]))
        cols = rows // 2
        r = np.floor(yy * rows)
        xs = xx * cols + 0.5 * (r % 2)
        fx, fy = xs % 1.0, (yy * rows) % 1.0
        mortar = (fx < 0.04) | (fy < 0.08)
        brick_id = (r * 131 + np.floor(xs) % cols * 17) % 7
        tone = 0.75 + 0.08 * brick_id
        img = c[0] * tone[..., None] * (0.75 + 0.5 * fine)[..., None]
        img[mortar] = c[2] * 0.6 + 0.3
        img *= (0.85 + 0.3 * noise)[..., None]
    elif kind == "tiles":
        n = int(rng.choice([4, 8, 16]))
        ix, iy = np.floor(xx * n), np.floor(yy * n)
        checker = ((ix + iy) % 2)[..., None]
        img = c[0] * checker + c[1] * (1 - checker)
        grout = ((xx * n) % 1.0 < 0.05) | ((yy * n) % 1.0 < 0.05)
        img = img * (0.8 + 0.4 * fine)[..., None]
        img[grout] = c[2] * 0.5
    elif kind == "planks":
        n = int(rng.choice([4, 8]))
        plank = np.floor(xx * n)
        grain = np.sin(2 * np.pi * (yy * rng.integers(2, 5) + 6 * noise + plank * 0.37) * 4)
        img = (c[0] * (0.7 + 0.2 * grain)[..., None] + c[1] * 0.15) * (0.8 + 0.4 * fine)[..., None]
        img[(xx * n) % 1.0 < 0.03] *= 0.4
    elif kind == "marble":
        k = int(rng.integers(2, 6))
        v = np.sin(2 * np.pi * (k * (xx + yy) + 3.0 * noise))
        a = (0.5 + 0.5 * v)[..., None] ** 0.7
        img = c[0] * a + c[1] * (1 - a)
        img *= (0.85 + 0.3 * fine)[..., None]
    elif kind == "dots":
        img = c[0] * (0.7 + 0.6 * noise)[..., None]
        for _ in range(int(rng.integers(20, 60))):
            cx, cy, rad = rng.random(), rng.random(), rng.uniform(0.01, 0.06)
            dx = (xx - cx + 0.5) % 1.0 - 0.5  # periodic distance keeps the tile seamless
            dy = (yy - cy + 0.5) % 1.0 - 0.5
            img[dx * dx + dy * dy < rad * rad] = _palette(rng, 1)[0]
        img *= (0.85 + 0.3 * fine)[..., None]
    else:
        raise ValueError(f"unknown texture kind {kind!r}")
    return np.clip(img, 0.0, 1.0)


_TEXTURE_KINDS = ("noise", "bricks", "tiles", "planks", "marble", "dots")


def _photo_textures(size: int) -> List[np.ndarray]:
    """Seamless textures from the sample photographs matplotlib ships (no download)."""
    import cv2

    try:
        import matplotlib
    except ImportError as exc:
        raise ImportError("photo_textures=True needs matplotlib (its bundled sample "
                          "images); pip install matplotlib") from exc
    folder = Path(matplotlib.get_data_path()) / "sample_data"
    out = []
    for name in ("grace_hopper.jpg", "Minduka_Present_Blue_Pack.png", "logo2.png"):
        p = folder / name
        img = cv2.imread(str(p), cv2.IMREAD_COLOR) if p.is_file() else None
        if img is None:
            continue
        half = cv2.resize(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), (size // 2, size // 2),
                          interpolation=cv2.INTER_AREA)
        # Mirror into a 2x2 tile: seamless without seams at the wrap-around.
        top = np.concatenate([half, half[:, ::-1]], 1)
        out.append(np.concatenate([top, top[::-1]], 0).astype(np.float64) / 255.0)
    if not out:
        raise FileNotFoundError(f"{folder}: no matplotlib sample images found")
    return out


def make_textures(seed: int, count: int = 8, size: int = 512,
                  photo_textures: bool = False) -> List[np.ndarray]:
    """``count`` seamless RGB float textures in [0, 1] (procedural kinds in turn, plus the
    photographic ones when asked)."""
    if size & (size - 1) or size < 16:
        raise ValueError(f"texture size must be a power of two >= 16, got {size}")
    rng = np.random.default_rng([seed, 7])
    kinds = list(rng.permutation(_TEXTURE_KINDS))
    tex = [_texture(rng, kinds[i % len(kinds)], size) for i in range(count)]
    if photo_textures:
        tex += _photo_textures(size)
    return tex


class _Atlas:
    """All textures and their mip levels in one RGB image, for a single ``cv2.remap``.

    Texture ``k`` occupies a column of tiles, level 0 on top and each smaller level below;
    every tile has a one-texel border copied from the opposite edge (wrap-around), so
    bilinear filtering stays seamless across the tiling.
    """

    def __init__(self, textures: Sequence[np.ndarray], columns: int = 4):
        import cv2

        size = textures[0].shape[0]
        self.size = size
        self.log2 = int(np.log2(size))
        self.levels = self.log2 - 2
        cell_w = size + 2
        cell_h = sum((size >> lvl) + 2 for lvl in range(self.levels))
        rows = -(-len(textures) // columns)
        self.image = np.zeros((rows * cell_h, columns * cell_w, 3), np.uint8)
        self.x0 = np.zeros(len(textures))  # tile origin (inside the border) per texture
        self.y0 = np.zeros(len(textures))
        for k, tex in enumerate(textures):
            img = np.clip(np.round(tex * 255.0), 0, 255).astype(np.uint8)
            x, y = (k % columns) * cell_w, (k // columns) * cell_h
            self.x0[k], self.y0[k] = x + 1, y + 1
            for lvl in range(self.levels):
                n = img.shape[0]
                self.image[y:y + n + 2, x:x + n + 2] = np.pad(img, ((1, 1), (1, 1), (0, 0)),
                                                              mode="wrap")
                y += n + 2
                img = cv2.resize(img, (n // 2, n // 2), interpolation=cv2.INTER_AREA)

    def level_offset(self, lvl: np.ndarray) -> np.ndarray:
        """Row offset (float32) of level ``lvl`` (int array) below level 0 of a column:
        sum_{m<l} (S / 2^m + 2) = 2 S (1 - 2^-l) + 2 l."""
        two_s = np.float32(2 * self.size)
        return two_s - np.ldexp(two_s, -lvl) + np.float32(2) * lvl.astype(np.float32)


# --- the scene ---------------------------------------------------------------------------------
class Scene:
    """A room (axis-aligned interior ``[lo, hi]``) with boxes, textures and shading.

    ``face`` ids: 0-5 are the room's faces (``2 * axis + side``, side 1 = the high
    coordinate); box ``k`` has faces ``6 + 6 k + 2 * axis + side`` in its own axes.
    """

    def __init__(self, room_lo: Sequence[float], room_hi: Sequence[float],
                 boxes: Sequence[Box] = (), *, seed: int = 0, texture_size: int = 512,
                 photo_textures: bool = False, texel_density: float = 128.0):
        self.lo = np.array(room_lo, dtype=np.float64)
        self.hi = np.array(room_hi, dtype=np.float64)
        if self.lo.shape != (3,) or self.hi.shape != (3,) or np.any(self.hi <= self.lo):
            raise ValueError(f"room needs lo < hi on every axis, got {self.lo}, {self.hi}")
        self.boxes = list(boxes)
        self.seed = int(seed)
        rng = np.random.default_rng([self.seed, 11])
        textures = make_textures(self.seed, 8, texture_size, photo_textures)
        self._atlas = _Atlas(textures)
        n_faces = 6 + 6 * len(self.boxes)
        if n_faces > 256:
            raise ValueError(f"at most 41 boxes (uint8 face ids), got {len(self.boxes)}")
        self.num_faces = n_faces
        # Per face: texture, texel density (texels per metre), texture-coordinate maps
        # u = cu . [X, Y, Z, 1] in level-0 texels, and a Lambertian shade factor.
        tex_id = rng.integers(0, len(textures), n_faces)
        dens = texel_density * rng.uniform(0.6, 1.6, n_faces)
        cu = np.zeros((n_faces, 4))
        cv = np.zeros((n_faces, 4))
        normals = np.zeros((n_faces, 3))
        frames = [(np.eye(3), np.zeros(3))] + [(b.rotation, np.array(b.center))
                                                for b in self.boxes]
        size = self._atlas.size
        # A constant offset (a multiple of the tile size, so the look is unchanged) keeps
        # texel coordinates positive, so integer truncation is floor; it is kept small
        # enough for float32 to resolve 1/1000 texel.
        reach = np.abs(np.concatenate([self.lo, self.hi])).max() * 2 + 1.0
        for f in range(n_faces):
            obj, local = (0, f) if f < 6 else (1 + (f - 6) // 6, (f - 6) % 6)
            rot, centre = frames[obj]
            axis, side = divmod(local, 2)
            ua, va = rot[:, (axis + 1) % 3], rot[:, (axis + 2) % 3]
            offset = size * np.ceil(dens[f] * reach / size)
            phase_u, phase_v = rng.integers(0, size, 2)
            cu[f, :3], cu[f, 3] = dens[f] * ua, offset + phase_u - dens[f] * ua @ centre
            cv[f, :3], cv[f, 3] = dens[f] * va, offset + phase_v - dens[f] * va @ centre
            n = rot[:, axis] * (1.0 if side == 1 else -1.0)
            normals[f] = -n if obj == 0 else n  # room faces are seen from inside
        light = np.array([0.35, 0.55, 0.76])
        light /= np.linalg.norm(light)
        fill = np.array([-0.6, -0.3, 0.2])
        fill /= np.linalg.norm(fill)
        shade = 0.42 + 0.5 * np.maximum(normals @ light, 0) + 0.2 * np.maximum(normals @ fill, 0)
        shade *= rng.uniform(0.85, 1.1, n_faces)
        self.face_texture = tex_id
        self.face_density = dens
        self.face_shade = shade.astype(np.float32)
        # cv2.LUT tables (1 x 256): 8 texture-coordinate coefficients, density, shade,
        # and the atlas tile origin of the face's texture.
        luts = np.zeros((12, 1, 256), np.float32)
        luts[0:4, 0, :n_faces] = cu.T
        luts[4:8, 0, :n_faces] = cv.T
        luts[8, 0, :n_faces] = dens
        luts[9, 0, :n_faces] = self.face_shade
        luts[10, 0, :n_faces] = self._atlas.x0[tex_id]
        luts[11, 0, :n_faces] = self._atlas.y0[tex_id]
        self._luts = luts

    # --- construction ------------------------------------------------------------------
    @classmethod
    def random(cls, seed: int, kind: str = "room", num_boxes: Optional[int] = None,
               **kwargs) -> "Scene":
        """A random scene: ``'room'`` (4-8 m rooms, a few boxes), ``'corridor'`` (12-20 m
        long, 1.8-3 m wide) or ``'boxes'`` (a larger room crowded with boxes)."""
        if kind not in SCENE_KINDS:
            raise ValueError(f"unknown scene kind {kind!r}; expected one of {SCENE_KINDS}")
        rng = np.random.default_rng([seed, 3])
        if kind == "corridor":
            size = np.array([rng.uniform(12, 20), rng.uniform(1.8, 3.0), rng.uniform(2.4, 3.2)])
            n = rng.integers(2, 6) if num_boxes is None else num_boxes
        elif kind == "boxes":
            size = np.array([rng.uniform(7, 10), rng.uniform(6, 9), rng.uniform(2.8, 4.0)])
            n = rng.integers(8, 15) if num_boxes is None else num_boxes
        else:
            size = np.array([rng.uniform(4, 8), rng.uniform(3.5, 6), rng.uniform(2.5, 3.5)])
            n = rng.integers(3, 8) if num_boxes is None else num_boxes
        lo, hi = -size / 2, size / 2
        lo[2], hi[2] = 0.0, size[2]
        boxes: List[Box] = []
        for _ in range(int(n) * 20):
            if len(boxes) >= n:
                break
            half = rng.uniform(0.15, 0.6, 3) * np.array([1, 1, 1.3])
            if kind == "corridor":
                half[1] = min(half[1], 0.18 * size[1])
            yaw = 0.0 if rng.random() < 0.5 else rng.uniform(0, np.pi / 2)
            on_floor = rng.random() < 0.7
            c = rng.uniform(lo + half + 0.05, hi - half - 0.05)
            if kind == "corridor":  # along the walls, so the corridor stays passable
                c[1] = lo[1] + half[1] + 0.02 if rng.random() < 0.5 else hi[1] - half[1] - 0.02
            if on_floor:
                c[2] = half[2]
            box = Box(tuple(c), tuple(half), yaw)
            r = np.linalg.norm(half)
            if any(np.linalg.norm(c - np.array(b.center)) < r + np.linalg.norm(b.half) + 0.1
                   for b in boxes):
                continue
            boxes.append(box)
        return cls(lo, hi, boxes, seed=seed, **kwargs)

    # --- ray casting ---------------------------------------------------------------------
    def _hit_room(self, o: np.ndarray, d: Sequence[np.ndarray], inv: Sequence[np.ndarray]):
        dtype = d[0].dtype
        exits = []
        for a in range(3):
            t1 = (self.lo[a] - o[a]).astype(dtype) * inv[a]
            t2 = (self.hi[a] - o[a]).astype(dtype) * inv[a]
            exits.append(np.maximum(t1, t2))  # inside the room: the positive one
        ex, ey, ez = exits
        t = np.minimum(np.minimum(ex, ey), ez)
        is_y = (ey <= ex) & (ey <= ez)
        is_z = (ez < ex) & (ez < ey)
        is_x = ~(is_y | is_z)
        side = ((d[0] > 0) & is_x) | ((d[1] > 0) & is_y) | ((d[2] > 0) & is_z)
        face = is_y.view(np.uint8) * np.uint8(2) + is_z.view(np.uint8) * np.uint8(4) + \
            side.view(np.uint8)
        return t, face

    def _hit_box(self, k: int, o: np.ndarray, d: Sequence[np.ndarray],
                 inv: Optional[Sequence[np.ndarray]] = None):
        """Entry depth (``_BIG`` on a miss) and uint8 face of box ``k`` for rays
        ``o + t d``; ``inv`` may pass ``1 / d`` (used for boxes that are not turned)."""
        box = self.boxes[k]
        dtype = d[0].dtype
        rot = box.rotation
        o_l = rot.T @ (o - np.array(box.center))
        with np.errstate(divide="ignore", invalid="ignore"):
            if box.yaw != 0.0:
                c, s = dtype.type(rot[0, 0]), dtype.type(rot[1, 0])
                dl = (c * d[0] + s * d[1], c * d[1] - s * d[0], d[2])
                inv = None if inv is None else (None, None, inv[2])
            else:
                dl = d
            tmins, tmaxs = [], []
            for a in range(3):
                ia = inv[a] if inv is not None and inv[a] is not None else dtype.type(1) / dl[a]
                t1 = dtype.type(-box.half[a] - o_l[a]) * ia
                t2 = dtype.type(box.half[a] - o_l[a]) * ia
                tmins.append(np.minimum(t1, t2))
                tmaxs.append(np.maximum(t1, t2))
        tn = np.maximum(np.maximum(tmins[0], tmins[1]), tmins[2])
        tf = np.minimum(np.minimum(tmaxs[0], tmaxs[1]), tmaxs[2])
        miss = ~(tn <= tf) | (tn <= 0)  # NaN (ray in a slab plane) counts as a miss
        # fmax ignores NaN, so a NaN entry depth (always a miss) becomes _BIG.
        tb = np.fmax(tn, miss * dtype.type(_BIG))
        # Entry face: the slab that was entered last; its high side when moving towards -axis.
        on_z = tn == tmins[2]
        on_y = (tn == tmins[1]) & ~on_z
        nx, ny, nz = (dl[0] < 0).view(np.uint8), (dl[1] < 0).view(np.uint8), \
            (dl[2] < 0).view(np.uint8)
        face = nx + on_y.view(np.uint8) * (np.uint8(2) + ny - nx) + \
            on_z.view(np.uint8) * (np.uint8(4) + nz - nx) + np.uint8(6 + 6 * k)
        return tb, face

    def raycast(self, origin: np.ndarray, dirs: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """First hits of rays ``origin + t dirs`` (``dirs``: (3, ...)), any dtype.

        Returns ``(t, face)`` (face: uint8); with directions scaled to camera z = 1, ``t``
        is z-depth. ``origin`` must be inside the room and outside every box.
        """
        d = np.asarray(dirs)
        o = np.asarray(origin, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = [d.dtype.type(1.0) / d[a] for a in range(3)]
            t, face = self._hit_room(o, d, inv)
        for k in range(len(self.boxes)):
            tb, fb = self._hit_box(k, o, d)
            closer = tb < t
            t = np.minimum(t, tb)
            face = face + closer * (fb - face)  # uint8 wrap-around cancels out
        return t, face

    def _box_window(self, k: int, R_cw: np.ndarray, t_cw: np.ndarray, camera: Camera):
        """Pixel window (y0, y1, x0, x1) outside which no pixel sees box ``k``, or None.

        The box is clipped at the plane ``z = eps``: every box point nearer than ``eps``
        lies outside the image, because it is at least the camera's clearance ``c`` away
        (``eps = c / sqrt(1 + tx^2 + ty^2)``, with ``tx, ty`` the image's half-extents in
        normalised coordinates). The window bounds the projection of what is left.
        """
        box = self.boxes[k]
        pc = box.corners() @ R_cw.T + t_cw
        clearance = float(box.distance((-R_cw.T @ t_cw)[None])[0])
        tx = max(camera.cx + 0.5, camera.width - 0.5 - camera.cx) / camera.fx
        ty = max(camera.cy + 0.5, camera.height - 0.5 - camera.cy) / camera.fy
        eps = 0.99 * clearance / np.sqrt(1.0 + tx * tx + ty * ty)
        if eps <= 1e-9:
            return 0, camera.height, 0, camera.width  # camera on the box: no culling
        front = pc[:, 2] >= eps
        if not front.any():
            return None
        pts = [pc[front]]
        if not front.all():
            for a, b in _BOX_EDGES:
                if front[a] != front[b]:
                    f = (eps - pc[a, 2]) / (pc[b, 2] - pc[a, 2])
                    pts.append((pc[a] + f * (pc[b] - pc[a]))[None])
        p = np.concatenate(pts)
        u = camera.fx * p[:, 0] / p[:, 2] + camera.cx
        v = camera.fy * p[:, 1] / p[:, 2] + camera.cy
        x0, x1 = max(0, int(np.floor(u.min()))), min(camera.width, int(np.ceil(u.max())) + 1)
        y0, y1 = max(0, int(np.floor(v.min()))), min(camera.height, int(np.ceil(v.max())) + 1)
        if x0 >= x1 or y0 >= y1:
            return None
        return y0, y1, x0, x1

    def render(self, camera: Camera, T_wc: np.ndarray, gain: float = 1.0,
               rays: Optional[np.ndarray] = None, *, shade: bool = True,
               supersample: int = 1) -> Tuple[Optional[np.ndarray], np.ndarray]:
        """Render ``(image, depth)``: H x W x 3 uint8 RGB and H x W float32 z-depth.

        ``camera`` must be a pinhole camera; ``gain`` scales the exposure; ``rays`` may
        pass precomputed (3, H, W) float32 camera rays (``_camera_rays``); ``shade=False``
        skips the image (``None``: depth only). ``supersample`` = s > 1 casts s x s rays
        per pixel and returns their mean colour, as a sensor integrates light over the
        pixel's area: one ray per pixel point-samples the texture, which aliases where its
        detail is finer than a pixel. The depth stays the exact one at the pixel centre.
        """
        if camera.is_distorted:
            raise ValueError("the synthetic renderer draws pinhole cameras only")
        _check_supersample(supersample)
        if supersample > 1 and shade:
            import cv2

            s = int(supersample)
            # Sub-pixel centres of pixel (u, v) sit at s u + (s - 1) / 2 + k, k = 0..s-1.
            fine = Camera((camera.fx * s, camera.fy * s, camera.cx * s + (s - 1) / 2,
                           camera.cy * s + (s - 1) / 2), camera.width * s, camera.height * s)
            hi, _ = self.render(fine, T_wc, gain=gain)
            image = cv2.resize(hi, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
            _, depth = self.render(camera, T_wc, rays=rays, shade=False)
            return image, depth
        T = np.asarray(T_wc, dtype=np.float64)
        R, o = T[:3, :3], T[:3, 3]
        if rays is None:
            rays = _camera_rays(camera, np.float32)
        h, w = camera.height, camera.width
        d = (R.astype(np.float32) @ rays.reshape(3, -1)).reshape(3, h, w)
        with np.errstate(divide="ignore"):
            inv = [np.float32(1.0) / d[a] for a in range(3)]
        t, face = self._hit_room(o, d, inv)
        R_cw, t_cw = R.T, -R.T @ o
        for k in range(len(self.boxes)):
            win = self._box_window(k, R_cw, t_cw, camera)
            if win is None:
                continue
            y0, y1, x0, x1 = win
            sub = d[:, y0:y1, x0:x1]
            tb, fb = self._hit_box(k, o, sub, [i[y0:y1, x0:x1] for i in inv])
            tv, fv = t[y0:y1, x0:x1], face[y0:y1, x0:x1]
            closer = tb < tv
            np.minimum(tv, tb, out=tv)
            fv += closer * (fb - fv)
        if not shade:
            return None, t
        image = self._shade(o, d, t, face, camera, gain)
        return image, t

    def _shade(self, o, d, t, face, camera: Camera, gain: float) -> np.ndarray:
        import cv2

        # Per-face values are looked up with cv2.LUT on the uint8 face map: several
        # times faster than numpy fancy indexing for these small tables.
        lut = self._luts
        px = np.float32(o[0]) + t * d[0]
        py = np.float32(o[1]) + t * d[1]
        pz = np.float32(o[2]) + t * d[2]
        u = cv2.LUT(face, lut[0]) * px + cv2.LUT(face, lut[1]) * py + \
            cv2.LUT(face, lut[2]) * pz + cv2.LUT(face, lut[3])
        v = cv2.LUT(face, lut[4]) * px + cv2.LUT(face, lut[5]) * py + \
            cv2.LUT(face, lut[6]) * pz + cv2.LUT(face, lut[7])
        atlas = self._atlas
        # Trilinear mip-mapping: the level is log2 of the pixel footprint in texels
        # (distance * density / focal); the two nearest levels are blended, so a surface
        # point looks the same whatever the viewing distance (no popping between levels).
        fp = t * _ray_norms(camera) * cv2.LUT(face, lut[8]) * np.float32(1.0 / camera.fx)
        lam = np.clip(np.log2(np.maximum(fp, np.float32(1e-6))), 0, atlas.levels - 1)
        l0 = np.minimum(lam.astype(np.int32), atlas.levels - 2)
        w1 = lam - l0.astype(np.float32)
        x0, y0 = cv2.LUT(face, lut[10]), cv2.LUT(face, lut[11])
        rgb0 = self._sample(u, v, l0, x0, y0)
        rgb1 = self._sample(u, v, l0 + 1, x0, y0)
        rgb = cv2.blendLinear(rgb0, rgb1, np.float32(1.0) - w1, w1)
        shade = cv2.LUT(face, lut[9] * np.float32(gain))
        return cv2.multiply(rgb, cv2.merge([shade, shade, shade]), dtype=cv2.CV_8U)

    def _sample(self, u, v, lvl, x0, y0) -> np.ndarray:
        """Bilinear texture lookup at mip level ``lvl`` (int array) for level-0 texel
        coordinates ``u, v``; ``x0, y0``: tile origins of the faces' textures."""
        import cv2

        atlas = self._atlas
        # Position inside the tile of that level: frac(u / (S 2^l)) * S / 2^l.
        scale = np.ldexp(np.float32(1.0), -lvl)
        inv_tile = scale * np.float32(1.0 / atlas.size)
        qu = u * inv_tile
        qv = v * inv_tile
        tile = scale * np.float32(atlas.size)
        # Texel centres are at +0.5: cv2.remap samples texel centres at integers.
        map_x = x0 + (qu - np.floor(qu)) * tile - np.float32(0.5)
        map_y = y0 + atlas.level_offset(lvl) + (qv - np.floor(qv)) * tile - np.float32(0.5)
        return cv2.remap(atlas.image, map_x, map_y, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Distance of (N, 3) points to the nearest surface (negative outside the room)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        walls = np.minimum(p - self.lo, self.hi - p).min(axis=1)
        out = walls
        for b in self.boxes:
            out = np.minimum(out, b.distance(p))
        return out


def _check_supersample(supersample) -> None:
    if isinstance(supersample, bool) or not isinstance(supersample, (int, np.integer)) \
            or supersample < 1:
        raise ValueError(f"supersample must be an integer >= 1, got {supersample!r}")


_RAY_CACHE: dict = {}


def _camera_rays(camera: Camera, dtype=np.float32) -> np.ndarray:
    """(3, H, W) rays ``K⁻¹ [u, v, 1]`` (camera z = 1) of a pinhole camera."""
    key = (camera.intrinsics, camera.width, camera.height, np.dtype(dtype).str)
    r = _RAY_CACHE.get(key)
    if r is None:
        v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
        r = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy,
                      np.ones_like(u)]).astype(dtype)
        r.setflags(write=False)
        if len(_RAY_CACHE) > 16:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = r
    return r


def _ray_norms(camera: Camera) -> np.ndarray:
    key = ("norm", camera.intrinsics, camera.width, camera.height)
    r = _RAY_CACHE.get(key)
    if r is None:
        r = np.linalg.norm(_camera_rays(camera, np.float64), axis=0).astype(np.float32)
        r.setflags(write=False)
        _RAY_CACHE[key] = r
    return r


# --- trajectories ----------------------------------------------------------------------------
def _bspline(ctrl: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Uniform cubic B-spline through control rows ``ctrl`` at parameters ``s`` in
    ``[0, len(ctrl) - 3)`` (C2-smooth)."""
    i = np.clip(np.floor(s).astype(int), 0, len(ctrl) - 4)
    u = (s - i)[:, None]
    b0 = (1 - u) ** 3 / 6
    b1 = (3 * u ** 3 - 6 * u ** 2 + 4) / 6
    b2 = (-3 * u ** 3 + 3 * u ** 2 + 3 * u + 1) / 6
    b3 = u ** 3 / 6
    return b0 * ctrl[i] + b1 * ctrl[i + 1] + b2 * ctrl[i + 2] + b3 * ctrl[i + 3]


def random_trajectory(scene: Scene, num_frames: int, *, seed: int, fps: float = 30.0,
                      motion: str = "slow", margin: float = 0.4, spacing: float = 0.5,
                      attempts: int = 50,
                      rates: Optional[Tuple[float, float, float]] = None) -> np.ndarray:
    """(N, 4, 4) smooth camera-to-world poses that keep ``margin`` metres from surfaces.

    A random walk of control points (positions, heading, pitch, roll) every ``spacing``
    seconds is smoothed by a cubic B-spline. ``motion``: ``'slow'``, ``'fast'`` or
    ``'rotation'`` (mostly turning on the spot); see :data:`MOTIONS` for the rates.
    ``rates``: (translation m/s, yaw rad/s, pitch/roll rad) instead of the motion's own,
    keeping its shape (e.g. ``motion='rotation', rates=(0.21, 0.73, 0.3)``: TUM fr1/360's
    rates, turning all the time).
    """
    if motion not in MOTIONS:
        raise ValueError(f"unknown motion {motion!r}; expected one of {tuple(MOTIONS)}")
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    r = np.asarray(MOTIONS[motion] if rates is None else rates, dtype=np.float64)
    if r.shape != (3,) or not np.all(np.isfinite(r)) or np.any(r < 0):
        raise ValueError("rates must be three finite numbers >= 0 (translation m/s, yaw "
                         f"rad/s, pitch/roll rad), got {rates!r}")
    speed, yaw_rate, tilt = (float(v) for v in r)
    rng = np.random.default_rng([seed, 5])
    duration = (num_frames - 1) / fps
    n_ctrl = int(np.ceil(duration / spacing)) + 4
    s = np.arange(num_frames) / fps / spacing
    lo, hi = scene.lo + margin, scene.hi - margin
    z_lo, z_hi = max(lo[2], min(0.8, hi[2])), min(hi[2], 2.0)
    for _ in range(attempts):
        start = None
        for _ in range(200):
            p = rng.uniform(lo, hi)
            p[2] = rng.uniform(z_lo, max(z_lo, z_hi))
            if scene.clearance(p[None])[0] > 1.5 * margin:
                start = p
                break
        if start is None:
            continue
        pos = [start]
        heading = rng.uniform(-np.pi, np.pi)
        yaw = [heading + rng.normal(0, 0.3)]
        turn_dir = rng.choice([-1.0, 1.0])
        for _ in range(n_ctrl - 1):
            step = speed * spacing * rng.uniform(0.6, 1.4)
            nxt = pos[-1]
            for trial in range(30):
                h = heading + rng.normal(0, 0.5 if trial == 0 else 1.5)
                cand = pos[-1] + step * np.array([np.cos(h), np.sin(h), rng.normal(0, 0.15)])
                cand[2] = np.clip(cand[2], z_lo, max(z_lo, z_hi))
                if np.all(cand >= lo) and np.all(cand <= hi) and \
                        scene.clearance(cand[None])[0] > margin * 1.2:
                    nxt, heading = cand, h
                    break
            pos.append(nxt)
            if motion == "rotation":
                if rng.random() < 0.15:
                    turn_dir = -turn_dir  # rotation-heavy: keep turning, sometimes back
                yaw.append(yaw[-1] + turn_dir * yaw_rate * spacing * rng.uniform(0.5, 1.5))
            else:
                # Look roughly where the walk goes, with bounded turning rate, preferring
                # the candidate direction with the most open view.
                want = (heading - yaw[-1] + np.pi) % (2 * np.pi) - np.pi
                lim = yaw_rate * spacing
                base = yaw[-1] + np.clip(0.6 * want + rng.normal(0, lim * 0.5), -lim, lim)
                cands = base + np.array([0.0, -0.5, 0.5, -1.0, 1.0]) * lim
                cands = cands[np.abs((cands - yaw[-1] + np.pi) % (2 * np.pi) - np.pi) <= lim]
                dirs = np.stack([np.cos(cands), np.sin(cands), np.zeros_like(cands)])
                view, _ = scene.raycast(nxt, dirs)
                yaw.append(float(base if view[0] > 2.0 else cands[int(np.argmax(view))]))
        pos_c = np.array(pos)
        ang_c = np.stack([np.array(yaw),
                          np.clip(rng.normal(0, tilt, n_ctrl), -0.6, 0.6),
                          np.clip(rng.normal(0, tilt * 0.6, n_ctrl), -0.4, 0.4)], 1)
        p = _bspline(pos_c, s)
        if scene.clearance(p).min() < margin * 0.75:
            continue  # the smoothed path cut a corner too close: draw another one
        a = _bspline(ang_c, s)
        out = np.zeros((num_frames, 4, 4))
        for k in range(num_frames):
            out[k, :3, :3] = look_rotation(*a[k])
        out[:, :3, 3] = p
        out[:, 3, 3] = 1.0
        return out
    raise ValueError(f"no collision-free trajectory in {attempts} attempts (margin {margin} m);"
                     " use fewer boxes or a smaller margin")


# --- sequences ---------------------------------------------------------------------------
@dataclass
class Correspondences:
    """Dense ground-truth matches from frame ``i`` to frame ``j`` (arrays are H x W).

    ``coords[..., 0:2]`` is the pixel ``(u, v)`` in ``j`` of each pixel of ``i`` (float64);
    ``depth`` its z-depth in ``j``; ``source_depth`` the z-depth in ``i``. ``in_view``:
    in front of ``j`` and inside its image; ``occluded``: in view but hidden by a closer
    surface (or facing away); ``valid = in_view & ~occluded``.
    """

    i: int
    j: int
    coords: np.ndarray
    depth: np.ndarray
    source_depth: np.ndarray
    in_view: np.ndarray
    occluded: np.ndarray
    valid: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.valid = self.in_view & ~self.occluded

    @property
    def flow(self) -> np.ndarray:
        """Optical flow ``coords - (u, v)`` (H x W x 2)."""
        h, w = self.coords.shape[:2]
        v, u = np.mgrid[0:h, 0:w]
        return self.coords - np.stack([u, v], -1)


class SyntheticSequence:
    """A rendered synthetic sequence with the interface of the dataset readers
    (``len``, indexing to :class:`~mambavo.data.sequence.Frame`, ``camera``,
    ``ground_truth``, ``frame_poses``, ``timestamps``) plus :meth:`correspondences` and
    :meth:`write_tum`. Frames are rendered on access.

    ``noise``: Gaussian noise std in grey levels; ``blur``: Gaussian blur sigma in
    pixels; ``exposure``: amplitude of a smooth log-gain change over the sequence;
    ``supersample``: s x s rays per pixel, averaged (:meth:`Scene.render`; 1: one ray
    per pixel, the default, which aliases fine texture).
    """

    format = "synthetic"

    def __init__(self, scene: Scene, camera: Camera, matrices: np.ndarray,
                 timestamps: np.ndarray, *, seed: int = 0, noise: float = 0.0,
                 blur: float = 0.0, exposure: float = 0.0, supersample: int = 1):
        if camera.is_distorted:
            raise ValueError("synthetic sequences use pinhole cameras")
        if noise < 0 or blur < 0 or exposure < 0:
            raise ValueError("noise, blur and exposure must be >= 0")
        _check_supersample(supersample)
        self.supersample = int(supersample)
        self.scene = scene
        self.camera = camera
        self.raw_camera = camera
        m = np.array(matrices, dtype=np.float64)
        ts = np.array(timestamps, dtype=np.float64)
        if len(m) != len(ts):
            raise ValueError(f"{len(m)} poses for {len(ts)} timestamps")
        if np.any(np.diff(ts) <= 0):
            raise ValueError("synthetic timestamps must increase")
        if np.any(scene.clearance(m[:, :3, 3]) <= 0):
            raise ValueError("every camera must be inside the room and outside the boxes")
        self._m = m
        self._ts = ts
        self._ts.setflags(write=False)
        self.seed = int(seed)
        self.noise, self.blur, self.exposure = float(noise), float(blur), float(exposure)
        self._noise_bank: Optional[np.ndarray] = None
        self._gt = Trajectory(m, ts, name="synthetic")
        if exposure > 0 and len(ts) > 1:
            rng = np.random.default_rng([self.seed, 9])
            ctrl = rng.normal(0, 1, (int(np.ceil((ts[-1] - ts[0]) / 1.0)) + 4, 1))
            self._gains = np.exp(exposure * _bspline(ctrl, (ts - ts[0]) / 1.0)[:, 0])
        else:
            self._gains = np.ones(len(ts))

    # --- reader interface ------------------------------------------------------------------
    @property
    def ground_truth(self) -> Trajectory:
        return self._gt

    @property
    def frame_poses(self) -> np.ndarray:
        return self._gt.poses

    @property
    def timestamps(self) -> np.ndarray:
        return self._ts

    @property
    def matrices(self) -> np.ndarray:
        """(N, 4, 4) camera-to-world matrices."""
        return self._m

    @property
    def has_depth(self) -> bool:
        return True

    def __len__(self) -> int:
        return len(self._m)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, i: int) -> Frame:
        n = len(self)
        if not isinstance(i, (int, np.integer)):
            raise TypeError("frames are indexed by integers")
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame {i} out of range for {n} frames")
        image, depth = self.render(i)
        return Frame(index=int(i), timestamp=float(self._ts[i]), image=image, depth=depth,
                     pose=np.array(self._gt.poses[i]), path=None)

    def __repr__(self) -> str:
        c = self.camera
        return (f"<SyntheticSequence seed={self.seed}: {len(self)} frames, {c.width}x{c.height}, "
                f"{len(self.scene.boxes)} boxes>")

    # --- rendering -------------------------------------------------------------------------
    def render(self, i: int, effects: bool = True) -> Tuple[np.ndarray, np.ndarray]:
        """``(image, depth)`` of frame ``i``; ``effects=False`` skips noise, blur and
        exposure (the clean rendering)."""
        gain = float(self._gains[i]) if effects else 1.0
        image, depth = self.scene.render(self.camera, self._m[i], gain=gain,
                                         supersample=self.supersample)
        if effects and self.blur > 0:
            import cv2

            image = cv2.GaussianBlur(image, (0, 0), self.blur)
        if effects and self.noise > 0:
            import cv2

            # Gaussian samples cost ~12 ns each; a per-sequence bank of twice the image
            # size, read at a random offset per frame, gives fresh i.i.d. noise for a frame
            # at a fraction of the cost.
            if self._noise_bank is None:
                bank_rng = np.random.default_rng([self.seed, 77])
                h, w = image.shape[:2]
                self._noise_bank = bank_rng.standard_normal((2 * h, 2 * w, 3), np.float32)
            rng = np.random.default_rng([self.seed, 1000 + int(i)])
            h, w = image.shape[:2]
            dy, dx = int(rng.integers(0, h)), int(rng.integers(0, w))
            n = self._noise_bank[dy:dy + h, dx:dx + w]
            if image.ndim == 2:
                n = n[..., 0]
            noisy = cv2.scaleAdd(n, float(self.noise), image.astype(np.float32))
            image = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        return image, depth

    def correspondences(self, i: int, j: int) -> Correspondences:
        """Dense matches from frame ``i`` to frame ``j`` from exact depth and poses, with
        an exact occlusion test (a ray cast from ``j`` towards each point)."""
        cam = self.camera
        h, w = cam.height, cam.width
        rays = _camera_rays(cam, np.float64).reshape(3, -1)
        Ti, Tj = self._m[i], self._m[j]
        d_i = Ti[:3, :3] @ rays
        z_i, _ = self.scene.raycast(Ti[:3, 3], d_i)
        xw = Ti[:3, 3, None] + z_i * d_i
        xj = Tj[:3, :3].T @ (xw - Tj[:3, 3, None])
        zj = xj[2]
        front = zj > 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            u = cam.fx * xj[0] / zj + cam.cx
            v = cam.fy * xj[1] / zj + cam.cy
        in_view = front & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
        occluded = np.zeros(h * w, dtype=bool)
        sel = np.nonzero(in_view)[0]
        if len(sel):
            # Direction to the point scaled to camera-j z = 1: the hit depth compares to zj.
            dj = (xw[:, sel] - Tj[:3, 3, None]) / zj[sel]
            t_hit, _ = self.scene.raycast(Tj[:3, 3], dj)
            occluded[sel] = t_hit < zj[sel] * (1.0 - 1e-9) - 1e-12
        coords = np.stack([u, v], -1).reshape(h, w, 2)
        return Correspondences(i=int(i), j=int(j), coords=coords, depth=zj.reshape(h, w),
                               source_depth=z_i.reshape(h, w),
                               in_view=in_view.reshape(h, w), occluded=occluded.reshape(h, w))

    # --- export ----------------------------------------------------------------------------
    def write_tum(self, path: Union[str, "os.PathLike[str]"], *, depth_scale: float = 5000.0
                  ) -> Path:
        """Write the sequence in TUM RGB-D layout: ``rgb/``, ``depth/`` (16-bit PNG,
        metres x ``depth_scale``; 0 where out of range), ``rgb.txt``, ``depth.txt``,
        ``groundtruth.txt`` (TUM trajectory) and ``calibration.yaml``."""
        import cv2

        from .calibration import save_calibration

        root = Path(path)
        (root / "rgb").mkdir(parents=True, exist_ok=True)
        (root / "depth").mkdir(parents=True, exist_ok=True)
        names = [f"{t:.6f}" for t in self._ts]
        if len(set(names)) != len(names):
            raise ValueError("timestamps collide at microsecond resolution")
        rgb_lines = ["# color images", "# file: 'mambavo synthetic'", "# timestamp filename"]
        depth_lines = ["# depth maps", "# file: 'mambavo synthetic'", "# timestamp filename"]
        for k, name in enumerate(names):
            image, depth = self.render(k)
            if not cv2.imwrite(str(root / "rgb" / f"{name}.png"),
                               cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
                raise OSError(f"{root / 'rgb' / name}.png: cannot write")
            d = np.round(depth.astype(np.float64) * depth_scale)
            d[(d > 65535) | ~np.isfinite(d)] = 0
            cv2.imwrite(str(root / "depth" / f"{name}.png"), d.astype(np.uint16))
            rgb_lines.append(f"{name} rgb/{name}.png")
            depth_lines.append(f"{name} depth/{name}.png")
        (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n", encoding="utf-8")
        (root / "depth.txt").write_text("\n".join(depth_lines) + "\n", encoding="utf-8")
        poses = matrices_to_poses(self._m)
        gt = ["# ground truth trajectory (camera-to-world)", "# file: 'mambavo synthetic'",
              "# timestamp tx ty tz qx qy qz qw"]
        gt += [name + " " + " ".join(f"{v:.17g}" for v in p) for name, p in zip(names, poses)]
        (root / "groundtruth.txt").write_text("\n".join(gt) + "\n", encoding="utf-8")
        save_calibration(root / "calibration.yaml", self.camera)
        return root


def make_sequence(seed: int = 0, num_frames: int = 100, *, width: int = 320, height: int = 240,
                  scene: Union[str, Scene] = "room", motion: str = "slow", fps: float = 30.0,
                  hfov_deg: float = 70.0, noise: float = 0.0, blur: float = 0.0,
                  exposure: float = 0.0, num_boxes: Optional[int] = None,
                  photo_textures: bool = False, texture_size: int = 512,
                  margin: float = 0.4,
                  rates: Optional[Tuple[float, float, float]] = None,
                  supersample: int = 1) -> SyntheticSequence:
    """A random scene (``scene``: a kind of :data:`SCENE_KINDS` or a :class:`Scene`) and a
    random trajectory through it, rendered by a pinhole camera with horizontal field of
    view ``hfov_deg`` and the principal point at the image centre. ``rates``: see
    :func:`random_trajectory`; ``supersample``: rays per pixel side, averaged
    (:meth:`Scene.render`)."""
    if isinstance(scene, Scene):
        sc = scene
    else:
        sc = Scene.random(seed, scene, num_boxes=num_boxes, photo_textures=photo_textures,
                          texture_size=texture_size)
    f = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    camera = Camera((f, f, (width - 1) / 2, (height - 1) / 2), width, height)
    m = random_trajectory(sc, num_frames, seed=seed, fps=fps, motion=motion, margin=margin,
                          rates=rates)
    ts = np.round(np.arange(num_frames) / fps, 6)
    return SyntheticSequence(sc, camera, m, ts, seed=seed, noise=noise, blur=blur,
                             exposure=exposure, supersample=supersample)
