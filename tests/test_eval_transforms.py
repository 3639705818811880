import numpy as np
import pytest

from mambavo.eval.transforms import (matrices_to_poses, matrix_to_quat, orthonormalize,
                                     poses_to_matrices, quat_to_matrix, rotation_angle,
                                     se3_inverse, umeyama)


def random_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    return quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))


def test_quaternion_matrix_round_trip():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    r = quat_to_matrix(q)
    assert np.allclose(r @ np.swapaxes(r, 1, 2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1.0)
    q2 = matrix_to_quat(r)
    # q and -q are the same rotation; matrix_to_quat returns qw >= 0.
    assert np.all(q2[:, 3] >= 0)
    assert np.allclose(np.abs(np.sum(q * q2, axis=1)), 1.0, atol=1e-12)


def test_quaternion_convention_is_xyzw():
    # 90 degrees about +z: x axis goes to y.
    q = np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    r = quat_to_matrix(q)
    assert np.allclose(r @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(matrix_to_quat(r), q)


def test_quat_to_matrix_normalises_and_rejects_zero():
    q = np.array([0.0, 0.0, 0.0, 2.0])
    assert np.allclose(quat_to_matrix(q), np.eye(3))
    with pytest.raises(ValueError):
        quat_to_matrix(np.zeros(4))


def test_poses_round_trip_and_inverse():
    rng = np.random.default_rng(1)
    poses = np.concatenate([rng.normal(size=(20, 3)), rng.normal(size=(20, 4))], 1)
    m = poses_to_matrices(poses)
    back = poses_to_matrices(matrices_to_poses(m))
    assert np.allclose(m, back, atol=1e-12)
    assert np.allclose(se3_inverse(m) @ m, np.eye(4), atol=1e-12)
    with pytest.raises(ValueError):
        poses_to_matrices(np.zeros((3, 6)))


def test_rotation_angle_known_values_and_small_angles():
    for angle in (0.0, 1e-9, 1e-5, 0.3, 2.0, np.pi - 1e-6):
        q = np.array([np.sin(angle / 2), 0, 0, np.cos(angle / 2)])
        assert rotation_angle(quat_to_matrix(q)) == pytest.approx(angle, rel=1e-9, abs=1e-15)


def test_rotation_angle_of_non_orthonormal_matrix_uses_polar_factor():
    rng = np.random.default_rng(2)
    r = random_rotations(rng, 1)[0]
    noisy = r + rng.normal(scale=1e-6, size=(3, 3))
    assert rotation_angle(noisy) == pytest.approx(rotation_angle(orthonormalize(noisy)),
                                                  abs=1e-14)
    assert np.allclose(orthonormalize(noisy), r, atol=1e-5)


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(50, 3))
    r = random_rotations(rng, 1)[0]
    t = rng.normal(size=3)
    y = 2.5 * x @ r.T + t
    r2, t2, s2 = umeyama(x, y, with_scale=True)
    assert np.allclose(r2, r) and np.allclose(t2, t) and s2 == pytest.approx(2.5)
    r3, t3, s3 = umeyama(x, x @ r.T + t, with_scale=False)
    assert s3 == 1.0 and np.allclose(r3, r) and np.allclose(t3, t)


def test_umeyama_handles_reflection_and_degenerate_input():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(30, 3))
    y = x * np.array([1, 1, -1])  # a mirror image: the best rotation, not a reflection
    r, _, _ = umeyama(x, y)
    assert np.linalg.det(r) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="degenerate"):
        umeyama(np.zeros((10, 3)), np.zeros((10, 3)))
    with pytest.raises(ValueError):
        umeyama(np.zeros((1, 3)), np.zeros((1, 3)))
