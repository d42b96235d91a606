"""Collineations between two images and their Euclidean decomposition (spec section 2).

Conventions (spec section 1): ``G`` maps pixel points of a *source* image to a
*destination* image, ``x_dst ~ G x_src``. In a positioning task the source is the goal
(desired) image and the destination the current one: ``x ~ G x^f``. The Euclidean
homography ``H = K^-1 G K = R + b̄ n^T``, where ``(R, b)`` is the pose of the source
camera frame seen from the destination frame (``X_dst = R X_src + b``), ``n`` the unit
normal of the reference plane in the source frame and ``b̄ = b / d_src``.

The one convention, everywhere in relaynav: a collineation is named by its destination
then its source, ``G_dst_src`` (``x_dst ~ G_dst_src x_src``, like kornia's
``dst_homo_src``); ``G_start_goal`` maps goal pixels to start pixels, ``G_prev_next`` a
relay link's next image to its previous one, and the matcher's ``H_b_a`` image a to image
b.

Which function does what:

- :func:`fit_homography_dlt`: the exact least-squares G of matched points (normalized
  DLT); every refit that composition depends on uses it;
- :func:`estimate_collineation`: the dominant plane of mixed points (USAC, then DLT refits
  on the consensus at the residuals' scale) -> :class:`CollineationEstimate`;
- :func:`transfer_error_px`: each point's distance to its transfer;
- :func:`euclidean_homography`: ``K^-1 G K`` with its true scale and sign;
- :func:`decompose_homography` / :func:`decompose_with_normal`: ``(R, b̄, n)`` without /
  with a known normal;
- :func:`epipole_from_parallax`, :func:`scaled_depths`: spec section 2, steps 3 and 4.

The image front ends keep OpenCV's robust search where it is part of a tuned pipeline:
:mod:`relaynav.features.matching` (USAC then a Levenberg-Marquardt refit of the guided
matches, ``H_b_a``) and :mod:`relaynav.features.tracking` (the SIFT collineation that pairs
corners, ``G_start_goal``); what they hand on is refitted here.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from relaynav.errors import DegenerateGeometryError, InputError
from relaynav.geometry.camera import check_intrinsics, to_homogeneous
from relaynav.geometry.rotations import nearest_rotation

#: smallest acceptable ratio of the two smallest singular values of the normalized DLT
#: system: below it the points do not fix a homography (collinear, coincident...).
DLT_MIN_CONDITION = 1e-7


def check_pixel_points(x_px, name: str, min_points: int = 1) -> np.ndarray:
    """Return ``x_px`` as a float64 (n, 2) array of finite pixel coordinates, or raise."""
    try:
        x = np.asarray(x_px, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} is not a numeric array: {exc}") from None
    if x.ndim != 2 or x.shape[1] != 2:
        raise InputError(f"{name} must be an (n, 2) array of pixel coordinates, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        bad = np.flatnonzero(~np.all(np.isfinite(x), axis=1))
        raise InputError(f"{name} has NaN or infinite coordinates at rows {bad[:10].tolist()}")
    if len(x) < min_points:
        raise InputError(f"{name} has {len(x)} points; at least {min_points} are needed")
    return x


def check_matched_points(x_a, x_b, name_a: str, name_b: str, min_points: int = 4):
    """Validate two (n, 2) arrays of matched pixel points with the same n >= min_points."""
    a = check_pixel_points(x_a, name_a)
    b = check_pixel_points(x_b, name_b)
    if a.shape != b.shape:
        raise InputError(f"{name_a} and {name_b} must have the same shape, got {a.shape} and {b.shape}")
    if len(a) < min_points:
        raise InputError(f"{len(a)} matched points given; at least {min_points} are needed")
    return a, b


def check_normal_prior(normal_prior) -> np.ndarray:
    """A caller's plane-normal prior as a unit (3,) vector, or :class:`InputError`."""
    prior = np.asarray(normal_prior, dtype=float)
    if prior.shape != (3,) or not np.all(np.isfinite(prior)) or np.linalg.norm(prior) == 0:
        raise InputError(f"normal_prior must be a non-zero finite 3-vector, got {normal_prior!r}")
    return prior / np.linalg.norm(prior)


