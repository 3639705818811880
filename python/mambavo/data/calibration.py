"""Calibration files: YAML/JSON camera descriptions and ``K.txt`` matrices.

The mambavo calibration format (YAML or JSON, same keys)::

    width: 752
    height: 480
    intrinsics: [458.654, 457.296, 367.215, 248.375]   # fx, fy, cx, cy in pixels
    distortion_model: radtan        # none | radtan | equidistant
    distortion: [-0.2834, 0.0740, 0.0002, 0.0000176]   # radtan: k1 k2 p1 p2 [k3];
                                                       # equidistant: k1 k2 k3 k4

Also accepted: ``K`` (3x3 nested list) instead of ``intrinsics``; ``resolution: [w, h]``;
EuRoC ``sensor.yaml`` keys (``distortion_coefficients``, ``radial-tangential``); the
ORB-SLAM style ``Camera.fx``/``Camera.k1``/``Camera.width`` keys. Only a YAML subset is
read (mappings, ``[...]`` lists, ``- item`` lists, scalars), so PyYAML is not needed.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np

from .camera import Camera

__all__ = ["load_calibration", "save_calibration", "camera_from_mapping", "read_K",
           "parse_yaml"]

PathLike = Union[str, "os.PathLike[str]"]


# --- minimal YAML ------------------------------------------------------------------------
def _strip_comment(line: str) -> str:
    out, quote = [], None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            break
        out.append(ch)
    return "".join(out).rstrip()


def _scalar(text: str, where: str) -> Any:
    s = text.strip()
    if s.startswith("!!"):  # OpenCV tags such as !!opencv-matrix: the value follows
        s = s.split(None, 1)[1] if " " in s else ""
    if s.startswith("[") and s.endswith("]"):
        inner = s[1:-1].strip()
        return [] if not inner else [_scalar(tok, where) for tok in _split_flow(inner, where)]
    if s.startswith("{"):
        raise ValueError(f"{where}: flow mappings {{...}} are not supported; use block style")
    if len(s) >= 2 and s[0] == s[-1] and s[0] in "'\"":
        return s[1:-1]
    low = s.lower()
    if low in ("", "~", "null"):
        return None
    if low in ("true", "yes"):
        return True
    if low in ("false", "no"):
        return False
    try:
        return int(s)
    except ValueError:
        pass
    try:
        return float(s)
    except ValueError:
        return s


def _split_flow(inner: str, where: str) -> List[str]:
    parts, depth, cur = [], 0, []
    for ch in inner:
        if ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    if depth != 0:
        raise ValueError(f"{where}: unbalanced brackets")
    parts.append("".join(cur))
    return [p for p in parts if p.strip()]


def parse_yaml(text: str, source: str = "<string>") -> Dict[str, Any]:
    """Parse the YAML subset used by calibration files into nested dicts and lists."""
    # Logical lines: join a '[' ... ']' list that spans several physical lines.
    logical: List[Tuple[int, int, str]] = []
    pending: Optional[List] = None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = _strip_comment(raw.replace("\t", "    "))
        if pending is not None:
            pending[2] += " " + line.strip()
            if pending[2].count("[") <= pending[2].count("]"):
                logical.append(tuple(pending))  # type: ignore[arg-type]
                pending = None
            continue
        if not line.strip() or line.lstrip().startswith(("%", "---", "...")):
            continue
        indent = len(line) - len(line.lstrip())
        entry = [lineno, indent, line.strip()]
        if entry[2].count("[") > entry[2].count("]"):
            pending = entry
        else:
            logical.append(tuple(entry))  # type: ignore[arg-type]
    if pending is not None:
        raise ValueError(f"{source}:{pending[0]}: unterminated '[' list")

    if not logical:
        return {}
    value, i = _parse_block(logical, 0, logical[0][1], source)
    if i < len(logical):
        raise ValueError(f"{source}:{logical[i][0]}: inconsistent indentation")
    if not isinstance(value, dict):
        raise ValueError(f"{source}: top level must be a mapping")
    return value


def _parse_block(lines: List[Tuple[int, int, str]], i: int, indent: int,
                 source: str) -> Tuple[Any, int]:
    """Parse the block of ``lines`` starting at ``i`` whose lines have ``indent``."""
    is_list = lines[i][2] == "-" or lines[i][2].startswith("- ")
    out: Any = [] if is_list else {}
    while i < len(lines):
        lineno, ind, content = lines[i]
        where = f"{source}:{lineno}"
        if ind < indent:
            break
        if ind > indent:
            raise ValueError(f"{where}: inconsistent indentation")
        item = content == "-" or content.startswith("- ")
        if is_list and not item:
            break  # a 'key:' list at its parent's indent ends at the next key
        if item != is_list:
            raise ValueError(f"{where}: mixes list items and mapping keys")
        if is_list:
            out.append(_scalar(content[1:], where))
            i += 1
            if i < len(lines) and lines[i][1] > indent:
                raise ValueError(f"{source}:{lines[i][0]}: nested blocks in lists are "
                                 "not supported")
            continue
        m = re.match(r"^([^:]+?)\s*:(?:\s+(.*))?$", content)
        if m is None:
            raise ValueError(f"{where}: expected 'key: value', got {content[:60]!r}")
        key = m.group(1).strip().strip("'\"")
        value = (m.group(2) or "").strip()
        i += 1
        if value and not (value.startswith("!!") and " " not in value):
            out[key] = _scalar(value, where)
            continue
        # The value is the following, more indented block (or a '- ' list at this indent).
        if i < len(lines) and (lines[i][1] > indent or (
                lines[i][1] == indent and (lines[i][2] == "-" or lines[i][2].startswith("- ")))):
            out[key], i = _parse_block(lines, i, lines[i][1], source)
        else:
            out[key] = None
    return out, i


# --- calibration mappings ----------------------------------------------------------------
def _numbers(value: Any, n: Optional[int], what: str, where: str) -> List[float]:
    if isinstance(value, dict) and "data" in value:  # OpenCV / EuRoC matrix node
        value = value["data"]
    arr = np.asarray(value, dtype=object).reshape(-1)
    try:
        out = [float(v) for v in arr]
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {what} must be numbers, got {value!r}") from None
    if n is not None and len(out) != n:
        raise ValueError(f"{where}: {what} must have {n} values, got {len(out)}")
    return out


def camera_from_mapping(d: Dict[str, Any], source: str = "calibration") -> Camera:
    """Build a :class:`Camera` from a parsed calibration mapping (keys in the module doc)."""
    if not isinstance(d, dict):
        raise ValueError(f"{source}: calibration must be a mapping, got {type(d).__name__}")
    flat = {str(k).lower(): v for k, v in d.items()}
    if "camera.fx" in flat:  # ORB-SLAM style
        k = [flat.get(f"camera.{n}") for n in ("fx", "fy", "cx", "cy")]
        intr = _numbers(k, 4, "Camera.fx/fy/cx/cy", source)
        dist = [float(flat.get(f"camera.{n}", 0.0) or 0.0) for n in ("k1", "k2", "p1", "p2")]
        if "camera.k3" in flat:
            dist.append(float(flat["camera.k3"] or 0.0))
        width, height = flat.get("camera.width"), flat.get("camera.height")
        model = "radtan"
    else:
        if "intrinsics" in flat:
            intr = _numbers(flat["intrinsics"], 4, "intrinsics [fx, fy, cx, cy]", source)
        elif "k" in flat:
            kk = _numbers(flat["k"], 9, "K (3x3)", source)
            intr = [kk[0], kk[4], kk[2], kk[5]]
        else:
            raise ValueError(f"{source}: no 'intrinsics: [fx, fy, cx, cy]' (or 'K') entry")
        if "resolution" in flat:
            width, height = _numbers(flat["resolution"], 2, "resolution [w, h]", source)
        else:
            width, height = flat.get("width"), flat.get("height")
        model = str(flat.get("distortion_model") or "none")
        coeffs = flat.get("distortion", flat.get("distortion_coefficients"))
        dist = [] if coeffs is None else _numbers(coeffs, None, "distortion", source)
        cam_model = str(flat.get("camera_model", "pinhole")).lower()
        if cam_model not in ("pinhole", "none"):
            raise ValueError(f"{source}: camera_model {cam_model!r} is not supported "
                             "(pinhole with a distortion model only)")
    if width is None or height is None:
        raise ValueError(f"{source}: image size missing ('width' and 'height', or "
                         "'resolution: [w, h]')")
    try:
        return Camera(tuple(intr), int(width), int(height), model, tuple(dist))
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None


def load_calibration(path: PathLike) -> Camera:
    """Read a YAML (``.yaml``/``.yml``) or JSON (``.json``) calibration file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: calibration file not found")
    text = path.read_text(encoding="utf-8-sig")
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:{exc.lineno}: invalid JSON: {exc.msg}") from None
    else:
        data = parse_yaml(text, str(path))
    return camera_from_mapping(data, str(path))


