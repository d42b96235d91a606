"""The optimal start-to-goal path through relay images (spec section 8), on synthetic chains.

Ground truth: the chain's true camera poses and plane points (tests/test_relay_planner's
generator); the straight path and the geodesic built here with scipy.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from relaynav.geometry.camera import project_points
from relaynav.planning.optimal_relay import COVERAGE_MIN_FEATURES, plan_optimal_relay

from test_relay_planner import make_chain  # noqa: E402  (the shared synthetic-chain generator)

T_GRID = np.linspace(0.0, 1.0, 11)


def straight_poses(T_goal_start, t):
    """(m, 4, 4) T_goal_cam on the optimal path: slerp of the rotation, straight centre."""
    R = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T_goal_start[:3, :3], np.eye(3)])))(t).as_matrix()
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = (1 - t)[:, None] * T_goal_start[:3, 3]
    return T


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_planned_features_are_the_projection_of_the_straight_path(seed):
    ch = make_chain(seed=seed, N=4)
    plan = plan_optimal_relay(ch.data(), ch.K, d_goal=ch.d, max_transfer_error_px=1e-6)
    # the start pose from the chain, exact on exact data
    assert np.abs(plan.camera_pose(0.0) - ch.T_goal_cam[0]).max() < 1e-8
    assert np.abs(plan.camera_pose(1.0) - np.eye(4)).max() < 1e-12
    T = straight_poses(ch.T_goal_cam[0], T_GRID)
    assert np.abs(plan.camera_pose(T_GRID) - T).max() < 1e-8
    # every feature's planned position: its physical point seen from the straight path
    P = plan.X_goal * ch.d
    x_plan, z_plan = plan.points(T_GRID), plan.depths(T_GRID)
    for k, Tk in enumerate(T):
        x, z = project_points(ch.K, Tk, P)
        front = z > 0
        assert np.abs(x_plan[k][front] - x[front]).max() < 1e-6
        assert np.abs(z_plan[k] - z).max() < 1e-8
    # and the source features lie where the sources saw them
    for r in range(plan.n_sources):
        rows = plan.source_of == r
        x, _ = project_points(ch.K, ch.T_goal_cam[r], P[rows])
        assert np.abs(x - plan.x_source_px[rows]).max() < 1e-6


def test_weights_are_smooth_and_cover_the_path():
    ch = make_chain(seed=0, N=4, n_plane=120)
    plan = plan_optimal_relay(ch.data(), ch.K, d_goal=ch.d, max_transfer_error_px=1e-6)
    t = np.linspace(0, 1, 2001)
    w = plan.weights(t)
    assert np.all((w >= 0) & (w <= 1))
    # no jump: halving the time step halves the largest change of a weight (Lipschitz);
    # a jump would keep it
    d1 = np.abs(np.diff(w, axis=0)).max()
    d2 = np.abs(np.diff(plan.weights(np.linspace(0, 1, 4001)), axis=0)).max()
    assert d2 < 0.6 * d1
    # the start's points are in use at the start, the goal's at the goal
    assert w[0, plan.source_of == 0].max() > 0.9
    goal = plan.source_of == plan.n_sources - 1
    assert w[-1, goal].min() > 0 and w[-1, goal].mean() > 0.9
    # enough usable features everywhere (the chain's links overlap only partly, so their
    # spread mid-path is the chain's, measured by coverage(), not bounded here)
    cov = [plan.coverage(ti) for ti in np.linspace(0, 1, 41)]
    assert min(c.n_usable for c in cov) >= COVERAGE_MIN_FEATURES, [(c.t, c.n_usable) for c in cov]
    assert cov[0].covered and cov[-1].covered


@pytest.mark.parametrize("seed", [0, 3])
def test_off_plane_points_are_planned_at_their_true_positions(seed):
    """Relief (spec section 8, off-plane points): each link's points off the plane, from the
    pair's scaled depths brought to the goal frame, are where they physically are, and so
    their planned images are their projections from the straight path."""
    ch = make_chain(seed=seed, N=3, n_plane=30, n_off=10, relief=0.3)
    flat = plan_optimal_relay(ch.data(), ch.K, d_goal=ch.d, max_transfer_error_px=1e-6)
    plan = plan_optimal_relay(ch.data(), ch.K, d_goal=ch.d, max_transfer_error_px=1e-6, off_plane=True)
    off = ~plan.on_plane
    assert flat.on_plane is None and off.sum() == 10 * (ch.N + 1)   # link 1's in the start image too
    # the plane points are unchanged
    assert np.array_equal(plan.X_goal[plan.on_plane], flat.X_goal)
    for r in range(plan.n_sources):
        rows = off & (plan.source_of == r)
        link = max(r - 1, 0)
        P_true = ch.P_links[link][~ch.on_plane[link]]
        assert np.abs(plan.X_goal[rows] * ch.d - P_true).max() < 1e-6, r
    # and planned in each view where the true point projects
    P_all = np.full((plan.n_points, 3), np.nan)
    for r in range(plan.n_sources):
        link = max(r - 1, 0)
        P_all[off & (plan.source_of == r)] = ch.P_links[link][~ch.on_plane[link]]
    x_plan = plan.points(T_GRID)
    for k, Tk in enumerate(straight_poses(ch.T_goal_cam[0], T_GRID)):
        x, z = project_points(ch.K, Tk, P_all[off])
        front = z > 0
        assert np.abs(x_plan[k][off][front] - x[front]).max() < 1e-6
