"""Bends only where needed (spec section 8): a coverage hole and the arm's limits.

Ground truth: synthetic chains of known cameras above a plane and ideal features (the
plane points each pair of consecutive views shares, projected with the true K). Coverage
is recounted here from the true points and the true source cameras with the spec's
bounds; the arm is driven along the planned path by the simulator's own resolved-rate
stepping (another PyBullet client than the planner's check), which stops a joint at its
limit and reports self-collision.
"""

import functools

import cv2
import numpy as np
import pytest

from relaynav.geometry.camera import intrinsics_from_fov, invert_pose, make_pose, project_points, transform_points
from relaynav.geometry.se3 import so3_log
from relaynav.planning.bends import BentPath, Waypoint, bend_where_needed
from relaynav.planning.optimal_relay import plan_optimal_relay

from test_relay_planner import Chain, _down_looking  # noqa: E402  (shared synthetic chains)

# the camera looking straight down, image x along world -y (the home view's axes)
R_DOWN = np.column_stack([[0, -1, 0], [-1, 0, 0], [0, 0, -1]]).astype(float)


def chain_through(T_world, z_plane=0.0, n_plane=100, W=640, H=480, vfov=60.0, seed=0):
    """A chain of cameras ``T_world`` (start first) above the plane z = z_plane: each link's
    points are plane points both views see. Returns (Chain in the goal frame, T_world_goal)."""
    rng = np.random.default_rng(seed)
    K = intrinsics_from_fov(W, H, vfov)
    T_wg = T_world[-1]
    T_gw = invert_pose(T_wg)
    T_goal_cam = np.stack([T_gw @ T for T in T_world])
    n = -T_wg[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    d = float(T_wg[2, 3] - z_plane)
    c = np.array([T[:3, 3] for T in T_world])
    m = 40000
    Pw = np.column_stack([rng.uniform(c[:, 0].min() - 2, c[:, 0].max() + 2, m),
                          rng.uniform(c[:, 1].min() - 2, c[:, 1].max() + 2, m), np.full(m, z_plane)])
    P = transform_points(T_gw, Pw)
    vis = []
    for T in T_goal_cam:
        x, z = project_points(K, T, P)
        vis.append((z > 0.05) & (x[:, 0] > 5) & (x[:, 0] < W - 5) & (x[:, 1] > 5) & (x[:, 1] < H - 5))
    assert not np.any(vis[0] & vis[-1]), "start and goal views overlap"
    P_links, on, xp, xn = [], [], [], []
    for i in range(1, len(T_world)):
        idx = np.flatnonzero(vis[i - 1] & vis[i])[:n_plane]
        assert len(idx) == n_plane, f"link {i}: too few common points"
        P_links.append(P[idx])
        on.append(np.ones(len(idx), bool))
        xp.append(project_points(K, T_goal_cam[i - 1], P[idx])[0])
        xn.append(project_points(K, T_goal_cam[i], P[idx])[0])
    return Chain(K, T_goal_cam, n, d, P_links, on, xp, xn), T_wg


@functools.lru_cache(maxsize=None)
def hole_chain(seed=0):
    """Start and goal 2.4 m apart; the database has nothing between them: the chain goes
    round a U through four relays 0.8-1.3 m off the line."""
    rng = np.random.default_rng(seed)
    centres = [(0, 0), (0, 0.8), (0.8, 1.3), (1.6, 1.3), (2.4, 0.8), (2.4, 0)]
    T = [make_pose(_down_looking(rng.uniform(-10, 10), rng.uniform(-5, 5), rng.uniform(-5, 5)),
                   [x, y, 1.2 * rng.uniform(0.95, 1.05)]) for x, y in centres]
    return chain_through(T, seed=seed)[0]


def true_coverage(ch, T_goal_cam):
    """(n usable, hull fraction) of a view from the true points and source cameras, with the
    spec's bounds where the plan's weights are one half: 10 px inside the image, viewing
    rays within 37.5 deg, depth ratio within 2^±0.75."""
    W, H = 640, 480
    xs = []
    c_t = T_goal_cam[:3, 3]
    for r in range(ch.N + 1):
        P = ch.P_links[max(r - 1, 0)]   # source r's features: its link with the previous image
        x, z = project_points(ch.K, T_goal_cam, P)
        c_r = ch.T_goal_cam[r][:3, 3]
        z_r = (P - c_r) @ ch.T_goal_cam[r][:3, 2]
        a, b = P - c_r, P - c_t
        ang = np.degrees(np.arccos(np.clip(np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1),
                                           -1, 1)))
        with np.errstate(divide="ignore", invalid="ignore"):
            ok = (z > 0) & (x[:, 0] > 9.5) & (x[:, 0] < W - 10.5) & (x[:, 1] > 9.5) & (x[:, 1] < H - 10.5)
            ok &= (ang <= 37.5) & (np.abs(np.log2(z / z_r)) <= 0.75)
        xs.append(x[ok])
    x = np.vstack(xs)
    area = cv2.contourArea(cv2.convexHull(x.astype(np.float32))) / (W * H) if len(x) >= 3 else 0.0
    return len(x), area