def _hartley_normalization(x: np.ndarray) -> np.ndarray:
    """3x3 similarity that moves (n, 2) points to zero mean and mean distance sqrt(2)."""
    mean = x.mean(axis=0)
    dist = np.sqrt(((x - mean) ** 2).sum(axis=1)).mean()
    if dist < 1e-12:
        raise DegenerateGeometryError("all points coincide: a homography is undetermined")
    s = np.sqrt(2.0) / dist
    return np.array([[s, 0.0, -s * mean[0]], [0.0, s, -s * mean[1]], [0.0, 0.0, 1.0]])


def fit_homography_dlt(x_src_px: np.ndarray, x_dst_px: np.ndarray) -> np.ndarray:
    """Normalized DLT (Hartley): the least-squares G with ``x_dst ~ G x_src``.

    Exact to ~1e-13 px on noiseless data, where OpenCV's iterative solver stops near
    1e-5 px (spec section 2, step 1). Raises :class:`DegenerateGeometryError` when the
    points do not determine G (fewer than 4, collinear or coincident points).

    Parameters
    ----------
    x_src_px, x_dst_px : (n, 2) matched pixel coordinates, n >= 4.
    """
    x_src, x_dst = check_matched_points(x_src_px, x_dst_px, "x_src_px", "x_dst_px")
    T_src = _hartley_normalization(x_src)
    T_dst = _hartley_normalization(x_dst)
    p = to_homogeneous(x_src) @ T_src.T
    q = to_homogeneous(x_dst) @ T_dst.T
    n = len(p)
    A = np.zeros((2 * n, 9))
    A[0::2, 0:3] = p
    A[0::2, 6:9] = -q[:, 0:1] * p
    A[1::2, 3:6] = p
    A[1::2, 6:9] = -q[:, 1:2] * p
    _, s, Vt = np.linalg.svd(A, full_matrices=2 * n < 9)  # n = 4: the null vector needs the full Vt
    # With 2n >= 9 rows s has 9 values; with n = 4 it has 8 and the 9th is exactly 0.
    s_full = np.concatenate([s, np.zeros(9 - len(s))])
    condition = s_full[7] / s_full[0]
    if condition < DLT_MIN_CONDITION:
        raise DegenerateGeometryError(
            f"the {n} points do not determine a homography (collinear or coincident points; "
            f"DLT condition {condition:.2e} < {DLT_MIN_CONDITION:.0e})")
    Gn = Vt[-1].reshape(3, 3)
    G = np.linalg.inv(T_dst) @ Gn @ T_src
    return G / np.linalg.norm(G)


def transfer_error_px(G_dst_src: np.ndarray, x_src_px: np.ndarray, x_dst_px: np.ndarray) -> np.ndarray:
    """(n,) distances in px between ``G x_src`` and ``x_dst`` (inf where G x_src is at infinity)."""
    y = to_homogeneous(x_src_px) @ G_dst_src.T
    with np.errstate(divide="ignore", invalid="ignore"):
        y2 = y[:, :2] / y[:, 2:3]
    err = np.linalg.norm(y2 - x_dst_px, axis=1)
    return np.where(np.isfinite(err), err, np.inf)


@dataclass(frozen=True)
class CollineationEstimate:
    """A robustly estimated collineation ``x_dst ~ G_dst_src x_src``.

    Attributes
    ----------
    G_dst_src : (3, 3), Frobenius norm 1.
    inlier_mask : (n,) bool, the points of the dominant plane.
    rms_px : RMS transfer error of the inliers in px.
    """

    G_dst_src: np.ndarray
    inlier_mask: np.ndarray
    rms_px: float

    @property
    def n_inliers(self) -> int:
        return int(self.inlier_mask.sum())


#: the consensus refit's inlier bound in multiples of the residual scale: the 99 % quantile
#: of the norm of a 2-D Gaussian error is 3.03 sigma.
CONSENSUS_SIGMAS = 3.03

#: the consensus refit's smallest inlier bound, px (double-precision floor of a DLT fit).
CONSENSUS_FLOOR_PX = 1e-7


