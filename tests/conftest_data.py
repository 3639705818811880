"""Helpers shared by the data/eval tests (imported explicitly; not a pytest conftest)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


def shared_data() -> Path:
    """``../shared/data`` next to the repository (or $MAMBAVO_SHARED_DATA); skips the
    calling test when it is absent."""
    env = os.environ.get("MAMBAVO_SHARED_DATA")
    root = Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data"
    if not root.is_dir():
        pytest.skip(f"shared development data not found at {root}")
    return root


def shared_path(*parts: str) -> Path:
    """A path inside the shared data; skips when it is absent."""
    p = shared_data().joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{p} not found")
    return p