def test_a_hole_in_the_database_bends_the_path_and_coverage_is_kept_everywhere():
    ch = hole_chain()
    plan = plan_optimal_relay(ch.data(), ch.K, d_goal=ch.d, max_transfer_error_px=1e-6)
    t = np.linspace(0.0, 1.0, 81)
    # the premise: the straight path crosses the hole (no feature of any image usable there)
    straight = [true_coverage(ch, T) for T in plan.camera_pose(t)]
    assert min(n for n, _ in straight) < 12
    bent = bend_where_needed(plan, v_max=0.2, w_max=0.5)
    rep = bent.bends
    assert not bent.is_straight and rep.feasible and not rep.final_reasons
    assert rep.route[0] == "start" and rep.route[-1] == "goal" and rep.bends
    assert rep.straight_reasons and all("coverage lacking on start -> goal" in r for r in rep.straight_reasons)
    assert all(b.reasons for b in rep.bends)
    # covered everywhere, by the truth
    for tk, T in zip(t, bent.camera_pose(t)):
        n, area = true_coverage(ch, T)
        assert n >= 12 and area >= 0.10, (tk, n, area)
    # as little bend as possible: longer than the line, shorter than the relays' path
    C = bent.camera_pose(np.linspace(0, 1, 2001))[:, :3, 3]
    length = np.sum(np.linalg.norm(np.diff(C, axis=0), axis=1))
    line = np.linalg.norm(ch.T_goal_cam[0][:3, 3])
    relays = np.sum(np.linalg.norm(np.diff(ch.T_goal_cam[:, :3, 3], axis=0), axis=1))
    assert line < length < relays
    # the start and goal are the chain's
    assert np.abs(bent.camera_pose(0.0) - ch.T_goal_cam[0]).max() < 1e-8
    assert np.abs(bent.camera_pose(1.0) - np.eye(4)).max() < 1e-10


def test_full_coverage_keeps_the_straight_path():
    rng = np.random.default_rng(1)
    T = [make_pose(_down_looking(rng.uniform(-10, 10), rng.uniform(-5, 5), rng.uniform(-5, 5)),
                   [x, rng.uniform(-0.1, 0.1), 1.2]) for x in (0.0, 0.6, 1.2, 1.8, 2.4)]
    ch = chain_through(T)[0]
    plan = plan_optimal_relay(ch.data(), ch.K, d_goal=ch.d, max_transfer_error_px=1e-6)
    out = bend_where_needed(plan, v_max=0.2, w_max=0.5)
    assert out.is_straight and out.bends.straight and not out.bends.straight_reasons
    t = np.linspace(0, 1, 11)
    assert np.array_equal(out.camera_pose(t), plan.camera_pose(t))
    assert out.duration(0.2, 0.5) == plan.duration(0.2, 0.5)


