"""Relay navigation on the non-planar scene: blocks standing on the poster.

A small relief-blocks database is rendered and indexed; a relay run along the optimal path
(relief on by default: the links' off-plane points outline the blocks, which hide the plane's
points behind them) must reach the goal pose and never use a feature while a block hides it.

Ground truth, independent of the planner: the simulator's camera poses and the scene's own
geometry, its plane and its boxes (``Scene.blocks``). Each feature's physical point is where
the ray through its pixel in its source image first meets the scene (ray casting against the
plane and the boxes); it is hidden from a camera when the segment from the camera centre to
it passes through a box.
"""

import numpy as np
import pytest

from relaynav.database import ImageDatabase
from relaynav.database.build import BuildConfig, SweepSource, build_database
from relaynav.sim.scene import first_scene_points, hidden_by_blocks, load_scene
from relaynav.tasks import TaskConfig
from relaynav.tasks.relay import run_relay_task

SCENE = "relief-blocks"


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    out = tmp_path_factory.mktemp("reliefdb") / "db"
    src = SweepSource(SCENE, count=40, seed=0)
    try:
        build_database(src, out, BuildConfig(), progress=False)
    finally:
        src.close()
    return out


#: a start and a goal on opposite sides of the blocks, low over the poster (their poster
#: footprints do not overlap), as tools/bench_relay.py draws them (seed 1): goal (x, y, z m,
#: rotation vector deg) and the start in the goal camera's frame (the same units)
GOAL = (0.234334, -0.034392, 0.324821, 134.352316, -106.604336, 4.358914)
START_IN_GOAL = (-0.009673, -0.309259, 0.001378, 13.053658, -7.022123, 7.453755)


def test_relief_relay_run_reaches_the_goal_and_does_not_rely_on_hidden_features(db):
    """The run converges within 1 mm and 0.1 deg of the goal pose; the blocks hide thousands
    of feature x steps of the plan on the way, and the servo uses (weight > 0) under 1 % of
    them (the features whose block the links saw too little of, and whose alignment on the
    block's texture happened to fall on the plane's collineation), each measured within
    1.5 px of where its plane point would be seen (it is placed on the collineation refitted
    on the visible ones): none of them is a block's point taken for the plane's."""
    from relaynav.geometry.camera import project_points
    from relaynav.tasks.config import pose_from_6

    scene = load_scene(SCENE)
    cfg = TaskConfig(scene=SCENE, goal_pose=GOAL, displacement=START_IN_GOAL, features="image", robot="free",
                     max_time_s=40.0)
    r = run_relay_task(cfg, db)   # relief is on by default
    m = r.metrics
    assert m.status == "converged", r.message
    assert r.relays >= 1
    assert m.final_position_error_m < 1e-3 and m.final_rotation_error_deg < 0.1
    plan = r.plan
    assert len(plan.prisms) >= 1   # the blocks were seen
    # every source's true pose: the task's start and goal, the database's stored poses
    T_goal = pose_from_6(GOAL, "goal")
    T_start = T_goal @ pose_from_6(START_IN_GOAL, "start")
    with ImageDatabase.open(db) as dbh:
        poses = [T_start] + [dbh.images[i].T_world_cam for i in r.relay_ids] + [T_goal]
    assert len(poses) == plan.n_sources
    K = np.array(r.K_hat)   # the camera's own K (no K error in this task)
    P = np.full((plan.n_points, 3), np.nan)
    for k, T in enumerate(poses):
        rows = plan.source_of == k
        P[rows] = first_scene_points(scene, K, T, plan.x_source_px[rows])
    assert np.all(np.isfinite(P))
    on_plane = np.abs((P - scene.plane_point_world) @ scene.plane_normal_world) < 1e-6
    used = np.all(np.isfinite(r.servo.s_star_px), axis=2)  # the law's weight > 0 (else NaN)
    n_hidden = n_used_hidden = 0
    worst_px = 0.0
    for k, T in enumerate(r.servo.T_world_cam):
        hidden = hidden_by_blocks(scene, T[:3, 3], P)
        n_hidden += int(hidden.sum())
        bad = hidden & used[k] & on_plane
        n_used_hidden += int(bad.sum())
        if bad.any():
            x_true, _ = project_points(K, T, P[bad])
            worst_px = max(worst_px, float(np.max(np.linalg.norm(r.servo.s_px[k][bad] - x_true, axis=1))))
    assert n_hidden > 1000     # the blocks do hide features of the plan on the way (feature x steps)
    assert n_used_hidden < 0.01 * n_hidden, (n_used_hidden, n_hidden)
    assert worst_px < 1.5   # measured 1.1 px (a block point taken for the plane's would be off by its parallax)
