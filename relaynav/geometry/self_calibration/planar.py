"""K from the collineations of one plane to one reference view, and when to refuse it.

:func:`estimate_intrinsics_planar` solves the circular-point equations of the package
docstring (:mod:`relaynav.geometry.self_calibration`) for K and the plane's normal in
view 0, drops outlier views, refits, and refuses an estimate that the views do not
determine (its 1-sigma uncertainty above ``max_rel_std``) or that no camera is
(principal point outside the image).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.optimize import least_squares
from scipy.stats import chi2

from relaynav.errors import DegenerateGeometryError, InputError
from relaynav.geometry.camera import check_intrinsics
from relaynav.geometry.self_calibration.model import (GRID_F, MAX_REL_STD, ROBUST_LOSSES, SIGMA_FLOOR,
                                                      best_grid_normal, check_collineations, check_image_size,
                                                      euclidean_homographies, normalized_collineations,
                                                      normalized_K, pixel_K, pixel_normalization, plane_frame,
                                                      view_residuals)

#: A view's residual norm, for 2 Gaussian components of std σ, exceeds 3.717 σ with
#: probability 1e-3 (sqrt(-2 ln 1e-3)): views beyond that are outliers.
OUTLIER_CHI_2DOF = float(np.sqrt(-2.0 * np.log(1e-3)))

#: Median of the norm of a 2-D standard Gaussian (Rayleigh): sqrt(2 ln 2).
_RAYLEIGH_MEDIAN = float(np.sqrt(2.0 * np.log(2.0)))

#: A collineation moves the circular points when the sine of the (complex, projective)
#: angle between I_0 and G I_0 exceeds this (reported in refusal messages only).
MOVE_TOL = 1e-3

#: Bound of the log focal lengths (normalized units) inside the solver.
_LOG_F_LIMIT = 12.0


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


# ------------------------------------------------------------------------ the model

@dataclass(frozen=True)
class _Model:
    """Which intrinsics are unknown: ``square`` imposes fx = fy; ``pp_n`` fixes the
    principal point (normalized coordinates) instead of estimating it."""

    square: bool = False
    pp_n: tuple | None = None

    @property
    def n_k(self) -> int:
        return (1 if self.square else 2) + (0 if self.pp_n is not None else 2)

    @property
    def n_par(self) -> int:
        return self.n_k + 2

    @property
    def m_min(self) -> int:
        """Fewest collineations for an over-determined system (2 m > n_par)."""
        return self.n_par // 2 + 1

    def k_index(self) -> list:
        """Parameter index of fx, fy, cx, cy (None where fixed)."""
        nf = 1 if self.square else 2
        ic = [None, None] if self.pp_n is not None else [nf, nf + 1]
        return [0, 0 if self.square else 1, *ic]

    def names(self) -> list:
        f = ["log f"] if self.square else ["log fx", "log fy"]
        c = [] if self.pp_n is not None else ["cx", "cy"]
        return f + c + ["normal p", "normal q"]

    def describe(self) -> str:
        f = "fx = fy" if self.square else "fx, fy"
        return f + (", cx, cy" if self.pp_n is None else " (principal point fixed)")

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, float, float]:
        """Normalized K and the normal parameters (p, q) from the parameter vector."""
        # log f clipped to f in 6e-6 .. 1.6e5 image sizes: a solve that wanders off along
        # an undetermined direction must not overflow (the refusal rules then judge it).
        fx = np.exp(np.clip(x[0], -_LOG_F_LIMIT, _LOG_F_LIMIT))
        fy = fx if self.square else np.exp(np.clip(x[1], -_LOG_F_LIMIT, _LOG_F_LIMIT))
        j = 1 if self.square else 2
        if self.pp_n is None:
            cx, cy = x[j], x[j + 1]
            j += 2
        else:
            cx, cy = self.pp_n
        p, q = x[j], x[j + 1]
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), p, q

    def pack(self, Kn: np.ndarray, p: float, q: float) -> np.ndarray:
        f = [np.log(np.sqrt(Kn[0, 0] * Kn[1, 1]))] if self.square else [np.log(Kn[0, 0]), np.log(Kn[1, 1])]
        c = [] if self.pp_n is not None else [Kn[0, 2], Kn[1, 2]]
        return np.array(f + c + [p, q])

    def residual_fun(self, Gn: np.ndarray):
        def fun(x):
            Kn, p, q = self.unpack(x)
            _, r1, r2 = plane_frame(p, q)
            try:
                r = view_residuals(euclidean_homographies(Gn, Kn), r1, r2).ravel()
            except np.linalg.LinAlgError:
                r = np.ones(2 * len(Gn))  # |r| <= 1 (module doc): the worst residual
            return np.where(np.isfinite(r), r, 1.0)
        return fun


def _model_of(W: int, H: int, square_pixels: bool, principal_point) -> _Model:
    """The unknowns for the caller's options (``principal_point`` checked, normalized)."""
    pp_n = None
    if principal_point is not None:
        try:
            cpx = np.asarray(principal_point, dtype=float).reshape(2)
        except (TypeError, ValueError):
            raise InputError(f"principal_point must be (cx, cy) in px, got {principal_point!r}") from None
        if not (np.all(np.isfinite(cpx)) and 0 <= cpx[0] <= W - 1 and 0 <= cpx[1] <= H - 1):
            raise InputError(f"principal_point {cpx.tolist()} is not inside the {W}x{H} image")
        _, s, c0 = pixel_normalization(W, H)
        pp_n = tuple(((cpx - c0) / s).tolist())
    return _Model(square=bool(square_pixels), pp_n=pp_n)


