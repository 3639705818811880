"""Bundle adjustment through the Python API, and the differentiable BA layer's gradients."""

import numpy as np
import pytest
import torch

from mambavo import _core
from mambavo import geometry as geo
from mambavo.ba import DifferentiableBA
from mambavo.solvers import bundle_adjust
from mambavo.solvers.problems import global_problem, window_problem


def pose_error(a, b):
    d = _core.se3_log(_core.se3_compose(a, _core.se3_inverse(b)))
    return np.linalg.norm(d[:, 3:], axis=1).max(), np.linalg.norm(d[:, :3], axis=1).max()


def test_exact_window_is_recovered():
    gt, start = window_problem(8, 48, noise_px=0.0, seed=3)
    r = bundle_adjust(**start.kwargs(), max_iterations=40, function_tolerance=0.0, step_tolerance=1e-14)
    rot, trans = pose_error(r.poses_cw, gt.poses_cw)
    assert rot < 1e-8 and trans < 1e-8
    assert np.abs(r.inverse_depth - gt.inverse_depth).max() < 1e-8
    assert r.final_cost < 1e-12 < r.initial_cost
    assert r.active.all() and r.residuals.shape == (len(gt.targets), 2)


def test_noisy_window_and_outliers_with_huber():
    gt, start = window_problem(10, 48, noise_px=1.0, outlier_ratio=0.2, seed=4)
    plain = bundle_adjust(**start.kwargs(), max_iterations=40)
    robust = bundle_adjust(**start.kwargs(), huber=2.0, max_iterations=40)
    rot, trans = pose_error(robust.poses_cw, gt.poses_cw)
    assert rot < np.radians(0.15) and trans < 0.02
    assert pose_error(plain.poses_cw, gt.poses_cw)[1] > 2 * trans
    # Outlier edges end up down-weighted by the Huber kernel.
    out = gt.extras["outliers"]
    assert np.median(robust.robust_weight[out]) < 0.2 < np.median(robust.robust_weight[~out])


def test_world_points_sparse_solver():
    gt, start = global_problem(30, 1500, noise_px=0.0, seed=5)
    r = bundle_adjust(**start.kwargs(), linear_solver="sparse", max_iterations=40,
                      function_tolerance=0.0, step_tolerance=1e-13)
    rot, trans = pose_error(r.poses_cw, gt.poses_cw)
    assert rot < 1e-8 and trans < 1e-8
    assert np.abs(r.points - gt.points).max() < 1e-7


def test_returned_jacobians_match_finite_differences():
    _, start = window_problem(4, 6, noise_px=0.5, seed=6)
    r = bundle_adjust(**start.kwargs(), max_iterations=0, return_jacobians=True)
    j = r.jacobians
    hosts = start.point_hosts[start.edge_points]
    h = 1e-6

    def pix(poses, inv):
        return _core.project_inverse_depth(poses[hosts], poses[start.edge_frames], start.intrinsics[hosts],
                                           start.intrinsics[start.edge_frames],
                                           start.host_pixels[start.edge_points], inv[start.edge_points])[0]

    base = pix(start.poses_cw, start.inverse_depth)
    assert np.allclose(r.residuals, base - start.targets, atol=1e-12)
    for a in range(6):
        d = np.zeros(6)
        d[a] = h
        for which, jac in [("target", j.d_target), ("host", j.d_host)]:
            plus, minus = start.poses_cw.copy(), start.poses_cw.copy()
            col = np.zeros_like(base)
            for f in range(len(start.poses_cw)):
                plus, minus = start.poses_cw.copy(), start.poses_cw.copy()
                plus[f] = _core.se3_compose(_core.se3_exp(d), plus[f])
                minus[f] = _core.se3_compose(_core.se3_exp(-d), minus[f])
                sel = (start.edge_frames == f) if which == "target" else (hosts == f)
                col[sel] = ((pix(plus, start.inverse_depth) - pix(minus, start.inverse_depth)) / (2 * h))[sel]
            assert np.abs(col - jac[:, :, a]).max() < 1e-5, (which, a)
    for p in range(3):
        plus, minus = start.inverse_depth.copy(), start.inverse_depth.copy()
        plus[p] += h
        minus[p] -= h
        col = (pix(start.poses_cw, plus) - pix(start.poses_cw, minus)) / (2 * h)
        sel = start.edge_points == p
        assert np.abs(col[sel] - j.d_point[sel, :, 0]).max() < 1e-5


