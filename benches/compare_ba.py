"""Side-by-side bundle adjustment: mambavo (Rust) vs Ceres (through pycolmap) vs pure torch.

    .venv/bin/python benches/compare_ba.py [--repeats 5] [--global-repeats 3] [--aux-repeats 3]
                                          [--no-threads2] [--no-bal] [--problems NAME ...]

Solves identical, seeded synthetic problems (`mambavo.solvers.problems`) with

* **mambavo** — `mambavo.solvers.bundle_adjust` (LM + Schur complement in Rust), one rayon
  thread (``RAYON_NUM_THREADS=1`` is set before mambavo is imported); a persistent child
  process with ``RAYON_NUM_THREADS=2`` serves the 2-thread rows, interleaved with the rest;
* **Ceres 2.2 through pycolmap 4.2** — ``pycolmap.create_default_ceres_bundle_adjuster`` on a
  ``pycolmap.Reconstruction`` built from the same arrays: 3-D world points, one PINHOLE
  camera with constant intrinsics, the first ``n_fixed`` poses constant (the same gauge as
  ours), trivial loss, one thread, DENSE_SCHUR for the windows and SPARSE_SCHUR for the
  global problem;
* **torch** — a vectorised float64 CPU Levenberg–Marquardt written below from
  ``mambavo.geometry`` (analytic Jacobians) with a Schur complement on 3×3 point blocks, and,
  for the native inverse-depth windows, ``mambavo.ba.gauss_newton_step`` (1×1 blocks). It
  follows the Rust solver's documented LM schedule (damping λ·diag(H) + 1e-9, λ/3 on an
  accepted step, λ·10 on a rejected one, every linear solve counts as an iteration), so on
  well-posed problems its iterations and costs are the Rust solver's and the timing
  difference is the implementation (on chaotic ones rounding can send them apart).

Windows are anchored inverse depth; for Ceres (3-D points only) each window is converted to
world points X = T_hw⁻¹ (b/ρ) and the host-frame observation (the host pixel) becomes an
ordinary observation. mambavo is run on exactly that world-point problem (the rows that the
ratios refer to) and, separately, on its native inverse-depth problem.

All costs in the table are recomputed here from each solver's returned state in one
convention, ½ Σ_edges ‖π(T, X) − target‖² with unit weights, over the edges whose point is
more than 1e-3 in front of the observing camera (mambavo masks z ≤ 1e-3; COLMAP's cost
zeroes the residual of a point with z ≤ 0). Only the raw generator windows have such edges.

Stopping: every solver starts from the same damping λ0 (Ceres: initial_trust_region_radius
= 1/λ0; 1e-4, both libraries' default, for the comparison, and 1 for Ceres and mambavo to
show the sensitivity) and stops when an accepted step lowers the cost by less than 1e-10 relative (Ceres'
function_tolerance has the same definition; its gradient and parameter tolerances are
switched off), at most 200 iterations. The table says whether the final costs then agree.
Results go to benches/results/compare_ba.{md,json}.
"""

from __future__ import annotations

import argparse
import gc
import inspect
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

# Thread limits must be in the environment before numpy/torch/mambavo are imported.
_THREADS = "1"
for _i, _a in enumerate(sys.argv):
    if _a == "--threads" and _i + 1 < len(sys.argv):
        _THREADS = sys.argv[_i + 1]
os.environ["RAYON_NUM_THREADS"] = _THREADS
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import numpy as np  # noqa: E402


def _import_core(retries: int = 10, wait_s: float = 60.0):
    """The extension may be mid-rebuild by someone else: wait and retry."""
    for attempt in range(retries):
        try:
            from mambavo import _core  # noqa: F401

            return _core
        except ImportError as exc:  # pragma: no cover - depends on the machine
            print(f"import mambavo._core failed ({exc}); retry {attempt + 1}/{retries} in {wait_s:.0f} s",
                  file=sys.stderr, flush=True)
            time.sleep(wait_s)
    raise SystemExit("mambavo._core could not be imported")


_core = _import_core()
_CORE_MTIME = os.stat(_core.__file__).st_mtime  # which build this process loaded

import torch  # noqa: E402

from mambavo.ba import WindowLinearization, gauss_newton_step  # noqa: E402
from mambavo.geometry import (  # noqa: E402
    project_inverse_depth,
    project_points,
    se3_act,
    se3_compose,
    se3_exp,
)
from mambavo.solvers import bundle_adjust  # noqa: E402
from mambavo.solvers.problems import IMAGE_SIZE, global_problem, window_problem  # noqa: E402

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parent
BAL_FILE = ROOT.parent.parent / "shared" / "data" / "solvers" / "bal" / "problem-49-7776-pre.txt"
FTOL = 1e-10
MAX_IT = 200
# λ0 of the comparison rows: both libraries' default (bundle_adjust's initial_lambda 1e-4,
# pycolmap's initial_trust_region_radius 1e4). The λ0 = 1 rows (Ceres and mambavo) show how
# much the outcome of these strongly perturbed windows depends on it.
LAMBDA_MAIN = 1e-4
LAMBDA_ALT = 1.0
MIN_DEPTH = 1e-3  # bundle_adjust's default masking depth


# ----------------------------------------------------------------------------------------
# Problems
# ----------------------------------------------------------------------------------------


def visible_cull(gt, start):
    """Keep the edges whose ground-truth projection is in the image at depth > 0.5 m
    (the visibility rule of `global_problem`), for both ground truth and start."""
    k = gt.intrinsics[0]
    h = gt.point_hosts[gt.edge_points]
    pix, z = _core.project_inverse_depth(gt.poses_cw[h], gt.poses_cw[gt.edge_frames], k, k,
                                         gt.host_pixels[gt.edge_points],
                                         gt.inverse_depth[gt.edge_points])[:2]
    w, hgt = IMAGE_SIZE
    vis = (z > 0.5) & (pix[:, 0] > 0) & (pix[:, 0] < w) & (pix[:, 1] > 0) & (pix[:, 1] < hgt)

    def cut(p):
        return replace(p, edge_points=p.edge_points[vis], edge_frames=p.edge_frames[vis],
                       targets=p.targets[vis], weights=p.weights[vis])

    return cut(gt), cut(start), int((~vis).sum())


