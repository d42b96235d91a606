"""Relay navigation end to end through a real (small) image database, and its self-calibration.

A sweep of the default scene is rendered and indexed; start and goal views share no
feature (their poster footprints do not overlap). Ground truth: the simulator's K and
poses (never given to the online part).
"""

import numpy as np
import pytest

from relaynav.tasks.demo import demo_poses
from relaynav.database.build import SweepSource
from relaynav.database.calibrate import calibrate_database, read_calibrated_K
from relaynav.geometry.synthetic import perturb_intrinsics
from relaynav.tasks.relay import run_relay_task
from relaynav.tasks import TaskConfig
from relaynav.sim.footprint import view_overlap
from relaynav.sim.scene import load_scene, sweep_pose

from dbtools import build_test_database, relay_runs_off_and_auto


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    out = tmp_path_factory.mktemp("relaydb") / "db"
    return build_test_database(SweepSource("poster-wall", count=100, seed=0), out)


def test_demo_start_and_goal_share_nothing():
    from relaynav.tasks.demo import DEMO_GOAL, DEMO_START
    from relaynav.geometry.camera import intrinsics_from_fov

    scene = load_scene("poster-wall")
    K = intrinsics_from_fov(320, 240, scene.vfov_deg)
    a, b = sweep_pose(scene, *DEMO_START), sweep_pose(scene, *DEMO_GOAL)
    assert view_overlap(scene, a, b, K, 320, 240) == 0.0 and view_overlap(scene, b, a, K, 320, 240) == 0.0


def test_self_calibration_from_the_database(db):
    db_dir, K_true = db
    K0 = perturb_intrinsics(K_true, 0.5, seed=3)
    cal = calibrate_database(db_dir, K_init=K0)
    assert abs(cal.K[0, 0] / K_true[0, 0] - 1) < 0.01 and abs(cal.K[1, 1] / K_true[1, 1] - 1) < 0.01
    assert abs(cal.K[0, 2] - K_true[0, 2]) < 3 and abs(cal.K[1, 2] - K_true[1, 2]) < 3
    assert np.allclose(read_calibrated_K(db_dir).K, cal.K)


def test_relay_run_with_wrong_K_is_refused_then_succeeds_with_the_database_K(db):
    db_dir, _ = db
    goal6, disp = demo_poses()
    # the paper's path through the relays: one hand-over per relay
    cfg = TaskConfig(displacement=disp, goal_pose=goal6, features="image", k_error=0.3, seed=1, max_time_s=60,
                     relay_path="relays")
    refused = run_relay_task(cfg, db_dir, k_source="user")
    assert refused.metrics.status == "no_plan" and "chain refused" in refused.message
    if read_calibrated_K(db_dir) is None:
        calibrate_database(db_dir)
    r = run_relay_task(cfg, db_dir, k_source="db")
    m = r.metrics
    assert m.status == "converged", r.message
    assert r.relays >= 2 and r.handovers == r.relays
    assert m.max_tracking_error_px < 5.0
    assert m.final_error_px < 0.5


def test_database_K_is_refused_for_another_renderers_camera(db):
    """The database was rendered with EGL (principal point ((W-1)/2, (H-1)/2)); the
    TinyRenderer's camera is half a pixel off (W/2, H/2 - 1): the database's K does not
    describe it, and the run says which renderer would."""
    from relaynav.errors import SimulationError
    from relaynav.sim.simulator import Simulator

    db_dir, K_true = db
    if read_calibrated_K(db_dir) is None:
        calibrate_database(db_dir)
    with Simulator("poster-wall", robot="free", renderer="tiny", width=320, height=240) as tiny:
        assert np.abs(np.array(tiny.K) - K_true).max() == pytest.approx(0.5)  # the two cameras
    goal6, disp = demo_poses()
    cfg = TaskConfig(displacement=disp, goal_pose=goal6, features="image", renderer="tiny", max_time_s=1)
    with pytest.raises(SimulationError, match="another camera.*--renderer egl"):
        run_relay_task(cfg, db_dir, k_source="db")


