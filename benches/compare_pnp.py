"""Side-by-side: mambavo's PnP-RANSAC and two-view solver against PoseLib and OpenCV.

Identical synthetic problems for every method (640×480 pinhole, fx = fy = 500; points at
depths 2–8 seen at uniform pixels; 1 px Gaussian noise; outliers replaced by uniform
pixels; fixed seeds), N = 100 / 200 / 1000 and 30 / 50 / 70 % outliers. Every method runs on
one thread, interleaved problem by problem so that machine load hits all alike, and the
ratios come from this one run.

Reported per configuration and method: µs per call (per problem the fastest of ``--reps``
interleaved runs, then the mean over the problems), success rate, median rotation
error (degrees), median translation error (camera centre in scene units for PnP, direction
in degrees for the relative pose), and inlier recall (share of the true inliers returned as
inliers). Success: rotation error < 1° and camera-centre error < 0.1 (PnP); rotation
error < 2° and translation-direction error < 10° (relative pose).

Methods (same inlier threshold for all: 4 px reprojection for PnP, 2 px epipolar for the
relative pose; confidence 0.9999):
* mambavo ``pnp_ransac`` (P3P, LO-RANSAC, LM refinement) and ``relative_pose`` (5-point
  essential matrix *and* homography RANSAC, model selection, triangulation and verdict);
* PoseLib ``estimate_absolute_pose`` / ``estimate_relative_pose`` with its defaults
  (``min_iterations`` = 1000, ``dyn_num_trials_mult`` = 3) and "matched"
  (``min_iterations`` = 0, ``dyn_num_trials_mult`` = 1: the stopping rule mambavo uses);
* OpenCV ``solvePnPRansac`` (P3P, AP3P, SQPnP; ``iterationsCount`` = 10000) followed by
  ``solvePnPRefineLM`` on the inliers, and ``findEssentialMat`` (RANSAC) + ``recoverPose``.

Usage: ``python benches/compare_pnp.py [--trials 40] [--only pnp|relative] [--markdown]``.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
import poselib

from mambavo.solvers import pnp_ransac, relative_pose

cv2.setNumThreads(1)

FX = FY = 500.0
CX, CY = 320.0, 240.0
W, H = 640.0, 480.0
KVEC = np.array([FX, FY, CX, CY])
KMAT = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1.0]])
CAMERA = {"model": "PINHOLE", "width": int(W), "height": int(H), "params": [FX, FY, CX, CY]}
PNP_THRESHOLD = 4.0
EPI_THRESHOLD = 2.0
CONFIDENCE = 0.9999


def rotvec(w):
    return cv2.Rodrigues(np.asarray(w, dtype=np.float64))[0]


def quat_matrix(q):
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_err_deg(a, b):
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))))


def bearing(uv):
    return np.column_stack([(uv[:, 0] - CX) / FX, (uv[:, 1] - CY) / FY, np.ones(len(uv))])


def project(p):
    return np.column_stack([FX * p[:, 0] / p[:, 2] + CX, FY * p[:, 1] / p[:, 2] + CY])


def pnp_problem(rng, n, outliers):
    r = rotvec(rng.uniform(-1.0, 1.0, 3))
    t = rng.uniform(-1, 1, 3)
    uv = rng.uniform([0, 0], [W, H], (n, 2))
    pc = bearing(uv) * rng.uniform(2, 8, (n, 1))
    world = np.ascontiguousarray((pc - t) @ r)
    pix = uv + rng.normal(size=(n, 2))
    inl = rng.permutation(n) >= int(round(outliers * n))
    pix[~inl] = rng.uniform([0, 0], [W, H], ((~inl).sum(), 2))
    return r, t, world, np.ascontiguousarray(pix), inl


def two_view_problem(rng, n, outliers):
    r = rotvec(rng.uniform([-0.15, -0.25, -0.1], [0.15, 0.25, 0.1]))
    d = rng.uniform([-1, -0.5, -0.5], [1, 0.5, 0.5])
    t = 0.5 * d / np.linalg.norm(d)
    uv1, uv2 = np.zeros((0, 2)), np.zeros((0, 2))
    while len(uv1) < n:
        uv = rng.uniform([0, 0], [W, H], (2 * n, 2))
        p2 = (bearing(uv) * rng.uniform(2, 8, (2 * n, 1))) @ r.T + t
        q = project(p2)
        keep = (p2[:, 2] > 0.1) & (q[:, 0] >= 0) & (q[:, 0] < W) & (q[:, 1] >= 0) & (q[:, 1] < H)
        uv1, uv2 = np.vstack([uv1, uv[keep]]), np.vstack([uv2, q[keep]])
    uv1, uv2 = uv1[:n] + rng.normal(size=(n, 2)), uv2[:n] + rng.normal(size=(n, 2))
    inl = rng.permutation(n) >= int(round(outliers * n))
    uv2[~inl] = rng.uniform([0, 0], [W, H], ((~inl).sum(), 2))
    return r, t, np.ascontiguousarray(uv1), np.ascontiguousarray(uv2), inl


# ---------------------------------------------------------------- PnP methods: -> (R, t, inlier mask) | None


def m_mambavo(world, pix):
    res = pnp_ransac(world, pix, KVEC, PNP_THRESHOLD, confidence=CONFIDENCE)
    if not res.success:
        return None
    return quat_matrix(res.pose_cw[3:]), res.pose_cw[:3], res.inliers


def m_poselib(options):
    def run(world, pix):
        pose, info = poselib.estimate_absolute_pose(pix, world, CAMERA, options, {})
        return pose.R, pose.t, np.asarray(info["inliers"], dtype=bool)

    return run


def m_opencv(flag):
    def run(world, pix):
        ok, rvec, tvec, idx = cv2.solvePnPRansac(
            world, pix, KMAT, None, iterationsCount=10000, reprojectionError=PNP_THRESHOLD,
            confidence=CONFIDENCE, flags=flag,
        )
        if not ok or idx is None or len(idx) < 4:
            return None
        idx = idx.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(world[idx], pix[idx], KMAT, None, rvec, tvec)
        mask = np.zeros(len(world), dtype=bool)
        mask[idx] = True
        return rotvec(rvec.ravel()), tvec.ravel(), mask

    return run


POSELIB_DEFAULT = {"max_reproj_error": PNP_THRESHOLD, "success_prob": CONFIDENCE}
POSELIB_MATCHED = {**POSELIB_DEFAULT, "min_iterations": 0, "dyn_num_trials_mult": 1.0}
PNP_METHODS = {
    "mambavo": m_mambavo,
    "PoseLib default": m_poselib(POSELIB_DEFAULT),
    "PoseLib matched": m_poselib(POSELIB_MATCHED),
    "OpenCV P3P+LM": m_opencv(cv2.SOLVEPNP_P3P),
    "OpenCV AP3P+LM": m_opencv(cv2.SOLVEPNP_AP3P),
    "OpenCV SQPnP+LM": m_opencv(cv2.SOLVEPNP_SQPNP),
}


# ---------------------------------------------------------------- relative-pose methods


def r_mambavo(uv1, uv2):
    res = relative_pose(uv1, uv2, KVEC, threshold_px=EPI_THRESHOLD, confidence=CONFIDENCE)
    if not res.success:
        return None
    return quat_matrix(res.pose_21[3:]), res.pose_21[:3], res.inliers


def r_poselib(options):
    def run(uv1, uv2):
        pose, info = poselib.estimate_relative_pose(uv1, uv2, CAMERA, CAMERA, options, {})
        return pose.R, pose.t, np.asarray(info["inliers"], dtype=bool)

    return run


def r_opencv(uv1, uv2):
    e, mask = cv2.findEssentialMat(uv1, uv2, KMAT, method=cv2.RANSAC, prob=CONFIDENCE, threshold=EPI_THRESHOLD)
    if e is None or e.shape[0] < 3:
        return None
    _, r, t, mask = cv2.recoverPose(e[:3], uv1, uv2, KMAT, mask=mask)
    return r, t.ravel(), mask.ravel() > 0


POSELIB_REL_DEFAULT = {"max_epipolar_error": EPI_THRESHOLD, "success_prob": CONFIDENCE}
POSELIB_REL_MATCHED = {**POSELIB_REL_DEFAULT, "min_iterations": 0, "dyn_num_trials_mult": 1.0}
REL_METHODS = {
    "mambavo": r_mambavo,
    "PoseLib default": r_poselib(POSELIB_REL_DEFAULT),
    "PoseLib matched": r_poselib(POSELIB_REL_MATCHED),
    "OpenCV E+recoverPose": r_opencv,
}


def evaluate(kind, methods, trials, seed, reps, configs):
    rows = []
    for n, outliers in configs:
        rng = np.random.default_rng([seed, n, int(outliers * 100)])
        stats = {name: {"t": [], "er": [], "et": [], "ok": 0, "recall": []} for name in methods}
        for _ in range(trials):
            if kind == "pnp":
                r, t, a, b, inl = pnp_problem(rng, n, outliers)
            else:
                r, t, a, b, inl = two_view_problem(rng, n, outliers)
            outs, best = {}, {name: float("inf") for name in methods}
            for _ in range(reps):
                for name, fn in methods.items():
                    t0 = time.perf_counter()
                    outs[name] = fn(a, b)
                    best[name] = min(best[name], time.perf_counter() - t0)
            for name in methods:
                out = outs[name]
                stats[name]["t"].append(best[name])
                s = stats[name]
                if out is None:
                    s["recall"].append(0.0)
                    continue
                re, te, mask = out
                er = rot_err_deg(re, r)
                if kind == "pnp":
                    et = float(np.linalg.norm(-re.T @ te + r.T @ t))
                    ok = er < 1.0 and et < 0.1
                else:
                    c = te @ t / (np.linalg.norm(te) * np.linalg.norm(t) + 1e-300)
                    et = float(np.degrees(np.arccos(np.clip(c, -1, 1))))
                    ok = er < 2.0 and et < 10.0
                s["er"].append(er)
                s["et"].append(et)
                s["ok"] += ok
                s["recall"].append(float((mask & inl).sum() / inl.sum()))
        for name, s in stats.items():
            rows.append(
                dict(
                    n=n,
                    outliers=outliers,
                    method=name,
                    us=1e6 * float(np.mean(s["t"])),
                    success=s["ok"] / trials,
                    rot=float(np.median(s["er"])) if s["er"] else float("nan"),
                    trans=float(np.median(s["et"])) if s["et"] else float("nan"),
                    recall=float(np.mean(s["recall"])),
                )
            )
    return rows


def print_table(kind, rows, markdown):
    unit = "centre err" if kind == "pnp" else "t dir err (°)"
    header = ["N", "outliers", "method", "µs/call", "× mambavo", "success", "rot err (°)", unit, "inlier recall"]
    ref = {(r["n"], r["outliers"]): r["us"] for r in rows if r["method"] == "mambavo"}
    lines = []
    for r in rows:
        ratio = r["us"] / ref[(r["n"], r["outliers"])]
        lines.append(
            [
                str(r["n"]),
                f"{int(r['outliers'] * 100)} %",
                r["method"],
                f"{r['us']:.0f}",
                f"{ratio:.2f}",
                f"{100 * r['success']:.0f} %",
                f"{r['rot']:.3f}",
                f"{r['trans']:.3f}",
                f"{r['recall']:.3f}",
            ]
        )
    if markdown:
        print("| " + " | ".join(header) + " |")
        print("|" + "---|" * len(header))
        for line in lines:
            print("| " + " | ".join(line) + " |")
    else:
        widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(header)]
        print("  ".join(h.rjust(w) for h, w in zip(header, widths)))
        for line in lines:
            print("  ".join(c.rjust(w) for c, w in zip(line, widths)))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=40, help="problems per configuration")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reps", type=int, default=3, help="timed runs per problem and method (the fastest counts)")
    ap.add_argument("--n", type=int, nargs="*", default=[100, 200, 1000])
    ap.add_argument("--outliers", type=float, nargs="*", default=[0.3, 0.5, 0.7])
    ap.add_argument("--only", choices=["pnp", "relative"])
    ap.add_argument("--methods", nargs="*", help="substrings of the method names to run (default: all)")
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args()
    print(f"PoseLib {poselib.__version__}, OpenCV {cv2.__version__}, {args.trials} problems per configuration, one thread")
    configs = [(n, o) for n in args.n for o in args.outliers]

    def pick(methods):
        if not args.methods:
            return methods
        return {k: f for k, f in methods.items() if k == "mambavo" or any(m in k for m in args.methods)}

    if args.only in (None, "pnp"):
        print("\n## PnP-RANSAC (threshold 4 px)\n")
        print_table("pnp", evaluate("pnp", pick(PNP_METHODS), args.trials, args.seed, args.reps, configs), args.markdown)
    if args.only in (None, "relative"):
        print("\n## Relative pose (threshold 2 px)\n")
        print_table("relative", evaluate("relative", pick(REL_METHODS), args.trials, args.seed, args.reps, configs), args.markdown)


if __name__ == "__main__":
    main()
