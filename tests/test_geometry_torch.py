"""mambavo.geometry (torch) against docs/conventions.md.

References are independent of the library: torch.linalg.matrix_exp of hat matrices built here,
central finite differences of the Jacobian definitions, and torch.autograd.gradcheck.
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import mambavo.geometry as G

F64, F32 = torch.float64, torch.float32
PI = math.pi
TOL = {F64: 1e-12, F32: 1e-5}

PROPERTY = settings(
    max_examples=60,
    deadline=None,
    database=None,  # keep the checkout clean (no .hypothesis/)
    suppress_health_check=[HealthCheck.too_slow],
)

# --------------------------------------------------------------------------------------------
# Independent references


def skew(v: torch.Tensor) -> torch.Tensor:
    m = torch.zeros(*v.shape[:-1], 3, 3, dtype=v.dtype)
    m[..., 0, 1], m[..., 0, 2] = -v[..., 2], v[..., 1]
    m[..., 1, 0], m[..., 1, 2] = v[..., 2], -v[..., 0]
    m[..., 2, 0], m[..., 2, 1] = -v[..., 1], v[..., 0]
    return m


def ref_exp_so3(phi):
    return torch.linalg.matrix_exp(skew(phi))


def ref_exp_4x4(tangent):
    """matrix_exp of the se(3) (6) or sim(3) (7) hat matrix, per docs/conventions.md."""
    m = torch.zeros(*tangent.shape[:-1], 4, 4, dtype=tangent.dtype)
    m[..., :3, :3] = skew(tangent[..., 3:6])
    if tangent.shape[-1] == 7:
        m[..., :3, :3] += tangent[..., 6, None, None] * torch.eye(3, dtype=tangent.dtype)
    m[..., :3, 3] = tangent[..., :3]
    return torch.linalg.matrix_exp(m)


def ref_phi1(ad):
    """Σ_k ad^k/(k+1)!: top-right block of matrix_exp([[ad, I], [0, 0]])."""
    n = ad.shape[-1]
    big = torch.zeros(*ad.shape[:-2], 2 * n, 2 * n, dtype=ad.dtype)
    big[..., :n, :n] = ad
    big[..., :n, n:] = torch.eye(n, dtype=ad.dtype)
    return torch.linalg.matrix_exp(big)[..., :n, n:]


def assert_close(actual, expected, tol, scale=None):
    """max |a − e| ≤ tol · max(1, |e|) elementwise-scaled (or by an explicit scale)."""
    actual = torch.as_tensor(actual, dtype=F64)
    expected = torch.as_tensor(expected, dtype=F64)
    assert actual.shape == expected.shape, (actual.shape, expected.shape)
    bound = tol * (expected.abs().clamp_min(1.0) if scale is None else scale)
    err = (actual - expected).abs()
    assert bool((err <= bound).all()), f"max error {err.max().item():.3e} (tol {tol:g})"


def unit(v):
    return v / v.norm(dim=-1, keepdim=True)


# --------------------------------------------------------------------------------------------
# Groups, as tables of their functions

GROUPS = {
    "so3": dict(
        dim=3,
        size=4,
        exp=G.so3_exp,
        log=G.so3_log,
        compose=G.so3_compose,
        inverse=G.so3_inverse,
        act=G.so3_act,
        matrix=G.so3_matrix,
        adjoint=G.so3_adjoint,
        jl=G.so3_left_jacobian,
        jr=G.so3_right_jacobian,
        jl_inv=G.so3_left_jacobian_inv,
        jr_inv=G.so3_right_jacobian_inv,
        ref_exp=ref_exp_so3,
    ),
    "se3": dict(
        dim=6,
        size=7,
        exp=G.se3_exp,
        log=G.se3_log,
        compose=G.se3_compose,
        inverse=G.se3_inverse,
        act=G.se3_act,
        matrix=G.se3_matrix,
        adjoint=G.se3_adjoint,
        jl=G.se3_left_jacobian,
        jr=G.se3_right_jacobian,
        jl_inv=G.se3_left_jacobian_inv,
        jr_inv=G.se3_right_jacobian_inv,
        ref_exp=ref_exp_4x4,
    ),
    "sim3": dict(
        dim=7,
        size=8,
        exp=G.sim3_exp,
        log=G.sim3_log,
        compose=G.sim3_compose,
        inverse=G.sim3_inverse,
        act=G.sim3_act,
        matrix=G.sim3_matrix,
        adjoint=G.sim3_adjoint,
        jl=G.sim3_left_jacobian,
        jr=G.sim3_right_jacobian,
        jl_inv=G.sim3_left_jacobian_inv,
        jr_inv=G.sim3_right_jacobian_inv,
        ref_exp=ref_exp_4x4,
    ),
}

# Angles that exercise every branch: 0, tiny, both sides of the series switches (0.1 for
# SO(3)/SE(3), 0.5 for Sim(3)'s W), generic, and near π.
SPECIAL_ANGLES = [
    0.0, 1e-12, 1e-9, 1e-6, 1e-4, 1e-2,
    0.1 * (1 - 1e-9), 0.1 * (1 + 1e-9), 0.3, 0.5 * (1 - 1e-9), 0.5 * (1 + 1e-9),
    1.0, 2.0, 3.0, PI - 1e-6, PI - 1e-9,
]  # fmt: skip
# σ on both sides of the moment switch |σ| = 1, tiny, zero, larger.
SPECIAL_SIGMAS = [0.0, 1e-12, -1e-9, 1e-4, -0.3, 1 - 1e-9, -(1 + 1e-9), 1.5, -3.0, 5.0]


def tangents(group, angles, seed=0, sigmas=None, dtype=F64):
    """A batch of tangents with the given rotation angles (random axes, ρ, σ)."""
    gen = torch.Generator().manual_seed(seed)
    n = len(angles)
    axes = unit(torch.randn(n, 3, generator=gen, dtype=F64))
    phi = axes * torch.tensor(angles, dtype=F64)[:, None]
    if group == "so3":
        out = phi
    else:
        rho = torch.randn(n, 3, generator=gen, dtype=F64)
        out = torch.cat([rho, phi], dim=-1)
        if group == "sim3":
            if sigmas is None:
                sig = torch.empty(n, 1, dtype=F64).uniform_(-2.0, 2.0, generator=gen)
            else:
                sig = torch.tensor(sigmas, dtype=F64)[:, None]
            out = torch.cat([out, sig], dim=-1)
    return out.to(dtype)


def random_elements(group, n, seed, dtype=F64):
    """Group elements, including rotations past π (qw < 0) and tiny ones."""
    gen = torch.Generator().manual_seed(seed)
    generic = torch.rand(n - 4, generator=gen, dtype=F64) * 2 * PI
    angles = torch.cat([generic, torch.tensor([0.0, 1e-9, PI - 1e-9, 4.0], dtype=F64)]).tolist()
    return GROUPS[group]["exp"](tangents(group, angles, seed=seed + 1)).to(dtype)


def homogeneous_act(M, p):
    """Action through the matrix form: 3×3 (SO(3)) or 4×4 (SE(3), Sim(3))."""
    if M.shape[-1] == 3:
        return (M @ p.unsqueeze(-1)).squeeze(-1)
    return (M[..., :3, :3] @ p.unsqueeze(-1)).squeeze(-1) + M[..., :3, 3]


# --------------------------------------------------------------------------------------------
# exp against matrix_exp, and the quaternion sign rule


@pytest.mark.parametrize("group", ["so3", "se3", "sim3"])
def test_exp_matches_matrix_exp_of_hat(group):
    g = GROUPS[group]
    angles = SPECIAL_ANGLES + [PI, 3.5, 5.0, 2 * PI - 0.1]  # past π too: exp is global
    xs = [tangents(group, angles, seed=s) for s in range(3)]
    if group == "sim3":
        n = len(angles)
        xs = [
            torch.cat([x[:, :6], torch.full((n, 1), sig, dtype=F64)], dim=-1)
            for x in xs[:1]
            for sig in SPECIAL_SIGMAS
        ]
    for x in xs:
        ref = g["ref_exp"](x)
        # relative to the element's size: e^σ reaches e^5 here
        scale = ref.abs().amax((-1, -2), keepdim=True)
        assert_close(g["matrix"](g["exp"](x)), ref, 2e-13, scale=scale)


def test_so3_exp_quaternion_sign_rule():
    angles = torch.tensor([0.0, 1e-9, 0.05, 1.0, PI - 1e-9, PI + 1e-9, 4.0, 6.0], dtype=F64)
    axis = unit(torch.tensor([[0.3, -0.5, 0.8]], dtype=F64))
    q = G.so3_exp(axis * angles[:, None])
    assert_close(q[:, 3], torch.cos(angles / 2), 1e-15)
    assert_close(q[:, :3], torch.sin(angles / 2)[:, None] * axis, 1e-15)
    assert bool((q[angles > PI, 3] < 0).all())  # not canonicalised


def test_so3_log_is_sign_invariant_and_in_zero_pi():
    q = G.so3_exp(tangents("so3", [0.5, 2.0, 3.0, 4.0, 5.5, 2 * PI - 1e-6]))
    assert_close(G.so3_log(-q), G.so3_log(q), 1e-13)
    theta = G.so3_log(q).norm(dim=-1)
    assert bool((theta <= PI).all())
    # θ > π comes back as 2π − θ about the opposite axis
    axis = unit(torch.tensor([0.2, 0.9, -0.4], dtype=F64))
    assert_close(G.so3_log(G.so3_exp(4.0 * axis)), -(2 * PI - 4.0) * axis, 1e-13)


# --------------------------------------------------------------------------------------------
# exp/log round trips (property tests)

ANGLES = st.one_of(
    st.sampled_from([0.0, 1e-12, 1e-9, 1e-6, 1e-4, 1e-2, 0.1, 0.5, PI - 1e-6, PI - 1e-9]),
    st.floats(1e-9, 1e-4),
    st.floats(0.0, PI - 1e-9),
)
AXES = st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(lambda v: sum(c * c for c in v) > 1e-2)
TRANSLATIONS = st.tuples(*[st.floats(-3.0, 3.0)] * 3)
SIGMAS = st.one_of(st.sampled_from(SPECIAL_SIGMAS[:-1]), st.floats(-3.0, 3.0))
QUATERNIONS = st.one_of(
    st.tuples(*[st.floats(-1.0, 1.0)] * 4),
    # near π (w → 0, both signs) and near the identity (both signs)
    st.tuples(*[st.floats(-1.0, 1.0)] * 3, st.sampled_from([0.0, 1e-10, -1e-10, 1e-6, -1e-6])),
    st.tuples(*[st.floats(-1e-6, 1e-6)] * 3, st.sampled_from([1.0, -1.0])),
).filter(lambda q: sum(c * c for c in q) > 1e-6 and sum(c * c for c in q[:3]) > 0)


def _tangent(group, axis, angle, rho, sigma, dtype):
    phi = unit(torch.tensor(axis, dtype=F64)) * angle
    parts = [phi] if group == "so3" else [torch.tensor(rho, dtype=F64), phi]
    if group == "sim3":
        parts.append(torch.tensor([sigma], dtype=F64))
    return torch.cat(parts).to(dtype)


def _element(group, q, t, sigma, dtype):
    q = unit(torch.tensor(q, dtype=F64))
    parts = [q] if group == "so3" else [torch.tensor(t, dtype=F64), q]
    if group == "sim3":
        parts.append(torch.tensor([math.exp(sigma)], dtype=F64))
    return torch.cat(parts).to(dtype)


@pytest.mark.parametrize("dtype", [F64, F32])
@pytest.mark.parametrize("group", ["so3", "se3", "sim3"])
@PROPERTY
@given(axis=AXES, angle=ANGLES, rho=TRANSLATIONS, sigma=SIGMAS)
def test_log_of_exp_is_identity(group, dtype, axis, angle, rho, sigma):
    if dtype == F32:
        # float32(π − 1e-9) rounds past π, where log legitimately returns the other branch
        angle = min(angle, PI - 1e-3)
    g = GROUPS[group]
    x = _tangent(group, axis, angle, rho, sigma, dtype)
    y = g["log"](g["exp"](x))
    assert y.dtype == dtype
    assert_close(y, x, TOL[dtype])


@pytest.mark.parametrize("dtype", [F64, F32])
@pytest.mark.parametrize("group", ["so3", "se3", "sim3"])
@PROPERTY
@given(q=QUATERNIONS, t=TRANSLATIONS, sigma=SIGMAS)
def test_exp_of_log_is_identity_as_matrices(group, dtype, q, t, sigma):
    g = GROUPS[group]
    T = _element(group, q, t, sigma, dtype)
    x = g["log"](T)
    phi = x if group == "so3" else x[3:6]
    assert phi.norm().item() <= PI * (1 + 1e-6)  # θ ∈ [0, π]
    back = g["exp"](x)
    assert back.dtype == dtype
    assert_close(g["matrix"](back), g["matrix"](T), TOL[dtype])


# --------------------------------------------------------------------------------------------
# Group laws


@pytest.mark.parametrize("dtype", [F64, F32])
@pytest.mark.parametrize("group", ["so3", "se3", "sim3"])
def test_compose_inverse_act_and_matrix_are_consistent(group, dtype):
    g, tol = GROUPS[group], TOL[dtype]
    A, B, C = (random_elements(group, 32, seed, dtype) for seed in (1, 2, 3))
    p = torch.randn(32, 3, generator=torch.Generator().manual_seed(4), dtype=F64).to(dtype)
    n = 3 if group == "so3" else 4
    eye = torch.eye(n, dtype=F64).expand(32, n, n)

    assert_close(g["matrix"](g["compose"](A, g["inverse"](A))), eye, tol)
    assert_close(g["matrix"](g["compose"](g["inverse"](A), A)), eye, tol)
    inv = g["inverse"]
    assert_close(inv(g["compose"](A, B)), g["compose"](inv(B), inv(A)), tol)
    assert_close(g["compose"](g["compose"](A, B), C), g["compose"](A, g["compose"](B, C)), tol)
    assert_close(g["act"](g["compose"](A, B), p), g["act"](A, g["act"](B, p)), tol)
    assert_close(g["matrix"](g["compose"](A, B)), g["matrix"](A) @ g["matrix"](B), tol)
    assert_close(g["matrix"](g["inverse"](A)), torch.linalg.inv(g["matrix"](A).double()), tol)
    assert_close(g["act"](A, p), homogeneous_act(g["matrix"](A), p), tol)


def test_sim3_act_scales_and_se3_is_sim3_at_unit_scale():
    T = random_elements("se3", 16, 7)
    p = torch.randn(16, 3, dtype=F64)
    S = torch.cat([T, torch.ones(16, 1, dtype=F64)], dim=-1)
    assert_close(G.sim3_act(S, p), G.se3_act(T, p), 1e-14)
    S2 = torch.cat([T, torch.full((16, 1), 2.5, dtype=F64)], dim=-1)
    assert_close(G.sim3_act(S2, p) - T[:, :3], 2.5 * (G.se3_act(T, p) - T[:, :3]), 1e-13)
    xi = tangents("se3", SPECIAL_ANGLES)
    zeta = torch.cat([xi, torch.zeros(len(SPECIAL_ANGLES), 1, dtype=F64)], dim=-1)
    assert_close(G.sim3_exp(zeta)[:, :7], G.se3_exp(xi), 1e-14)


def _shepperd_cases():
    """Rotations for all four Shepperd branches, near π, and exact half-turns."""
    qs = [
        [0.1, 0.2, 0.3, 0.9],  # w largest: trace branch
        [0.9, -0.3, 0.2, 0.1],  # x largest
        [-0.2, 0.9, 0.3, -0.1],  # y largest
        [0.3, 0.1, -0.9, 0.2],  # z largest
        [0.6, -0.7, 0.35, 1e-9],  # θ ≈ π
        [1.0, 0.0, 0.0, 0.0],  # half-turns about the axes
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
        [-0.5, 0.5, -0.5, -0.5],
    ]
    return unit(torch.tensor(qs, dtype=F64))


def test_so3_from_matrix_round_trip_all_branches():
    q = torch.cat([_shepperd_cases(), random_elements("so3", 64, 11)])
    R = G.so3_matrix(q)
    q2 = G.so3_from_matrix(R)
    assert_close(q2.norm(dim=-1), torch.ones(len(q), dtype=F64), 1e-15)
    assert_close(G.so3_matrix(q2), R, 1e-14)
    # same quaternion up to sign, and (as rust/lie.rs) the branch component comes out positive
    sign = torch.sign((q * q2).sum(-1, keepdim=True))
    assert_close(q2, sign * q, 1e-14)
    big = q.abs().argmax(-1)
    assert bool((q2.gather(-1, big[:, None]) > 0).all())
    T = random_elements("se3", 16, 12)
    assert_close(G.se3_matrix(G.se3_from_matrix(G.se3_matrix(T))), G.se3_matrix(T), 1e-14)


# --------------------------------------------------------------------------------------------
# Adjoints


@pytest.mark.parametrize("group", ["so3", "se3", "sim3"])
def test_adjoint_conjugates_exp(group):
    g = GROUPS[group]
    T = random_elements(group, 24, 21)
    angles = torch.rand(24, generator=torch.Generator().manual_seed(2)).mul(3.0).tolist()
    x = tangents(group, angles, seed=22)
    lhs = g["compose"](g["compose"](T, g["exp"](x)), g["inverse"](T))
    rhs = g["exp"]((g["adjoint"](T) @ x.unsqueeze(-1)).squeeze(-1))
    assert_close(g["matrix"](lhs), g["matrix"](rhs), 1e-12)
    # Ad of a product is the product of the Ads
    U = random_elements(group, 24, 23)
    assert_close(g["adjoint"](g["compose"](T, U)), g["adjoint"](T) @ g["adjoint"](U), 1e-12)


@pytest.mark.parametrize("group", ["se3", "sim3"])
def test_algebra_adjoint_exponentiates_to_group_adjoint(group):
    g = GROUPS[group]
    ad = G.se3_ad if group == "se3" else G.sim3_ad
    x = tangents(group, SPECIAL_ANGLES, seed=31)
    ref = torch.linalg.matrix_exp(ad(x))
    assert_close(g["adjoint"](g["exp"](x)), ref, 1e-12)


# --------------------------------------------------------------------------------------------
# Jacobians

FD_STEP = 1e-6


def _fd_jacobian(f, x, h=FD_STEP):
    """Central differences of f(δ) at δ = 0, one column per tangent direction."""
    n = x.shape[-1]
    cols = []
    for i in range(n):
        e = torch.zeros(n, dtype=F64)
        e[i] = h
        cols.append((f(e) - f(-e)) / (2 * h))
    return torch.stack(cols, dim=-1)


JACOBIAN_ANGLES = [0.0, 1e-9, 1e-6, 0.05, 0.1 * (1 + 1e-9), 0.7, 2.0, PI - 1e-6, 3.6]


@pytest.mark.parametrize("group", ["so3", "se3", "sim3"])
def test_jacobians_match_finite_differences_of_their_definitions(group):
    g = GROUPS[group]
    sigmas = [0.0, 1e-9, -0.4, 1.2, -2.0, 0.9, 0.0, 0.3, -1.0]
    xs = tangents(group, JACOBIAN_ANGLES, seed=41, sigmas=sigmas if group == "sim3" else None)
    for x in xs:
        E = g["exp"](x)
        E_inv = g["inverse"](E)
        # exp(x + δ) ≈ exp(Jl δ) exp(x)  and  exp(x + δ) ≈ exp(x) exp(Jr δ)
        jl_fd = _fd_jacobian(lambda d: g["log"](g["compose"](g["exp"](x + d), E_inv)), x)
        jr_fd = _fd_jacobian(lambda d: g["log"](g["compose"](E_inv, g["exp"](x + d))), x)
        assert_close(g["jl"](x), jl_fd, 1e-7)
        assert_close(g["jr"](x), jr_fd, 1e-7)


@pytest.mark.parametrize("group", ["so3", "se3", "sim3"])
def test_jacobian_inverses_and_identities(group):
    g = GROUPS[group]
    angles = SPECIAL_ANGLES + [3.6, 5.0]
    sig = (SPECIAL_SIGMAS * 2)[: len(angles)] if group == "sim3" else None
    x = tangents(group, angles, seed=51, sigmas=sig)
    eye = torch.eye(g["dim"], dtype=F64).expand(len(angles), -1, -1)
    Jl, Jr = g["jl"](x), g["jr"](x)
    assert_close(Jl @ g["jl_inv"](x), eye, 1e-12)
    assert_close(g["jl_inv"](x) @ Jl, eye, 1e-12)
    assert_close(Jr @ g["jr_inv"](x), eye, 1e-12)
    assert_close(Jr, g["jl"](-x), 1e-15)
    # Jl(x) = Ad_{exp x} Jr(x)
    assert_close(Jl, g["adjoint"](g["exp"](x)) @ Jr, 1e-12)


def test_se3_left_jacobian_matches_adjoint_series():
    # Barfoot's closed-form Q against Σ ad^k/(k+1)! (both sides of the series switch)
    angles = SPECIAL_ANGLES + [0.0999, 0.1001, 0.2, 3.6, 6.0]
    for seed in range(3):
        xi = tangents("se3", angles, seed=60 + seed)
        xi[:, :3] *= 5.0
        assert_close(G.se3_left_jacobian(xi), ref_phi1(G.se3_ad(xi)), 1e-13)
        assert_close(G.se3_right_jacobian(xi), ref_phi1(-G.se3_ad(xi)), 1e-13)
        phi = xi[:, 3:]
        assert_close(G.so3_left_jacobian(phi), ref_phi1(skew(phi)), 1e-14)


@pytest.mark.parametrize(
    "fn, switch",
    [
        (lambda x: G.so3_exp(x[:, 3:6]), 0.1),
        (lambda x: G.so3_left_jacobian(x[:, 3:6]), 0.1),
        (lambda x: G.so3_left_jacobian_inv(x[:, 3:6]), 0.1),
        (lambda x: G.se3_exp(x[:, :6]), 0.1),
        (lambda x: G.se3_left_jacobian(x[:, :6]), 0.1),
        (lambda x: G.se3_left_jacobian_inv(x[:, :6]), 0.1),
        (lambda x: G.sim3_exp(x), 0.5),
    ],
)
def test_series_and_closed_forms_agree_at_the_switch(fn, switch):
    gen = torch.Generator().manual_seed(70)
    axis = unit(torch.randn(1, 3, generator=gen, dtype=F64)).expand(len(SPECIAL_SIGMAS), 3)
    rho = torch.randn(1, 3, generator=gen, dtype=F64).expand(len(SPECIAL_SIGMAS), 3)
    sig = torch.tensor(SPECIAL_SIGMAS, dtype=F64)[:, None]
    # 1e-14 apart, the true functions differ by ~1e-15: a branch mismatch shows above that
    below = torch.cat([rho, axis * switch * (1 - 5e-15), sig], dim=-1)
    above = torch.cat([rho, axis * switch * (1 + 5e-15), sig], dim=-1)
    lo, hi = fn(below), fn(above)
    scale = hi.abs().flatten(1).amax(-1).clamp_min(1.0).reshape(-1, *[1] * (hi.dim() - 1))
    assert_close(lo, hi, 2e-14, scale=scale)


def test_sim3_w_is_continuous_across_the_moment_switch():
    # |σ| = 1 separates the power series of h_n(σ) from the recurrence
    x = tangents("sim3", [0.0, 1e-5, 0.3, 0.49, 1.5] * 4, seed=80)
    for s in (1.0, -1.0):
        lo, hi = x.clone(), x.clone()
        lo[:, 6], hi[:, 6] = s * (1 - 5e-15), s * (1 + 5e-15)
        out = G.sim3_exp(hi)
        assert_close(G.sim3_exp(lo), out, 2e-14, scale=out.abs().amax(-1, keepdim=True))


# --------------------------------------------------------------------------------------------
# Projection


def _camera_setup(seed):
    gen = torch.Generator().manual_seed(seed)
    T_cw = G.se3_exp(tangents("se3", [0.2, 0.5, 1.0, 0.05], seed=seed) * 0.5)
    K = torch.tensor([[500.0, 480.0, 320.0, 240.0]], dtype=F64).expand(4, 4)
    # world points in front of every camera: camera-frame points mapped back to the world
    xy = torch.randn(4, 2, generator=gen, dtype=F64)
    P_c = torch.cat([xy, 2 + torch.rand(4, 1, generator=gen, dtype=F64)], -1)
    X = G.se3_act(G.se3_inverse(T_cw), P_c)
    return T_cw, K, X


def test_project_points_values_and_jacobians():
    T_cw, K, X = _camera_setup(90)
    pixels, J_pose, J_point = G.project_points(T_cw, K, X, jacobians=True)
    P = homogeneous_act(G.se3_matrix(T_cw), X)
    expected = torch.stack([500 * P[:, 0] / P[:, 2] + 320, 480 * P[:, 1] / P[:, 2] + 240], -1)
    assert_close(pixels, expected, 1e-12)
    assert_close(G.project_points(T_cw, K, X), pixels, 0.0)
    for i in range(4):
        T, k, x = T_cw[i], K[i], X[i]
        fd_pose = _fd_jacobian(
            lambda d: G.project_points(G.se3_compose(G.se3_exp(d), T), k, x), torch.zeros(6)
        )
        fd_point = _fd_jacobian(lambda d: G.project_points(T, k, x + d), torch.zeros(3))
        assert_close(J_pose[i], fd_pose, 1e-6, scale=500.0)  # pixel units: ~1e-9 relative
        assert_close(J_point[i], fd_point, 1e-6, scale=500.0)


def test_project_inverse_depth_values_and_jacobians():
    T_hw, K_h, X = _camera_setup(91)
    T_tw = G.se3_compose(G.se3_exp(tangents("se3", [0.1, 0.2, 0.05, 0.3], seed=92) * 0.2), T_hw)
    K_t = torch.tensor([[450.0, 460.0, 300.0, 250.0]], dtype=F64).expand(4, 4)
    X_h = G.se3_act(T_hw, X)
    uv_h = G.project_points(T_hw, K_h, X)
    rho = 1.0 / X_h[:, 2]
    pixels, depth, J_h, J_t, J_rho = G.project_inverse_depth(
        T_hw, T_tw, K_h, K_t, uv_h, rho, jacobians=True
    )
    # the same world point, projected directly into the target
    assert_close(pixels, G.project_points(T_tw, K_t, X), 1e-9, scale=500.0)
    assert_close(depth, G.se3_act(T_tw, X)[:, 2], 1e-12)
    p2, d2 = G.project_inverse_depth(T_hw, T_tw, K_h, K_t, uv_h, rho)
    assert_close(p2, pixels, 0.0)
    assert_close(d2, depth, 0.0)
    for i in range(4):
        args = [T_hw[i], T_tw[i], K_h[i], K_t[i], uv_h[i], rho[i]]

        def proj(host=args[0], target=args[1], r=args[5]):
            return G.project_inverse_depth(host, target, args[2], args[3], args[4], r)[0]

        zero6 = torch.zeros(6)
        fd_h = _fd_jacobian(lambda d: proj(host=G.se3_compose(G.se3_exp(d), args[0])), zero6)
        fd_t = _fd_jacobian(lambda d: proj(target=G.se3_compose(G.se3_exp(d), args[1])), zero6)
        fd_r = (proj(r=rho[i] + FD_STEP) - proj(r=rho[i] - FD_STEP)) / (2 * FD_STEP)
        assert_close(J_h[i], fd_h, 1e-6, scale=500.0)
        assert_close(J_t[i], fd_t, 1e-6, scale=500.0)
        assert_close(J_rho[i], fd_r, 1e-6, scale=500.0)


def test_projection_broadcasts_over_points():
    T_cw, K, X = _camera_setup(93)
    pts = X[None, :, :].expand(4, 4, 3)  # every point in every camera
    pixels, J_pose, J_point = G.project_points(T_cw[:, None], K[:1], pts, jacobians=True)
    assert pixels.shape == (4, 4, 2)
    assert J_pose.shape == (4, 4, 2, 6) and J_point.shape == (4, 4, 2, 3)
    assert_close(pixels[2, 1], G.project_points(T_cw[2], K[0], X[1]), 1e-13)
    uv = torch.full((5, 2), 300.0, dtype=F64)
    rho = torch.linspace(0.1, 1.0, 5, dtype=F64)
    out = G.project_inverse_depth(T_cw[0], T_cw[1], K[0], K[1], uv, rho, True)
    assert [tuple(o.shape) for o in out] == [(5, 2), (5,), (5, 2, 6), (5, 2, 6), (5, 2)]


# --------------------------------------------------------------------------------------------
# Autograd

AXIS = unit(torch.tensor([0.36, -0.48, 0.8], dtype=F64))
GRAD_ANGLES = {"generic": 1.3, "tiny": 1e-9, "zero": 0.0, "near_pi": PI - 1e-9}


def _grad_tangent(group, angle):
    rho = torch.tensor([0.3, -0.7, 0.4], dtype=F64)
    parts = [AXIS * angle] if group == "so3" else [rho, AXIS * angle]
    if group == "sim3":
        parts.append(torch.tensor([0.4], dtype=F64))
    return torch.cat(parts)


@pytest.mark.parametrize("group", ["so3", "se3", "sim3"])
@pytest.mark.parametrize("where", list(GRAD_ANGLES))
def test_gradcheck_exp_log_act(group, where):
    g = GROUPS[group]
    x = _grad_tangent(group, GRAD_ANGLES[where])
    assert torch.autograd.gradcheck(g["exp"], (x.clone().requires_grad_(),))
    # log: finite differences of 1e-6 must not cross w = 0, so "near π" backs off to π − 1e-4
    x_log = _grad_tangent(group, PI - 1e-4) if where == "near_pi" else x
    T = g["exp"](x_log).detach()
    assert torch.autograd.gradcheck(g["log"], (T.clone().requires_grad_(),))
    p = torch.tensor([[0.5, -1.0, 2.0], [0.1, 0.2, -0.3]], dtype=F64)
    assert torch.autograd.gradcheck(g["act"], (T.clone().requires_grad_(), p.requires_grad_()))


@pytest.mark.parametrize("sigma", [0.0, 1e-9, 1.0, -1.0 - 1e-7, 2.5])
@pytest.mark.parametrize("angle", [0.0, 1e-7, 0.5, 2.0])
def test_gradcheck_sim3_across_sigma_branches(sigma, angle):
    x = _grad_tangent("sim3", angle)
    x[6] = sigma
    assert torch.autograd.gradcheck(G.sim3_exp, (x.requires_grad_(),))


def test_gradcheck_projection():
    T_cw, K, X = _camera_setup(94)
    inputs = tuple(a.clone().requires_grad_() for a in (T_cw, K, X))
    assert torch.autograd.gradcheck(G.project_points, inputs)
    uv = torch.tensor([[310.0, 250.0], [100.0, 400.0]], dtype=F64, requires_grad=True)
    rho = torch.tensor([0.4, 0.2], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda a, b, u, r: G.project_inverse_depth(a, b, K[:2], K[:2], u, r),
        (T_cw[:2].clone().requires_grad_(), T_cw[2:].clone().requires_grad_(), uv, rho),
    )


def _differentiable_calls(group, x):
    g = GROUPS[group]
    T = g["exp"](x)
    p = torch.tensor([0.5, -1.0, 2.0], dtype=x.dtype)
    outs = [T, g["log"](T), g["act"](T, p), g["matrix"](T), g["adjoint"](T)]
    outs += [g["jl"](x), g["jr"](x), g["jl_inv"](x), g["jr_inv"](x)]
    outs += [g["compose"](T, g["inverse"](T))]
    if group == "so3":
        outs.append(G.so3_from_matrix(G.so3_matrix(T)))
    if group == "se3":
        outs.append(G.se3_from_matrix(G.se3_matrix(T)))
    return outs


@pytest.mark.parametrize("dtype", [F64, F32])
@pytest.mark.parametrize("group", ["so3", "se3", "sim3"])
@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-6, 1e-4, PI - 1e-9])
def test_gradients_are_finite_at_zero_tiny_and_near_pi(group, angle, dtype):
    x = _grad_tangent(group, angle).to(dtype)
    if group == "sim3":  # σ = 0 exactly, tiny, and on the moment switch
        x = x.repeat(3, 1)
        x[:, 6] = torch.tensor([0.0, 1e-9, 1.0])
    x.requires_grad_()
    for i, out in enumerate(_differentiable_calls(group, x)):
        (grad,) = torch.autograd.grad(out.sum(), x, retain_graph=True)
        assert bool(torch.isfinite(grad).all()), (group, angle, i, grad)


def test_log_gradient_at_exact_identity_is_exact():
    # d log(q)/dv = 2 I at q = [0, 0, 0, 1]
    q = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64, requires_grad=True)
    jac = torch.autograd.functional.jacobian(G.so3_log, q)
    expected = torch.cat([2 * torch.eye(3, dtype=F64), torch.zeros(3, 1, dtype=F64)], -1)
    assert_close(jac, expected, 1e-15)
    jac = torch.autograd.functional.jacobian(G.so3_exp, torch.zeros(3, dtype=F64))
    expected = torch.cat([0.5 * torch.eye(3, dtype=F64), torch.zeros(1, 3, dtype=F64)], 0)
    assert_close(jac, expected, 1e-15)


# --------------------------------------------------------------------------------------------
# dtype, device, broadcasting, validation


@pytest.mark.parametrize("group", ["so3", "se3", "sim3"])
def test_float32_matches_float64(group):
    g = GROUPS[group]
    x = tangents(group, [0.0, 1e-9, 1e-4, 0.1, 0.5, 1.0, 3.0, PI - 1e-3], seed=100)
    for fn in ("exp", "jl", "jr", "jl_inv", "jr_inv"):
        out32 = g[fn](x.float())
        assert out32.dtype == F32
        assert_close(out32, g[fn](x), 2e-5)
    T = g["exp"](x)
    out32 = g["log"](T.float())
    assert out32.dtype == F32
    assert_close(out32, g["log"](T), 2e-5)


@pytest.mark.parametrize("group", ["so3", "se3", "sim3"])
def test_leading_dimensions_broadcast(group):
    g = GROUPS[group]
    A = random_elements(group, 6, 110).reshape(2, 3, -1)[:, :1]  # (2, 1, n)
    B = random_elements(group, 6, 111)[:3]  # (3, n)
    C = g["compose"](A, B)
    assert C.shape == (2, 3, g["size"])
    assert_close(C[1, 2], g["compose"](A[1, 0], B[2]), 1e-15)
    p = torch.randn(5, 1, 1, 3, dtype=F64)
    assert g["act"](A, p).shape == (5, 2, 1, 3)
    x = tangents(group, [0.1] * 6, seed=112).reshape(2, 3, -1)
    assert g["jl"](x).shape == (2, 3, g["dim"], g["dim"])
    assert g["adjoint"](g["exp"](x)).shape == (2, 3, g["dim"], g["dim"])
    assert g["exp"](torch.zeros(g["dim"], dtype=F64)).shape == (g["size"],)


def test_no_hard_coded_device():
    # on the meta device any tensor created on the CPU would raise a device mismatch
    m = torch.device("meta")
    xi, zeta = torch.randn(5, 6, device=m), torch.randn(5, 7, device=m)
    p, uv, k = torch.randn(5, 3, device=m), torch.randn(5, 2, device=m), torch.randn(4, device=m)
    T, S = G.se3_exp(xi), G.sim3_exp(zeta)
    outs = [
        G.so3_log(T[:, 3:]), G.so3_from_matrix(G.so3_matrix(T[:, 3:])), G.so3_left_jacobian_inv(p),
        G.se3_log(T), G.se3_left_jacobian_inv(xi), G.se3_adjoint(T), G.se3_matrix(T),
        G.sim3_log(S), G.sim3_left_jacobian_inv(zeta), G.sim3_adjoint(S), G.sim3_matrix(S),
        *G.project_points(T, k, p, jacobians=True),
        *G.project_inverse_depth(T, T, k, k, uv, torch.randn(5, device=m), jacobians=True),
    ]  # fmt: skip
    assert all(o.device.type == "meta" for o in outs)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: G.se3_log(torch.zeros(3, 6)), r"pose must have shape \(\.\.\., 7\), got \(3, 6\)"),
        (lambda: G.so3_exp(torch.zeros(4)), r"phi must have shape \(\.\.\., 3\), got \(4,\)"),
        (lambda: G.so3_log(torch.zeros(2, 3)), r"q must have shape \(\.\.\., 4\)"),
        (lambda: G.so3_compose(torch.zeros(4), torch.zeros(3)), r"b must have shape \(\.\.\., 4\)"),
        (
            lambda: G.so3_from_matrix(torch.zeros(3, 4)),
            r"R must have shape \(\.\.\., 3, 3\), got \(3, 4\)",
        ),
        (lambda: G.se3_exp(torch.zeros(7)), r"xi must have shape \(\.\.\., 6\)"),
        (
            lambda: G.se3_act(torch.zeros(7), torch.zeros(4)),
            r"points must have shape \(\.\.\., 3\)",
        ),
        (lambda: G.se3_from_matrix(torch.zeros(3, 3)), r"T must have shape \(\.\.\., 4, 4\)"),
        (lambda: G.sim3_log(torch.zeros(7)), r"pose must have shape \(\.\.\., 8\)"),
        (lambda: G.sim3_left_jacobian(torch.zeros(6)), r"zeta must have shape \(\.\.\., 7\)"),
        (
            lambda: G.project_points(torch.zeros(7), torch.zeros(3), torch.zeros(3)),
            r"intrinsics must have shape \(\.\.\., 4\)",
        ),
        (
            lambda: G.project_inverse_depth(
                *[torch.zeros(n) for n in (7, 7, 4, 4, 3)], torch.zeros(())
            ),
            r"host_pixels must have shape \(\.\.\., 2\)",
        ),
    ],
)
def test_invalid_shapes_raise_value_error_naming_the_argument(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_non_tensor_input_raises_type_error():
    with pytest.raises(TypeError, match="phi must be a torch.Tensor"):
        G.so3_exp([0.0, 0.0, 0.0])
