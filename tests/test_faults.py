"""Faults injected into simulated runs, and the servo's answers (relaynav.sim.faults, relaynav.servo.safety).

The truths are the simulator's: the features' true image positions (the rendered depth
says which the occluder hides), the camera poses, the joints; and analytic limits for
the safe stop.
"""

from __future__ import annotations

import numpy as np
import pytest

from relaynav.errors import InputError
from relaynav.logs.plots import fault_intervals_s, write_review_plots
from relaynav.logs.reader import read_run_log
from relaynav.servo.safety import SafetyLimits, decelerate
from relaynav.sim.faults import FaultSpec, apply_image_faults, parse_faults
from relaynav.tasks import TaskConfig, run_task

DT = 0.04
# a small task: 90 deg about the optical axis and 0.15 m, the free camera, ideal features
BASE = dict(robot="free", features="ideal", renderer="tiny", width_px=320, height_px=240, max_time_s=12.0,
            n_ideal_points=40)


def test_fault_options_parse_and_bad_ones_are_named():
    spec = parse_faults(["occlusion=0.3", "dropout=0.1", "latency=2", "noise=5", "light=0.2"], seed=4)
    assert spec == FaultSpec(occlusion=0.3, dropout=0.1, latency_steps=2, noise_grey=5.0, light=0.2, seed=4)
    assert parse_faults(["occlusion=1:stay"]).occlusion_stays
    for bad, word in (("smoke=1", "smoke"), ("dropout=1.5", "dropout"), ("latency=2.5", "latency"),
                      ("noise=x", "'x'"), ("dropout=0.1:stay", "flag")):
        with pytest.raises(InputError, match=word):
            parse_faults([bad])
    with pytest.raises(InputError, match="already"):
        parse_faults(["noise=5", "noise=6"])
    with pytest.raises(InputError, match="fault"):
        TaskConfig(faults=("latency=-1",))


def test_image_faults_follow_their_formula():
    rgb = np.full((4, 4, 3), 128, np.uint8)
    out = apply_image_faults(rgb, 1.2, 0.8, 0.0, np.random.default_rng(0))
    assert np.all(out == np.uint8(round(255 * 1.2 * (128 / 255) ** 0.8)))
    noisy = apply_image_faults(np.full((200, 200, 3), 128, np.uint8), 1.0, 1.0, 5.0, np.random.default_rng(0))
    assert abs(float(noisy.std()) - 5.0) < 0.2


def test_safe_stop_decelerates_within_the_limits():
    lim = SafetyLimits(a_max_m_s2=0.5, alpha_max_rad_s2=3.0)
    tw = np.array([0.06, -0.08, 0.0, 0.36, 0.0, -0.48])  # |v| = 0.1 m/s, |w| = 0.6 rad/s
    seq = [tw]
    while np.any(seq[-1]):
        seq.append(decelerate(seq[-1], lim, DT))
        assert len(seq) < 100
    seq = np.array(seq)
    dv = np.linalg.norm(np.diff(seq[:, :3], axis=0), axis=1)
    dw = np.linalg.norm(np.diff(seq[:, 3:], axis=0), axis=1)
    assert np.all(dv <= 0.5 * DT + 1e-12) and np.all(dw <= 3.0 * DT + 1e-12)
    # the direction is kept: every twist of the stop is a multiple of the first
    assert np.allclose(np.cross(seq[1:-1, :3], tw[:3]), 0) and np.allclose(np.cross(seq[1:-1, 3:], tw[3:]), 0)
    # analytic duration: 0.1 / 0.5 = 0.6 / 3 = 0.2 s = 5 periods
    assert len(seq) - 1 == 5


def _run(tmp_path, faults, **kw):
    log = tmp_path / "run.mcap"
    r = run_task(TaskConfig(**{**BASE, **kw}, faults=tuple(faults)), log_path=log)
    return r, read_run_log(log)


