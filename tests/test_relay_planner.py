"""The N-image relay planner (spec section 4) against independent ground truth.

Ground truth: a synthetic chain of N+1 known cameras above a plane (world plane Z = 0,
cameras looking down, start and goal views disjoint), each link's matches = the plane
points visible in both views of the pair, projected with the true K. The ideal camera
path is computed here independently of the planner: scipy Slerp for the rotations, linear
interpolation of the centres, the timing law's segment lengths from the true poses and
its inverse by root finding.
"""

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq
from scipy.spatial.transform import Rotation, Slerp

from relaynav.errors import InputError, PlanningError
from relaynav.geometry.camera import intrinsics_from_fov, invert_pose, make_pose, project_points, transform_points
from relaynav.geometry.homography import fit_homography_dlt
from relaynav.geometry.synthetic import perturb_intrinsics
from relaynav.geometry.two_view import estimate_two_view_geometry
from relaynav.planning import plan_two_view
from relaynav.geometry.relay_chain import link_collineation, link_homography
from relaynav.planning import relay as rl
from relaynav.planning.relay import (ChainInconsistentError, ChainSignError, RelayChainData, compose_chain,
                                     plan_relay)
from relaynav.servo.interaction import interaction_matrix

V_MAX, W_MAX = 0.2, 0.5


# ---------------------------------------------------------------------------------------
# Synthetic chains
# ---------------------------------------------------------------------------------------

@dataclass
class Chain:
    K: np.ndarray
    T_goal_cam: np.ndarray  # (N+1, 4, 4) true poses in the goal frame (metres)
    n: np.ndarray
    d: float
    P_links: list  # per link (n_i, 3) points in the goal frame
    on_plane: list
    x_prev: list
    x_next: list

    @property
    def N(self):
        return len(self.x_prev)

    def data(self, **kw):
        return RelayChainData(tuple(self.x_prev), tuple(self.x_next), **kw)


def _down_looking(yaw_deg, tilt_x_deg, tilt_y_deg):
    base = np.column_stack([[1, 0, 0], [0, -1, 0], [0, 0, -1]]).astype(float)
    return base @ Rotation.from_euler("zxy", [yaw_deg, tilt_x_deg, tilt_y_deg], degrees=True).as_matrix()


