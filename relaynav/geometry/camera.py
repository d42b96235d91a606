"""Pinhole camera model in the OpenCV optical frame (spec section 1).

Conventions: pixel coordinates ``x_px = (u, v)`` with the centre of the top-left pixel at
(0, 0) (OpenCV); camera frame z forward, x right, y down. Poses are 4x4 homogeneous
matrices named by their frames: ``T_world_cam`` maps points of the camera frame into the
world frame, ``p_world = T_world_cam @ p_cam``.
"""

from __future__ import annotations

import numpy as np

from relaynav.errors import InputError


def check_intrinsics(K: np.ndarray, name: str = "K") -> np.ndarray:
    """Return ``K`` as a float64 (3, 3) upper-triangular intrinsics matrix, or raise.

    Raises :class:`InputError` naming ``name`` if the shape is wrong, an entry is not
    finite, the last row is not (0, 0, 1), or the focal lengths are not positive
    (which is what makes K singular).
    """
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3):
        raise InputError(f"{name} must be a 3x3 intrinsics matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise InputError(f"{name} has non-finite entries: {K.tolist()}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 0 or abs(K[2, 0]) > 0:
        raise InputError(f"{name} must be upper triangular with last row (0, 0, 1), got {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{name} is singular or flipped: fx={K[0, 0]}, fy={K[1, 1]} must be > 0")
    return K


def intrinsics_from_fov(width_px: int, height_px: int, vfov_deg: float,
                        cx_px: float | None = None, cy_px: float | None = None) -> np.ndarray:
    """K of a camera with square pixels and the given VERTICAL field of view.

    ``fx = fy = (H/2) / tan(vfov/2)``; the principal point defaults to the image centre
    ``((W-1)/2, (H-1)/2)`` in OpenCV pixel coordinates.
    """
    f = 0.5 * height_px / np.tan(np.deg2rad(vfov_deg) / 2.0)
    cx = (width_px - 1) / 2.0 if cx_px is None else cx_px
    cy = (height_px - 1) / 2.0 if cy_px is None else cy_px
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def to_homogeneous(x: np.ndarray) -> np.ndarray:
    """(n, k) points -> (n, k+1) with a trailing column of ones."""
    x = np.asarray(x, dtype=float)
    return np.concatenate([x, np.ones(x.shape[:-1] + (1,))], axis=-1)


def normalize_points(x_px: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(n, 2) pixel coordinates -> (n, 3) normalized homogeneous points ``m = K^-1 x``."""
    return to_homogeneous(x_px) @ np.linalg.inv(K).T


def transform_points(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Apply a 4x4 pose to (n, 3) points: ``p_a = R_a_b p_b + t_a_b``."""
    return np.asarray(p_b, dtype=float) @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def invert_pose(T_a_b: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform: ``T_b_a``."""
    R, t = T_a_b[:3, :3], T_a_b[:3, 3]
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ t
    return T


def make_pose(R_a_b: np.ndarray, t_a_b: np.ndarray) -> np.ndarray:
    """4x4 pose from a (3, 3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R_a_b
    T[:3, 3] = t_a_b
    return T


def project_points(K: np.ndarray, T_world_cam: np.ndarray, p_world: np.ndarray):
    """Project (n, 3) world points into a camera at ``T_world_cam``.

    Returns ``(x_px, depth_m)``: (n, 2) pixel coordinates and (n,) depths along the
    optical axis (in the units of the poses). Points with depth <= 0 get NaN pixels.
    """
    p_cam = transform_points(invert_pose(T_world_cam), p_world)
    depth = p_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = p_cam @ np.asarray(K, dtype=float).T
        x_px = x[:, :2] / x[:, 2:3]
    x_px[depth <= 0] = np.nan
    return x_px, depth


#: ``T_cam_cameralink``: the REP-103 camera body frame ``camera_link`` (x forward, y left,
#: z up) in the optical frame, same origin: optical z = link x, optical x = -link y,
#: optical y = -link z. Read-only.
T_CAM_CAMERALINK = make_pose(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]), np.zeros(3))
T_CAM_CAMERALINK.setflags(write=False)
