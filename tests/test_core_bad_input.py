"""Every function of `mambavo._core` rejects bad input with a clear Python exception."""

import numpy as np
import pytest

from mambavo import _core as core

N = 3
POSE = np.tile([0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0], (N, 1))
SIM3 = np.tile([0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0, 2.0], (N, 1))
QUAT = np.tile([0.0, 0.0, 0.0, 1.0], (N, 1))
K = np.tile([300.0, 300.0, 160.0, 120.0], (N, 1))


def vec(n):
    return np.full((N, n), 0.1)


# name -> (function, valid positional arguments); every argument is mutated in turn.
FUNCTIONS = {
    "so3_exp": (core.so3_exp, [vec(3)]),
    "so3_log": (core.so3_log, [QUAT]),
    "so3_compose": (core.so3_compose, [QUAT, QUAT]),
    "so3_inverse": (core.so3_inverse, [QUAT]),
    "so3_act": (core.so3_act, [QUAT, vec(3)]),
    "so3_matrix": (core.so3_matrix, [QUAT]),
    "so3_from_matrix": (core.so3_from_matrix, [np.tile(np.eye(3), (N, 1, 1))]),
    "so3_adjoint": (core.so3_adjoint, [QUAT]),
    "so3_left_jacobian": (core.so3_left_jacobian, [vec(3)]),
    "so3_right_jacobian": (core.so3_right_jacobian, [vec(3)]),
    "so3_left_jacobian_inv": (core.so3_left_jacobian_inv, [vec(3)]),
    "so3_right_jacobian_inv": (core.so3_right_jacobian_inv, [vec(3)]),
    "se3_exp": (core.se3_exp, [vec(6)]),
    "se3_log": (core.se3_log, [POSE]),
    "se3_compose": (core.se3_compose, [POSE, POSE]),
    "se3_inverse": (core.se3_inverse, [POSE]),
    "se3_act": (core.se3_act, [POSE, vec(3)]),
    "se3_matrix": (core.se3_matrix, [POSE]),
    "se3_adjoint": (core.se3_adjoint, [POSE]),
    "se3_left_jacobian": (core.se3_left_jacobian, [vec(6)]),
    "se3_right_jacobian": (core.se3_right_jacobian, [vec(6)]),
    "se3_left_jacobian_inv": (core.se3_left_jacobian_inv, [vec(6)]),
    "se3_right_jacobian_inv": (core.se3_right_jacobian_inv, [vec(6)]),
    "sim3_exp": (core.sim3_exp, [vec(7)]),
    "sim3_log": (core.sim3_log, [SIM3]),
    "sim3_compose": (core.sim3_compose, [SIM3, SIM3]),
    "sim3_inverse": (core.sim3_inverse, [SIM3]),
    "sim3_act": (core.sim3_act, [SIM3, vec(3)]),
    "sim3_adjoint": (core.sim3_adjoint, [SIM3]),
    "sim3_left_jacobian": (core.sim3_left_jacobian, [vec(7)]),
    "sim3_right_jacobian": (core.sim3_right_jacobian, [vec(7)]),
    "sim3_left_jacobian_inv": (core.sim3_left_jacobian_inv, [vec(7)]),
    "sim3_right_jacobian_inv": (core.sim3_right_jacobian_inv, [vec(7)]),
    "project_points": (core.project_points, [POSE, K, vec(3) + [0, 0, 3]]),
    "project_inverse_depth": (
        core.project_inverse_depth,
        [POSE, POSE, K, K, np.full((N, 2), 100.0), np.full(N, 0.5)],
    ),
}


def test_every_geometry_binding_is_covered():
    """Every Lie-group and projection binding is here (the solvers have their own tests)."""
    prefixes = ("so3_", "se3_", "sim3_", "project_")
    exposed = {n for n in dir(core) if n.startswith(prefixes) and callable(getattr(core, n))}
    assert exposed == set(FUNCTIONS)


