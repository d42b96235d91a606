"""Planar self-calibration: the intrinsics K from collineations of one plane (issue 9).

Method (Triggs, "Autocalibration from planar scenes", ECCV 1998; Malis & Cipolla,
"Camera self-calibration from unknown planar structures enforcing the multiview
constraints between collineations", PAMI 2002). Conventions of spec section 1:
``G_i_0`` maps pixels of the reference view 0 to pixels of view i, ``x_i ~ G_i_0 x_0``.

The images of the plane's two circular points in view 0, ``I_0`` (complex 3-vector up to
scale), move to ``G_i_0 I_0`` in view i and lie on the image of the absolute conic
``ω = K^-T K^-1`` of the same camera in every view::

    (G_i_0 I_0)^T ω (G_i_0 I_0) = 0        (complex: 2 real equations per view)

Parametrization. With ``n`` the unit plane normal in the frame of camera 0 and
``(r1, r2)`` an orthonormal basis of the plane's directions (``r1 x r2 = n``),
``I_0 = K (r1 + i r2)``: view 0's own equation then holds identically, and the four
reals of ``I_0`` reduce to the two of ``n`` (the other two are exactly view 0's two
equations). With ``Ĥ_i = K^-1 G_i_0 K`` and ``a = Ĥ_i r1``, ``b = Ĥ_i r2``, the equation
of view i is ``(a + ib)^T (a + ib) = 0``: ``|a| = |b|`` and ``a ⊥ b``, i.e. ``Ĥ_i`` maps
the plane's orthonormal directions to an orthogonal pair of equal length, as
``Ĥ_i = R + b̄ n^T`` must. Each view's residual is the dimensionless, scale-free ratio

    r_i = (a + ib)^T (a + ib) / (a + ib)^H (a + ib)
        = (|a|^2 - |b|^2 + 2i a.b) / (|a|^2 + |b|^2),      |r_i| <= 1,

invariant to the scale of ``G_i_0`` and of ``K``; its size is of the order of the relative
error of the collineation.

Counting. The unknowns are K (fx, fy, cx, cy, zero skew: 4; 3 with square pixels) and n
(2): 6 (or 5). Each collineation gives 2 real equations: 3 collineations (4 images)
determine the 6 unknowns exactly, with no redundancy (no residual, no uncertainty, no way
to see a bad collineation); this module demands an over-determined system: at least 4
collineations (5 images), or 3 with square pixels (6 equations for 5 unknowns).

Degeneracy. A collineation that fixes the circular points (``G_i_0 I_0 ~ I_0``: same
pose, motion parallel to the plane, rotation about its normal; all fronto-parallel views)
repeats view 0's equation and adds nothing; rotations about the optical axis alone leave
the focal length free (``K diag(s, s, 1)`` explains them as well). Rather than list the
cases, the estimate is refused when the data do not determine K: the 1-sigma
uncertainty of the solution, ``σ (J^T J)^-1`` from the Jacobian at the solution, with
``σ`` the residual's standard deviation but never below :data:`SIGMA_FLOOR` (the best
accuracy of a collineation fitted on pixels), must stay below ``max_rel_std`` of the
focal lengths (and of the focal length for the principal point). In the exact cases
``J`` is rank-deficient and the uncertainty infinite; in near-degenerate ones it is
large, and the refusal follows the noise that would make K wrong.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from scipy.optimize import least_squares
from scipy.stats import chi2

from relaynav.errors import DegenerateGeometryError, InputError
from relaynav.geometry.camera import check_intrinsics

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

#: A view's residual norm, for 2 Gaussian components of std σ, exceeds 3.717 σ with
#: probability 1e-3 (sqrt(-2 ln 1e-3)): views beyond that are outliers.
OUTLIER_CHI_2DOF = float(np.sqrt(-2.0 * np.log(1e-3)))

#: Median of the norm of a 2-D standard Gaussian (Rayleigh): sqrt(2 ln 2).
_RAYLEIGH_MEDIAN = float(np.sqrt(2.0 * np.log(2.0)))

#: A collineation moves the circular points when the sine of the (complex, projective)
#: angle between I_0 and G I_0 exceeds this (reported in refusal messages only).
MOVE_TOL = 1e-3

ROBUST_LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")


@dataclass(frozen=True)
class SelfCalibration:
    """Result of :func:`estimate_intrinsics_planar`.

    Attributes
    ----------
    K : (3, 3) estimated intrinsics, zero skew, pixels (OpenCV convention).
    std : (4,) 1-sigma uncertainty of (fx, fy, cx, cy) in px, ``σ̂² (J^T J)^-1`` at the
        solution with ``σ̂²`` the residual variance (sum of squares / degrees of freedom).
    n_views : images used, the reference included (inlier collineations + 1).
    cost : ``0.5 sum r^2`` over the inlier views (dimensionless residuals, module doc).
    residual_rms : RMS of the residual components of the inlier views.
    I0 : (3,) complex, image of one circular point in view 0 (unit norm, pixels).
    n_ref : (3,) unit normal of the plane in the camera frame of view 0.
    converged : the final least-squares solve met its tolerance.
    start : "K_init" or "grid" (the start that gave the kept solution).
    message : how it went (starts, rejected views, conditioning).
    inlier_views : (m,) bool over the given collineations.
    singular_values : of the Jacobian at the solution (parameters log fx, log fy or
        log f, cx/s, cy/s, normal p, q with s the image size scale).
    square_pixels : whether fx = fy was imposed.
    fixed_principal_point : whether the principal point was held fixed (its std is 0).
    """

    K: np.ndarray
    std: np.ndarray
    n_views: int
    cost: float
    residual_rms: float
    I0: np.ndarray
    n_ref: np.ndarray
    converged: bool
    start: str
    message: str
    inlier_views: np.ndarray = field(repr=False)
    singular_values: np.ndarray = field(repr=False)
    square_pixels: bool = False
    fixed_principal_point: bool = False

    @property
    def rel_std(self) -> np.ndarray:
        """(4,) std of fx, fy relative to them, and of cx, cy relative to the focal lengths."""
        f = np.array([self.K[0, 0], self.K[1, 1], self.K[0, 0], self.K[1, 1]])
        return self.std / f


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


# ------------------------------------------------------------------------ the model

def _pixel_normalization(W: int, H: int) -> tuple[np.ndarray, float, np.ndarray]:
    """``T`` with ``x_n = T x``: origin at the image centre, unit = max(W, H) px."""
    s = float(max(W, H))
    c0 = np.array([(W - 1) / 2.0, (H - 1) / 2.0])
    T = np.array([[1 / s, 0.0, -c0[0] / s], [0.0, 1 / s, -c0[1] / s], [0.0, 0.0, 1.0]])
    return T, s, c0


def _normalized_collineations(G: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(m, 3, 3) ``T G T^-1`` scaled to det 1: collineations in normalized pixels."""
    Gn = T @ G @ np.linalg.inv(T)
    return Gn / np.cbrt(np.linalg.det(Gn))[:, None, None]


