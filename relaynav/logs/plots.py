"""Figures of a run, laid out like Mezouar & Chaumette (IJRR 2003), figures 6-9 and 19-21.

(a) planned image trajectories, (b) followed image trajectories, (c) camera path in 3D,
(d) error to the goal per image coordinate, (e) tracking error, (f) camera velocity;
and the joint positions normalized to [-1, 1] (figures 19-21) for a robot run. Velocities
are drawn in cm/s and deg/s, as in the paper. Matplotlib with the Agg backend only.

A relay run's planned trajectories are drawn one colour per segment (the points of the
pair of images that segment tracks); planned positions outside the image are marked;
the 3D path shows camera frames (optical axis in blue) on equal axes; the tracking error
is drawn only for a run with a plan (a classical controller regulates to the goal: its
error is panel (d)).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from relaynav.errors import LogError
from relaynav.logs.reader import RunLog

__all__ = ["write_review_plots", "PLOT_FILES"]

C_PLANNED, C_CURRENT, C_GOAL = "#1a73ff", "#00a000", "#e02020"
C_U, C_V = "tab:blue", "tab:orange"
C_OUTSIDE = "black"
#: Segment colours of a relay plan (no red: the goal's colour; no green: the executed path's).
C_SEGMENTS = ("#1a73ff", "#ff8c00", "#9b30ff", "#00a5a5", "#c71585", "#8b5a2b", "#708090")

PLOT_FILES = {
    "overview": "overview.png",
    "planned": "planned_image_trajectories.png",
    "followed": "followed_image_trajectories.png",
    "path3d": "camera_path_3d.png",
    "goal_error": "goal_error.png",
    "tracking_error": "tracking_error.png",
    "velocity": "camera_velocity.png",
    "joints": "joints_normalized.png",
    "sources": "feature_sources.png",
}


def _planned_image_trajectory(log: RunLog):
    """(t (p,), s (p, n, 2)) of the planned image trajectory, or None if there is none."""
    if log.planned_s_star_px is not None and np.isfinite(log.planned_s_star_px).any():
        s = log.planned_s_star_px
        t = log.planned_t_s if log.planned_t_s is not None else np.arange(len(s), dtype=float)
        return t, s
    s = log.s_star_px
    if log.steps and np.isfinite(s).any():
        same_as_goal = np.allclose(s, log.s_goal_px[None], equal_nan=True)
        if not same_as_goal:
            return log.t_s, s
    return None


def has_plan(log: RunLog) -> bool:
    """Whether the run tracked a planned trajectory (else its reference was the goal)."""
    return _planned_image_trajectory(log) is not None


def point_segments(log: RunLog, t: np.ndarray, s: np.ndarray) -> np.ndarray | None:
    """(n,) 0-based relay segment of each planned point (by the middle of the time its
    planned position is defined), or None for a run without relays."""
    ho = handover_times_s(log)
    if not ho:
        return None
    fin = np.isfinite(s[..., 0])
    mid = np.array([np.median(t[fin[:, i]]) if fin[:, i].any() else np.nan for i in range(s.shape[1])])
    seg = np.searchsorted(np.asarray(ho), mid, side="right")
    return np.where(np.isfinite(mid), seg, -1)


def outside_image(log: RunLog, s: np.ndarray) -> np.ndarray:
    """Mask of the positions of ``s`` (..., 2) outside the image (NaN ones excluded)."""
    u, v = s[..., 0], s[..., 1]
    with np.errstate(invalid="ignore"):
        return np.isfinite(u) & ((u < -0.5) | (u > log.width - 0.5) | (v < -0.5) | (v > log.height - 0.5))


def _draw_image_frame(ax, log: RunLog, title: str) -> None:
    W, H = log.width, log.height
    ax.plot([-0.5, W - 0.5, W - 0.5, -0.5, -0.5], [-0.5, -0.5, H - 0.5, H - 0.5, -0.5],
            color="0.3", lw=1.0, label="image border")
    ax.set_aspect("equal", adjustable="datalim")
    ax.invert_yaxis()
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.set_title(title)
    ax.grid(alpha=0.3)


def _draw_trajectories(ax, s: np.ndarray, color, label: str, segments: np.ndarray | None = None) -> None:
    """Trajectories of ``s`` (m, n, 2); with ``segments`` (n,), one colour per relay segment."""
    colors = ([color] * s.shape[1] if segments is None else
              [C_SEGMENTS[k % len(C_SEGMENTS)] if k >= 0 else "0.5" for k in segments])
    labelled = set()
    for i in range(s.shape[1]):
        key = None if segments is None else int(segments[i])
        name = label if segments is None else f"{label}: segment {key + 1} (I{key} to I{key + 1})"
        ax.plot(s[:, i, 0], s[:, i, 1], color=colors[i], lw=1.0,
                label=name if key not in labelled else None)
        labelled.add(key)
    first = np.array([s[np.isfinite(s[:, i, 0]), i][0] if np.isfinite(s[:, i, 0]).any()
                      else [np.nan, np.nan] for i in range(s.shape[1])])
    ax.scatter(first[:, 0], first[:, 1], marker="o", facecolors="none", edgecolors=colors, s=25,
               label=f"{label}: start")


def _draw_goal_points(ax, log: RunLog) -> None:
    g = log.s_goal_px
    ax.plot(g[:, 0], g[:, 1], "x", color=C_GOAL, ms=7, mew=1.5, label="goal points")


def panel_planned(ax, log: RunLog) -> None:
    plan = _planned_image_trajectory(log)
    if plan is None:
        _draw_image_frame(ax, log, f"(a) no planned trajectory ({log.controller}): goal only")
    else:
        t, sp = plan
        _draw_trajectories(ax, sp, C_PLANNED, "planned", point_segments(log, t, sp))
        out = outside_image(log, sp)
        if out.any():
            n_points = int(out.any(axis=0).sum())
            ax.plot(sp[..., 0][out], sp[..., 1][out], ".", color=C_OUTSIDE, ms=2.5,
                    label=f"planned outside the image ({n_points} point{'s' if n_points > 1 else ''})")
        _draw_image_frame(ax, log, "(a) planned image trajectories")
    _draw_goal_points(ax, log)
    ax.legend(fontsize=7, loc="best")


def panel_followed(ax, log: RunLog) -> None:
    if log.steps:
        plan = _planned_image_trajectory(log)
        segments = None
        if plan is not None and plan[1].shape[1] == log.s_px.shape[1]:
            segments = point_segments(log, *plan)
        _draw_trajectories(ax, log.s_px, C_CURRENT, "followed", segments)
    _draw_image_frame(ax, log, "(b) followed image trajectories")
    _draw_goal_points(ax, log)
    ax.legend(fontsize=7, loc="best")


def handover_times_s(log: RunLog) -> list[float]:
    """Interior relay times of a relay run (from the plan summary), else []."""
    info = log.plan_info if isinstance(log.plan_info, dict) else {}
    times = info.get("segment_times_s") or []
    try:
        return [float(t) for t in times[1:-1]]
    except (TypeError, ValueError):
        return []


def _mark_handovers(ax, log: RunLog) -> None:
    for k, t in enumerate(handover_times_s(log)):
        ax.axvline(t, color="0.4", ls=":", lw=1.2, label="hand-over" if k == 0 else None)


def fault_intervals_s(log: RunLog) -> dict[str, list[tuple[float, float]]]:
    """Time intervals of a faulty run's ``/faults`` records: ``occluded`` (the occluder in
    place), ``frame_lost`` (each lost frame, one period wide); {} for a run without faults."""
    if not log.faults:
        return {}
    t = log.fault_t_s
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.04
    out = {}
    for key, name in (("occluder_in_place", "occluded"), ("frame_lost", "frame_lost")):
        on = np.array([bool(f.get(key)) for f in log.faults])
        spans, k = [], 0
        while k < len(on):
            if on[k]:
                j = k
                while j + 1 < len(on) and on[j + 1]:
                    j += 1
                spans.append((float(t[k]), float(t[j] + dt)))
                k = j + 1
            else:
                k += 1
        out[name] = spans
    return out


def replan_times_s(log: RunLog) -> list[float]:
    """Times of the replans of a self-calibration on the way (a new K), else []."""
    cal = getattr(log, "calibration", None) or {}
    try:
        return [float(e["t_s"]) for e in cal.get("events") or () if e.get("replanned")]
    except (KeyError, TypeError, ValueError):
        return []


def _mark_replans(ax, log: RunLog) -> None:
    for k, t in enumerate(replan_times_s(log)):
        ax.axvline(t, color="tab:purple", ls="--", lw=1.2, label="replanned with a new K" if k == 0 else None)


def _mark_faults(ax, log: RunLog) -> None:
    """Shade the times of the faults (occluder in place, lost frames) and name the run's faults."""
    spans = fault_intervals_s(log)
    for name, color, alpha in (("occluded", "tab:orange", 0.15), ("frame_lost", "tab:red", 0.25)):
        for k, (a, b) in enumerate(spans.get(name, ())):
            ax.axvspan(a, b, color=color, alpha=alpha, lw=0,
                       label=("occluder in place" if name == "occluded" else "frame lost") if k == 0 else None)
    spec = log.fault_spec or {}
    named = [f"{k}={v}" for k, v in spec.items() if v and k not in ("seed", "occlusion_stays")]
    if named:
        ax.text(0.99, 0.01, "faults: " + ", ".join(named), transform=ax.transAxes, ha="right", va="bottom",
                fontsize=7, color="0.3")


