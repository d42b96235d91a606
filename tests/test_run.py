"""`relaynav run`: the two-image task on the simulated xArm6 (PyBullet renders, real IK).

Ground truth: the simulator's poses (the goal pose is known, the controller never sees
it) and the true projections of scene points.
"""

import json

import pytest

from relaynav.cli.main import main
from relaynav.errors import InputError, SimulationError
from relaynav.tasks import TaskConfig, run_task

LARGE = (0.1, 0.05, -0.1, 0.0, 0.0, 90.0)  # 90 deg + 0.15 m at 0.45 m (a third of the distance)


def test_ideal_mode_large_displacement_converges_on_the_straight_line():
    r = run_task(TaskConfig(displacement=LARGE, features="ideal", renderer="tiny"))
    m = r.metrics
    assert m.status == "converged", r.message
    assert m.max_tracking_error_px < 1.0
    assert m.final_error_px < 0.5
    assert m.straight_line_deviation < 0.02
    assert m.final_position_error_m < 1e-3 and m.final_rotation_error_deg < 0.1
    assert m.min_joint_margin > 0.2


def test_image_mode_large_displacement_converges():
    """Paper section 6 in simulation: Harris + KLT in rendered images, true calibration."""
    r = run_task(TaskConfig(displacement=LARGE, features="image"))
    m = r.metrics
    assert m.status == "converged", r.message
    assert m.max_tracking_error_px < 5.0
    assert m.final_error_px < 0.5
    assert m.straight_line_deviation < 0.02
    assert r.n_features >= 30


def test_image_mode_with_wrong_calibration_converges():
    """K off by 50 % and the plane distance off by 2 (paper section 6): converges, tracking
    error below 8 px, final error below 0.5 px, in image mode."""
    r = run_task(TaskConfig(displacement=LARGE, features="image", k_error=0.5, depth_error=2.0,
                            seed=5, gain=10.0, max_time_s=60))
    m = r.metrics
    assert m.status == "converged", r.message
    assert m.max_tracking_error_px < 8.0
    assert m.final_error_px < 0.5
    # the camera centre leaves the straight line (spec section 2): measured, not bounded
    assert m.straight_line_deviation > 0.05


def test_timeout_status():
    r = run_task(TaskConfig(displacement=LARGE, features="ideal", renderer="tiny", max_time_s=1.0))
    assert r.metrics.status == "timeout" and r.metrics.sim_time_s <= 1.0 + 1e-9


def test_classical_ibvs_loses_features_on_a_large_roll():
    r = run_task(TaskConfig(displacement=(0.02, 0.02, 0.0, 0.0, 0.0, 160.0), features="ideal", renderer="tiny",
                            controller="ibvs", robot="free"))
    assert r.metrics.status in ("features_lost", "diverged"), r.message
    planned = run_task(TaskConfig(displacement=(0.02, 0.02, 0.0, 0.0, 0.0, 160.0), features="ideal",
                                  renderer="tiny", robot="free"))
    assert planned.metrics.status == "converged", planned.message


def test_joint_limit_status():
    """A strongly mixed calibration error (fx x0.5, fy x1.5) sends the camera far off the
    line (spec section 2) until a joint of the real xArm6 model reaches its limit."""
    r = run_task(TaskConfig(displacement=LARGE, features="ideal", renderer="tiny", k_error=0.5, depth_error=2.0,
                            seed=1, max_time_s=60))
    assert r.metrics.status == "joint_limit", r.message
    assert r.metrics.min_joint_margin < 0.02


def test_bad_configurations_raise_clear_errors():
    with pytest.raises(SimulationError, match="unknown scene"):
        run_task(TaskConfig(scene="no-such-scene", features="ideal"))
    with pytest.raises(InputError, match="displacement"):
        TaskConfig(displacement=(0.1, 0.2))
    with pytest.raises(SimulationError, match="goal pose is unreachable"):
        run_task(TaskConfig(goal_pose=(2.0, 2.0, 2.0, 180.0, 0.0, 0.0), features="ideal", renderer="tiny"))


def test_cli_json_and_error_paths(tmp_path, capsys):
    log = tmp_path / "r.mcap"
    code = main(["run", "--features", "ideal", "--renderer", "tiny", "--json", "--log", str(log),
                 "--displacement", *map(str, LARGE)])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["status"] == "converged"
    for key in ("iterations", "sim_time_s", "final_error_px", "max_tracking_error_px", "final_position_error_m",
                "final_rotation_error_deg", "path_length_m", "straight_line_deviation", "min_border_margin_px",
                "min_joint_margin", "controller", "features"):
        assert key in out
    # review recomputes the same metrics from the log alone
    assert main(["review", str(log), "--json"]) == 0
    rev = json.loads(capsys.readouterr().out)
    for key, val in rev["metrics"].items():
        if isinstance(val, float):
            assert val == pytest.approx(out[key], rel=1e-9, abs=1e-12), key
        else:
            assert val == out[key], key
    assert main(["run", "--scene", "nowhere", "--features", "ideal", "--no-log"]) == 2
    assert "unknown scene" in capsys.readouterr().err
    assert main(["run", "--goal-pose", "3", "3", "3", "0", "0", "0", "--features", "ideal", "--no-log",
                 "--renderer", "tiny"]) == 2
    err = capsys.readouterr().err
    assert "unreachable" in err and "Traceback" not in err
    with pytest.raises(SystemExit) as exc:
        main(["run", "--displacement", "0.1", "x", "0", "0", "0", "0"])
    assert exc.value.code == 2
    assert "invalid float" in capsys.readouterr().err
