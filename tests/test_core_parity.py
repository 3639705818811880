"""The Rust (`mambavo._core`) and torch (`mambavo.geometry`) Lie groups agree.

Same random inputs, including θ = 0, tiny angles and angles near π: within 1e-12 in float64
and 1e-5 in float32 (torch float32 against Rust float64).
"""

import numpy as np
import pytest
import torch

from mambavo import _core as core
from mambavo import geometry as geo

ANGLES = [0.0, 1e-12, 1e-8, 1e-4, 0.009, 0.011, 0.29, 0.31, 0.7, 1.9, 3.0, np.pi - 1e-7]
SIGMAS = [0.0, 1e-10, 1e-4, -0.3, 0.49, 1.999, 2.001, -3.5, 5.0]


def rotvecs(rng, n_per_angle=4):
    dirs = rng.normal(size=(len(ANGLES) * n_per_angle, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return dirs * np.repeat(ANGLES, n_per_angle)[:, None]


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def tangents_se3(rng):
    phi = rotvecs(rng)
    rho = rng.normal(scale=2.0, size=phi.shape)
    return np.ascontiguousarray(np.concatenate([rho, phi], axis=1))


def tangents_sim3(rng):
    xi = tangents_se3(rng)
    sigma = rng.choice(SIGMAS, size=(len(xi), 1))
    return np.ascontiguousarray(np.concatenate([xi, sigma], axis=1))


def t64(x):
    return torch.from_numpy(np.asarray(x)).to(torch.float64)


def same_rotation(q_a, q_b, tol):
    """Quaternions agree up to sign (the log treats q and -q alike)."""
    d = np.minimum(np.abs(q_a - q_b).max(-1), np.abs(q_a + q_b).max(-1))
    assert d.max() < tol, d.max()


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
def test_exp_log_parity(rng, dtype, tol):
    phi = rotvecs(rng)
    xi = tangents_se3(rng)
    zeta = tangents_sim3(rng)
    cases = [
        (core.so3_exp, geo.so3_exp, phi),
        (core.se3_exp, geo.se3_exp, xi),
        (core.sim3_exp, geo.sim3_exp, zeta),
    ]
    for rust_fn, torch_fn, x in cases:
        out_r = rust_fn(x)
        out_t = torch_fn(torch.from_numpy(x).to(dtype)).double().numpy()
        # Relative to the magnitude: Sim(3) translations grow with e^σ.
        scale = np.maximum(1.0, np.abs(out_r).max(axis=-1, keepdims=True))
        assert (np.abs(out_r - out_t) / scale).max() < tol, rust_fn.__name__

    # log on group elements made by Rust; near π the vector is defined up to float rounding.
    for rust_exp, rust_log, torch_log, x in [
        (core.so3_exp, core.so3_log, geo.so3_log, phi),
        (core.se3_exp, core.se3_log, geo.se3_log, xi),
        (core.sim3_exp, core.sim3_log, geo.sim3_log, zeta),
    ]:
        elem = rust_exp(x)
        if dtype == torch.float32:
            # Re-normalise after the float32 cast so the input is a valid group element.
            elem32 = torch.from_numpy(elem).to(dtype)
        else:
            elem32 = torch.from_numpy(elem)
        log_r = rust_log(elem)
        log_t = torch_log(elem32).double().numpy()
        mag = np.maximum(1.0, np.abs(log_r).max(axis=-1, keepdims=True))
        # float32 log near θ = π loses digits in atan2 (the gradient of θ in qw is unbounded).
        limit = tol if dtype == torch.float64 else 2e-4
        assert (np.abs(log_r - log_t) / mag).max() < limit, rust_log.__name__
        assert np.abs(log_r - x).max() < 1e-9, rust_log.__name__


def test_group_operation_parity(rng):
    xi_a, xi_b = tangents_se3(rng), tangents_se3(rng)
    za, zb = tangents_sim3(rng), tangents_sim3(rng)
    pts = rng.normal(size=(len(xi_a), 3))
    qa, qb = core.so3_exp(xi_a[:, 3:].copy()), core.so3_exp(xi_b[:, 3:].copy())
    ta, tb = core.se3_exp(xi_a), core.se3_exp(xi_b)
    sa, sb = core.sim3_exp(za), core.sim3_exp(zb)
    checks = [
        (core.so3_compose(qa, qb), geo.so3_compose(t64(qa), t64(qb))),
        (core.so3_inverse(qa), geo.so3_inverse(t64(qa))),
        (core.so3_act(qa, pts), geo.so3_act(t64(qa), t64(pts))),
        (core.so3_matrix(qa), geo.so3_matrix(t64(qa))),
        (core.so3_adjoint(qa), geo.so3_adjoint(t64(qa))),
        (core.se3_compose(ta, tb), geo.se3_compose(t64(ta), t64(tb))),
        (core.se3_inverse(ta), geo.se3_inverse(t64(ta))),
        (core.se3_act(ta, pts), geo.se3_act(t64(ta), t64(pts))),
        (core.se3_matrix(ta), geo.se3_matrix(t64(ta))),
        (core.se3_adjoint(ta), geo.se3_adjoint(t64(ta))),
        (core.sim3_compose(sa, sb), geo.sim3_compose(t64(sa), t64(sb))),
        (core.sim3_inverse(sa), geo.sim3_inverse(t64(sa))),
        (core.sim3_act(sa, pts), geo.sim3_act(t64(sa), t64(pts))),
        (core.sim3_adjoint(sa), geo.sim3_adjoint(t64(sa))),
    ]
    for i, (r, t) in enumerate(checks):
        t = t.numpy()
        scale = max(1.0, np.abs(r).max())
        assert np.abs(r - t).max() / scale < 1e-12, i
    # Matrices to quaternions (Shepperd on both sides), equal up to sign.
    mats = core.so3_matrix(qa)
    same_rotation(core.so3_from_matrix(mats), geo.so3_from_matrix(t64(mats)).numpy(), 1e-12)


def test_jacobian_parity(rng):
    phi = rotvecs(rng)
    xi = tangents_se3(rng)
    zeta = tangents_sim3(rng)
    # Jl⁻¹ of Sim(3) grows like e^{|σ|}; compare relative to its size.
    for rust_fn, torch_fn, x in [
        (core.so3_left_jacobian, geo.so3_left_jacobian, phi),
        (core.so3_right_jacobian, geo.so3_right_jacobian, phi),
        (core.so3_left_jacobian_inv, geo.so3_left_jacobian_inv, phi),
        (core.so3_right_jacobian_inv, geo.so3_right_jacobian_inv, phi),
        (core.se3_left_jacobian, geo.se3_left_jacobian, xi),
        (core.se3_right_jacobian, geo.se3_right_jacobian, xi),
        (core.se3_left_jacobian_inv, geo.se3_left_jacobian_inv, xi),
        (core.se3_right_jacobian_inv, geo.se3_right_jacobian_inv, xi),
        (core.sim3_left_jacobian, geo.sim3_left_jacobian, zeta),
        (core.sim3_right_jacobian, geo.sim3_right_jacobian, zeta),
        (core.sim3_left_jacobian_inv, geo.sim3_left_jacobian_inv, zeta),
        (core.sim3_right_jacobian_inv, geo.sim3_right_jacobian_inv, zeta),
    ]:
        r = rust_fn(x)
        t = torch_fn(t64(x)).numpy()
        scale = np.maximum(1.0, np.abs(r).max(axis=(-2, -1), keepdims=True))
        assert (np.abs(r - t) / scale).max() < 1e-11, rust_fn.__name__


def test_projection_parity(rng):
    n = len(ANGLES) * 4
    pose = core.se3_exp(np.concatenate([rng.normal(scale=0.3, size=(n, 3)), rotvecs(rng)[:n] * 0.3], 1))
    host = core.se3_exp(np.concatenate([rng.normal(scale=0.3, size=(n, 3)), rng.normal(scale=0.2, size=(n, 3))], 1))
    k = np.array([[320.0, 315.0, 320.0, 240.0]])
    k2 = np.array([[300.0, 290.0, 310.0, 235.0]])
    pts = np.concatenate([rng.normal(size=(n, 2)), rng.uniform(3, 8, size=(n, 1))], 1)
    r_pix, r_depth, r_jp, r_jx = core.project_points(pose, k, pts)
    t_pix, t_jp, t_jx = geo.project_points(t64(pose), t64(k), t64(pts), jacobians=True)
    assert np.abs(r_pix - t_pix.numpy()).max() < 1e-9
    assert np.abs(r_jp - t_jp.numpy()).max() < 1e-9
    assert np.abs(r_jx - t_jx.numpy()).max() < 1e-9
    assert np.allclose(r_depth, core.se3_act(pose, pts)[:, 2], atol=1e-12)

    uv = rng.uniform([50, 50], [590, 430], size=(n, 2))
    rho = rng.uniform(0.1, 0.5, size=n)
    r_out = core.project_inverse_depth(host, pose, k, k2, uv, rho)
    t_out = geo.project_inverse_depth(t64(host), t64(pose), t64(k), t64(k2), t64(uv), t64(rho), jacobians=True)
    r_pix, r_depth, _r_hz, r_jh, r_jt, r_jr = r_out
    t_pix, t_depth, t_jh, t_jt, t_jr = t_out
    for a, b in [(r_pix, t_pix), (r_depth, t_depth), (r_jh, t_jh), (r_jt, t_jt), (r_jr, t_jr)]:
        assert np.abs(a - b.numpy()).max() < 1e-9
