"""Self-calibration on the way (``calibrate_on_the_way``): the two-view task with K off by
50 % and the plane distance off by 2, no database.

Free camera in PyBullet, ideal (projected) features, or the kinematic camera where the
simulator adds nothing. Truth: the simulator's own K and poses, which the controller never
sees.
"""

import numpy as np
import pytest

from relaynav.errors import InputError
from relaynav.tasks import TaskConfig, run_task
from relaynav.tasks.self_calibrating import OnlineCalibrationSettings

ROLL_AND_SHIFT = (0.1, 0.05, -0.1, 0.0, 0.0, 90.0)  # roll about the optical axis + 0.15 m, goal fronto-parallel
TILTED = (0.22, -0.14, -0.30, 25.0, -20.0, 110.0)  # the orientation to the plane changes along the way


def _task(displacement, mode, seed=1, **kw):
    return TaskConfig(displacement=displacement, robot="free", features="ideal", renderer="tiny", k_error=0.5,
                      depth_error=2.0, seed=seed, gain=10.0, calibrate_on_the_way=mode, **kw)


def _focal_error(K_true, K_px) -> float:
    return max(abs(K_px[0] / K_true[0, 0] - 1), abs(K_px[1] / K_true[1, 1] - 1))


def _switch_steps(s, replans, blend):
    """(largest command step during a switch, the plan's own largest step after the last
    switch: its start, cruise and stop), translation and rotation apart."""
    step_v = np.linalg.norm(np.diff(s.twist_cam[:, :3], axis=0), axis=1)
    step_w = np.linalg.norm(np.diff(s.twist_cam[:, 3:], axis=0), axis=1)
    t1 = s.t_s[1:]
    own = t1 >= replans[-1] + blend
    win = np.zeros(len(t1), bool)
    for tr in replans:
        win |= (t1 >= tr - 1e-9) & (t1 <= tr + blend)
    return (step_v[win].max(), step_w[win].max()), (step_v[own].max(), step_w[own].max())


def test_auto_calibrates_by_a_turn_and_tracks_within_8_px_over_the_whole_run():
    """K 50 % off and d x2 on a tilted path: the plan made with that K loses its image
    trajectory by tens of pixels; auto turns the camera first, finds K to 2 %, and every
    plan of the run is tracked within 8 px (the turn follows no image reference)."""
    r = run_task(_task(TILTED, "auto"))
    m, c, s = r.metrics, r.calibration, r.servo
    assert m.status == "converged", r.message
    assert m.max_tracking_error_px < 8.0
    assert m.final_error_px < 0.5 and m.final_position_error_m < 1e-3
    assert c["accepted_t_s"] is not None and _focal_error(r.K_true, c["K_final_px"]) < 0.02
    assert abs(c["K_user_px"][0] / r.K_true[0, 0] - 1) == pytest.approx(0.5)  # the user's K was 50 % off
    events = [e["event"] for e in c["events"]]
    assert events[0] == "start" and "excursion_end" in events
    # auto turns back once K is confirmed: the turn is short, the full cone would take 11.6 s
    # (then the probe of the plane's distance, out and back at half the speed limit, and a hold)
    turn_end = next(e["t_s"] for e in c["events"] if e["event"] == "excursion_end")
    st = OnlineCalibrationSettings()
    assert turn_end - (2 * 1.5 * st.probe_m / (st.probe_speed * 0.1) + st.settle_s) < 6.0
    # the tracking error is of the plans only: undefined during the turn, defined after it
    assert np.all(np.isnan(s.tracking_error_px[s.t_s < turn_end - 0.05]))
    assert np.all(np.isfinite(s.tracking_error_px[s.t_s > turn_end + 0.05]))
    # no velocity jump at a switch: the largest command step there is within 2x the plan's own
    replans = [e["t_s"] for e in c["events"] if e["replanned"]]
    assert 1 <= len(replans) <= 5 and c["n_replans"] <= 5
    (sv, sw), (ov, ow) = _switch_steps(s, replans, OnlineCalibrationSettings().blend_s)
    assert sv <= 2 * ov and sw <= 2 * ow


