"""Rotations on SO(3) through ``scipy.spatial.transform.Rotation``.

Rotation vectors are ``theta * u`` in radians unless a name says ``_deg``. The log map is
valid up to and at pi (scipy returns one of the two equivalent vectors there).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from relaynav.errors import InputError


def check_rotation(R: np.ndarray, name: str = "R", tol: float = 1e-6) -> np.ndarray:
    """Return ``R`` as a float64 (3, 3) rotation matrix, or raise :class:`InputError`."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise InputError(f"{name} must be 3x3, got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise InputError(f"{name} has non-finite entries")
    if np.abs(R @ R.T - np.eye(3)).max() > tol or np.linalg.det(R) < 0:
        raise InputError(f"{name} is not a rotation matrix (R R^T != I or det < 0)")
    return R


def rotvec_from_matrix(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) rotation vector ``theta u`` in rad, theta in [0, pi]."""
    return Rotation.from_matrix(R).as_rotvec()


def matrix_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """(3,) or (m, 3) rotation vectors in rad -> (3, 3) or (m, 3, 3) matrices."""
    return Rotation.from_rotvec(np.asarray(rotvec, dtype=float)).as_matrix()


def matrix_from_rotvec_deg(rotvec_deg: np.ndarray) -> np.ndarray:
    """Rotation matrix from a rotation vector in degrees (the paper's tables' unit)."""
    return matrix_from_rotvec(np.deg2rad(np.asarray(rotvec_deg, dtype=float)))


def rotation_angle_deg(R: np.ndarray) -> float:
    """Rotation angle of a (3, 3) rotation in degrees, in [0, 180]."""
    return float(np.rad2deg(np.linalg.norm(rotvec_from_matrix(R))))


def relative_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic distance between two rotations in degrees."""
    return rotation_angle_deg(R_a.T @ R_b)


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation closest to a (3, 3) matrix in Frobenius norm (SVD projection)."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def skew(w: np.ndarray) -> np.ndarray:
    """(3,) vector -> (3, 3) cross-product matrix ``[w]_x``."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
