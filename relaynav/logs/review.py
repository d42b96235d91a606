"""Review a run log: summary, metrics recomputed from the log alone, plots.

``relaynav review`` is a thin layer over :func:`review_log`, :func:`review_to_dict`,
:func:`format_review` and :func:`relaynav.logs.plots.write_review_plots`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from relaynav.errors import InputError
from relaynav.logs.reader import RunLog, read_run_log
from relaynav.metrics import RunMetrics

__all__ = ["TURN_STATUS", "RunReview", "calibrating_turn", "review_log", "review_to_dict", "format_review"]

#: the status of the steps of a calibrating turn logged before a relay run's servo
#: (:mod:`relaynav.tasks.relay_calibration`): the log's first steps
TURN_STATUS = "calibrating_turn"


@dataclass(frozen=True, eq=False)
class RunReview:
    """A log read back with its metrics recomputed (None, with the reason, if impossible)."""

    log: RunLog
    metrics: RunMetrics | None
    metrics_error: str | None


def review_log(path) -> RunReview:
    """Read ``path`` (recovering a truncated file) and recompute the run's metrics.

    Raises :class:`relaynav.errors.LogError` if the file is not a readable relaynav log.
    """
    log = read_run_log(path)
    try:
        return RunReview(log, log.compute_metrics(), None)
    except InputError as exc:
        return RunReview(log, None, str(exc))


def calibrating_turn(log: RunLog) -> dict | None:
    """The calibrating turn a run made before its servo, from the log alone (its steps are
    the first ones, of status :data:`TURN_STATUS`); None for a run without one.

    Returns ``steps`` and ``servo_steps``; ``t_start_s``, ``t_end_s`` (the servo's first
    step, where the turn ended; the last step if the run ended in the turn); ``run_time_s``;
    ``path_length_m`` of the turn (to where it ended) and ``run_path_length_m`` of the whole
    run; ``max_centre_offset_m`` and ``max_rotation_deg`` of the camera from its start
    during the turn; ``tracked_points`` (the log's first features, those the turn measured:
    the servo's own come after them).
    """
    turning = np.array([st == TURN_STATUS for st in log.step_status], dtype=bool)
    if not turning.any():
        return None
    k = int(np.argmin(turning)) if not turning.all() else len(turning)   # the turn's steps: the first k
    end = min(k, log.steps - 1)
    c = log.T_world_cam[:, :3, 3]
    R = log.T_world_cam[:, :3, :3]
    cos = (np.einsum("ij,kij->k", R[0], R[: end + 1]) - 1.0) / 2.0      # trace(R0^T Rk)
    measured = np.flatnonzero(np.isfinite(log.s_px[:k]).all(axis=-1).any(axis=0))
    return {"steps": k, "servo_steps": int(log.steps - k), "t_start_s": float(log.t_s[0]),
            "t_end_s": float(log.t_s[end]), "run_time_s": float(log.t_s[-1] - log.t_s[0]),
            "path_length_m": float(np.linalg.norm(np.diff(c[: end + 1], axis=0), axis=1).sum()),
            "run_path_length_m": float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum()),
            "max_centre_offset_m": float(np.linalg.norm(c[: end + 1] - c[0], axis=1).max()),
            "max_rotation_deg": float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max()),
            "tracked_points": int(measured[-1]) + 1 if len(measured) else 0}


def _turn_text(turn: dict) -> str:
    p = turn["tracked_points"]
    return (f"  turn        a calibrating turn first: t {turn['t_start_s']:.2f}-{turn['t_end_s']:.2f} s, "
            f"{turn['steps']} steps, its {p} tracked points the features 0-{p - 1} (no goal position); camera "
            f"centre within {1e3 * turn['max_centre_offset_m']:.2g} mm of its start, turned up to "
            f"{turn['max_rotation_deg']:.1f} deg; of the run's {turn['run_time_s']:.2f} s and "
            f"{turn['run_path_length_m']:.4g} m, the turn's {turn['t_end_s'] - turn['t_start_s']:.2f} s and "
            f"{turn['path_length_m']:.3g} m; then the servo from t {turn['t_end_s']:.2f} s "
            f"({turn['servo_steps']} steps)")


def _json_safe(obj):
    """Replace NaN and infinities (not JSON) by None, recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def review_to_dict(review: RunReview) -> dict:
    """JSON-ready summary; ``metrics`` equals ``RunMetrics.to_dict()`` (or None)."""
    log = review.log
    return _json_safe({
        "path": str(log.path),
        "status": log.status,
        "finished": log.finished,
        "detail": log.detail,
        "recovered": log.recovered,
        "recovery_message": log.recovery_message,
        "duration_s": log.duration_s,
        "format_version": log.run_info.get("format_version"),
        "start_unix_ns": log.run_info.get("start_unix_ns"),
        "steps": log.steps,
        "message_count": log.message_count,
        "topics": [{"topic": t.topic, "schema": t.schema_name, "encoding": t.message_encoding,
                    "count": t.count} for t in log.topics],
        "run": {"controller": log.controller, "features": log.features, "robot": log.robot,
                "width": log.width, "height": log.height, "n_features": int(len(log.s_goal_px)),
                "has_plan": log.planned_T_world_cam is not None},
        "config": log.config,
        "plan": log.plan_info,
        "calibration": log.calibration,
        "turn": calibrating_turn(log),
        "versions": log.versions,
        "metrics": None if review.metrics is None else review.metrics.to_dict(),
        "metrics_error": review.metrics_error,
        "logged_metrics": log.logged_metrics,
    })


def _fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, (dict, list)):
        return json.dumps(value)
    return str(value)