def test_the_plane_distance_is_measured_by_a_probe_and_the_plans_use_it():
    """d given x2: images alone do not show the metric distance, the robot's reports of its
    camera's displacement do. After the turn the camera moves back along its optical axis
    and returns; from those views (with the self-calibrated K) and the distances the
    robot says it moved, the distance is within 2 % of the simulator's plane distance,
    the plans after the turn use it, and the plan is tracked as with the true d (the same
    run with d x2 kept: 1.25 px, measured)."""
    r = run_task(_task(TILTED, "auto"))
    m, c, s = r.metrics, r.calibration, r.servo
    assert m.status == "converged", r.message
    assert m.final_error_px < 0.5 and m.final_position_error_m < 1e-3
    assert c["d_user_m"] == pytest.approx(2 * r.d_true_m)  # the user's distance was 2x off
    assert c["d_source"] == "probe" and abs(c["d_final_m"] / r.d_true_m - 1) < 0.02
    measured = next(e for e in c["events"] if e["event"] == "distance_measured")
    plans = [e for e in c["events"] if e["replanned"]]
    assert plans and all(e["t_s"] >= measured["t_s"] and e["d_m"] == c["d_final_m"] for e in plans)
    assert all(e["d_m"] == c["d_user_m"] for e in c["events"] if e["t_s"] < measured["t_s"])
    assert m.max_tracking_error_px < 0.3
    # the probe, between the turn's confirmation and the measurement, is a pure translation
    # along the camera's optical axis (the simulator's poses): 4 cm back and return
    t0 = next(e["t_s"] for e in c["events"] if e["event"] == "confirmed")
    k = np.flatnonzero((s.t_s > t0) & (s.t_s <= measured["t_s"]))
    T = s.T_world_cam[k]
    moving = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) > 1e-6
    first = k[0] + np.flatnonzero(moving)[0]  # the probe starts when the camera starts translating
    probe = s.T_world_cam[first:k[-1] + 1]
    back = (probe[:, :3, 3] - probe[0, :3, 3]) @ probe[0, :3, 2]
    assert back.min() == pytest.approx(-OnlineCalibrationSettings().probe_m, rel=0.02)
    assert np.allclose(probe[:, :3, :3], probe[0, :3, :3], atol=1e-6)
    off_axis = (probe[:, :3, 3] - probe[0, :3, 3]) - np.outer(back, probe[0, :3, 2])
    assert np.abs(off_axis).max() < 1e-6 and abs(back[-1]) < 1e-4


def test_with_half_a_pixel_of_noise_the_estimate_stays_within_2_percent():
    """0.5 px of Gaussian noise on every feature: the turn goes on until the estimate's
    1-sigma is below 1 % (measured: accepted 1.0 % off, refined on the path to 0.3 %); the
    focal length ends within 2 %, the principal point within 5 px, the tracking error stays
    under 8 px and the camera ends within 2 mm of the goal. (The loop's 0.5 px convergence
    test cannot be met: the noise alone is 0.6 px on average.)"""
    r = run_task(_task(ROLL_AND_SHIFT, "auto", seed=0, noise_px=0.5, max_time_s=16.0))
    m, c = r.metrics, r.calibration
    assert c["accepted_t_s"] is not None
    assert _focal_error(r.K_true, c["K_final_px"]) < 0.02
    assert max(abs(c["K_final_px"][2] - r.K_true[0, 2]), abs(c["K_final_px"][3] - r.K_true[1, 2])) < 5.0
    assert m.max_tracking_error_px < 8.0
    assert m.final_position_error_m < 2e-3 and m.final_rotation_error_deg < 0.2


def test_noisy_features_at_the_image_border_keep_in_view_and_determine_K():
    """The tilted start with 0.5 px of noise: its 45 points lie in a 130 px strip at the
    image's right border. The cone about the start orientation pushes 70 % of them out before
    the noisy views determine K (the user's K, 50 % off, then lost the features on the way);
    the second cone, tilted towards them, keeps them in view, its views determine the focal
    length to 2 % of the simulator's, and the plan from the mean of a hold at rest brings
    the camera within 2 mm of the goal with the tracking error under 8 px. (The loop's
    0.5 px convergence test cannot be met: the noise alone is 0.6 px on average.)"""
    r = run_task(_task(TILTED, "auto", noise_px=0.5, max_time_s=30.0))
    m, c, s = r.metrics, r.calibration, r.servo
    events = [e["event"] for e in c["events"]]
    assert events.count("excursion_cut") == 1 and "excursion_end" in events, events
    second = next(e["t_s"] for e in c["events"] if e["event"] == "excursion_recentred")
    turn_end = next(e["t_s"] for e in c["events"] if e["event"] == "excursion_end")
    n_start = int(np.isfinite(s.s_px[0, :, 0]).sum())
    in_second = (s.t_s >= second) & (s.t_s <= turn_end)
    assert np.isfinite(s.s_px[in_second, :, 0]).sum(axis=1).min() >= 0.7 * n_start
    assert c["accepted_t_s"] is not None and _focal_error(r.K_true, c["K_final_px"]) < 0.02
    assert max(abs(c["K_final_px"][2] - r.K_true[0, 2]), abs(c["K_final_px"][3] - r.K_true[1, 2])) < 5.0
    assert m.max_tracking_error_px < 8.0
    assert m.final_position_error_m < 2e-3 and m.final_rotation_error_deg < 0.2