def make_chain(seed=0, N=4, spacing=1.2, height=1.2, n_plane=30, n_off=0, relief=0.2, vfov=60.0,
               max_yaw=35.0, max_tilt=12.0, disjoint=True, W=640, H=480):
    rng = np.random.default_rng(seed)
    K = intrinsics_from_fov(W, H, vfov)
    xs = (np.arange(N + 1) - N / 2) * spacing
    T_world = []
    for k in range(N + 1):
        c = np.array([xs[k] + rng.uniform(-0.1, 0.1), rng.uniform(-0.2, 0.2), height * rng.uniform(0.85, 1.2)])
        R = _down_looking(rng.uniform(-max_yaw, max_yaw), rng.uniform(-max_tilt, max_tilt),
                          rng.uniform(-max_tilt, max_tilt))
        T_world.append(make_pose(R, c))
    T_wg = T_world[-1]
    T_gw = invert_pose(T_wg)
    T_goal_cam = np.stack([T_gw @ T for T in T_world])
    n = -T_wg[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    d = float(T_wg[2, 3])
    m = 20000
    Pw = np.column_stack([rng.uniform(xs[0] - 3, xs[-1] + 3, m), rng.uniform(-2.5, 2.5, m), np.zeros(m)])
    off = np.zeros(m, bool)
    if n_off:
        off[: m // 3] = True
        Pw[off, 2] = rng.uniform(0.3, 1.0, off.sum()) * relief
    P = transform_points(T_gw, Pw)
    vis = []
    for T in T_goal_cam:
        x, z = project_points(K, T, P)
        ok = (z > 0.05) & np.all(np.isfinite(x), axis=1)
        ok &= (x[:, 0] > 5) & (x[:, 0] < W - 5) & (x[:, 1] > 5) & (x[:, 1] < H - 5)
        vis.append(ok)
    if disjoint and N > 1:
        assert not np.any(vis[0] & vis[-1]), "start and goal views overlap"
    P_links, on_plane, xp, xn = [], [], [], []
    for i in range(1, N + 1):
        both = vis[i - 1] & vis[i]
        ip = np.flatnonzero(both & ~off)[:n_plane]
        io = np.flatnonzero(both & off)
        if n_off and len(ip) >= 4:
            # Off-plane points must be off the plane in the images too: a point whose
            # parallax is within the collineation's 1 px inlier threshold is a plane point
            # to any robust fit (hypothesis found one at 0.86 px, seed 4025).
            H_link = fit_homography_dlt(project_points(K, T_goal_cam[i - 1], P[ip])[0],
                                        project_points(K, T_goal_cam[i], P[ip])[0])
            xo_prev = project_points(K, T_goal_cam[i - 1], P[io])[0]
            xo_next = project_points(K, T_goal_cam[i], P[io])[0]
            xo_h = np.column_stack([xo_prev, np.ones(len(io))]) @ H_link.T
            parallax = np.linalg.norm(xo_next - xo_h[:, :2] / xo_h[:, 2:], axis=1)
            io = io[parallax > 3.0]
        io = io[:n_off]
        assert len(ip) == n_plane and len(io) == n_off, f"link {i}: too few common points"
        idx = np.concatenate([ip, io])
        P_links.append(P[idx])
        on_plane.append(np.arange(len(idx)) < n_plane)
        xp.append(project_points(K, T_goal_cam[i - 1], P[idx])[0])
        xn.append(project_points(K, T_goal_cam[i], P[idx])[0])
    return Chain(K, T_goal_cam, n, d, P_links, on_plane, xp, xn)


def q_law(t, criterion):
    return t if criterion == "energy" else 3 * t * t - 2 * t ** 3


def dq_law(t, criterion):
    return 1.0 if criterion == "energy" else 6 * t * (1 - t)


def ideal_timing(ch, criterion, v_max=1.0, w_max=1.0):
    """(sigma, t_knots) from the true poses, the inverse of q by root finding."""
    C = ch.T_goal_cam[:, :3, 3]
    Q = Rotation.from_matrix(ch.T_goal_cam[:, :3, :3])
    L = [max(np.linalg.norm(C[i] - C[i - 1]) / v_max, (Q[i - 1].inv() * Q[i]).magnitude() / w_max)
         for i in range(1, ch.N + 1)]
    sigma = np.concatenate([[0.0], np.cumsum(L) / np.sum(L)])
    tk = np.array([0.0] + [brentq(lambda t, s=s: q_law(t, criterion) - s, 0, 1, xtol=1e-15) for s in sigma[1:-1]]
                  + [1.0])
    return sigma, tk, np.array(L)


def ideal_pose(ch, criterion, t, v_max=1.0, w_max=1.0):
    sigma, _, _ = ideal_timing(ch, criterion, v_max, w_max)
    s = q_law(t, criterion)
    j = int(np.clip(np.searchsorted(sigma, s, side="right"), 1, ch.N))
    tau = (s - sigma[j - 1]) / (sigma[j] - sigma[j - 1])
    a, b = ch.T_goal_cam[j - 1], ch.T_goal_cam[j]
    R = Slerp([0, 1], Rotation.from_matrix(np.stack([a[:3, :3], b[:3, :3]])))([tau]).as_matrix()[0]
    return make_pose(R, (1 - tau) * a[:3, 3] + tau * b[:3, 3])


@pytest.fixture(scope="module")
def chain4():
    return make_chain(0, N=4)


@pytest.fixture(scope="module")
def plans4(chain4):
    return {c: plan_relay(chain4.data(), chain4.K, d_goal=chain4.d, criterion=c) for c in ("energy", "acceleration")}


# ---------------------------------------------------------------------------------------
# Geometry of the chain
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_relay_poses_normal_and_dets_exact(seed):
    ch = make_chain(seed, N=4)
    plan = plan_relay(ch.data(), ch.K, d_goal=ch.d)
    R_true = np.transpose(ch.T_goal_cam[:, :3, :3], (0, 2, 1))
    c_true = ch.T_goal_cam[:, :3, 3] / ch.d
    assert np.abs(plan.R - R_true).max() < 1e-8
    assert np.abs(plan.c_scaled - c_true).max() < 1e-8
    assert np.abs(plan.n - ch.n).max() < 1e-8
    D = plan.diagnostics
    ratio = 1 - c_true @ ch.n
    assert np.allclose(D.det_H, ratio, atol=1e-8)          # det Ĥ_i = 1 - n^T c̄_i
    assert np.allclose(D.plane_distance_ratio, ratio, atol=1e-8)
    assert max(D.link_transfer_max_px) < 1e-6
    assert D.n_links == 4 and D.n_relays == 3 and sum(D.link_n_plane_depth) == sum(D.link_n_plane_inliers)
    # the spec's least-squares depths need no plane fallback on noiseless data
    D_ls = plan_relay(ch.data(), ch.K, d_goal=ch.d, depth_source="least_squares").diagnostics
    assert sum(D_ls.link_n_plane_depth) == 0
    print(f"seed {seed}: d_i/d^f = {np.round(ratio, 3)}, normal rule {D.normal_rule}")


def test_camera_pose_is_the_ideal_piecewise_path(chain4, plans4):
    for crit, plan in plans4.items():
        sigma, tk, _ = ideal_timing(chain4, crit)
        assert np.allclose(plan.segment_times, tk, atol=1e-12)
        assert np.allclose(plan.diagnostics.sigma, sigma, atol=1e-12)
        for t in np.concatenate([np.linspace(0, 1, 41), tk]):
            T = plan.camera_pose(t)
            assert np.abs(T - ideal_pose(chain4, crit, t)).max() < 1e-8
        assert np.abs(plan.camera_pose(0.0) - chain4.T_goal_cam[0]).max() < 1e-8
        assert np.abs(plan.camera_pose(1.0) - np.eye(4)).max() < 1e-12
        for i, ti in enumerate(tk):  # the camera is at relay i at t_i
            assert np.abs(plan.camera_pose(ti) - chain4.T_goal_cam[i]).max() < 1e-8
        assert np.array_equal(plan.segment_index(np.array(plan.segment_times)), [1, 2, 3, 4, 4])


def test_segment_points_equal_projection_and_ends_exact(chain4, plans4):
    worst = 0.0
    for crit, plan in plans4.items():
        for i in range(1, chain4.N + 1):
            seg = plan.segment(i)
            lo, hi = seg.valid_interval
            ts = np.unique(np.concatenate([np.linspace(lo, hi, 31), [seg.t_start, seg.t_end]]))
            x = seg.points(ts)
            z = seg.depths(ts)
            for k, t in enumerate(ts):
                xt, zt = project_points(chain4.K, ideal_pose(chain4, crit, t), chain4.P_links[i - 1])
                worst = max(worst, np.abs(x[k] - xt).max())
                assert np.abs(x[k] - xt).max() < 1e-6
                assert np.abs(z[k] - zt).max() < 1e-8 * chain4.d  # depths in metres with d̂ = d
            assert np.abs(seg.points(seg.t_start) - chain4.x_prev[i - 1]).max() < 1e-9
            assert np.abs(seg.points(seg.t_end) - chain4.x_next[i - 1]).max() < 1e-9
            for outside in [t for t, ok in ((0.0, lo > 0), (1.0, hi < 1)) if ok]:
                with pytest.raises(InputError, match=f"segment {i} is defined"):
                    seg.points(outside)
    print(f"max deviation from the projection of the ideal path: {worst:.2e} px")


def test_depths_use_the_relay_plane_distance(chain4, plans4):
    plan = plans4["energy"]
    errs_df = []
    for i in range(1, chain4.N + 1):
        seg = plan.segment(i)
        t = 0.5 * (seg.t_start + seg.t_end)
        z_true = project_points(chain4.K, ideal_pose(chain4, "energy", t), chain4.P_links[i - 1])[1]
        z = seg.depths(t)
        assert np.abs(z / z_true - 1).max() < 1e-9
        # what d̂^f instead of d̂_i = d̂^f (1 - n^T c̄_i) would give
        z_df = z * chain4.d / seg.d_hat
        errs_df.append(100 * np.abs(z_df / z_true - 1).max())
        assert seg.d_hat == pytest.approx(chain4.d * (1 - chain4.n @ chain4.T_goal_cam[i, :3, 3] / chain4.d))
    print("using d^f instead of d_i: depth error per segment (%):", np.round(errs_df, 1))
    assert max(errs_df[:-1]) > 5.0  # noticeably wrong on the relay segments
    assert errs_df[-1] < 1e-9  # the last segment's goal is the goal: d_N = d^f


def test_velocities_match_finite_differences(chain4, plans4):
    h = 1e-6
    for crit, plan in plans4.items():
        for i in range(1, chain4.N + 1):
            seg = plan.segment(i)
            lo, hi = seg.valid_interval
            for t in np.linspace(lo + 2 * h, hi - 2 * h, 7):
                if any(abs(t - k) < 3 * h for k in plan.segment_times):
                    continue
                fd = (seg.points(t + h) - seg.points(t - h)) / (2 * h)
                assert np.abs(seg.velocities(t) - fd).max() < 1e-4 * max(1.0, np.abs(fd).max())
        # the planned twist against finite differences of camera_pose
        for t in np.linspace(0.03, 0.97, 9):
            if any(abs(t - k) < 3 * h for k in plan.segment_times):
                continue
            Ta, Tb = plan.camera_pose(t - h), plan.camera_pose(t + h)
            Q = plan.camera_pose(t)[:3, :3]
            v = Q.T @ (Tb[:3, 3] - Ta[:3, 3]) / (2 * h)
            W = Q.T @ (Tb[:3, :3] - Ta[:3, :3]) / (2 * h)
            w = np.array([W[2, 1], W[0, 2], W[1, 0]])
            assert np.allclose(plan.camera_twist(t), np.concatenate([v, w]), atol=1e-6)


def test_feature_sets_give_the_planned_twist_including_handover(chain4, plans4):
    """L(s*, Z*) twist = ds*/dt for every feature set valid at t, in particular both sets
    of a hand-over window: their feed-forward twists are the same camera twist."""
    for plan in plans4.values():
        for t in np.linspace(0.0, 1.0, 57):
            for i in range(1, chain4.N + 1):
                seg = plan.segment(i)
                lo, hi = seg.valid_interval
                if not lo <= t <= hi:
                    continue
                L = interaction_matrix(seg.points(t), seg.depths(t), chain4.K)
                tw = np.linalg.lstsq(L, seg.velocities(t).ravel(), rcond=None)[0]
                ref = plan.camera_twist(t)
                if any(abs(t - k) < 1e-12 for k in plan.segment_times[1:-1]):
                    continue  # at a corner the one-sided derivatives differ (see below)
                assert np.allclose(tw, ref, atol=1e-6 * max(1.0, np.abs(ref).max()))


# ---------------------------------------------------------------------------------------
# Timing law and hand-over
# ---------------------------------------------------------------------------------------

def test_timing_no_stop_at_relays_and_duration(chain4):
    for crit in ("energy", "acceleration"):
        plan = plan_relay(chain4.data(), chain4.K, d_goal=chain4.d, criterion=crit, v_max=V_MAX, w_max=W_MAX)
        _, tk, L = ideal_timing(chain4, crit, V_MAX, W_MAX)
        assert np.allclose(plan.diagnostics.segment_lengths_s, L * 1.0, rtol=1e-9)
        T = plan.duration(V_MAX, W_MAX)
        peak = 1.0 if crit == "energy" else 1.5
        assert T == pytest.approx(peak * L.sum(), rel=1e-9)
        ts = np.linspace(0, 1, 2001)
        tw = np.array([plan.camera_twist(t) for t in ts]) / T
        nv = np.linalg.norm(tw[:, :3], axis=1) / V_MAX
        nw = np.linalg.norm(tw[:, 3:], axis=1) / W_MAX
        normalized = np.maximum(nv, nw)
        # the normalized speed follows q'(t) Σℓ / T: continuous, never above 1
        expected = np.array([dq_law(t, crit) for t in ts]) * L.sum() / T
        assert np.allclose(normalized, expected, rtol=1e-6)
        assert normalized.max() <= 1 + 1e-9
        for ti in tk[1:-1]:  # no stop at relays, from both sides
            for tt in (ti - 1e-9, ti):
                assert np.linalg.norm(plan.camera_twist(tt)) > 0.05
        end_speed = [np.linalg.norm(plan.camera_twist(t)) for t in (0.0, 1.0)]
        if crit == "acceleration":
            assert max(end_speed) < 1e-12  # PC2: at rest only at start and goal
        else:
            assert min(end_speed) > 0.05
        # a slower robot takes longer, the plan is the same
        assert plan.duration(V_MAX / 2, W_MAX / 2) == pytest.approx(2 * T)


def test_planned_velocity_has_a_corner_jump_at_relays(chain4, plans4):
    """Spec/brief disagreement: one timing law does NOT make the camera velocity continuous
    across relays; straight segments meet at a corner and the twist's direction jumps."""
    plan = plans4["acceleration"]
    for k, ti in enumerate(plan.segment_times[1:-1]):
        before = plan.camera_twist(ti - 1e-12)
        after = plan.camera_twist(ti)
        jv, jw = np.linalg.norm(after[:3] - before[:3]), np.linalg.norm(after[3:] - before[3:])
        assert jv == pytest.approx(plan.diagnostics.corner_jump_v[k], rel=1e-6, abs=1e-9)
        assert jw == pytest.approx(plan.diagnostics.corner_jump_w[k], rel=1e-6, abs=1e-9)
        assert jv > 0.1 * np.linalg.norm(before[:3])  # a real jump, not rounding
        print(f"relay {k + 1}: |v| {np.linalg.norm(before[:3]):.3f} -> {np.linalg.norm(after[:3]):.3f}, "
              f"|Δv| {jv:.3f}, |Δω| {jw:.3f} (per unit normalized time)")


def test_collinear_translation_chain_has_continuous_velocity():
    """The only continuous case: relays on one geodesic (here a straight translation, no rotation)."""
    K = intrinsics_from_fov(640, 480, 60.0)
    rng = np.random.default_rng(3)
    P = np.column_stack([rng.uniform(-3, 3, 3000), rng.uniform(-1.5, 1.5, 3000), np.full(3000, 1.0)])
    cs = [np.array([-1.2, 0, 0]), np.array([-0.5, 0, 0]), np.array([0.0, 0, 0])]
    T = [make_pose(np.eye(3), c) for c in cs]
    xp, xn = [], []
    for i in (1, 2):
        xa, za = project_points(K, T[i - 1], P)
        xb, zb = project_points(K, T[i], P)
        ok = np.all((xa > 5) & (xa < [635, 475]) & (xb > 5) & (xb < [635, 475]), axis=1)
        idx = np.flatnonzero(ok)[:30]
        xp.append(xa[idx])
        xn.append(xb[idx])
    plan = plan_relay(RelayChainData(tuple(xp), tuple(xn)), K, criterion="acceleration",
                      normal_prior=[0, 0, 1])
    ti = plan.segment_times[1]
    assert np.abs(plan.camera_twist(ti - 1e-12) - plan.camera_twist(ti)).max() < 1e-9
    assert plan.diagnostics.corner_jump_v[0] < 1e-9


def test_handover_weights_and_references(chain4):
    plan = plan_relay(chain4.data(), chain4.K, d_goal=chain4.d, criterion="acceleration", blend=0.06)
    T = 20.0
    for i, ti in enumerate(plan.segment_times[1:-1], start=1):
        h = 0.03
        assert plan.handover_weight(ti - h - 1e-9) == (i, 0.0)
        k, w = plan.handover_weight(ti - h)
        assert (k, w) == (i, 0.0)
        assert plan.handover_weight(ti)[1] == pytest.approx(0.5)
        assert plan.handover_weight(ti + h)[1] == pytest.approx(1.0)
        assert plan.handover_weight(ti + h + 1e-9) == (i + 1, 0.0)
        ws = [plan.handover_weight(t)[1] for t in np.linspace(ti - h, ti + h, 101)]
        assert np.all(np.diff(ws) >= 0) and np.max(np.abs(np.diff(ws))) < 0.02  # smooth ramp
        refs = plan.handover_references(ti * T, T)
        assert [r[0] for r in refs] == [i, i + 1] and sum(r[1] for r in refs) == pytest.approx(1.0)
        # blended feed-forward twist = planned twist (per second) on both sides of the relay
        for tt in (ti - 0.5 * h, ti + 0.5 * h):
            refs = plan.handover_references(tt * T, T)
            tw = sum(wk * np.linalg.lstsq(interaction_matrix(s, z, chain4.K), v.ravel(), rcond=None)[0]
                     for _, wk, s, v, z in refs)
            assert np.allclose(tw, plan.camera_twist(tt) / T, atol=1e-8)
    assert len(plan.handover_references(0.5 * plan.segment_times[1] * T, T)) == 1
    idx, s, v, z = plan.reference(T * 2, T)  # after the end: hold at the goal
    assert idx == 4 and np.abs(s - chain4.x_next[-1]).max() < 1e-9 and not v.any()
    idx, s, v, z = plan.reference(0.3 * T, T)
    assert idx == plan.segment_index(0.3)
    assert np.allclose(v, plan.segment(idx).velocities(0.3) / T)


# ---------------------------------------------------------------------------------------
# Normal choice
# ---------------------------------------------------------------------------------------

def test_normal_decided_by_consistency_when_every_pair_is_ambiguous():
    ch = make_chain(1, N=3, spacing=0.1, max_tilt=10, max_yaw=30, vfov=40, disjoint=False)
    for i in range(ch.N):  # each pair alone cannot decide (planar points only)
        assert estimate_two_view_geometry(ch.x_prev[i], ch.x_next[i], ch.K).choice.rule == "undecided"
    plan = plan_relay(ch.data(), ch.K, d_goal=ch.d)
    assert plan.diagnostics.normal_rule == "consistency"  # two admissible normals for Ĥ_0
    assert np.abs(plan.n - ch.n).max() < 1e-8
    print(plan.diagnostics.normal_message)


def test_normal_decided_by_parallax_of_off_plane_points():
    ch = make_chain(1, N=3, spacing=0.1, max_tilt=10, max_yaw=30, vfov=40, disjoint=False, n_plane=30,
                    n_off=10, relief=0.3)
    plan = plan_relay(ch.data(), ch.K, d_goal=ch.d)
    assert plan.diagnostics.normal_rule == "parallax"
    assert np.abs(plan.n - ch.n).max() < 1e-8


def test_chain_decides_a_normal_the_pairs_cannot():
    ch = make_chain(0, N=3, spacing=0.3, max_tilt=8, max_yaw=20, vfov=25)
    for i in range(ch.N):
        assert estimate_two_view_geometry(ch.x_prev[i], ch.x_next[i], ch.K).choice.rule == "undecided"
    plan = plan_relay(ch.data(), ch.K, d_goal=ch.d)
    # the composed Ĥ_0 sees the goal's and the start's points: one decomposition is in front
    assert plan.diagnostics.normal_rule in ("unique", "consistency")
    assert np.abs(plan.n - ch.n).max() < 1e-8


def test_off_plane_points_parallax_and_single_link_equals_two_view():
    ch = make_chain(2, N=3, n_plane=30, n_off=10)
    plan = plan_relay(ch.data(), ch.K, d_goal=ch.d)
    assert plan.diagnostics.link_n_plane_inliers == (30, 30, 30)
    for i in range(1, ch.N + 1):
        seg = plan.segment(i)
        for t in np.linspace(seg.t_start, seg.t_end, 7):
            xt = project_points(ch.K, ideal_pose(ch, "energy", t), ch.P_links[i - 1])[0]
            assert np.abs(seg.points(t) - xt).max() < 1e-6  # off-plane points too
    one = make_chain(5, N=1, spacing=0.5, n_plane=30, n_off=10)
    p1 = plan_relay(one.data(), one.K, d_goal=one.d)
    p2 = plan_two_view(one.x_prev[0], one.x_next[0], one.K, d_goal=one.d)
    ts = np.linspace(0, 1, 11)
    assert np.abs(p1.segment(1).points(ts) - p2.points(ts)).max() < 1e-6
    assert np.abs(p1.camera_pose(ts) - p2.camera_pose(ts)).max() < 1e-8


# ---------------------------------------------------------------------------------------
# Refusals
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed,k", [(0, 1), (0, 2), (1, 2), (1, 4), (2, 1), (2, 2), (2, 4)])
def test_shifted_matches_refused_naming_the_link(seed, k):
    ch = make_chain(seed, N=4)
    xp = [x.copy() for x in ch.x_prev]
    xp[k - 1] = xp[k - 1] + np.array([12.0, -7.0])
    with pytest.raises(ChainInconsistentError, match=f"link {k} ") as exc:
        plan_relay(RelayChainData(tuple(xp), tuple(ch.x_next)), ch.K, d_goal=ch.d)
    assert exc.value.link == k
    print(f"seed {seed}, shift on link {k}: chain errors {np.round(exc.value.errors_px, 2)} px")


def test_shifted_matches_refused_but_misattributed():
    """Limitation: a shift of link 3's matches in I_2 is refused, but the largest chain error
    lands on link 1 and the two-link windows cannot single link 3 out."""
    ch = make_chain(0, N=4)
    xp = [x.copy() for x in ch.x_prev]
    xp[2] = xp[2] + np.array([12.0, -7.0])
    with pytest.raises(ChainInconsistentError) as exc:
        plan_relay(RelayChainData(tuple(xp), tuple(ch.x_next)), ch.K, d_goal=ch.d)
    print(f"shift on link 3: named link {exc.value.link}, chain errors {np.round(exc.value.errors_px, 2)} px")
    assert exc.value.link == 1


def test_shift_on_the_last_link_is_not_detectable(chain4):
    """Limitation: a corruption equivalent to moving one relay camera while keeping the plane
    (here a shift of the last link's matches in a camera looking almost along the normal)
    leaves the chain self-consistent: the plan is built, with a wrong relay pose."""
    xp = [x.copy() for x in chain4.x_prev]
    xp[-1] = xp[-1] + np.array([12.0, -7.0])
    plan = plan_relay(RelayChainData(tuple(xp), tuple(chain4.x_next)), chain4.K, d_goal=chain4.d)
    err = np.linalg.norm(plan.c_scaled[3] * chain4.d - chain4.T_goal_cam[3, :3, 3])
    print(f"last-link shift: chain errors {np.round(plan.diagnostics.link_transfer_max_px, 2)} px, "
          f"relay 3 centre off by {err:.3f} m")
    assert err > 0.01


@pytest.mark.parametrize("k", [1, 3, 4])
def test_wrong_collineation_refused_naming_the_link(chain4, k):
    T = chain4.T_goal_cam[k - 1].copy()
    T[:3, 3] += [0.05, 0.02, 0.0]
    G_wrong = fit_homography_dlt(chain4.x_next[k - 1], project_points(chain4.K, T, chain4.P_links[k - 1])[0])
    G = [None] * chain4.N
    G[k - 1] = G_wrong
    with pytest.raises(PlanningError, match=f"link {k} "):  # maps none of its points
        plan_relay(chain4.data(G=tuple(G)), chain4.K, d_goal=chain4.d)
    with pytest.raises(ChainInconsistentError, match=f"link {k} ") as exc:  # with a loose inlier test
        plan_relay(chain4.data(G=tuple(G)), chain4.K, d_goal=chain4.d, threshold_px=100.0)
    assert exc.value.link == k and exc.value.error_px > 5


def test_given_correct_collineations_are_used(chain4):
    G = tuple(fit_homography_dlt(chain4.x_next[i], chain4.x_prev[i]) * (-3.0) for i in range(chain4.N))
    plan = plan_relay(chain4.data(G=G), chain4.K, d_goal=chain4.d)  # any scale and sign
    assert np.abs(plan.n - chain4.n).max() < 1e-8


def test_det_sign_flip_detected(chain4, monkeypatch):
    links = [link_collineation(i, *chain4.data().link(i), threshold_px=1.0) for i in range(1, 5)]
    Hp = [link_homography(lk, chain4.K) for lk in links]
    H, det = compose_chain(Hp)
    assert np.all(det > 0)
    Hp[2] = -Hp[2]
    with pytest.raises(ChainSignError, match=r"link\(s\) \[3\]") as exc:
        compose_chain(Hp)
    assert exc.value.links == (3,)
    # through the planner: a sign step that gets link 2 wrong is caught, not planned
    orig = rl.link_homography
    calls = {"n": 0}

    def flipped(lk, K):
        calls["n"] += 1
        H = orig(lk, K)
        return -H if calls["n"] == 2 else H

    monkeypatch.setattr(rl, "link_homography", flipped)
    with pytest.raises(ChainSignError, match=r"link\(s\) \[2\]"):
        plan_relay(chain4.data(), chain4.K, d_goal=chain4.d)


def test_input_errors_name_the_link(chain4):
    with pytest.raises(InputError, match="link 2"):
        RelayChainData((chain4.x_prev[0], chain4.x_prev[1][:3]), (chain4.x_next[0], chain4.x_next[1][:3]))
    with pytest.raises(InputError, match="link 1"):
        RelayChainData((chain4.x_prev[0],), (chain4.x_next[0][:-1],))
    with pytest.raises(InputError, match="at least one link"):
        RelayChainData((), ())
    with pytest.raises(InputError, match="G of link 2"):
        chain4.data(G=(None, np.eye(2), None, None))
    with pytest.raises(InputError, match="criterion"):
        plan_relay(chain4.data(), chain4.K, criterion="fast")
    with pytest.raises(InputError, match="segment index"):
        plan_relay(chain4.data(), chain4.K).segment(5)
    dup = RelayChainData((chain4.x_prev[0], chain4.x_next[0]), (chain4.x_next[0], chain4.x_next[0]))
    with pytest.raises((PlanningError, InputError), match="link 2|segment"):
        plan_relay(dup, chain4.K)


# ---------------------------------------------------------------------------------------
# Calibration error (measured, not bounded) and random chains
# ---------------------------------------------------------------------------------------

def test_K_off_30_percent_measured(chain4):
    for err in (0.001, 0.01, 0.3):
        for s in (0, 1):
            Kh = perturb_intrinsics(chain4.K, err, seed=s)
            try:
                plan_relay(chain4.data(), Kh, d_goal=chain4.d)
                refused = "planned"
            except ChainInconsistentError as e:
                refused = f"refused (link {e.link}, {e.error_px:.1f} px)"
            plan = plan_relay(chain4.data(), Kh, d_goal=chain4.d, max_transfer_error_px=1e9)
            dev, cdev = 0.0, 0.0
            for i in range(1, chain4.N + 1):
                seg = plan.segment(i)
                assert np.abs(seg.points(seg.t_start) - chain4.x_prev[i - 1]).max() < 1e-8  # ends exact
                assert np.abs(seg.points(seg.t_end) - chain4.x_next[i - 1]).max() < 1e-8
                for t in np.linspace(seg.t_start, seg.t_end, 9):
                    xt = project_points(chain4.K, ideal_pose(chain4, "energy", t), chain4.P_links[i - 1])[0]
                    dev = max(dev, np.abs(seg.points(t) - xt).max())
            for t in np.linspace(0, 1, 41):
                cdev = max(cdev, np.linalg.norm(plan.camera_pose(t)[:3, 3] - ideal_pose(chain4, "energy", t)[:3, 3]))
            D = plan.diagnostics
            print(f"K off {100 * err:g}% (signs {s}): {refused}; chain error {np.round(D.link_transfer_max_px, 1)} px, "
                  f"plane-depth fallbacks {D.link_n_plane_depth}, image path off by {dev:.1f} px, camera centre "
                  f"off by {cdev:.3f} m (path {np.sum(D.segment_translation):.2f} m), normal {D.normal_spread_deg:.1f} deg spread")


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), N=st.integers(1, 4), crit=st.sampled_from(["energy", "acceleration"]),
       spacing=st.floats(0.4, 1.1))
