"""Trains an ORB vocabulary tree (`mambavo.loop.vocabulary.Vocabulary`).

Usage::

    mambavo vocab build IMAGES_OR_FOLDERS... --out vocab.bin [--k 8 --levels 5 --seed 0 --max-features 1000]
    python -m mambavo.loop.train_vocabulary --synthetic 60 --frames 12 --out vocab.bin
    python -m mambavo.loop.train_vocabulary IMAGE_OR_FOLDER [...] --out vocab.bin

Inputs are image files, or folders / videos that `mambavo.data.load_sequence` reads (an
image folder, TUM, EuRoC, KITTI, TartanAir, 7-Scenes, a video); no calibration is needed.
With ``--synthetic S`` it renders ``--frames`` frames from each of S synthetic scenes
(`mambavo.data.synthetic`, scene seeds ``--seed-base`` … ``--seed-base + S − 1``, kinds room,
corridor and boxes in turn, a random "fast" walk each) and trains on their ORB features. The
shipped vocabulary (``mambavo/loop/data/orb_vocabulary_k8_l5.bin``) was made by the
synthetic command above with the numpy trainer that preceded the Rust one, then converted to
``.bin`` unchanged (its ``info`` records the arguments). Training runs in Rust on all cores
(``--threads``); the result does not depend on the thread count.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Callable, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from mambavo.loop._util import check_int
from mambavo.loop.features import extract_orb
from mambavo.loop.vocabulary import Vocabulary

__all__ = ["synthetic_training_descriptors", "image_descriptors", "iter_images", "build_vocabulary",
           "add_build_arguments", "vocab_command", "main"]

SCENE_KINDS = ("room", "corridor", "boxes")
RESOLUTIONS = ((320, 240), (640, 480))
#: An image with fewer ORB features than this does not count as a training image.
MIN_FEATURES = 10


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


def _open_sequence(path: Path):
    from mambavo.data import load_sequence

    try:
        return load_sequence(path, color="gray")
    except ValueError as exc:
        if "no calibration" not in str(exc):
            raise
    # Calibration does not matter for ORB features: give placeholder intrinsics.
    return load_sequence(path, color="gray", intrinsics=[1.0, 1.0, 0.0, 0.0])


def iter_images(paths: Sequence[os.PathLike], *, stride: int = 1) -> Iterator[Tuple[str, np.ndarray]]:
    """``(name, grey image)`` for every image file in ``paths`` and every ``stride``-th frame
    of every folder or video among them (read by `mambavo.data.load_sequence`). A missing
    path raises ``FileNotFoundError``; an unreadable or empty image ``ValueError`` naming it."""
    import cv2

    from mambavo.data.folder import VIDEO_SUFFIXES

    stride = check_int(stride, "stride", 1)
    for raw in paths:
        p = Path(raw)
        if not p.exists():
            raise FileNotFoundError(f"{str(p)!r}: no such image, folder or video")
        if p.is_dir() or p.suffix.lower() in VIDEO_SUFFIXES:
            seq = _open_sequence(p)
            for i in range(0, len(seq), stride):
                frame = seq[i]
                img = np.asarray(frame.image)
                if img.size == 0:
                    raise ValueError(f"{frame.path or str(p)!r}: empty image")
                if img.ndim == 3:
                    img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
                yield str(frame.path or f"{p}[{i}]"), np.ascontiguousarray(img, dtype=np.uint8)
        else:
            img = cv2.imread(os.fspath(p), cv2.IMREAD_GRAYSCALE)
            if img is None or img.size == 0:
                raise ValueError(f"{str(p)!r}: cannot read the image (empty or not an image file)")
            yield str(p), img


def image_descriptors(paths: Sequence[os.PathLike], n_features: int = 1000, *, stride: int = 1) -> List[np.ndarray]:
    """ORB descriptors of every image of `iter_images` (one array per image)."""
    return [extract_orb(img, n_features).descriptors for _, img in iter_images(paths, stride=stride)]


def build_vocabulary(paths: Sequence[os.PathLike], *, k: int = 8, levels: int = 5, seed: int = 0,
                     max_features: int = 1000, iterations: int = 10, stride: int = 1,
                     min_features: int = MIN_FEATURES, threads: Optional[int] = None,
                     log: Optional[Callable[[str], None]] = None) -> Vocabulary:
    """Trains a vocabulary on the ORB features (at most ``max_features`` per image) of the
    images in ``paths`` (see `iter_images`). Images with fewer than ``min_features``
    features are skipped; fewer than 2 usable images raise ``ValueError``."""
    k = check_int(k, "k", 2)
    levels = check_int(levels, "levels", 1)
    max_features = check_int(max_features, "max_features", 1)
    min_features = check_int(min_features, "min_features", 1)
    if isinstance(paths, (str, bytes, os.PathLike)) or not paths:
        raise TypeError("paths must be a non-empty list of image files, folders or videos")
    t0 = time.perf_counter()
    sets, skipped, seen = [], [], 0
    for name, img in iter_images(paths, stride=stride):
        seen += 1
        d = extract_orb(img, max_features).descriptors
        if len(d) < min_features:
            skipped.append(name)
        else:
            sets.append(d)
    if len(sets) < 2:
        raise ValueError(f"too few features: {len(sets)} of {seen} images have at least {min_features} ORB "
                         f"features, and training needs 2 (skipped: {', '.join(skipped[:5]) or 'none'})")
    t1 = time.perf_counter()
    info = {"source": "images", "inputs": [os.fspath(p) for p in paths], "images": len(sets),
            "skipped_images": len(skipped), "orb_features": max_features, "stride": stride, "k": k, "levels": levels}
    voc = Vocabulary.train(sets, k, levels, seed=seed, iterations=iterations, info=info, threads=threads)
    t2 = time.perf_counter()
    if log is not None:
        log(f"{voc!r}: {sum(len(s) for s in sets)} descriptors from {len(sets)} images "
            f"({len(skipped)} skipped; features {t1 - t0:.1f} s, training {t2 - t1:.1f} s)")
    return voc


def add_build_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``mambavo vocab build``."""
    parser.add_argument("inputs", nargs="+", metavar="IMAGES",
                        help="image files, image folders or sequences (anything mambavo.data.load_sequence reads)")
    parser.add_argument("--out", required=True, help="output vocabulary (.bin; .npz also accepted)")
    parser.add_argument("--k", type=int, default=8, help="branching factor (default 8)")
    parser.add_argument("--levels", "-L", type=int, default=5, help="tree depth (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    parser.add_argument("--max-features", type=int, default=1000, metavar="N",
                        help="ORB features per image (default 1000)")
    parser.add_argument("--iterations", type=int, default=10, help="k-majority iterations per node (default 10)")
    parser.add_argument("--stride", type=int, default=1, help="use every N-th frame of folders and videos")
    parser.add_argument("--threads", type=int, default=None, help="training threads (default: all cores)")


