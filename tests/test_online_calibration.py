"""Self-calibration on the way (``calibrate_on_the_way``): the two-view task with K off by
50 % and the plane distance off by 2, no database.

Free camera in PyBullet, ideal (projected) features. Truth: the simulator's own K and
poses, which the controller never sees.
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


def _focal_error(r) -> float:
    K = r.K_true
    fx, fy = r.calibration["K_final_px"][:2]
    return max(abs(fx / K[0, 0] - 1), abs(fy / K[1, 1] - 1))


def test_explore_calibrates_a_path_whose_views_do_not_and_converges_within_8_px():
    """A roll about the optical axis of a fronto-parallel view never changes the orientation to
    the plane: the excursion does, K is found to 2 %, and the servo tracks within 8 px."""
    r = run_task(_task(ROLL_AND_SHIFT, "explore"))
    m, c = r.metrics, r.calibration
    assert m.status == "converged", r.message
    assert m.max_tracking_error_px < 8.0
    assert m.final_error_px < 0.5 and m.final_position_error_m < 1e-3
    assert c["accepted_t_s"] is not None and _focal_error(r) < 0.02
    assert 1 <= c["n_replans"] <= 5
    # the user's K was 50 % off: the K used at the end is not it
    assert abs(c["K_user_px"][0] / r.K_true[0, 0] - 1) == pytest.approx(0.5)
    assert [e["event"] for e in c["events"]][0] == "start"
    assert any(e["event"] == "excursion_end" and e["replanned"] for e in c["events"])


def test_auto_on_a_roll_keeps_the_user_K_and_says_so():
    """Seed 0 (fx, fy, cx x1.5, cy x0.5): the camera follows the roll closely enough that the
    views stay degenerate. (With seed 1 the wrong K makes the camera wobble off the roll, and
    those views do determine K: the refusal rules decide, not the task's name.)"""
    r = run_task(_task(ROLL_AND_SHIFT, "auto", seed=0))
    c = r.calibration
    assert c["accepted_t_s"] is None and c["n_replans"] == 0
    assert c["K_final_px"] == c["K_user_px"]
    assert "user's K was kept" in c["note"]
    assert any(e["event"] == "kept_user_K" for e in c["events"])
    assert c["n_refused"] == c["n_estimates"] > 0  # the refusal rules, not a shortcut, decided


def test_a_pure_roll_needs_no_calibration():
    """A pure rotation's plan does not depend on K (spec section 3): nothing is done. (The
    control law's interaction matrix still does: with seed 1's K the servo loses the points.)"""
    r = run_task(_task((0.0, 0.0, 0.0, 0.0, 0.0, 120.0), "auto", seed=0))
    assert r.metrics.status == "converged", r.message
    assert r.metrics.final_rotation_error_deg < 0.1
    c = r.calibration
    assert [e["event"] for e in c["events"]] == ["not_needed"] and "does not depend on K" in c["note"]


def test_auto_calibrates_on_the_way_and_replans_without_a_velocity_jump():
    r = run_task(_task(TILTED, "auto"))
    m, c, s = r.metrics, r.calibration, r.servo
    assert m.status == "converged", r.message
    assert m.final_error_px < 0.5 and m.final_position_error_m < 1e-3
    assert c["accepted_t_s"] is not None and _focal_error(r) < 0.02
    replans = [e["t_s"] for e in c["events"] if e["replanned"]]
    assert 1 <= len(replans) <= 5 and c["n_replans"] <= 5
    blend = OnlineCalibrationSettings().blend_s
    # after the smooth switch the plan made with the self-calibrated K is tracked within 8 px
    after = s.t_s >= replans[-1] + blend
    assert np.nanmax(s.tracking_error_px[after]) < 8.0
    # No velocity jump: the largest step of the command during a switch is within 2x the
    # largest step of the plan's own (the run after the last switch, its stop at the end included).
    step_v = np.linalg.norm(np.diff(s.twist_cam[:, :3], axis=0), axis=1)
    step_w = np.linalg.norm(np.diff(s.twist_cam[:, 3:], axis=0), axis=1)
    t1 = s.t_s[1:]
    own = t1 >= replans[-1] + blend
    for tr in replans:
        win = (t1 >= tr - 1e-9) & (t1 <= tr + blend)
        assert step_v[win].max() <= 2 * step_v[own].max()
        assert step_w[win].max() <= 2 * step_w[own].max()


def test_bad_mode_is_refused():
    with pytest.raises(InputError, match="calibrate_on_the_way"):
        TaskConfig(calibrate_on_the_way="always")
    with pytest.raises(InputError, match="slow_speed"):
        OnlineCalibrationSettings(slow_speed=0.0)