def _k_text(k_px, std_px=None) -> str:
    """``(fx, fy, cx, cy) px`` to 0.1 px, with each one's standard deviation when known."""
    if k_px is None:
        return "-"
    if std_px is None:
        return "(" + ", ".join(f"{v:.1f}" for v in k_px) + ")"
    return "(" + ", ".join(f"{v:.1f} ± {s:.2f}" for v, s in zip(k_px, std_px)) + ")"


def _time_base(log: RunLog) -> str:
    """What the messages' times mean in this log, in words."""
    start = log.run_info.get("start_unix_ns")
    if start is None:   # log format 1
        return "simulated time from 0 (an older log: Foxglove shows it on 1970-01-01)"
    import datetime

    when = datetime.datetime.fromtimestamp(int(start) / 1e9, datetime.timezone.utc)
    return f"wall clock: the run started {when:%Y-%m-%d %H:%M:%S.%f} UTC, plus the simulated time"


def format_review(review: RunReview) -> str:
    """Human-readable summary of a reviewed log."""
    log = review.log
    state = "finished" if log.finished else "did not finish"
    lines = [f"run log {log.path}",
             f"  status      {log.status} ({state})" + (f": {log.detail}" if log.detail else ""),
             f"  log         {log.recovery_message}",
             f"  run         controller {log.controller}, features {log.features}, "
             f"robot {log.robot or 'none (free camera)'}, camera {log.width}x{log.height}, "
             f"{len(log.s_goal_px)} features, plan {'yes' if log.planned_T_world_cam is not None else 'no'}",
             f"  duration    {log.duration_s:.3f} s, {log.steps} steps, "
             f"{log.message_count} messages",
             f"  times       {_time_base(log)}"]
    turn = calibrating_turn(log)
    if turn is not None:
        lines.append(_turn_text(turn))
    lines.append("  topics")
    width = max((len(t.topic) for t in log.topics), default=10)
    swidth = max((len(t.schema_name) for t in log.topics), default=10)
    for t in log.topics:
        lines.append(f"    {t.topic:<{width}}  {t.schema_name:<{swidth}}  {t.count:>7}")
    lines.append("  configuration")
    if not log.config:
        lines.append("    (none)")
    for key, value in log.config.items():
        lines.append(f"    {key}: {_fmt(value)}")
    if log.plan_info:
        lines.append("  plan        " + ", ".join(f"{k} {_fmt(v)}" for k, v in log.plan_info.items()))
    if log.calibration:
        cal = log.calibration
        lines.append(f"  calibration {cal.get('mode')} on the way: {cal.get('n_replans')} replan(s), "
                     f"K used last {_k_text(cal.get('K_final_px'), cal.get('K_final_std_px'))} "
                     f"(given {_k_text(cal.get('K_user_px'))}); {cal.get('note', '')}")
        # each stage of K: when it changed (or was kept) and why
        for e in cal.get("events") or ():
            t = e.get("t_s")
            lines.append(f"    t {'-' if t is None else f'{t:6.2f}'} s  {e.get('event', '?'):<14} "
                         f"K {_k_text(e.get('K_px'), e.get('std_px'))}"
                         f"{'  REPLANNED' if e.get('replanned') else ''}: {e.get('reason', '')}")
    lines.append("  versions    " + ", ".join(f"{k} {v}" for k, v in log.versions.items()))
    if review.metrics is None:
        lines.append(f"  metrics     unavailable: {review.metrics_error}")
    else:
        lines.append("  metrics (recomputed from the log)")
        from relaynav.logs.plots import has_plan

        planned = has_plan(log)
        for key, value in review.metrics.to_dict().items():
            if key == "max_tracking_error_px" and not planned:
                # without a plan the reference is the goal: that is the error to the goal
                lines.append(f"    {key:<32}- (no planned trajectory)")
                continue
            lines.append(f"    {key:<32}{_fmt(value)}")
    return "\n".join(lines)
