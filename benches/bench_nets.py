"""Parameters, MACs and CPU milliseconds per frame of the networks for each preset.

    .venv/bin/python benches/bench_nets.py [--presets default paper] [--repeats 5]
        [--threads 2] [--size HxW] [--json] [--check-cuda]

One "frame" is what the tracker runs per new frame t against its reference keyframe r
(whose backbone features are cached): the backbone on frame t, the coarse attention,
coarse matching, fine refinement, the spread top-k, the context encoder on frame t, the
fusion (eq. 4) — that is GIM without PnP — and one GMM step over the k points of a window
of W + 1 frames. The image pair is a smooth random image and a shifted noisy copy; the
coarse threshold is set to 0, so every mutual nearest neighbour is refined (speed does not
depend on content otherwise; the fine stage's cost grows with the number of matches).

MACs are FlopCounterMode's count (matrix products, convolutions, attention) / 2, plus,
for the GMM, the selective scan's elementwise work (not seen by FlopCounterMode), counted
here as 4 multiply-adds per (position, channel, state) and block.

``--check-cuda`` (only where CUDA is present) compares the torch scan with the
``mamba_ssm`` kernel on the same GMM weights and times GIM and GMM on the GPU.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from dataclasses import replace
from typing import Dict, List

import torch
from torch.utils.flop_counter import FlopCounterMode

from mambavo.nets import get_config, make_gim, make_gmm
from mambavo.nets.config import NetConfig


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def count_macs(fn) -> int:
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return counter.get_total_flops() // 2


def scan_macs(cfg: NetConfig, points: int) -> int:
    g = cfg.gmm
    length = g.window + 2
    return 4 * g.blocks * points * length * g.expand * g.dim * g.d_state


def timed(fn, repeats: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3


def bench_preset(name: str, repeats: int, size=None, device="cpu") -> Dict[str, object]:
    cfg = get_config(name)
    h, w = size or cfg.image_size
    # worst case for the fine stage: keep every mutual nearest neighbour
    cfg = replace(cfg, matcher=replace(cfg.matcher, threshold=0.0))
    gim = make_gim(cfg, seed=0).eval().to(device)
    gmm = make_gmm(cfg, seed=0).eval().to(device)
    g = torch.Generator().manual_seed(0)
    # a smooth random image and a shifted, noisy copy of it, so that most cells find a
    # mutual match even with untrained weights (the fine stage's cost grows with them)
    base = torch.rand(1, 3, h // 4, w // 4, generator=g)
    img_r = torch.nn.functional.interpolate(base, size=(h, w), mode="bilinear",
                                            align_corners=False)
    img_t = (torch.roll(img_r, shifts=(3, 5), dims=(2, 3))
             + 0.02 * torch.randn(1, 3, h, w, generator=g)).clamp(0, 1)
    img_r, img_t = img_r.to(device), img_t.to(device)
    k, d, win = cfg.k, cfg.token_dim, cfg.gmm.window
    H = torch.randn(1, k, d, generator=g).to(device)
    M = torch.randn(1, k, win, d, generator=g).to(device)
    with torch.no_grad():
        feats_r = gim.matcher.extract(img_r)

        def run_gim():
            return gim(img_r, img_t, feats_r=feats_r)

        out = run_gim()
        F = out.F

        def run_gmm():
            return gmm(F, H, M, point_mask=out.matches.mask)

        def sync(fn):
            def inner():
                r = fn()
                if device != "cpu":
                    torch.cuda.synchronize()
                return r
            return inner

        macs_gim = count_macs(run_gim)
        macs_ctx = count_macs(lambda: gim.context(img_t))
        macs_gmm = count_macs(run_gmm) + scan_macs(cfg, k)
        t_gim = timed(sync(run_gim), repeats)
        t_ctx = timed(sync(lambda: gim.context(img_t)), repeats)
        t_gmm = timed(sync(run_gmm), repeats)
    return {
        "preset": name, "image": f"{h}x{w}", "k": k, "W": win, "D": d,
        "coarse_matches": int(out.all_matches.mask.sum()),
        "params": {"context": n_params(gim.context), "matcher": n_params(gim.matcher),
                   "fusion": n_params(gim.fusion), "gmm": n_params(gmm),
                   "total": n_params(gim) + n_params(gmm)},
        "gmacs": {"gim": macs_gim / 1e9, "context": macs_ctx / 1e9, "gmm": macs_gmm / 1e9,
                  "total": (macs_gim + macs_gmm) / 1e9},
        "ms": {"gim": t_gim, "context": t_ctx, "gmm": t_gmm, "total": t_gim + t_gmm},
    }


def check_cuda(presets: List[str], repeats: int) -> None:
    from mambavo.nets.mamba import mamba_ssm_available

    if not torch.cuda.is_available():
        print("--check-cuda: no CUDA device; nothing checked")
        return
    print(f"CUDA: {torch.cuda.get_device_name(0)}; mamba_ssm usable: {mamba_ssm_available()}")
    for name in presets:
        cfg = get_config(name)
        gmm = make_gmm(cfg, seed=0).eval().cuda()
        g = torch.Generator().manual_seed(1)
        k, d, win = cfg.k, cfg.token_dim, cfg.gmm.window
        F = torch.randn(2, k, d, generator=g).cuda()
        H = torch.randn(2, k, d, generator=g).cuda()
        M = torch.randn(2, k, win, d, generator=g).cuda()
        edge = (torch.rand(2, k, win + 1, generator=g) > 0.2).cuda()
        with torch.no_grad():
            ref = gmm(F, H, M, edge_mask=edge, scan_mode="sequential")
            fast = gmm(F, H, M, edge_mask=edge, scan_mode="chunked")
            print(f"  {name}: torch chunked vs sequential max |Δ| "
                  f"{(fast.tokens - ref.tokens).abs().max().item():.2e}")
            if mamba_ssm_available():
                ker = gmm(F, H, M, edge_mask=edge, scan_mode="cuda")
                print(f"  {name}: mamba_ssm vs torch sequential max |Δ| tokens "
                      f"{(ker.tokens - ref.tokens).abs().max().item():.2e}, Δp "
                      f"{(ker.delta - ref.delta).abs().max().item():.2e}")
        r = bench_preset(name, repeats, device="cuda")
        print(f"  {name}: GPU ms/frame GIM {r['ms']['gim']:.2f}, GMM {r['ms']['gmm']:.2f}, "
              f"total {r['ms']['total']:.2f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["default", "paper"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--size", default=None, help="HxW for every preset (default: nominal)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--check-cuda", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    size = tuple(int(v) for v in args.size.lower().split("x")) if args.size else None
    if args.check_cuda:
        check_cuda(args.presets, args.repeats)
        return 0
    rows = [bench_preset(p, args.repeats, size) for p in args.presets]
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    cpu = platform.processor() or platform.machine()
    print(f"torch {torch.__version__}, {args.threads} threads, {cpu}")
    print("| preset | image | k, W, D | params GIM (ctx / matcher / fusion) | params GMM "
          "| GMACs GIM (ctx) | GMACs GMM | CPU ms GIM (ctx) | CPU ms GMM | CPU ms / frame |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        p, m, t = r["params"], r["gmacs"], r["ms"]
        gim_p = p["context"] + p["matcher"] + p["fusion"]
        print(f"| {r['preset']} | {r['image']} | {r['k']}, {r['W']}, {r['D']} "
              f"| {gim_p / 1e6:.2f} M ({p['context'] / 1e6:.2f} / {p['matcher'] / 1e6:.2f} / "
              f"{p['fusion'] / 1e6:.3f}) | {p['gmm'] / 1e6:.2f} M "
              f"| {m['gim']:.2f} ({m['context']:.2f}) | {m['gmm']:.3f} "
              f"| {t['gim']:.0f} ({t['context']:.0f}) | {t['gmm']:.0f} | {t['total']:.0f} |")
    print("coarse matches refined per frame (threshold 0): "
          + ", ".join(f"{r['preset']} {r['coarse_matches']}" for r in rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