def vocab_command(args: argparse.Namespace) -> int:
    """Runs ``mambavo vocab build``; returns the exit status."""
    import cv2

    cv2.setNumThreads(1)
    try:
        voc = build_vocabulary(args.inputs, k=args.k, levels=args.levels, seed=args.seed,
                               max_features=args.max_features, iterations=args.iterations, stride=args.stride,
                               threads=args.threads, log=print)
        path = voc.save(args.out)
    except (ValueError, TypeError, FileNotFoundError, OSError) as exc:
        print(f"mambavo vocab build: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    import cv2

    ap = argparse.ArgumentParser(prog="python -m mambavo.loop.train_vocabulary", description=__doc__.split("\n")[0])
    ap.add_argument("images", nargs="*", help="training images, folders or videos (instead of --synthetic)")
    ap.add_argument("--synthetic", type=int, default=0, help="number of synthetic scenes to render")
    ap.add_argument("--frames", type=int, default=10, help="frames per synthetic scene")
    ap.add_argument("--seed-base", type=int, default=1000, help="seed of the first synthetic scene")
    ap.add_argument("--features", type=int, default=1000, help="ORB features per image")
    ap.add_argument("-k", type=int, default=8, help="branching factor")
    ap.add_argument("-L", "--levels", type=int, default=5, help="levels")
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--iterations", type=int, default=10, help="k-majority iterations per node")
    ap.add_argument("--threads", type=int, default=None, help="training threads (default: all cores)")
    ap.add_argument("--out", required=True, help="output .bin (or .npz)")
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
        source = {"source": "images", "count": len(sets)}
    t1 = time.perf_counter()
    source.update({"orb_features": args.features, "k": args.k, "levels": args.levels,
                   "command": "python -m mambavo.loop.train_vocabulary " + " ".join(argv if argv is not None else sys.argv[1:])})
    voc = Vocabulary.train(sets, args.k, args.levels, seed=args.seed, iterations=args.iterations, info=source,
                           threads=args.threads)
    t2 = time.perf_counter()
    path = voc.save(args.out)
    print(f"{voc!r}: {sum(len(s) for s in sets)} descriptors from {len(sets)} images "
          f"(features {t1 - t0:.1f} s, training {t2 - t1:.1f} s) -> {path} ({path.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