def _slid_along(targets, rng, slide_px):
    """Targets moved by ``slide_px`` along a random direction each, and the informations
    that know it: full along the normal n, 1e-6 along the slide t (Ω = n nᵀ + 1e-6 t tᵀ)."""
    ang = rng.uniform(0, np.pi, len(targets))
    t = np.c_[np.cos(ang), np.sin(ang)]
    n = np.c_[-t[:, 1], t[:, 0]]
    eps = 1e-6
    w = np.c_[n[:, 0] ** 2 + eps * t[:, 0] ** 2, n[:, 1] ** 2 + eps * t[:, 1] ** 2]
    w_xy = n[:, 0] * n[:, 1] + eps * t[:, 0] * t[:, 1]
    return targets + slide_px * t, w, w_xy


def test_full_information_ignores_errors_along_its_weak_axis():
    # Each target slid up to 4 px along its own direction (a KLT track sliding along an
    # edge): with the full informations the window is recovered as if the data were exact;
    # with the diagonal part of the same informations it is not.
    gt, start = window_problem(6, 24, noise_px=0.0, seed=11)
    rng = np.random.default_rng(0)
    kw = start.kwargs()
    slide = rng.uniform(-4, 4, (len(kw["targets"]), 1))
    kw["targets"], w, w_xy = _slid_along(kw["targets"], rng, slide)
    full = bundle_adjust(**{**kw, "weights": w}, weights_xy=w_xy, max_iterations=60,
                         function_tolerance=0.0, step_tolerance=1e-14)
    rot, trans = pose_error(full.poses_cw, gt.poses_cw)
    assert rot < 1e-5 and trans < 1e-4, (rot, trans)
    assert np.abs(full.inverse_depth / gt.inverse_depth - 1).max() < 1e-3
    diag = bundle_adjust(**{**kw, "weights": w}, max_iterations=60)
    assert pose_error(diag.poses_cw, gt.poses_cw)[1] > 100 * trans
    # w_xy = 0 is the diagonal information exactly.
    zero = bundle_adjust(**{**kw, "weights": w}, weights_xy=np.zeros(len(w)), max_iterations=60)
    assert np.array_equal(zero.poses_cw, diag.poses_cw)


@pytest.mark.parametrize("w_xy,fragment", [
    (2.0, "positive-definite"),          # w_xy^2 > w_x w_y
    (float("nan"), "weights_xy must be finite"),
    ("short", "weights_xy must have"),
    ("jacobians", "return_jacobians is not available with weights_xy"),
])
def test_full_information_bad_input(w_xy, fragment):
    _, start = window_problem(4, 5, seed=7)
    kw = start.kwargs()
    n = len(kw["targets"])
    xy = np.zeros(n)
    if w_xy == "short":
        xy = xy[:-1]
    elif w_xy == "jacobians":
        kw["return_jacobians"] = True
    else:
        xy[3] = w_xy
    with pytest.raises(ValueError, match=fragment):
        bundle_adjust(**kw, weights_xy=xy)


@pytest.mark.parametrize(
    "change,fragment,exc",
    [
        (dict(targets="nan"), "targets must be finite", ValueError),
        (dict(weights=0.0), "weights must be > 0", ValueError),
        (dict(weights=-1.0), "weights must be > 0", ValueError),
        (dict(edge_frames=99), "edge_frames must hold indices", ValueError),
        (dict(edge_points=-1), "edge_points must hold indices", ValueError),
        (dict(edge_points="short"), "edge_points must have shape", ValueError),
        (dict(edge_points="float"), "edge_points must hold integer", TypeError),
        (dict(n_fixed=99), "n_fixed", ValueError),
        (dict(intrinsics=0.0), "fx", ValueError),
        (dict(host_pixels="short"), "host_pixels must have", ValueError),
        (dict(linear_solver="qr"), "linear_solver", ValueError),
        (dict(chord_threshold=-0.1), "chord_threshold must be finite and >= 0", ValueError),
        (dict(chord_threshold=float("nan")), "chord_threshold must be finite", ValueError),
    ],
)
def test_bad_input(change, fragment, exc):
    _, start = window_problem(4, 5, seed=7)
    kw = start.kwargs()
    key, value = next(iter(change.items()))
    if key == "targets":
        kw["targets"] = kw["targets"].copy()
        kw["targets"][3, 1] = np.nan
    elif key == "weights":
        kw["weights"] = kw["weights"].copy()
        kw["weights"][2, 0] = value
    elif key in ("edge_frames", "edge_points"):
        arr = kw[key].copy()
        if value == "short":
            arr = arr[:-1]
        elif value == "float":
            arr = arr.astype(float)
        else:
            arr[5] = value
        kw[key] = arr
    elif key == "intrinsics":
        kw["intrinsics"] = kw["intrinsics"].copy()
        kw["intrinsics"][1, 0] = value
    elif key == "host_pixels":
        kw["host_pixels"] = kw["host_pixels"][:-1]
    elif key == "linear_solver":
        kw["linear_solver"] = value
    else:
        kw[key] = value
    with pytest.raises(exc, match=fragment):
        bundle_adjust(**kw)


