"""The whole matcher path can learn: overfit one small batch of synthetic pairs with known
dense correspondences until its matches are sub-pixel.

Not the training run (its own issue): a tiny matcher, two 96×128 pairs from
mambavo.data.synthetic, a few hundred Adam steps on the LoFTR-style losses of
mambavo.nets.losses (coarse focal loss + fine stage-1 cross-entropy + stage-2 L2). Then,
in eval mode, the predicted matches (mutual nearest neighbours above the threshold,
refined to sub-pixel) are compared with the ground truth at their reference pixels.
"""

import time

import numpy as np
import torch

from mambavo.data.synthetic import make_sequence
from mambavo.nets.config import MatcherConfig
from mambavo.nets.losses import (build_targets, coarse_accuracy, correspondence_tensors,
                                 match_errors, matcher_loss)
from mambavo.nets.matcher import SemiDenseMatcher

STEPS = 180
PAIRS = [(4, "boxes"), (6, "room")]  # (seed, scene): textured views
GAP = 6                              # frames apart (slow motion: about 5-15 px of flow)


def synthetic_batch():
    ims0, ims1, corrs = [], [], []
    for seed, scene in PAIRS:
        seq = make_sequence(seed=seed, num_frames=GAP + 1, width=128, height=96,
                            motion="slow", scene=scene)
        ims0.append(seq[0].image)
        ims1.append(seq[GAP].image)
        corrs.append(seq.correspondences(0, GAP))

    def to_tensor(ims):
        return torch.as_tensor(np.stack(ims)).permute(0, 3, 1, 2).float() / 255.0

    coords, valid = correspondence_tensors(corrs)
    return to_tensor(ims0), to_tensor(ims1), coords, valid


def test_matcher_overfits_a_small_batch_to_subpixel_error():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny ops: one thread is fastest and robust to a busy machine
    try:
        torch.manual_seed(0)
        x0, x1, coords, valid = synthetic_batch()
        targets = build_targets(coords, valid)
        n_cells = int((targets.coarse_j >= 0).sum())
        assert n_cells > 250  # most of the 2 x 192 cells have a partner

        cfg = MatcherConfig(dims=(16, 24, 32), blocks=(1, 1, 1), heads=2, layers=1, agg=2)
        net = SemiDenseMatcher(cfg)
        opt = torch.optim.Adam(net.parameters(), lr=5e-3)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=5e-3, total_steps=STEPS,
                                                    pct_start=0.1)
        t0 = time.perf_counter()
        first = None
        for _ in range(STEPS):
            out = net(x0, x1, targets=targets)
            loss, parts = matcher_loss(out, targets)
            first = first if first is not None else parts
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        train_s = time.perf_counter() - t0

        net.eval()
        with torch.no_grad():
            out = net(x0, x1)
        err, ok = match_errors(out.matches, coords, valid)
        e = err[ok]
        n_matches = int(out.matches.mask.sum())
        msg = (f"{STEPS} steps in {train_s:.0f} s; losses {first} -> {parts}; "
               f"{n_matches} matches ({int(ok.sum())} with ground truth) for {n_cells} cells; "
               f"error mean {e.mean():.3f} median {e.median():.3f} max {e.max():.2f} px")
        print(msg)
        assert parts["coarse"] < 0.2 * first["coarse"], msg
        assert parts["fine2"] < first["fine2"], msg
        assert n_matches >= 0.85 * n_cells, msg
        assert int(ok.sum()) >= 0.95 * n_matches, msg
        assert coarse_accuracy(out, targets) >= 0.98, msg
        assert e.mean().item() < 1.0, msg           # the criterion: sub-pixel on the batch
        assert e.median().item() < 0.5, msg
        assert (e < 1.0).float().mean().item() > 0.9, msg
    finally:
        torch.set_num_threads(threads)
