"""The servo loop: measure, command, move, check; ends with a status.

The loop knows the robot, the features and the control law only through the protocols of
:mod:`relaynav.servo.protocols` (:class:`~relaynav.servo.protocols.Robot`,
:class:`~relaynav.servo.protocols.FeatureSource`, :class:`~relaynav.servo.protocols.ControlLaw`):
the PyBullet arm, the PyBullet free camera and the kinematic camera all serve.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from relaynav.errors import RelaynavError
from relaynav.servo.controllers import ControlOutput
from relaynav.servo.protocols import ControlLaw, FeatureSource, Robot

STATUSES = ("converged", "features_lost", "joint_limit", "diverged", "timeout", "no_plan", "control_failed")


@dataclass(frozen=True)
class ServoConfig:
    """Loop settings.

    dt_s : control period (s). max_time_s : timeout (s of simulated time).
    converge_px : mean distance to the goal points under which the task is done,
        held for ``converge_steps`` consecutive steps after the plan's end.
    min_features : fewer valid features than this ends the run with ``features_lost``.
    diverge_factor : the camera farther from the goal than this times its start distance
        (plus 0.5 m) ends the run with ``diverged``.
    """

    dt_s: float = 0.04
    max_time_s: float = 60.0
    converge_px: float = 0.5
    converge_steps: int = 5
    min_features: int = 4
    diverge_factor: float = 4.0


@dataclass(frozen=True)
class ServoResult:
    """A run's outcome and its per-step record (m steps, n features).

    t_s (m,), T_world_cam (m, 4, 4), s_px (m, n, 2) NaN where lost, s_star_px (m, n, 2),
    twist_cam (m, 6), q_norm (m, 6) or None; cost_s: wall time per step by stage.
    """

    status: str
    message: str
    t_s: np.ndarray
    T_world_cam: np.ndarray
    s_px: np.ndarray
    s_star_px: np.ndarray
    twist_cam: np.ndarray
    q: np.ndarray | None
    q_norm: np.ndarray | None
    tracking_error_px: np.ndarray
    goal_error_px: np.ndarray
    cost_s: dict = field(default_factory=dict)

    @property
    def iterations(self) -> int:
        return len(self.t_s)


def _goal_error(controller, s_px: np.ndarray, valid: np.ndarray) -> float:
    """Mean distance of the valid features to the controller's goal points (NaN if unknown)."""
    goal = getattr(controller, "s_goal_px", None)
    if goal is None or not np.any(valid):
        return float("nan")
    d = np.linalg.norm(np.asarray(s_px, dtype=float)[valid] - np.asarray(goal, dtype=float)[valid], axis=1)
    return float(np.nanmean(d)) if np.any(np.isfinite(d)) else float("nan")