def test_rounded_corners_keep_the_velocity_continuous_and_within_the_limits():
    rng = np.random.default_rng(3)
    R = [_down_looking(*rng.uniform(-40, 40, 3)) for _ in range(4)]
    c = [np.zeros(3), np.array([0.4, 0.1, 0.0]), np.array([0.5, 0.6, 0.1]), np.array([1.0, 0.7, 0.0])]
    wps = [Waypoint(str(k), Rk.T, ck) for k, (Rk, ck) in enumerate(zip(R, c))]
    costs = [float(np.linalg.norm(b - a)) for a, b in zip(c[:-1], c[1:])]
    path = BentPath.through(wps, costs)
    s = np.linspace(0, 1, 20001)
    Rs, cs = path.poses(s)
    ds = s[1] - s[0]
    v = np.diff(cs, axis=0) / ds
    w = np.array([so3_log(a.T @ b) for a, b in zip(Rs[:-1], Rs[1:])]) / ds
    # C1: the largest step of the velocity is O(ds) (a corner would keep it finite)
    assert np.abs(np.diff(v, axis=0)).max() < 1e-3 and np.abs(np.diff(w, axis=0)).max() < 1e-3
    # never faster than the faster adjacent segment (speed per unit arc parameter)
    seg_speed = np.array(costs) / np.diff(path.sigma)
    assert np.linalg.norm(v, axis=1).max() <= seg_speed.max() * (1 + 1e-6)
    # the waypoints' ends exact; the corners cut by at most h |v_b - v_a| / 4
    assert np.allclose(path.poses([0.0])[1], c[0]) and np.allclose(path.poses([1.0])[1], c[-1])
    for k in (1, 2):
        vb_va = np.linalg.norm((c[k + 1] - c[k]) / (path.sigma[k + 1] - path.sigma[k])
                               - (c[k] - c[k - 1]) / (path.sigma[k] - path.sigma[k - 1]))
        d = np.linalg.norm(cs - c[k], axis=1).min()
        assert d == pytest.approx(path.half[k] * vb_va / 4, rel=1e-3)


def arm_chain():
    """Start and goal either side of the arm's base, low (0.25 m): the straight line passes
    over the base, where the arm folds into itself; the relays pass in front of it."""
    centres = [(0.05, 0.5), (0.25, 0.3), (0.35, 0.0), (0.25, -0.3), (0.05, -0.5)]
    return chain_through([make_pose(R_DOWN, [x, y, 0.25]) for x, y in centres], z_plane=-0.3)


def follow(sim, T_world_plan, dt=0.05):
    """Drive the simulated arm along the planned poses by resolved-rate steps; returns
    (joint limit hit, self-collision, largest position error to the plan [m])."""
    hit_limit = touched = False
    err = 0.0
    for T_next in T_world_plan[1:]:
        T = sim.T_world_cam()
        R = T[:3, :3]
        twist = np.concatenate([R.T @ (T_next[:3, 3] - T[:3, 3]), so3_log(R.T @ T_next[:3, :3])]) / dt
        sim.apply_camera_twist(twist, dt)
        hit_limit |= sim.at_joint_limit()
        touched |= sim.in_self_collision()
        err = max(err, float(np.linalg.norm(sim.T_world_cam()[:3, 3] - T_next[:3, 3])))
    return hit_limit, touched, err


def test_a_goal_near_the_arm_limits_gives_a_path_that_stays_inside_them():
    from relaynav.sim.kinematics import ArmKinematics
    from relaynav.sim.simulator import Simulator
    from relaynav.tasks.relay import arm_path_check

    ch, T_wg = arm_chain()
    plan = plan_optimal_relay(ch.data(), ch.K, d_goal=ch.d, max_transfer_error_px=1e-6)
    with ArmKinematics() as kin, Simulator("poster-wall", robot="xarm6", renderer="tiny", width=64,
                                           height=48) as sim:
        sim.set_camera_pose(T_wg @ ch.T_goal_cam[0])
        q0 = sim.joint_positions()
        bent = bend_where_needed(plan, v_max=0.1, w_max=0.5, arm_check=arm_path_check(kin, T_wg), arm_state=q0)
        rep = bent.bends
        assert not bent.is_straight and rep.feasible and not rep.final_reasons
        assert any(r.startswith("arm on start -> goal") for r in rep.straight_reasons)
        assert all(any(r.startswith("arm on") for r in b.reasons) for b in rep.bends)
        t = np.linspace(0, 1, 301)
        # the premise, by the simulator: the straight path is not followed
        straight = follow(sim, T_wg @ plan.camera_pose(t))
        assert straight[0] or straight[1] or straight[2] > 0.01
        sim.set_joint_positions(q0)
        limit, touched, err = follow(sim, T_wg @ bent.camera_pose(t))
        assert not limit and not touched and err < 2e-3
        assert np.linalg.norm(sim.T_world_cam()[:3, 3] - T_wg[:3, 3]) < 2e-3


