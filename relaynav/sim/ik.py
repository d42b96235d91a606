"""Damped Gauss-Newton inverse kinematics of the camera pose, and the choice among starts.

Shared by :meth:`Simulator.set_camera_pose <relaynav.sim.simulator.Simulator.set_camera_pose>`
and :class:`~relaynav.sim.kinematics.ArmKinematics`; each passes its own damping and limit
policy. Joint vectors ``q`` are (6,) [rad], limits (6, 2) [lower, upper] [rad].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np

from relaynav.errors import InputError
from relaynav.geometry.se3 import pose_error, so3_log

#: A pose counts as reached within these residuals.
IK_MAX_POSITION_ERROR_M = 5e-4
IK_MAX_ANGLE_ERROR_DEG = 0.05
#: Largest joint change of one Gauss-Newton step [rad]: keeps each step in the linear regime.
MAX_STEP_RAD = 0.3
#: ``limit_policy`` of :func:`solve_damped_ik`.
LIMIT_POLICIES = ("none", "clip", "wrap")


@dataclass(frozen=True)
class IKResult:
    """Outcome of :func:`solve_damped_ik`.

    q : (6,) joints [rad]; position_error_m, angle_error_deg : residual to the target;
    reached : residual under :data:`IK_MAX_POSITION_ERROR_M` and
    :data:`IK_MAX_ANGLE_ERROR_DEG`; within_limits : every joint inside its limits.
    """

    q: np.ndarray
    position_error_m: float
    angle_error_deg: float
    reached: bool
    within_limits: bool

    @property
    def ok(self) -> bool:
        return self.reached and self.within_limits


def normalized_joints(q, limits) -> np.ndarray:
    """Joints mapped to [-1, 1] (-1 lower limit, 0 mid-range, 1 upper); beyond ±1 outside.

    ``q`` (6,) or (m, 6).
    """
    lo, hi = limits[:, 0], limits[:, 1]
    return 2 * (np.asarray(q, dtype=float) - lo) / (hi - lo) - 1


def joint_margin(q, limits) -> np.ndarray | float:
    """min over joints of ``1 - |normalized|``: 1 mid-range, 0 at a limit, < 0 beyond."""
    m = np.min(1 - np.abs(normalized_joints(q, limits)), axis=-1)
    return float(m) if np.ndim(m) == 0 else m


def within_limits(q, limits) -> bool:
    """Every joint of ``q`` (6,) inside its limits (1e-9 rad of slack)."""
    return bool(np.all((q >= limits[:, 0] - 1e-9) & (q <= limits[:, 1] + 1e-9)))


def wrap_full_turn_joints(q, limits) -> np.ndarray:
    """``q`` with each joint that has a full turn of range wrapped into (-pi, pi].

    Such joints (the xArm6's 1, 4, 6) give the same pose for q and q ± 2 pi: one
    representative makes an answer independent of the arm's history.
    """
    full_turn = (limits[:, 1] - limits[:, 0]) >= 2 * np.pi - 1e-6
    return np.where(full_turn, np.mod(q + np.pi, 2 * np.pi) - np.pi, q)


def _apply_limit_policy(q: np.ndarray, lo: np.ndarray, hi: np.ndarray, policy: str) -> np.ndarray:
    if policy == "clip":
        return np.clip(q, lo, hi)
    if policy == "wrap":
        # A joint past a limit goes round by a full turn when that lands inside, else stops.
        q = np.clip(q, lo - 2 * np.pi, hi + 2 * np.pi)
        q = np.where(q < lo, np.where(q + 2 * np.pi <= hi, q + 2 * np.pi, lo), q)
        return np.where(q > hi, np.where(q - 2 * np.pi >= lo, q - 2 * np.pi, hi), q)
    return q


def solve_damped_ik(fk: Callable[[np.ndarray], np.ndarray], jacobian: Callable[[np.ndarray], np.ndarray],
                    T_target: np.ndarray, q0, limits, *, damping: float, limit_policy: str,
                    iterations: int, tol: float) -> IKResult:
    """Damped Gauss-Newton on the camera pose from ``q0`` (6,).

    Parameters
    ----------
    fk : q (6,) -> (4, 4) ``T_world_cam``.
    jacobian : q (6,) -> (6, 6) world-frame ``[Jv; Jw]`` of the camera origin; called
        right after ``fk`` at the same q (a PyBullet caller may rely on the joints set).
    T_target : (4, 4) target ``T_world_cam``.
    limits : (6, 2) joint limits [rad].
    damping : λ² of the step ``dq = J^T (J J^T + λ² I)^-1 e``.
    limit_policy : "none" (a continuation stays on its branch and a joint that must pass a
        limit shows it), "clip" (start and every step clipped to the limits) or "wrap"
        (start clipped; a joint past a limit goes round by 2 pi when that lands inside,
        else it is clipped).
    iterations : maximum number of steps; tol : stop when both residual norms (position
        [m], rotation vector [rad]) are below it.
    """
    if limit_policy not in LIMIT_POLICIES:
        raise InputError(f"limit_policy must be one of {LIMIT_POLICIES}, got {limit_policy!r}")
    lo, hi = limits[:, 0], limits[:, 1]
    q = np.array(q0, dtype=float)
    if limit_policy != "none":
        q = np.clip(q, lo, hi)
    for _ in range(iterations):
        T = fk(q)
        e = np.concatenate([T_target[:3, 3] - T[:3, 3], so3_log(T_target[:3, :3] @ T[:3, :3].T)])
        if np.linalg.norm(e[:3]) < tol and np.linalg.norm(e[3:]) < tol:
            break
        J = jacobian(q)
        dq = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(6), e)
        step = np.max(np.abs(dq))
        if step > MAX_STEP_RAD:
            dq *= MAX_STEP_RAD / step
        q = _apply_limit_policy(q + dq, lo, hi, limit_policy)
    dp, da = pose_error(T_target, fk(q))
    reached = dp < IK_MAX_POSITION_ERROR_M and da < IK_MAX_ANGLE_ERROR_DEG
    return IKResult(q, dp, da, bool(reached), within_limits(q, limits))


def most_centred_solution(results: Iterable[IKResult], limits) -> tuple[np.ndarray | None, list[str]]:
    """The best of several IK answers for one pose: ``(q (6,) or None, failures)``.

    Full-turn joints are wrapped into (-pi, pi] (:func:`wrap_full_turn_joints`); of the
    answers that reach the pose within the limits, the one with the largest
    :func:`joint_margin` wins (several starts may land on different IK branches: the one
    farthest from the limits is the one a servo can move in), the first on a tie.
    ``failures``: one line per rejected answer. The winner is not yet clipped.
    """
    best, best_margin, failures = None, -np.inf, []
    for r in results:
        q = wrap_full_turn_joints(r.q, limits)
        inside = within_limits(q, limits)
        if r.reached and inside:
            margin = joint_margin(q, limits)
            if margin > best_margin + 1e-9:
                best, best_margin = q, margin
        else:
            failures.append(f"residual {r.position_error_m * 1e3:.2f} mm / {r.angle_error_deg:.3f} deg"
                            + ("" if inside else ", outside joint limits"))
    return best, failures
