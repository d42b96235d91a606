"""The model shared by the planar estimators: input checks, normalized pixels, the plane
parametrization, the Triggs residual and the start grid.

Notation of the package docstring (:mod:`relaynav.geometry.self_calibration`): ``Gn`` are
collineations in normalized pixels (origin at the image centre, unit max(W, H), det 1),
``Kn`` intrinsics in the same units, ``(p, q)`` a plane normal ``n ~ (p, q, 1)``.
"""

from __future__ import annotations

import numpy as np

from relaynav.errors import InputError

#: Smallest standard deviation assumed for a view's residual (dimensionless, of the order
#: of the relative error of a collineation): a collineation fitted on real pixels is not
#: known better than ~1e-4 relative (0.05 px over a 500 px image). Used for the refusal
#: test (so that exact degenerate data are refused too), for the outlier threshold and
#: as the least robust-loss scale; the reported ``std`` uses the measured residual.
SIGMA_FLOOR = 1e-4

#: Default largest accepted 1-sigma relative uncertainty of fx, fy (and of cx, cy relative
#: to the focal length, i.e. ~3 degrees of optical axis at 0.05). Beyond it the estimate
#: is not better than a nominal K from the lens data, which relaynav's planner tolerates
#: anyway (spec section 2), and the solution wanders along the weak direction of J.
MAX_REL_STD = 0.05

ROBUST_LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")

#: Normals of the start grid: tilt 0..80 deg by 4, azimuth by 15 deg.
_TILTS = np.deg2rad(np.arange(4.0, 81.0, 4.0))
_AZIMUTHS = np.deg2rad(np.arange(0.0, 360.0, 15.0))
GRID_P = np.concatenate([[0.0], (np.tan(_TILTS)[:, None] * np.cos(_AZIMUTHS)).ravel()])
GRID_Q = np.concatenate([[0.0], (np.tan(_TILTS)[:, None] * np.sin(_AZIMUTHS)).ravel()])
#: Focal lengths of the start grid, in units of max(W, H): fields of view ~170..11 deg.
GRID_F = np.geomspace(0.1, 5.0, 48)


# ----------------------------------------------------------------------------- checks

def check_image_size(image_size) -> tuple[int, int]:
    """``(W, H)`` as two positive ints, or raise :class:`InputError`."""
    try:
        W, H = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise InputError(f"image_size must be (width_px, height_px), got {image_size!r}") from None
    if W <= 0 or H <= 0:
        raise InputError(f"image_size must be positive, got {(W, H)}")
    return W, H


