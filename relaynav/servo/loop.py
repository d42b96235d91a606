"""The servo loop: measure, command, move, check; ends with a status.

The loop knows the robot, the features and the control law only through the protocols of
:mod:`relaynav.servo.protocols` (:class:`~relaynav.servo.protocols.Robot`,
:class:`~relaynav.servo.protocols.FeatureSource`, :class:`~relaynav.servo.protocols.ControlLaw`):
the PyBullet arm, the PyBullet free camera and the kinematic camera all serve. A law with
``observe_robot`` (:class:`~relaynav.servo.protocols.RobotObservingLaw`) is also told the
robot's camera pose at each step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from relaynav.errors import RelaynavError
from relaynav.servo.controllers import ControlOutput
from relaynav.servo.protocols import ControlLaw, FeatureSource, Robot
from relaynav.servo.safety import SafeStopRequest, SafetyLimits, decelerate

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
    safety : with limits (:class:`~relaynav.servo.safety.SafetyLimits`), a run that must
        stop (``features_lost``, ``diverged``, ``control_failed``) first brings the camera to
        rest within their acceleration limits (the steps of the stop are recorded); None:
        the run ends at once, at the speed it had.
    """

    dt_s: float = 0.04
    max_time_s: float = 60.0
    converge_px: float = 0.5
    converge_steps: int = 5
    min_features: int = 4
    diverge_factor: float = 4.0
    safety: SafetyLimits | None = None


@dataclass(frozen=True)
class ServoResult:
    """A run's outcome and its per-step record (m steps, n features).

    t_s (m,), T_world_cam (m, 4, 4), s_px (m, n, 2) NaN where lost, s_star_px (m, n, 2),
    twist_cam (m, 6), q_norm (m, 6) or None; cost_s: wall time per step by stage;
    qdot_rad_s (m, k): the joint velocities the robot applied over each step (None for a
    robot without joints; the last step's are 0); stop_s: how long the safe stop took
    (None: no safe stop).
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
    qdot_rad_s: np.ndarray | None = None
    stop_s: float | None = None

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


def _joint_velocities(qd: list, m: int) -> np.ndarray | None:
    """(m, k) joint velocities per step (the last step, after which nothing moved: 0), or None."""
    if not qd or any(x is None for x in qd):
        return None
    out = np.zeros((m, len(qd[0])))
    out[:len(qd)] = np.array(qd)
    return out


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
    recs = {k: [] for k in ("t", "T", "s", "s_star", "tw", "q", "qn", "te", "ge", "qd")}
    cost = {"render": 0.0, "features": 0.0, "control": 0.0, "robot": 0.0}
    T0 = robot.T_world_cam()
    start_dist = np.linalg.norm(T0[:3, 3] - T_world_goal[:3, 3]) if T_world_goal is not None else None
    status, message, hold = "timeout", "", 0
    # a law that answers faults itself (lost frames, delays: relaynav.servo.safety) is given
    # the time of the frame its features came from, and decides itself when they are lost
    timed = hasattr(controller, "command_measured")
    # a law that uses where the robot says its camera is (RobotObservingLaw: the plane's
    # metric distance from the camera's own displacement) is told it before each command
    observing = hasattr(controller, "observe_robot")
    stopping, stop_t0, last_twist = None, None, np.zeros(6)
    while True:
        T = robot.T_world_cam()
        c0 = time.perf_counter()
        if stopping is None:
            frame = render() if render is not None else None
            c1 = time.perf_counter()
            s, valid = features.measure(T, frame, t_s=t)
            c2 = time.perf_counter()
            if observing:
                controller.observe_robot(t, T)
            n_valid = int(valid.sum())
            stop = None
            if n_valid < config.min_features and not timed:
                stop = ("features_lost", f"{n_valid} features left (< {config.min_features}) at t = {t:.2f} s")
            else:
                try:
                    if timed:
                        meas = getattr(features, "last_measurement", None)
                        out = controller.command_measured(t, s, valid, t if meas is None else meas.t_measured_s)
                    else:
                        out = controller.command(t, s, valid)
                except SafeStopRequest as exc:
                    stop = (exc.status, f"{exc} at t = {t:.2f} s")
                except RelaynavError as exc:
                    stop = ("control_failed", f"control law failed at t = {t:.2f} s: {exc}")
        else:
            frame, stop = None, None
            c1 = c2 = time.perf_counter()
            s = np.full_like(np.asarray(recs["s"][-1], dtype=float), np.nan)
            valid = np.zeros(len(s), dtype=bool)
        if stop is not None and config.safety is not None:
            stopping, stop_t0 = stop, t
        if stopping is not None:
            # the safe stop: the last command decelerated within the limits, no new feedback
            out = ControlOutput(decelerate(last_twist, config.safety, config.dt_s),
                                np.full_like(np.asarray(s, dtype=float), np.nan), np.nan, np.nan, False)
        elif stop is not None:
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
        if stopping is not None and not np.any(out.twist_cam):
            status, message = stopping
            message += f"; stopped in {t - stop_t0:.2f} s"
            break
        if stop is not None and stopping is None:
            status, message = stop
            break
        if stopping is None:
            if t >= plan_end_s and out.goal_error_px < config.converge_px:
                hold += 1
                if hold >= config.converge_steps:
                    status, message = "converged", f"mean error to goal {out.goal_error_px:.3f} px at t = {t:.2f} s"
                    break
            elif not (timed and np.isnan(out.goal_error_px)):
                # (a step without a measurement neither counts towards convergence nor resets it)
                hold = 0
            if not np.all(np.isfinite(out.twist_cam)):
                status, message = "diverged", f"non-finite command at t = {t:.2f} s"
                break
            if start_dist is not None:
                dist = np.linalg.norm(T[:3, 3] - T_world_goal[:3, 3])
                if dist > config.diverge_factor * start_dist + 0.5:
                    stop = ("diverged", f"camera {dist:.2f} m from the goal at t = {t:.2f} s")
                    if config.safety is None:
                        status, message = stop
                        break
                    stopping, stop_t0 = stop, t
        if stopping is None and t + config.dt_s > config.max_time_s + 1e-9:
            status, message = "timeout", f"not converged after {config.max_time_s:.1f} s (error {out.goal_error_px:.2f} px)"
            break
        c4 = time.perf_counter()
        moved = robot.apply_camera_twist(out.twist_cam, config.dt_s)
        qd = getattr(moved, "qdot_rad_s", None)
        recs["qd"].append(None if qd is None or len(qd) == 0 else np.array(qd, dtype=float))
        last_twist = np.asarray(out.twist_cam, dtype=float)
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
                       tracking_error_px=np.array(recs["te"]), goal_error_px=np.array(recs["ge"]), cost_s=cost,
                       qdot_rad_s=_joint_velocities(recs["qd"], len(recs["t"])),
                       stop_s=None if stopping is None else round(t - stop_t0, 9))
