"""Geometry core against analytic ground truth (synthetic scenes with known poses)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from relaynav.errors import DegenerateGeometryError, InputError
from relaynav.geometry.camera import (check_intrinsics, intrinsics_from_fov, invert_pose, make_pose,
                                      normalize_points, project_points)
from relaynav.geometry.homography import (decompose_homography, decompose_with_normal, epipole_from_parallax,
                                          estimate_collineation, euclidean_homography, fit_homography_dlt,
                                          scaled_depths, transfer_error_px)
from relaynav.geometry.rotations import matrix_from_rotvec, nearest_rotation, rotvec_from_matrix
from relaynav.geometry.synthetic import make_scene
from relaynav.geometry.two_view import detect_motion


def true_pair(scene):
    """(R, b̄, n) of the goal frame seen from the start camera: X_start = R X_goal + b."""
    T_sg = invert_pose(scene.T_goal_start)
    return T_sg[:3, :3], T_sg[:3, 3] / scene.d_goal_m, scene.n_goal


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, np.pi), st.lists(st.floats(-1, 1), min_size=3, max_size=3))
def test_log_exp_round_trip_up_to_pi(angle, axis):
    axis = np.array(axis)
    if np.linalg.norm(axis) < 1e-3:
        axis = np.array([0.0, 0.0, 1.0])
    rv = angle * axis / np.linalg.norm(axis)
    R = matrix_from_rotvec(rv)
    rv2 = rotvec_from_matrix(R)
    assert np.allclose(matrix_from_rotvec(rv2), R, atol=1e-9)
    assert np.linalg.norm(rv2) == pytest.approx(angle, abs=1e-7)


def test_nearest_rotation_projects_noisy_matrix():
    R = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix()
    M = R + 1e-3 * np.random.default_rng(0).normal(size=(3, 3))
    Rn = nearest_rotation(M)
    assert np.allclose(Rn @ Rn.T, np.eye(3), atol=1e-12) and np.linalg.det(Rn) > 0
    assert np.abs(Rn - R).max() < 5e-3


def test_projection_round_trip():
    K = intrinsics_from_fov(640, 480, 60)
    assert K[0, 0] == pytest.approx(240 / np.tan(np.deg2rad(30)))
    T = make_pose(Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix(), [0.1, -0.2, 0.3])
    p = np.array([[0.1, 0.2, 2.0], [-0.3, 0.1, 1.5]])
    x, z = project_points(K, T, p)
    p_cam = (invert_pose(T) @ np.column_stack([p, np.ones(2)]).T).T[:, :3]
    assert np.allclose(z, p_cam[:, 2])
    assert np.allclose(normalize_points(x, K) * z[:, None], p_cam)


def test_check_intrinsics_rejects_bad_K():
    with pytest.raises(InputError, match="singular"):
        check_intrinsics(np.diag([0.0, 1.0, 1.0]))
    with pytest.raises(InputError, match="non-finite"):
        check_intrinsics(np.full((3, 3), np.nan))


@pytest.mark.parametrize("seed", range(8))
def test_dlt_is_exact_and_robust_estimate_finds_the_plane(seed):
    scene = make_scene(seed, rotation_deg=30 + 15 * seed, translation_m=0.3, relief_m=0.4)
    xf, x0 = scene.x_goal_px, scene.x_start_px
    R, b, n = true_pair(scene)
    G_true = scene.K @ (R + np.outer(b, n)) @ np.linalg.inv(scene.K)
    G = fit_homography_dlt(xf[scene.on_plane], x0[scene.on_plane])
    assert transfer_error_px(G, xf[scene.on_plane], x0[scene.on_plane]).max() < 1e-9
    assert np.allclose(G / G[2, 2], G_true / G_true[2, 2], atol=1e-9)
    est = estimate_collineation(xf, x0)
    assert np.array_equal(est.inlier_mask, scene.on_plane)
    assert est.rms_px < 1e-9


@pytest.mark.parametrize("seed", range(8))
def test_decomposition_contains_the_true_pose_and_known_normal_recovers_it(seed):
    scene = make_scene(seed, rotation_deg=20 + 20 * seed, translation_m=0.4)
    R, b, n = true_pair(scene)
    xf, x0 = scene.x_goal_px[scene.on_plane], scene.x_start_px[scene.on_plane]
    G = fit_homography_dlt(xf, x0)
    mf, m0 = normalize_points(xf, scene.K), normalize_points(x0, scene.K)
    H = euclidean_homography(G, scene.K, mf, m0)
    assert np.allclose(H, R + np.outer(b, n), atol=1e-9)  # true scale and sign
    sols = decompose_homography(H, mf, m0)
    assert 1 <= len(sols) <= 2
    assert any(np.allclose(s.R, R, atol=1e-8) and np.allclose(s.b_scaled, b, atol=1e-8)
               and np.allclose(s.n, n, atol=1e-8) for s in sols)
    R2, b2 = decompose_with_normal(H, n)
    assert np.allclose(R2, R, atol=1e-9) and np.allclose(b2, b, atol=1e-9)


def test_epipole_from_parallax_and_scaled_depths():
    scene = make_scene(3, rotation_deg=70, translation_m=0.35, relief_m=0.4)
    R, b, n = true_pair(scene)
    K = scene.K
    xf, x0 = scene.x_goal_px, scene.x_start_px
    G = fit_homography_dlt(xf[scene.on_plane], x0[scene.on_plane])
    e = epipole_from_parallax(G, xf[~scene.on_plane], x0[~scene.on_plane])
    gamma = K @ b
    assert abs(abs(e @ gamma) / np.linalg.norm(gamma) - 1.0) < 1e-9  # same direction
    A = K @ R @ np.linalg.inv(K)
    z0, zf, resid = scaled_depths(A, gamma, x0, xf)
    assert np.allclose(z0, scene.project(scene.T_goal_start)[1] / scene.d_goal_m, rtol=1e-9)
    assert np.allclose(zf, scene.project(np.eye(4))[1] / scene.d_goal_m, rtol=1e-9)
    assert resid.max() < 1e-6


def test_degenerate_inputs_name_the_problem():
    x = np.array([[0, 0], [1, 1], [2, 2], [3, 3], [4, 4.0]]) * 50
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        fit_homography_dlt(x, x + 1)
    # three of four collinear
    x4 = np.array([[0, 0], [100, 0], [200, 0], [50, 80.0]])
    with pytest.raises(DegenerateGeometryError):
        fit_homography_dlt(x4, x4 * 1.1)


def test_motion_detection_from_G0_alone():
    """The tests on G0 in pixel space (no K given) classify the three kinds of motion."""
    rot = make_scene(1, rotation_deg=80, t_start_m=[0, 0, 0], translation_m=0.0)
    tra = make_scene(1, rotvec_deg=[0, 0, 0], t_start_m=[0.2, 0.1, -0.2])
    gen = make_scene(1, rotation_deg=80, translation_m=0.3)
    for scene, kind in ((rot, "rotation"), (tra, "translation"), (gen, "general")):
        G = fit_homography_dlt(scene.x_goal_px[scene.on_plane], scene.x_start_px[scene.on_plane])
        assert detect_motion(G, scene.x_goal_px) == kind
