"""Trained vs untrained learned front end vs classical matching: matching AUC and tracker ATE.

    python benches/eval_learned.py                                   # everything
    python benches/eval_learned.py --weights out/train/model.pt --baseline old.pt
    python benches/eval_learned.py --skip-ate --pairs 8 --json out/eval.json

**Matching AUC (the paper's Table 4 protocol, §4.3).** For each image pair, a method's
matches go to the relative-pose solver (``mambavo.solvers.relative_pose``: five-point
LO-RANSAC on the Sampson error, threshold ``--threshold`` px of the input image, with the
homography check); the pose error is max(rotation error, angle between the estimated and
the true translation direction — the smaller of θ and 180° − θ, as LoFTR's evaluation
does); a pair without a pose scores 180°. AUC@τ is the area under the recall-vs-error
curve up to τ, divided by τ (the LoFTR / EfficientLoFTR ``pose_auc``). Pairs: held-out
synthetic sequences (seeds 3000+, never trained on) and the real sequences of
``../shared/data/sequences`` (ground truth from ``load_sequence(...).frame_poses`` or
``.ground_truth``), frames ``i`` and ``i + gap`` at evenly spread ``i``.

Methods: GIM's semi-dense matcher with the trained weights (``--weights``, default the
shipped ``mambavo/weights/default.pt``), the same plus the GMM refinement of the matches
(:class:`mambavo.refine.GMMRefiner`, a fresh history per pair), an optional baseline
checkpoint (``--baseline``), the untrained network (the same architecture, seed 0), and
OpenCV ORB (2000 features, Hamming cross-check) and SIFT (2000 features, ratio 0.8).
GIM runs at the preset's working resolution (240×320 scaled to the aspect), as the
tracker's learned front end does; its pixels are scaled back.

**Tracker ATE.** ``Odometry(frontend=...)`` on held-out synthetic sequences (seeds 2000,
2001, 90 frames, 320×240) and the first ``--max-frames`` frames of the real sequences:
Sim(3)-aligned ATE RMSE (``mambavo.eval.ate``) over all frames, and frames placed.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import warnings
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
from _paths import shared_sequences

REAL = {"tartanair_189": 4, "kitti06_0000-0050": 1, "hololens_000": 6}   # name: frame gap
THRESHOLDS = (5.0, 10.0, 20.0)


# --- pose errors and AUC --------------------------------------------------------------------
def pose_auc(errors, thresholds=THRESHOLDS) -> List[float]:
    """Area under the recall curve of ``errors`` (degrees) up to each threshold, / τ."""
    e = np.sort(np.asarray(errors, dtype=np.float64))
    n = len(e)
    if n == 0:
        return [float("nan")] * len(thresholds)
    recall = np.arange(1, n + 1) / n
    e = np.r_[0.0, e]
    recall = np.r_[0.0, recall]
    out = []
    for t in thresholds:
        k = int(np.searchsorted(e, t))
        x = np.r_[e[:k], t]
        y = np.r_[recall[:k], recall[k - 1]]
        out.append(float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2.0) / t))
    return out


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.dot(a, b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def pose_error(T_21_gt: np.ndarray, pts1: np.ndarray, pts2: np.ndarray, K, threshold: float,
               seed: int = 0) -> Tuple[float, int]:
    """(max(rotation, translation-direction) error in degrees, inliers) of the relative
    pose from the matches; 180° when there is no pose."""
    from mambavo.geometry import se3_matrix
    from mambavo.solvers import relative_pose

    if len(pts1) < 5:
        return 180.0, 0
    res = relative_pose(pts1.astype(np.float64), pts2.astype(np.float64),
                        np.asarray(K, np.float64), threshold_px=threshold, seed=seed)
    pose = np.asarray(res.pose_21, dtype=np.float64)
    if not np.all(np.isfinite(pose)):
        return 180.0, 0
    import torch

    T = se3_matrix(torch.as_tensor(pose)).numpy()
    R, t = T[:3, :3], T[:3, 3]
    Rg, tg = T_21_gt[:3, :3], T_21_gt[:3, 3]
    c = (np.trace(R.T @ Rg) - 1.0) / 2.0
    r_err = float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    t_err = _angle(t, tg)
    t_err = min(t_err, 180.0 - t_err)
    return max(r_err, t_err), int(res.num_inliers)


# --- matchers -------------------------------------------------------------------------------
def _gray(img: np.ndarray) -> np.ndarray:
    import cv2

    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def work_size(shape, image_size=(240, 320)) -> Tuple[int, int]:
    h, w = shape
    th, tw = image_size
    s = min(1.0, float(np.sqrt(th * tw / float(h * w))))
    return max(8, int(round(h * s / 8)) * 8), max(8, int(round(w * s / 8)) * 8)


class GIMMatcher:
    """GIM's semi-dense matcher at the working resolution (optionally + GMM refinement)."""

    def __init__(self, weights: str, refine: bool = False):
        from mambavo.frontends.learned import load_gim

        self.gim, self.trained = load_gim(weights)
        self.refiner = None
        if refine:
            from mambavo.refine import GMMRefiner

            self.refiner = GMMRefiner(weights)

    def __call__(self, g1: np.ndarray, g2: np.ndarray):
        import cv2
        import torch

        hh, ww = work_size(g1.shape, self.gim.cfg.image_size)
        sx, sy = g1.shape[1] / ww, g1.shape[0] / hh

        def t(g):
            small = cv2.resize(g, (ww, hh), interpolation=cv2.INTER_AREA)
            return torch.from_numpy(small.astype(np.float32) / 255.0)[None, None]

        with torch.no_grad():
            m = self.gim.matcher(t(g1), t(g2)).matches
        keep = m.mask[0]
        s = np.array([sx, sy])
        p1 = m.p_r[0][keep].double().numpy() * s
        p2 = m.p_t[0][keep].double().numpy() * s
        if self.refiner is not None and len(p1):
            self.refiner.reset()
            p2, _ = self.refiner.refine(g1, g2, p1, p2, np.arange(len(p1)))
        return p1, p2