def test_a_roll_and_shift_is_calibrated_by_the_turn():
    """A roll about the optical axis of a fronto-parallel view never changes the orientation
    to the plane: the path's own views do not determine K, the turn does."""
    r = run_task(_task(ROLL_AND_SHIFT, "auto", seed=0))
    m, c = r.metrics, r.calibration
    assert m.status == "converged", r.message
    assert m.max_tracking_error_px < 8.0 and m.final_error_px < 0.5
    assert c["accepted_t_s"] is not None and _focal_error(r.K_true, c["K_final_px"]) < 0.02


def _tilted_kinematic_scene():
    """The tilted start on a kinematic camera: ``(K, K_user (50 % off), P (m, 3) plane points
    0.45 m ahead of the goal camera, x_goal_px, T_world_start, plan made with K_user and
    d 0.9 m)``, the points in view at the start."""
    from relaynav.geometry.camera import intrinsics_from_fov, make_pose, project_points
    from relaynav.geometry.rotations import matrix_from_rotvec_deg
    from relaynav.geometry.synthetic import perturb_intrinsics
    from relaynav.planning import plan_two_view

    K = intrinsics_from_fov(640, 480, 60.0)
    K_user = perturb_intrinsics(K, 0.5, 1)
    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(-0.2, 0.2, 60), rng.uniform(-0.15, 0.15, 60), np.full(60, 0.45)])  # goal frame
    T_start = make_pose(matrix_from_rotvec_deg(TILTED[3:]), TILTED[:3])
    x_goal, x_start = project_points(K, np.eye(4), P)[0], project_points(K, T_start, P)[0]
    ok = np.all((x_start > 8) & (x_start < [632, 472]), axis=1)
    P, x_goal, x_start = P[ok], x_goal[ok], x_start[ok]
    plan = plan_two_view(x_start, x_goal, K_user, d_goal=0.9, on_behind="drop")
    return K, K_user, P, x_goal, T_start, plan


def test_a_turn_too_small_to_determine_K_says_the_user_K_is_kept():
    """A 1 deg turn with 0.5 px of noise on the features does not determine K (the refusal
    rules refuse it; exact features would): the plan is made with the user's K and the
    report says so. Kinematic camera: only the calibration matters here."""
    from relaynav.servo.controllers import ServoGains
    from relaynav.servo.kinematic import IdealFeatures, KinematicCamera
    from relaynav.servo.loop import ServoConfig, run_servo
    from relaynav.tasks.self_calibrating import wrap_with_online_calibration

    K, K_user, P, x_goal, T_start, plan = _tilted_kinematic_scene()
    gains = ServoGains(gain=10.0, v_max=0.1, w_max=0.6)
    ctrl, _, calib = wrap_with_online_calibration(
        "auto", plan, None, x_goal[plan.kept_rows], K_user, 0.9, (640, 480), criterion="energy", plan_v_max=0.06,
        plan_w_max=0.36, gains=gains, period_s=0.04, plan_end_s=0.0,
        settings=OnlineCalibrationSettings(excursion_tilt_deg=1.0, keep_px=2.0))
    run_servo(KinematicCamera(T_start), IdealFeatures(P[plan.kept_rows], K, 640, 480, noise_px=0.5),
              ctrl,
              ServoConfig(max_time_s=2.0), T_world_goal=np.eye(4))
    rep = calib.report().to_dict()
    assert rep["accepted_t_s"] is None and rep["n_replans"] == 0
    assert rep["K_final_px"] == rep["K_user_px"]
    assert "user's K was kept" in rep["note"]
    assert any(e["event"] == "kept_user_K" and e["replanned"] for e in rep["events"])
    assert rep["n_refused"] == rep["n_estimates"] > 0  # the refusal rules, not a shortcut, decided
    # no K, no probe: a distance measured with the user's K would be as wrong as it
    assert rep["d_source"] == "user" and rep["d_final_m"] == rep["d_user_m"] == 0.9
    assert "K not determined" in rep["d_note"]


def test_a_pure_roll_needs_no_calibration():
    """A pure rotation's plan does not depend on K (spec section 3): nothing is done. (The
    control law's interaction matrix still does: with seed 1's K the servo loses the points.)"""
    r = run_task(_task((0.0, 0.0, 0.0, 0.0, 0.0, 120.0), "auto", seed=0))
    assert r.metrics.status == "converged", r.message
    assert r.metrics.final_rotation_error_deg < 0.1
    c = r.calibration
    assert [e["event"] for e in c["events"]] == ["not_needed"] and "does not depend on K" in c["note"]


