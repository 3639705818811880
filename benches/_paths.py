"""Where the bench scripts find the shared development data: $MAMBAVO_SHARED_DATA, else
``shared/data`` next to the repository or inside it. Imported by the scripts in this folder
(Python puts a script's own folder first on the import path)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

_REPO = Path(__file__).resolve().parent.parent


def shared_data() -> Path:
    """The shared data folder (it may not exist: callers check)."""
    env = os.environ.get("MAMBAVO_SHARED_DATA")
    if env:
        return Path(env)
    for cand in (_REPO.parent / "shared" / "data", _REPO / "shared" / "data"):
        if cand.is_dir():
            return cand
    return _REPO.parent / "shared" / "data"


def shared_sequences() -> Optional[Path]:
    """``shared/data/sequences``, or None when it is absent."""
    seqs = shared_data() / "sequences"
    return seqs if seqs.is_dir() else None
