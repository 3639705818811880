"""``--override KEY=JSON`` for the bench scripts: configuration overrides on top of a
preset, in :meth:`mambavo.config.Config.from_preset`'s ``section__field`` form (e.g.
``init__top_up_flow_rad=0.1``). Imported by the scripts in this folder (Python puts a
script's own folder first on the import path)."""

from __future__ import annotations

import argparse
import json
from typing import Any, Dict, Sequence


def add_override_argument(parser: argparse.ArgumentParser, example: str) -> None:
    """Adds the repeatable ``--override KEY=JSON`` option (``example``: one for the help)."""
    parser.add_argument("--override", action="append", default=[], metavar="KEY=JSON",
                        help=f"a configuration override on top of the preset, e.g. {example} "
                             "(repeatable)")


def parse_overrides(items: Sequence[str], parser: argparse.ArgumentParser) -> Dict[str, Any]:
    """``{KEY: value}`` from ``KEY=JSON`` strings; a malformed one is a usage error."""
    out: Dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            parser.error(f"--override expects KEY=JSON, got {item!r}")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError as exc:
            parser.error(f"--override {key.strip()}: the value is not JSON ({exc})")
    return out