def run_servo(robot: Robot, features: FeatureSource, controller: ControlLaw, config: ServoConfig = ServoConfig(), *,
              render=None,
              on_step=None, progress=None, T_world_goal: np.ndarray | None = None,
              plan_end_s: float = 0.0) -> ServoResult:
    """Run the loop until a status is reached.

    render : optional callable returning a frame for ``features.measure`` (image mode);
    on_step : optional callable ``(k, t_s, record: dict)`` for logging;
    progress : optional tqdm-like object with ``update(dt)``;
    T_world_goal : the goal camera pose, for the divergence check;
    plan_end_s : convergence is declared only after this time (the plan's duration).
    """
    t = 0.0
    recs = {k: [] for k in ("t", "T", "s", "s_star", "tw", "q", "qn", "te", "ge")}
    cost = {"render": 0.0, "features": 0.0, "control": 0.0, "robot": 0.0}
    T0 = robot.T_world_cam()
    start_dist = np.linalg.norm(T0[:3, 3] - T_world_goal[:3, 3]) if T_world_goal is not None else None
    status, message, hold = "timeout", "", 0
    while True:
        T = robot.T_world_cam()
        c0 = time.perf_counter()
        frame = render() if render is not None else None
        c1 = time.perf_counter()
        s, valid = features.measure(T, frame, t_s=t)
        c2 = time.perf_counter()
        n_valid = int(valid.sum())
        stop = None
        if n_valid < config.min_features:
            stop = ("features_lost", f"{n_valid} features left (< {config.min_features}) at t = {t:.2f} s")
        else:
            try:
                out = controller.command(t, s, valid)
            except RelaynavError as exc:
                stop = ("control_failed", f"control law failed at t = {t:.2f} s: {exc}")
        if stop is not None:
            # The step is recorded (the camera was there, the features were measured) with
            # a zero command, so that a run stopped at its first step still has metrics.
            out = ControlOutput(np.zeros(6), np.full_like(np.asarray(s, dtype=float), np.nan),
                                np.nan, _goal_error(controller, s, valid), False)
        c3 = time.perf_counter()
        qn = robot.normalized_joints()
        q = robot.joint_positions() if hasattr(robot, "joint_positions") and qn is not None else None
        for key, val in (("t", t), ("T", T), ("s", s), ("s_star", out.s_star_px), ("tw", out.twist_cam),
                         ("q", q), ("qn", qn), ("te", out.tracking_error_px), ("ge", out.goal_error_px)):
            recs[key].append(val)
        if on_step is not None:
            on_step(len(recs["t"]) - 1, t, {"T_world_cam": T, "s_px": s, "s_star_px": out.s_star_px,
                                            "twist_cam": out.twist_cam, "q": q, "q_norm": qn, "frame": frame,
                                            "tracking_error_px": out.tracking_error_px,
                                            "goal_error_px": out.goal_error_px})
        if stop is not None:
            status, message = stop
            break
        if t >= plan_end_s and out.goal_error_px < config.converge_px:
            hold += 1
            if hold >= config.converge_steps:
                status, message = "converged", f"mean error to goal {out.goal_error_px:.3f} px at t = {t:.2f} s"
                break
        else:
            hold = 0
        if not np.all(np.isfinite(out.twist_cam)):
            status, message = "diverged", f"non-finite command at t = {t:.2f} s"
            break
        if start_dist is not None:
            dist = np.linalg.norm(T[:3, 3] - T_world_goal[:3, 3])
            if dist > config.diverge_factor * start_dist + 0.5:
                status, message = "diverged", f"camera {dist:.2f} m from the goal at t = {t:.2f} s"
                break
        if t + config.dt_s > config.max_time_s + 1e-9:
            status, message = "timeout", f"not converged after {config.max_time_s:.1f} s (error {out.goal_error_px:.2f} px)"
            break
        c4 = time.perf_counter()
        robot.apply_camera_twist(out.twist_cam, config.dt_s)
        c5 = time.perf_counter()
        cost["render"] += c1 - c0
        cost["features"] += c2 - c1
        cost["control"] += c3 - c2
        cost["robot"] += c5 - c4
        t += config.dt_s
        if progress is not None:
            progress.update(config.dt_s)
        if robot.at_joint_limit():
            status, message = "joint_limit", f"a joint reached its limit at t = {t:.2f} s"
            break
        if robot.in_self_collision():
            status, message = "joint_limit", f"self-collision at t = {t:.2f} s"
            break
    m = max(len(recs["t"]), 1)
    cost = {k: v / m for k, v in cost.items()}
    stack = lambda key: np.array(recs[key]) if recs[key] else None  # noqa: E731
    qn_all = stack("qn") if recs["qn"] and recs["qn"][0] is not None else None
    q_all = stack("q") if recs["q"] and recs["q"][0] is not None else None
    return ServoResult(status=status, message=message, t_s=np.array(recs["t"]),
                       T_world_cam=stack("T") if recs["T"] else np.zeros((0, 4, 4)),
                       s_px=stack("s") if recs["s"] else np.zeros((0, 0, 2)),
                       s_star_px=stack("s_star") if recs["s_star"] else np.zeros((0, 0, 2)),
                       twist_cam=stack("tw") if recs["tw"] else np.zeros((0, 6)), q=q_all, q_norm=qn_all,
                       tracking_error_px=np.array(recs["te"]), goal_error_px=np.array(recs["ge"]), cost_s=cost)