def _refit_on_consensus(x_src: np.ndarray, x_dst: np.ndarray, mask: np.ndarray, threshold_px: float,
                        max_rounds: int = 10):
    """Exact DLT refits on the consensus, the inlier bound shrunk to the residuals' scale.

    A fixed bound lets in off-plane points whose parallax is under it (on exact data with
    a small translation their parallax is a fraction of a pixel) and they bend the plane
    and its normal. The first fit is a least-median one; each round then refits on the inliers, estimates the residual scale
    (``sigma = median / 1.1774``, the median of a 2-D Gaussian error's norm) and keeps the
    points within ``min(threshold_px, max(CONSENSUS_SIGMAS sigma, CONSENSUS_FLOOR_PX))``;
    it stops when the set no longer changes. With noisy points the bound stays at
    ``threshold_px``; with exact ones it falls to the data's precision.
    """
    G = fit_homography_dlt(x_src[mask], x_dst[mask])
    if mask.sum() > 4:
        # Least median of squares on the consensus first: a least-squares fit spreads the
        # parallax of the off-plane points over the plane points, and trimming from it can
        # settle on a wrong set; the median fit is not moved by them (up to half the set).
        G_lmeds, _ = cv2.findHomography(x_src[mask], x_dst[mask], cv2.LMEDS)
        if G_lmeds is not None and np.all(np.isfinite(G_lmeds)):
            err_l = transfer_error_px(G_lmeds, x_src[mask], x_dst[mask])
            err_d = transfer_error_px(G, x_src[mask], x_dst[mask])
            if np.median(err_l) < np.median(err_d):
                G = G_lmeds / np.linalg.norm(G_lmeds)
    for _ in range(max_rounds):
        err = transfer_error_px(G, x_src, x_dst)
        sigma = float(np.median(err[mask])) / 1.1774
        bound = min(threshold_px, max(CONSENSUS_SIGMAS * sigma, CONSENSUS_FLOOR_PX))
        new_mask = err < bound
        if new_mask.sum() < 4 or np.array_equal(new_mask, mask):
            break
        mask = new_mask
        G = fit_homography_dlt(x_src[mask], x_dst[mask])
    return G, mask


def estimate_collineation(x_src_px, x_dst_px, threshold_px: float = 1.0,
                          plane_mask=None, seed: int = 0) -> CollineationEstimate:
    """Robust collineation of the dominant plane (spec section 2, step 1).

    OpenCV's USAC (MAGSAC++) finds the inliers of the dominant plane; the final G is
    the normalized DLT on the consensus, refitted with an inlier bound from the residuals'
    own scale (:func:`_refit_on_consensus`), never above ``threshold_px``.
    If ``plane_mask`` ((n,) bool) is given the caller knows the plane points and the
    robust search is skipped.
    """
    x_src, x_dst = check_matched_points(x_src_px, x_dst_px, "x_src_px", "x_dst_px")
    if plane_mask is not None:
        mask = np.asarray(plane_mask, dtype=bool)
        if mask.shape != (len(x_src),):
            raise InputError(f"plane_mask must have shape ({len(x_src)},), got {mask.shape}")
        if mask.sum() < 4:
            raise DegenerateGeometryError(f"plane_mask selects {int(mask.sum())} points; at least 4 are needed")
        G = fit_homography_dlt(x_src[mask], x_dst[mask])
    else:
        # The DLT check first: it names the degeneracy that OpenCV would only hide.
        fit_homography_dlt(x_src, x_dst)
        cv2.setRNGSeed(seed)
        method = getattr(cv2, "USAC_MAGSAC", cv2.RANSAC)
        G_cv, cv_mask = cv2.findHomography(x_src, x_dst, method, threshold_px,
                                           maxIters=5000, confidence=0.9999)
        if G_cv is None:
            raise DegenerateGeometryError("no homography found: the points are degenerate or too noisy")
        mask = cv_mask.ravel().astype(bool)
        if mask.sum() < 4:
            raise DegenerateGeometryError(f"only {int(mask.sum())} points agree on a plane; at least 4 are needed")
        G, mask = _refit_on_consensus(x_src, x_dst, mask, threshold_px)
    err = transfer_error_px(G, x_src[mask], x_dst[mask])
    return CollineationEstimate(G_dst_src=G, inlier_mask=mask, rms_px=float(np.sqrt(np.mean(err ** 2))))


def euclidean_homography(G_dst_src: np.ndarray, K: np.ndarray, m_src: np.ndarray,
                         m_dst: np.ndarray) -> np.ndarray:
    """``H = K^-1 G K`` with its true scale and sign (spec section 1).

    Scaled so that its middle singular value is 1, with the sign that puts the points
    in front of both cameras (``m_dst^T H m_src > 0`` for most of the given
    (n, 3) normalized points of the plane).
    """
    K = check_intrinsics(K)
    H = np.linalg.inv(K) @ G_dst_src @ K
    H = H / np.linalg.svd(H, compute_uv=False)[1]
    if np.sum(np.einsum("ij,ij->i", m_dst, m_src @ H.T) > 0) < 0.5 * len(m_src):
        H = -H
    return H