def window_to_world(p) -> dict:
    """Inverse-depth window -> world-point problem (host observation added as an edge)."""
    k = p.intrinsics[0]
    m = len(p.inverse_depth)
    b = np.stack([(p.host_pixels[:, 0] - k[2]) / k[0], (p.host_pixels[:, 1] - k[3]) / k[1],
                  np.ones(m)], 1)
    X = _core.se3_act(_core.se3_inverse(p.poses_cw[p.point_hosts]), b / p.inverse_depth[:, None])
    pts = np.concatenate([p.edge_points, np.arange(m)])
    frames = np.concatenate([p.edge_frames, p.point_hosts])
    targets = np.concatenate([p.targets, p.host_pixels])
    order = np.lexsort((frames, pts))
    return dict(poses_cw=p.poses_cw.copy(), intrinsics=p.intrinsics, edge_points=pts[order],
                edge_frames=frames[order], targets=np.ascontiguousarray(targets[order]),
                weights=np.ones((len(pts), 2)), n_fixed=p.n_fixed, points=X)


def drop_short_tracks(kw: dict, min_obs: int = 2):
    """Ceres/pycolmap refuses points with one observation: remove them for every solver."""
    cnt = np.bincount(kw["edge_points"], minlength=len(kw["points"]))
    keep = cnt >= min_obs
    new_id = np.cumsum(keep) - 1
    ke = keep[kw["edge_points"]]
    out = dict(kw)
    out["points"] = kw["points"][keep]
    out["edge_points"] = new_id[kw["edge_points"][ke]]
    for key in ("edge_frames", "targets", "weights"):
        out[key] = np.ascontiguousarray(kw[key][ke])
    return out, int((~keep).sum()), int((~ke).sum())


def perturbation(gt_poses, start_poses, n_fixed):
    """Camera-centre displacement (m) and rotation angle (deg) of the free start poses."""
    def centre(p):
        return _core.se3_inverse(p)[:, :3]

    dc = np.linalg.norm(centre(start_poses) - centre(gt_poses), axis=1)[n_fixed:]
    d = _core.se3_log(_core.se3_compose(start_poses, _core.se3_inverse(gt_poses)))[n_fixed:]
    ang = np.degrees(np.linalg.norm(d[:, 3:], axis=1))
    return dict(centre_m_mean=float(dc.mean()), centre_m_min=float(dc.min()), centre_m_max=float(dc.max()),
                rot_deg_mean=float(ang.mean()), rot_deg_min=float(ang.min()), rot_deg_max=float(ang.max()))


def _costs(pix, targets, front, between):
    r2 = ((pix - targets) ** 2).sum(1)
    return dict(cost=0.5 * float(r2[front].sum()), masked=int((~front).sum()), between=int(between.sum()),
                cost_all_edges=0.5 * float(r2.sum()))


def cost_world(kw, poses, points):
    """½ Σ‖r‖² (unit weights) over the edges whose point is more than MIN_DEPTH in front of
    the camera: mambavo masks z ≤ 1e-3, COLMAP's reprojection cost zeroes the residual of a
    point with z ≤ 0; ``between`` counts the edges with 0 < z ≤ 1e-3, where the two differ."""
    k = kw["intrinsics"][0]
    pix, z = _core.project_points(np.ascontiguousarray(poses[kw["edge_frames"]]), k,
                                  np.ascontiguousarray(points[kw["edge_points"]]))[:2]
    return _costs(pix, kw["targets"], z > MIN_DEPTH, (z > 0) & (z <= MIN_DEPTH))


def cost_inv(p, poses, inv):
    k = p.intrinsics[0]
    h = p.point_hosts[p.edge_points]
    rho = inv[p.edge_points]
    pix, z = _core.project_inverse_depth(np.ascontiguousarray(poses[h]),
                                         np.ascontiguousarray(poses[p.edge_frames]), k, k,
                                         p.host_pixels[p.edge_points], rho)[:2]
    ok = (rho > 0) & (h != p.edge_frames)
    return _costs(pix, p.targets, ok & (z > MIN_DEPTH), ok & (z > 0) & (z <= MIN_DEPTH))


def make_problems():
    probs = []
    has_visible = "visible_only" in inspect.signature(window_problem).parameters
    for label, args, kwargs in (("W10", (10, 96), dict(noise_px=1.0)), ("W22", (22, 96), {})):
        gt, st = window_problem(*args, **kwargs)  # exactly the call of the brief
        if has_visible:  # the generator keeps only visible edges by default
            probs.append(dict(name=label, kind="window", gt=gt, start=st, culled=0,
                              variant="generator default (visible_only=True)"))
            gt, st = window_problem(*args, visible_only=False, **kwargs)
            probs.append(dict(name=f"{label} all edges", kind="window", gt=gt, start=st, culled=0,
                              variant="visible_only=False: every observation, behind the camera included"))
        else:  # older generator: every observation; cull here with the same visibility rule
            probs.append(dict(name=f"{label} all edges", kind="window", gt=gt, start=st, culled=0,
                              variant="generator default (every observation)"))
            g2, s2, n_cut = visible_cull(gt, st)
            probs.append(dict(name=label, kind="window", gt=g2, start=s2, culled=n_cut,
                              variant="culled here to the visible edges"))
    for p in probs:
        p["world"] = window_to_world(p["start"])
        p["world_gt"] = window_to_world(p["gt"])
    gt, st = global_problem(200, 20000)
    w, n_pts, n_edges = drop_short_tracks(st.kwargs())
    wg, _, _ = drop_short_tracks(gt.kwargs())
    probs.append(dict(name="G200", kind="global", gt=gt, start=st, world=w, world_gt=wg,
                      dropped_points=n_pts, dropped_edges=n_edges))
    for p in probs:
        st, gt = p["start"], p["gt"]
        w = p["world"]
        info = dict(variant=p.get("variant", "global_problem(200, 20000)"), poses=len(w["poses_cw"]),
                    fixed=w["n_fixed"], points=len(w["points"]), edges_world=len(w["targets"]))
        info.update(perturbation(gt.poses_cw, st.poses_cw, st.n_fixed))
        if p["kind"] == "window":
            info["edges_inverse_depth"] = len(st.targets)
            rel = st.inverse_depth / gt.inverse_depth - 1.0
            info["depth_rel_std"] = float(rel.std())
            info["gt_cost_inverse_depth"] = cost_inv(gt, gt.poses_cw, gt.inverse_depth)["cost"]
            k = gt.intrinsics[0]
            h = gt.point_hosts[gt.edge_points]
            pix, z = _core.project_inverse_depth(gt.poses_cw[h], gt.poses_cw[gt.edge_frames], k, k,
                                                 gt.host_pixels[gt.edge_points],
                                                 gt.inverse_depth[gt.edge_points])[:2]
            info["gt_edges_behind_camera"] = int((z <= 0).sum())
            info["gt_edges_depth_below_0.5m"] = int((z < 0.5).sum())
            wdt, hgt = IMAGE_SIZE
            inimg = (pix[:, 0] > 0) & (pix[:, 0] < wdt) & (pix[:, 1] > 0) & (pix[:, 1] < hgt)
            info["gt_edges_outside_image"] = int((~inimg).sum())
            info["edges_culled"] = p["culled"]
        else:
            info["dropped_points_track_lt2"] = p["dropped_points"]
            info["dropped_edges"] = p["dropped_edges"]
            p3 = w["points"] - p["world_gt"]["points"]
            info["point_noise_m_std"] = float(p3.std())
        info["gt_cost_world"] = cost_world(p["world_gt"], p["world_gt"]["poses_cw"], p["world_gt"]["points"])["cost"]
        p["info"] = info
    return probs