def save_calibration(path: PathLike, camera: Camera) -> None:
    """Write ``camera`` as YAML or JSON (by the file suffix)."""
    path = Path(path)
    d = camera.to_dict()
    if path.suffix.lower() == ".json":
        path.write_text(json.dumps(d, indent=2) + "\n", encoding="utf-8")
        return
    lst = lambda v: "[" + ", ".join(repr(float(x)) for x in v) + "]"  # noqa: E731
    path.write_text(
        "# mambavo camera calibration\n"
        f"width: {d['width']}\nheight: {d['height']}\n"
        f"intrinsics: {lst(d['intrinsics'])}  # fx, fy, cx, cy\n"
        f"distortion_model: {d['distortion_model']}\n"
        f"distortion: {lst(d['distortion'])}\n", encoding="utf-8")


def read_K(path: PathLike) -> np.ndarray:
    """A 3x3 matrix from ``K.txt`` / ``camera-intrinsics.txt`` (9 numbers, or the 4
    numbers ``fx fy cx cy``)."""
    from ..eval.io import read_table

    path = Path(path)
    vals, lines = read_table(path, what="intrinsics row")
    flat = vals.reshape(-1) if vals.size in (4, 9) else None
    if flat is None:
        raise ValueError(f"{path}:{lines[0]}: expected a 3x3 matrix or 'fx fy cx cy', got "
                         f"{vals.size} numbers")
    if flat.size == 4:
        fx, fy, cx, cy = flat
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    return flat.reshape(3, 3)