@dataclass(frozen=True)
class HomographySolution:
    """One decomposition ``H = R + b̄ n^T`` (spec section 2, step 2).

    R : (3, 3) rotation, source frame to destination frame (``X_dst = R X_src + b``).
    b_scaled : (3,) ``b / d_src``.
    n : (3,) unit plane normal in the source frame.
    front_fraction : share of the plane points in front of both cameras.
    """

    R: np.ndarray
    b_scaled: np.ndarray
    n: np.ndarray
    front_fraction: float


#: relative gap of the largest and smallest singular values of a scaled ``H`` under which it
#: is a rotation (no translation): the plane's normal is then undetermined.
ROTATION_SV_GAP = 1e-10


def _decomposition_candidates(H: np.ndarray):
    """The four ``(R, b̄, n)`` of ``H = R + b̄ n^T`` from the SVD of ``H^T H``.

    The closed form of Ma, Soatto, Košecká and Sastry (An Invitation to 3-D Vision, §5.3.3),
    which, unlike OpenCV's ``decomposeHomographyMat``, involves no angle and no division
    that vanishes at a half turn (OpenCV returns NaN for a 180° rotation with translation).
    ``H`` must have middle singular value 1 and not be a rotation.
    """
    # The SVD of H itself (not of H^T H, whose condition is squared): H^T H = V diag(σ²) V^T.
    _, sv, Vt = np.linalg.svd(H)
    V = Vt.T
    if np.linalg.det(V) < 0:
        V = -V
    s1, s3 = sv[0], sv[2]  # the middle one is 1
    v1, v2, v3 = V[:, 0], V[:, 1], V[:, 2]
    a = np.sqrt(max((1.0 - s3) * (1.0 + s3), 0.0))
    c = np.sqrt(max((s1 - 1.0) * (s1 + 1.0), 0.0))
    den = np.sqrt((s1 - s3) * (s1 + s3))
    out = []
    for u in ((a * v1 + c * v3) / den, (a * v1 - c * v3) / den):
        U = np.column_stack([v2, u, np.cross(v2, u)])
        Hv2, Hu = H @ v2, H @ u
        W = np.column_stack([Hv2, Hu, np.cross(Hv2, Hu)])
        R = nearest_rotation(W @ U.T)
        n = np.cross(v2, u)
        n = n / np.linalg.norm(n)
        b = (H - R) @ n
        out += [(R, b, n), (R, -b, -n)]
    return out


def decompose_homography(H: np.ndarray, m_src: np.ndarray | None = None,
                         m_dst: np.ndarray | None = None) -> list[HomographySolution]:
    """All physically admissible decompositions of a correctly scaled Euclidean homography.

    Up to four solutions of ``H = R + b̄ n^T`` (see :func:`_decomposition_candidates`).
    Given the plane's (n, 3) normalized points, each solution is ranked by the fraction of
    points in front of both cameras (spec section 2: with a wrong K a few border points can
    fail the test for the right solution, so rank rather than demand all); those at the
    best fraction are returned, best first. When ``H`` is a rotation (no translation) the
    normal is undetermined: one solution ``(H, 0, n)`` is returned, ``n`` the normal that
    puts the most points in front (the optical axis when no point is given).

    Raises :class:`DegenerateGeometryError` for a matrix with non-finite entries.
    """
    H = np.asarray(H, dtype=float)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)):
        raise DegenerateGeometryError(f"cannot decompose a homography with shape {H.shape} or non-finite entries")
    sv = np.linalg.svd(H, compute_uv=False)
    if sv[0] - sv[2] < ROTATION_SV_GAP * sv[1]:
        n = np.array([0.0, 0.0, 1.0])
        return [HomographySolution(R=nearest_rotation(H / sv[1]), b_scaled=np.zeros(3), n=n, front_fraction=1.0)]
    sols = []
    for R, t, nn in _decomposition_candidates(H / sv[1]):
        frac = 1.0
        if m_src is not None and m_dst is not None:
            # In front of the source camera: n^T m_src > 0 (zeta_src = 1 / n^T m_src).
            in_src = m_src @ nn > 0
            # In front of the destination: the plane there has normal R n and distance
            # d_src (1 + n^T R^T b̄); depth sign = sign((R n)^T m_dst / (1 + n^T R^T b̄)).
            d_ratio = 1.0 + nn @ R.T @ t
            in_dst = (m_dst @ (R @ nn)) * np.sign(d_ratio) > 0
            frac = float(np.mean(in_src & in_dst)) if d_ratio != 0 else 0.0
        sols.append(HomographySolution(R=R, b_scaled=t, n=nn, front_fraction=frac))
    # Deduplicate (the two pairs coincide when a singular value of H equals 1).
    unique: list[HomographySolution] = []
    for s in sols:
        if not any(np.allclose(s.R, u.R, atol=1e-9) and np.allclose(s.b_scaled, u.b_scaled, atol=1e-9)
                   and np.allclose(s.n, u.n, atol=1e-9) for u in unique):
            unique.append(s)
    best = max(s.front_fraction for s in unique)
    return [s for s in unique if s.front_fraction >= best - 1e-12]