# ----------------------------------------------------------------------------------------
# Solvers
# ----------------------------------------------------------------------------------------


def _pair(c0, c1):
    return dict(initial=c0["cost"], final=c1["cost"], masked_initial=c0["masked"], masked=c1["masked"],
                between=c1["between"], initial_all_edges=c0["cost_all_edges"], final_all_edges=c1["cost_all_edges"])


def run_mambavo_world(kw, lam):
    t0, p0 = time.perf_counter(), time.process_time()
    r = bundle_adjust(**kw, max_iterations=MAX_IT, initial_lambda=lam, function_tolerance=FTOL)
    dt, cpu = time.perf_counter() - t0, time.process_time() - p0
    return dict(time=dt, cpu=cpu, iterations=r.iterations, **_pair(cost_world(kw, kw["poses_cw"], kw["points"]),
                                                                 cost_world(kw, r.poses_cw, r.points)),
                own_initial=r.initial_cost, own_final=r.final_cost, status=r.status,
                own_masked=int((~r.active).sum()))


def run_mambavo_inv(p, lam):
    t0, p0 = time.perf_counter(), time.process_time()
    r = bundle_adjust(**p.kwargs(), max_iterations=MAX_IT, initial_lambda=lam, function_tolerance=FTOL)
    dt, cpu = time.perf_counter() - t0, time.process_time() - p0
    return dict(time=dt, cpu=cpu, iterations=r.iterations, **_pair(cost_inv(p, p.poses_cw, p.inverse_depth),
                                                                 cost_inv(p, r.poses_cw, r.inverse_depth)),
                own_initial=r.initial_cost, own_final=r.final_cost, status=r.status,
                own_masked=int((~r.active).sum()))


class CeresBA:
    """pycolmap Reconstruction of a world-point problem; each run solves a fresh copy."""

    def __init__(self, kw, solver: str):
        import pycolmap
        from pycolmap._core.pyceres import LinearSolverType

        self.pycolmap = pycolmap
        self.kw = kw
        self.solver = getattr(LinearSolverType, solver)
        k = kw["intrinsics"]
        assert np.allclose(k, k[0]), "one shared PINHOLE camera"
        rec = pycolmap.Reconstruction()
        cam = pycolmap.Camera(model="PINHOLE", width=IMAGE_SIZE[0], height=IMAGE_SIZE[1],
                              params=list(map(float, k[0])), camera_id=1)
        rec.add_camera_with_trivial_rig(cam)
        ef, ep = kw["edge_frames"], kw["edge_points"]
        self.n = len(kw["poses_cw"])
        slot = np.zeros(len(ef), dtype=np.int64)
        for i in range(self.n):
            sel = np.nonzero(ef == i)[0]
            slot[sel] = np.arange(len(sel))
            im = pycolmap.Image(name=f"{i:04d}", keypoints=np.ascontiguousarray(kw["targets"][sel]),
                                camera_id=1, image_id=i + 1)
            T = kw["poses_cw"][i]
            rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(T[3:7]), T[:3]))
        order = np.argsort(ep, kind="stable")
        bounds = np.searchsorted(ep[order], np.arange(len(kw["points"]) + 1))
        ids = []
        for j, X in enumerate(kw["points"]):
            tr = pycolmap.Track()
            for e in order[bounds[j]:bounds[j + 1]]:
                tr.add_element(int(ef[e]) + 1, int(slot[e]))
            ids.append(rec.add_point3D(X, tr))
        self.ids = ids
        self.base = rec

    def options(self, lam):
        o = self.pycolmap.BundleAdjustmentOptions()
        o.refine_focal_length = False
        o.refine_principal_point = False
        o.refine_extra_params = False
        o.refine_sensor_from_rig = False
        o.print_summary = False
        o.ceres.auto_select_solver_type = False
        so = o.ceres.solver_options
        so.linear_solver_type = self.solver
        so.num_threads = 1
        so.function_tolerance = FTOL
        so.gradient_tolerance = 0.0
        so.parameter_tolerance = 0.0
        so.max_num_iterations = MAX_IT
        so.initial_trust_region_radius = 1.0 / lam
        return o

    def config(self):
        cfg = self.pycolmap.BundleAdjustmentConfig()
        for i in range(self.n):
            cfg.add_image(i + 1)
        for i in range(self.kw["n_fixed"]):
            cfg.set_constant_rig_from_world_pose(i + 1)  # the gauge: same fixed poses as ours
        cfg.set_constant_cam_intrinsics(1)
        return cfg

    def run(self, lam):
        rec = self.pycolmap.Reconstruction(self.base)  # fresh copy, not timed
        opts, cfg = self.options(lam), self.config()
        t0, p0 = time.perf_counter(), time.process_time()
        adjuster = self.pycolmap.create_default_ceres_bundle_adjuster(opts, cfg, rec)
        t1 = time.perf_counter()
        summary = adjuster.solve()
        t2, p2 = time.perf_counter(), time.process_time()
        cs = summary.ceres_summary
        poses = np.zeros((self.n, 7))
        for i in range(self.n):
            T = rec.image(i + 1).cam_from_world()
            poses[i, :3] = T.translation
            poses[i, 3:] = T.rotation.quat
        pts = np.array([rec.point3D(pid).xyz for pid in self.ids])
        costs = _pair(cost_world(self.kw, self.kw["poses_cw"], self.kw["points"]), cost_world(self.kw, poses, pts))
        n_free = self.n - self.kw["n_fixed"]
        expected = 6 * n_free + 3 * len(self.ids)
        return dict(time=t2 - t0, cpu=p2 - p0, setup_time=t1 - t0, solve_time=t2 - t1,
                    ceres_total_time=cs.total_time_in_seconds,
                    iterations=cs.num_successful_steps + cs.num_unsuccessful_steps,
                    successful=cs.num_successful_steps, **costs,
                    own_initial=cs.initial_cost, own_final=cs.final_cost,
                    status=str(cs.termination_type).split(".")[-1], message=cs.message,
                    threads_used=cs.num_threads_used,
                    linear_solver=str(cs.linear_solver_type_used).split(".")[-1],
                    sparse_library=str(cs.sparse_linear_algebra_library_type).split(".")[-1],
                    effective_parameters=cs.num_effective_parameters_reduced,
                    expected_parameters=expected, residuals=cs.num_residuals)


