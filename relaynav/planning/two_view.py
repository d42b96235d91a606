"""The optimal two-view plan: image trajectories of the optimal camera path (spec §3).

The camera path is a minimal geodesic of SO(3) x R^3 between the start and goal poses:
rotation on the shortest geodesic, camera centre on the straight line, both with one
timing law ``q(t)``. Its image is computed from the two images' geometry alone
(``A0``, ``γ0`` and the scaled depths, spec section 2):

    h_i(q) = A0^-q [ q ζ_i^f A0 x_i^f + (1-q) ζ_i^0 x_i^0 ]
    x_i*(t) = (h_1/h_3, h_2/h_3),   Z_i*(t) = d̂^f h_3

(**Correction** of the paper's eqs. 11-13 and 27: the paper interpolates ``b`` in the
moving frame, which bends the camera centre off the straight line.)
``A0^-q = exp(-q L0)`` with ``L0 = log A0`` similar to a skew matrix, so that
``L0^3 = -θ^2 L0`` and the exponential has the closed Rodrigues form
``I + sin(sθ)/θ L0 + (1 - cos(sθ))/θ^2 L0^2``: evaluating at a time costs O(n).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.errors import InputError, PointsBehindCameraError
from relaynav.geometry.camera import check_intrinsics, to_homogeneous
from relaynav.geometry.rotations import matrix_from_rotvec, rotvec_from_matrix
from relaynav.geometry.two_view import TwoViewGeometry, estimate_two_view_geometry
from relaynav.planning.timing import (check_criterion, check_normalized_time, exp_similar_to_skew, servo_reference,
                                      timing_dq,
                                      timing_peak, timing_q)


@dataclass(frozen=True)
class PlanDiagnostics:
    """What the plan was built from, and how each choice was made."""

    motion: str
    motion_detected: str
    decomposition_rule: str
    decomposition_margin: float
    decomposition_message: str
    n_points: int
    n_plane_inliers: int
    homography_rms_px: float
    max_depth_residual_px: float
    theta0_deg: float
    translation_scaled: float  # |c̄0|, the start-goal distance over d^f
    n_dropped_behind: int = 0  # points dropped with on_behind="drop"

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True, eq=False)
class TwoViewPlan:
    """Planned image trajectories between a start and a goal image.

    Normalized time ``t in [0, 1]``: ``t = 0`` is the start image, ``t = 1`` the goal.
    Use :func:`plan_two_view` to build one.
    """

    geometry: TwoViewGeometry
    K: np.ndarray
    d_goal: float
    criterion: str
    x_start_px: np.ndarray
    x_goal_px: np.ndarray
    diagnostics: PlanDiagnostics
    kept_rows: np.ndarray  # (n,) rows of the caller's arrays that the plan holds
    _a: np.ndarray  # (n, 3) ζ^f A0 x^f
    _b: np.ndarray  # (n, 3) ζ^0 x^0
    _L: np.ndarray  # (3, 3) log A0, consistent with the power below

    def _A0_power(self, s: np.ndarray) -> np.ndarray:
        # Pure rotations: the power computed from A0 itself (geometry.rotation_power); else
        # A0 = K̂ R0 K̂^-1 exactly and Rodrigues' closed form of exp(s L0) is exact.
        if self.geometry.power is not None:
            return self.geometry.power.power(s)
        return exp_similar_to_skew(self._L, s)

    @property
    def n_points(self) -> int:
        return len(self.x_goal_px)

    def _check_t(self, t):
        return check_normalized_time(t)

    def _h(self, t1: np.ndarray):
        """(m, n, 3) ``h_i(q(t))``, (m,) q and (m, 3, 3) ``A0^-q``."""
        q = timing_q(t1, self.criterion)
        M = self._A0_power(-q)
        p = q[:, None, None] * self._a + (1.0 - q)[:, None, None] * self._b
        return np.einsum("mij,mnj->mni", M, p), q, M

    def points(self, t):
        """Planned pixel positions: t scalar -> (n, 2); t (m,) -> (m, n, 2)."""
        t1, scalar = self._check_t(t)
        h, _, _ = self._h(t1)
        x = h[..., :2] / h[..., 2:3]
        return x[0] if scalar else x

    def velocities(self, t):
        """d points / dt per unit NORMALIZED time, px; same shapes as :meth:`points`.

        ``dh/dq = -L0 h + A0^-q (a - b)``, ``dx/dt = q' (h_3 dh_12/dq - h_12 dh_3/dq) / h_3^2``.
        Divide by the plan's duration in seconds for px/s (spec section 5).
        """
        t1, scalar = self._check_t(t)
        h, q, M = self._h(t1)
        dh = -np.einsum("ij,mnj->mni", self._L, h) + np.einsum("mij,nj->mni", M, self._a - self._b)
        dq = timing_dq(t1, self.criterion)
        h3 = h[..., 2:3]
        v = dq[:, None, None] * (h3 * dh[..., :2] - h[..., :2] * dh[..., 2:3]) / (h3 * h3)
        return v[0] if scalar else v

    def depths(self, t):
        """Planned depths ``Z_i*(t) = d̂^f h_3`` in the units of ``d_goal``: (n,) or (m, n)."""
        t1, scalar = self._check_t(t)
        h, _, _ = self._h(t1)
        z = self.d_goal * h[..., 2]
        return z[0] if scalar else z

    def camera_pose(self, t):
        """4x4 pose ``T_goal_cam`` of the camera in the goal camera frame (units of d_goal).

        ``R_cam_goal(t) = R0^(1-q)``, centre ``c(t) = (1-q) d̂^f c̄0`` (spec section 3).
        t (m,) gives (m, 4, 4).
        """
        t1, scalar = self._check_t(t)
        q = timing_q(t1, self.criterion)
        g = self.geometry
        rv = rotvec_from_matrix(g.R0)
        R_cam_goal = np.atleast_3d(matrix_from_rotvec(np.outer(1.0 - q, rv))).reshape(-1, 3, 3)
        T = np.tile(np.eye(4), (len(t1), 1, 1))
        T[:, :3, :3] = np.transpose(R_cam_goal, (0, 2, 1))
        T[:, :3, 3] = (1.0 - q)[:, None] * (self.d_goal * g.c0_scaled)
        return T[0] if scalar else T

    def duration(self, v_max: float, w_max: float) -> float:
        """Seconds for the whole motion so that |v| <= v_max (m/s) and |ω| <= w_max (rad/s).

        ``T = peak(q') max(d̂^f |c̄0| / v_max, θ0 / ω_max)`` (spec section 3, Duration).
        """
        for name, val in (("v_max", v_max), ("w_max", w_max)):
            if not np.isfinite(val) or val <= 0:
                raise InputError(f"{name} must be a positive finite speed, got {val!r}")
        g = self.geometry
        if g.motion == "none":
            return 0.0
        T = max(self.d_goal * float(np.linalg.norm(g.c0_scaled)) / v_max, g.theta0_rad / w_max)
        return timing_peak(self.criterion) * T

    def reference(self, t_s: float, duration_s: float):
        """The servo's reference at real time ``t_s`` for a plan of ``duration_s`` seconds.

        Returns ``(s_star_px (n, 2), ds_star_dt_px_per_s (n, 2), depth (n,))``; after the
        plan's end the reference holds at the goal with zero velocity (spec section 5).
        """
        return servo_reference(self, t_s, duration_s)


def plan_two_view(x_start, x_goal, K, d_goal: float = 1.0, criterion: str = "energy",
                  normal_prior=None, motion: str = "auto", *, plane_mask=None,
                  threshold_px: float = 1.0, on_behind: str = "raise") -> TwoViewPlan:
    """Plan the image trajectories of the optimal camera path between two images.

    Parameters
    ----------
    x_start, x_goal : (n, 2) matched pixel coordinates in the start and goal images
        (planar and off-plane points mixed), n >= 4.
    K : (3, 3) intrinsics estimate.
    d_goal : estimated distance from the goal camera to the reference plane; it scales
        depths, poses and durations, never the image trajectories.
    criterion : "energy" (``q = t``) or "acceleration" (``q = 3t^2 - 2t^3``).
    normal_prior : optional (3,) plane normal in the goal camera frame, used when the
        off-plane parallax does not decide between the two planar decompositions.
    motion : "auto", "general", "rotation" or "translation" (force a special case).
    plane_mask : optional (n,) bool, points known to lie on the reference plane.
    threshold_px : inlier threshold of the robust collineation, px.
    on_behind : "raise" (default) or "drop": what to do with points that get a
        non-positive depth after decomposition. With a K̂ far from K a few plane points
        near the border can fail the in-front test for the right decomposition (spec §2);
        "drop" plans the others (``plan.kept_rows`` says which rows remain).

    Raises
    ------
    InputError, DegenerateGeometryError, PlanningError (all ``ValueError``), naming the
    problem: too few points, non-finite values, mismatched shapes, degenerate points,
    singular K, points behind a camera, unknown criterion or motion.
    """
    criterion = check_criterion(criterion)
    if not isinstance(d_goal, (int, float, np.floating)) or not np.isfinite(d_goal) or d_goal <= 0:
        raise InputError(f"d_goal must be a positive distance, got {d_goal!r}")
    K = check_intrinsics(K)
    if on_behind not in ("raise", "drop"):
        raise InputError(f"on_behind must be 'raise' or 'drop', got {on_behind!r}")
    x0 = np.asarray(x_start, dtype=float)
    xf = np.asarray(x_goal, dtype=float)
    kept = np.arange(len(x0)) if x0.ndim == 2 else np.arange(0)
    mask = None if plane_mask is None else np.asarray(plane_mask, dtype=bool)
    while True:
        try:
            g = estimate_two_view_geometry(x0, xf, K, normal_prior=normal_prior, motion=motion,
                                           plane_mask=mask, threshold_px=threshold_px)
            break
        except PointsBehindCameraError as exc:
            if on_behind == "raise" or len(exc.rows) == 0:
                raise
            keep = np.setdiff1d(np.arange(len(x0)), exc.rows)
            if len(keep) < 4:
                raise
            x0, xf, kept = x0[keep], xf[keep], kept[keep]
            mask = None if mask is None else mask[keep]
    a = g.zeta_goal[:, None] * (to_homogeneous(xf) @ g.A0.T)
    b = g.zeta_start[:, None] * to_homogeneous(x0)
    diag = PlanDiagnostics(
        motion=g.motion, motion_detected=g.motion_detected, decomposition_rule=g.choice.rule,
        decomposition_margin=float(g.choice.margin), decomposition_message=g.choice.message,
        n_points=len(x0), n_plane_inliers=int(g.plane_inliers.sum()),
        homography_rms_px=g.homography_rms_px,
        max_depth_residual_px=float(np.max(g.depth_residual_px)) if len(x0) else 0.0,
        theta0_deg=float(np.degrees(g.theta0_rad)),
        translation_scaled=float(np.linalg.norm(g.c0_scaled)),
        n_dropped_behind=int(len(np.asarray(x_start)) - len(x0)))
    return TwoViewPlan(geometry=g, K=K, d_goal=float(d_goal), criterion=criterion, x_start_px=x0,
                       x_goal_px=xf, diagnostics=diag, kept_rows=kept, _a=a, _b=b, _L=g.L0)
