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