# --- pure torch LM -------------------------------------------------------------------------

ABS_DAMP = 1e-9


def lm_loop(linearize, step, apply, state, lam, max_it=MAX_IT, ftol=FTOL, step_tol=1e-12):
    """The Rust solver's LM schedule (rust/ba/mod.rs), step for step."""
    lin = linearize(state)
    cost = lin["cost"]
    initial = cost
    it, status = 0, "max_iterations"
    while it < max_it:
        it += 1
        sol = step(lin, lam)
        if sol is None:
            lam = max(lam * 10.0, 1e-6)
            if lam > 1e12:
                status = "no_progress"
                break
            continue
        dpose, dpoint = sol
        step2 = float((dpose * dpose).sum() + (dpoint * dpoint).sum())
        cand = apply(state, dpose, dpoint)
        clin = linearize(cand)
        new = clin["cost"]
        if np.isfinite(new) and new <= cost:
            decrease = cost - new
            state, lin = cand, clin
            lam = max(lam / 3.0, 1e-12)
            converged = decrease <= ftol * cost or step2 ** 0.5 <= step_tol
            cost = new
            if converged:
                status = "converged"
                break
        else:
            lam = max(lam * 10.0, 1e-6)
            if lam > 1e12:
                status = "no_progress"
                break
    return state, initial, cost, it, status


class TorchWorldLM:
    """World-point LM in torch: Jacobians from mambavo.geometry.project_points, 3×3 point
    blocks eliminated by Schur; reduced system dense (windows: E as one dense matrix, a
    GEMM) or assembled per point track in padded batches (global problem)."""

    def __init__(self, kw, dense_limit=3e7, chunk=1024):
        t = torch.from_numpy
        self.ef = t(kw["edge_frames"]).long()
        self.ep = t(kw["edge_points"]).long()
        self.tg = t(kw["targets"]).double()
        self.K = t(kw["intrinsics"][0]).double()
        self.n, self.m, self.nf0 = len(kw["poses_cw"]), len(kw["points"]), kw["n_fixed"]
        self.nf = self.n - self.nf0
        self.slot = self.ef - self.nf0
        self.free = self.slot >= 0
        self.slot_f, self.ep_f = self.slot[self.free], self.ep[self.free]
        self.dense = self.nf * self.m * 18 <= dense_limit
        self.chunk = chunk
        if not self.dense:  # padded tracks: (M, L) edge ids, -1 = none
            order = torch.argsort(self.ep, stable=True)
            cnt = torch.bincount(self.ep, minlength=self.m)
            start = torch.cumsum(cnt, 0) - cnt
            L = int(cnt.max())
            pos = torch.arange(len(self.ep)) - start[self.ep[order]]
            pad = torch.full((self.m, L), -1, dtype=torch.long)
            pad[self.ep[order], pos] = order
            # Constant per-track structure: edge ids (padding -> edge 0 with a zero weight) and
            # the S block of every (edge, edge) pair of a track; pairs with a padded or fixed
            # edge go to a dummy block nf².
            ok = (pad >= 0) & self.free[pad.clamp(min=0)]
            s_ = self.slot[pad.clamp(min=0)]
            key = s_[:, :, None] * self.nf + s_[:, None, :]
            key = torch.where(ok[:, :, None] & ok[:, None, :], key, torch.full_like(key, self.nf * self.nf))
            self.pad_idx, self.pad_ok, self.pad_key, self.L = pad.clamp(min=0), ok.double(), key, L
        self.state0 = (t(kw["poses_cw"]).double(), t(kw["points"]).double())

    def linearize(self, state):
        poses, X = state
        Te, Xe = poses[self.ef], X[self.ep]
        z = se3_act(Te, Xe)[:, 2]
        pix, Jp, Jx = project_points(Te, self.K, Xe, jacobians=True)
        r = pix - self.tg
        act = (z > MIN_DEPTH) & torch.isfinite(pix).all(-1)
        a = act.double()
        r = torch.where(act[:, None], r, torch.zeros_like(r))
        Jp = Jp * a[:, None, None]
        Jx = Jx * a[:, None, None]
        JpT, JxT = Jp.transpose(1, 2), Jx.transpose(1, 2)
        B = torch.zeros(self.nf, 6, 6, dtype=torch.float64).index_add_(0, self.slot_f, (JpT @ Jp)[self.free])
        gp = torch.zeros(self.nf, 6, dtype=torch.float64).index_add_(0, self.slot_f, (JpT @ r[..., None])[self.free, :, 0])
        C = torch.zeros(self.m, 3, 3, dtype=torch.float64).index_add_(0, self.ep, JxT @ Jx)
        gx = torch.zeros(self.m, 3, dtype=torch.float64).index_add_(0, self.ep, (JxT @ r[..., None])[..., 0])
        W = JpT @ Jx  # (E, 6, 3)
        return dict(cost=0.5 * float((r * r).sum()), B=B, gp=gp, C=C, gx=gx, W=W)

    def step(self, lin, lam):
        nf, m = self.nf, self.m
        B, C = lin["B"], lin["C"]
        Bd = B + torch.diag_embed(lam * torch.diagonal(B, dim1=1, dim2=2) + ABS_DAMP)
        Cd = C + torch.diag_embed(lam * torch.diagonal(C, dim1=1, dim2=2) + ABS_DAMP)
        Ci = torch.linalg.inv(Cd)
        W, gp, gx = lin["W"], lin["gp"], lin["gx"]
        Wf = W[self.free]
        if self.dense:
            E4 = torch.zeros(nf, m, 6, 3, dtype=torch.float64)
            E4.index_put_((self.slot_f, self.ep_f), Wf, accumulate=True)
            ECi = torch.einsum("fmak,mkl->fmal", E4, Ci)
            Ef = E4.permute(0, 2, 1, 3).reshape(6 * nf, 3 * m)
            ECf = ECi.permute(0, 2, 1, 3).reshape(6 * nf, 3 * m)
            S = torch.block_diag(*Bd.unbind(0)) - ECf @ Ef.T
            v = gp.reshape(-1) - ECf @ gx.reshape(-1)
        else:
            Sf = torch.zeros(nf * nf + 1, 6, 6, dtype=torch.float64)
            ar = torch.arange(nf)
            Sf[ar * nf + ar] = Bd
            L = self.L
            for c0 in range(0, m, self.chunk):
                c1 = min(c0 + self.chunk, m)
                Wc = W[self.pad_idx[c0:c1]] * self.pad_ok[c0:c1, :, None, None]  # (c, L, 6, 3)
                G = (Wc.reshape(c1 - c0, L * 6, 3) @ Ci[c0:c1])  # (c, 6L, 3)
                blk = torch.bmm(G, Wc.reshape(c1 - c0, L * 6, 3).transpose(1, 2))  # (c, 6L, 6L)
                blk = blk.view(c1 - c0, L, 6, L, 6).permute(0, 1, 3, 2, 4).reshape(-1, 6, 6)
                Sf.index_add_(0, self.pad_key[c0:c1].reshape(-1), blk, alpha=-1.0)
            S = Sf[:-1].view(nf, nf, 6, 6).permute(0, 2, 1, 3).reshape(6 * nf, 6 * nf)
            y = (Ci @ gx[..., None])[..., 0]
            v = (gp - torch.zeros(nf, 6, dtype=torch.float64).index_add_(
                0, self.slot_f, (Wf @ y[self.ep_f][..., None])[..., 0])).reshape(-1)
        Lc, info = torch.linalg.cholesky_ex(S)
        if int(info) != 0:
            return None
        dpose = torch.cholesky_solve(-v[:, None], Lc)[:, 0].view(nf, 6)
        back = torch.zeros(m, 3, dtype=torch.float64).index_add_(
            0, self.ep_f, (Wf.transpose(1, 2) @ dpose[self.slot_f][..., None])[..., 0])
        dpoint = -(Ci @ (gx + back)[..., None])[..., 0]
        return dpose, dpoint

    def apply(self, state, dpose, dpoint):
        poses, X = state
        new = torch.cat([poses[: self.nf0], se3_compose(se3_exp(dpose), poses[self.nf0:])], 0)
        return new, X + dpoint

    def solve(self, lam):
        state, c0, c1, it, status = lm_loop(self.linearize, self.step, self.apply, self.state0, lam)
        return state, c0, c1, it, status


