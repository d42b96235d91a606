"""Relay navigation end to end through a real (small) image database, and its self-calibration.

A sweep of the default scene is rendered and indexed; start and goal views share no
feature (their poster footprints do not overlap). Ground truth: the simulator's K and
poses (never given to the online part).
"""

import numpy as np
import pytest

from relaynav.tasks.demo import demo_poses
from relaynav.database.build import BuildConfig, SweepSource, build_database
from relaynav.database.calibrate import calibrate_database, read_calibrated_K
from relaynav.geometry.synthetic import perturb_intrinsics
from relaynav.tasks.relay import run_relay_task
from relaynav.tasks import TaskConfig
from relaynav.sim.footprint import view_overlap
from relaynav.sim.scene import load_scene, sweep_pose


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    out = tmp_path_factory.mktemp("relaydb") / "db"
    src = SweepSource("poster-wall", count=100, seed=0)
    try:
        build_database(src, out, BuildConfig(), progress=False)
    finally:
        src.close()
    from relaynav.sim.simulator import Simulator

    with Simulator("poster-wall", robot="free", width=320, height=240) as sim:  # the renderer's exact K
        K_true = np.array(sim.K)
    return out, K_true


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
    cfg = TaskConfig(displacement=disp, goal_pose=goal6, features="image", k_error=0.3, seed=1, max_time_s=60)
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