def block_chain(seed=0, box=((1.2, 0.0), 0.25, 0.35), n_plane=120, n_box=100):
    """Five cameras along x, 1.2 m over a plane with a box block on it (centre, half-size,
    height, in metres); each link's points are those both views see, a box face hiding what
    is behind it (an analytic ray-box slab test). Returns (Chain, T_world_goal, box)."""
    rng = np.random.default_rng(seed)
    W, H = 640, 480
    K = intrinsics_from_fov(W, H, 60.0)
    T_world = [make_pose(_down_looking(rng.uniform(-10, 10), rng.uniform(-4, 4), rng.uniform(-4, 4)),
                         [x, rng.uniform(-0.1, 0.1), 1.2]) for x in (0.0, 0.6, 1.2, 1.8, 2.4)]
    (bx, by), hs, hz = box
    m = 30000
    Pp = np.column_stack([rng.uniform(-2, 4.4, m), rng.uniform(-2, 2, m), np.zeros(m)])
    Pp = Pp[(np.abs(Pp[:, 0] - bx) > hs) | (np.abs(Pp[:, 1] - by) > hs)]
    k = 4000
    faces = [np.column_stack([rng.uniform(-hs, hs, k), rng.uniform(-hs, hs, k), np.full(k, hz)])]
    for axis, sign in ((0, 1), (0, -1), (1, 1), (1, -1)):
        f = np.column_stack([rng.uniform(-hs, hs, k), rng.uniform(-hs, hs, k), rng.uniform(0.02, hz, k)])
        f[:, axis] = sign * hs
        faces.append(f)
    Pb = np.vstack(faces) + np.array([bx, by, 0.0])
    Pw = np.vstack([Pp, Pb])
    on = np.arange(len(Pw)) < len(Pp)
    lo, hi = np.array([bx - hs, by - hs, 0.0]), np.array([bx + hs, by + hs, hz])
    T_wg = T_world[-1]
    T_gw = invert_pose(T_wg)
    P = transform_points(T_gw, Pw)
    T_goal_cam = np.stack([T_gw @ T for T in T_world])
    vis = []
    for T in T_world:
        x, z = project_points(K, invert_pose(T_wg) @ T, P)
        ok = (z > 0.05) & (x[:, 0] > 5) & (x[:, 0] < W - 5) & (x[:, 1] > 5) & (x[:, 1] < H - 5)
        vis.append(ok & ~box_hides(T[:3, 3], Pw, lo, hi))
    assert not np.any(vis[0] & vis[-1])
    P_links, on_links, xp, xn = [], [], [], []
    for i in range(1, 5):
        both = vis[i - 1] & vis[i]
        idx = np.concatenate([rng.permutation(np.flatnonzero(both & on))[:n_plane],
                              rng.permutation(np.flatnonzero(both & ~on))[:n_box]])
        P_links.append(P[idx])
        on_links.append(on[idx])
        xp.append(project_points(K, T_goal_cam[i - 1], P[idx])[0])
        xn.append(project_points(K, T_goal_cam[i], P[idx])[0])
    return Chain(K, T_goal_cam, -T_wg[:3, :3].T @ np.array([0.0, 0.0, 1.0]), 1.2, P_links, on_links, xp, xn), \
        T_wg, (lo, hi)


def box_hides(c_world, P_world, lo, hi):
    """(n,) the segment from the camera centre to each point crosses the box's interior (slab test)."""
    D = P_world - c_world
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - c_world) / D, (hi - c_world) / D
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    return (t_near < t_far - 1e-9) & (t_near < 1 - 1e-6) & (t_far > 1e-9) & ~(np.isclose(t_near, 1, atol=1e-6))


