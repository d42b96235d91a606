"""Servo through a chain of rendered relay images (image mode), against simulator ground truth.

The relay images are rendered at known poses between a start and a goal view whose
footprints on the poster do not overlap; their pairwise matches come from the images
(Harris + SIFT homography), the plan from relaynav.planning.relay, the control from
relaynav.servo.relay. Independent of the image database (which has its own tests).
"""

import numpy as np
import pytest

from relaynav.errors import DegenerateGeometryError
from relaynav.features.tracking import match_start_goal
from relaynav.geometry.camera import invert_pose
from relaynav.planning.relay import RelayChainData, plan_relay
from relaynav.servo import ServoConfig, ServoGains, run_servo
from relaynav.servo.relay import RelayController, RelayImageFeatures
from relaynav.tasks.episode import FreeCamera
from relaynav.sim.footprint import view_overlap
from relaynav.sim.scene import load_scene, sweep_pose
from relaynav.sim.simulator import Simulator

RELAYS = [(0.2, 0.0), (0.1, 30.0), (0.0, 30.0), (-0.1, 10.0), (-0.2, 0.0)]  # (offset v m, roll deg)


@pytest.fixture(scope="module")
def chain_run():
    scene = load_scene("poster-wall")
    poses = [sweep_pose(scene, 0.0, v, 0.3, 0.0, 0.0, r) for v, r in RELAYS]
    with Simulator(scene, robot="free") as sim:
        K = np.array(sim.K)
        imgs = []
        for T in poses:
            sim.set_camera_pose(T)
            imgs.append(sim.render().rgb)
        overlap = view_overlap(scene, poses[0], poses[-1], K, sim.width, sim.height)
        try:
            direct = len(match_start_goal(imgs[0], imgs[-1]).x_start_px)
        except DegenerateGeometryError:
            direct = 0
        links = [match_start_goal(a, b) for a, b in zip(imgs[:-1], imgs[1:])]
        d_goal = float(scene.plane_normal_world @ (poses[-1][:3, 3] - scene.plane_point_world))
        plan = plan_relay(RelayChainData(tuple(m.x_start_px for m in links), tuple(m.x_goal_px for m in links)),
                          K, d_goal=d_goal, v_max=0.06, w_max=0.36)
        dur = plan.duration(0.06, 0.36)
        ctrl = RelayController(plan, K, ServoGains(gain=5.0, v_max=0.1, w_max=0.6), dur, period_s=0.04)
        sim.set_camera_pose(poses[0])
        feats = RelayImageFeatures(plan, dur, imgs, imgs[0])
        res = run_servo(FreeCamera(sim), feats, ctrl, ServoConfig(dt_s=0.04, max_time_s=dur + 15), render=sim.render,
                        T_world_goal=poses[-1], plan_end_s=dur)
    chain = RelayChainData(tuple(m.x_start_px for m in links), tuple(m.x_goal_px for m in links))
    return dict(scene=scene, poses=poses, K=K, plan=plan, res=res, ctrl=ctrl, feats=feats, overlap=overlap,
                direct=direct, d_goal=d_goal, chain=chain)


def test_start_and_goal_share_nothing(chain_run):
    assert chain_run["overlap"] == 0.0
    assert chain_run["direct"] < 8  # the direct match fails (or finds a handful of chance corners)


def test_relay_poses_are_recovered(chain_run):
    plan, poses, d = chain_run["plan"], chain_run["poses"], chain_run["d_goal"]
    T_gw = invert_pose(poses[-1])
    for i, T in enumerate(poses):
        c_true = (T_gw @ T)[:3, 3]
        assert np.linalg.norm(plan.c_scaled[i] * d - c_true) < 2e-3


def test_servo_through_three_relays_converges_with_small_tracking_error(chain_run):
    res, ctrl, feats = chain_run["res"], chain_run["ctrl"], chain_run["feats"]
    assert res.status == "converged", res.message
    assert chain_run["plan"].diagnostics.n_relays >= 3
    assert ctrl.handovers == 3
    assert np.nanmax(res.tracking_error_px) < 5.0
    assert res.goal_error_px[-1] < 0.5
    assert all(found >= 20 for _, found, _ in feats.handover_found)
    T = res.T_world_cam
    assert np.linalg.norm(T[-1, :3, 3] - chain_run["poses"][-1][:3, 3]) < 2e-3