def test_bad_mode_is_refused():
    with pytest.raises(InputError, match="calibrate_on_the_way"):
        TaskConfig(calibrate_on_the_way="always")
    with pytest.raises(InputError, match="excursion_speed"):
        OnlineCalibrationSettings(excursion_speed=0.0)


def test_the_log_keeps_each_plan_and_its_plan_is_the_one_followed_to_the_goal(tmp_path):
    """A calibrated run's log holds every plan: the first (the user's K, never followed)
    and the one made after the turn with the calibrated K, which the reader gives as the
    run's plan: it starts where the camera was when it took over and ends at the goal
    (the plane distance right here, so the plan's poses are metric: judged against the
    simulator's poses), its image trajectory starting at the image seen then."""
    from relaynav.logs import read_run_log

    path = tmp_path / "calibrated.mcap"
    cfg = TaskConfig(displacement=ROLL_AND_SHIFT, robot="free", features="ideal", renderer="tiny", k_error=0.5,
                     seed=1, gain=10.0, calibrate_on_the_way="auto")
    r = run_task(cfg, log_path=path)
    assert r.metrics.status == "converged", r.message
    switches = [e["t_s"] for e in r.calibration["events"] if e["replanned"]]
    log = read_run_log(path)
    assert log.plan_start_s == pytest.approx((0.0, *switches))
    # the log's calibration report carries the plane distance used, its std and source
    cal = log.calibration
    assert cal["d_source"] == "probe" and abs(cal["d_final_m"] / r.d_true_m - 1) < 0.02
    assert cal["d_final_std_m"] is not None and cal["d_user_m"] == pytest.approx(r.d_true_m)
    k = int(np.argmin(np.abs(log.t_s - switches[-1])))
    c_plan, c_then = log.planned_T_world_cam[:, :3, 3], log.T_world_cam[k, :3, 3]
    assert np.linalg.norm(c_plan[0] - c_then) < 2e-3
    assert np.linalg.norm(c_plan[-1] - r.T_world_goal[:3, 3]) < 1e-3
    assert log.planned_t_s[0] == pytest.approx(switches[-1])
    s0 = log.planned_s_star_px[0]
    ok = np.isfinite(s0).all(axis=1)
    assert ok.sum() >= 8 and np.nanmax(np.abs(s0[ok] - log.s_px[k][ok])) < 1.0


def _kinematic_turn(probe_distance, observe):
    """The calibrating turn alone (``turn_only``) of a kinematic camera at the tilted start,
    K 50 % off, the plane 0.45 m from the goal camera (its reference image), d given 0.9 m."""
    from relaynav.servo.controllers import ServoGains
    from relaynav.servo.kinematic import IdealFeatures, KinematicCamera
    from relaynav.tasks.self_calibrating import SelfCalibratingController

    K, K_user, P, x_goal, T_start, plan = _tilted_kinematic_scene()
    rows = plan.kept_rows
    ctrl = SelfCalibratingController(plan, x_goal[rows], K_user, 0.9, (640, 480), criterion="energy",
                                     plan_v_max=0.06, plan_w_max=0.36,
                                     gains=ServoGains(gain=10.0, v_max=0.1, w_max=0.6), period_s=0.04,
                                     turn_only=True, probe_distance=probe_distance)
    cam, feats, t = KinematicCamera(T_start), IdealFeatures(P[rows], K, 640, 480), 0.0
    while not ctrl.turn_over and t < 20.0:
        T = cam.T_world_cam()
        s, valid = feats.measure(T)
        if observe:
            ctrl.observe_robot(t, T)
        cam.apply_camera_twist(ctrl.command(t, s, valid).twist_cam, 0.04)
        t += 0.04
    return ctrl, cam, T_start


def test_the_turn_alone_can_probe_the_distance_and_keeps_the_user_s_without_poses():
    """A relay run's turn (``turn_only``) may probe too (``probe_distance``): the distance of
    its reference camera within 2 % of the truth, the camera back where the probe started;
    a controller never told the robot's poses keeps the user's distance and says why."""
    ctrl, cam, T_start = _kinematic_turn(True, True)
    assert ctrl.turn_over
    rep = ctrl.report()
    assert rep.d_source == "probe" and abs(rep.d_final_m / 0.45 - 1) < 0.02, rep.d_note
    assert np.linalg.norm(cam.T_world_cam()[:3, 3] - T_start[:3, 3]) < 1e-6  # a turn about the centre, a probe back
    ctrl, _, _ = _kinematic_turn(True, False)
    rep = ctrl.report()
    assert ctrl.turn_over and rep.d_source == "user" and rep.d_final_m == 0.9
    assert "did not report its camera pose" in rep.d_note
