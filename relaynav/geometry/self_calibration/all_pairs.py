"""K refined on every pairwise collineation of a view graph at once.

Each view's plane normal is an unknown, so no collineation is chained and no error is
multiplied along a chain (compare :mod:`.view_graph` + :mod:`.planar`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from relaynav.errors import DegenerateGeometryError, InputError
from relaynav.geometry.camera import check_intrinsics
from relaynav.geometry.self_calibration.model import (GRID_F, MAX_REL_STD, ROBUST_LOSSES, SIGMA_FLOOR,
                                                      check_collineations, check_image_size,
                                                      euclidean_homographies, grid_normal_of_view,
                                                      normalized_collineations, normalized_K, pixel_K,
                                                      pixel_normalization, plane_frame, triggs_ratio)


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


def pair_residuals(Kn: np.ndarray, Gn: np.ndarray, p: np.ndarray, q: np.ndarray, ia: np.ndarray,
                   ib: np.ndarray) -> np.ndarray:
    """(m, 4) residuals of pairs ``x_b ~ Gn x_a``: with ``w = Ĥ (r1_a + i r2_a)``,
    ``Ĥ = K^-1 Gn K``, the Triggs ratio ``w^T w / w^H w`` (2 reals: view a's circular points
    go to the absolute conic) and ``(w . n_b) / |w|`` (2 reals: they go to the circular
    points of the plane as view b sees it). Both are dimensionless, of the order of the
    relative error of the collineation, invariant to the scales of ``Gn`` and ``K``."""
    Hhat = euclidean_homographies(Gn, Kn)
    _, r1, r2 = plane_frame(p[ia], q[ia])
    nb, _, _ = plane_frame(p[ib], q[ib])
    a = np.einsum("mij,mj->mi", Hhat, r1)
    b = np.einsum("mij,mj->mi", Hhat, r2)
    ratio, den = triggs_ratio(a, b)
    root = np.sqrt(den)
    return np.column_stack([ratio, np.einsum("mi,mi->m", a, nb) / root, np.einsum("mi,mi->m", b, nb) / root])


def _view_index(keys) -> tuple[list, np.ndarray, np.ndarray]:
    """(views sorted, ia, ib): each pair's two views as indices into ``views``."""
    views = sorted({v for k in keys for v in k}, key=lambda v: (str(type(v)), v))
    col = {v: i for i, v in enumerate(views)}
    return views, np.array([col[a] for a, _ in keys]), np.array([col[b] for _, b in keys])


def view_normals_from_pairs(G_pairs: Mapping[tuple, np.ndarray], image_size, K) -> dict:
    """Start normals for :func:`refine_intrinsics_all_pairs`: for each view, the plane
    normal (its camera frame) on the start grid that best fits its own collineations to
    its neighbours (``G`` and ``G^-1`` of every pair it is in) with ``K`` (median residual).

    Returns dict ``view -> (3,)`` unit normal with n_z > 0.
    """
    W, H = check_image_size(image_size)
    K = check_intrinsics(K, "K")
    T, _, _ = pixel_normalization(W, H)
    keys = list(G_pairs)
    views, ia, ib = _view_index(keys)
    Gn = normalized_collineations(check_collineations([G_pairs[k] for k in keys], name="G_pairs"), T)
    Kn = normalized_K(K, T)
    return {v: plane_frame(*grid_normal_of_view(Gn, ia, ib, i, Kn))[0] for i, v in enumerate(views)}


@dataclass(frozen=True, eq=False)
class _PairProblem:
    """The pairs in normalized pixels: ``Gn`` (m, 3, 3) with ``x_b ~ Gn x_a`` for views
    ``views[ia]``, ``views[ib]``; ``sw`` (m, 1) residual weights. Parameters: log fx, log
    fy, cx, cy (normalized), then p (V,) and q (V,) of every view's normal."""

    keys: list
    views: list
    ia: np.ndarray
    ib: np.ndarray
    Gn: np.ndarray
    sw: np.ndarray

    @property
    def V(self) -> int:
        return len(self.views)

    def unpack(self, x):
        Kn = np.array([[np.exp(x[0]), 0.0, x[2]], [0.0, np.exp(x[1]), x[3]], [0.0, 0.0, 1.0]])
        return Kn, x[4:4 + self.V], x[4 + self.V:]

    def fun(self, sel):
        def fun(x):
            Kn, p, q = self.unpack(x)
            return (self.sw[sel] * pair_residuals(Kn, self.Gn[sel], p, q, self.ia[sel], self.ib[sel])).ravel()
        return fun

    def sparsity(self, sel):
        """A pair's 4 residuals touch K and its two views' normals."""
        V = self.V
        S = lil_matrix((4 * int(sel.sum()), 4 + 2 * V), dtype=int)
        S[:, :4] = 1
        for k, (a, b) in enumerate(zip(self.ia[sel], self.ib[sel])):
            rows = slice(4 * k, 4 * k + 4)
            for c in (a, b):
                S[rows, 4 + c] = 1
                S[rows, 4 + V + c] = 1
        return S


