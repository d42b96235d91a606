"""Control laws on one interface (spec section 5): the planned tracker and the baselines.

Every controller maps the measured features ``s`` ((n, 2) px, NaN where lost) at real
time ``t_s`` to a camera twist ``(v, ω)`` in the camera frame (m/s, rad/s), and says what
it compared them with. The planned controller tracks the plan's ``s*(t)``; the
baselines regulate to the goal directly: IBVS with the interaction matrix at the goal,
IBVS with the one at the current points, and PBVS on the decomposed pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.errors import InputError, RelaynavError
from relaynav.geometry.rotations import rotvec_from_matrix
from relaynav.servo.interaction import interaction_matrix, limit_twist

CONTROLLERS = ("planned", "potential", "ibvs", "ibvs-current", "pbvs")


@dataclass(frozen=True)
class ControlOutput:
    """One control step.

    twist_cam : (6,) (v, ω) in the camera frame, after the velocity limits.
    s_star_px : (n, 2) the reference the features were compared with at this time.
    tracking_error_px : mean distance of the valid features to ``s_star_px``.
    goal_error_px : mean distance of the valid features to their goal positions.
    saturated : the twist was scaled down to the velocity limits.
    """

    twist_cam: np.ndarray
    s_star_px: np.ndarray
    tracking_error_px: float
    goal_error_px: float
    saturated: bool


@dataclass(frozen=True)
class ServoGains:
    """Gain λ (1/s) and velocity limits (m/s, rad/s) of a control law."""

    gain: float = 2.0
    v_max: float = 0.15
    w_max: float = 0.8

    def __post_init__(self):
        for name in ("gain", "v_max", "w_max"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise InputError(f"{name} must be positive, got {v!r}")


def mean_distance_px(a: np.ndarray, b: np.ndarray, valid: np.ndarray) -> float:
    """Mean distance of the (n, 2) points ``a`` and ``b`` over the rows ``valid`` (NaN if none)."""
    if not np.any(valid):
        return float("nan")
    return float(np.mean(np.linalg.norm(a[valid] - b[valid], axis=1)))


def solve_least_squares(L: np.ndarray, e: np.ndarray) -> np.ndarray:
    """``L^+ e``: the least-squares twist (6,) of a (2n, 6) interaction matrix and a (2n,) error."""
    return np.linalg.lstsq(L, e, rcond=1e-10)[0]


class PlannedController:
    """Tracking of the planned trajectories (paper eqs. 30 and 35, spec section 5).

    ``T_c = -λ L̂^+ (s - s*(t)) + L̂^+ ds*/dt`` with ``L̂ = L(s*(t), Ẑ*(t))``: the
    interaction matrix at the CURRENT DESIRED points with the planned depths, which keeps
    ``L̂^+ L > 0`` along the whole path. ``ds*/dt`` is in px per second of real time: the
    plan's normalized-time derivative divided by its duration.

    With ``period_s`` given (the loop's control period), the feed-forward term is the
    secant ``(s*(t + dt) - s*(t)) / dt``: the twist is held over the period, and the
    exact derivative at ``t`` over-drives the last period of a PC1 plan (its velocity
    drops to 0 at the end: measured 1.09 px of tracking error at 40 ms against 0.007 px
    with the secant). Without it, the spec's derivative is used as is.
    """

    name = "planned"

    def __init__(self, plan, K: np.ndarray, gains: ServoGains = ServoGains(), duration_s: float | None = None,
                 period_s: float | None = None):
        self.plan = plan
        self.K = np.asarray(K, dtype=float)
        self.gains = gains
        self.duration_s = duration_s if duration_s is not None else plan.duration(gains.v_max * 0.6, gains.w_max * 0.6)
        self.period_s = period_s
        self.s_goal_px = plan.points(1.0)

    def command(self, t_s: float, s_px: np.ndarray, valid: np.ndarray) -> ControlOutput:
        s_star, ds_star, z_star = self.plan.reference(t_s, self.duration_s)
        if self.period_s:
            ds_star = (self.plan.reference(t_s + self.period_s, self.duration_s)[0] - s_star) / self.period_s
        v = valid & np.all(np.isfinite(s_px), axis=1)
        if v.sum() < 3:
            raise RelaynavError("fewer than 3 valid features: the control law is undetermined")
        L = interaction_matrix(s_star[v], z_star[v], self.K)
        e = (s_px[v] - s_star[v]).ravel()
        twist = -self.gains.gain * solve_least_squares(L, e) + solve_least_squares(L, ds_star[v].ravel())
        twist, sat = limit_twist(twist, self.gains.v_max, self.gains.w_max)
        return ControlOutput(twist, s_star, mean_distance_px(s_px, s_star, v), mean_distance_px(s_px, self.s_goal_px, v), sat)


class IBVSController:
    """Classical IBVS regulating ``s - s*`` to the goal (no planning).

    ``at="goal"``: ``L̂ = L(s*, Ẑ*)`` at the goal points with the goal depths;
    ``at="current"``: ``L̂ = L(s, Ẑ*)`` at the current points (goal depths as the
    depth estimate, the usual choice when no reconstruction is available).
    """

    def __init__(self, s_goal_px: np.ndarray, depth_goal: np.ndarray, K: np.ndarray,
                 gains: ServoGains = ServoGains(), at: str = "goal"):
        if at not in ("goal", "current"):
            raise InputError(f"at must be 'goal' or 'current', got {at!r}")
        self.s_goal_px = np.asarray(s_goal_px, dtype=float)
        self.depth_goal = np.asarray(depth_goal, dtype=float)
        self.K = np.asarray(K, dtype=float)
        self.gains = gains
        self.at = at
        self.name = "ibvs" if at == "goal" else "ibvs-current"

    def command(self, t_s: float, s_px: np.ndarray, valid: np.ndarray) -> ControlOutput:
        v = valid & np.all(np.isfinite(s_px), axis=1)
        if v.sum() < 3:
            raise RelaynavError("fewer than 3 valid features: the control law is undetermined")
        x_L = self.s_goal_px[v] if self.at == "goal" else s_px[v]
        L = interaction_matrix(x_L, self.depth_goal[v], self.K)
        twist = -self.gains.gain * solve_least_squares(L, (s_px[v] - self.s_goal_px[v]).ravel())
        twist, sat = limit_twist(twist, self.gains.v_max, self.gains.w_max)
        err = mean_distance_px(s_px, self.s_goal_px, v)
        return ControlOutput(twist, self.s_goal_px, err, err, sat)


class PBVSController:
    """Position-based servoing on the pose decomposed from the current and goal images.

    With ``(R, b̄)`` of the goal frame seen from the current one (spec section 1), the
    current centre in the goal frame is ``c = -d̂^f R^T b̄``; ``v = -λ R c`` and
    ``ω = -λ θu(R^T)`` move the centre on the straight line to the goal.
    """

    name = "pbvs"

    def __init__(self, s_goal_px: np.ndarray, K: np.ndarray, d_goal: float, gains: ServoGains = ServoGains(),
                 normal_prior=None):
        self.s_goal_px = np.asarray(s_goal_px, dtype=float)
        self.K = np.asarray(K, dtype=float)
        self.d_goal = float(d_goal)
        self.gains = gains
        self.normal_prior = normal_prior

    def command(self, t_s: float, s_px: np.ndarray, valid: np.ndarray) -> ControlOutput:
        from relaynav.geometry.camera import normalize_points
        from relaynav.geometry.homography import (decompose_with_normal, estimate_collineation,
                                                  euclidean_homography)
        from relaynav.geometry.two_view import estimate_two_view_geometry

        v = valid & np.all(np.isfinite(s_px), axis=1)
        if v.sum() < 4:
            raise RelaynavError("fewer than 4 valid features: the pose cannot be decomposed")
        err = mean_distance_px(s_px, self.s_goal_px, v)
        if err < 1e-6:
            return ControlOutput(np.zeros(6), self.s_goal_px, err, err, False)
        if self.normal_prior is None:
            # First step: the full two-view geometry decides the decomposition (parallax
            # or prior); the plane does not change, so later steps reuse its normal.
            # A pure rotation (or none) leaves the normal undetermined and b̄ = (H - R) n = 0
            # for any n: the goal's optical axis serves.
            g = estimate_two_view_geometry(s_px[v], self.s_goal_px[v], self.K)
            self.normal_prior = g.n if g.n is not None else np.array([0.0, 0.0, 1.0])
        est = estimate_collineation(self.s_goal_px[v], s_px[v])
        inl = est.inlier_mask
        H = euclidean_homography(est.G_dst_src, self.K, normalize_points(self.s_goal_px[v][inl], self.K),
                                 normalize_points(s_px[v][inl], self.K))
        R, b_scaled = decompose_with_normal(H, self.normal_prior)
        c = -self.d_goal * (R.T @ b_scaled)
        twist = np.concatenate([-self.gains.gain * (R @ c), -self.gains.gain * rotvec_from_matrix(R.T)])
        twist, sat = limit_twist(twist, self.gains.v_max, self.gains.w_max)
        return ControlOutput(twist, self.s_goal_px, err, err, sat)