# ------------------------------------------------------------------------ the starts

def _grid_start(Gn: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Principal point at the centre, square pixels, best f and normal on a grid."""
    best = (np.inf, None)
    for f in GRID_F:
        Kn = np.diag([f, f, 1.0])
        p, q, c = best_grid_normal(Gn, Kn)
        if c < best[0]:
            best = (c, (Kn, p, q))
    return best[1]


def _starts(Gn: np.ndarray, T: np.ndarray, mdl: _Model, K_init) -> list[tuple[str, np.ndarray]]:
    """The caller's ``K_init`` with its best grid normal (if given), then the grid start."""
    starts: list[tuple[str, np.ndarray]] = []
    if K_init is not None:
        Kn0 = normalized_K(check_intrinsics(K_init, "K_init"), T)
        p0, q0, _ = best_grid_normal(Gn, Kn0)
        if mdl.pp_n is not None:
            Kn0[0, 2], Kn0[1, 2] = mdl.pp_n
        starts.append(("K_init", mdl.pack(Kn0, p0, q0)))
    Kg, pg, qg = _grid_start(Gn)
    starts.append(("grid", mdl.pack(Kg, pg, qg)))
    return starts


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


def _median_view_residual(res) -> float:
    return float(np.median(np.linalg.norm(res.fun.reshape(-1, 2), axis=1)))


def _inlier_views(res, med: float, mdl: _Model, m: int) -> tuple[np.ndarray, list[str]]:
    """(m,) bool of the views within 3.7 σ (σ robust, from the median view), and the
    message; raises when fewer than ``mdl.m_min`` remain."""
    norms = np.linalg.norm(res.fun.reshape(-1, 2), axis=1)
    # Fitted residuals are shrunk by the fit: E r^2 = σ^2 (1 - n_par / n_eq) on average,
    # which matters with few views (5 views: a factor 0.63 on σ).
    sigma_rob = med / _RAYLEIGH_MEDIAN / np.sqrt(1.0 - mdl.n_par / (2.0 * m))
    thr = OUTLIER_CHI_2DOF * max(sigma_rob, SIGMA_FLOOR)
    inliers = norms <= thr
    msgs = []
    if (~inliers).any():
        msgs.append(f"rejected {int((~inliers).sum())} of {m} collineations "
                    f"{np.flatnonzero(~inliers)[:20].tolist()} (residual > {thr:.1e})")
    if inliers.sum() < mdl.m_min:
        raise DegenerateGeometryError(
            f"only {int(inliers.sum())} of {m} collineations agree on one camera and one plane "
            f"(residual <= {thr:.1e}); at least {mdl.m_min} are needed")
    return inliers, msgs


@dataclass(frozen=True, eq=False)
class _Refit:
    """The plain least-squares refit on the inlier views and its uncertainty.

    ``std`` (4,) px of fx, fy, cx, cy at the measured σ̂; ``rel_eff`` (4,) the relative
    uncertainty at the refusal test's σ (``sigma_eff``: 95 % upper bound, floored).
    """

    final: object
    Kn: np.ndarray
    K: np.ndarray
    p: float
    q: float
    std: np.ndarray
    rel_eff: np.ndarray
    sigma_eff: float
    singular_values: np.ndarray
    Vt: np.ndarray


def _refit(Gin: np.ndarray, x0: np.ndarray, mdl: _Model, T: np.ndarray, s: float, max_nfev: int) -> _Refit:
    final = least_squares(mdl.residual_fun(Gin), x0, loss="linear", method="trf", x_scale="jac", jac="3-point",
                          ftol=1e-14, xtol=1e-14, gtol=1e-14, max_nfev=max_nfev)
    r = final.fun
    dof = r.size - mdl.n_par
    sigma2 = float(r @ r) / dof
    _, sv, Vt = np.linalg.svd(final.jac, full_matrices=False)
    # (J^T J)^-1 by the SVD; an exactly zero singular value (e.g. every G = I) gives inf.
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv_s2 = np.where(sv > 0, 1.0 / np.maximum(sv, 1e-300) ** 2, np.inf)
        var_unit = np.array([np.sum(np.where(Vt[:, k] != 0, Vt[:, k] ** 2 * inv_s2, 0.0))
                             for k in range(Vt.shape[1])])
    Kn, p, q = mdl.unpack(final.x)
    K = pixel_K(Kn, T)
    fx, fy = K[0, 0], K[1, 1]
    # Parameter -> pixel scale factors: d fx = fx d log fx, d cx = s d cx_n (0: fixed).
    var_k = np.array([var_unit[i] if i is not None else 0.0 for i in mdl.k_index()])
    std_unit = np.sqrt(np.maximum(var_k, 0.0)) * np.array([fx, fy, s, s])
    with np.errstate(invalid="ignore"):
        std = np.where(np.isfinite(std_unit), np.sqrt(sigma2) * std_unit, np.inf)
    # The refusal test uses a one-sided 95 % upper bound of σ (σ̂² dof / χ²_dof(0.05)): with
    # few degrees of freedom σ̂ alone can be far too small (1 dof: a factor 16 at 95 %).
    sigma_eff = max(np.sqrt(sigma2 * dof / chi2.ppf(0.05, dof)), SIGMA_FLOOR)
    rel_eff = sigma_eff * std_unit / np.array([fx, fy, fx, fy])
    return _Refit(final, Kn, K, p, q, std, rel_eff, sigma_eff, sv, Vt)


# ----------------------------------------------------------------- refusal rules

def _describe_direction(v: np.ndarray, names: Sequence[str]) -> str:
    k = np.argsort(-np.abs(v))[:3]
    return ", ".join(f"{names[i]} {v[i]:+.2f}" for i in k if abs(v[i]) > 0.1)


def _undetermined_error(fit: _Refit, Gin: np.ndarray, mdl: _Model, max_rel_std: float) -> DegenerateGeometryError:
    """The refusal of an estimate the views do not determine, saying which views carry
    information (those that move the circular points) and which direction is weak."""
    worst = int(np.argmax(fit.rel_eff))
    pname = ["fx", "fy", "cx", "cy"][worst]
    sv = fit.singular_values
    cond = sv[-1] / sv[0] if sv[0] > 0 else 0.0
    _, r1, r2 = plane_frame(fit.p, fit.q)
    In = fit.Kn @ (r1 + 1j * r2)
    In /= np.linalg.norm(In)
    GI = np.einsum("mij,j->mi", Gin, In)
    GI /= np.linalg.norm(GI, axis=1, keepdims=True)
    moved = np.sqrt(np.maximum(0.0, 1.0 - np.abs(GI.conj() @ In) ** 2))
    tol = max(MOVE_TOL, OUTLIER_CHI_2DOF * fit.sigma_eff)  # not above the noise
    n_moving = int(np.sum(moved > tol))
    n_identity = int(np.sum(np.linalg.norm(Gin - np.eye(3), axis=(1, 2)) < tol))
    fx, fy, cx, cy = fit.K[0, 0], fit.K[1, 1], fit.K[0, 2], fit.K[1, 2]
    n_in = len(Gin)
    exc = DegenerateGeometryError(
        f"the {n_in} collineations do not determine K: 1-sigma uncertainty of {pname} "
        f"{100 * fit.rel_eff[worst]:.3g} % of the focal length > {100 * max_rel_std:.3g} % (at residual std "
        f"{fit.sigma_eff:.1e}, 95 % bound); Jacobian condition {cond:.1e}, weakest direction "
        f"[{_describe_direction(fit.Vt[-1], mdl.names())}]; {n_moving} of {n_in} collineations move the "
        f"plane's circular points (sine > {tol:.0e}), {n_identity} are the identity (to {tol:.0e}): views of one pose, "
        f"fronto-parallel views, motions parallel to the plane or rotations about its normal or about "
        f"the optical axis alone do not determine K (best fit, not trusted: fx {fx:.1f}, fy {fy:.1f}, "
        f"cx {cx:.1f}, cy {cy:.1f})")
    exc.rejected_K = fit.K  # for diagnostics only
    return exc


def _check_determined(fit: _Refit, Gin: np.ndarray, mdl: _Model, max_rel_std: float, W: int, H: int) -> None:
    """Raise :class:`DegenerateGeometryError` for an undetermined or implausible K."""
    if not np.all(fit.rel_eff <= max_rel_std):
        raise _undetermined_error(fit, Gin, mdl, max_rel_std)
    fx, fy, cx, cy = fit.K[0, 0], fit.K[1, 1], fit.K[0, 2], fit.K[1, 2]
    if not (0 <= cx <= W - 1 and 0 <= cy <= H - 1):
        raise DegenerateGeometryError(
            f"implausible solution: principal point ({cx:.1f}, {cy:.1f}) outside the {W}x{H} image "
            f"(fx {fx:.1f}, fy {fy:.1f}); the collineations are not of one camera and one plane")


def _check_enough_views(m: int, mdl: _Model) -> None:
    if m < mdl.m_min:
        raise DegenerateGeometryError(
            f"{m} collineations ({m + 1} images) cannot calibrate: K ({mdl.describe()}) and the plane's normal "
            f"in view 0 make {mdl.n_par} unknowns and each collineation gives 2 real equations, so at least "
            f"{mdl.m_min} collineations ({mdl.m_min + 1} images) are needed for an over-determined system"
            + (" (3 would determine the 6 unknowns exactly, leaving no redundancy to check them)"
               if mdl.n_par == 6 else ""))


# ----------------------------------------------------------------------- estimator

def estimate_intrinsics_planar(G_i_0: Sequence[np.ndarray], image_size, K_init=None,
                               square_pixels: bool = False, principal_point=None,
                               robust_loss: str = "soft_l1",
                               max_rel_std: float = MAX_REL_STD,
                               max_nfev: int = 300) -> SelfCalibration:
    """K of one camera from the collineations of one plane between views 0 and 1..m.

    Solves the circular-point equations of the package docstring for K and the plane's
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
        scale or sign. m >= 4 (m >= 3 with square pixels): see the package docstring.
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
    relaynav.geometry.self_calibration.view_graph.collineations_to_reference : chain
        pairwise collineations of a view graph to view 0.
    """
    W, H = check_image_size(image_size)
    G = check_collineations(G_i_0)
    if robust_loss not in ROBUST_LOSSES:
        raise InputError(f"robust_loss must be one of {ROBUST_LOSSES}, got {robust_loss!r}")
    if not max_rel_std > 0:
        raise InputError(f"max_rel_std must be > 0, got {max_rel_std!r}")
    m = len(G)
    T, s, _ = pixel_normalization(W, H)
    mdl = _model_of(W, H, square_pixels, principal_point)
    _check_enough_views(m, mdl)
    Gn = normalized_collineations(G, T)
    fun_all = mdl.residual_fun(Gn)

    solutions = []
    for name, x0 in _starts(Gn, T, mdl, K_init):
        res = _solve(fun_all, x0, robust_loss, max_nfev)
        solutions.append((_median_view_residual(res), name, res))
    solutions.sort(key=lambda t: t[0])
    med, start, res = solutions[0]
    msgs = ["starts: " + ", ".join(f"{n} -> median view residual {md:.2e}" for md, n, _ in solutions)
            + f"; kept {start}"]

    # Outliers, then the plain least-squares refit on the inliers.
    inliers = np.ones(m, dtype=bool)
    if robust_loss != "linear":
        inliers, more = _inlier_views(res, med, mdl, m)
        msgs += more
    Gin = Gn[inliers]
    fit = _refit(Gin, res.x, mdl, T, s, max_nfev)
    _check_determined(fit, Gin, mdl, max_rel_std, W, H)

    n_ref, r1, r2 = plane_frame(fit.p, fit.q)
    I0 = fit.K @ (r1 + 1j * r2)
    I0 = I0 / np.linalg.norm(I0)
    sv = fit.singular_values
    cond = sv[-1] / sv[0] if sv[0] > 0 else 0.0
    r = fit.final.fun
    msgs.append(f"Jacobian condition {cond:.2e}; residual rms {np.sqrt(np.mean(r ** 2)):.2e}")
    return SelfCalibration(K=fit.K, std=fit.std, n_views=int(inliers.sum()) + 1, cost=float(fit.final.cost),
                           residual_rms=float(np.sqrt(np.mean(r ** 2))), I0=I0, n_ref=n_ref,
                           converged=bool(fit.final.status > 0), start=start, message="; ".join(msgs),
                           inlier_views=inliers, singular_values=sv, square_pixels=bool(square_pixels),
                           fixed_principal_point=mdl.pp_n is not None)