def test_optimal_relay_path_is_straight_smooth_and_exact(db, tmp_path):
    """The default relay path: the straight start-to-goal path, the relays as feature sources.

    Ground truth: the simulator's camera poses. Start and goal share no feature (above).
    The demo task is a pure translation: the camera must neither bend nor roll on the way.
    """
    from scipy.spatial.transform import Rotation

    from relaynav.logs.reader import read_run_log

    db_dir, _ = db
    goal6, disp = demo_poses()
    cfg = TaskConfig(displacement=disp, goal_pose=goal6, features="image", robot="free", criterion="acceleration",
                     max_time_s=40)
    log = tmp_path / "optimal.mcap"
    r = run_relay_task(cfg, db_dir, log_path=log)
    m = r.metrics
    assert m.status == "converged", r.message
    assert r.plan_diagnostics["path"] == "optimal" and r.relays >= 1
    assert m.straight_line_deviation < 0.05
    assert m.path_length_m / np.linalg.norm(disp[:3]) < 1.05
    assert m.final_error_px < 0.5
    assert m.final_position_error_m < 1e-3 and m.final_rotation_error_deg < 0.1
    Rs = Rotation.from_matrix(r.servo.T_world_cam[:, :3, :3])
    assert np.degrees(np.sum((Rs[:-1].inv() * Rs[1:]).magnitude())) < 5.0  # the geodesic angle is 0
    # Features enter and leave without a jump of the command: the largest change of the
    # commanded speed over one control period within 2x the plan's own largest change (PC2).
    # Measured 1.08e-3 against 0.98e-3 m/s (1.1x) with the sources found by warp-and-align
    # (9x with frame-to-frame KLT and refinding); swapping the sources' weights in one step
    # (the features' errors differ by the chain's error, 1-2 px) gave 22x.
    tw = r.servo.twist_cam
    dur = r.plan_duration_s
    t = r.servo.t_s
    plan_steps = []
    for k in range(1, len(t)):
        a, b = min(t[k - 1] / dur, 1.0), min(t[k] / dur, 1.0)
        va = 6 * a * (1 - a) * np.linalg.norm(disp[:3]) / dur
        vb = 6 * b * (1 - b) * np.linalg.norm(disp[:3]) / dur
        plan_steps.append(abs(vb - va))
    assert np.abs(np.diff(np.linalg.norm(tw[:, :3], axis=1))).max() <= 2.0 * max(plan_steps)
    # the log holds no feature at (0, 0) and no NaN position: a feature not measured is absent
    run = read_run_log(log)
    s = run.s_px
    assert not np.any(np.all(s == 0.0, axis=-1))
    # the review's feature sources: the start image feeds the servo at the start, the goal
    # image at the end, relays in between (start and goal share no feature)
    from relaynav.logs.plots import feature_sources

    t_src, n_src, labels = feature_sources(run)
    assert labels[0] == "start image" and labels[-1] == "goal image" and len(labels) == r.relays + 2
    assert n_src[0, 0] > 0 and n_src[0, -1] == 0 and n_src[-1, -1] > 0 and n_src[-1, 0] == 0
    assert n_src[:, 1:-1].max() > 0 and abs(t_src[-1] - r.plan_duration_s) < 0.05
    # full coverage: the straight path is kept, and the log says so (no bend, no reason)
    assert r.plan_diagnostics["straight"] and run.plan_info["bends"]["straight"]
    assert run.plan_info["bends"]["bends"] == [] and run.plan_info["bends"]["straight_reasons"] == []


def test_relay_run_with_a_wrong_K_calibrates_from_an_uncalibrated_database(db, tmp_path):
    """K 50 % off, a database never calibrated: ``calibrate_on_the_way`` self-calibrates from the
    database's views before the run (starting from the wrong K), the run converges on the
    simulator's truth, and the database is not written. Without it the chain is refused."""
    import shutil
    import sqlite3

    from relaynav.database.calibrate import META_KEY

    db_dir, K_true = db
    copy = tmp_path / "uncalibrated"
    shutil.copytree(db_dir, copy)
    with sqlite3.connect(copy / "database.sqlite") as con:           # as it was before `db calibrate`
        con.execute("DELETE FROM meta WHERE key = ?", (META_KEY,))
    off, r = relay_runs_off_and_auto(copy)
    assert off.metrics.status != "converged"
    m = r.metrics
    assert m.status == "converged", r.message
    assert m.final_position_error_m < 1e-3 and m.final_rotation_error_deg < 0.1
    cal = r.calibration
    fx, fy = cal["K_final_px"][:2]
    assert abs(fx / K_true[0, 0] - 1) < 0.01 and abs(fy / K_true[1, 1] - 1) < 0.01
    assert abs(cal["K_user_px"][0] / K_true[0, 0] - 1) > 0.05                # it started from a wrong K
    assert cal["accepted_t_s"] == 0.0 and cal["n_replans"] == 0 and "database" in cal["note"]
    assert r.k_source == "db" and np.allclose(r.K_hat[0, 0], fx)
    assert read_calibrated_K(copy) is None                                   # the database is not written
