"""Trains an ORB vocabulary tree (`mambavo.loop.vocabulary.Vocabulary`).

Usage::

    python -m mambavo.loop.train_vocabulary --synthetic 60 --frames 12 --out vocab.npz
    python -m mambavo.loop.train_vocabulary IMAGE [IMAGE ...] --out vocab.npz

With ``--synthetic S`` it renders ``--frames`` frames from each of S synthetic scenes
(`mambavo.data.synthetic`, scene seeds ``--seed-base`` … ``--seed-base + S − 1``, kinds room,
corridor and boxes in turn, a random "slow" walk each) and trains on their ORB features; with
image paths, it trains on those images. The shipped vocabulary
(``mambavo/loop/data/orb_vocabulary_k8_l5.npz``) was made by the first command with the
defaults below; its ``info`` records the arguments.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import List, Optional, Sequence

import numpy as np

from mambavo.loop.features import extract_orb
from mambavo.loop.vocabulary import Vocabulary

__all__ = ["synthetic_training_descriptors", "image_descriptors", "main"]

SCENE_KINDS = ("room", "corridor", "boxes")


RESOLUTIONS = ((320, 240), (640, 480))


def synthetic_training_descriptors(num_scenes: int = 60, frames_per_scene: int = 12, *, seed_base: int = 1000,
                                   n_features: int = 1000) -> List[np.ndarray]:
    """ORB descriptors (one array per image) of frames rendered from synthetic scenes: scene
    ``s`` has seed ``seed_base + s``, kind ``SCENE_KINDS[s % 3]``, resolution
    ``RESOLUTIONS[(s // 3) % 2]``, and contributes every 15th frame of a fast random walk."""
    from mambavo.data.synthetic import make_sequence

    out = []
    for s in range(num_scenes):
        seed = seed_base + s
        width, height = RESOLUTIONS[(s // 3) % 2]
        seq = make_sequence(seed=seed, num_frames=frames_per_scene * 15, scene=SCENE_KINDS[s % 3],
                            motion="fast", width=width, height=height)
        for i in range(0, len(seq), 15):
            image, _ = seq.render(i)
            out.append(extract_orb(image, n_features).descriptors)
    return out


def image_descriptors(paths: Sequence[str], n_features: int = 1000) -> List[np.ndarray]:
    import cv2

    out = []
    for p in paths:
        img = cv2.imread(os.fspath(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ValueError(f"cannot read image {p!r}")
        out.append(extract_orb(img, n_features).descriptors)
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    import cv2

    ap = argparse.ArgumentParser(prog="python -m mambavo.loop.train_vocabulary", description=__doc__.split("\n")[0])
    ap.add_argument("images", nargs="*", help="training images (instead of --synthetic)")
    ap.add_argument("--synthetic", type=int, default=0, help="number of synthetic scenes to render")
    ap.add_argument("--frames", type=int, default=10, help="frames per synthetic scene")
    ap.add_argument("--seed-base", type=int, default=1000, help="seed of the first synthetic scene")
    ap.add_argument("--features", type=int, default=1000, help="ORB features per image")
    ap.add_argument("-k", type=int, default=8, help="branching factor")
    ap.add_argument("-L", "--levels", type=int, default=5, help="levels")
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--iterations", type=int, default=10, help="k-majority iterations per node")
    ap.add_argument("--out", required=True, help="output .npz")
    args = ap.parse_args(argv)
    if bool(args.images) == bool(args.synthetic):
        ap.error("give either image paths or --synthetic S")
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    if args.synthetic:
        sets = synthetic_training_descriptors(args.synthetic, args.frames, seed_base=args.seed_base,
                                              n_features=args.features)
        source = {"source": "mambavo.data.synthetic", "scenes": args.synthetic, "frames_per_scene": args.frames,
                  "seed_base": args.seed_base, "scene_kinds": list(SCENE_KINDS), "motion": "fast",
                  "resolutions": [list(r) for r in RESOLUTIONS]}
    else:
        sets = image_descriptors(args.images, args.features)
        source = {"source": "images", "count": len(args.images)}
    t1 = time.perf_counter()
    source.update({"orb_features": args.features, "k": args.k, "levels": args.levels,
                   "command": "python -m mambavo.loop.train_vocabulary " + " ".join(argv if argv is not None else sys.argv[1:])})
    voc = Vocabulary.train(sets, args.k, args.levels, seed=args.seed, iterations=args.iterations, info=source)
    t2 = time.perf_counter()
    path = voc.save(args.out)
    print(f"{voc!r}: {sum(len(s) for s in sets)} descriptors from {len(sets)} images "
          f"(features {t1 - t0:.1f} s, training {t2 - t1:.1f} s) -> {path} ({path.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