def check_collineations(G_list, name: str = "G_i_0") -> np.ndarray:
    """(m, 3, 3) float64 collineations scaled to det 1, or raise :class:`InputError`."""
    try:
        G = np.asarray(G_list, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} is not a sequence of 3x3 numeric matrices: {exc}") from None
    if G.ndim == 2 and G.shape == (3, 3):
        G = G[None]
    if G.ndim != 3 or G.shape[1:] != (3, 3):
        raise InputError(f"{name} must be a sequence of (3, 3) collineations, got shape {G.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(G), axis=(1, 2)))
    if len(bad):
        raise InputError(f"{name} has non-finite entries in collineations {bad[:10].tolist()}")
    det = np.linalg.det(G)
    norm3 = np.linalg.norm(G, axis=(1, 2)) ** 3
    sing = np.flatnonzero(np.abs(det) <= 1e-12 * norm3)
    if len(sing):
        raise InputError(f"{name} has singular collineations {sing[:10].tolist()} "
                         f"(|det| / |G|^3 = {np.abs(det[sing[0]]) / norm3[sing[0]]:.1e})")
    return G / np.cbrt(det)[:, None, None]


# ---------------------------------------------------------------- normalized pixels

def pixel_normalization(W: int, H: int) -> tuple[np.ndarray, float, np.ndarray]:
    """``(T, s, c0)``: ``x_n = T x`` puts the origin at the image centre ``c0`` (2,) px
    with unit ``s = max(W, H)`` px."""
    s = float(max(W, H))
    c0 = np.array([(W - 1) / 2.0, (H - 1) / 2.0])
    T = np.array([[1 / s, 0.0, -c0[0] / s], [0.0, 1 / s, -c0[1] / s], [0.0, 0.0, 1.0]])
    return T, s, c0


def normalized_collineations(G: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(m, 3, 3) ``T G T^-1`` scaled to det 1: collineations in normalized pixels."""
    Gn = T @ G @ np.linalg.inv(T)
    return Gn / np.cbrt(np.linalg.det(Gn))[:, None, None]


def normalized_K(K: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``T K`` with zero skew: intrinsics in normalized pixels."""
    Kn = T @ K
    return np.array([[Kn[0, 0], 0.0, Kn[0, 2]], [0.0, Kn[1, 1], Kn[1, 2]], [0.0, 0.0, 1.0]])


def pixel_K(Kn: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(3, 3) K in pixels from normalized ``Kn`` (zero skew, exact zeros below)."""
    K = np.linalg.inv(T) @ Kn
    K[1, 0] = K[2, 0] = K[2, 1] = 0.0
    return K


# ------------------------------------------------------------------ plane, residual

def plane_frame(p, q):
    """Unit normal ``n ~ (p, q, 1)`` and orthonormal ``r1, r2`` with ``r1 x r2 = n``.

    Vectorized: ``p, q`` of any common shape S give arrays of shape S + (3,).
    """
    if np.ndim(p) == 0 and np.ndim(q) == 0:
        # the solvers' case (one normal per residual evaluation, thousands per estimate):
        # the same formulas on floats, without the array machinery's overhead
        p, q = float(p), float(q)
        k = 1.0 / np.sqrt(p * p + q * q + 1.0)
        nx, ny, nz = p * k, q * k, k
        a1, a2, a3 = 1.0 - nx * nx, -nx * ny, -nx * nz
        k1 = 1.0 / np.sqrt(a1 * a1 + a2 * a2 + a3 * a3)
        a1, a2, a3 = a1 * k1, a2 * k1, a3 * k1
        return (np.array([nx, ny, nz]), np.array([a1, a2, a3]),
                np.array([ny * a3 - nz * a2, nz * a1 - nx * a3, nx * a2 - ny * a1]))
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    n = np.stack([p, q, np.ones_like(p)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    e1 = np.zeros_like(n)
    e1[..., 0] = 1.0
    r1 = e1 - n[..., :1] * n  # n_x < 1 always (n_z > 0): never degenerate
    r1 /= np.linalg.norm(r1, axis=-1, keepdims=True)
    r2 = np.cross(n, r1)
    return n, r1, r2


def euclidean_homographies(Gn: np.ndarray, Kn: np.ndarray) -> np.ndarray:
    """(m, 3, 3) ``Ĥ = Kn^-1 Gn Kn``: the collineations as Euclidean homographies."""
    return np.linalg.solve(Kn, Gn) @ Kn


def triggs_ratio(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``w^T w / w^H w`` as (..., 2) reals, and ``w^H w``, for ``w = a + ib`` ((..., 3) each)."""
    aa = np.einsum("...i,...i->...", a, a)
    bb = np.einsum("...i,...i->...", b, b)
    ab = np.einsum("...i,...i->...", a, b)
    den = aa + bb
    return np.stack([(aa - bb) / den, 2.0 * ab / den], axis=-1), den


def view_residuals(Hhat: np.ndarray, r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """(..., 2) real and imaginary parts of ``(a+ib)^T(a+ib) / (a+ib)^H(a+ib)``.

    ``Hhat`` (m, 3, 3) Euclidean-homography estimates; ``r1, r2`` (3,) or (N, 3) plane
    directions (then the result is (m, N, 2)).
    """
    if np.ndim(r1) == 1:  # one plane: (m, 3) products, plain matmul
        a, b = Hhat @ r1, Hhat @ r2
        aa, bb, ab = np.sum(a * a, axis=1), np.sum(b * b, axis=1), np.sum(a * b, axis=1)
        den = aa + bb
        return np.stack([(aa - bb) / den, 2.0 * ab / den], axis=-1)
    a = np.einsum("mij,...j->m...i", Hhat, r1)
    b = np.einsum("mij,...j->m...i", Hhat, r2)
    return triggs_ratio(a, b)[0]


# ----------------------------------------------------------------------- start grid

def best_grid_normal(Gn: np.ndarray, Kn: np.ndarray) -> tuple[float, float, float]:
    """(p, q, robust cost) of the grid normal that best fits ``Kn`` (median over views)."""
    _, r1, r2 = plane_frame(GRID_P, GRID_Q)
    r = view_residuals(euclidean_homographies(Gn, Kn), r1, r2)  # (m, N, 2)
    cost = np.median(np.sum(r ** 2, axis=-1), axis=0)
    k = int(np.argmin(cost))
    return float(GRID_P[k]), float(GRID_Q[k]), float(cost[k])


def grid_normal_of_view(Gn: np.ndarray, ia: np.ndarray, ib: np.ndarray, v: int, Kn: np.ndarray):
    """(p, q) of the grid normal that best fits view ``v``'s collineations to its
    neighbours (pairs ``x_b ~ Gn x_a``: ``Gn`` where v is a, ``Gn^-1`` where it is b)."""
    out = np.concatenate([Gn[ia == v], np.linalg.inv(Gn[ib == v])])
    p, q, _ = best_grid_normal(out, Kn)
    return p, q