def _pair_problem(G_pairs, normals_init, weights, T) -> tuple[_PairProblem, np.ndarray]:
    """The checked problem and its start parameters (``normals_init`` as (p, q))."""
    keys = [k for k in G_pairs if k[0] in normals_init and k[1] in normals_init and k[0] != k[1]]
    if len(keys) < 4:
        raise DegenerateGeometryError(f"{len(keys)} pairs with both views' normals known; at least 4 are needed")
    views, ia, ib = _view_index(keys)
    Gn = normalized_collineations(check_collineations([G_pairs[k] for k in keys], name="G_pairs"), T)
    if weights is None:
        w = np.ones(len(keys))
    else:
        w = np.array([float(weights[k]) for k in keys])
        if not np.all(np.isfinite(w) & (w > 0)):
            raise InputError("weights must be positive and finite")
        w = w / np.median(w)
    N = np.array([np.asarray(normals_init[v], float) for v in views])
    if N.shape != (len(views), 3) or not np.all(N[:, 2] > 0):
        raise InputError("normals_init must be (3,) normals with a positive z component (plane in front)")
    return _PairProblem(keys, views, ia, ib, Gn, np.sqrt(w)[:, None]), N[:, :2] / N[:, 2:]


def _reseed_normals(x, prob: _PairProblem):
    """Per view, the better of its fitted normal and the grid's best at the fitted K, by
    the summed residual norm of its pairs (the other views' normals as fitted)."""
    Kn, p, q = prob.unpack(x)
    p, q = p.copy(), q.copy()
    ia, ib, Gn, sw = prob.ia, prob.ib, prob.Gn, prob.sw
    n_changed = 0
    for v in range(prob.V):
        rows = np.flatnonzero((ia == v) | (ib == v))
        if not len(rows):
            continue
        pg, qg = grid_normal_of_view(Gn, ia, ib, v, Kn)

        def cost(pv, qv):
            pp, qq = p.copy(), q.copy()
            pp[v], qq[v] = pv, qv
            r = sw[rows] * pair_residuals(Kn, Gn[rows], pp, qq, ia[rows], ib[rows])
            return float(np.sum(np.linalg.norm(r, axis=1)))

        if cost(pg, qg) < 0.5 * cost(p[v], q[v]):
            p[v], q[v] = pg, qg
            n_changed += 1
    return np.concatenate([x[:4], p, q]), n_changed


def _robust_fit(prob: _PairProblem, x: np.ndarray, robust_loss: str, opts: dict):
    """Robust fits (re-seeding the normals once), then the outlier pairs dropped:
    ``(x, sel (m,) bool inliers, messages)``."""
    sel = np.ones(len(prob.keys), dtype=bool)
    msgs = []
    fun = prob.fun(sel)
    for rnd in range(2):
        r0 = fun(x).reshape(-1, 4)
        f_scale = 3.0 * max(float(np.median(np.linalg.norm(r0, axis=1))) / 2.0, SIGMA_FLOOR)
        res = least_squares(fun, x, loss=robust_loss, f_scale=f_scale, jac_sparsity=prob.sparsity(sel), **opts)
        x = res.x
        if rnd == 0:
            # A view seen in few pairs can start on the wrong branch of its normal (one
            # collineation leaves two): re-seed each view from the grid at the fitted K
            # where that fits its pairs better, then fit again.
            x, n_reseeded = _reseed_normals(x, prob)
            if n_reseeded == 0:
                break
            msgs.append(f"re-seeded the normal of {n_reseeded} views")
    norms = np.linalg.norm(prob.fun(sel)(x).reshape(-1, 4), axis=1)
    # 4 Gaussian components: the median of the norm is ~1.832 σ; 1e-3 tail at 4.3 σ.
    sigma_rob = float(np.median(norms)) / 1.832
    thr = 4.3 * max(sigma_rob, SIGMA_FLOOR)
    sel = norms <= thr
    n = len(prob.keys)
    if (~sel).any():
        msgs.append(f"rejected {int((~sel).sum())} of {n} pairs (residual > {thr:.1e})")
    if sel.sum() < 4:
        raise DegenerateGeometryError(f"only {int(sel.sum())} of {n} pairs agree on one camera and one plane")
    return x, sel, msgs