def _normalized_K(K: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``T K`` with zero skew: intrinsics in normalized pixels."""
    Kn = T @ K
    return np.array([[Kn[0, 0], 0.0, Kn[0, 2]], [0.0, Kn[1, 1], Kn[1, 2]], [0.0, 0.0, 1.0]])


def _grid_normal_of_view(Gn: np.ndarray, ia: np.ndarray, ib: np.ndarray, v: int, Kn: np.ndarray):
    """(p, q) of the grid normal that best fits view ``v``'s collineations to its
    neighbours (pairs ``x_b ~ Gn x_a``: ``Gn`` where v is a, ``Gn^-1`` where it is b)."""
    out = np.concatenate([Gn[ia == v], np.linalg.inv(Gn[ib == v])])
    p, q, _ = _best_normal(out, Kn)
    return p, q


def plane_frame(p, q):
    """Unit normal ``n ~ (p, q, 1)`` and orthonormal ``r1, r2`` with ``r1 x r2 = n``.

    Vectorized: ``p, q`` of any common shape S give arrays of shape S + (3,).
    """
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


def _view_residuals(Hhat: np.ndarray, r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """(..., 2) real and imaginary parts of ``(a+ib)^T(a+ib) / (a+ib)^H(a+ib)``.

    ``Hhat`` (m, 3, 3) Euclidean-homography estimates; ``r1, r2`` (3,) or (N, 3) plane
    directions (then the result is (m, N, 2)).
    """
    a = np.einsum("mij,...j->m...i", Hhat, r1)
    b = np.einsum("mij,...j->m...i", Hhat, r2)
    return _triggs_ratio(a, b)[0]


def _triggs_ratio(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``w^T w / w^H w`` as (..., 2) reals, and ``w^H w``, for ``w = a + ib`` ((..., 3) each)."""
    aa = np.einsum("...i,...i->...", a, a)
    bb = np.einsum("...i,...i->...", b, b)
    ab = np.einsum("...i,...i->...", a, b)
    den = aa + bb
    return np.stack([(aa - bb) / den, 2.0 * ab / den], axis=-1), den


@dataclass(frozen=True)
class _Model:
    """Which intrinsics are unknown: ``square`` imposes fx = fy; ``pp_n`` fixes the
    principal point (normalized coordinates) instead of estimating it."""

    square: bool = False
    pp_n: tuple | None = None

    @property
    def n_k(self) -> int:
        return (1 if self.square else 2) + (0 if self.pp_n is not None else 2)

    def k_index(self) -> list:
        """Parameter index of fx, fy, cx, cy (None where fixed)."""
        nf = 1 if self.square else 2
        ic = [None, None] if self.pp_n is not None else [nf, nf + 1]
        return [0, 0 if self.square else 1, *ic]

    def names(self) -> list:
        f = ["log f"] if self.square else ["log fx", "log fy"]
        c = [] if self.pp_n is not None else ["cx", "cy"]
        return f + c + ["normal p", "normal q"]


def _K_from_params(x: np.ndarray, model: _Model) -> tuple[np.ndarray, float, float]:
    """Normalized K and the normal parameters (p, q) from the parameter vector."""
    fx = np.exp(x[0])
    fy = fx if model.square else np.exp(x[1])
    j = 1 if model.square else 2
    if model.pp_n is None:
        cx, cy = x[j], x[j + 1]
        j += 2
    else:
        cx, cy = model.pp_n
    p, q = x[j], x[j + 1]
    Kn = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return Kn, p, q


def _params_from_K(Kn: np.ndarray, p: float, q: float, model: _Model) -> np.ndarray:
    f = [np.log(np.sqrt(Kn[0, 0] * Kn[1, 1]))] if model.square else [np.log(Kn[0, 0]), np.log(Kn[1, 1])]
    c = [] if model.pp_n is not None else [Kn[0, 2], Kn[1, 2]]
    return np.array(f + c + [p, q])


def _residual_fun(Gn: np.ndarray, model: _Model):
    def fun(x):
        Kn, p, q = _K_from_params(x, model)
        _, r1, r2 = plane_frame(p, q)
        Hhat = np.linalg.solve(Kn, Gn) @ Kn
        return _view_residuals(Hhat, r1, r2).ravel()
    return fun


def _euclidean(Gn: np.ndarray, Kn: np.ndarray) -> np.ndarray:
    return np.linalg.solve(Kn, Gn) @ Kn


# ------------------------------------------------------------------------ the starts

#: Normals of the start grid: tilt 0..80 deg by 4, azimuth by 15 deg.
_TILTS = np.deg2rad(np.arange(4.0, 81.0, 4.0))
_AZIMUTHS = np.deg2rad(np.arange(0.0, 360.0, 15.0))
_GRID_P = np.concatenate([[0.0], (np.tan(_TILTS)[:, None] * np.cos(_AZIMUTHS)).ravel()])
_GRID_Q = np.concatenate([[0.0], (np.tan(_TILTS)[:, None] * np.sin(_AZIMUTHS)).ravel()])
#: Focal lengths of the start grid, in units of max(W, H): fields of view ~170..11 deg.
_GRID_F = np.geomspace(0.1, 5.0, 48)


def _best_normal(Gn: np.ndarray, Kn: np.ndarray) -> tuple[float, float, float]:
    """(p, q, robust cost) of the grid normal that best fits ``Kn`` (median over views)."""
    _, r1, r2 = plane_frame(_GRID_P, _GRID_Q)
    r = _view_residuals(_euclidean(Gn, Kn), r1, r2)  # (m, N, 2)
    cost = np.median(np.sum(r ** 2, axis=-1), axis=0)
    k = int(np.argmin(cost))
    return float(_GRID_P[k]), float(_GRID_Q[k]), float(cost[k])


def _grid_start(Gn: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Principal point at the centre, square pixels, best f and normal on a grid."""
    best = (np.inf, None)
    for f in _GRID_F:
        Kn = np.diag([f, f, 1.0])
        p, q, c = _best_normal(Gn, Kn)
        if c < best[0]:
            best = (c, (Kn, p, q))
    return best[1]


# ----------------------------------------------------------------------- the solves

def _robust_sigma(res: np.ndarray) -> float:
    """Per-component σ from the median of the per-view residual norms (Rayleigh)."""
    norms = np.linalg.norm(res.reshape(-1, 2), axis=1)
    return float(np.median(norms) / _RAYLEIGH_MEDIAN)


def _solve(fun, x0: np.ndarray, loss: str, max_nfev: int):
    """Least squares from ``x0``; with a robust loss, the loss scale follows the data.

    The scale starts at the residual level of the start (nearly plain least squares far
    from the solution) and shrinks to 3 σ of the inliers (σ from the median view).
    """
    opts = dict(method="trf", x_scale="jac", ftol=1e-13, xtol=1e-13, gtol=1e-13, max_nfev=max_nfev)
    if loss == "linear":
        return least_squares(fun, x0, loss="linear", **opts)
    f_scale = 3.0 * max(_robust_sigma(fun(x0)), SIGMA_FLOOR)
    x = x0
    for _ in range(8):
        res = least_squares(fun, x, loss=loss, f_scale=f_scale, **opts)
        x = res.x
        new = 3.0 * max(_robust_sigma(res.fun), SIGMA_FLOOR)
        if new > 0.7 * f_scale:
            break
        f_scale = new
    return res


def _describe_direction(v: np.ndarray, names: Sequence[str]) -> str:
    k = np.argsort(-np.abs(v))[:3]
    return ", ".join(f"{names[i]} {v[i]:+.2f}" for i in k if abs(v[i]) > 0.1)


def estimate_intrinsics_planar(G_i_0: Sequence[np.ndarray], image_size, K_init=None,
                               square_pixels: bool = False, principal_point=None,
                               robust_loss: str = "soft_l1",
                               max_rel_std: float = MAX_REL_STD,
                               max_nfev: int = 300) -> SelfCalibration:
    """K of one camera from the collineations of one plane between views 0 and 1..m.

    Solves the circular-point equations of the module docstring for K and the plane's
    normal in view 0 with ``scipy.optimize.least_squares`` over all views, in pixel
    coordinates normalized by the image size (origin at the centre, unit max(W, H)),
    each collineation scaled to det 1. Two starts: the caller's ``K_init`` (with the best
    normal on a grid for it) and a closed-form one (principal point at the image centre,
    square pixels, the focal length and normal minimizing the median residual over a
    grid); the solution with the smaller median view residual is kept. With a robust loss
    the views whose residual exceeds 3.7 σ (σ robust from the median view, p = 1e-3 for a
    good view) are then dropped and the inliers refitted with plain least squares, which
    gives the uncertainty.

    Parameters
    ----------
    G_i_0 : sequence of m (3, 3) collineations, ``x_i ~ G_i_0[i-1] x_0`` in pixels, any
        scale or sign. m >= 4 (m >= 3 with square pixels): see the module docstring.
    image_size : (W, H) in px, the same camera in every view.
    K_init : (3, 3) optional estimate (a start only, e.g. nominal; 50 % off is fine).
    square_pixels : impose fx = fy.
    principal_point : optional (cx, cy) px to hold fixed (e.g. the image centre) when the
        views cannot determine it: fewer unknowns, at the price of a model error if the
        true principal point is elsewhere.
    robust_loss : a ``least_squares`` loss ("linear" for none; "soft_l1" default).
    max_rel_std : largest accepted 1-sigma uncertainty of fx, fy relative to them (and of
        cx, cy relative to the focal length), at the measured noise but not less than
        :data:`SIGMA_FLOOR`.

    Returns
    -------
    SelfCalibration

    Raises
    ------
    InputError
        Bad shapes, non-finite or singular collineations, bad image size or K_init.
    DegenerateGeometryError
        Too few views, too few inlier views, views that do not determine K (rank-deficient
        or ill-conditioned Jacobian: same pose, fronto-parallel, motion parallel to the
        plane, rotation about the plane normal or the optical axis only), or an
        implausible solution (principal point outside the image).

    See Also
    --------
    collineations_to_reference : chain pairwise collineations of a view graph to view 0.
    """
    W, H = check_image_size(image_size)
    G = check_collineations(G_i_0)
    if robust_loss not in ROBUST_LOSSES:
        raise InputError(f"robust_loss must be one of {ROBUST_LOSSES}, got {robust_loss!r}")
    if not max_rel_std > 0:
        raise InputError(f"max_rel_std must be > 0, got {max_rel_std!r}")
    m = len(G)
    T, s, c0 = _pixel_normalization(W, H)
    pp_n = None
    if principal_point is not None:
        try:
            cpx = np.asarray(principal_point, dtype=float).reshape(2)
        except (TypeError, ValueError):
            raise InputError(f"principal_point must be (cx, cy) in px, got {principal_point!r}") from None
        if not (np.all(np.isfinite(cpx)) and 0 <= cpx[0] <= W - 1 and 0 <= cpx[1] <= H - 1):
            raise InputError(f"principal_point {cpx.tolist()} is not inside the {W}x{H} image")
        pp_n = tuple(((cpx - c0) / s).tolist())
    mdl = _Model(square=bool(square_pixels), pp_n=pp_n)
    n_par = mdl.n_k + 2
    m_min = n_par // 2 + 1  # smallest m with 2 m > n_par
    model = ("fx = fy" if square_pixels else "fx, fy") + (", cx, cy" if pp_n is None else " (principal point fixed)")
    if m < m_min:
        raise DegenerateGeometryError(
            f"{m} collineations ({m + 1} images) cannot calibrate: K ({model}) and the plane's normal "
            f"in view 0 make {n_par} unknowns and each collineation gives 2 real equations, so at least "
            f"{m_min} collineations ({m_min + 1} images) are needed for an over-determined system"
            + (" (3 would determine the 6 unknowns exactly, leaving no redundancy to check them)"
               if n_par == 6 else ""))

    Tinv = np.linalg.inv(T)
    Gn = _normalized_collineations(G, T)
    fun_all = _residual_fun(Gn, mdl)

    # --- starts
    starts: list[tuple[str, np.ndarray]] = []
    if K_init is not None:
        K0 = check_intrinsics(K_init, "K_init")
        Kn0 = _normalized_K(K0, T)
        p0, q0, _ = _best_normal(Gn, Kn0)
        if pp_n is not None:
            Kn0[0, 2], Kn0[1, 2] = pp_n
        starts.append(("K_init", _params_from_K(Kn0, p0, q0, mdl)))
    Kg, pg, qg = _grid_start(Gn)
    starts.append(("grid", _params_from_K(Kg, pg, qg, mdl)))

    solutions = []
    for name, x0 in starts:
        res = _solve(fun_all, x0, robust_loss, max_nfev)
        med = float(np.median(np.linalg.norm(res.fun.reshape(-1, 2), axis=1)))
        solutions.append((med, name, res))
    solutions.sort(key=lambda t: t[0])
    med, start, res = solutions[0]
    msgs = [f"starts: " + ", ".join(f"{n} -> median view residual {md:.2e}" for md, n, _ in solutions)
            + f"; kept {start}"]

    # --- outliers, then the plain least-squares refit on the inliers
    inliers = np.ones(m, dtype=bool)
    if robust_loss != "linear":
        norms = np.linalg.norm(res.fun.reshape(-1, 2), axis=1)
        # Fitted residuals are shrunk by the fit: E r^2 = σ^2 (1 - n_par / n_eq) on average,
        # which matters with few views (5 views: a factor 0.63 on σ).
        sigma_rob = med / _RAYLEIGH_MEDIAN / np.sqrt(1.0 - n_par / (2.0 * m))
        thr = OUTLIER_CHI_2DOF * max(sigma_rob, SIGMA_FLOOR)
        inliers = norms <= thr
        if (~inliers).any():
            msgs.append(f"rejected {int((~inliers).sum())} of {m} collineations "
                        f"{np.flatnonzero(~inliers)[:20].tolist()} (residual > {thr:.1e})")
        if inliers.sum() < m_min:
            raise DegenerateGeometryError(
                f"only {int(inliers.sum())} of {m} collineations agree on one camera and one plane "
                f"(residual <= {thr:.1e}); at least {m_min} are needed")
    Gin = Gn[inliers]
    fun_in = _residual_fun(Gin, mdl)
    final = least_squares(fun_in, res.x, loss="linear", method="trf", x_scale="jac", jac="3-point",
                          ftol=1e-14, xtol=1e-14, gtol=1e-14, max_nfev=max_nfev)
    x = final.x
    r = final.fun
    n_eq = r.size
    dof = n_eq - n_par
    sigma2 = float(r @ r) / dof
    J = final.jac
    _, sv, Vt = np.linalg.svd(J, full_matrices=False)
    # (J^T J)^-1 by the SVD; an exactly zero singular value (e.g. every G = I) gives inf.
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv_s2 = np.where(sv > 0, 1.0 / np.maximum(sv, 1e-300) ** 2, np.inf)
        var_unit = np.array([np.sum(np.where(Vt[:, k] != 0, Vt[:, k] ** 2 * inv_s2, 0.0))
                             for k in range(Vt.shape[1])])

    Kn, p, q = _K_from_params(x, mdl)
    K = Tinv @ Kn
    K[1, 0] = K[2, 0] = K[2, 1] = 0.0
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # Parameter -> pixel scale factors: d fx = fx d log fx, d cx = s d cx_n (0: fixed).
    scale = np.array([fx, fy, s, s])
    names = mdl.names()
    var_k = np.array([var_unit[i] if i is not None else 0.0 for i in mdl.k_index()])
    std_unit = np.sqrt(np.maximum(var_k, 0.0)) * scale
    with np.errstate(invalid="ignore"):
        std = np.where(np.isfinite(std_unit), np.sqrt(sigma2) * std_unit, np.inf)
    # The refusal test uses a one-sided 95 % upper bound of σ (σ̂² dof / χ²_dof(0.05)): with
    # few degrees of freedom σ̂ alone can be far too small (1 dof: a factor 16 at 95 %).
    sigma_up = np.sqrt(sigma2 * dof / chi2.ppf(0.05, dof))
    sigma_eff = max(sigma_up, SIGMA_FLOOR)
    rel_eff = sigma_eff * std_unit / np.array([fx, fy, fx, fy])
    n_ref, r1, r2 = plane_frame(p, q)
    I0 = K @ (r1 + 1j * r2)
    I0 = I0 / np.linalg.norm(I0)
    cond = sv[-1] / sv[0] if sv[0] > 0 else 0.0

    if not np.all(rel_eff <= max_rel_std):
        worst = int(np.argmax(rel_eff))
        pname = ["fx", "fy", "cx", "cy"][worst]
        # Which views carry information: those that move the circular points.
        In = Kn @ (r1 + 1j * r2)
        In /= np.linalg.norm(In)
        GI = np.einsum("mij,j->mi", Gin, In)
        GI /= np.linalg.norm(GI, axis=1, keepdims=True)
        moved = np.sqrt(np.maximum(0.0, 1.0 - np.abs(GI.conj() @ In) ** 2))
        tol = max(MOVE_TOL, OUTLIER_CHI_2DOF * sigma_eff)  # not above the noise
        n_moving = int(np.sum(moved > tol))
        n_identity = int(np.sum(np.linalg.norm(Gin - np.eye(3), axis=(1, 2)) < tol))
        exc = DegenerateGeometryError(
            f"the {int(inliers.sum())} collineations do not determine K: 1-sigma uncertainty of {pname} "
            f"{100 * rel_eff[worst]:.3g} % of the focal length > {100 * max_rel_std:.3g} % (at residual std "
            f"{sigma_eff:.1e}, 95 % bound); Jacobian condition {cond:.1e}, weakest direction "
            f"[{_describe_direction(Vt[-1], names)}]; {n_moving} of {int(inliers.sum())} collineations move the "
            f"plane's circular points (sine > {tol:.0e}), {n_identity} are the identity (to {tol:.0e}): views of one pose, "
            f"fronto-parallel views, motions parallel to the plane or rotations about its normal or about "
            f"the optical axis alone do not determine K (best fit, not trusted: fx {fx:.1f}, fy {fy:.1f}, "
            f"cx {cx:.1f}, cy {cy:.1f})")
        exc.rejected_K = K  # for diagnostics only
        raise exc
    if not (0 <= cx <= W - 1 and 0 <= cy <= H - 1):
        raise DegenerateGeometryError(
            f"implausible solution: principal point ({cx:.1f}, {cy:.1f}) outside the {W}x{H} image "
            f"(fx {fx:.1f}, fy {fy:.1f}); the collineations are not of one camera and one plane")
    msgs.append(f"Jacobian condition {cond:.2e}; residual rms {np.sqrt(np.mean(r ** 2)):.2e}")
    return SelfCalibration(K=K, std=std, n_views=int(inliers.sum()) + 1, cost=float(final.cost),
                           residual_rms=float(np.sqrt(np.mean(r ** 2))), I0=I0, n_ref=n_ref,
                           converged=bool(final.status > 0), start=start, message="; ".join(msgs),
                           inlier_views=inliers, singular_values=sv, square_pixels=bool(square_pixels),
                           fixed_principal_point=pp_n is not None)


# --------------------------------------------------------------------- view graphs

def collineations_to_reference(G_dst_src: Mapping[tuple, np.ndarray], reference,
                               require_all: bool = True) -> dict:
    """Chain the pairwise collineations of a view graph to one reference view.

    Parameters
    ----------
    G_dst_src : mapping ``(src, dst) -> (3, 3)`` collineation with ``x_dst ~ G x_src``
        (e.g. the edges of a relay-image graph). An edge is used in both directions (the
        inverse for ``dst -> src``).
    reference : the view that becomes view 0.
    require_all : raise :class:`DegenerateGeometryError` if some view of the graph is not
        connected to ``reference``; otherwise those views are left out.

    Returns
    -------
    dict ``view -> G_view_ref`` (``x_view ~ G x_ref``, det 1) for every connected view
    except the reference, each along a path with the fewest edges from the reference
    (breadth-first): errors multiply along a chain, so shorter chains are better. Feed
    ``list(result.values())`` to :func:`estimate_intrinsics_planar`.
    """
    adj: dict = {}
    for key, G in G_dst_src.items():
        try:
            src, dst = key
        except (TypeError, ValueError):
            raise InputError(f"keys of G_dst_src must be (src, dst) pairs, got {key!r}") from None
        Gc = check_collineations(G, name=f"G_dst_src[{key!r}]")[0]
        adj.setdefault(src, []).append((dst, Gc))
        adj.setdefault(dst, []).append((src, np.linalg.inv(Gc)))
    if reference not in adj:
        raise InputError(f"reference view {reference!r} is in no edge of the graph")
    out = {reference: np.eye(3)}
    queue = deque([reference])
    while queue:
        u = queue.popleft()
        for v, G_v_u in adj[u]:
            if v not in out:
                G = G_v_u @ out[u]
                out[v] = G / np.cbrt(np.linalg.det(G))
                queue.append(v)
    missing = [v for v in adj if v not in out]
    if missing and require_all:
        raise DegenerateGeometryError(
            f"views {missing[:20]} are not connected to the reference view {reference!r}")
    del out[reference]
    return out


# ------------------------------------------------------- all pairs jointly

@dataclass(frozen=True)
class PairwiseSelfCalibration:
    """Result of :func:`refine_intrinsics_all_pairs`.

    Attributes
    ----------
    K : (3, 3) refined intrinsics, zero skew, pixels.
    std : (4,) 1-sigma uncertainty of (fx, fy, cx, cy) in px, ``σ̂² (J^T J)^-1`` restricted
        to K (the normals marginalized), ``σ̂²`` the weighted residual variance.
    n_views : views with at least one inlier pair.
    n_pairs : inlier pairs used in the final fit (of ``n_pairs_given``).
    n_pairs_given : pairs given.
    normals : dict ``view -> (3,)`` unit plane normal in that view's camera frame.
    residual_rms : RMS of the weighted residual components of the inlier pairs.
    message : how it went.
    """

    K: np.ndarray
    std: np.ndarray
    n_views: int
    n_pairs: int
    n_pairs_given: int
    normals: dict = field(repr=False)
    residual_rms: float = 0.0
    message: str = ""


def _pair_residuals(Kn: np.ndarray, Gn: np.ndarray, p: np.ndarray, q: np.ndarray, ia: np.ndarray,
                    ib: np.ndarray) -> np.ndarray:
    """(m, 4) residuals of pairs ``x_b ~ Gn x_a``: with ``w = Ĥ (r1_a + i r2_a)``,
    ``Ĥ = K^-1 Gn K``, the Triggs ratio ``w^T w / w^H w`` (2 reals: view a's circular points
    go to the absolute conic) and ``(w . n_b) / |w|`` (2 reals: they go to the circular
    points of the plane as view b sees it). Both are dimensionless, of the order of the
    relative error of the collineation, invariant to the scales of ``Gn`` and ``K``."""
    Hhat = np.linalg.solve(Kn, Gn) @ Kn
    _, r1, r2 = plane_frame(p[ia], q[ia])
    nb, _, _ = plane_frame(p[ib], q[ib])
    a = np.einsum("mij,mj->mi", Hhat, r1)
    b = np.einsum("mij,mj->mi", Hhat, r2)
    ratio, den = _triggs_ratio(a, b)
    root = np.sqrt(den)
    return np.column_stack([ratio, np.einsum("mi,mi->m", a, nb) / root, np.einsum("mi,mi->m", b, nb) / root])


def view_normals_from_pairs(G_pairs: Mapping[tuple, np.ndarray], image_size, K) -> dict:
    """Start normals for :func:`refine_intrinsics_all_pairs`: for each view, the plane
    normal (its camera frame) on the start grid that best fits its own collineations to
    its neighbours (``G`` and ``G^-1`` of every pair it is in) with ``K`` (median residual).

    Returns dict ``view -> (3,)`` unit normal with n_z > 0.
    """
    W, H = check_image_size(image_size)
    K = check_intrinsics(K, "K")
    T, _, _ = _pixel_normalization(W, H)
    keys = list(G_pairs)
    views = sorted({v for k in keys for v in k}, key=lambda v: (str(type(v)), v))
    col = {v: i for i, v in enumerate(views)}
    ia = np.array([col[a] for a, _ in keys])
    ib = np.array([col[b] for _, b in keys])
    Gn = _normalized_collineations(check_collineations([G_pairs[k] for k in keys], name="G_pairs"), T)
    Kn = _normalized_K(K, T)
    return {v: plane_frame(*_grid_normal_of_view(Gn, ia, ib, i, Kn))[0] for i, v in enumerate(views)}


def refine_intrinsics_all_pairs(G_pairs: Mapping[tuple, np.ndarray], image_size, K_init,
                                normals_init: Mapping, weights: Mapping | None = None,
                                robust_loss: str = "soft_l1", max_nfev: int = 200) -> PairwiseSelfCalibration:
    """K refined on every pairwise collineation at once, the plane's normal in every view
    an unknown: no chaining, so no error multiplied along chains of collineations.

    The circular-point equations of the module docstring written for each pair ``(a, b)``
    with ``x_b ~ G x_a``: view a's circular points ``K (r1_a + i r2_a)`` are carried by G
    onto the absolute conic, and onto view b's own circular points (normal ``n_b``). The
    unknowns are K (fx, fy, cx, cy) and each view's normal (2 reals): ``4 + 2 V`` for ``4 m``
    equations (m pairs). Solved by ``scipy.optimize.least_squares`` with a sparse Jacobian
    (a pair touches K and two normals), robust loss, then outlier pairs (residual norm
    beyond 3.7 σ of the median pair) dropped and a plain least-squares refit.

    Parameters
    ----------
    G_pairs : mapping ``(a, b) -> (3, 3)`` with ``x_b ~ G x_a`` (pixels, any scale).
    image_size : (W, H) px.
    K_init : (3, 3) start, e.g. from :func:`estimate_intrinsics_planar` on a reference.
    normals_init : mapping ``view -> (3,)`` start normal in that view's frame (n_z > 0);
        pairs with a view missing here are left out.
    weights : optional mapping ``(a, b) -> w > 0`` (e.g. the pair's inlier count): each
        pair's residuals are scaled by ``sqrt(w / median w)``.

    Raises
    ------
    InputError for bad inputs; DegenerateGeometryError when fewer than 4 pairs remain or
    the solution's K uncertainty exceeds :data:`MAX_REL_STD`.
    """
    from scipy.sparse import lil_matrix

    W, H = check_image_size(image_size)
    K0 = check_intrinsics(K_init, "K_init")
    if robust_loss not in ROBUST_LOSSES:
        raise InputError(f"robust_loss must be one of {ROBUST_LOSSES}, got {robust_loss!r}")
    keys = [k for k in G_pairs if k[0] in normals_init and k[1] in normals_init and k[0] != k[1]]
    if len(keys) < 4:
        raise DegenerateGeometryError(f"{len(keys)} pairs with both views' normals known; at least 4 are needed")
    views = sorted({v for k in keys for v in k}, key=lambda v: (str(type(v)), v))
    col = {v: i for i, v in enumerate(views)}
    ia = np.array([col[a] for a, _ in keys])
    ib = np.array([col[b] for _, b in keys])
    T, s, _ = _pixel_normalization(W, H)
    Tinv = np.linalg.inv(T)
    Gn = _normalized_collineations(check_collineations([G_pairs[k] for k in keys], name="G_pairs"), T)
    if weights is None:
        w = np.ones(len(keys))
    else:
        w = np.array([float(weights[k]) for k in keys])
        if not np.all(np.isfinite(w) & (w > 0)):
            raise InputError("weights must be positive and finite")
        w = w / np.median(w)
    sw = np.sqrt(w)[:, None]
    N = np.array([np.asarray(normals_init[v], float) for v in views])
    if N.shape != (len(views), 3) or not np.all(N[:, 2] > 0):
        raise InputError("normals_init must be (3,) normals with a positive z component (plane in front)")
    Kn0 = _normalized_K(K0, T)
    x0 = np.concatenate([[np.log(Kn0[0, 0]), np.log(Kn0[1, 1]), Kn0[0, 2], Kn0[1, 2]],
                         N[:, 0] / N[:, 2], N[:, 1] / N[:, 2]])
    V = len(views)

    def unpack(x):
        Kn = np.array([[np.exp(x[0]), 0.0, x[2]], [0.0, np.exp(x[1]), x[3]], [0.0, 0.0, 1.0]])
        return Kn, x[4:4 + V], x[4 + V:]

    def make_fun(sel):
        def fun(x):
            Kn, p, q = unpack(x)
            return (sw[sel] * _pair_residuals(Kn, Gn[sel], p, q, ia[sel], ib[sel])).ravel()
        return fun

    def sparsity(sel):
        m = int(sel.sum())
        S = lil_matrix((4 * m, 4 + 2 * V), dtype=int)
        S[:, :4] = 1
        for k, (a, b) in enumerate(zip(ia[sel], ib[sel])):
            rows = slice(4 * k, 4 * k + 4)
            for c in (a, b):
                S[rows, 4 + c] = 1
                S[rows, 4 + V + c] = 1
        return S

    opts = dict(method="trf", x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=max_nfev)
    sel = np.ones(len(keys), dtype=bool)
    msgs = []
    x = x0
    if robust_loss != "linear":
        fun = make_fun(sel)
        for rnd in range(2):
            r0 = fun(x).reshape(-1, 4)
            f_scale = 3.0 * max(float(np.median(np.linalg.norm(r0, axis=1))) / 2.0, SIGMA_FLOOR)
            res = least_squares(fun, x, loss=robust_loss, f_scale=f_scale, jac_sparsity=sparsity(sel), **opts)
            x = res.x
            if rnd == 0:
                # A view seen in few pairs can start on the wrong branch of its normal (one
                # collineation leaves two): re-seed each view from the grid at the fitted K
                # where that fits its pairs better, then fit again.
                x, n_reseeded = _reseed_normals(x, Gn, ia, ib, V, sw, unpack)
                if n_reseeded == 0:
                    break
                msgs.append(f"re-seeded the normal of {n_reseeded} views")
        norms = np.linalg.norm(make_fun(sel)(x).reshape(-1, 4), axis=1)
        # 4 Gaussian components: the median of the norm is ~1.832 σ; 1e-3 tail at 4.3 σ.
        sigma_rob = float(np.median(norms)) / 1.832
        thr = 4.3 * max(sigma_rob, SIGMA_FLOOR)
        sel = norms <= thr
        if (~sel).any():
            msgs.append(f"rejected {int((~sel).sum())} of {len(keys)} pairs (residual > {thr:.1e})")
        if sel.sum() < 4:
            raise DegenerateGeometryError(f"only {int(sel.sum())} of {len(keys)} pairs agree on one camera and one plane")
    fun = make_fun(sel)
    final = least_squares(fun, x, loss="linear", jac_sparsity=sparsity(sel), **opts)
    x = final.x
    r = final.fun
    used = np.unique(np.concatenate([ia[sel], ib[sel]]))
    Kn, p, q = unpack(x)
    K = Tinv @ Kn
    K[1, 0] = K[2, 0] = K[2, 1] = 0.0
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # A configuration that does not determine K lets the fit slide to a trivial solution
    # (f -> 0 makes every Euclidean homography the identity): refuse what no camera is.
    if not (0 <= cx <= W - 1 and 0 <= cy <= H - 1 and all(_GRID_F[0] * s <= f <= _GRID_F[-1] * s for f in (fx, fy))):
        raise DegenerateGeometryError(
            f"the {int(sel.sum())} pairs do not determine K: the fit went to an implausible camera "
            f"(fx {fx:.3g}, fy {fy:.3g}, cx {cx:.1f}, cy {cy:.1f} for a {W}x{H} image): views of one pose, "
            f"motions parallel to the plane or rotations about its normal or the optical axis only")
    # Only the views still in some pair carry information on their normal.
    J = final.jac.tocsc() if hasattr(final.jac, "tocsc") else final.jac
    cols = np.concatenate([np.arange(4), 4 + used, 4 + V + used])
    J = J[:, cols]
    JtJ = np.asarray((J.T @ J).todense() if hasattr(J, "todense") else J.T @ J)
    dof = r.size - len(cols)
    sigma2 = float(r @ r) / max(dof, 1)
    cov = np.linalg.pinv(JtJ)[:4, :4]
    scale = np.array([fx, fy, s, s])
    std = np.sqrt(np.maximum(np.diag(cov), 0.0) * max(sigma2, SIGMA_FLOOR ** 2)) * scale
    rel = std / np.array([fx, fy, fx, fy])
    if not np.all(rel <= MAX_REL_STD):
        raise DegenerateGeometryError(
            f"the {int(sel.sum())} pairs do not determine K: 1-sigma relative uncertainty {np.round(rel, 4).tolist()} "
            f"> {MAX_REL_STD} (fx, fy, cx, cy)")
    n_all, _, _ = plane_frame(p, q)
    normals = {views[i]: n_all[i] for i in used}
    msgs.append(f"{int(sel.sum())} pairs, {len(used)} views; residual rms {np.sqrt(np.mean(r ** 2)):.2e}")
    return PairwiseSelfCalibration(K=K, std=std, n_views=len(used), n_pairs=int(sel.sum()),
                                   n_pairs_given=len(keys), normals=normals,
                                   residual_rms=float(np.sqrt(np.mean(r ** 2))), message="; ".join(msgs))


def _reseed_normals(x, Gn, ia, ib, V, sw, unpack):
    """Per view, the better of its fitted normal and the grid's best at the fitted K, by
    the summed residual norm of its pairs (the other views' normals as fitted)."""
    Kn, p, q = unpack(x)
    p, q = p.copy(), q.copy()
    n_changed = 0
    for v in range(V):
        rows = np.flatnonzero((ia == v) | (ib == v))
        if not len(rows):
            continue
        pg, qg = _grid_normal_of_view(Gn, ia, ib, v, Kn)

        def cost(pv, qv):
            pp, qq = p.copy(), q.copy()
            pp[v], qq[v] = pv, qv
            r = sw[rows] * _pair_residuals(Kn, Gn[rows], pp, qq, ia[rows], ib[rows])
            return float(np.sum(np.linalg.norm(r, axis=1)))

        if cost(pg, qg) < 0.5 * cost(p[v], q[v]):
            p[v], q[v] = pg, qg
            n_changed += 1
    return np.concatenate([x[:4], p, q]), n_changed


# ------------------------------------------------------- synthetic ground truth

def sweep_pose(rng: np.random.Generator, distance_m=(0.35, 0.55), max_tilt_deg: float = 25.0,
               target_jitter_m: float = 0.05) -> np.ndarray:
    """``T_world_cam`` of a random workspace-sweep view of the plane ``z = 0`` (world).

    The camera looks at a point of the plane within ``target_jitter_m`` of the origin from
    a distance in ``distance_m``, its optical axis tilted from the plane normal by up to
    ``max_tilt_deg`` (uniform in angle, any azimuth), with any roll.
    """
    target = np.array([*rng.uniform(-target_jitter_m, target_jitter_m, 2), 0.0])
    dist = rng.uniform(*distance_m)
    tilt = np.deg2rad(rng.uniform(0.0, max_tilt_deg))
    az = rng.uniform(0, 2 * np.pi)
    d = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
    z = -d
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    roll = rng.uniform(0, 2 * np.pi)
    x = np.cos(roll) * x + np.sin(roll) * np.cross(z, x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = target + dist * d
    return T


def plane_collineations(K: np.ndarray, image_size, T_world_cams: Sequence[np.ndarray],
                        rng: np.random.Generator | None = None, noise_px: float = 0.0,
                        n_points: int = 60, margin_px: float = 10.0) -> list[np.ndarray]:
    """Collineations ``G_i_0`` of the plane ``z = 0`` from view 0 to views 1..m, by DLT.

    ``n_points`` pixels drawn uniformly in view 0 are back-projected onto the plane and
    projected into view i; those inside image i (at least 8) get Gaussian noise of
    ``noise_px`` in both images and :func:`~relaynav.geometry.homography.fit_homography_dlt`
    gives ``G_i_0``. Raises :class:`DegenerateGeometryError` if a view sees fewer than 8.
    """
    from relaynav.geometry.camera import project_points
    from relaynav.geometry.homography import fit_homography_dlt

    rng = np.random.default_rng(0) if rng is None else rng
    W, H = check_image_size(image_size)
    T0 = T_world_cams[0]
    x0 = rng.uniform([margin_px, margin_px], [W - 1 - margin_px, H - 1 - margin_px], size=(n_points, 2))
    rays_cam = np.column_stack([x0, np.ones(n_points)]) @ np.linalg.inv(K).T
    rays = rays_cam @ T0[:3, :3].T
    lam = -T0[2, 3] / rays[:, 2]
    P = T0[:3, 3] + lam[:, None] * rays
    out = []
    for i, T in enumerate(T_world_cams[1:], start=1):
        xi, zi = project_points(K, T, P)
        ok = (zi > 0) & np.all(np.isfinite(xi), axis=1)
        ok &= (xi[:, 0] >= 0) & (xi[:, 0] <= W - 1) & (xi[:, 1] >= 0) & (xi[:, 1] <= H - 1)
        if ok.sum() < 8:
            raise DegenerateGeometryError(f"view {i} sees only {int(ok.sum())} of the plane points")
        a = x0[ok] + noise_px * rng.normal(size=(ok.sum(), 2))
        b = xi[ok] + noise_px * rng.normal(size=(ok.sum(), 2))
        out.append(fit_homography_dlt(a, b))
    return out


__all__ = ["SelfCalibration", "estimate_intrinsics_planar", "PairwiseSelfCalibration",
           "refine_intrinsics_all_pairs", "view_normals_from_pairs", "collineations_to_reference",
           "plane_frame", "sweep_pose", "plane_collineations", "check_collineations", "check_image_size", "SIGMA_FLOOR", "MAX_REL_STD"]