@pytest.mark.parametrize("world", [False, True])
def test_chord_steps_give_the_full_step_optimum(world):
    # The VO window of the benchmarks (10 keyframes x 96 points, 1 px noise), both point
    # models: chord steps near convergence end where full steps do, in as many iterations.
    _, start = window_problem(10, 96, noise_px=1.0)
    kw = start.kwargs()
    if world:  # the same points as 3-D world points (the host observation is dropped)
        fx, fy, cx, cy = start.intrinsics[0]
        uv = start.host_pixels
        bearing = np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy, np.ones(len(uv))], 1)
        X = _core.se3_act(_core.se3_inverse(start.poses_cw[start.point_hosts]),
                          bearing / start.inverse_depth[:, None])
        kw = {k: v for k, v in kw.items() if k not in ("inverse_depth", "point_hosts", "host_pixels")}
        kw["points"] = X
    full = bundle_adjust(**kw, max_iterations=100, chord_threshold=0.0)
    chord = bundle_adjust(**kw, max_iterations=100)
    assert full.chord_steps == 0 and chord.chord_steps >= 1
    assert chord.status == full.status == "converged"
    assert abs(chord.final_cost - full.final_cost) <= 1e-10 * full.final_cost
    rot, trans = pose_error(chord.poses_cw, full.poses_cw)
    assert rot < 1e-6 and trans < 1e-6  # both stop within the 1e-10 cost tolerance
    assert chord.iterations <= full.iterations + 1


def test_both_point_models_is_an_error():
    _, start = window_problem(3, 4, seed=8)
    with pytest.raises(ValueError, match="either"):
        bundle_adjust(**start.kwargs(), points=np.zeros((12, 3)))


def test_depth_prior_keeps_sensor_depths_and_rejects_bad_input():
    gt, start = window_problem(6, 30, noise_px=1.0, seed=12)
    m = len(gt.inverse_depth)
    free = bundle_adjust(**start.kwargs(), max_iterations=30)
    rho0 = gt.inverse_depth.copy()
    rho0[::2] = np.nan  # no measurement there: weight 0, NaN allowed
    w = np.where(np.isfinite(rho0), 1e10, 0.0)
    r = bundle_adjust(**start.kwargs(), max_iterations=30, depth_prior=rho0, depth_prior_weight=w)
    held = np.isfinite(rho0)
    assert np.abs(r.inverse_depth[held] / gt.inverse_depth[held] - 1).max() < 1e-4
    assert np.abs(free.inverse_depth[held] / gt.inverse_depth[held] - 1).max() > 1e-3
    with pytest.raises(ValueError, match="together"):
        bundle_adjust(**start.kwargs(), depth_prior=rho0)
    with pytest.raises(ValueError, match="depth_prior"):
        bundle_adjust(**start.kwargs(), depth_prior=rho0[:-1], depth_prior_weight=w[:-1])
    with pytest.raises(ValueError, match="depth_prior_weight"):
        bundle_adjust(**start.kwargs(), depth_prior=np.ones(m), depth_prior_weight=-np.ones(m))
    with pytest.raises(TypeError, match="depth_prior"):
        bundle_adjust(**start.kwargs(), depth_prior=["a"] * m, depth_prior_weight=np.ones(m))


def test_degenerate_geometry_returns_status_not_nan():
    _, start = window_problem(4, 8, seed=9)
    kw = start.kwargs()
    kw["inverse_depth"] = -kw["inverse_depth"]  # every point behind its host
    r = bundle_adjust(**kw)
    assert r.status == "degenerate" and not r.active.any()
    assert np.isfinite(r.poses_cw).all() and np.isfinite(r.residuals).all()
    # All points at infinity: no depth information, poses stay finite.
    kw = start.kwargs()
    kw["inverse_depth"] = np.full_like(kw["inverse_depth"], 1e-12)
    r = bundle_adjust(**kw)
    assert np.isfinite(r.poses_cw).all() and np.isfinite(r.inverse_depth).all()


# ----------------------------------------------------------------- differentiable layer


def layer_inputs(seed, n=4, per_frame=5, noise=0.5):
    gt, start = window_problem(n, per_frame, noise_px=noise, seed=seed, pose_noise=(0.02, 0.01), depth_noise=0.05)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
    rng = np.random.default_rng(seed)
    weights = rng.uniform(0.5, 2.0, size=start.targets.shape)
    return dict(
        poses_cw=t(start.poses_cw), intrinsics=t(start.intrinsics), inverse_depth=t(start.inverse_depth),
        point_hosts=t(start.point_hosts), host_pixels=t(start.host_pixels), edge_points=t(start.edge_points),
        edge_frames=t(start.edge_frames), targets=t(start.targets), weights=t(weights), n_fixed=2,
    )


def scalar_loss(poses, depth, probe_p, probe_d):
    return (poses * probe_p).sum() + (depth * probe_d).sum()


def test_layer_gradients_equal_finite_differences():
    """With iterations=0 the layer is exactly one GN step: FD must match to 1e-5."""
    inputs = layer_inputs(10)
    layer = DifferentiableBA(iterations=0, damping=1e-4)
    rng = np.random.default_rng(0)
    probe_p = torch.from_numpy(rng.normal(size=inputs["poses_cw"].shape))
    probe_d = torch.from_numpy(rng.normal(size=inputs["inverse_depth"].shape))
    targets = inputs["targets"].clone().requires_grad_(True)
    weights = inputs["weights"].clone().requires_grad_(True)
    out = layer(**{**inputs, "targets": targets, "weights": weights})
    g_t, g_w = torch.autograd.grad(scalar_loss(*out, probe_p, probe_d), [targets, weights])

    def f(tg, wt):
        with torch.no_grad():
            return scalar_loss(*layer(**{**inputs, "targets": tg, "weights": wt}), probe_p, probe_d).item()

    h = 1e-6
    idx = [(0, 0), (3, 1), (7, 0), (len(targets) - 1, 1)]
    for name, grad in [("targets", g_t), ("weights", g_w)]:
        for i, c in idx:
            plus, minus = inputs[name].clone(), inputs[name].clone()
            plus[i, c] += h
            minus[i, c] -= h
            args_p = (plus, inputs["weights"]) if name == "targets" else (inputs["targets"], plus)
            args_m = (minus, inputs["weights"]) if name == "targets" else (inputs["targets"], minus)
            fd = (f(*args_p) - f(*args_m)) / (2 * h)
            assert abs(fd - grad[i, c].item()) <= 1e-5 * max(1.0, abs(fd)), (name, i, c, fd, grad[i, c].item())


def torch_reference_step(inputs, damping):
    """The same GN step with Jacobians from torch autograd of `mambavo.geometry`."""
    poses = inputs["poses_cw"]
    n_fixed = inputs["n_fixed"]
    hosts = inputs["point_hosts"][inputs["edge_points"]]
    frames = inputs["edge_frames"]
    n_free = len(poses) - n_fixed
    m = len(inputs["inverse_depth"])
    targets = inputs["targets"].clone().requires_grad_(True)
    weights = inputs["weights"].clone().requires_grad_(True)

    def residual(x):
        d = x[: 6 * n_free].view(n_free, 6)
        p = torch.cat([poses[:n_fixed], geo.se3_compose(geo.se3_exp(d), poses[n_fixed:])])
        z = inputs["inverse_depth"] + x[6 * n_free:]
        pix, _ = geo.project_inverse_depth(p[hosts], p[frames], inputs["intrinsics"][hosts],
                                           inputs["intrinsics"][frames],
                                           inputs["host_pixels"][inputs["edge_points"]], z[inputs["edge_points"]])
        return pix

    x0 = torch.zeros(6 * n_free + m, dtype=torch.float64)
    J = torch.autograd.functional.jacobian(residual, x0).reshape(-1, len(x0))
    r = (residual(x0) - targets).reshape(-1)
    w = weights.reshape(-1)
    H = J.T @ (w[:, None] * J)
    H = H + torch.diag(damping * torch.diagonal(H) + 1e-9)
    dx = torch.linalg.solve(H, -(J.T @ (w * r)))
    d = dx[: 6 * n_free].view(n_free, 6)
    out_p = torch.cat([poses[:n_fixed], geo.se3_compose(geo.se3_exp(d), poses[n_fixed:])])
    out_z = inputs["inverse_depth"] + dx[6 * n_free:]
    return out_p, out_z, targets, weights