def _k_std(final, used: np.ndarray, V: int, K: np.ndarray, s: float) -> np.ndarray:
    """(4,) px std of fx, fy, cx, cy: ``σ̂² (J^T J)^+`` restricted to K, over the columns
    of the views still in some pair (only they carry information on their normal)."""
    r = final.fun
    J = final.jac.tocsc() if hasattr(final.jac, "tocsc") else final.jac
    cols = np.concatenate([np.arange(4), 4 + used, 4 + V + used])
    J = J[:, cols]
    JtJ = np.asarray((J.T @ J).todense() if hasattr(J, "todense") else J.T @ J)
    dof = r.size - len(cols)
    sigma2 = float(r @ r) / max(dof, 1)
    cov = np.linalg.pinv(JtJ)[:4, :4]
    scale = np.array([K[0, 0], K[1, 1], s, s])
    return np.sqrt(np.maximum(np.diag(cov), 0.0) * max(sigma2, SIGMA_FLOOR ** 2)) * scale


def refine_intrinsics_all_pairs(G_pairs: Mapping[tuple, np.ndarray], image_size, K_init,
                                normals_init: Mapping, weights: Mapping | None = None,
                                robust_loss: str = "soft_l1", max_nfev: int = 200) -> PairwiseSelfCalibration:
    """K refined on every pairwise collineation at once, the plane's normal in every view
    an unknown: no chaining, so no error multiplied along chains of collineations.

    The circular-point equations of the package docstring written for each pair ``(a, b)``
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
    K_init : (3, 3) start, e.g. from
        :func:`~relaynav.geometry.self_calibration.planar.estimate_intrinsics_planar` on a
        reference.
    normals_init : mapping ``view -> (3,)`` start normal in that view's frame (n_z > 0);
        pairs with a view missing here are left out.
    weights : optional mapping ``(a, b) -> w > 0`` (e.g. the pair's inlier count): each
        pair's residuals are scaled by ``sqrt(w / median w)``.

    Raises
    ------
    InputError for bad inputs; DegenerateGeometryError when fewer than 4 pairs remain or
    the solution's K uncertainty exceeds :data:`MAX_REL_STD`.
    """
    W, H = check_image_size(image_size)
    K0 = check_intrinsics(K_init, "K_init")
    if robust_loss not in ROBUST_LOSSES:
        raise InputError(f"robust_loss must be one of {ROBUST_LOSSES}, got {robust_loss!r}")
    T, s, _ = pixel_normalization(W, H)
    prob, pq0 = _pair_problem(G_pairs, normals_init, weights, T)
    V = prob.V
    Kn0 = normalized_K(K0, T)
    x = np.concatenate([[np.log(Kn0[0, 0]), np.log(Kn0[1, 1]), Kn0[0, 2], Kn0[1, 2]], pq0[:, 0], pq0[:, 1]])

    opts = dict(method="trf", x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=max_nfev)
    sel = np.ones(len(prob.keys), dtype=bool)
    msgs = []
    if robust_loss != "linear":
        x, sel, msgs = _robust_fit(prob, x, robust_loss, opts)
    final = least_squares(prob.fun(sel), x, loss="linear", jac_sparsity=prob.sparsity(sel), **opts)
    r = final.fun
    used = np.unique(np.concatenate([prob.ia[sel], prob.ib[sel]]))
    Kn, p, q = prob.unpack(final.x)
    K = pixel_K(Kn, T)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # A configuration that does not determine K lets the fit slide to a trivial solution
    # (f -> 0 makes every Euclidean homography the identity): refuse what no camera is.
    if not (0 <= cx <= W - 1 and 0 <= cy <= H - 1 and all(GRID_F[0] * s <= f <= GRID_F[-1] * s for f in (fx, fy))):
        raise DegenerateGeometryError(
            f"the {int(sel.sum())} pairs do not determine K: the fit went to an implausible camera "
            f"(fx {fx:.3g}, fy {fy:.3g}, cx {cx:.1f}, cy {cy:.1f} for a {W}x{H} image): views of one pose, "
            f"motions parallel to the plane or rotations about its normal or the optical axis only")
    std = _k_std(final, used, V, K, s)
    rel = std / np.array([fx, fy, fx, fy])
    if not np.all(rel <= MAX_REL_STD):
        raise DegenerateGeometryError(
            f"the {int(sel.sum())} pairs do not determine K: 1-sigma relative uncertainty {np.round(rel, 4).tolist()} "
            f"> {MAX_REL_STD} (fx, fy, cx, cy)")
    n_all, _, _ = plane_frame(p, q)
    normals = {prob.views[i]: n_all[i] for i in used}
    msgs.append(f"{int(sel.sum())} pairs, {len(used)} views; residual rms {np.sqrt(np.mean(r ** 2)):.2e}")
    return PairwiseSelfCalibration(K=K, std=std, n_views=len(used), n_pairs=int(sel.sum()),
                                   n_pairs_given=len(prob.keys), normals=normals,
                                   residual_rms=float(np.sqrt(np.mean(r ** 2))), message="; ".join(msgs))