class CVMatcher:
    def __init__(self, kind: str, n: int = 2000):
        import cv2

        self.kind = kind
        if kind == "orb":
            self.det = cv2.ORB_create(n)
            self.bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
        else:
            self.det = cv2.SIFT_create(n)
            self.bf = cv2.BFMatcher(cv2.NORM_L2)

    def __call__(self, g1, g2):
        k1, d1 = self.det.detectAndCompute(g1, None)
        k2, d2 = self.det.detectAndCompute(g2, None)
        if d1 is None or d2 is None or len(k1) < 2 or len(k2) < 2:
            return np.zeros((0, 2)), np.zeros((0, 2))
        if self.kind == "orb":
            ms = self.bf.match(d1, d2)
        else:
            ms = [a for a, b in self.bf.knnMatch(d1, d2, k=2) if a.distance < 0.8 * b.distance]
        p1 = np.array([k1[m.queryIdx].pt for m in ms], np.float64).reshape(-1, 2)
        p2 = np.array([k2[m.trainIdx].pt for m in ms], np.float64).reshape(-1, 2)
        return p1, p2


# --- data -----------------------------------------------------------------------------------


def _poses(seq) -> np.ndarray:
    fp = getattr(seq, "frame_poses", None)
    if fp is not None:
        m = np.asarray(getattr(fp, "matrices", fp))
        if m.ndim == 3 and len(m) == len(seq):
            return m
    return np.asarray(seq.ground_truth.matrices)


