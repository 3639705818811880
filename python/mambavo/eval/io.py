"""Trajectory files: TUM, KITTI and EuRoC formats, plus a line-numbered table reader.

- TUM: ``timestamp tx ty tz qx qy qz qw`` per line, space separated.
- KITTI: the first three rows of the 4x4 ``T_wc``, row-major, 12 numbers per line;
  no timestamps.
- EuRoC: ``timestamp[ns], px, py, pz, qw, qx, qy, qz[, ...]`` comma separated (the
  ``state_groundtruth_estimate0/data.csv`` layout).

Lines starting with ``#`` and blank lines are skipped. Errors name the file and line.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import List, Optional, Tuple, Union

import numpy as np

from .trajectory import Trajectory
from .transforms import quat_to_matrix

__all__ = [
    "read_table",
    "read_tum",
    "read_kitti",
    "read_euroc",
    "read_trajectory",
    "write_tum",
    "write_kitti",
    "write_euroc",
    "write_trajectory",
    "detect_trajectory_format",
    "FORMATS",
]

PathLike = Union[str, "os.PathLike[str]"]
FORMATS = ("tum", "kitti", "euroc")


def _open_text(path: Path):
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if not path.is_file():
        raise ValueError(f"{path}: not a regular file")
    # utf-8-sig drops a byte-order mark, which some exporters write (evo skips it too).
    return open(path, "r", encoding="utf-8-sig")


def read_table(path: PathLike, *, delimiter: Optional[str] = None, comment: str = "#",
               ncols: Union[int, Tuple[int, ...], None] = None, min_cols: Optional[int] = None,
               what: str = "row") -> Tuple[np.ndarray, np.ndarray]:
    """Parse a numeric text table.

    Returns ``(values, line_numbers)``: a (N, C) float64 array and the 1-based line
    number of each row. ``delimiter=None`` splits on whitespace. Every row must have
    ``ncols`` columns (one of them if a tuple) or at least ``min_cols``; the first
    ``min_cols``/``ncols`` values are kept when a row is longer only under ``min_cols``.
    """
    path = Path(path)
    rows: List[List[float]] = []
    lines: List[int] = []
    width: Optional[int] = None
    allowed = (ncols,) if isinstance(ncols, int) else ncols
    with _open_text(path) as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line or line.startswith(comment):
                continue
            tokens = line.split(delimiter)
            if delimiter is not None:
                tokens = [tok.strip() for tok in tokens]
            if allowed is not None and len(tokens) not in allowed:
                want = " or ".join(str(a) for a in allowed)
                raise ValueError(f"{path}:{lineno}: malformed {what}: expected {want} values, "
                                 f"got {len(tokens)}: {line[:80]!r}")
            if min_cols is not None and len(tokens) < min_cols:
                raise ValueError(f"{path}:{lineno}: malformed {what}: expected at least "
                                 f"{min_cols} values, got {len(tokens)}: {line[:80]!r}")
            if width is not None and len(tokens) != width and min_cols is None:
                raise ValueError(f"{path}:{lineno}: malformed {what}: {len(tokens)} values, "
                                 f"previous rows have {width}")
            width = len(tokens) if width is None else width
            if min_cols is not None:
                tokens = tokens[:min_cols]
            try:
                vals = [float(tok) for tok in tokens]
            except ValueError:
                raise ValueError(f"{path}:{lineno}: malformed {what}: non-numeric value in "
                                 f"{line[:80]!r}") from None
            if not all(np.isfinite(vals)):
                raise ValueError(f"{path}:{lineno}: malformed {what}: non-finite value in "
                                 f"{line[:80]!r}")
            rows.append(vals)
            lines.append(lineno)
    if not rows:
        raise ValueError(f"{path}: no data rows")
    return np.array(rows, dtype=np.float64), np.array(lines, dtype=np.int64)


def _check_order(path: Path, stamps: np.ndarray, lines: np.ndarray, strict: bool,
                 allow_unsorted: bool) -> None:
    d = np.diff(stamps)
    bad = np.nonzero(d <= 0 if strict else d < 0)[0]
    if len(bad) and not allow_unsorted:
        i = int(bad[0]) + 1
        raise ValueError(f"{path}:{lines[i]}: timestamps not increasing "
                         f"({stamps[i]!r} after {stamps[i - 1]!r})")


def read_tum(path: PathLike, *, allow_unsorted: bool = False) -> Trajectory:
    """Read a TUM trajectory. Duplicate timestamps are accepted (real TUM and EuRoC
    files have a few); decreasing ones raise unless ``allow_unsorted``."""
    path = Path(path)
    data, lines = read_table(path, ncols=8, what="TUM pose line")
    _check_order(path, data[:, 0], lines, strict=False, allow_unsorted=allow_unsorted)
    return _from_xyz_quat(path, data[:, 0], data[:, 1:4], data[:, 4:8], lines)


def _from_xyz_quat(path: Path, stamps, xyz, quat_xyzw, lines) -> Trajectory:
    norms = np.linalg.norm(quat_xyzw, axis=1)
    bad = np.nonzero(norms < 1e-8)[0]
    if len(bad):
        raise ValueError(f"{path}:{lines[bad[0]]}: malformed pose line: zero quaternion")
    m = np.zeros((len(stamps), 4, 4))
    m[:, :3, :3] = quat_to_matrix(quat_xyzw)
    m[:, :3, 3] = xyz
    m[:, 3, 3] = 1.0
    return Trajectory(m, stamps, name=str(path))


def read_kitti(path: PathLike, *, timestamps: Optional[np.ndarray] = None) -> Trajectory:
    """Read a KITTI pose file (12 numbers per line); rotations are kept as stored."""
    path = Path(path)
    data, _ = read_table(path, ncols=12, what="KITTI pose line")
    m = np.zeros((len(data), 4, 4))
    m[:, :3, :] = data.reshape(-1, 3, 4)
    m[:, 3, 3] = 1.0
    return Trajectory(m, timestamps, name=str(path))


def read_euroc(path: PathLike, *, allow_unsorted: bool = False) -> Trajectory:
    """Read an EuRoC csv (``timestamp[ns], p xyz, q wxyz, ...``); times become seconds."""
    path = Path(path)
    data, lines = read_table(path, delimiter=",", min_cols=8, what="EuRoC csv row")
    # Same arithmetic as evo (float nanoseconds / 1e9), so associations agree exactly.
    stamps = data[:, 0] / 1e9
    _check_order(path, stamps, lines, strict=False, allow_unsorted=allow_unsorted)
    quat_xyzw = data[:, [5, 6, 7, 4]]
    return _from_xyz_quat(path, stamps, data[:, 1:4], quat_xyzw, lines)


def detect_trajectory_format(path: PathLike) -> str:
    """``'tum'``, ``'kitti'`` or ``'euroc'`` from the first data line of a file."""
    path = Path(path)
    with _open_text(path) as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            if "," in line:
                return "euroc"
            n = len(line.split())
            if n == 8:
                return "tum"
            if n == 12:
                return "kitti"
            raise ValueError(f"{path}:{lineno}: cannot tell the trajectory format: {n} values "
                             "(TUM has 8, KITTI 12, EuRoC is comma separated)")
    raise ValueError(f"{path}: no data rows")


def read_trajectory(path: PathLike, format: Optional[str] = None, **kwargs) -> Trajectory:
    """Read a trajectory file; ``format`` is ``'tum'``, ``'kitti'``, ``'euroc'`` or None
    (detected from the content)."""
    fmt = detect_trajectory_format(path) if format in (None, "auto") else format
    if fmt == "tum":
        return read_tum(path, **kwargs)
    if fmt == "kitti":
        return read_kitti(path, **kwargs)
    if fmt == "euroc":
        return read_euroc(path, **kwargs)
    raise ValueError(f"unknown trajectory format {format!r}; expected one of {FORMATS}")


def _fmt(x: float) -> str:
    # 17 significant digits round-trip float64 exactly.
    return f"{x:.17g}"


def write_tum(path: PathLike, traj: Trajectory) -> None:
    """Write ``timestamp tx ty tz qx qy qz qw`` lines (needs timestamps)."""
    if traj.timestamps is None:
        raise ValueError("TUM files need timestamps; this trajectory has none")
    rows = np.column_stack([traj.timestamps, traj.poses])
    _write_lines(path, "# timestamp tx ty tz qx qy qz qw", rows, " ")


def write_kitti(path: PathLike, traj: Trajectory) -> None:
    """Write the 3x4 ``T_wc`` rows, 12 numbers per line."""
    _write_lines(path, None, traj.matrices[:, :3, :].reshape(len(traj), 12), " ")


def write_euroc(path: PathLike, traj: Trajectory) -> None:
    """Write an EuRoC-style csv (``timestamp[ns], p xyz, q wxyz``)."""
    if traj.timestamps is None:
        raise ValueError("EuRoC files need timestamps; this trajectory has none")
    p = traj.poses
    header = ("#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], "
              "q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []")
    ns = np.round(traj.timestamps * 1e9).astype(np.int64)
    with open(path, "w", encoding="utf-8") as f:
        f.write(header + "\n")
        for t, row in zip(ns, p[:, [0, 1, 2, 6, 3, 4, 5]]):
            f.write(str(int(t)) + "," + ",".join(_fmt(v) for v in row) + "\n")


def write_trajectory(path: PathLike, traj: Trajectory, format: str = "tum") -> None:
    """Write ``traj`` in ``format`` (``'tum'``, ``'kitti'`` or ``'euroc'``)."""
    writers = {"tum": write_tum, "kitti": write_kitti, "euroc": write_euroc}
    if format not in writers:
        raise ValueError(f"unknown trajectory format {format!r}; expected one of {FORMATS}")
    writers[format](path, traj)


def _write_lines(path: PathLike, header: Optional[str], rows: np.ndarray, sep: str) -> None:
    with open(path, "w", encoding="utf-8") as f:
        if header:
            f.write(header + "\n")
        for row in rows:
            f.write(sep.join(_fmt(v) for v in row) + "\n")
