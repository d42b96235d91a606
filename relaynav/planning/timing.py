"""Timing laws ``q(t)`` on normalized time ``t in [0, 1]`` (spec section 3)."""

from __future__ import annotations

import numpy as np

from relaynav.errors import InputError

CRITERIA = ("energy", "acceleration")


def check_criterion(criterion: str) -> str:
    if criterion not in CRITERIA:
        raise InputError(f"unknown criterion {criterion!r}; expected one of {', '.join(CRITERIA)}")
    return criterion


def timing_q(t, criterion: str):
    """``q(t)``: ``t`` (minimum energy, PC1) or ``3t^2 - 2t^3`` (minimum acceleration, PC2)."""
    t = np.asarray(t, dtype=float)
    if criterion == "energy":
        return t
    return t * t * (3.0 - 2.0 * t)


def timing_dq(t, criterion: str):
    """``q'(t)``: 1 (PC1) or ``6t(1 - t)`` (PC2)."""
    t = np.asarray(t, dtype=float)
    if criterion == "energy":
        return np.ones_like(t)
    return 6.0 * t * (1.0 - t)


def timing_peak(criterion: str) -> float:
    """Peak of ``q'`` on [0, 1]: 1 for PC1, 1.5 for PC2 (spec section 3, Duration)."""
    return 1.0 if criterion == "energy" else 1.5


def check_normalized_time(t):
    """``(t1 (m,), scalar)``: normalized time(s) checked to lie in [0, 1] (1e-12 slack, clipped).

    Raises :class:`InputError` for a 2-D array, a non-finite value or a time outside [0, 1].
    """
    t_arr = np.asarray(t, dtype=float)
    if t_arr.ndim > 1:
        raise InputError(f"t must be a scalar or a 1-D array, got shape {t_arr.shape}")
    if not np.all(np.isfinite(t_arr)) or np.any(t_arr < -1e-12) or np.any(t_arr > 1 + 1e-12):
        raise InputError("t is normalized time and must lie in [0, 1]")
    return np.atleast_1d(np.clip(t_arr, 0.0, 1.0)), t_arr.ndim == 0


def exp_similar_to_skew(L: np.ndarray, s) -> np.ndarray:
    """``exp(s L)`` (m, 3, 3) for each scalar of ``s`` (m,), L (3, 3) similar to a skew matrix.

    ``L = P [w]_x P^-1`` (e.g. ``K log(R) K^-1``) satisfies ``L^3 = -θ^2 L`` with
    ``θ^2 = -tr(L^2) / 2``, so the exponential has Rodrigues' closed form
    ``I + sin(sθ)/θ L + (1 - cos(sθ))/θ^2 L^2``: O(1) per time, no eigen-decomposition.
    """
    L2 = L @ L
    theta2 = max(-0.5 * np.trace(L2), 0.0)
    theta = np.sqrt(theta2)
    s = np.asarray(s, dtype=float)
    if theta < 1e-8:
        c1, c2 = s, 0.5 * s * s
    else:
        c1 = np.sin(s * theta) / theta
        c2 = (1.0 - np.cos(s * theta)) / theta2
    return np.eye(3) + c1[:, None, None] * L + c2[:, None, None] * L2


def servo_reference(plan, t_s: float, duration_s: float):
    """The servo's reference at real time ``t_s`` for a plan of ``duration_s`` seconds.

    ``plan`` has ``points``, ``velocities`` (per unit normalized time) and ``depths``.
    Returns ``(s_star_px (n, 2), ds_star_dt_px_per_s (n, 2), depth (n,))``; after the
    plan's end the reference holds at the goal with zero velocity (spec section 5).
    """
    if not duration_s >= 0:
        raise InputError(f"duration_s must be non-negative, got {duration_s}")
    if duration_s == 0.0:
        # A plan without motion (start = goal): the reference holds at the goal.
        s = plan.points(1.0)
        return s, np.zeros_like(s), plan.depths(1.0)
    tau = min(max(t_s / duration_s, 0.0), 1.0)
    s = plan.points(tau)
    v = plan.velocities(tau) / duration_s if t_s < duration_s else np.zeros_like(s)
    return s, v, plan.depths(tau)