def test_random_chains_equal_projection(seed, N, crit, spacing):
    try:
        ch = make_chain(seed, N=N, spacing=spacing, n_plane=20, n_off=5, disjoint=False)
    except AssertionError:
        return
    plan = plan_relay(ch.data(), ch.K, d_goal=ch.d, criterion=crit)
    assert np.abs(plan.n - ch.n).max() < 1e-7
    for i in range(1, N + 1):
        seg = plan.segment(i)
        for t in np.linspace(*seg.valid_interval, 5):
            xt = project_points(ch.K, ideal_pose(ch, crit, t), ch.P_links[i - 1])[0]
            assert np.abs(seg.points(t) - xt).max() < 1e-6


def test_per_link_inputs_are_checked_and_named(chain4):
    """G and plane_mask: one entry a link (None: estimated), each checked, the link named."""
    N = len(chain4.x_prev)
    ok = chain4.data(G=(None,) * N, plane_mask=(None,) * N)
    assert ok.G == (None,) * N and ok.plane_mask == (None,) * N
    with pytest.raises(InputError, match=f"G has {N - 1} entries for {N} links"):
        chain4.data(G=(None,) * (N - 1))
    with pytest.raises(InputError, match="G of link 2 must be a finite invertible 3x3"):
        chain4.data(G=(None, np.zeros((3, 3))) + (None,) * (N - 2))
    few = np.zeros(len(chain4.x_prev[0]), bool)
    few[:3] = True
    with pytest.raises(InputError, match="plane_mask of link 1 selects 3 points; at least 4"):
        chain4.data(plane_mask=(few,) + (None,) * (N - 1))
    with pytest.raises(InputError, match="plane_mask of link 1 must have shape"):
        chain4.data(plane_mask=(few[:-1],) + (None,) * (N - 1))
    G1 = np.eye(3)
    frozen = chain4.data(G=(G1,) + (None,) * (N - 1)).G[0]
    assert not frozen.flags.writeable and np.array_equal(frozen, G1)