@pytest.mark.parametrize("iterations", [0, 3])
def test_layer_matches_pure_torch_reference(iterations):
    inputs = layer_inputs(11)
    layer = DifferentiableBA(iterations=iterations, damping=1e-3)
    rng = np.random.default_rng(1)
    probe_p = torch.from_numpy(rng.normal(size=inputs["poses_cw"].shape))
    probe_d = torch.from_numpy(rng.normal(size=inputs["inverse_depth"].shape))
    targets = inputs["targets"].clone().requires_grad_(True)
    weights = inputs["weights"].clone().requires_grad_(True)
    out = layer(**{**inputs, "targets": targets, "weights": weights})
    g_t, g_w = torch.autograd.grad(scalar_loss(*out, probe_p, probe_d), [targets, weights])

    # The reference linearises where the Rust iterations stopped.
    ref_inputs = dict(inputs)
    if iterations:
        r = bundle_adjust(inputs["poses_cw"].numpy(), inputs["intrinsics"].numpy(), inputs["edge_points"].numpy(),
                          inputs["edge_frames"].numpy(), inputs["targets"].numpy(), inputs["weights"].numpy(),
                          n_fixed=2, inverse_depth=inputs["inverse_depth"].numpy(),
                          point_hosts=inputs["point_hosts"].numpy(), host_pixels=inputs["host_pixels"].numpy(),
                          max_iterations=iterations)
        ref_inputs["poses_cw"] = torch.from_numpy(r.poses_cw)
        ref_inputs["inverse_depth"] = torch.from_numpy(r.inverse_depth)
    ref_p, ref_z, rt, rw = torch_reference_step(ref_inputs, 1e-3)
    assert torch.allclose(out[0], ref_p, atol=1e-10) and torch.allclose(out[1], ref_z, atol=1e-10)
    rg_t, rg_w = torch.autograd.grad(scalar_loss(ref_p, ref_z, probe_p, probe_d), [rt, rw])
    assert torch.allclose(g_t, rg_t, rtol=1e-7, atol=1e-10)
    assert torch.allclose(g_w, rg_w, rtol=1e-7, atol=1e-10)


def test_converged_layer_gradient_is_the_implicit_gradient():
    """At a converged, zero-residual optimum the truncated gradient is d(argmin)/d(targets).

    With residual noise the Gauss–Newton Hessian drops the r·∇²r terms, and the gradient
    departs from the exact one in proportion (measured: 1e-3 at 0.01 px, 5 % at 0.5 px).
    """
    inputs = layer_inputs(12, noise=0.0)
    layer = DifferentiableBA(iterations=30, damping=0.0)
    probe_d = torch.zeros(len(inputs["inverse_depth"]), dtype=torch.float64)
    probe_p = torch.zeros_like(inputs["poses_cw"])
    probe_p[-1, :3] = 1.0  # translation of the last pose
    targets = inputs["targets"].clone().requires_grad_(True)
    out = layer(**{**inputs, "targets": targets})
    (g_t,) = torch.autograd.grad(scalar_loss(*out, probe_p, probe_d), [targets])
    h = 1e-4
    fd, an = [], []
    for i in range(0, 40, 4):
        plus, minus = inputs["targets"].clone(), inputs["targets"].clone()
        plus[i, 0] += h
        minus[i, 0] -= h
        with torch.no_grad():
            fp = scalar_loss(*layer(**{**inputs, "targets": plus}), probe_p, probe_d).item()
            fm = scalar_loss(*layer(**{**inputs, "targets": minus}), probe_p, probe_d).item()
        fd.append((fp - fm) / (2 * h))
        an.append(g_t[i, 0].item())
    fd, an = np.array(fd), np.array(an)
    assert np.abs(fd).max() > 1e-4
    assert np.abs(fd - an).max() <= 1e-6 * np.abs(fd).max()
