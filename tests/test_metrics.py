"""Run metrics against values computed by hand on tiny synthetic trajectories."""

from __future__ import annotations

import math

import numpy as np
import pytest

from relaynav.errors import InputError
from relaynav.metrics import RunMetrics, compute_run_metrics

NAN = np.nan


def _rot_z_deg(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _tiny_run():
    """3 steps, 2 features, a 100 x 80 image; every expected value worked out below."""
    t_s = np.array([0.0, 0.5, 1.0])
    c_world = np.array([[0.0, 0.0, 0.0], [0.5, 0.1, 0.0], [1.0, 0.0, 0.2]])
    R_world_cam = np.array([np.eye(3), np.eye(3), _rot_z_deg(30.0)])
    s_px = np.array([[[10, 10], [90, 70]],
                     [[20, 20], [NAN, NAN]],      # feature 1 lost
                     [[50, 40], [53, 44]]], dtype=float)
    s_star_px = np.array([[[10, 10], [90, 70]],
                          [[23, 24], [60, 60]],
                          [[50, 40], [50, 40]]], dtype=float)
    s_goal_px = np.array([[50.0, 40.0], [50.0, 40.0]])
    T_world_goal = np.eye(4)
    T_world_goal[:3, 3] = [1.0, 0.0, 0.0]
    q_norm = np.array([[0.0, 0.5], [0.9, -0.2], [-0.95, 0.0]])
    return t_s, c_world, R_world_cam, s_px, s_star_px, s_goal_px, T_world_goal, q_norm


def test_tiny_run_matches_hand_computed_values():
    t_s, c, R, s, s_star, s_goal, T_goal, q_norm = _tiny_run()
    m = compute_run_metrics(t_s, c, R, s, s_star, s_goal, T_goal, 100, 80, q_norm,
                            status="converged", controller="ibvs", features="points")
    assert m.status == "converged" and m.controller == "ibvs" and m.features == "points"
    assert m.iterations == 3
    assert m.sim_time_s == pytest.approx(1.0)
    # final points (50, 40) and (53, 44) against the goal (50, 40): (0 + 5) / 2
    assert m.final_error_px == pytest.approx(2.5)
    # tracking: step 0 -> 0; step 1 -> only feature 0, |(20,20)-(23,24)| = 5; step 2 -> 2.5
    assert m.max_tracking_error_px == pytest.approx(5.0)
    assert m.final_position_error_m == pytest.approx(0.2)
    assert m.final_rotation_error_deg == pytest.approx(30.0)
    assert m.path_length_m == pytest.approx(math.sqrt(0.26) + math.sqrt(0.30))
    # chord (0,0,0)-(1,0,0) of length 1: distances 0, 0.1, 0.2 (clamped to the end point)
    assert m.straight_line_deviation == pytest.approx(0.2)
    # feature (90, 70) in a 100 x 80 image: 99.5 - 90 = 9.5 and 79.5 - 70 = 9.5
    assert m.min_border_margin_px == pytest.approx(9.5)
    assert m.min_joint_margin == pytest.approx(0.05)


def test_to_dict_is_the_json_object_with_no_nan():
    t_s, c, R, s, s_star, s_goal, T_goal, _ = _tiny_run()
    s[-1] = NAN                       # every feature lost at the end
    m = compute_run_metrics(t_s, c, R, s, s_star, s_goal, T_goal, 100, 80, None,
                            status="lost", controller="ibvs", features="points")
    d = m.to_dict()
    assert list(d) == ["status", "iterations", "sim_time_s", "final_error_px",
                       "max_tracking_error_px", "final_position_error_m",
                       "final_rotation_error_deg", "path_length_m",
                       "straight_line_deviation", "min_border_margin_px",
                       "min_joint_margin", "controller", "features"]
    assert d["final_error_px"] is None
    assert d["min_joint_margin"] is None      # free camera
    assert d["max_tracking_error_px"] == pytest.approx(5.0)
    assert all(not (isinstance(v, float) and math.isnan(v)) for v in d.values())
    assert isinstance(m, RunMetrics)
    with pytest.raises(AttributeError):
        m.status = "x"                        # frozen


def test_straight_run_has_zero_deviation_and_outside_points_negative_margin():
    t_s = np.linspace(0.0, 2.0, 5)
    c = np.column_stack([np.linspace(0.0, 0.4, 5), np.zeros(5), np.zeros(5)])
    R = np.repeat(np.eye(3)[None], 5, axis=0)
    T_goal = np.eye(4)
    T_goal[:3, 3] = [0.4, 0.0, 0.0]
    s = np.zeros((5, 1, 2))
    s[2, 0] = [-3.0, 10.0]                  # 3 px left of the centre of pixel 0: outside
    m = compute_run_metrics(t_s, c, R, s, np.full_like(s, NAN), np.zeros((1, 2)), T_goal,
                            64, 48, status="converged", controller="c", features="f")
    assert m.straight_line_deviation == pytest.approx(0.0, abs=1e-12)
    assert m.path_length_m == pytest.approx(0.4)
    assert m.final_position_error_m == pytest.approx(0.0)
    assert m.final_rotation_error_deg == pytest.approx(0.0, abs=1e-6)
    assert m.min_border_margin_px == pytest.approx(-2.5)
    assert m.max_tracking_error_px is None   # no planned positions at all


def test_pure_rotation_has_no_deviation_value():
    t_s = np.array([0.0, 1.0])
    c = np.zeros((2, 3))
    R = np.array([np.eye(3), _rot_z_deg(90.0)])
    s = np.full((2, 1, 2), 5.0)
    m = compute_run_metrics(t_s, c, R, s, s, s[0], np.eye(4), 10, 10,
                            status="converged", controller="c", features="f")
    assert m.straight_line_deviation is None
    assert m.final_rotation_error_deg == pytest.approx(90.0)
    assert m.max_tracking_error_px == pytest.approx(0.0)


@pytest.mark.parametrize("bad", ["c_world", "s_star_px", "s_goal_px", "empty"])
def test_shapes_are_checked(bad):
    t_s, c, R, s, s_star, s_goal, T_goal, q_norm = _tiny_run()
    kw = dict(status="x", controller="c", features="f")
    args = [t_s, c, R, s, s_star, s_goal, T_goal, 100, 80, q_norm]
    if bad == "c_world":
        args[1] = c[:2]
    elif bad == "s_star_px":
        args[4] = s_star[:, :1]
    elif bad == "s_goal_px":
        args[5] = s_goal[:1]
    else:
        args[0] = np.zeros(0)
    with pytest.raises(InputError, match="t_s is empty" if bad == "empty" else bad):
        compute_run_metrics(*args, **kw)
