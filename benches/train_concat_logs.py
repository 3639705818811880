"""Concatenate the logs of chained training stages into one CSV with global step numbers.

    python benches/train_concat_logs.py --out python/mambavo/weights/default_log.csv \\
        stage0=out/train_default/log.csv:800 A=out/trainA/log.csv:50 ...

Each argument is ``NAME=LOG[:STEPS]``: the first STEPS rows (the steps that the next stage
started from; all rows without it) of LOG, shifted by the steps of the stages before, with
a ``stage`` column. Missing columns (older logs) are left empty.
"""

from __future__ import annotations

import argparse
import csv

from mambavo.train.trainer import LOG_COLUMNS


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("stages", nargs="+", metavar="NAME=LOG[:STEPS]")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    cols = list(LOG_COLUMNS) + ["stage"]
    offset = 0
    out = []
    for item in args.stages:
        if "=" not in item:
            raise ValueError(f"stage {item!r}: expected NAME=LOG[:STEPS]")
        name, rest = item.split("=", 1)
        path, _, n = rest.partition(":")
        with open(path, newline="", encoding="utf-8") as f:
            rows = [r for r in csv.DictReader(f)]
        limit = int(n) if n else None
        if limit is not None:
            rows = [r for r in rows if int(r["step"]) < limit]
        steps = limit if limit is not None else (int(rows[-1]["step"]) + 1 if rows else 0)
        for r in rows:
            row = {c: r.get(c, "") for c in cols}
            row["step"] = str(int(r["step"]) + offset)
            row["stage"] = name
            out.append(row)
        offset += steps
    with open(args.out, "w", newline="", encoding="utf-8") as f:
        wr = csv.DictWriter(f, fieldnames=cols)
        wr.writeheader()
        wr.writerows(out)
    print(f"{args.out}: {len(out)} rows, {offset} steps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
