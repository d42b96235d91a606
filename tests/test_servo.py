"""Control laws in a kinematic loop (exact twist integration, true projections)."""

import numpy as np
import pytest

from relaynav.geometry.camera import intrinsics_from_fov, project_points
from relaynav.geometry.synthetic import make_scene
from relaynav.planning import plan_two_view
from relaynav.servo import (IBVSController, PBVSController, PlannedController, ServoConfig, ServoGains,
                            interaction_matrix, limit_twist, run_servo)
from relaynav.geometry.se3 import se3_exp
from relaynav.metrics import compute_run_metrics
from relaynav.servo.kinematic import IdealFeatures, KinematicCamera

W, H = 640, 480


def metrics_of(res, scene, controller):
    T = res.T_world_cam
    return compute_run_metrics(res.t_s, T[:, :3, 3], T[:, :3, :3], res.s_px, res.s_star_px, scene.x_goal_px,
                               np.eye(4), W, H, status=res.status, controller=controller, features="ideal")


def test_interaction_matrix_matches_motion_of_projected_points():
    K = intrinsics_from_fov(W, H, 60)
    rng = np.random.default_rng(0)
    p_cam = np.column_stack([rng.uniform(-0.4, 0.4, (10, 2)), rng.uniform(0.8, 1.5, 10)])
    x, z = project_points(K, np.eye(4), p_cam)
    L = interaction_matrix(x, z, K)
    for _ in range(5):
        tw = rng.normal(size=6) * [0.1, 0.1, 0.1, 0.3, 0.3, 0.3]
        dt = 1e-6
        x2, _ = project_points(K, se3_exp(tw, dt), p_cam)
        assert np.allclose((x2 - x).ravel() / dt, L @ tw, rtol=1e-4, atol=1e-3)


def test_limit_twist_scales_whole_vector():
    tw, sat = limit_twist(np.array([0.3, 0, 0, 0, 0, 2.0]), 0.1, 0.5)
    assert sat and np.linalg.norm(tw[:3]) <= 0.1 + 1e-12 and np.linalg.norm(tw[3:]) <= 0.5 + 1e-12
    assert np.allclose(tw / np.linalg.norm(tw), np.array([0.3, 0, 0, 0, 0, 2.0]) / np.linalg.norm([0.3, 2.0]))


@pytest.mark.parametrize("criterion", ["energy", "acceleration"])
def test_planned_controller_tracks_the_straight_line(criterion):
    scene = make_scene(3, rotation_deg=150, translation_m=0.35, n_off=5)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K, d_goal=scene.d_goal_m, criterion=criterion)
    cfg = ServoConfig(dt_s=0.04, max_time_s=30)
    ctrl = PlannedController(plan, scene.K, ServoGains(gain=5.0), duration_s=12.0, period_s=cfg.dt_s)
    res = run_servo(KinematicCamera(scene.T_goal_start), IdealFeatures(scene.p_goal, scene.K, W, H), ctrl, cfg,
                    T_world_goal=np.eye(4), plan_end_s=ctrl.duration_s)
    m = metrics_of(res, scene, "planned")
    assert res.status == "converged", res.message
    assert m.max_tracking_error_px < 0.5
    assert m.final_error_px < 0.5
    assert m.straight_line_deviation < 0.02
    assert m.final_rotation_error_deg < 0.5


def test_large_roll_classical_ibvs_retreats_or_fails_planned_does_not():
    """160 deg about the optical axis plus a small translation (paper section 6)."""
    scene = make_scene(5, rotvec_deg=[0, 0, 160], t_start_m=[0.06, -0.04, 0.05], n_off=0, tilt_deg=0)
    cfg = ServoConfig(dt_s=0.04, max_time_s=40)
    gains = ServoGains(gain=3.0, v_max=0.3, w_max=0.8)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K, d_goal=scene.d_goal_m, normal_prior=[0, 0, 1])
    runs = {}
    for ctrl in (PlannedController(plan, scene.K, gains, duration_s=8.0, period_s=cfg.dt_s),
                 IBVSController(scene.x_goal_px, plan.depths(1.0), scene.K, gains, at="goal"),
                 IBVSController(scene.x_goal_px, plan.depths(1.0), scene.K, gains, at="current")):
        res = run_servo(KinematicCamera(scene.T_goal_start), IdealFeatures(scene.p_goal, scene.K, W, H), ctrl, cfg,
                        T_world_goal=np.eye(4), plan_end_s=getattr(ctrl, "duration_s", 0.0))
        # distance of the camera behind the goal along the goal's optical axis (retreat > 0)
        retreat = float(np.max(-res.T_world_cam[:, 2, 3]))
        runs[ctrl.name] = (res, metrics_of(res, scene, ctrl.name), retreat)
    res, m, retreat = runs["planned"]
    assert res.status == "converged" and m.straight_line_deviation < 0.05 and retreat < 0.05
    for name in ("ibvs", "ibvs-current"):
        res_b, m_b, retreat_b = runs[name]
        assert res_b.status != "converged" or retreat_b > 0.3 or m_b.path_length_m > 3 * m.path_length_m, name


def test_pbvs_moves_on_a_straight_line():
    scene = make_scene(2, rotation_deg=80, translation_m=0.3, n_off=8)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K)
    ctrl = PBVSController(scene.x_goal_px, scene.K, scene.d_goal_m, ServoGains(gain=1.0),
                          normal_prior=plan.geometry.n)
    res = run_servo(KinematicCamera(scene.T_goal_start), IdealFeatures(scene.p_goal, scene.K, W, H), ctrl,
                    ServoConfig(dt_s=0.04, max_time_s=30), T_world_goal=np.eye(4))
    m = metrics_of(res, scene, "pbvs")
    assert res.status == "converged", res.message
    assert m.straight_line_deviation < 0.02


def test_timeout_and_features_lost_statuses():
    scene = make_scene(3, rotation_deg=60, translation_m=0.3)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K)
    ctrl = PlannedController(plan, scene.K, ServoGains(), duration_s=10.0, period_s=0.04)
    res = run_servo(KinematicCamera(scene.T_goal_start), IdealFeatures(scene.p_goal, scene.K, W, H), ctrl,
                    ServoConfig(dt_s=0.04, max_time_s=2.0), T_world_goal=np.eye(4), plan_end_s=10.0)
    assert res.status == "timeout" and res.t_s[-1] <= 2.0 + 1e-9
    # The same task seen by a camera whose true image is a quarter as large: points leave it.
    res = run_servo(KinematicCamera(scene.T_goal_start), IdealFeatures(scene.p_goal, scene.K, W // 2, H // 2), ctrl,
                    ServoConfig(dt_s=0.04, max_time_s=20, min_features=30), T_world_goal=np.eye(4), plan_end_s=10.0)
    assert res.status == "features_lost" and "features left" in res.message