def test_a_feature_hidden_by_a_block_in_a_planned_view_is_not_used_there():
    ch, T_wg, (lo, hi) = block_chain()
    plan = plan_optimal_relay(ch.data(), ch.K, d_goal=ch.d, max_transfer_error_px=1e-6, off_plane=True)
    # the block seen as prisms: the tallest one is the box (its top face's points), others
    # are strips of its sides seen by one link only
    top = max(plan.prisms, key=lambda p: p.height)
    assert top.height * ch.d == pytest.approx(hi[2], abs=0.01)
    t = np.linspace(0, 1, 41)
    w = plan.weights(t)
    T_world_cam = T_wg @ plan.camera_pose(t)
    P_world = transform_points(T_wg, plan.X_goal * ch.d)
    own = np.zeros(plan.n_points, bool)
    for p in plan.prisms:
        own[p.rows] = True
    n_hidden = 0
    for k in range(len(t)):
        hidden = box_hides(T_world_cam[k][:3, 3], P_world, lo, hi) & ~own
        n_hidden += hidden.sum()
        assert np.all(w[k][hidden] < 0.5), (t[k], np.flatnonzero(hidden & (w[k] >= 0.5)))
    assert n_hidden > 50   # the block does hide features on the way
    # and the rest are not thrown away: the occlusion weight is 1 for most visible features
    from relaynav.planning.occlusion import occlusion_weights

    w_occ = occlusion_weights(plan.prisms, plan.X_goal, plan.camera_pose(t)[:, :3, 3] / ch.d)
    vis = np.array([~box_hides(T[:3, 3], P_world, lo, hi) for T in T_world_cam])
    assert np.mean(w_occ[vis] == 1.0) > 0.9
    # what the servo gets: the plane's points, still hidden by the blocks
    flat = plan.plane_only()
    assert flat.n_points == plan.on_plane.sum() and len(flat.prisms) == len(plan.prisms)
    assert np.array_equal(flat.weights(t), w[:, plan.on_plane])


def test_the_weighted_servo_follows_the_bent_path_without_a_velocity_jump():
    """A free camera (exact kinematics) with ideal features of the true points servoed along
    the bent path round the hole: it converges, stays on the planned path, and its command
    has no jump at the corners or where the sources change."""
    from relaynav.servo.controllers import ServoGains
    from relaynav.servo.feature_sources import WeightedPlannedController
    from relaynav.servo.kinematic import IdealFeatures, KinematicCamera
    from relaynav.servo.loop import ServoConfig, run_servo

    ch = hole_chain()
    plan = bend_where_needed(plan_optimal_relay(ch.data(), ch.K, d_goal=ch.d, max_transfer_error_px=1e-6),
                             v_max=0.6, w_max=1.0)
    assert not plan.is_straight
    dur, dt = plan.duration(0.6, 1.0), 0.04
    P = np.full((plan.n_points, 3), np.nan)   # each feature's true point, in the goal frame (= world here)
    for r in range(plan.n_sources):
        P[plan.source_of == r] = ch.P_links[max(r - 1, 0)]
    ctrl = WeightedPlannedController(plan, ch.K, ServoGains(gain=5.0, v_max=1.0, w_max=1.6), dur, period_s=dt)
    res = run_servo(KinematicCamera(ch.T_goal_cam[0]), IdealFeatures(P, ch.K, 640, 480), ctrl,
                    ServoConfig(dt_s=dt, max_time_s=dur + 10), T_world_goal=np.eye(4), plan_end_s=dur)
    assert res.status == "converged", res.message
    assert np.linalg.norm(res.T_world_cam[-1][:3, 3]) < 1e-3
    # on the planned path, time for time
    t = np.clip(res.t_s / dur, 0, 1)
    off = np.linalg.norm(res.T_world_cam[:, :3, 3] - plan.camera_pose(t)[:, :3, 3], axis=1)
    assert off.max() < 0.01 * np.linalg.norm(ch.T_goal_cam[0][:3, 3])
    # no jump: the largest change of the commanded velocity per period within 2x the plan's own
    # (the planned velocity's own largest step per period inside the plan, its direction
    # turning at the corners: the energy law keeps its speed constant)
    C = plan.camera_pose(np.arange(0, dur, dt) / dur)[:, :3, 3]
    v_plan = np.diff(C, axis=0) / dt
    plan_step = np.linalg.norm(np.diff(v_plan, axis=0), axis=1).max()
    R = res.T_world_cam[:, :3, :3]
    v_world = np.einsum("mij,mj->mi", R, res.twist_cam[:, :3])
    inside = (res.t_s > 5 * dt) & (res.t_s < dur - dt)   # after the first periods' catch-up
    steps = np.linalg.norm(np.diff(v_world[inside], axis=0), axis=1)
    # measured: 0.0203 m/s against the plan's 0.0202 m/s
    assert steps.max() <= 2.0 * plan_step