def panel_path3d(ax, log: RunLog) -> None:
    pts = []
    if log.planned_T_world_cam is not None:
        c = log.planned_T_world_cam[:, :3, 3]
        ax.plot(c[:, 0], c[:, 1], c[:, 2], "--", color=C_PLANNED, lw=1.5, label="planned")
        pts.append(c)
    if log.steps:
        c = log.T_world_cam[:, :3, 3]
        ax.plot(c[:, 0], c[:, 1], c[:, 2], color=C_CURRENT, lw=1.5, label="executed")
        ax.scatter(*c[0], color=C_CURRENT, marker="o", s=30, label="start")
        pts.append(c)
    ho = handover_times_s(log)
    if ho and log.planned_T_world_cam is not None and log.planned_t_s is not None:
        c = log.planned_T_world_cam[:, :3, 3]
        r = np.array([[np.interp(t, log.planned_t_s, c[:, k]) for k in range(3)] for t in ho])
        ax.scatter(r[:, 0], r[:, 1], r[:, 2], color="tab:purple", marker="s", s=30, label="relay poses")
    g = log.T_world_goal[:3, 3]
    ax.scatter(*g, color=C_GOAL, marker="*", s=80, label="goal")
    pts.append(g[None])
    allp = np.vstack(pts)
    allp = allp[np.isfinite(allp).all(axis=1)]
    centre = (allp.max(0) + allp.min(0)) / 2
    half = max(float((allp.max(0) - allp.min(0)).max()) / 2, 1e-3) * 1.1
    frames = [log.T_world_goal]
    if log.steps:
        frames += [log.T_world_cam[k] for k in np.linspace(0, log.steps - 1, 6).round().astype(int)]
    _draw_camera_frames(ax, frames, 0.25 * half)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))  # equal axes: a straight line and its angles look as they are
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title("(c) camera trajectory (world)")
    ax.legend(fontsize=7, loc="upper left")