class TorchInverseDepthLM:
    """Inverse-depth window LM in torch: Jacobians from project_inverse_depth, the step from
    mambavo.ba.gauss_newton_step (dense Schur on 1×1 point blocks)."""

    def __init__(self, p):
        t = torch.from_numpy
        self.ef = t(p.edge_frames).long()
        self.ep = t(p.edge_points).long()
        self.hosts = t(p.point_hosts).long()
        self.eh = self.hosts[self.ep]
        self.tg = t(p.targets).double()
        self.wt = t(p.weights).double()
        self.uv = t(p.host_pixels).double()[self.ep]
        self.K = t(p.intrinsics[0]).double()
        self.n, self.m, self.nf0 = len(p.poses_cw), len(p.inverse_depth), p.n_fixed
        self.state0 = (t(p.poses_cw).double(), t(p.inverse_depth).double())

    def linearize(self, state):
        poses, rho = state
        re = rho[self.ep]
        pix, depth, Jh, Jt, Jr = project_inverse_depth(poses[self.eh], poses[self.ef], self.K, self.K,
                                                       self.uv, re, jacobians=True)
        act = (self.eh != self.ef) & (re > 0) & (depth > MIN_DEPTH) & torch.isfinite(pix).all(-1)
        r = torch.where(act[:, None], pix - self.tg, torch.zeros_like(pix))
        lin = WindowLinearization(d_host=Jh, d_target=Jt, d_point=Jr, residual=r, robust_mask=act.double())
        return dict(cost=0.5 * float((r * r).sum()), lin=lin)

    def step(self, lin, lam):
        try:
            return gauss_newton_step(lin["lin"], self.tg, self.tg, self.wt, self.eh, self.ef, self.ep,
                                     self.n, self.m, self.nf0, lam)
        except RuntimeError:  # singular reduced system
            return None

    def apply(self, state, dpose, dpoint):
        poses, rho = state
        new = torch.cat([poses[: self.nf0], se3_compose(se3_exp(dpose), poses[self.nf0:])], 0)
        return new, rho + dpoint

    def solve(self, lam):
        return lm_loop(self.linearize, self.step, self.apply, self.state0, lam)


def run_torch_world(kw, lam):
    t0, p0 = time.perf_counter(), time.process_time()
    with torch.no_grad():
        solver = TorchWorldLM(kw)
        (poses, X), c0_own, c1_own, it, status = solver.solve(lam)
    dt, cpu = time.perf_counter() - t0, time.process_time() - p0
    costs = _pair(cost_world(kw, kw["poses_cw"], kw["points"]), cost_world(kw, poses.numpy(), X.numpy()))
    return dict(time=dt, cpu=cpu, iterations=it, **costs, own_initial=c0_own,
                own_final=c1_own, status=status, schur="dense E" if solver.dense else "padded tracks")


def run_torch_inv(p, lam):
    t0, p0 = time.perf_counter(), time.process_time()
    with torch.no_grad():
        solver = TorchInverseDepthLM(p)
        (poses, rho), c0_own, c1_own, it, status = solver.solve(lam)
    dt, cpu = time.perf_counter() - t0, time.process_time() - p0
    costs = _pair(cost_inv(p, p.poses_cw, p.inverse_depth), cost_inv(p, poses.numpy(), rho.numpy()))
    return dict(time=dt, cpu=cpu, iterations=it, **costs, own_initial=c0_own,
                own_final=c1_own, status=status)


# ----------------------------------------------------------------------------------------
# Runs
# ----------------------------------------------------------------------------------------


