"""Review a run log: summary, metrics recomputed from the log alone, plots.

``relaynav review`` is a thin layer over :func:`review_log`, :func:`review_to_dict`,
:func:`format_review` and :func:`relaynav.logs.plots.write_review_plots`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from relaynav.errors import InputError
from relaynav.logs.reader import RunLog, read_run_log
from relaynav.metrics import RunMetrics

__all__ = ["RunReview", "review_log", "review_to_dict", "format_review"]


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
             f"  times       {_time_base(log)}",
             "  topics"]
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