def _draw_camera_frames(ax, frames, length: float) -> None:
    """Axes of camera frames (x red, y green, z = optical axis blue), ``length`` m long."""
    labelled = False
    for T in frames:
        if not np.all(np.isfinite(T)):
            continue
        o = T[:3, 3]
        for k, color in enumerate(("tab:red", "tab:green", "tab:blue")):
            e = o + length * T[:3, k]
            ax.plot([o[0], e[0]], [o[1], e[1]], [o[2], e[2]], color=color, lw=1.0,
                    label="camera frames (x, y, optical axis)" if (k == 2 and not labelled) else None)
        labelled = True


def feature_sources(log: RunLog) -> tuple[np.ndarray, np.ndarray, list[str]] | None:
    """Which images feed the servo when, on an optimal relay path: ``(t_s (p,), n (p, r),
    labels (r,))``, the features of weight >= 1/2 that each source image (the start, the
    relays, the goal) gives the planned view at time t (spec section 8's coverage, from the
    plan summary); None for a run without feature sources."""
    info = log.plan_info if isinstance(log.plan_info, dict) else {}
    samples = info.get("coverage") or []
    try:
        t = np.array([float(c["t"]) for c in samples])
        per = [dict((int(r), int(n)) for r, n in c["sources"]) for c in samples]
    except (KeyError, TypeError, ValueError):
        return None
    if len(t) < 2 or not per:
        return None
    ids = sorted(set().union(*per))
    n = np.array([[p.get(r, 0) for r in ids] for p in per], dtype=float)
    last = ids[-1]
    labels = ["start image" if r == 0 else "goal image" if r == last else f"relay image {r}" for r in ids]
    if log.planned_t_s is not None and len(log.planned_t_s):
        # normalized plan time to seconds (a plan may start after the run's start: a relay
        # run's after its calibrating turn)
        t0 = float(log.planned_t_s[0])
        t = t0 + t * (float(log.planned_t_s[-1]) - t0)
    return t, n, labels


