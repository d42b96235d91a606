"""The reference plane's metric distance from the camera's own displacement (spec sections 1-2).

Images alone give a plane only up to scale: the Euclidean homography of a view ``k`` to
the reference view, ``H_k = K^-1 G_k K ∝ R_k + (b_k / d) n^T`` (``X_k = R_k X_ref + b_k``,
``n`` the plane's unit normal and ``d`` its distance in the reference camera's frame),
holds ``b_k / d``, never ``b_k``. A robot that reports where its camera is supplies the
missing scale: the camera centre of view ``k`` in the reference frame, over ``d``, is
``s_k = c_k / d = -R_k^T b_k / d``, and the robot's own camera centres ``p_k`` (world
frame, m) are the same points, rigidly moved and scaled by ``d``:
``p_k = d Q s_k + p_0`` with ``Q`` the unknown rotation from the reference frame to the
world. :func:`plane_distance_from_motion` fits that similarity (Umeyama's least squares,
IEEE TPAMI 1991), the images' centres to the robot's (the robot's are the precise ones),
and returns the inverse of its scale.

:func:`plane_distance_from_translation` is the same fit for views only translated from the
reference (a probe): each view's ``b / d`` then solves a linear system of three unknowns
from its points, far more precise than a general collineation's decomposition when the
points lie in a strip (0.3 % against 3.7 % spread at 0.5 px of noise on 45 points in a
130 px strip at the image border, a 4 cm probe at 0.4 m, measured).

Only the distances between the robot's camera centres enter the fit (``Q`` and ``p_0`` are
free), so neither the world frame nor the camera's mounting rotation on the robot (the
hand-eye rotation) matters. A probe that only translates the camera moves every point of
the tool by the same vector, so for it the centres' distances are those of the flange and
even the hand-eye translation does not matter; views that also rotate would need it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.errors import DegenerateGeometryError, InputError
from relaynav.geometry.camera import check_intrinsics
from relaynav.geometry.homography import decompose_with_normal

#: the robot's camera centres must spread by at least this (m, largest distance from their
#: mean) for the fit: a rotation about the camera centre does not show the plane's distance.
MIN_BASELINE_M = 1e-3


@dataclass(frozen=True)
class PlaneDistanceEstimate:
    """Result of :func:`plane_distance_from_motion`.

    d_m : the plane's distance from the reference camera (m). std_m : its 1-sigma (m) from
    the fit's residuals along the motion (views' errors taken as independent: frames of one
    motion are correlated, so it may understate the error). n_views : views used (after outlier removal);
    n_rejected : views dropped as outliers. baseline_m : the largest distance of a used
    view's robot camera centre from their mean (m). residual_m : RMS of the fit's
    residuals per view (m: the images' centres against the robot's, times d).
    c_ref_over_d : (m, 3) the used views' camera centres in the reference frame over ``d``
    (the images' share of the fit).
    """

    d_m: float
    std_m: float
    n_views: int
    n_rejected: int
    baseline_m: float
    residual_m: float
    c_ref_over_d: np.ndarray

    @property
    def rel_std(self) -> float:
        return self.std_m / self.d_m


def camera_centres_over_distance(G_views, K: np.ndarray, normal_ref: np.ndarray) -> np.ndarray:
    """(m, 3) camera centres of the views in the reference camera's frame, over the plane distance.

    G_views : (m, 3, 3) collineations ``x_k ~ G_k x_ref`` (pixels) of the plane from the
    reference image into each view; K : (3, 3) intrinsics; normal_ref : (3,) the plane's
    normal in the reference frame (either sign: the sign flips every ``b_k / d`` and so
    only mirrors the centres, their distances stay).
    Each ``H_k = K^-1 G_k K`` is scaled to middle singular value 1 with the sign of a
    positive determinant (``det H = d_k / d > 0`` for a view on the reference camera's side
    of the plane), decomposed with the known normal (:func:`decompose_with_normal`) into
    ``(R_k, b_k / d)``, and ``c_k / d = -R_k^T b_k / d``.
    """
    K = check_intrinsics(K)
    G = np.asarray(G_views, dtype=float)
    if G.ndim != 3 or G.shape[1:] != (3, 3):
        raise InputError(f"G_views must be an (m, 3, 3) array of collineations, got shape {G.shape}")
    if not np.all(np.isfinite(G)):
        raise InputError("G_views has NaN or infinite entries")
    n = np.asarray(normal_ref, dtype=float)
    if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0:
        raise InputError(f"normal_ref must be a finite non-zero (3,) vector, got {normal_ref!r}")
    n = n / np.linalg.norm(n)
    Kinv = np.linalg.inv(K)
    out = np.empty((len(G), 3))
    for k, Gk in enumerate(G):
        H = Kinv @ Gk @ K
        sv = np.linalg.svd(H, compute_uv=False)
        if not sv[2] > 0:
            raise DegenerateGeometryError(f"G_views[{k}] is singular: not a collineation of a plane")
        H = H / sv[1]
        if np.linalg.det(H) < 0:
            H = -H
        R, b = decompose_with_normal(H, n)
        out[k] = -R.T @ b
    return out


def plane_distance_ratio(G: np.ndarray, K: np.ndarray) -> float:
    """``d_view / d_ref``: the plane's distance from the camera of a view over the reference
    camera's, from the (3, 3) collineation ``x_view ~ G x_ref`` (pixels) and K (3, 3).

    ``H = K^-1 G K`` at its true scale (middle singular value 1, spec section 1) is
    ``R + b n^T / d_ref``; the plane's points ``n^T X_ref = d_ref`` are at
    ``(R n)^T X_view = d_ref + n^T R^T b`` in the view, and ``det H = 1 + n^T R^T b / d_ref``:
    the ratio is ``|det H|``. No normal and no metric scale are needed.
    """
    K = check_intrinsics(K)
    G = np.asarray(G, dtype=float)
    if G.shape != (3, 3) or not np.all(np.isfinite(G)):
        raise InputError(f"G must be a finite (3, 3) collineation, got shape {G.shape}")
    H = np.linalg.inv(K) @ G @ K
    sv = np.linalg.svd(H, compute_uv=False)
    if not sv[2] > 0:
        raise DegenerateGeometryError("G is singular: not a collineation of a plane")
    return float(abs(np.linalg.det(H / sv[1])))


def plane_in_view(G: np.ndarray, K: np.ndarray, normal_ref: np.ndarray) -> tuple[np.ndarray, float]:
    """``(normal_view (3,), d_view / d_ref)``: the plane's normal in a view's frame and its
    distance from the view's camera over the reference camera's, from the (3, 3) collineation
    ``x_view ~ G x_ref`` (pixels), K (3, 3) and the normal in the reference frame (3,)
    (``H = R + b n^T / d_ref`` decomposed with the known normal: the view's normal is
    ``R n``; the ratio is :func:`plane_distance_ratio`)."""
    n = np.asarray(normal_ref, dtype=float)
    if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0:
        raise InputError(f"normal_ref must be a finite non-zero (3,) vector, got {normal_ref!r}")
    ratio = plane_distance_ratio(G, K)
    H = np.linalg.inv(K) @ np.asarray(G, dtype=float) @ K
    H = H / np.linalg.svd(H, compute_uv=False)[1]
    if np.linalg.det(H) < 0:
        H = -H
    R, _ = decompose_with_normal(H, n / np.linalg.norm(n))
    return R @ (n / np.linalg.norm(n)), ratio


def _similarity(P: np.ndarray, S: np.ndarray):
    """``(a, Q, t)`` minimizing ``sum |S_k - (a Q P_k + t)|^2`` over rotations Q (Umeyama).

    The images' centres ``S`` are fitted to the robot's ``P``, not the converse: the image
    noise is then in the residuals only, not in the spread the scale is divided by (which
    would shrink ``d``: 1.5 % at 0.3 px of noise on a 4 cm probe, measured)."""
    mp, ms = P.mean(axis=0), S.mean(axis=0)
    Pc, Sc = P - mp, S - ms
    U, sig, Vt = np.linalg.svd(Sc.T @ Pc)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    Q = U @ D @ Vt
    a = float(np.sum(sig * np.diag(D)) / np.sum(Pc ** 2))
    return a, Q, ms - a * Q @ mp


def _outlier_views(P: np.ndarray, S: np.ndarray, outlier_sigmas: float) -> np.ndarray:
    """(m,) bool: views whose distances to the others disagree with the rest's.

    Distances are what the fit preserves, so they are judged without it (an outlier pulls
    a least-squares fit towards itself): over the pairs at least a quarter of the largest
    robot distance apart, ``d0`` is the median of ``|P_i - P_j| / |S_i - S_j|``; a view
    is out when its median of ``| |S_i - S_j| - |P_i - P_j| / d0 |`` exceeds
    ``outlier_sigmas`` robust sigmas of all pairs'."""
    m = len(P)
    i, j = np.triu_indices(m, 1)
    dP = np.linalg.norm(P[i] - P[j], axis=1)
    dS = np.linalg.norm(S[i] - S[j], axis=1)
    use = (dP >= 0.25 * dP.max()) & (dS > 0)
    if use.sum() < 3:
        return np.zeros(m, dtype=bool)
    d0 = float(np.median(dP[use] / dS[use]))
    e = np.abs(dS - dP / d0)
    sigma = 1.4826 * float(np.median(e[use]))
    score = np.zeros(m)
    for k in range(m):
        mine = use & ((i == k) | (j == k))
        score[k] = np.median(e[mine]) if mine.any() else 0.0
    return score > max(outlier_sigmas * sigma, 1e-9 * float(np.median(dS[use])))


def _fit_distance(P: np.ndarray, S: np.ndarray, outlier_sigmas: float) -> PlaneDistanceEstimate:
    """The similarity fit of the images' centres over d (m, 3) to the robot's (m, 3), with
    outlier views left out (:func:`_outlier_views`)."""
    out = _outlier_views(P, S, outlier_sigmas)
    keep = ~out if out.sum() <= len(P) // 3 and (~out).sum() >= 3 else np.ones(len(P), dtype=bool)
    Pk, Sk = P[keep], S[keep]
    a, Q, t = _similarity(Pk, Sk)
    if not a > 0:
        raise DegenerateGeometryError(f"the images' camera centres do not follow the robot's (scale {a:.3g})")
    r = Sk - (a * Pk @ Q.T + t)  # (m, 3) residuals, in units of d
    res = np.linalg.norm(r, axis=1)
    m = int(keep.sum())
    # The scale's 1-sigma from the residuals along the motion (a sandwich estimate: the
    # decomposition's centres are less precise across the optical axis than along it, so a
    # per-component average would overstate it 2.5 times for an axial probe, measured):
    # da = sum_k (Q Pc_k) . r_k / sum_k |Pc_k|^2.
    Pc = Pk - Pk.mean(axis=0)
    u = Pc @ Q.T
    std_a = float(np.sqrt(np.sum(np.einsum("ij,ij->i", u, r) ** 2) * m / max(m - 2, 1)) / np.sum(Pc ** 2))
    d = 1.0 / a
    return PlaneDistanceEstimate(d_m=d, std_m=std_a * d * d, n_views=m, n_rejected=int((~keep).sum()),
                                 baseline_m=float(np.max(np.linalg.norm(Pk - Pk.mean(axis=0), axis=1))),
                                 residual_m=float(np.sqrt(np.mean(res ** 2))) * d, c_ref_over_d=Sk)


def plane_distance_from_motion(G_views, K: np.ndarray, T_world_cam, normal_ref: np.ndarray, *,
                               min_baseline_m: float = MIN_BASELINE_M,
                               outlier_sigmas: float = 4.0) -> PlaneDistanceEstimate:
    """The plane's metric distance from the reference camera, from views of known camera centres.

    Parameters
    ----------
    G_views : (m, 3, 3) collineations ``x_k ~ G_k x_ref`` (pixels) of the plane from the
        reference image into the m views, m >= 3.
    K : (3, 3) intrinsics (pixels).
    T_world_cam : (m, 4, 4) the camera's pose at each view as the robot reports it (its
        translation in m; only the distances between the views' camera centres are used).
    normal_ref : (3,) the plane's normal in the reference camera's frame (e.g. the planar
        self-calibration's ``n_ref``), either sign.
    min_baseline_m : the centres must spread by at least this (m) from their mean.
    outlier_sigmas : views whose distances to the others disagree by more than this many
        robust sigmas are left out (at most a third of them).

    Returns
    -------
    PlaneDistanceEstimate : ``d_m``, the inverse scale of the similarity that maps the
    robot's camera centres onto the images' centres over ``d``
    (:func:`camera_centres_over_distance`; module doc), with its 1-sigma.

    Raises
    ------
    InputError : shapes, non-finite values, fewer than 3 views.
    DegenerateGeometryError : the robot's camera did not translate (a pure rotation does not
    show the distance), or the images show no translation where the robot moved.
    """
    T = np.asarray(T_world_cam, dtype=float)
    G = np.asarray(G_views, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InputError(f"T_world_cam must be an (m, 4, 4) array of poses, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError("T_world_cam has NaN or infinite entries")
    if G.ndim != 3 or len(G) != len(T):
        raise InputError(f"G_views and T_world_cam must hold the same number of views, got shapes {G.shape} "
                         f"and {T.shape}")
    if len(T) < 3:
        raise InputError(f"{len(T)} views given; at least 3 are needed")
    if not min_baseline_m > 0:
        raise InputError(f"min_baseline_m must be positive, got {min_baseline_m!r}")
    P = T[:, :3, 3]
    baseline = float(np.max(np.linalg.norm(P - P.mean(axis=0), axis=1)))
    if baseline < min_baseline_m:
        raise DegenerateGeometryError(
            f"the robot's camera centres spread by {1e3 * baseline:.3g} mm (< {1e3 * min_baseline_m:.3g} mm): "
            "the camera did not translate, and a rotation alone does not show the plane's distance")
    S = camera_centres_over_distance(G, K, normal_ref)
    spread = np.max(np.linalg.norm(S - S.mean(axis=0), axis=1))
    if not spread > 1e-9 * baseline:
        raise DegenerateGeometryError("the images show no translation of the camera where the robot moved "
                                      f"by {1e3 * baseline:.3g} mm: no plane distance fits")
    return _fit_distance(P, S, outlier_sigmas)


def translation_over_distance(x_ref_px: np.ndarray, x_view_px: np.ndarray, K: np.ndarray,
                              normal_ref: np.ndarray, R_view_ref: np.ndarray | None = None) -> np.ndarray:
    """(3,) ``b / d``: a view's translation over the plane's distance, its rotation from the
    reference known (``X_view = R X_ref + b``).

    x_ref_px, x_view_px : (n, 2) the plane's points in both images (pixels; rows with NaN
    are left out, at least 4 needed); K : (3, 3); normal_ref : (3,) the plane's normal in
    the reference frame, towards the plane (the other sign gives ``-b / d``); R_view_ref :
    (3, 3) the rotation, default none (identity).
    ``H = R + (b / d) n^T``: each point ``m_v ∝ R m_r + (b / d)(n^T m_r)`` (normalized
    coordinates) gives ``(n^T m_r) [m_v]_x (b / d) = -m_v x R m_r``, linear in ``b / d``
    (three unknowns: far better conditioned than a general collineation's eight when the
    points lie in a strip).
    """
    K = check_intrinsics(K)
    a = np.asarray(x_ref_px, dtype=float)
    b = np.asarray(x_view_px, dtype=float)
    if a.ndim != 2 or a.shape[1] != 2 or a.shape != b.shape:
        raise InputError(f"x_ref_px and x_view_px must be (n, 2) arrays of the same shape, got {a.shape} and "
                         f"{b.shape}")
    n = np.asarray(normal_ref, dtype=float)
    if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0:
        raise InputError(f"normal_ref must be a finite non-zero (3,) vector, got {normal_ref!r}")
    ok = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    if ok.sum() < 4:
        raise DegenerateGeometryError(f"only {int(ok.sum())} points are seen in both images; at least 4 are needed")
    R = np.eye(3) if R_view_ref is None else np.asarray(R_view_ref, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise InputError(f"R_view_ref must be a finite (3, 3) rotation, got shape {R.shape}")
    Kinv = np.linalg.inv(K)
    mr = np.column_stack([a[ok], np.ones(ok.sum())]) @ Kinv.T
    mv = np.column_stack([b[ok], np.ones(ok.sum())]) @ Kinv.T
    w = mr @ (n / np.linalg.norm(n))
    mr = mr @ R.T
    # [m_v]_x for every point, (k, 3, 3)
    X = np.zeros((len(mv), 3, 3))
    X[:, 0, 1], X[:, 0, 2], X[:, 1, 2] = -mv[:, 2], mv[:, 1], -mv[:, 0]
    X[:, 1, 0], X[:, 2, 0], X[:, 2, 1] = mv[:, 2], -mv[:, 1], mv[:, 0]
    A = (w[:, None, None] * X).reshape(-1, 3)
    rhs = -np.cross(mv, mr).reshape(-1)
    u, *_ = np.linalg.lstsq(A, rhs, rcond=None)
    return u


def plane_distance_from_translation(x_ref_px: np.ndarray, x_views_px, K: np.ndarray, normal_ref: np.ndarray,
                                    T_world_cam_ref: np.ndarray, T_world_cam_views, *,
                                    min_baseline_m: float = MIN_BASELINE_M) -> PlaneDistanceEstimate:
    """The plane's metric distance from the reference camera, from views translated from it
    (a probe) whose camera poses the robot reports.

    Parameters
    ----------
    x_ref_px : (n, 2) the plane's points in the reference image (pixels, NaN: not seen).
    x_views_px : (m, n, 2) the same points in the m translated views, m >= 2.
    K : (3, 3) intrinsics. normal_ref : (3,) the plane's normal in the reference frame.
    T_world_cam_ref : (4, 4), T_world_cam_views : (m, 4, 4) the robot's camera poses.
    min_baseline_m : the views must be at least this far (m) from the reference, the
        farthest one.

    Each view's ``b_k / d`` (:func:`translation_over_distance`, with the small rotation the
    robot reports between the views, ``R_k = R_world_cam_k^T R_world_cam_ref``) puts its
    camera centre at ``c_k / d = -R_k^T b_k / d`` in the reference frame (``c_ref = 0``,
    known exactly), and the similarity fit of :func:`plane_distance_from_motion` to the
    robot's centres gives ``d``. The translation's direction need not be known. The
    rotation is the robot's, not the images' (in a strip a small rotation and a lateral
    translation look alike): an arm damped near a singularity turned its camera by 0.25 deg
    in a probe commanded as a pure translation, which, ignored, put d 8 % off (measured).
    The robot's rotation in the camera frame depends on the camera's mounting rotation, but
    for a rotation this small only at second order.

    Raises
    ------
    InputError : shapes, non-finite poses, fewer than 2 views.
    DegenerateGeometryError : the views are not translated (the robot's camera did not
    move), too few points seen.
    """
    K = check_intrinsics(K)
    xv = np.asarray(x_views_px, dtype=float)
    T_ref = np.asarray(T_world_cam_ref, dtype=float)
    Tv = np.asarray(T_world_cam_views, dtype=float)
    if xv.ndim != 3 or xv.shape[2] != 2 or len(xv) < 2:
        raise InputError(f"x_views_px must be an (m, n, 2) array with m >= 2, got shape {xv.shape}")
    if T_ref.shape != (4, 4) or Tv.shape != (len(xv), 4, 4):
        raise InputError(f"T_world_cam_ref must be (4, 4) and T_world_cam_views ({len(xv)}, 4, 4), got "
                         f"{T_ref.shape} and {Tv.shape}")
    if not (np.all(np.isfinite(T_ref)) and np.all(np.isfinite(Tv))):
        raise InputError("T_world_cam_ref or T_world_cam_views has NaN or infinite entries")
    P = np.concatenate([T_ref[None, :3, 3], Tv[:, :3, 3]])
    baseline = float(np.max(np.linalg.norm(P[1:] - P[0], axis=1)))
    if baseline < min_baseline_m:
        raise DegenerateGeometryError(
            f"the robot's camera moved {1e3 * baseline:.3g} mm at most (< {1e3 * min_baseline_m:.3g} mm): "
            "no translation, and a rotation alone does not show the plane's distance")
    S = np.zeros((len(xv) + 1, 3))
    for k, (x, T) in enumerate(zip(xv, Tv), start=1):
        R = T[:3, :3].T @ T_ref[:3, :3]  # X_view = R X_ref + b
        S[k] = -R.T @ translation_over_distance(x_ref_px, x, K, normal_ref, R)
    if not np.max(np.linalg.norm(S, axis=1)) > 1e-9:
        raise DegenerateGeometryError("the images show no translation of the camera where the robot moved "
                                      f"by {1e3 * baseline:.3g} mm: no plane distance fits")
    return _fit_distance(P, S, outlier_sigmas=4.0)


__all__ = ["MIN_BASELINE_M", "PlaneDistanceEstimate", "camera_centres_over_distance", "plane_distance_from_motion",
           "plane_distance_from_translation", "plane_distance_ratio", "plane_in_view", "translation_over_distance"]
