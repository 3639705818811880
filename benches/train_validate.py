"""Held-out validation of training checkpoints: matcher quality, GMM refinement, ATE.

    python benches/train_validate.py out/a/model.pt python/mambavo/weights/default.pt
    python benches/train_validate.py CKPT --width 160 --height 120 --windows 24 --json v.json

On windows of the held-out synthetic sequences (seeds 1000 and 1001: the training
validation seeds, never trained on; 33 frames, scene ``room``, motion ``slow``, noise σ = 1,
depth-prior noise σ = 0.05, window of 5 frames, stride 1–2) at the given resolution:

* matcher: matches per pair, their end-point error against the exact correspondences
  (mean, median, fraction within 1 px and 3 px);
* GMM: mean / median end-point error of the observations before (PnP reprojections, plus
  Gaussian noise of σ = ``--obs-noise`` px when given) and after the refinement p + Δp, over the edges with ground truth (errors > 32 px left
  out, as in the training loss), and the mean weight w;
* pose: PnP success rate, and the validation ATE (Sim(3), chained windows, BA output and
  PnP initialisation) of :func:`mambavo.train.validate`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


def evaluate(path: str, width: int, height: int, windows: int, obs_noise: float = 0.0,
             with_ate: bool = True) -> dict:
    from mambavo.nets.losses import correspondence_at
    from mambavo.train.config import DataConfig
    from mambavo.train.data import WindowSampler, make_validation_sequences
    from mambavo.train.trainer import load_model, validate

    model = load_model(path)
    if obs_noise > 0:   # the training-time observation noise (the nets have no dropout)
        model.obs_noise_px = float(obs_noise)
        model.train()
    data = DataConfig(width=width, height=height, frames=33, train_sequences=2,
                      val_sequences=2, val_frames=33)
    sampler = WindowSampler(data, seed=1000)      # sequences of seeds 1000, 1001
    m_err, n_match, e0, e1, wts, pnp = [], [], [], [], [], []
    with torch.no_grad():
        for k in range(windows):
            win = sampler.sample(10_000 + k)
            out = model.run(win, seed=k)
            m = out.matcher.matches
            W = win.size
            b = torch.arange(W - 1)[:, None].expand_as(m.mask)
            gt, ok = correspondence_at(win.corr_coords, win.corr_valid, b, m.p_r.float())
            sel = ok & m.mask
            m_err.append((m.p_t.double() - gt.double()).norm(dim=-1)[sel].numpy())
            n_match.append(m.mask.sum(1).float().mean().item())
            bh = torch.arange(W - 1)[:, None].expand(-1, out.host_px.shape[0])
            g2, ok2 = correspondence_at(win.corr_coords, win.corr_valid, bh,
                                        out.host_px[None].expand(W - 1, -1, -1))
            a = (out.p_init.double() - g2.double()).norm(dim=-1)
            c = (out.refined.double() - g2.double()).norm(dim=-1)
            s2 = ok2 & out.edge_mask & (a <= 32)
            e0.append(a[s2].numpy())
            e1.append(c[s2].numpy())
            wts.append(out.weights[s2].double().numpy().ravel())
            pnp.append(out.pnp_ok.float().mean().item())
    me = np.concatenate(m_err) if m_err else np.zeros(0)
    a, c = np.concatenate(e0), np.concatenate(e1)
    model.obs_noise_px = 0.0
    v = (validate(model, make_validation_sequences(data, 0), data.window, data.depth_noise)
         if with_ate else {"ate": float("nan"), "ate_init": float("nan")})
    return {"checkpoint": str(path), "resolution": f"{width}x{height}", "windows": windows,
            "obs_noise_px": obs_noise,
            "matches_per_pair": float(np.mean(n_match)),
            "match_err_mean": float(me.mean()) if len(me) else float("nan"),
            "match_err_median": float(np.median(me)) if len(me) else float("nan"),
            "match_within_1px": float((me <= 1).mean()) if len(me) else float("nan"),
            "match_within_3px": float((me <= 3).mean()) if len(me) else float("nan"),
            "epe_before_mean": float(a.mean()), "epe_after_mean": float(c.mean()),
            "epe_before_median": float(np.median(a)), "epe_after_median": float(np.median(c)),
            "edges": int(len(a)), "w_mean": float(np.concatenate(wts).mean()),
            "pnp_ok": float(np.mean(pnp)), "val_ate": v["ate"], "val_ate_init": v["ate_init"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--windows", type=int, default=16)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--obs-noise", type=float, default=0.0,
                   help="σ (px) of noise put on the observations before the GMM")
    p.add_argument("--no-ate", action="store_true", help="skip the validation ATE")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    rows = [evaluate(c, args.width, args.height, args.windows, args.obs_noise,
                     not args.no_ate) for c in args.checkpoints]
    keys = [k for k in rows[0] if k not in ("checkpoint",)]
    print("| " + " | ".join(["metric"] + [Path(r["checkpoint"]).name for r in rows]) + " |")
    print("|---|" + "---|" * len(rows))
    for k in keys:
        cells = [f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k]) for r in rows]
        print(f"| {k} | " + " | ".join(cells) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