def decompose_with_normal(H: np.ndarray, n: np.ndarray):
    """``(R, b̄)`` of ``H = R + b̄ n^T`` when the normal ``n`` is known (spec section 4).

    ``u1, u2`` orthonormal with ``u1 x u2 = n`` (this order: the other gives a reflection);
    ``R = [H u1, H u2, H u1 x H u2] [u1, u2, n]^T`` projected onto SO(3), ``b̄ = (H - R) n``.
    """
    n = np.asarray(n, dtype=float)
    n = n / np.linalg.norm(n)
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u1 = np.cross(a, n)
    u1 /= np.linalg.norm(u1)
    u2 = np.cross(n, u1)  # u1 x u2 = n
    h1, h2 = H @ u1, H @ u2
    M = np.column_stack([h1, h2, np.cross(h1, h2)]) @ np.column_stack([u1, u2, n]).T
    R = nearest_rotation(M)
    return R, (H - R) @ n


def epipole_from_parallax(G_dst_src: np.ndarray, x_src_px: np.ndarray, x_dst_px: np.ndarray) -> np.ndarray:
    """Epipole in the destination image from off-plane points (spec section 2, step 3).

    Each off-plane point gives the line ``l_i = x_dst_i x (G x_src_i)``; the epipole is
    their least-squares common point (SVD null vector). Returns a (3,) homogeneous
    vector of unit norm (sign arbitrary). Needs >= 2 points with parallax.
    """
    x_src, x_dst = check_matched_points(x_src_px, x_dst_px, "x_src_px", "x_dst_px", min_points=2)
    lines = np.cross(to_homogeneous(x_dst), to_homogeneous(x_src) @ G_dst_src.T)
    lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    _, s, Vt = np.linalg.svd(lines)
    if len(s) >= 2 and s[1] < 1e-9 * s[0]:
        raise DegenerateGeometryError("the parallax lines are all the same line: epipole undetermined")
    return Vt[-1]


def scaled_depths(A: np.ndarray, gamma: np.ndarray, x_dst_px: np.ndarray, x_src_px: np.ndarray):
    """Scaled depths of every matched point (spec section 2, step 4).

    Solves ``zeta_dst x_dst = zeta_src A x_src + gamma`` for each point by least squares
    (3 equations, 2 unknowns), vectorized over points.

    Returns ``(zeta_dst (n,), zeta_src (n,), residual_px (n,))``: depths divided by the
    source camera's plane distance, and the residual of each solve projected in px.
    """
    x = to_homogeneous(x_dst_px)
    y = to_homogeneous(x_src_px) @ A.T
    # Each point's 3x2 system [x, -y] z = gamma, solved through its SVD (batched pinv):
    # the normal equations would square the condition number, which is large for points
    # of little parallax (a small baseline), and lose half the digits of their depth.
    M = np.stack([x, -y], axis=2)
    s = np.linalg.svd(M, compute_uv=False)
    solvable = s[:, 1] > 1e-12 * np.maximum(s[:, 0], 1e-300)
    z = np.full((len(x), 2), np.nan)
    if np.any(solvable):
        z[solvable] = np.einsum("nij,j->ni", np.linalg.pinv(M[solvable]), gamma)
    zeta_dst, zeta_src = z[:, 0], z[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        resid = zeta_dst[:, None] * x - zeta_src[:, None] * y - gamma
        resid_px = np.linalg.norm(resid[:, :2], axis=1) / np.abs(zeta_dst)
    return zeta_dst, zeta_src, resid_px