def without_gc(fn):
    """Runs fn with Python's cyclic garbage collector off, as `timeit` does: otherwise a
    collection of the interpreter's (torch-sized) heap lands in whichever solve happens to
    allocate the triggering object. (No collection right before the call either: walking
    that heap evicts the caches, measured +0.4 ms on the 3 ms W10 solve.)"""
    gc.disable()
    try:
        return fn()
    finally:
        gc.enable()


def measure(cases, repeats, warmup):
    """cases: list of (key, fn). Interleaved repetitions (the machine is shared); the median
    time is kept, the other fields come from the last run and are checked to repeat."""
    runs = {k: [] for k, _ in cases}
    for rep in range(warmup + repeats):
        for key, fn in cases:
            out = without_gc(fn)
            if rep >= warmup:
                runs[key].append(out)
    res = {}
    for key, outs in runs.items():
        r = dict(outs[-1])
        times = [o["time"] for o in outs]
        r["time"] = statistics.median(times)
        r["time_min"] = min(times)
        r["times"] = times
        r["repeatable"] = all(o["iterations"] == r["iterations"] and o["final"] == r["final"] for o in outs)
        for extra in ("cpu", "setup_time", "solve_time", "ceres_total_time"):
            if extra in r:
                r[extra] = statistics.median(o[extra] for o in outs)
        res[key] = r
    return res


def mambavo_cases(p, lams, worker=None):
    cases = []
    for lam in lams:
        cases.append((("mambavo", "3-D points", lam, 1), lambda lam=lam: run_mambavo_world(p["world"], lam)))
        if p["kind"] == "window":
            cases.append((("mambavo", "inverse depth", lam, 1), lambda lam=lam: run_mambavo_inv(p["start"], lam)))
    if worker is not None:  # 2 threads, λ0 of the comparison only
        cases.append((("mambavo", "3-D points", LAMBDA_MAIN, 2),
                      lambda: worker(p["name"], "3-D points", LAMBDA_MAIN)))
        if p["kind"] == "window":
            cases.append((("mambavo", "inverse depth", LAMBDA_MAIN, 2),
                          lambda: worker(p["name"], "inverse depth", LAMBDA_MAIN)))
    return cases


