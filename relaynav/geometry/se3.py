"""Rigid motions: the SE(3)/SO(3) maps every other module builds on (pure numpy).

Conventions, for the whole package:

- ``T_a_b`` is a (4, 4) homogeneous pose that maps points of frame b into frame a,
  ``p_a = T_a_b @ p_b``; ``R_a_b`` is its (3, 3) rotation block.
- A twist ``(v, ω)`` (6,) is a BODY twist: linear velocity ``v`` [m/s] of the moving
  frame's origin and angular velocity ``ω`` [rad/s], both expressed in the moving frame
  (for a camera: the camera frame). Moving frame b by it for ``dt_s`` is
  ``T_a_b_new = T_a_b @ se3_exp(twist, dt_s)``.
- Rotation vectors are ``θ u`` [rad] (unit axis u); quaternions are (x, y, z, w), the
  order of PyBullet and Foxglove, with ``w >= 0``.

Rotation-vector helpers with the planner's half-turn sign rule live in
:mod:`relaynav.geometry.rotations`; :func:`so3_log` here is the closed-form log used for
pose residuals (inverse kinematics, pose errors), where only the vector's direction away
from a half turn and its norm matter.
"""

from __future__ import annotations

import numpy as np

from relaynav.errors import InputError

#: Below this rotation angle [rad] the series of :func:`se3_exp` are cut after first order
#: (the dropped terms are below 1e-18, under double precision).
_SMALL_ANGLE_RAD = 1e-9


def skew(w: np.ndarray) -> np.ndarray:
    """(3,) vector -> (3, 3) cross-product matrix ``[w]_x`` (``[w]_x p = w × p``)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def se3_exp(twist: np.ndarray, dt_s: float = 1.0) -> np.ndarray:
    """(4, 4) motion of a frame moved for ``dt_s`` by a constant body twist.

    Parameters
    ----------
    twist : (6,) ``(v, ω)`` [m/s, rad/s] in the moving frame (see the module docstring).
    dt_s : duration [s]; the default 1 makes ``twist`` a displacement ``(ρ, θ u)``.

    Returns
    -------
    (4, 4) ``T_old_new = exp([ξ]^ dt_s)`` in closed form: ``R`` by Rodrigues' formula,
    ``t = V v dt_s`` with ``V = I + (1 - cos θ)/θ² W + (θ - sin θ)/θ³ W²``.
    """
    xi = np.asarray(twist, dtype=float) * float(dt_s)
    v, w = xi[:3], xi[3:]
    theta = float(np.linalg.norm(w))
    W = skew(w)
    if theta < _SMALL_ANGLE_RAD:
        R, V = np.eye(3) + W, np.eye(3) + W / 2
    else:
        a = np.sin(theta) / theta
        b = (1 - np.cos(theta)) / theta ** 2
        c = (1 - a) / theta ** 2
        R = np.eye(3) + a * W + b * W @ W
        V = np.eye(3) + b * W + c * W @ W
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = V @ v
    return T


def so3_log(R: np.ndarray) -> np.ndarray:
    """(3,) rotation vector ``θ u`` [rad], θ in [0, π], of a (3, 3) rotation matrix.

    Closed form, stable near 0 (first order in the skew part) and near π, where the skew
    part vanishes and the axis is read from the largest column of ``(R + I) / 2 = u u^T``
    (its sign is then that column's, not the planner's half-turn rule).
    """
    R = np.asarray(R, dtype=float)
    cos = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    theta = np.arccos(cos)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return axis / 2
    if np.pi - theta < 1e-4:
        M = (R + np.eye(3)) / 2
        k = M[:, np.argmax(np.diag(M))]
        return theta * k / np.linalg.norm(k)
    return theta * axis / (2 * np.sin(theta))


def quat_xyzw_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """(3, 3) rotation -> unit quaternion (x, y, z, w) with ``w >= 0`` (Shepperd's method).

    The branch on the largest of (trace, diagonal) keeps the divisor away from 0.
    """
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        w, x = 0.25 * s, (R[2, 1] - R[1, 2]) / s
        y, z = (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w, x = (R[2, 1] - R[1, 2]) / s, 0.25 * s
        y, z = (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w, x = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s
        y, z = 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w, x = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s
        y, z = (R[1, 2] + R[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


def matrix_from_quat_xyzw(q_xyzw) -> np.ndarray:
    """Quaternion (x, y, z, w) (4,), any non-zero norm -> (3, 3) rotation matrix."""
    x, y, z, w = np.asarray(q_xyzw, dtype=float) / np.linalg.norm(q_xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def check_pose(T: np.ndarray, name: str) -> np.ndarray:
    """``T`` as a float (4, 4) pose with a proper rotation block, or :class:`InputError`."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"{name} must be a finite 4x4 pose, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise InputError(f"{name} must have a proper rotation block, got {R.tolist()}")
    return T


def pose_error(T_target: np.ndarray, T_current: np.ndarray) -> tuple[float, float]:
    """(position error [m], rotation angle error [deg]) between two (4, 4) poses."""
    dp = float(np.linalg.norm(T_target[:3, 3] - T_current[:3, 3]))
    dR = T_target[:3, :3] @ T_current[:3, :3].T
    return dp, float(np.rad2deg(np.linalg.norm(so3_log(dR))))
