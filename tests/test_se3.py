"""SE(3)/SO(3) core against independent ground truth: scipy's matrix exponential of the
twist matrix and scipy's rotations, with round trips at 0, tiny angles and exactly pi."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from relaynav.errors import InputError
from relaynav.geometry.se3 import (check_pose, matrix_from_quat_xyzw, pose_error, quat_xyzw_from_matrix,
                                   se3_exp, skew, so3_log)


def _twist_matrix(twist: np.ndarray) -> np.ndarray:
    X = np.zeros((4, 4))
    w = twist[3:]
    X[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    X[:3, 3] = twist[:3]
    return X


def _random_twists(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for angle in [0.0, 1e-12, 1e-8, 1e-5, 0.3, 1.0, 2.5, np.pi - 1e-6, np.pi]:
        u = rng.normal(size=3)
        out.append(np.concatenate([rng.normal(size=3), angle * u / np.linalg.norm(u)]))
    out += [rng.normal(size=6) for _ in range(n)]
    return out


def test_skew_is_the_cross_product():
    rng = np.random.default_rng(1)
    w, p = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(skew(w) @ p, np.cross(w, p), atol=1e-15)
    np.testing.assert_allclose(skew(w), -skew(w).T, atol=0)


@pytest.mark.parametrize("dt_s", [1.0, 0.01, 0.37])
def test_se3_exp_matches_the_matrix_exponential(dt_s):
    for twist in _random_twists(20):
        np.testing.assert_allclose(se3_exp(twist, dt_s), expm(_twist_matrix(twist) * dt_s), atol=1e-12)


def test_se3_exp_default_duration_is_one_second():
    twist = np.array([0.1, -0.2, 0.3, 0.4, -0.5, 0.6])
    np.testing.assert_array_equal(se3_exp(twist), se3_exp(twist, 1.0))


def test_se3_exp_rotation_is_the_rotation_vector_and_composes():
    rng = np.random.default_rng(2)
    twist = rng.normal(size=6)
    np.testing.assert_allclose(se3_exp(twist)[:3, :3], Rotation.from_rotvec(twist[3:]).as_matrix(), atol=1e-12)
    # A constant twist: two half periods make one period.
    np.testing.assert_allclose(se3_exp(twist, 0.5) @ se3_exp(twist, 0.5), se3_exp(twist), atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 1e-3, 0.5, 2.0, np.pi - 1e-3, np.pi])
def test_so3_log_inverts_the_rotation(angle):
    rng = np.random.default_rng(3)
    for _ in range(10):
        u = rng.normal(size=3)
        rv = angle * u / np.linalg.norm(u)
        R = Rotation.from_rotvec(rv).as_matrix()
        log = so3_log(R)
        assert np.linalg.norm(log) == pytest.approx(angle, abs=1e-9)
        np.testing.assert_allclose(Rotation.from_rotvec(log).as_matrix(), R, atol=1e-9)
        if angle < np.pi - 1e-3:   # away from a half turn the log is unique
            np.testing.assert_allclose(log, rv, atol=1e-9)


def test_so3_log_at_exactly_a_half_turn_about_the_axes():
    for axis in np.eye(3):
        R = Rotation.from_rotvec(np.pi * axis).as_matrix()
        log = so3_log(R)
        assert np.linalg.norm(log) == pytest.approx(np.pi, abs=1e-12)
        assert abs(log @ axis) == pytest.approx(np.pi, abs=1e-12)


def test_quaternions_match_scipy_and_round_trip():
    rng = np.random.default_rng(4)
    rotations = [Rotation.identity(), Rotation.from_rotvec([1e-9, 0, 0])]
    rotations += [Rotation.from_rotvec(np.pi * a) for a in np.eye(3)]
    rotations += [Rotation.from_rotvec(np.pi * np.ones(3) / np.sqrt(3))]
    rotations += list(Rotation.random(50, random_state=5))
    for rot in rotations:
        R = rot.as_matrix()
        q = np.array(quat_xyzw_from_matrix(R))
        q_ref = rot.as_quat()   # scipy's order is (x, y, z, w) too
        q_ref = q_ref if q_ref[3] > 0 or (q_ref[3] == 0 and q @ q_ref > 0) else -q_ref
        assert q[3] >= 0
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
        np.testing.assert_allclose(q, q_ref, atol=1e-12)
        np.testing.assert_allclose(matrix_from_quat_xyzw(q), R, atol=1e-12)
        np.testing.assert_allclose(matrix_from_quat_xyzw(rng.uniform(0.5, 3) * q), R, atol=1e-12)


def test_matrix_from_quaternion_matches_scipy():
    for q in Rotation.random(20, random_state=6).as_quat():
        np.testing.assert_allclose(matrix_from_quat_xyzw(q), Rotation.from_quat(q).as_matrix(), atol=1e-12)


def test_pose_error_and_check_pose():
    T = se3_exp(np.array([0.1, 0.2, -0.3, 0.0, 0.0, np.deg2rad(30)]))
    dp, da = pose_error(T, np.eye(4))
    assert dp == pytest.approx(np.linalg.norm(T[:3, 3]), abs=1e-15)
    assert da == pytest.approx(30.0, abs=1e-9)
    np.testing.assert_array_equal(check_pose(T, "T"), T)
    with pytest.raises(InputError):
        check_pose(np.eye(3), "T")
    with pytest.raises(InputError):
        check_pose(np.diag([1.0, 1.0, -1.0, 1.0]), "T")
