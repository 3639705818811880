"""Merge two training checkpoints: the GIM of one, the GMM of the other (a warm start).

    python benches/train_merge.py --gim out/trainA2/model.pt --gmm out/trainB/model.pt \\
        --out out/initB3.pt

The result has the ``--gmm`` checkpoint's config (its GMM sizes, e.g. the correlation cue)
and is loadable with ``torch.load(weights_only=True)`` and ``mambavo train --init``.
"""

from __future__ import annotations

import argparse

import torch


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gim", required=True, help="checkpoint whose gim.* weights are kept")
    p.add_argument("--gmm", required=True, help="checkpoint whose gmm.* weights and config "
                                                "are kept")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    a = torch.load(args.gim, map_location="cpu", weights_only=True)
    b = torch.load(args.gmm, map_location="cpu", weights_only=True)
    for name, ck in (("--gim", a), ("--gmm", b)):
        if not isinstance(ck, dict) or not isinstance(ck.get("model"), dict):
            raise ValueError(f"{name}: not a mambavo training checkpoint")
    model = {k: v for k, v in a["model"].items() if k.startswith("gim.")}
    model.update({k: v for k, v in b["model"].items() if not k.startswith("gim.")})
    torch.save({"format": 1, "step": 0, "config": b["config"], "model": model}, args.out)
    print(f"{args.out}: gim from {args.gim} ({sum(k.startswith('gim.') for k in model)} "
          f"tensors), the rest from {args.gmm}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
