"""Image features against the simulator's truth: start-goal correspondences on the plane's
photometrically refined collineation, and warp-and-align tracking through a large roll.

Truth: a goal-image position back-projected through the goal view's rendered depth and
projected from the camera's true pose (relaynav.tasks.groundtruth), never the features'
own collineation.
"""

import contextlib

import numpy as np
import pytest

from relaynav.features.alignment import WarpAlignTracker, match_start_goal_dense
from relaynav.tasks import TaskConfig, run_task
from relaynav.tasks.episode import open_episode
from relaynav.tasks.groundtruth import FeatureTruth, points_from_depth

#: a far start: 0.75 m from the poster, tilted and rolled 110 deg; the goal's part of the
#: poster is small and partly outside the start view
FAR = (0.22, -0.14, -0.30, 25.0, -20.0, 110.0)


def test_far_start_servoes_on_the_straight_line():
    """The far case end to end (image features, true K, EGL at 640x480): the camera centre
    within 2 % of the straight line (9.2 % with corners paired across the views), the
    measured features within a tenth of a pixel of the truth. First in the module: the
    fixture below holds the one EGL simulator a process may have."""
    r = run_task(TaskConfig(robot="free", features="image", displacement=FAR))
    m = r.metrics
    assert m.status == "converged", r.message
    assert m.straight_line_deviation < 0.02
    assert m.measurement_error_median_px < 0.1 and m.measurement_error_max_px < 0.5
    assert m.final_position_error_m < 1e-3
    assert r.cost_ms["features"] < r.cost_ms["render"]


@pytest.fixture(scope="module")
def far_episode():
    with contextlib.ExitStack() as stack:
        ep = open_episode(TaskConfig(robot="free", features="image", displacement=FAR), stack)
        match = match_start_goal_dense(ep.start_frame.rgb, ep.goal_frame.rgb)
        p_world = points_from_depth(ep.K_true, ep.T_world_goal, ep.goal_frame.depth_m, match.x_goal_px)
        truth = FeatureTruth(p_world, ep.K_true, ep.width_px, ep.height_px)
        yield ep, match, truth


def test_start_correspondences_are_sub_pixel_and_spread(far_episode):
    """Hundreds of correspondences within a tenth of a pixel of the truth (Harris corners
    paired across these views: 0.87 px median, 1.65 px max, 38 of them), spread over the
    part of the goal image the start view sees."""
    ep, match, truth = far_episode
    x_true = truth.true_positions(ep.T_world_start, ep.start_frame.depth_m)
    seen = np.all(np.isfinite(x_true), axis=1)
    assert len(match.x_goal_px) >= 200 and seen.mean() > 0.95
    err = np.linalg.norm(match.x_start_px[seen] - x_true[seen], axis=1)
    assert np.median(err) < 0.1 and err.max() < 0.3, (np.median(err), err.max())
    # spread: the points cover the goal-image region whose truth lies in the start view
    u, v = np.meshgrid(np.arange(8, ep.width_px - 8, 8.0), np.arange(8, ep.height_px - 8, 8.0))
    grid = np.column_stack([u.ravel(), v.ravel()])
    g_true = FeatureTruth(points_from_depth(ep.K_true, ep.T_world_goal, ep.goal_frame.depth_m, grid), ep.K_true,
                          ep.width_px, ep.height_px).true_positions(ep.T_world_start)
    region = grid[np.all(np.isfinite(g_true), axis=1)]
    d = np.min(np.linalg.norm(region[:, None, :] - match.x_goal_px[None, :, :], axis=2), axis=1)
    assert np.percentile(d, 95) < 25.0  # no part of the shared region is left without features


def test_tracking_through_a_large_roll_does_not_drift(far_episode):
    """The camera moves from the far start to the goal (0.4 m, 110 deg roll) in 40 rendered
    frames; each frame the goal image warped by the predicted collineation measures every
    point: the error against the truth stays a small fraction of a pixel to the end."""
    from scipy.spatial.transform import Rotation, Slerp

    ep, match, truth = far_episode
    tr = WarpAlignTracker(ep.goal_frame.rgb, match.x_goal_px, match.x_start_px, match.G_start_goal, match.on_plane)
    tr.measure(ep.T_world_start, ep.start_frame)
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix([ep.T_world_start[:3, :3], ep.T_world_goal[:3, :3]]))
    medians, maxima, counts = [], [], []
    for a in np.linspace(0.0, 1.0, 41)[1:]:
        T = np.eye(4)
        T[:3, :3] = slerp([a]).as_matrix()[0]
        T[:3, 3] = (1 - a) * ep.T_world_start[:3, 3] + a * ep.T_world_goal[:3, 3]
        ep.sim.set_camera_pose(T)
        frame = ep.sim.render()
        s, valid = tr.measure(T, frame)
        x_true = truth.true_positions(T, frame.depth_m)
        ok = valid & np.all(np.isfinite(x_true), axis=1)
        e = np.linalg.norm(s[ok] - x_true[ok], axis=1)
        medians.append(np.median(e))
        maxima.append(e.max())
        counts.append(ok.sum() / max(np.all(np.isfinite(x_true), axis=1).sum(), 1))
    assert max(medians) < 0.1 and max(maxima) < 0.4, (max(medians), max(maxima))
    assert min(counts) > 0.85  # nearly every point the camera sees is measured
    assert maxima[-1] < 0.1  # at the goal: the goal image's own points, no accumulated drift