def _plane_points(scene, K, T_world_cam, x_px):
    """World points of the poster seen at pixels x_px from a known pose (ground truth)."""
    m = np.column_stack([x_px, np.ones(len(x_px))]) @ np.linalg.inv(K).T @ T_world_cam[:3, :3].T
    c = T_world_cam[:3, 3]
    s = (scene.plane_normal_world @ (scene.plane_point_world - c)) / (m @ scene.plane_normal_world)
    return c + m * s[:, None]


def test_spec_least_squares_depths_are_ill_conditioned_on_real_relay_links(chain_run):
    """Spec section 2 step 4 solves every point's depth by least squares. On real matches
    over short relay baselines that solve is badly conditioned: the planned points leave
    the image of the planned camera motion by pixels mid-segment. The plane points' own
    depth (1 / n^T m, relaynav's default depth_source="plane") keeps them on it."""
    from relaynav.geometry.camera import project_points

    c = chain_run
    T_goal = c["poses"][-1]
    worst = {}
    for source in ("plane", "least_squares"):
        plan = plan_relay(c["chain"], c["K"], d_goal=c["d_goal"], v_max=0.06, w_max=0.36, depth_source=source)
        w = 0.0
        for i in range(1, plan.n_links + 1):
            seg = plan.segment(i)
            p_world = _plane_points(c["scene"], c["K"], c["poses"][i - 1], seg.x_start_px)
            for t in np.linspace(seg.t_start, seg.t_end, 7)[1:-1]:
                x, _ = project_points(c["K"], T_goal @ plan.camera_pose(t), p_world)
                # the worst point: an ill-conditioned solve throws single points far off
                w = max(w, float(np.linalg.norm(x - seg.points(t), axis=1).max()))
        worst[source] = w
    print(worst)
    assert worst["plane"] < 2.5
    # measured 3.1 vs 2.1 px here (3.8 vs 2.0 while the per-point solve went through the
    # normal equations, which squared its condition number)
    assert worst["least_squares"] > 1.3 * worst["plane"]


@pytest.mark.parametrize("round_corners", [False, True])
def test_feed_forward_velocity_at_relays(chain_run, round_corners):
    """The chain's straight segments meet at corners: the planned velocity jumps at each
    relay (one timing law keeps only the speed continuous). With the corners rounded over
    the hand-over window the feed-forward command is continuous."""
    plan, K = chain_run["plan"], chain_run["K"]
    dur = plan.duration(0.06, 0.36)
    ctrl = RelayController(plan, K, ServoGains(gain=5.0, v_max=10, w_max=10), dur, period_s=0.004,
                           round_corners=round_corners)
    jumps = []
    for t_relay in np.array(plan.segment_times[1:-1]) * dur:  # around each interior relay
        tw = []
        for t in np.arange(t_relay - 0.4, t_relay + 0.4, 0.004):
            s = np.full((ctrl.n_total, 2), np.nan)
            for k, _, _, _, _ in plan.handover_references(t, dur):
                # zero tracking error: the command is the feed-forward alone
                s[ctrl.slices[k - 1]] = (plan.blended_reference(k, t, dur)[0] if round_corners
                                         else plan.segment(k).reference(t, dur)[0])
            tw.append(ctrl.command(t, s, np.isfinite(s[:, 0])).twist_cam)
        jumps.append(np.abs(np.diff(np.array(tw)[:, 3:], axis=0)).max())
    jump_w = max(jumps)  # rad/s per 4 ms step
    print(f"round_corners={round_corners}: largest angular-velocity step {jump_w:.4f} rad/s per 4 ms")
    if round_corners:
        assert jump_w < 0.02  # measured 0.011: spread over the window
    else:
        assert jump_w > 0.1  # measured 0.196: the corner, which blending the feature sets alone keeps