@pytest.mark.parametrize("name", sorted(FUNCTIONS))
def test_valid_input_works(name):
    fn, args = FUNCTIONS[name]
    out = fn(*args)
    arrays = out if isinstance(out, list) else [out]
    for a in arrays:
        assert a.shape[0] == N and np.isfinite(a).all()


def mutations(arg):
    """(label, bad value, expected exception) for one valid argument."""
    yield "list", arg.tolist(), TypeError
    yield "float32", arg.astype(np.float32), TypeError
    yield "int64", arg.astype(np.int64), TypeError
    yield "empty", arg[:0], ValueError
    wrong = np.concatenate([arg, arg[..., :1]], axis=-1) if arg.ndim > 1 else arg[:, None]
    yield "wrong shape", wrong, ValueError
    yield "extra dims", arg[None, None], ValueError
    nan = arg.copy()
    nan.flat[0] = np.nan
    yield "nan", nan, ValueError
    inf = arg.copy()
    inf.flat[-1] = np.inf
    yield "inf", inf, ValueError
    doubled = np.repeat(arg, 2, axis=0)
    yield "non-contiguous", doubled[::2], ValueError


CASES = [
    (name, i, label, bad, exc)
    for name, (_, args) in FUNCTIONS.items()
    for i, arg in enumerate(args)
    for label, bad, exc in mutations(arg)
]


@pytest.mark.parametrize(
    "name,index,label,bad,exc", CASES, ids=[f"{c[0]}-arg{c[1]}-{c[2]}" for c in CASES]
)
def test_bad_input_raises(name, index, label, bad, exc):
    fn, args = FUNCTIONS[name]
    args = list(args)
    args[index] = bad
    with pytest.raises(exc) as info:
        fn(*args)
    message = str(info.value)
    assert len(message) > 10
    if label == "non-contiguous":
        assert "contiguous" in message
    if label in ("nan", "inf"):
        assert "finite" in message


@pytest.mark.parametrize(
    "fn,args,fragment",
    [
        (core.so3_log, [np.array([[0.0, 0.0, 0.0, 2.0]])], "unit quaternion"),
        (core.se3_log, [np.array([[0.0, 0, 0, 0, 0, 0, 0]])], "unit quaternion"),
        (core.sim3_log, [np.array([[0.0, 0, 0, 0, 0, 0, 1, 0]])], "scale"),
        (core.sim3_inverse, [np.array([[0.0, 0, 0, 0, 0, 0, 1, -1]])], "scale"),
        (core.sim3_exp, [np.array([[0.0, 0, 0, 0, 0, 0, 800.0]])], "log-scale"),
        (core.project_points, [POSE, np.tile([0.0, 300, 160, 120], (N, 1)), vec(3)], "fx"),
        (core.project_points, [POSE, np.tile([300.0, -1, 160, 120], (N, 1)), vec(3)], "fy"),
        (core.project_points, [POSE, K, np.zeros((N + 1, 3))], "matching lengths"),
        (core.so3_compose, [QUAT, np.tile(QUAT, (2, 1))], "matching lengths"),
        (core.so3_from_matrix, [np.tile(2 * np.eye(3), (N, 1, 1))], "rotation"),
        (core.so3_from_matrix, [np.tile(-np.eye(3), (N, 1, 1))], "rotation"),
    ],
)
def test_domain_errors(fn, args, fragment):
    with pytest.raises(ValueError, match=fragment):
        fn(*args)


def test_single_rows_and_broadcasting():
    single = core.se3_exp(np.array([0.1, 0.2, 0.3, 0.0, 0.0, 0.1]))
    assert single.shape == (7,)
    pts = np.arange(12.0).reshape(4, 3)
    out = core.se3_act(single, pts)
    assert out.shape == (4, 3)
    for i in range(4):
        assert np.allclose(out[i], core.se3_act(single, pts[i]))


def test_large_batches_match_small_ones():
    """Long batches run in parallel; the result must not depend on it."""
    rng = np.random.default_rng(0)
    xi = rng.normal(size=(5000, 6))
    big = core.se3_exp(xi)
    small = np.stack([core.se3_exp(x) for x in xi[:50]])
    assert np.array_equal(big[:50], small)
