"""Rotations on SO(3) through ``scipy.spatial.transform.Rotation``.

Rotation vectors are ``theta * u`` in radians unless a name says ``_deg``. The log map is
valid up to and at pi. At a half turn (theta = pi) the rotation has two logarithms,
``+pi u`` and ``-pi u``, and both geodesics to the identity are optimal: this module picks
one by a fixed rule (spec section 3): the axis whose largest-magnitude component is
positive. Near pi the axis is read from ``R + I`` (the skew part ``R - R^T`` vanishes there).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from relaynav.errors import DegenerateGeometryError


#: a rotation within this angle (rad) of a half turn takes its axis by the half-turn rule. A
#: rotation matrix computed in double precision fixes its angle near pi only to ~1e-8 rad
#: (the angle goes as the square root of 1 + trace), hence this margin.
HALF_TURN_TOL_RAD = 1e-6


def half_turn_axis(R: np.ndarray) -> np.ndarray:
    """(3,) unit axis of a rotation by (nearly) pi, with the half-turn sign rule.

    ``R + I = 2 u u^T`` at a half turn: ``u`` is the normalized largest column of ``R + I``
    (well conditioned there, unlike ``R - R^T``), signed so that its largest-magnitude
    component is positive.
    """
    S = np.asarray(R, dtype=float) + np.eye(3)
    u = S[:, int(np.argmax(np.linalg.norm(S, axis=0)))]
    u = u / np.linalg.norm(u)
    return u if u[int(np.argmax(np.abs(u)))] > 0 else -u


def rotvec_from_matrix(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) rotation vector ``theta u`` in rad, theta in [0, pi].

    Within :data:`HALF_TURN_TOL_RAD` of a half turn the axis follows the half-turn rule
    (its largest-magnitude component positive), so that both ``R`` and ``R^T`` there give
    the same, deterministic geodesic; the vector still represents ``R`` exactly (its norm
    may then exceed pi by at most the tolerance).
    """
    rv = Rotation.from_matrix(R).as_rotvec()
    theta = float(np.linalg.norm(rv))
    if np.pi - theta >= HALF_TURN_TOL_RAD:
        return rv
    u = half_turn_axis(R)
    # The rotation by theta about u_scipy equals a rotation by 2 pi - theta about -u_scipy.
    return theta * u if rv @ u >= 0 else (2.0 * np.pi - theta) * u


def is_half_turn(R: np.ndarray) -> bool:
    """True when ``R`` is within :data:`HALF_TURN_TOL_RAD` of a rotation by pi."""
    return np.pi - float(np.linalg.norm(Rotation.from_matrix(R).as_rotvec())) < HALF_TURN_TOL_RAD


def matrix_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """(3,) or (m, 3) rotation vectors in rad -> (3, 3) or (m, 3, 3) matrices."""
    return Rotation.from_rotvec(np.asarray(rotvec, dtype=float)).as_matrix()


def matrix_from_rotvec_deg(rotvec_deg: np.ndarray) -> np.ndarray:
    """Rotation matrix from a rotation vector in degrees (the paper's tables' unit)."""
    return matrix_from_rotvec(np.deg2rad(np.asarray(rotvec_deg, dtype=float)))


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation closest to a (3, 3) matrix in Frobenius norm (SVD projection).

    Raises :class:`DegenerateGeometryError` for a matrix with non-finite entries (a
    decomposition that broke down upstream), instead of numpy's ``LinAlgError``.
    """
    M = np.asarray(M, dtype=float)
    if not np.all(np.isfinite(M)):
        raise DegenerateGeometryError("cannot project a matrix with NaN or infinite entries onto a rotation")
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt

