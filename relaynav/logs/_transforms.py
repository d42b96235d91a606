"""Small pose helpers for the log layer: quaternions (x, y, z, w) as Foxglove stores them."""

from __future__ import annotations

import numpy as np

# camera_link (REP-103 body: x forward, y left, z up) -> camera_optical (x right, y down,
# z forward): optical z = link x, optical x = -link y, optical y = -link z.
R_CAMLINK_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_CAMLINK_OPTICAL = np.eye(4)
T_CAMLINK_OPTICAL[:3, :3] = R_CAMLINK_OPTICAL


def quaternion_xyzw_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """(3, 3) rotation -> unit quaternion (x, y, z, w) with w >= 0 (Shepperd's method)."""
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


def pose_to_foxglove(T_a_b: np.ndarray) -> tuple[dict, dict]:
    """4x4 pose -> (translation {x, y, z}, rotation {x, y, z, w}) dicts."""
    t = T_a_b[:3, 3]
    qx, qy, qz, qw = quaternion_xyzw_from_matrix(T_a_b[:3, :3])
    return ({"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
            {"x": qx, "y": qy, "z": qz, "w": qw})

