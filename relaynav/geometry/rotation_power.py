"""Real powers ``A^s`` of a collineation similar to a rotation (spec section 3).

A pure-rotation plan follows ``x*(t) ~ A0^-q(t) x^0`` with ``A0 = K R0 K^-1`` known from the
images alone (``G0`` scaled to det 1). Its power is computed from ``A0`` itself, so that the
plan does not depend on ``K̂``, except where ``A0`` does not fix it:

- at a half turn ``A0`` has the double eigenvalue -1: the plane of the rotation is known but
  not its sense, and its eigen-decomposition does not choose one. ``A0 + I = 2 e f^T`` gives
  the axis ``e`` (right eigenvector) and the plane ``E = null(f^T)``; the rotation's
  generator ``J`` on ``E`` (``J^2 = -I`` there) is taken from ``K̂``: ``K̂ [u] K̂^-1``
  projected onto ``E``, ``u`` the axis ``K̂^-1 e`` signed by the half-turn rule. With
  ``K̂ = K`` this is the true generator; with another ``K̂`` the plan's middle depends on
  ``K̂`` (a half turn is the one pure rotation whose image path ``A0`` does not determine),
  its end points still do not.
- near a half turn the eigenvectors of the complex pair ``e^{±iθ}`` are ill-conditioned
  (their separation is ``2 sin θ``): the same construction is used, with the angle read
  from ``A0`` by ``atan2`` (well conditioned everywhere);
- near the identity the eigenvectors are ill-conditioned too: the real logarithm (its
  series) is used.

The power returned is exact for the collineation ``A0' = P(1)`` it reports, which equals
``A0`` up to the data's noise; a plan built with ``A0'`` in both of its places
(``h(q) = A0'^-q [q ζ^f A0' x^f + (1-q) ζ^0 x^0]``) has exact end points for any ``A0'``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from relaynav.errors import DegenerateGeometryError
from relaynav.geometry.rotations import HALF_TURN_TOL_RAD
from relaynav.geometry.se3 import skew

#: within this angle (rad) of a half turn the rotation generator comes from ``K̂`` (the
#: complex eigenvectors of ``A0`` are ill-conditioned there).
NEAR_HALF_TURN_RAD = 1e-3

#: under this angle (rad) the power uses the real logarithm (eigenvectors ill-conditioned).
NEAR_IDENTITY_RAD = 1e-4


@dataclass(frozen=True, eq=False)
class RotationLikePower:
    """``P(s) = V diag(exp(s log λ)) V^-1`` (or ``exp(s L)`` in closed form near the identity).

    Attributes
    ----------
    A : (3, 3) ``P(1)``, the collineation at infinity the plan uses (det 1).
    L : (3, 3) real ``log A``, consistent with :meth:`power` (``dP/ds = L P``).
    angle_rad : rotation angle in ``[0, pi]`` (``pi`` at a half turn).
    half_turn : True when the sense of rotation was fixed by the half-turn rule.
    method : "eigen", "half_turn_structure" or "logarithm".
    """

    A: np.ndarray
    L: np.ndarray
    angle_rad: float
    half_turn: bool
    method: str
    _eig: tuple | None  # (log λ (3,), V, V^-1), None for the closed form of L

    def power(self, s) -> np.ndarray:
        """(m, 3, 3) ``A^s`` for each scalar of ``s`` (m,)."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        if self._eig is None:
            return np.stack([scipy.linalg.expm(si * self.L) for si in s])
        log_lam, V, Vinv = self._eig
        lam_s = np.exp(s[:, None] * log_lam[None, :])
        return np.real(np.einsum("ij,mj,jk->mik", V, lam_s, Vinv))


def _eigen_power(A: np.ndarray, log_lam: np.ndarray, V: np.ndarray, angle: float, half_turn: bool,
                 method: str) -> RotationLikePower:
    Vinv = np.linalg.inv(V)
    L = np.real(V @ np.diag(log_lam) @ Vinv)
    return RotationLikePower(A=A, L=L, angle_rad=angle, half_turn=half_turn, method=method,
                             _eig=(log_lam, V, Vinv))