@pytest.mark.parametrize("fault", ["occlusion=0.3", "dropout=0.1", "latency=2"])
def test_each_fault_at_its_lower_level_converges(tmp_path, fault):
    r, log = _run(tmp_path, [fault])
    m = r.metrics
    assert m.status == "converged", r.message
    assert m.final_error_px < 0.5
    # the camera followed the plan: the TRUE features (projected from the true pose) stay near it
    assert m.true_tracking_error_max_px < 3.0
    assert log.fault_spec is not None and len(log.faults) == log.steps
    n = log.s_goal_px.shape[0]
    if fault.startswith("occlusion"):
        # the scene's occluder really hid features (the rendered depth, against each point's)
        hidden = log.fault_series("hidden")
        assert 0.15 * n <= hidden.max() <= 0.6 * n
        assert np.any(hidden == 0) and hidden[-1] == 0            # it came and went
        # hidden features were not measured, and came back once it left
        valid = np.isfinite(log.s_px[:, :, 0]).sum(axis=1)
        k = int(np.argmax(hidden))
        assert valid[k] <= n - hidden[k] and valid[-1] == n
        # the review figures shade the occluder's time in place: the schedule's (30 % to 55 % of the plan)
        (a, b), = fault_intervals_s(log)["occluded"]
        assert abs(a - 0.3 * r.plan_duration_s) <= DT + 1e-9 and abs(b - 0.55 * r.plan_duration_s) <= 2 * DT
        paths = write_review_plots(log, tmp_path / "plots")
        assert any(p.name == "tracking_error.png" for p in paths)
    if fault.startswith("dropout"):
        lost = np.array([f["frame_lost"] for f in log.faults])
        assert 0.02 < lost.mean() < 0.25
        assert np.all(np.isnan(log.s_px[lost]))
    if fault.startswith("latency"):
        tm = log.fault_series("measured_t_s")
        ok = np.isfinite(tm)
        assert np.allclose(log.fault_t_s[ok] - tm[ok], 2 * DT) and not ok[:2].any()


def test_an_occlusion_that_hides_every_feature_for_good_stops_safely(tmp_path):
    r, log = _run(tmp_path, ["occlusion=1:stay"])
    lim = SafetyLimits()
    assert r.metrics.status == "features_lost", r.message
    # bounded: the occluder is in place at 30 % of the plan, then the blind time and the stop
    t_in_place = 0.3 * r.plan_duration_s
    assert log.t_s[-1] <= t_in_place + lim.max_blind_s + 0.25 + 3 * DT
    assert np.all(np.isnan(log.s_px[-3:]))                              # nothing seen at the end
    # the camera came to rest without a jump: velocity steps within the acceleration limits
    v, w = log.v_cam, log.w_cam
    assert np.allclose(v[-1], 0) and np.allclose(w[-1], 0)
    stop = r.servo.stop_s
    assert stop is not None and stop <= 0.25
    k0 = len(v) - int(round(stop / DT)) - 1
    assert np.all(np.linalg.norm(np.diff(v[k0:], axis=0), axis=1) <= lim.a_max_m_s2 * DT + 1e-9)
    assert np.all(np.linalg.norm(np.diff(w[k0:], axis=0), axis=1) <= lim.alpha_max_rad_s2 * DT + 1e-9)


@pytest.mark.parametrize("fault", ["noise=5", "light=0.2"])
def test_image_faults_at_their_lower_level_converge_with_the_image_tracker(tmp_path, fault):
    r, log = _run(tmp_path, [fault], features="image")
    m = r.metrics
    assert m.status == "converged", r.message
    assert m.final_error_px < 0.5
    assert m.true_tracking_error_max_px < 3.0
    if fault.startswith("light"):
        # the light turned and the image's gain and gamma drifted by the fraction over the plan
        last = log.faults[-1]
        assert abs(last["light_turn_deg"] - 0.2 * 60.0) < 1e-6
        assert abs(abs(last["gain"] - 1) - 0.2) < 1e-6 and abs(abs(last["gamma"] - 1) - 0.2) < 1e-6


def test_the_arm_under_the_upper_levels_stays_within_its_joint_speeds_without_a_jump(tmp_path):
    cfg = dict(BASE, robot="xarm6", v_max=0.1)
    r, log = _run(tmp_path, ["occlusion=0.6", "dropout=0.3", "latency=5"], **cfg)
    assert r.metrics.status == "converged", r.message
    assert r.metrics.true_tracking_error_max_px < 3.0
    # from the joint angles themselves, every step: |dq/dt| within the URDF's 3.14 rad/s
    qdot = np.abs(np.diff(log.q, axis=0)) / DT
    assert qdot.max() <= 3.14 + 1e-6
    # no pose jump: the camera moves at most 1.5 v_max dt in a period
    step = np.linalg.norm(np.diff(log.T_world_cam[:, :3, 3], axis=0), axis=1)
    assert step.max() <= 1.5 * 0.1 * DT


def test_the_delay_compensation_keeps_the_true_features_on_the_plan():
    """Kinematic camera, true projections: features 5 periods late. The plain planned law fed
    the late features as if they were current lags the plan; the fault-tolerant law (the
    delay known, the error predicted over the commands sent since the frame) does not."""
    from relaynav.geometry.camera import project_points
    from relaynav.geometry.synthetic import make_scene
    from relaynav.planning import plan_two_view
    from relaynav.servo import PlannedController, ServoConfig, ServoGains, run_servo
    from relaynav.servo.kinematic import IdealFeatures, KinematicCamera
    from relaynav.servo.safety import FaultTolerantLaw
    from relaynav.sim.faults import FaultInjector

    scene = make_scene(3, rotation_deg=150, translation_m=0.35, n_off=5)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K, d_goal=scene.d_goal_m)
    N, W, H = 5, 640, 480
    worst = {}
    for tolerant in (False, True):
        cfg = ServoConfig(dt_s=DT, max_time_s=30, safety=SafetyLimits() if tolerant else None)
        ctrl = PlannedController(plan, scene.K, ServoGains(gain=5.0), duration_s=12.0, period_s=DT)
        ideal = IdealFeatures(scene.p_goal, scene.K, W, H)
        if tolerant:
            law = FaultTolerantLaw.wrap(ctrl, DT)
            feats = FaultInjector(FaultSpec(latency_steps=N), None, 12.0, DT).wrap_features(ideal)
        else:
            law, buf = ctrl, []

            class Late:  # the same delay, the first frame held for the first N periods
                def measure(self, T, frame=None, t_s=None):
                    buf.append(ideal.measure(T))
                    return buf[max(0, len(buf) - 1 - N)]

            feats = Late()
        res = run_servo(KinematicCamera(scene.T_goal_start), feats, law, cfg, T_world_goal=np.eye(4), plan_end_s=12.0)
        assert res.status == "converged", res.message
        x_true = np.array([project_points(scene.K, T, scene.p_goal)[0] for T in res.T_world_cam])
        worst[tolerant] = float(np.max(np.mean(np.linalg.norm(x_true - res.s_star_px, axis=2), axis=1)))
    # measured (largest mean distance over the run): 14.9 px for the plain law, 0.08 px compensated
    assert worst[True] < 0.5 < 5.0 < worst[False]


def test_ibvs_that_loses_its_features_out_of_the_image_stops_without_a_jump(tmp_path):
    """150 deg about the optical axis: IBVS drives its features out of the image (the classic
    failure). The fault-tolerant law goes on from the predicted errors, then stops with
    features_lost, decelerating from the speed it had, not dropping to zero at once."""
    r, log = _run(tmp_path, ["dropout=0.1"], controller="ibvs", displacement=(0.1, 0.05, -0.1, 0, 0, 150))
    lim = SafetyLimits()
    assert r.metrics.status == "features_lost", r.message
    stop = r.servo.stop_s
    assert stop is not None and stop >= 2 * DT         # it was moving when it had to stop
    k0 = len(log.t_s) - int(round(stop / DT)) - 1
    assert np.all(np.linalg.norm(np.diff(log.v_cam[k0:], axis=0), axis=1) <= lim.a_max_m_s2 * DT + 1e-9)
    assert np.all(np.linalg.norm(np.diff(log.w_cam[k0:], axis=0), axis=1) <= lim.alpha_max_rad_s2 * DT + 1e-9)
    assert np.allclose(log.v_cam[-1], 0) and np.allclose(log.w_cam[-1], 0)
