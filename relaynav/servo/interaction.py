"""Interaction matrix of image points in pixels (spec section 5)."""

from __future__ import annotations

import numpy as np


def interaction_matrix(x_px: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(2n, 6) interaction matrix ``L`` with ``ds/dt = L (v, ω)`` for n pixel points.

    ``x_px`` (n, 2) pixel coordinates, ``depth`` (n,) depths (metres, or the units of the
    translational velocity), ``K`` (3, 3). Per point, with ``m = K^-1 x`` and ``a`` the
    upper 2x2 block of K::

        L = a [ -1/Z   0    mx/Z   mx my   -(1+mx^2)   my
                 0   -1/Z   my/Z   1+my^2   -mx my    -mx ]

    (v, ω) is the camera twist in the camera frame: a static point moves as
    ``dX/dt = -v - ω x X``.
    """
    x_px = np.asarray(x_px, dtype=float)
    Kinv = np.linalg.inv(K)
    m = np.column_stack([x_px, np.ones(len(x_px))]) @ Kinv.T
    mx, my = m[:, 0], m[:, 1]
    iz = 1.0 / np.asarray(depth, dtype=float)
    Ln = np.zeros((len(x_px), 2, 6))
    Ln[:, 0] = np.column_stack([-iz, np.zeros_like(iz), mx * iz, mx * my, -(1 + mx * mx), my])
    Ln[:, 1] = np.column_stack([np.zeros_like(iz), -iz, my * iz, 1 + my * my, -mx * my, -mx])
    a = K[:2, :2]
    return np.einsum("ij,njk->nik", a, Ln).reshape(-1, 6)


def limit_twist(twist: np.ndarray, v_max: float, w_max: float) -> tuple[np.ndarray, bool]:
    """Scale a (6,) twist as a whole so that |v| <= v_max and |ω| <= w_max.

    Scaling (not clipping per axis) keeps the direction of the motion. Returns the
    limited twist and whether it was scaled.
    """
    nv, nw = np.linalg.norm(twist[:3]), np.linalg.norm(twist[3:])
    s = 1.0
    if nv > v_max:
        s = min(s, v_max / nv)
    if nw > w_max:
        s = min(s, w_max / nw)
    return twist * s, s < 1.0