def panel_sources(ax, log: RunLog) -> None:
    """Stacked features per source image along the plan (:func:`feature_sources`)."""
    src = feature_sources(log)
    if src is None:
        return _empty(ax, "feature sources")
    t, n, labels = src
    colors = [C_SEGMENTS[k % len(C_SEGMENTS)] for k in range(len(labels))]
    ax.stackplot(t, n.T, labels=labels, colors=colors, alpha=0.8)
    ax.set_xlabel("time (s)" if log.planned_t_s is not None else "plan time (normalized)")
    ax.set_ylabel("usable features (weight >= 1/2)")
    ax.set_title("feature sources along the planned path")
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)


def _coords_vs_time(ax, t, d, title, ylabel) -> None:
    n = d.shape[1]
    for i in range(n):
        ax.plot(t, d[:, i, 0], color=C_U, lw=0.8, label="u" if i == 0 else None)
        ax.plot(t, d[:, i, 1], color=C_V, lw=0.8, label="v" if i == 0 else None)
    ax.axhline(0.0, color="0.4", lw=0.6)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)


def _empty(ax, title: str) -> None:
    ax.set_title(title)
    ax.text(0.5, 0.5, "no step recovered", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("time (s)")


def panel_goal_error(ax, log: RunLog) -> None:
    title = "(d) error to the goal per image coordinate"
    if not log.steps:
        return _empty(ax, title)
    _coords_vs_time(ax, log.t_s, log.s_px - log.s_goal_px[None], title,
                    "s(t) - s* (px)")
    _mark_handovers(ax, log)
    _mark_faults(ax, log)
    _mark_replans(ax, log)
    ax.legend(fontsize=7, title_fontsize=7, title="coordinate", loc="best")


def panel_tracking_error(ax, log: RunLog) -> None:
    title = "(e) tracking error s(t) - s*(t)"
    if not log.steps:
        return _empty(ax, title)
    if not has_plan(log):
        ax.set_title(title)
        ax.text(0.5, 0.5, f"no planned trajectory (controller {log.controller}):\n"
                "the reference is the goal, see the error to the goal",
                ha="center", va="center", transform=ax.transAxes)
        ax.set_xlabel("time (s)")
        return
    d = log.s_px - log.s_star_px
    if not np.isfinite(d).any():
        return _empty(ax, title + ": no planned positions")
    _coords_vs_time(ax, log.t_s, d, title, "s(t) - s*(t) (px)")
    norm = np.linalg.norm(d, axis=-1)
    with np.errstate(invalid="ignore"):
        mean = np.nanmean(np.where(np.isfinite(norm), norm, np.nan), axis=1)
    ax.plot(log.t_s, mean, color="k", lw=1.8, label="mean |s - s*|")
    _mark_handovers(ax, log)
    _mark_faults(ax, log)
    _mark_replans(ax, log)
    ax.legend(fontsize=7, loc="best")


def panel_velocity(ax, log: RunLog, ax_w=None) -> None:
    """Camera velocity: v in cm/s and w in deg/s (on one axis, or two if ax_w is given)."""
    title = "(f) camera velocity (camera frame)"
    if not log.steps:
        return _empty(ax, title)
    v_cm = log.v_cam * 100.0
    w_deg = np.degrees(log.w_cam)
    styles = ("tab:red", "tab:green", "tab:blue")
    target_w = ax if ax_w is None else ax_w
    for i, axis in enumerate("xyz"):
        ax.plot(log.t_s, v_cm[:, i], color=styles[i], lw=1.2, label=f"v{axis} (cm/s)")
        target_w.plot(log.t_s, w_deg[:, i], color=styles[i], lw=1.2,
                      ls="--" if ax_w is None else "-", label=f"w{axis} (deg/s)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    _mark_handovers(ax, log)
    if ax_w is None:
        ax.set_ylabel("v (cm/s), w (deg/s)")
        ax.set_xlabel("time (s)")
        ax.legend(fontsize=7, ncol=2, loc="best")
    else:
        ax.set_ylabel("translational v (cm/s)")
        ax.legend(fontsize=7, loc="best")
        ax_w.set_ylabel("rotational w (deg/s)")
        ax_w.set_xlabel("time (s)")
        ax_w.grid(alpha=0.3)
        ax_w.legend(fontsize=7, loc="best")


def panel_joints(ax, log: RunLog) -> None:
    q = log.q_norm
    names = log.joint_names or [f"q{i + 1}" for i in range(q.shape[1])]
    for i in range(q.shape[1]):
        ax.plot(log.t_s, q[:, i], lw=1.2, label=names[i] if i < len(names) else f"q{i + 1}")
    for lim in (-1.0, 1.0):
        ax.axhline(lim, color="k", ls="--", lw=0.8)
    ax.set_ylim(-1.1, 1.1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("normalized joint position (limits at ±1)")
    ax.set_title("joint positions normalized to [-1, 1]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="best")


def write_review_plots(log: RunLog, out_dir, *, dpi: int = 110) -> list[Path]:
    """Write the PNG figures of a run into ``out_dir`` (created); returns their paths.

    Files: see :data:`PLOT_FILES` (``joints_normalized.png`` only for a robot run,
    ``feature_sources.png`` only for a run with feature sources: the optimal relay path).
    """
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"cannot create the plot directory {out}: {exc.strerror or exc}") from exc
    written: list[Path] = []
    suptitle = (f"{log.path.name}: controller {log.controller}, features {log.features}, "
                f"status {log.status}" + (" (recovered log)" if log.recovered else ""))

    def save(fig, key):
        path = out / PLOT_FILES[key]
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        written.append(path)

    # Overview: the 2 x 3 layout of figures 6-9.
    fig = plt.figure(figsize=(16, 9.5), layout="constrained")
    axes = [fig.add_subplot(2, 3, 1), fig.add_subplot(2, 3, 2),
            fig.add_subplot(2, 3, 3, projection="3d"), fig.add_subplot(2, 3, 4),
            fig.add_subplot(2, 3, 5), fig.add_subplot(2, 3, 6)]
    for panel, ax in zip((panel_planned, panel_followed, panel_path3d, panel_goal_error,
                          panel_tracking_error, panel_velocity), axes):
        panel(ax, log)
    fig.suptitle(suptitle)
    save(fig, "overview")

    for key, panel in (("planned", panel_planned), ("followed", panel_followed),
                       ("goal_error", panel_goal_error),
                       ("tracking_error", panel_tracking_error)):
        fig, ax = plt.subplots(figsize=(7, 5.5), layout="constrained")
        panel(ax, log)
        fig.suptitle(suptitle, fontsize=9)
        save(fig, key)

    fig = plt.figure(figsize=(7, 6.5), layout="constrained")
    panel_path3d(fig.add_subplot(projection="3d"), log)
    fig.suptitle(suptitle, fontsize=9)
    save(fig, "path3d")

    fig, (ax_v, ax_w) = plt.subplots(2, 1, figsize=(7, 6.5), sharex=True, layout="constrained")
    panel_velocity(ax_v, log, ax_w=ax_w)
    fig.suptitle(suptitle, fontsize=9)
    save(fig, "velocity")

    if log.q_norm is not None and log.steps:
        fig, ax = plt.subplots(figsize=(7, 5), layout="constrained")
        panel_joints(ax, log)
        fig.suptitle(suptitle, fontsize=9)
        save(fig, "joints")

    if feature_sources(log) is not None:
        fig, ax = plt.subplots(figsize=(7, 4.5), layout="constrained")
        panel_sources(ax, log)
        fig.suptitle(suptitle, fontsize=9)
        save(fig, "sources")
    return written
