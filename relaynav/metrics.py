"""Summary metrics of one servo run, computed from its per-step arrays (pure numpy).

The same function serves ``relaynav run --json`` (arrays held in memory) and
``relaynav review`` (arrays read back from the run's MCAP log), so a log reproduces the
numbers of the run that wrote it.

Conventions: poses and camera centres in the world frame, metres; pixel coordinates in
the OpenCV convention (centre of the top-left pixel at (0, 0)), so the image covers
``[-0.5, W - 0.5] x [-0.5, H - 0.5]``; lost features are NaN.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from relaynav.errors import InputError

__all__ = ["RunMetrics", "TruthErrors", "check_array", "compute_run_metrics", "truth_errors"]


#: the metrics against the simulator's truth (absent from ``to_dict`` when unknown)
TRUTH_FIELDS = ("measurement_error_median_px", "measurement_error_max_px", "true_tracking_error_median_px",
                "true_tracking_error_max_px")


@dataclass(frozen=True)
class RunMetrics:
    """Metrics of one run; undefined values (no valid feature, no joints...) are None.

    Attributes
    ----------
    status : str
        Final controller status ("converged", "diverged", "error", ...).
    iterations : int
        Number of control steps recorded (m).
    sim_time_s : float
        Simulated time from the first to the last step.
    final_error_px : float or None
        Mean distance of the final feature positions to their goal positions.
    max_tracking_error_px : float or None
        Max over steps of the mean distance of the features to their planned positions.
    final_position_error_m, final_rotation_error_deg : float
        Distance and rotation angle between the final camera pose and the goal pose.
    path_length_m : float
        Length of the polyline of camera centres.
    straight_line_deviation : float or None
        Max distance of the camera centre from the start-goal chord (segment), divided
        by the chord length (None if start and goal centres are closer than ``MIN_CHORD_M``).
    min_border_margin_px : float or None
        Min over steps and valid features of the distance to the image border
        (negative when a feature is outside the image).
    min_joint_margin : float or None
        Min over steps and joints of ``1 - |q_norm|`` (None for a free camera).
    controller, features : str
        Names of the control law and of the feature type.
    measurement_error_median_px, measurement_error_max_px : float or None
        In simulation: measured against the true image positions of the features (from the
        rendered geometry and the true poses); None when unknown.
    true_tracking_error_median_px, true_tracking_error_max_px : float or None
        In simulation: the true image positions against the planned ones.
    """

    status: str
    iterations: int
    sim_time_s: float
    final_error_px: float | None
    max_tracking_error_px: float | None
    final_position_error_m: float
    final_rotation_error_deg: float
    path_length_m: float
    straight_line_deviation: float | None
    min_border_margin_px: float | None
    min_joint_margin: float | None
    controller: str
    features: str
    measurement_error_median_px: float | None = None
    measurement_error_max_px: float | None = None
    true_tracking_error_median_px: float | None = None
    true_tracking_error_max_px: float | None = None

    def to_dict(self) -> dict:
        """JSON-ready dict (the ``relaynav run --json`` object); NaN never appears. The
        errors against the truth appear only where it is known (simulated runs)."""
        d = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}
        for k in TRUTH_FIELDS:
            if d[k] is None:
                del d[k]
        return d


#: a start-goal chord shorter than this (m) has no meaningful straight line: the deviation
#: from it is then undefined (None), not a ratio of sub-millimetre noise.
MIN_CHORD_M = 1e-4


def _finite_or_none(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def check_array(name: str, a, shape: tuple) -> np.ndarray:
    """float64 array of the given shape (-1 = any length), or InputError naming ``name``."""
    a = np.asarray(a, dtype=float)
    if a.ndim != len(shape) or any(s not in (-1, d) for s, d in zip(shape, a.shape)):
        want = "(" + ", ".join("any" if s == -1 else str(s) for s in shape) + ")"
        raise InputError(f"{name} must have shape {want}, got {a.shape}")
    return a


def _mean_distance(a_px: np.ndarray, b_px: np.ndarray) -> np.ndarray:
    """(..., n, 2) x (..., n, 2) -> (...) mean over the features valid in both, NaN if none."""
    d = np.linalg.norm(a_px - b_px, axis=-1)
    valid = np.isfinite(d)
    count = valid.sum(axis=-1)
    total = np.where(valid, d, 0.0).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _rotation_angle_deg(R_a_b: np.ndarray) -> float:
    cos = (np.trace(R_a_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def compute_run_metrics(
    t_s,
    c_world,
    R_world_cam,
    s_px,
    s_star_px,
    s_goal_px,
    T_world_goal,
    width_px: int,
    height_px: int,
    q_norm=None,
    *,
    status: str,
    controller: str,
    features: str,
) -> RunMetrics:
    """Metrics of a run from its per-step arrays (step 0 is the start pose).

    Parameters
    ----------
    t_s : array-like, shape (m,)
        Simulated time of each step, seconds.
    c_world : array-like, shape (m, 3)
        Camera centre in the world frame, metres.
    R_world_cam : array-like, shape (m, 3, 3)
        Camera orientation (optical frame) in the world frame.
    s_px : array-like, shape (m, n, 2)
        Current feature positions, pixels; NaN where a feature is lost.
    s_star_px : array-like, shape (m, n, 2)
        Planned feature positions at each step (NaN where there is none; a classical
        IBVS run passes the goal positions).
    s_goal_px : array-like, shape (n, 2)
        Goal feature positions, pixels.
    T_world_goal : array-like, shape (4, 4)
        Goal camera pose (NaN where it is unknown, e.g. a goal given as a foreign image:
        the pose errors and the straight-line deviation are then None).
    width_px, height_px : int
        Image size.
    q_norm : array-like, shape (m, k), optional
        Joint positions normalized to [-1, 1] by their limits; None for a free camera.
    status, controller, features : str
        Final status and the names of the control law and the feature type.

    Raises
    ------
    InputError
        If a shape is wrong or the run has no step.
    """
    t_s = check_array("t_s", t_s, (-1,))
    m = t_s.shape[0]
    if m == 0:
        raise InputError("cannot compute metrics of a run with no step (t_s is empty)")
    c_world = check_array("c_world", c_world, (m, 3))
    R_world_cam = check_array("R_world_cam", R_world_cam, (m, 3, 3))
    s_px = check_array("s_px", s_px, (m, -1, 2))
    n = s_px.shape[1]
    s_star_px = check_array("s_star_px", s_star_px, (m, n, 2))
    s_goal_px = check_array("s_goal_px", s_goal_px, (n, 2))
    T_world_goal = check_array("T_world_goal", T_world_goal, (4, 4))
    if int(width_px) <= 0 or int(height_px) <= 0:
        raise InputError(f"image size must be positive, got {width_px}x{height_px}")

    final_error = _mean_distance(s_px[-1], s_goal_px)
    tracking = _mean_distance(s_px, s_star_px)
    max_tracking = np.nanmax(tracking) if np.any(np.isfinite(tracking)) else np.nan

    c_goal = T_world_goal[:3, 3]
    final_position_error = float(np.linalg.norm(c_world[-1] - c_goal))
    final_rotation_error = _rotation_angle_deg(R_world_cam[-1].T @ T_world_goal[:3, :3])
    path_length = float(np.linalg.norm(np.diff(c_world, axis=0), axis=1).sum())

    chord = c_goal - c_world[0]
    chord_len = float(np.linalg.norm(chord))
    if chord_len > MIN_CHORD_M:
        lam = np.clip((c_world - c_world[0]) @ chord / chord_len**2, 0.0, 1.0)
        closest = c_world[0] + lam[:, None] * chord
        deviation = float(np.linalg.norm(c_world - closest, axis=1).max()) / chord_len
    else:
        deviation = np.nan

    u, v = s_px[..., 0], s_px[..., 1]
    margin = np.minimum.reduce([u + 0.5, v + 0.5, width_px - 0.5 - u, height_px - 0.5 - v])
    min_margin = np.nanmin(margin) if np.any(np.isfinite(margin)) else np.nan

    if q_norm is None:
        min_joint = None
    else:
        q_norm = check_array("q_norm", q_norm, (m, -1))
        jm = 1.0 - np.abs(q_norm)
        min_joint = _finite_or_none(np.nanmin(jm)) if np.any(np.isfinite(jm)) else None

    return RunMetrics(
        status=str(status),
        iterations=int(m),
        sim_time_s=float(t_s[-1] - t_s[0]),
        final_error_px=_finite_or_none(final_error),
        max_tracking_error_px=_finite_or_none(max_tracking),
        final_position_error_m=_finite_or_none(final_position_error),  # None: goal pose unknown
        final_rotation_error_deg=_finite_or_none(final_rotation_error),
        path_length_m=path_length,
        straight_line_deviation=_finite_or_none(deviation),
        min_border_margin_px=_finite_or_none(min_margin),
        min_joint_margin=min_joint,
        controller=str(controller),
        features=str(features),
    )


@dataclass(frozen=True)
class TruthErrors:
    """Errors against the truth over a run (px; None where nothing was measured).

    measurement : measured vs true position, over the measured features of every step.
    tracking : true position vs planned position, over every step's planned features.
    """

    measurement_median_px: float | None
    measurement_max_px: float | None
    tracking_median_px: float | None
    tracking_max_px: float | None


def truth_errors(s_px: np.ndarray, s_star_px: np.ndarray, s_true_px: np.ndarray) -> TruthErrors:
    """:class:`TruthErrors` of (m, n, 2) measured, planned and true positions (NaN: none)."""
    def stats(a, b):
        d = np.linalg.norm(a - b, axis=-1)
        d = d[np.isfinite(d)]
        return (float(np.median(d)), float(np.max(d))) if len(d) else (None, None)

    mm, mx = stats(s_px, s_true_px)
    tm, tx = stats(s_true_px, s_star_px)
    return TruthErrors(mm, mx, tm, tx)
