"""The simulator's ground truth of tracked features, against an independent construction.

A feature's physical point comes from the rendered depth; on the planar default scene it
must lie on the poster's plane, and its true position in another view must be where the
plane's collineation (computed from the two poses and the plane alone) takes it.
"""

import numpy as np

from relaynav.database.groundtruth import plane_collineation
from relaynav.geometry.homography import transfer_error_px
from relaynav.sim.scene import load_scene, sweep_pose
from relaynav.tasks.groundtruth import FeatureTruth, points_from_depth


def test_truth_from_depth_is_on_the_plane_and_moves_with_the_plane_collineation(sim):
    scene = load_scene("poster-wall")
    T_goal = sweep_pose(scene, 0.0, 0.0, 0.35, 0.0, 0.0, 0.0)
    T_other = sweep_pose(scene, 0.05, -0.03, 0.4, 15.0, 60.0, 30.0)
    K = np.array(sim.K)
    sim.set_camera_pose(T_goal)
    goal = sim.render()
    x = np.stack(np.meshgrid(np.linspace(30, 290, 9), np.linspace(30, 210, 7)), -1).reshape(-1, 2)
    p = points_from_depth(K, T_goal, goal.depth_m, x)
    dist = np.abs((p - scene.plane_point_world) @ scene.plane_normal_world)
    assert dist.max() < 1e-3  # metres: the renderer's depth on the poster
    sim.set_camera_pose(T_other)
    other = sim.render()
    truth = FeatureTruth(p, K, sim.width, sim.height)
    x_true = truth.true_positions(T_other, other.depth_m)
    seen = np.all(np.isfinite(x_true), axis=1)
    assert seen.sum() > 20
    G = plane_collineation(scene, K, T_other, K, T_goal)  # x_other ~ G x_goal
    assert np.median(transfer_error_px(G, x[seen], x_true[seen])) < 0.2
    # a point behind the camera has no true position
    behind = FeatureTruth(np.array([T_other[:3, 3] - 0.5 * T_other[:3, 2]]), K, sim.width, sim.height)
    assert np.all(np.isnan(behind.true_positions(T_other)))