def worker_main(args):
    """Serves mambavo solves for the parent, one JSON line per request, so that runs with
    another RAYON_NUM_THREADS interleave with the parent's runs (the machine is shared)."""
    probs = {p["name"]: p for p in make_problems()}
    print("READY", flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        p = probs[req["problem"]]
        if req["model"] == "3-D points":
            out = without_gc(lambda: run_mambavo_world(p["world"], req["lam"]))
        else:
            out = without_gc(lambda: run_mambavo_inv(p["start"], req["lam"]))
        print(json.dumps(out), flush=True)


class Worker:
    """The parent's side of `worker_main`."""

    def __init__(self, threads: str):
        self.proc = subprocess.Popen([sys.executable, __file__, "--worker", "--threads", threads],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if line.strip() != "READY":
            raise RuntimeError(f"worker failed to start: {line!r}")

    def __call__(self, problem, model, lam):
        self.proc.stdin.write(json.dumps(dict(problem=problem, model=model, lam=lam)) + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def close(self):
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


def bal_reference():
    """Ceres on Ladybug-49 with BAL's own camera (f, k1, k2 refined), for orientation only."""
    import pycolmap
    from pycolmap._core.pyceres import LinearSolverType

    if not BAL_FILE.exists():
        return dict(skipped=f"{BAL_FILE} not found")
    tok = BAL_FILE.read_text().split()
    nc, npt, no = int(tok[0]), int(tok[1]), int(tok[2])
    obs = np.array(tok[3:3 + 4 * no], dtype=float).reshape(no, 4)
    off = 3 + 4 * no
    cams = np.array(tok[off:off + 9 * nc], dtype=float).reshape(nc, 9)
    pts = np.array(tok[off + 9 * nc:off + 9 * nc + 3 * npt], dtype=float).reshape(npt, 3)
    ci, pi = obs[:, 0].astype(int), obs[:, 1].astype(int)
    # BAL: P = R(ω) X + t, p = −P/P_z, observation = f (1 + k1 r² + k2 r⁴) p. With the camera
    # frame flipped by F = diag(1, −1, −1) this is COLMAP's RADIAL model (f, 0, 0, k1, k2) on
    # the observation (u, −v): the same residuals up to sign, hence the same cost.
    F = np.diag([1.0, -1.0, -1.0])
    rec = pycolmap.Reconstruction()
    slot = np.zeros(no, dtype=np.int64)
    for c in range(nc):
        w = cams[c, :3]
        th = np.linalg.norm(w)
        Kx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        R = np.eye(3) if th < 1e-12 else (np.eye(3) + np.sin(th) / th * Kx + (1 - np.cos(th)) / th ** 2 * Kx @ Kx)
        cam = pycolmap.Camera(model="RADIAL", width=1000, height=1000,
                              params=[cams[c, 6], 0.0, 0.0, cams[c, 7], cams[c, 8]], camera_id=c + 1)
        rec.add_camera_with_trivial_rig(cam)
        sel = np.nonzero(ci == c)[0]
        slot[sel] = np.arange(len(sel))
        kp = np.stack([obs[sel, 2], -obs[sel, 3]], 1)
        im = pycolmap.Image(name=f"{c:04d}", keypoints=np.ascontiguousarray(kp), camera_id=c + 1, image_id=c + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(F @ R), F @ cams[c, 3:6]))
    order = np.argsort(pi, kind="stable")
    bounds = np.searchsorted(pi[order], np.arange(npt + 1))
    for j in range(npt):
        tr = pycolmap.Track()
        for e in order[bounds[j]:bounds[j + 1]]:
            tr.add_element(int(ci[e]) + 1, int(slot[e]))
        rec.add_point3D(pts[j], tr)
    o = pycolmap.BundleAdjustmentOptions()
    o.refine_focal_length = True
    o.refine_extra_params = True
    o.refine_principal_point = False
    o.refine_sensor_from_rig = False
    o.print_summary = False
    o.ceres.auto_select_solver_type = False
    so = o.ceres.solver_options
    so.linear_solver_type = LinearSolverType.DENSE_SCHUR
    so.num_threads = 1
    # Ceres' own default tolerances (pycolmap's, function_tolerance 0 and gradient_tolerance
    # 1e-4, run this problem to the 100-iteration cap).
    so.function_tolerance, so.gradient_tolerance, so.parameter_tolerance = 1e-6, 1e-10, 1e-8
    cfg = pycolmap.BundleAdjustmentConfig()
    for c in range(nc):
        cfg.add_image(c + 1)
    t0 = time.perf_counter()
    s = pycolmap.create_default_ceres_bundle_adjuster(o, cfg, rec).solve().ceres_summary
    dt = time.perf_counter() - t0
    return dict(cameras=nc, points=npt, observations=no, time=dt, iterations=s.num_successful_steps + s.num_unsuccessful_steps,
                initial_cost=s.initial_cost, final_cost=s.final_cost, termination=str(s.termination_type).split(".")[-1],
                threads=s.num_threads_used)


# ----------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------


def fmt_cost(c):
    return f"{c:.10g}" if c < 1e7 else f"{c:.4e}"


def table(rows):
    head = ("| problem | solver | points | λ0 | threads | time (ms) | CPU (ms) | iterations | ms / iteration | "
            "initial cost | final cost | final vs Ceres (rel.) | time ratio vs mambavo | CPU ratio | "
            "fastest run (ms) | ratio of fastest runs | status |")
    lines = [head, "|" + "---|" * 17]
    for r in rows:
        rel = "" if r.get("rel_ceres") is None else f"{r['rel_ceres']:+.1e}"
        ratio = "" if r.get("ratio") is None else f"{r['ratio']:.2f}×"
        cpu_ratio = "" if r.get("cpu_ratio") is None else f"{r['cpu_ratio']:.2f}×"
        ratio_min = "" if r.get("ratio_min") is None else f"{r['ratio_min']:.2f}×"
        status = r["status"]
        if r.get("masked"):
            status += f"; {r['masked']} edge(s) masked (z ≤ 1e-3) at the end"
            if r.get("between"):
                status += f", {r['between']} of them with 0 < z ≤ 1e-3"
        if not r.get("repeatable", True):
            status += "; runs differ"
        lines.append(
            f"| {r['problem']} | {r['solver']} | {r['model']} | {r['lam']:g} | {r['threads']} | "
            f"{1e3 * r['time']:.1f} | {1e3 * r['cpu']:.1f} | {r['iterations']} | "
            f"{1e3 * r['time'] / max(r['iterations'], 1):.2f} | "
            f"{fmt_cost(r['initial'])} | {fmt_cost(r['final'])} | {rel} | {ratio} | {cpu_ratio} | "
            f"{1e3 * r['time_min']:.1f} | {ratio_min} | {status} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per case of W22 (median)")
    ap.add_argument("--w10-repeats", type=int, default=21,
                    help="timed runs per case of W10 (median; a few ms each, so more runs against the noise)")
    ap.add_argument("--global-repeats", type=int, default=3, help="timed runs per global case (median)")
    ap.add_argument("--aux-repeats", type=int, default=3,
                    help="timed runs per case of the supplementary 'all edges' windows (median)")
    ap.add_argument("--threads", default="1", help="RAYON_NUM_THREADS for mambavo (read at start-up)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--no-threads2", action="store_true", help="skip the 2-thread mambavo process")
    ap.add_argument("--no-bal", action="store_true", help="skip the Ceres timing on Ladybug-49")
    ap.add_argument("--problems", nargs="*", help="subset, e.g. W10 'W22 all edges' G200")
    ap.add_argument("--out", default=str(ROOT / "results" / "compare_ba"), help="output path stem")
    args = ap.parse_args()
    if args.worker:
        return worker_main(args)

    import pycolmap

    t_start = time.perf_counter()
    load0 = os.getloadavg()
    probs = make_problems()
    worker = None if args.no_threads2 else Worker("2")
    rows, infos = [], {}
    for p in probs:
        if args.problems and p["name"] not in args.problems:
            continue
        win = p["kind"] == "window"
        print(f"== {p['name']}: {p['info']}", flush=True)
        infos[p["name"]] = p["info"]
        ceres = CeresBA(p["world"], "DENSE_SCHUR" if win else "SPARSE_SCHUR")
        cases = [(("Ceres", "3-D points", lam, 1), lambda lam=lam: ceres.run(lam)) for lam in (LAMBDA_MAIN, LAMBDA_ALT)]
        cases += mambavo_cases(p, [LAMBDA_MAIN, LAMBDA_ALT], worker)
        cases.append((("torch", "3-D points", LAMBDA_MAIN, 1),
                      lambda: run_torch_world(p["world"], LAMBDA_MAIN)))
        if win:
            cases.append((("torch", "inverse depth", LAMBDA_MAIN, 1),
                          lambda: run_torch_inv(p["start"], LAMBDA_MAIN)))
        # One warm-up run for the 10-frame windows only (tens of ms); the larger solves take
        # ≥ 0.3 s and are timed from their first run.
        reps = (args.global_repeats if not win else args.aux_repeats if "all edges" in p["name"]
                else args.w10_repeats if p["name"] == "W10" else args.repeats)
        res = measure(cases, reps, 1 if p["name"].startswith("W10") else 0)
        for (solver, model, lam, threads), r in res.items():
            rows.append(dict(problem=p["name"], solver=solver, model=model, lam=lam, threads=threads, **r))
            print(f"   {solver:8s} {model:14s} λ0={lam:g} threads={threads}: {1e3 * r['time']:.1f} ms "
                  f"(CPU {1e3 * r['cpu']:.1f} ms), {r['iterations']} it, "
                  f"cost {r['initial']:.6g} -> {r['final']:.12g} ({r['status']})", flush=True)

    if worker is not None:
        worker.close()

    # Ratios and the equal-cost check, within one problem and one λ0.
    for r in rows:
        ref = [q for q in rows if q["problem"] == r["problem"] and q["solver"] == "mambavo" and q["threads"] == 1
               and q["model"] == r["model"] and q["lam"] == r["lam"]]
        if r["solver"] == "Ceres" or r["threads"] != 1 or r["solver"] == "torch":
            if r["solver"] == "Ceres":  # Ceres is compared with mambavo on the same 3-D problem
                ref = [q for q in rows if q["problem"] == r["problem"] and q["solver"] == "mambavo"
                       and q["threads"] == 1 and q["model"] == "3-D points" and q["lam"] == r["lam"]]
            r["ratio"] = r["time"] / ref[0]["time"] if ref else None
            r["ratio_min"] = r["time_min"] / ref[0]["time_min"] if ref else None
            r["cpu_ratio"] = r["cpu"] / ref[0]["cpu"] if ref else None
        ce = [q for q in rows if q["problem"] == r["problem"] and q["solver"] == "Ceres" and q["lam"] == r["lam"]]
        if not ce:
            ce = [q for q in rows if q["problem"] == r["problem"] and q["solver"] == "Ceres"]
        r["rel_ceres"] = (r["final"] - ce[0]["final"]) / ce[0]["final"] if ce else None
        r["ceres_lam_compared"] = ce[0]["lam"] if ce else None

    order = {"Ceres": 0, "mambavo": 1, "torch": 2}
    names = [p["name"] for p in probs]
    rows.sort(key=lambda r: (names.index(r["problem"]), r["lam"] != LAMBDA_MAIN, r["model"] != "3-D points",
                             order[r["solver"]], r["threads"]))

    bal = None if args.no_bal else bal_reference()
    load1 = os.getloadavg()
    elapsed = time.perf_counter() - t_start

    core_file = Path(_core.__file__)
    core_built = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(_CORE_MTIME))
    md = ["# Bundle adjustment side by side (`benches/compare_ba.py`)", "",
          f"Machine: {platform.processor() or platform.machine()} ({os.cpu_count()} cores, shared), "
          f"load average {load0[0]:.2f} at start and {load1[0]:.2f} at the end; Python {platform.python_version()}, "
          f"numpy {np.__version__}, torch {torch.__version__} (1 thread), pycolmap {pycolmap.__version__} "
          f"(Ceres {pycolmap.__ceres_version__}); mambavo extension `{core_file.name}` modified {core_built} "
          f"(loaded at start-up). Total run {elapsed:.0f} s.", "",
          "Time = wall clock of one solve, median of "
          f"{args.w10_repeats} runs (W10, after one warm-up), {args.repeats} (W22), {args.aux_repeats} (the supplementary 'all edges' "
          f"windows) or {args.global_repeats} (G200), runs interleaved, Python's garbage collector off during each run "
          "(as `timeit` does). "
          "Ceres' time includes building its problem (`create_default_ceres_bundle_adjuster`) and the solve. "
          "Costs: ½ Σ‖r‖², unit weights, over the edges with the point > 1e-3 in front of the camera "
          "(mambavo masks z ≤ 1e-3, COLMAP zeroes residuals at z ≤ 0; the status column counts the masked edges), "
          "recomputed from each solver's output. CPU = process CPU time of the solve (all threads). "
          "2-thread rows: a persistent child process (RAYON_NUM_THREADS=2), interleaved with the other runs. "
          "Stopping: relative cost decrease < 1e-10 on an accepted step for all solvers (Ceres' gradient and parameter "
          "tolerances off), at most 200 iterations; λ0 as shown (Ceres: initial_trust_region_radius = 1/λ0). "
          "The comparison rows use λ0 = 1e-4, both libraries' default; the λ0 = 1 rows show the sensitivity to it. 'time ratio vs mambavo' = this row's time / mambavo's "
          "(1 thread, same problem, same point model — Ceres against mambavo on 3-D points — and same λ0). "
          "'ratio of fastest runs' = the same with each row's fastest run, the least disturbed by the other "
          "tenants of the machine (timeit's advice).", "",
          table(rows), ""]
    md.append("Ceres checks (from its summaries): " + "; ".join(
        f"{r['problem']} λ0={r['lam']:g}: {r['linear_solver']} ({r['sparse_library']}), {r['threads_used']} thread, "
        f"effective parameters {r['effective_parameters']} (expected 6·free poses + 3·points = {r['expected_parameters']}), "
        f"Ceres' own final cost {r['own_final']:.10g}, setup {1e3 * r['setup_time']:.1f} ms + solve {1e3 * r['solve_time']:.1f} ms"
        for r in rows if r["solver"] == "Ceres") + ".")
    md.append("")
    md.append("## Problems\n")
    md.append("`W10` = `window_problem(10, 96, noise_px=1.0)`, `W22` = `window_problem(22, 96)` (seed 0, defaults: "
              "pose noise σ = 7 cm per axis on the translation and 0.025 rad per axis on the rotation of the tangent, "
              "left-applied to the free poses; 10 % Gaussian inverse-depth noise; 1 px pixel noise): only the edges "
              "visible at the ground truth (depth > 0.5 m, inside the 640×480 image). 'all edges' = every point "
              "observed by every other frame, including projections far outside the image and, for W22, behind the "
              "camera. In the 3-D versions the host observation (the host pixel) is one more edge per point. "
              "`G200` = `global_problem(200, 20000)` (seed 0) without its points seen by one frame only (pycolmap "
              "refuses 1-observation tracks). Measured perturbation of the start: camera-centre displacement and "
              "rotation angle of the free poses, mean (min–max).\n")
    for name, info in infos.items():
        md.append(f"- **{name}**: centre displacement {100 * info['centre_m_mean']:.1f} cm "
                  f"({100 * info['centre_m_min']:.1f}–{100 * info['centre_m_max']:.1f}), rotation "
                  f"{info['rot_deg_mean']:.2f}° ({info['rot_deg_min']:.2f}–{info['rot_deg_max']:.2f})"
                  + (f", inverse-depth noise {100 * info['depth_rel_std']:.1f} % (std)" if "depth_rel_std" in info else
                     f", point noise {100 * info['point_noise_m_std']:.1f} cm per axis (std)"))
    md.append("")
    md.append("All fields:\n")
    for name, info in infos.items():
        md.append(f"- **{name}**: " + ", ".join(f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}"
                                                  for k, v in info.items()))
    md.append("")
    md.append("## Ladybug-49 (BAL)\n")
    md.append("mambavo's solver has pinhole intrinsics only (no radial distortion, no focal-length "
              "refinement), so it cannot solve BAL's camera model (f, k1, k2 per camera, p = −P/P_z); it is not run "
              "on BAL.")
    if bal:
        md.append(f"For reference, Ceres through pycolmap (RADIAL camera ≡ BAL's model, f/k1/k2 refined, no pose "
                  f"fixed, DENSE_SCHUR, one thread, Ceres' default tolerances: function 1e-6, gradient 1e-10, "
                  f"parameter 1e-8; costs are Ceres' ½ Σ r²): {json.dumps(bal)}")
    text = "\n".join(md) + "\n"
    print()
    print(text)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text(text)
    out.with_suffix(".json").write_text(json.dumps(dict(rows=rows, problems=infos, bal=bal, load=[load0, load1],
                                                        elapsed_s=elapsed), indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
