"""Potential-field planner with visibility and joint-limit constraints (spec §6, paper §8).

State ``Υ = (c̄, θu)``: the camera pose in the goal frame, ``c̄ = c / d̂^f`` its scaled
centre and ``θu`` the rotation vector of its orientation ``R_gc`` (``R_gc = R^T`` with
``R`` the spec's goal frame seen from the camera); the goal is ``Υ* = 0``. Steps
(paper eqs. 40-41)::

    Υ_{k+1} = Υ_k + ε_k F(Υ_k) / |F(Υ_k)|,     F = -Υ + γ F_s + χ F_q

- ``F_s = -∇V_s``: repulsion from the image border. Each point's position in the image
  of a camera at ``Υ`` is PREDICTED from the goal image, the scaled depths and ``K̂``
  (spec §1-2): ``h_i = K̂ R_gc^T (ζ_i^f K̂^-1 x_i^f - c̄)``, ``x_i = (h_1, h_2) / h_3``
  (the goal frame point ``ζ^f K̂^-1 x^f`` seen from the camera; with ``R = R_gc^T``,
  ``b̄ = -R c̄`` it is the brief's ``K̂ (R ζ^f K̂^-1 x^f + b̄)``). For each point and each
  of the four borders at distance ``δ`` (px), with influence ``ρ``:
  ``V = ½ (ρ/δ - 1)^2`` for ``δ < ρ``, 0 beyond, unbounded as ``δ -> 0`` (FIRAS).
- ``F_q = -∇V_q``: repulsion from the joint limits on the configuration reaching the
  camera pose (IK continuation from the previous step's joints), with the same barrier
  on each joint's normalized margin ``1 - |q_norm|`` (influence ``ρ_q``), mapped to
  ``Υ`` through the camera Jacobian: ``∇_Υ V_q = (J^-1 M)^T ∇_q V_q`` with ``M`` the
  derivative of the world twist with respect to ``Υ``.
- ``F_q`` also holds the repulsion from the arm's singular configurations, the boundary
  of its workspace: the same barrier on the smallest singular value ``σ_min`` of the
  camera Jacobian (influence ``ρ_σ``), ``∇_Υ V_σ = (J^-1 M)^T ∇_q σ_min dV/dσ``. Without
  it a visibility repulsion that asks for a backward motion (paper §8.1) walks the arm
  to full stretch, where no joint is near a limit and every further step is unreachable.
- ``ε_k``: fixed step, halved (up to 12 times) while the tentative pose violates an
  active constraint (a point out of the image or behind the camera, a joint past its
  limit or the pose unreachable): the barrier is then never crossed between samples.

The start is ``Υ_0`` of the decomposition (spec §2). The measured start points differ
from the predicted ones by the depth solve's residual ``r_i`` (0 on exact data); it is
carried along as in the optimal plan, weighted by ``w = |Υ|/|Υ_0|`` (1 at the start, 0 at
the goal), so that with both constraints off the plan IS the optimal plan of spec §3 (the
straight descent of ``V_Υ`` is the geodesic with ``q`` = normalized arc length).

The discrete poses are projected into image points and depths, and interpolated with
cubic B-splines in the normalized arc length ``σ`` of the path in ``Υ`` (the distance it
covers, without the barriers' zig-zag); ``σ = q(t)``
with the timing law of the plan (spec §3). The plan has the interface of
:class:`relaynav.planning.two_view.TwoViewPlan`, so
:class:`relaynav.servo.controllers.PlannedController` tracks it unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import make_interp_spline

from relaynav.errors import InputError, PlanningError
from relaynav.geometry.camera import check_intrinsics, make_pose, to_homogeneous
from relaynav.geometry.rotations import matrix_from_rotvec, rotvec_from_matrix
from relaynav.planning.timing import check_criterion, check_normalized_time, servo_reference, timing_dq, timing_peak, timing_q
from relaynav.planning.potential_terms import PotentialField
from relaynav.planning.two_view import TwoViewPlan, plan_two_view

#: Default influence distance of the border barrier [px] (clipped below the goal margin).
DEFAULT_BORDER_INFLUENCE_PX = 50.0
#: Default influence of the joint barrier, in normalized margin ``1 - |q_norm|``.
DEFAULT_JOINT_INFLUENCE = 0.2
#: Default influence of the barrier on the camera Jacobian's smallest singular value
#: (``[Jv; Jw]``, m/rad and rad/rad; the xArm6 has about 0.18 at its home view, under 0.01
#: within a few mm of full stretch).
DEFAULT_SINGULARITY_INFLUENCE = 0.05


class LocalMinimumError(PlanningError):
    """The potential field stalled before the goal (paper §8.1: local minima exist).

    ``constraint``: "visibility", "joint limits", "visibility and joint limits" or
    "reachability", "singularity" or a combination (the ones whose repulsion was active
    when the planner stalled);
    ``iteration``, ``distance`` (``|Υ - Υ*|``) and ``best_distance`` where it stalled;
    ``upsilon`` (k, 6) the poses planned so far; ``diagnostics`` as for a plan.
    """

    def __init__(self, message: str, *, constraint: str, iteration: int, distance: float, best_distance: float,
                 upsilon: np.ndarray, diagnostics):
        super().__init__(message)
        self.constraint = constraint
        self.iteration = iteration
        self.distance = distance
        self.best_distance = best_distance
        self.upsilon = upsilon
        self.diagnostics = diagnostics


@dataclass(frozen=True)
class PotentialFieldDiagnostics:
    """How the potential-field plan was built.

    iterations : accepted steps; converged : reached ``|Υ| < tol``.
    start_distance, final_distance : ``|Υ_0|`` and ``|Υ_end|``; path_length : in ``Υ``.
    n_visibility_active / n_joint_active / n_singularity_active : steps where that
        repulsion was non-zero.
    n_step_halvings : tentative steps rejected for violating a constraint.
    min_border_margin_px : min over the planned poses and points of the predicted
        distance to the image border (negative: a point leaves the image; -inf: behind).
    min_joint_margin : min over the planned poses of ``1 - |q_norm|`` on the IK
        continuation (negative: a joint past its limit); None without kinematics.
    worst_joint : 1-based joint reaching ``min_joint_margin``; n_unreachable : poses
        the IK continuation did not reach.
    min_singular_value : min over the planned poses of the camera Jacobian's smallest
        singular value on the IK continuation (0: a singular configuration, the boundary
        of the arm's workspace); None without kinematics. singularity_influence : ``ρ_σ``.
    local_minimum : None for a plan; the failure's message otherwise.
    """

    iterations: int
    converged: bool
    start_distance: float
    final_distance: float
    path_length: float
    visibility_weight: float
    joint_weight: float
    border_influence_px: float
    joint_influence: float
    step: float
    n_visibility_active: int
    n_joint_active: int
    n_step_halvings: int
    min_border_margin_px: float
    min_joint_margin: float | None
    worst_joint: int | None
    n_unreachable: int
    n_singularity_active: int
    min_singular_value: float | None
    singularity_influence: float | None
    local_minimum: str | None
    decomposition_rule: str
    n_points: int
    n_dropped_behind: int
    theta0_deg: float
    translation_scaled: float

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True, eq=False)
class PotentialFieldPlan:
    """Planned image trajectories of the potential-field path (same interface as TwoViewPlan).

    Normalized time ``t in [0, 1]``; ``σ = q(t)`` is the normalized arc length (without
    the barriers' zig-zag) of the discrete path ``upsilon`` (N, 6) at the knots ``sigma`` (N,). ``predicted_px``
    (N, n, 2) are the image points at the knots, ``joint_path`` (N, 6) the IK
    continuation along them (None without kinematics).
    """

    geometry: object
    K: np.ndarray
    d_goal: float
    criterion: str
    x_start_px: np.ndarray
    x_goal_px: np.ndarray
    diagnostics: PotentialFieldDiagnostics
    kept_rows: np.ndarray
    sigma: np.ndarray
    upsilon: np.ndarray
    predicted_px: np.ndarray
    predicted_depth: np.ndarray
    joint_path: np.ndarray | None
    _x_spline: object
    _dx_spline: object
    _z_spline: object
    _y_spline: object
    _dy_spline: object
    _field: object

    @property
    def n_points(self) -> int:
        return len(self.x_goal_px)

    def predict(self, T_goal_cam):
        """Image points predicted for a camera at ``T_goal_cam`` (4, 4; units of d_goal).

        ``h = K̂ R_gc^T (ζ^f K̂^-1 x^f - c / d̂^f)`` from the goal image, the scaled depths
        and K̂ (spec §1-2; plus the start residual weighted by ``|Υ|/|Υ_0|``, 0 on exact
        data). Returns ``(x_px (n, 2), depth (n,))``, depth in the units of d_goal.
        """
        T = np.asarray(T_goal_cam, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError(f"T_goal_cam must be a finite 4x4 pose, got shape {T.shape}")
        Y = np.concatenate([T[:3, 3] / self.d_goal, rotvec_from_matrix(T[:3, :3])])
        x, z = self._field.predict(Y)
        return x, self.d_goal * z

    def _check_t(self, t):
        return check_normalized_time(t)

    def points(self, t):
        """Planned pixel positions: t scalar -> (n, 2); t (m,) -> (m, n, 2)."""
        t1, scalar = self._check_t(t)
        x = self._x_spline(timing_q(t1, self.criterion)).reshape(len(t1), -1, 2)
        return x[0] if scalar else x

    def velocities(self, t):
        """d points / dt per unit NORMALIZED time, px (spline derivative times ``q'(t)``)."""
        t1, scalar = self._check_t(t)
        v = self._dx_spline(timing_q(t1, self.criterion)).reshape(len(t1), -1, 2)
        v = v * timing_dq(t1, self.criterion)[:, None, None]
        return v[0] if scalar else v

    def depths(self, t):
        """Planned depths ``d̂^f h_3`` (units of d_goal): (n,) or (m, n)."""
        t1, scalar = self._check_t(t)
        z = self._z_spline(timing_q(t1, self.criterion)).reshape(len(t1), -1)
        return z[0] if scalar else z

    def camera_pose(self, t):
        """4x4 ``T_goal_cam`` (units of d_goal) on the interpolated path; (m, 4, 4) for t (m,)."""
        t1, scalar = self._check_t(t)
        Y = np.atleast_2d(self._y_spline(timing_q(t1, self.criterion)))
        T = np.tile(np.eye(4), (len(t1), 1, 1))
        T[:, :3, :3] = np.reshape(matrix_from_rotvec(Y[:, 3:]), (-1, 3, 3))
        T[:, :3, 3] = self.d_goal * Y[:, :3]
        return T[0] if scalar else T

    def duration(self, v_max: float, w_max: float) -> float:
        """Seconds so that the camera's |v| <= v_max (m/s) and |ω| <= w_max (rad/s).

        ``T = peak(q') max_σ max(d̂ |dc̄/dσ| / v_max, |dθu/dσ| / ω_max)`` on a dense grid
        (``|ω| <= |dθu/dt|``: the SO(3) Jacobian has singular values <= 1).
        """
        for name, val in (("v_max", v_max), ("w_max", w_max)):
            if not np.isfinite(val) or val <= 0:
                raise InputError(f"{name} must be a positive finite speed, got {val!r}")
        s = np.linspace(0.0, 1.0, 2001)
        dY = np.atleast_2d(self._dy_spline(s))
        v = self.d_goal * np.linalg.norm(dY[:, :3], axis=1).max()
        w = np.linalg.norm(dY[:, 3:], axis=1).max()
        return timing_peak(self.criterion) * max(v / v_max, w / w_max, 1e-9)

    def reference(self, t_s: float, duration_s: float):
        """``(s* (n, 2) px, ds*/dt (n, 2) px/s, depth (n,))`` at real time ``t_s`` (spec §5)."""
        return servo_reference(self, t_s, duration_s)


#: most spline knots of a potential-field path (see plan_potential_field).
MAX_KNOTS = 41
#: steps per chord of the path's arc length without its chatter (see _arc_length).
CHORD_STEPS = 8


def _segment_lengths(dU: np.ndarray, d_goal: float, speed_limits) -> np.ndarray:
    """(m,) lengths of the steps ``dU`` (m, 6) of a path in ``Υ``: Euclidean, or with
    ``speed_limits = (v_max m/s, w_max rad/s)`` the time each takes at those limits,
    ``max(d̂ |Δc̄| / v_max, |Δθu| / w_max)`` (s)."""
    if speed_limits is None:
        return np.linalg.norm(dU, axis=1)
    v_max, w_max = speed_limits
    return np.maximum(d_goal * np.linalg.norm(dU[:, :3], axis=1) / v_max, np.linalg.norm(dU[:, 3:], axis=1) / w_max)


def _arc_length(U: np.ndarray, d_goal: float = 1.0, speed_limits=None) -> np.ndarray:
    """(N,) cumulative arc length of the discrete path ``U`` (N, 6), its chatter left out
    (the length of a step as :func:`_segment_lengths`).

    Where a barrier is active the normalized steps zig-zag (period ~2 steps): the sum of
    the steps then counts the zig-zag, up to 3x the distance the path covers (measured on
    the xArm6 starts, where the border barrier is active on most steps). Parametrized by
    that sum, the spline through the knots moves slowly through the zig-zag and fast
    elsewhere, and the plan's duration, set by its fastest part, grew to 9x the optimal
    plan's. Here each chord of ``CHORD_STEPS`` steps counts its own length (the distance
    covered), shared among its steps in proportion to their lengths; on a path without
    chatter (a straight descent) this is the arc length itself.
    """
    raw = np.concatenate([[0.0], np.cumsum(_segment_lengths(np.diff(U, axis=0), d_goal, speed_limits))])
    idx = np.unique(np.concatenate([np.arange(0, len(U), CHORD_STEPS), [len(U) - 1]]))
    chords = _segment_lengths(np.diff(U[idx], axis=0), d_goal, speed_limits)
    s = np.zeros(len(U))
    for a, b, chord in zip(idx[:-1], idx[1:], chords):
        span = raw[b] - raw[a]
        # a chord that returns onto itself still advances the parameter (knots increasing)
        chord = max(float(chord), 0.05 * span)
        s[a + 1:b + 1] = s[a] + chord * (raw[a + 1:b + 1] - raw[a]) / span
    return s


def _spline(x, y):
    k = min(3, len(x) - 1)
    sp = make_interp_spline(x, y, k=k)
    return sp, sp.derivative()


def plan_potential_field(x_start, x_goal, K, d_goal: float = 1.0, *, T_world_goal=None, kinematics=None,
                         q_start=None, visibility_weight: float = 1.0, joint_weight: float = 1.0,
                         image_size=(640, 480), border_influence_px: float | None = None,
                         joint_influence: float | None = None, singularity_influence: float | None = None,
                         step: float = 0.01, speed_limits=None,
                         tol: float = 1e-3, max_iterations: int = 20000, patience: int = 300,
                         criterion: str = "energy", normal_prior=None, plane_mask=None,
                         threshold_px: float = 1.0, on_behind: str = "drop",
                         base_plan: TwoViewPlan | None = None) -> PotentialFieldPlan:
    """Plan with the potential field of spec §6 (paper §8) between two images.

    Parameters
    ----------
    x_start, x_goal, K, d_goal, criterion, normal_prior, plane_mask, threshold_px,
    on_behind : as for :func:`relaynav.planning.plan_two_view` (its geometry, spec §2,
        is the planner's; ``base_plan`` may pass one already built from the same data).
    T_world_goal : (4, 4) goal camera pose in the robot's base frame (metres); needed
        with ``kinematics``. The planned poses are placed with ``d_goal``. With
        ``q_start`` given the robot's start pose anchors them instead (the goal is then
        predicted as the start pose composed with the estimated displacement).
    kinematics : an :class:`relaynav.sim.kinematics.ArmKinematics` (or anything with
        ``joint_limits``, ``ik``, ``jacobian``, ``solve``); None turns the joint term off.
    q_start : (6,) joints at the start pose (the robot's); default: ``kinematics.solve``.
    visibility_weight, joint_weight : ``γ`` and ``χ`` of eq. 41; 0 turns a term off.
    image_size : (W, H) of the images, px.
    border_influence_px : distance from the border where the visibility barrier starts;
        default min(50 px, 0.8 x the goal points' smallest border distance) so that the
        goal is not inside the barrier (it would be a spurious local minimum there).
    joint_influence : normalized joint margin (``1 - |q_norm|``) where the joint barrier
        starts; default min(0.2, 0.8 x the margin of the goal configuration reached by IK
        from the start one) for the same reason.
    singularity_influence : smallest singular value of the camera Jacobian (6x6
        ``[Jv; Jw]``) where the barrier of the arm's singular configurations starts;
        default min(0.05, 0.8 x its value at the goal configuration). Weighted by
        ``joint_weight`` (a joint-space potential, as the joint limits').
    step : ``ε`` in units of ``Υ`` (scaled metres and radians); tol : ``|Υ|`` at the goal.
    speed_limits : optional ``(v_max m/s, w_max rad/s)`` the plan will be timed at
        (:meth:`PotentialFieldPlan.duration`). The path is then parametrized by the time
        each part takes at those limits instead of its length in ``Υ``: where the field
        bends the path into a mostly translational part (a backward motion), the plan
        does not go through the rest at that part's slow pace. On a straight descent the
        two are the same.
    max_iterations, patience : give up after that many steps, or when the best
        ``|Υ|`` has not improved for ``patience`` steps (a local minimum).

    Raises
    ------
    LocalMinimumError (a PlanningError) naming the active constraint; InputError and
    the errors of :func:`plan_two_view` for bad data.
    """
    criterion = check_criterion(criterion)
    W, H, joint_influence, joint_auto = _check_field_inputs(visibility_weight, joint_weight, step, tol, image_size,
                                                            joint_influence, singularity_influence)
    K = check_intrinsics(K)
    if speed_limits is not None:
        speed_limits = tuple(float(v) for v in speed_limits)
        if len(speed_limits) != 2 or not all(np.isfinite(v) and v > 0 for v in speed_limits):
            raise InputError(f"speed_limits must be (v_max m/s, w_max rad/s), both positive, got {speed_limits!r}")
    if kinematics is not None:
        if T_world_goal is None:
            raise InputError("T_world_goal is needed with kinematics (the planned poses are placed in the "
                             "robot's base frame)")
        T_world_goal = np.asarray(T_world_goal, dtype=float)
        if T_world_goal.shape != (4, 4):
            raise InputError(f"T_world_goal must be 4x4, got {T_world_goal.shape}")
    base = base_plan if base_plan is not None else plan_two_view(
        x_start, x_goal, K, d_goal=d_goal, criterion=criterion, normal_prior=normal_prior,
        plane_mask=plane_mask, threshold_px=threshold_px, on_behind=on_behind)
    g = base.geometry
    xg = base.x_goal_px
    d_goal = base.d_goal
    # residual of the depth solve, in h-space of the start camera
    resid_h = g.zeta_start[:, None] * to_homogeneous(base.x_start_px) - (base._a + g.gamma0[None, :])
    Y0 = np.concatenate([g.c0_scaled, rotvec_from_matrix(g.R0.T)])
    y0n = float(np.linalg.norm(Y0))
    goal_margin = float(np.min(np.column_stack([xg[:, 0] + 0.5, W - 0.5 - xg[:, 0], xg[:, 1] + 0.5,
                                                H - 0.5 - xg[:, 1]])))
    if border_influence_px is None:
        rho_px = max(min(DEFAULT_BORDER_INFLUENCE_PX, 0.8 * goal_margin), 1e-3)
    else:
        rho_px = float(border_influence_px)
        if not rho_px > 0:
            raise InputError(f"border_influence_px must be positive, got {rho_px!r}")
    q, rho_q, rho_sigma = None, joint_influence, None
    T_goal_start = make_pose(matrix_from_rotvec(Y0[3:]), d_goal * Y0[:3])
    if kinematics is not None:
        if q_start is not None:
            # The robot's measured start anchors the plan: the planned displacements (from
            # the images, with K̂ and d̂) are applied to the start pose the joints give, not
            # to T_world_goal. With a wrong K̂ or d̂ the estimated start pose is off by up
            # to metres from the true one and would be unreachable from q_start; with the
            # right ones the two anchors agree (to the estimation noise).
            q = np.asarray(q_start, dtype=float)
            T_world_goal = kinematics.fk(q) @ np.linalg.inv(T_goal_start)
        else:
            q = kinematics.solve(T_world_goal @ T_goal_start)
        # As for the border: a goal configuration inside the joint barrier would be a
        # spurious local minimum next to the goal. The goal joints are estimated by IK
        # from the start configuration (the branch the arm is on).
        rg = kinematics.ik(T_world_goal, q, iterations=100)
        if joint_auto and rg.reached and rg.within_limits:
            rho_q = max(min(joint_influence, 0.8 * kinematics.margin(rg.q)), 1e-3)
        rho_sigma = singularity_influence
        if rho_sigma is None:
            # the goal configuration outside the barrier, as for the joints (no spurious
            # local minimum next to the goal)
            rho_sigma = DEFAULT_SINGULARITY_INFLUENCE
            if rg.reached:
                s_goal = float(np.linalg.svd(kinematics.jacobian(rg.q), compute_uv=False)[-1])
                rho_sigma = max(min(rho_sigma, 0.8 * s_goal), 1e-4)
    field = PotentialField(K, xg, g.zeta_goal, g.R0, resid_h, W, H, rho_px, d_goal, kinematics, T_world_goal,
                           rho_q, y0n, rho_sigma)
    descent = _Descent(field, base, Y0, q, kinematics=kinematics, visibility_weight=visibility_weight,
                       joint_weight=joint_weight, step=step, tol=tol, max_iterations=max_iterations,
                       patience=patience)
    descent.run()
    return _plan_from_path(descent, base, K, criterion, speed_limits)


def _check_field_inputs(visibility_weight, joint_weight, step, tol, image_size, joint_influence,
                        singularity_influence):
    """``(W, H, joint_influence, joint_auto)`` after checking the field's settings."""
    for name, v in (("visibility_weight", visibility_weight), ("joint_weight", joint_weight)):
        if not np.isfinite(v) or v < 0:
            raise InputError(f"{name} must be a finite weight >= 0, got {v!r}")
    if not (np.isfinite(step) and step > 0 and np.isfinite(tol) and tol > 0):
        raise InputError(f"step and tol must be positive, got {step!r}, {tol!r}")
    if len(image_size) != 2 or min(image_size) < 8:
        raise InputError(f"image_size must be (W, H) in px, got {image_size!r}")
    joint_auto = joint_influence is None
    joint_influence = DEFAULT_JOINT_INFLUENCE if joint_auto else float(joint_influence)
    if not 0 < joint_influence <= 1:
        raise InputError(f"joint_influence must be in (0, 1], got {joint_influence!r}")
    if singularity_influence is not None and not (np.isfinite(singularity_influence) and singularity_influence > 0):
        raise InputError(f"singularity_influence must be a positive singular value, got {singularity_influence!r}")
    return int(image_size[0]), int(image_size[1]), joint_influence, joint_auto


def _name_active(window) -> str:
    """Which repulsions were active over a window of (visibility, joint limits, singularity) flags."""
    names = [n for k, n in enumerate(("visibility", "joint limits", "singularity")) if any(w[k] for w in window)]
    if not names:
        return "none (attraction only)"
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


class _Descent:
    """The gradient descent of eq. 40 on ``Υ``, with its path, joints and counters."""

    def __init__(self, field, base, Y0, q, *, kinematics, visibility_weight, joint_weight, step, tol,
                 max_iterations, patience):
        self.field, self.base, self.kinematics = field, base, kinematics
        self.visibility_weight, self.joint_weight = float(visibility_weight), float(joint_weight)
        self.step, self.tol, self.max_iterations, self.patience = step, tol, max_iterations, patience
        self.use_vis = visibility_weight > 0
        self.use_joint = joint_weight > 0 and kinematics is not None
        self.Y, self.q = Y0.copy(), q
        self.y0n = float(np.linalg.norm(Y0))
        self.path, self.qs, self.reached = [self.Y.copy()], [None if q is None else q.copy()], [True]
        self.n_vis = self.n_joint = self.n_sing = self.n_halve = 0
        self.best, self.since_best, self.it = self.y0n, 0, 0
        self.recent = []  # (visibility, joint limits, singularity active) of the last steps
        self.converged = self.y0n < tol

    def diagnostics(self, local_min=None, final=None):
        """``(PotentialFieldDiagnostics, Υ path (m, 6), predicted px (m, n, 2), depths (m, n), joints)``."""
        field, base = self.field, self.base
        U = np.array(self.path)
        pred = [field.predict(u) for u in U]
        xk = np.stack([x for x, _ in pred])
        zk = np.stack([z for _, z in pred])
        bm = field.border_distances(xk.reshape(-1, 2), zk.ravel())
        Qk = None if self.q is None else np.array(self.qs)
        jm = wj = sm = None
        if Qk is not None:
            m = 1 - np.abs(self.kinematics.normalized(Qk))
            jm, wj = float(m.min()), int(np.unravel_index(np.argmin(m), m.shape)[1]) + 1
            sm = float(min(np.linalg.svd(self.kinematics.jacobian(qk), compute_uv=False)[-1] for qk in Qk))
        d = PotentialFieldDiagnostics(
            iterations=self.it, converged=bool(self.converged), start_distance=self.y0n,
            final_distance=float(np.linalg.norm(U[-1])) if final is None else final,
            path_length=float(np.linalg.norm(np.diff(U, axis=0), axis=1).sum()),
            visibility_weight=self.visibility_weight, joint_weight=self.joint_weight,
            border_influence_px=field.rho_px, joint_influence=float(field.rho_q), step=float(self.step),
            n_visibility_active=self.n_vis, n_joint_active=self.n_joint, n_step_halvings=self.n_halve,
            min_border_margin_px=float(np.min(bm)), min_joint_margin=jm, worst_joint=wj,
            n_unreachable=int(np.sum(~np.array(self.reached))), n_singularity_active=self.n_sing,
            min_singular_value=sm, singularity_influence=field.rho_sigma, local_minimum=local_min,
            decomposition_rule=base.diagnostics.decomposition_rule, n_points=len(base.x_goal_px),
            n_dropped_behind=base.diagnostics.n_dropped_behind, theta0_deg=base.diagnostics.theta0_deg,
            translation_scaled=base.diagnostics.translation_scaled)
        return d, U, xk, zk, Qk

    def fail(self, reason, constraint):
        d, U, *_ = self.diagnostics(local_min=reason)
        raise LocalMinimumError(reason, constraint=constraint, iteration=self.it,
                                distance=float(np.linalg.norm(self.Y)), best_distance=self.best, upsilon=U,
                                diagnostics=d)

    def _force(self, dist):
        """``(F, vis_active, joint_active, sing_active, vis_info, joint_info)`` at the current ``Υ`` (eq. 41)."""
        F = -self.Y
        vis_active = joint_active = sing_active = False
        vis_info = joint_info = ""
        if self.use_vis:
            _, gs, margin, n_near = self.field.visibility(self.Y)
            if n_near:
                vis_active = True
                F = F - self.visibility_weight * gs
                vis_info = f"{n_near} points within {self.field.rho_px:.0f} px of the border (min {margin:.1f} px)"
        if self.use_joint:
            _, gq, jmargin, wj = self.field.joints(self.Y, self.q)
            if np.any(gq != 0):
                joint_active = True
                F = F - self.joint_weight * gq
                joint_info = f"joint {wj + 1} at margin {jmargin:.3f}"
            # the workspace boundary: a joint-space potential weighted as the joint limits'
            _, gr, sigma = self.field.reach(self.Y, self.q)
            if np.any(gr != 0):
                sing_active = True
                F = F - self.joint_weight * gr
                joint_info = "; ".join(s for s in (joint_info, f"Jacobian's smallest singular value {sigma:.4f}") if s)
        return F, vis_active, joint_active, sing_active, vis_info, joint_info

    def _try_step(self, F, nF, eps):
        """``(accepted, Y_new, ik result or None, why)``: the step halved until it keeps the constraints."""
        field, kin = self.field, self.kinematics
        why = ""
        for _ in range(13):
            Yn = self.Y + eps * F / nF
            ok = True
            if self.use_vis:
                x, z = field.predict(Yn)
                dmin = float(np.min(field.border_distances(x, z)))
                if not dmin > 0:
                    ok, why = False, f"visibility (a point would leave the image, margin {dmin:.1f} px)"
            r = None
            if ok and kin is not None:
                r = field.ik(Yn, self.q)
                if self.use_joint and not r.reached:
                    ok, why = False, (f"reachability (the arm cannot reach the pose: residual "
                                      f"{r.position_error_m * 1e3:.1f} mm)")
                elif self.use_joint and kin.margin(r.q) <= 0:
                    ok, why = False, "joint limits (a joint would pass its limit)"
            if ok:
                return True, Yn, r, why
            eps *= 0.5
            self.n_halve += 1
        return False, None, None, why

    def run(self):
        """Descend until ``|Υ| < tol``; raise :class:`LocalMinimumError` where it cannot."""
        patience = self.patience
        while not self.converged:
            dist = float(np.linalg.norm(self.Y))
            if dist < self.tol:
                self.converged = True
                break
            if self.it >= self.max_iterations:
                c = _name_active(self.recent[-patience:])
                self.fail(f"no convergence after {self.it} steps (|Υ - Υ*| = {dist:.4g}, start {self.y0n:.4g}); "
                          f"active constraint: {c}", c)
            F, vis_active, joint_active, sing_active, vis_info, joint_info = self._force(dist)
            self.n_vis += vis_active
            self.n_joint += joint_active
            self.n_sing += sing_active
            self.recent = (self.recent + [(vis_active, joint_active, sing_active)])[-max(patience, 1):]
            nF = float(np.linalg.norm(F))
            if nF < 1e-12:
                c = _name_active([(vis_active, joint_active, sing_active)])
                self.fail(f"local minimum at step {self.it}: the forces cancel (|Υ - Υ*| = {dist:.4g}); active "
                          f"constraint: {c} ({vis_info or joint_info})", c)
            eps = min(self.step, dist) if not (vis_active or joint_active or sing_active) else self.step
            accepted, Yn, r, why = self._try_step(F, nF, eps)
            if not accepted:
                self.fail(f"blocked at step {self.it} (|Υ - Υ*| = {dist:.4g}, start {self.y0n:.4g}): every step "
                          f"along the force violates {why}; active: {vis_info or '-'}; {joint_info or '-'}",
                          why.split(" (")[0])
            self.Y = Yn
            if r is not None:
                self.q = r.q
            self.path.append(self.Y.copy())
            self.qs.append(None if self.q is None else self.q.copy())
            self.reached.append(True if r is None else bool(r.reached))
            self.it += 1
            dist = float(np.linalg.norm(self.Y))
            if dist < self.best - 0.05 * self.step:
                self.best, self.since_best = dist, 0
            else:
                self.since_best += 1
                if self.since_best >= patience:
                    c = _name_active(self.recent)
                    self.fail(f"local minimum: no progress for {patience} steps at step {self.it} (|Υ - Υ*| = "
                              f"{dist:.4g}, best {self.best:.4g}, start {self.y0n:.4g}); active constraint: {c} "
                              f"({'; '.join(s for s in (vis_info, joint_info) if s) or 'no repulsion at the last step'})",
                              c)
        self._snap_to_goal()

    def _snap_to_goal(self):
        """End the path exactly at ``Υ = 0``."""
        path = self.path
        if np.linalg.norm(path[-1]) > 0:
            if np.linalg.norm(path[-1]) < 1e-9 and len(path) > 1:
                path[-1] = np.zeros(6)
            else:
                path.append(np.zeros(6))
                if self.q is not None:
                    r = self.field.ik(np.zeros(6), self.q)
                    self.q = r.q
                    self.qs.append(self.q.copy())
                    self.reached.append(bool(r.reached))
                else:
                    self.qs.append(None)
                    self.reached.append(True)
        self.Y = path[-1]


def _plan_from_path(descent: _Descent, base, K, criterion, speed_limits=None) -> PotentialFieldPlan:
    """The discrete path's images, interpolated by cubic splines on its arc length (spec section 6)."""
    g, xs, xg, d_goal = base.geometry, base.x_start_px, base.x_goal_px, base.d_goal
    d, U, xk, zk, Qk = descent.diagnostics(final=0.0)
    # knots: normalized arc length in Υ, without the chatter
    seg = np.linalg.norm(np.diff(U, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-12])
    U, xk, zk = U[keep], xk[keep], zk[keep]
    Qk = None if Qk is None else Qk[keep]
    if len(U) < 2:  # start = goal
        U, xk, zk = np.stack([U[0], U[0]]), np.stack([xk[0], xk[0]]), np.stack([zk[0], zk[0]])
        Qk = None if Qk is None else np.stack([Qk[0], Qk[0]])
        sigma = np.array([0.0, 1.0])
    else:
        s = _arc_length(U, d_goal, speed_limits)
        sigma = s / s[-1]
    xk = xk.copy()
    xk[0], xk[-1] = xs, xg  # the measured end points, exactly
    n = len(xg)
    knots = np.arange(len(sigma))
    if len(sigma) > MAX_KNOTS:
        # The normalized gradient steps zig-zag where a barrier is active (period ~2
        # steps): interpolating every step puts that chatter into the velocities (seen
        # as oscillating commands). Spline knots every 1/(MAX_KNOTS-1) of arc length keep
        # the path's shape and drop the chatter; the discrete path is kept as it is.
        knots = np.searchsorted(sigma, np.linspace(0.0, 1.0, MAX_KNOTS)).clip(0, len(sigma) - 1)
        knots = np.unique(np.concatenate([[0], knots, [len(sigma) - 1]]))
    sk = sigma[knots]
    xsp, dxsp = _spline(sk, xk[knots].reshape(len(sk), -1))
    zsp, _ = _spline(sk, d_goal * zk[knots])
    ysp, dysp = _spline(sk, U[knots])
    return PotentialFieldPlan(
        geometry=g, K=K, d_goal=d_goal, criterion=criterion, x_start_px=xs, x_goal_px=xg, diagnostics=d,
        kept_rows=base.kept_rows, sigma=sigma, upsilon=U, predicted_px=xk.reshape(len(sigma), n, 2),
        predicted_depth=d_goal * zk, joint_path=Qk, _x_spline=xsp, _dx_spline=dxsp, _z_spline=zsp,
        _y_spline=ysp, _dy_spline=dysp, _field=descent.field)


__all__ = ["DEFAULT_BORDER_INFLUENCE_PX", "DEFAULT_JOINT_INFLUENCE", "LocalMinimumError", "PotentialFieldDiagnostics",
           "PotentialFieldPlan", "plan_potential_field"]