def test_a_stored_pose_nearer_the_line_gives_a_shorter_bend():
    """Any localized pose can be a corner (e.g. one stored in the database, without features
    of its own in the plan): a pose between the relays and the line, whose view the relays'
    features still cover, shortens the bent path; coverage is kept by the truth."""
    ch = hole_chain()
    plan = plan_optimal_relay(ch.data(), ch.K, d_goal=ch.d, max_transfer_error_px=1e-6)
    via_relays = bend_where_needed(plan, v_max=0.2, w_max=0.5)
    T = ch.T_goal_cam[2].copy()
    # midway between relays 2 and 3, a third of the way towards the start-goal line
    T[:3, 3] = (2 / 3) * 0.5 * (ch.T_goal_cam[2][:3, 3] + ch.T_goal_cam[3][:3, 3]) \
        + (1 / 3) * 0.5 * ch.T_goal_cam[0][:3, 3]
    stored = Waypoint("stored 7", T[:3, :3].T, T[:3, 3] / ch.d)
    bent = bend_where_needed(plan, v_max=0.2, w_max=0.5, extra_waypoints=(stored,))
    assert bent.bends.route == ("start", "stored 7", "goal") and bent.bends.feasible
    assert bent.duration(0.2, 0.5) < 0.9 * via_relays.duration(0.2, 0.5)
    for T in bent.camera_pose(np.linspace(0, 1, 61)):
        n, area = true_coverage(ch, T)
        assert n >= 12 and area >= 0.10



def test_a_coverage_dip_between_two_samples_is_caught():
    """The spread jumps when the feature at a corner of the hull leaves: here feature A
    leaves the image (right border) at t = 0.5015 and B enters (left border) at 0.5045,
    and the other features span 2.6 % of the image. Views at t = 0.50 and 0.51 each see
    A or B (22 %), the view at 0.503 neither; the bends' count on samples 0.01 apart
    (features usable at a sample and its neighbours) finds the gap, a view-by-view count
    does not. A camera 1 m over the plane translating 0.2 m along x, f = 500 px."""
    from relaynav.planning.bends import coverage_gaps, sampled_coverage
    from relaynav.planning.optimal_relay import OptimalRelayPlan

    f, W, H = 500.0, 640, 480
    K = np.array([[f, 0, 320.0], [0, f, 240.0], [0, 0, 1]])
    c0 = np.array([0.2, 0.0, 0.0])
    # image positions at t = 0 (the image moves 100 px to the right by t = 1)
    x0 = [(x, y) for y in np.linspace(40, 440, 11) for x in (310.0, 330.0)] + [(579.35, 240.0), (-40.95, 240.0)]
    X = np.array([[(x - 320) / f + c0[0], (y - 240) / f, 1.0] for x, y in x0])
    plan = OptimalRelayPlan(K=K, d_goal=1.0, criterion="energy", R0=np.eye(3), c0_scaled=c0, n=np.array([0, 0, 1.0]),
                            X_goal=X, source_of=np.ones(len(X), int), x_source_px=X[:, :2] * f + [320, 240],
                            source_R=np.stack([np.eye(3)] * 2), source_c=np.stack([c0, np.zeros(3)]),
                            chain_error_px=np.zeros(1), image_size=(W, H), margin_px=20.0,
                            max_angle_deg=45.0, max_scale=2.0)
    t = np.linspace(0.0, 1.0, 101)
    R, c = plan._poses(t)
    assert plan.coverage_at(R, c)[2].all()                      # every view by itself: covered
    _, area_dip, covered_dip = plan.coverage_at(*plan._poses(np.array([0.503])))
    assert not covered_dip[0] and area_dip[0] < 0.03            # the view in between is not
    n, area, covered = sampled_coverage(plan, R, c)
    assert np.flatnonzero(~covered).tolist() == [50, 51]
    gaps, frac = coverage_gaps(plan, R, c, t, "start -> goal")
    assert gaps == ("coverage lacking on start -> goal over t in [0.500, 0.510]: their spread 2.6 % of the image "
                    "at worst (10 % needed)",) and frac == pytest.approx(2 / 101)