def _half_turn_structure(A: np.ndarray, K_hat: np.ndarray) -> RotationLikePower:
    """The power near or at a half turn: axis and plane from ``A``, generator from ``K̂``."""
    lam, Vr = np.linalg.eig(A)
    i = int(np.argmin(np.abs(lam - 1.0)))
    e = np.real(Vr[:, i])
    lam_l, Vl = np.linalg.eig(A.T)
    f = np.real(Vl[:, int(np.argmin(np.abs(lam_l - 1.0)))])
    if abs(f @ e) < 1e-12:
        raise DegenerateGeometryError("the collineation at infinity has no well-defined rotation axis")
    f = f / (f @ e)
    Pi = np.eye(3) - np.outer(e, f)
    u = np.linalg.solve(K_hat, e)
    u = u / np.linalg.norm(u)
    if u[int(np.argmax(np.abs(u)))] < 0:  # the half-turn rule (spec section 3)
        u = -u
    M = K_hat @ skew(u) @ np.linalg.inv(K_hat)
    # Orthonormal basis W of the plane E = null(f^T), and J's block there, made traceless
    # and scaled so that J^2 = -I on E.
    W = scipy.linalg.null_space(f[None, :])
    j = W.T @ Pi @ M @ Pi @ W
    j0 = j - 0.5 * np.trace(j) * np.eye(2)
    c = np.linalg.det(j0)
    if not c > 0:
        raise DegenerateGeometryError("the intrinsics estimate gives no rotation generator in the rotation's plane")
    jn = j0 / np.sqrt(c)
    J = W @ jn @ W.T @ Pi
    S = W.T @ (A - np.outer(e, f)) @ W
    cos_t = 0.5 * np.trace(S)
    sin_t = np.trace(jn.T @ S) / np.trace(jn.T @ jn)
    theta = float(np.arctan2(sin_t, cos_t))
    half_turn = np.pi - abs(theta) < HALF_TURN_TOL_RAD
    if half_turn:
        theta = np.pi  # both senses are optimal: the one the rule's axis u gives
    A_used = np.outer(e, f) + np.cos(theta) * Pi + np.sin(theta) * J
    mu, V = np.linalg.eig(J)
    # J's eigenvalues are 0 and ±i: log λ = θ μ.
    mu = np.where(np.abs(mu) < 0.5, 0.0, 1j * np.sign(mu.imag))
    return _eigen_power(A_used, theta * mu, V, abs(theta), half_turn, "half_turn_structure")


def rotation_like_power(A: np.ndarray, K_hat: np.ndarray) -> RotationLikePower:
    """The power of a (3, 3) collineation similar to a rotation, scaled here to det 1.

    ``K_hat`` ((3, 3) intrinsics estimate) is used only within
    :data:`NEAR_HALF_TURN_RAD` of a half turn (module docstring). Raises
    :class:`DegenerateGeometryError` for a matrix that is singular or not finite.
    """
    A = np.asarray(A, dtype=float)
    if A.shape != (3, 3) or not np.all(np.isfinite(A)):
        raise DegenerateGeometryError(f"a collineation must be a finite 3x3 matrix, got shape {A.shape}")
    det = np.linalg.det(A)
    if not abs(det) > 1e-300:
        raise DegenerateGeometryError("the collineation is singular")
    A = A / np.cbrt(det)
    angle = float(np.arccos(np.clip(0.5 * (np.trace(A) - 1.0), -1.0, 1.0)))
    if np.pi - angle < NEAR_HALF_TURN_RAD:
        return _half_turn_structure(A, K_hat)
    if angle < NEAR_IDENTITY_RAD:
        # log(I + E) = E - E^2/2 + E^3/3 - ...: |E| < 1e-3 here, 8 terms reach 1e-24.
        E = A - np.eye(3)
        L, P = np.zeros((3, 3)), np.eye(3)
        for k in range(1, 9):
            P = P @ E
            L += ((-1) ** (k + 1) / k) * P
        return RotationLikePower(A=scipy.linalg.expm(L), L=L, angle_rad=angle, half_turn=False,
                                 method="logarithm", _eig=None)
    lam, V = np.linalg.eig(A)
    return _eigen_power(A, np.log(lam.astype(complex)), V, angle, False, "eigen")


__all__ = ["NEAR_HALF_TURN_RAD", "NEAR_IDENTITY_RAD", "RotationLikePower", "rotation_like_power"]