def pair_sets(n_pairs: int, skip_real: bool):
    """[(name, K, [(gray1, gray2, T_21)])] for the synthetic and real pair sets."""
    from mambavo.data import load_sequence
    from mambavo.data.synthetic import make_sequence

    sets = []
    for s, (motion, scene, gap) in enumerate([("slow", "room", 20), ("fast", "boxes", 8),
                                               ("slow", "boxes", 20)]):
        seq = make_sequence(seed=3000 + s, num_frames=64, width=320, height=240,
                            motion=motion, scene=scene, noise=1.0)
        K = np.array(seq.camera.intrinsics, np.float64)
        M = np.asarray(seq.ground_truth.matrices)
        starts = np.linspace(0, len(seq) - 1 - gap, n_pairs).astype(int)
        pairs = [(_gray(seq[i].image), _gray(seq[i + gap].image),
                  np.linalg.inv(M[i + gap]) @ M[i]) for i in starts]
        sets.append((f"synthetic {motion}/{scene} s{3000 + s} (gap {gap})", K, pairs))
    root = shared_sequences()
    if root is not None and not skip_real:
        for name, gap in REAL.items():
            if not (root / name).is_dir():
                continue
            seq = load_sequence(root / name)
            K = np.array(seq.camera.intrinsics, np.float64)
            M = _poses(seq)
            starts = np.linspace(0, len(seq) - 1 - gap, n_pairs).astype(int)
            pairs = []
            for i in starts:
                T = np.linalg.inv(M[i + gap]) @ M[i]
                if np.linalg.norm(T[:3, 3]) < 1e-3:
                    continue   # no baseline: the translation direction is undefined
                pairs.append((_gray(seq[i].image), _gray(seq[i + gap].image), T))
            sets.append((f"{name} (gap {gap})", K, pairs))
    return sets


# --- tracker ATE ----------------------------------------------------------------------------
def run_tracker(camera, frames, gt, **overrides) -> Dict:
    from mambavo.eval import ate
    from mambavo.odometry import Odometry

    t0 = time.perf_counter()
    try:
        odo = Odometry(camera=camera, **overrides)
    except (NotImplementedError, ValueError) as exc:
        return {"error": str(exc).split(";")[0][:80]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for f in frames:
            odo.track(f.image, f.timestamp)
        res = odo.finish()
    wall = time.perf_counter() - t0
    placed = int(np.asarray(res.placed).sum())
    try:
        a = ate(gt, res.trajectory, align="sim3")
    except ValueError as exc:
        return {"error": f"no ATE: {exc}"[:80], "placed": placed, "frames": len(frames)}
    return {"ate_m": float(a.rmse), "ate_pct": 100.0 * float(a.rmse) / gt.path_length,
            "placed": placed, "frames": len(frames), "fps": len(frames) / wall}


def tracker_rows(max_frames: int, skip_real: bool):
    from mambavo.data import load_sequence
    from mambavo.data.synthetic import make_sequence
    from mambavo.eval.trajectory import Trajectory

    rows = []
    for seed, scene in ((2000, "room"), (2001, "boxes")):
        seq = make_sequence(seed=seed, num_frames=90, width=320, height=240, motion="slow",
                            scene=scene, noise=1.0)
        rows.append((f"synthetic slow/{scene} s{seed}", seq.camera,
                     [seq[i] for i in range(len(seq))], seq.ground_truth))
    root = shared_sequences()
    if root is not None and not skip_real:
        for name in REAL:
            if not (root / name).is_dir():
                continue
            seq = load_sequence(root / name)
            n = min(len(seq), max_frames)
            gt = seq.ground_truth
            ts = gt.timestamps[:n] if gt.timestamps is not None else None
            rows.append((f"{name} (first {n} of {len(seq)})", seq.camera,
                         [seq[i] for i in range(n)], Trajectory(gt.matrices[:n], ts)))
    return rows


def untrained_checkpoint(path: Path) -> Path:
    """A checkpoint of the untrained default networks (seed 0), in the training layout."""
    import torch

    from mambavo.train import TrainConfig, WindowModel

    cfg = TrainConfig.from_preset("default")
    model = WindowModel.from_config(cfg)
    torch.save({"format": 1, "step": 0, "config": cfg.to_dict(),
                "model": model.state_dict()}, path)
    return path


# --- main -----------------------------------------------------------------------------------
def main(argv=None) -> int:
    from mambavo.train.trainer import default_weights_path

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=str(default_weights_path()),
                   help="trained checkpoint (default: the shipped weights)")
    p.add_argument("--baseline", default=None, help="another checkpoint to compare")
    p.add_argument("--pairs", type=int, default=12, help="pairs per sequence")
    p.add_argument("--threshold", type=float, default=1.5, help="RANSAC threshold (px)")
    p.add_argument("--max-frames", type=int, default=60, help="frames of each real sequence")
    p.add_argument("--skip-auc", action="store_true")
    p.add_argument("--skip-ate", action="store_true")
    p.add_argument("--skip-real", action="store_true")
    p.add_argument("--no-gmm", action="store_true", help="no GIM + GMM row")
    p.add_argument("--no-baselines", action="store_true",
                   help="only the --weights (and --baseline) checkpoints: no untrained "
                        "network, no ORB/SIFT/KLT")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(max(1, args.threads))
    tmp = tempfile.TemporaryDirectory()
    untrained = str(untrained_checkpoint(Path(tmp.name) / "untrained.pt"))
    ckpts = [("GIM trained", args.weights)]
    if args.baseline:
        ckpts.append(("GIM baseline", args.baseline))
    if not args.no_baselines:
        ckpts.append(("GIM untrained", untrained))
    results: Dict[str, Dict] = {"auc": {}, "ate": {}}

    if not args.skip_auc:
        methods = []
        for label, ck in ckpts:
            methods.append((label, GIMMatcher(ck)))
            if label == "GIM trained" and not args.no_gmm:
                methods.append(("GIM trained + GMM", GIMMatcher(ck, refine=True)))
        if not args.no_baselines:
            methods += [("ORB", CVMatcher("orb")), ("SIFT", CVMatcher("sift"))]
        for set_name, K, pairs in pair_sets(args.pairs, args.skip_real):
            results["auc"][set_name] = {}
            for label, matcher in methods:
                errs, nm, ni = [], [], []
                for k, (g1, g2, T) in enumerate(pairs):
                    p1, p2 = matcher(g1, g2)
                    e, inl = pose_error(T, p1, p2, K, args.threshold, seed=k)
                    errs.append(e)
                    nm.append(len(p1))
                    ni.append(inl)
                auc = pose_auc(errs)
                results["auc"][set_name][label] = {
                    "auc": auc, "pairs": len(pairs), "median_err_deg": float(np.median(errs)),
                    "matches": float(np.mean(nm)), "inliers": float(np.mean(ni))}
                print(f"{set_name:40s} {label:18s} AUC@5/10/20 "
                      + " ".join(f"{a:.3f}" for a in auc)
                      + f"  med {np.median(errs):6.2f}°  matches {np.mean(nm):6.0f}"
                      f"  inliers {np.mean(ni):6.0f}", flush=True)

    if not args.skip_ate:
        configs = [(f"learned ({label.split()[1]})", dict(frontend="learned",
                                                          frontend__weights=ck))
                   for label, ck in ckpts]
        if not args.no_baselines:
            configs += [("klt", dict(frontend="klt")), ("orb", dict(frontend="orb"))]
        for name, camera, frames, gt in tracker_rows(args.max_frames, args.skip_real):
            results["ate"][name] = {}
            for label, over in configs:
                r = run_tracker(camera, frames, gt, **over)
                results["ate"][name][label] = r
                msg = r.get("error") or (f"ATE {r['ate_m']:.3f} m ({r['ate_pct']:.2f} %), "
                                         f"{r['placed']}/{r['frames']} placed, "
                                         f"{r['fps']:.1f} fps")
                print(f"{name:40s} {label:20s} {msg}", flush=True)

    _print_tables(results)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    tmp.cleanup()
    return 0


def _print_tables(results) -> None:
    auc = results["auc"]
    if auc:
        labels = list(next(iter(auc.values())))
        print("\n| pairs | " + " | ".join(labels) + " |")
        print("|---|" + "---|" * len(labels))
        for name, row in auc.items():
            cells = ["/".join(f"{a:.2f}" for a in row[m]["auc"]) for m in labels]
            print(f"| {name} ({next(iter(row.values()))['pairs']}) | " + " | ".join(cells)
                  + " |")
    ate = results["ate"]
    if ate:
        labels = list(next(iter(ate.values())))
        print("\n| sequence | " + " | ".join(labels) + " |")
        print("|---|" + "---|" * len(labels))
        for name, row in ate.items():
            cells = []
            for m in labels:
                r = row[m]
                if "ate_m" in r:
                    cells.append(f"{r['ate_m']:.3f} m, {r['placed']}/{r['frames']}")
                else:
                    cells.append(f"n/a ({r.get('placed', 0)}/{r.get('frames', '?')})")
            print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    raise SystemExit(main())
