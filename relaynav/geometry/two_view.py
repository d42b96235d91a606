"""Two-view geometry of a positioning task: from matched points to ``(A0, γ0, ζ)`` (spec §2).

The initial (start) image is the destination of the collineation and the desired (goal)
image its source: ``x^0 ~ G0 x^f`` (spec section 1). Everything the planner needs is
gathered in a frozen :class:`TwoViewGeometry`:

- ``A0`` the collineation at infinity, ``γ0`` the epipole in the start image (with the
  scale that makes ``G0 = A0 + γ0 (K^-T n)^T``), ``L0 = log A0``;
- the scaled depths ``ζ^0``, ``ζ^f`` of every matched point (planar or not);
- which decomposition was kept, by which rule and how clearly.

The pure rotation and pure translation cases are detected from ``G0`` alone (tests that
do not depend on K) and computed without K for the image trajectories (paper §3.2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.errors import DegenerateGeometryError, InputError, PlanningError, PointsBehindCameraError
from relaynav.geometry.camera import check_intrinsics, normalize_points, to_homogeneous
from relaynav.geometry.homography import (
    check_normal_prior,
    CollineationEstimate,
    HomographySolution,
    check_matched_points,
    decompose_homography,
    estimate_collineation,
    euclidean_homography,
    scaled_depths,
)
from relaynav.geometry.rotation_power import RotationLikePower, rotation_like_power
from relaynav.geometry.rotations import nearest_rotation, rotvec_from_matrix
from relaynav.geometry.se3 import skew

MOTIONS = ("auto", "general", "rotation", "translation", "none")

#: the rejected decomposition's median parallax residual must exceed the kept one's by
#: this factor for the parallax rule to decide.
PARALLAX_MARGIN = 5.0

#: relative tolerance of the K-free motion tests on ``Ĝ0 - I`` (singular value ratios).
MOTION_RANK_TOL = 2e-3

#: on exact data: the motion tests' tolerance in multiples of the fit's residual (Hartley units).
MOTION_NOISE_FACTOR = 10.0

#: the motion tests' smallest tolerance (the double-precision floor of a DLT fit).
MOTION_TOL_FLOOR = 1e-9


@dataclass(frozen=True)
class DecompositionChoice:
    """How the decomposition of ``Ĥ0`` was chosen (spec section 2, step 2).

    rule : "unique" (one admissible solution), "parallax" (off-plane points decided),
        "normal_prior" (the caller's prior decided), "undecided" (nothing decided: the
        solution whose normal is closest to the goal's optical axis was kept), or
        "not_needed" (pure rotation / translation: no decomposition used).
    margin : how clearly: for "parallax" the ratio of the rejected solution's median
        residual to the kept one's; for "normal_prior" the difference of their angles to
        the prior in degrees; inf for "unique"; 1.0 when undecided.
    """

    rule: str
    margin: float
    n_candidates: int
    message: str


@dataclass(frozen=True)
class TwoViewGeometry:
    """Geometry between the start (destination) and goal (source) images.

    Attributes
    ----------
    motion : "general", "rotation", "translation" or "none" (what the plan uses; "none":
        start = goal, a constant plan).
    motion_detected : what the K-free test on G0 found.
    G0 : (3, 3) collineation ``x^0 ~ G0 x^f``, scaled so ``G0 = A0 + γ0 (K^-T n)^T``.
    A0 : (3, 3) collineation at infinity ``K̂ R0 K̂^-1`` (det 1).
    L0 : (3, 3) ``log A0`` (similar to a skew matrix).
    gamma0 : (3,) ``K̂ b̄0``.
    R0 : (3, 3) rotation goal frame -> start frame (``X = R0 X_f + b0``), with K̂.
    b0_scaled : (3,) ``b0 / d^f``.
    n : (3,) plane normal in the goal frame, or None (pure rotation without a prior).
    zeta_start, zeta_goal : (n,) scaled depths ``Z / d^f`` of every point.
    plane_inliers : (n,) bool, points of the dominant plane.
    homography_rms_px : RMS transfer error of the plane points.
    depth_residual_px : (n,) residual of each point's depth solve, in px.
    choice : the decomposition choice.
    power : for "rotation" and "none", the power ``A0^s`` the plan uses (K-free but at a
        half turn; ``A0`` is its ``P(1)``), else None (``A0^s = exp(s L0)`` in closed form).
    """

    motion: str
    motion_detected: str
    G0: np.ndarray
    A0: np.ndarray
    L0: np.ndarray
    gamma0: np.ndarray
    R0: np.ndarray
    b0_scaled: np.ndarray
    n: np.ndarray | None
    zeta_start: np.ndarray
    zeta_goal: np.ndarray
    plane_inliers: np.ndarray
    homography_rms_px: float
    depth_residual_px: np.ndarray
    choice: DecompositionChoice
    power: RotationLikePower | None = None

    @property
    def c0_scaled(self) -> np.ndarray:
        """(3,) start camera centre in the goal frame, divided by ``d^f``: ``-R0^T b̄0``."""
        return -self.R0.T @ self.b0_scaled

    @property
    def theta0_rad(self) -> float:
        """Rotation angle between start and goal, rad."""
        return float(np.linalg.norm(rotvec_from_matrix(self.R0)))


def _hartley(x_px: np.ndarray) -> np.ndarray:
    """3x3 similarity moving (n, 2) points to zero mean and mean distance sqrt(2)."""
    mean = x_px.mean(axis=0)
    sc = np.sqrt(2.0) / max(np.sqrt(((x_px - mean) ** 2).sum(axis=1)).mean(), 1e-12)
    return np.array([[sc, 0.0, -sc * mean[0]], [0.0, sc, -sc * mean[1]], [0.0, 0.0, 1.0]])


def motion_tolerance(x_ref_px: np.ndarray | None, rms_px: float | None, tol: float = MOTION_RANK_TOL) -> float:
    """The K-free motion tests' tolerance for a collineation fitted to ``rms_px``.

    :data:`MOTION_RANK_TOL` bounds it (noisy image points); on exact data the tests are
    made at the data's own precision (``MOTION_NOISE_FACTOR`` times the residual in
    Hartley-normalized coordinates, at least ``MOTION_TOL_FLOOR``), so that a small
    translation beside a rotation is not taken for a pure rotation.
    """
    if rms_px is None or x_ref_px is None or len(x_ref_px) < 2:
        return tol
    sc = _hartley(np.asarray(x_ref_px, dtype=float))[0, 0]
    return float(min(tol, max(MOTION_TOL_FLOOR, MOTION_NOISE_FACTOR * sc * rms_px)))


def detect_motion(G0: np.ndarray, x_ref_px: np.ndarray | None = None, tol: float = MOTION_RANK_TOL) -> str:
    """Classify a collineation as "none", "rotation", "translation" or "general" without K.

    With ``Ĝ = G0 / det(G0)^(1/3)``: no motion gives ``Ĝ = I``; a pure rotation gives
    ``Ĝ - I = K (R - I) K^-1`` of rank 2 with eigenvalues of ``Ĝ`` on the unit circle; a
    pure translation gives ``G0 / α0 = I + γ n'^T``, a double eigenvalue 1, ``G0/α0 - I``
    of rank 1 and ``det(G0 / α0) = d^0 / d^f > 0`` (the plane in front of both cameras: a
    half turn ``G0 ∝ K diag(-1, -1, 1) K^-1`` is also "identity plus rank 1", with
    determinant -1). These are similarity invariants: the answer does not depend on K.
    The tests are made on ``T G0 T^-1`` with ``T`` the Hartley normalization of the points
    ``x_ref_px`` ((n, 2), optional), since in raw pixels the entries of G0 differ by
    1e3-1e5 and a rank test there is meaningless; ``tol`` is their relative tolerance
    (see :func:`motion_tolerance`).
    """
    if x_ref_px is not None and len(x_ref_px) >= 2:
        T = _hartley(np.asarray(x_ref_px, dtype=float))
        G0 = T @ G0 @ np.linalg.inv(T)
    Gh = G0 / np.cbrt(np.linalg.det(G0))
    s = np.linalg.svd(Gh - np.eye(3), compute_uv=False)
    if s[0] < tol:
        return "none"
    alpha = _translation_scale(G0)
    if alpha is not None and np.linalg.det(G0 / alpha) > 0:
        s_t = np.linalg.svd(G0 / alpha - np.eye(3), compute_uv=False)
        eig = np.sort(np.abs(np.linalg.eigvals(G0 / alpha) - 1.0))
        if s_t[1] < tol * max(s_t[0], 1e-12) and eig[1] < tol:
            return "translation"
    eig = np.linalg.eigvals(Gh)
    if s[2] < tol * s[0] and np.max(np.abs(np.abs(eig) - 1.0)) < tol:
        return "rotation"
    return "general"


def _translation_scale(G0: np.ndarray) -> float | None:
    """α0: the real root of ``2α^3 - T0 α^2 + D0 = 0`` making ``G0/α - I`` closest to rank 1.

    (paper §3.2: with ``G0 = α (I + γ n'^T)``, trace ``T0 = α(3 + s)``, det ``D0 = α^3 (1 + s)``.)
    """
    roots = np.roots([2.0, -np.trace(G0), 0.0, np.linalg.det(G0)])
    best, best_ratio = None, np.inf
    for r in roots:
        if abs(r.imag) > 1e-9 * max(1.0, abs(r)) or abs(r.real) < 1e-12:
            continue
        s = np.linalg.svd(G0 / r.real - np.eye(3), compute_uv=False)
        ratio = s[1] / max(s[0], 1e-300)
        if ratio < best_ratio:
            best, best_ratio = float(r.real), ratio
    return best


def _parallax_residual_px(sol: HomographySolution, K: np.ndarray, x_start: np.ndarray,
                          x_goal: np.ndarray) -> np.ndarray:
    """(k,) distance of ``x^0`` to the line through ``A x^f`` and ``γ`` (spec §2, step 2)."""
    A = K @ sol.R @ np.linalg.inv(K)
    gamma = K @ sol.b_scaled
    lines = np.cross(to_homogeneous(x_goal) @ A.T, gamma)
    norm = np.linalg.norm(lines[:, :2], axis=1)
    return np.abs(np.einsum("ij,ij->i", lines, to_homogeneous(x_start))) / np.maximum(norm, 1e-300)


def _choose_solution(sols, K, x_start, x_goal, inliers, normal_prior):
    if len(sols) == 1:
        return sols[0], DecompositionChoice("unique", np.inf, 1, "one admissible decomposition")
    off = ~inliers
    if off.sum() >= 2:
        med = np.array([np.median(_parallax_residual_px(s, K, x_start[off], x_goal[off])) for s in sols])
        order = np.argsort(med)
        best, second = med[order[0]], med[order[1]]
        margin = second / max(best, 1e-12)
        # The wrong solution is off by pixels, the right one by noise (spec §2): decide on
        # the ratio (noise puts a floor under the right one), above a numerical floor.
        if second > 1e-6 and margin > PARALLAX_MARGIN:
            return sols[order[0]], DecompositionChoice(
                "parallax", float(margin), len(sols),
                f"off-plane parallax of {int(off.sum())} points: residual {best:.3g} px "
                f"vs {second:.3g} px for the other solution")
    if normal_prior is not None:
        prior = check_normal_prior(normal_prior)
        ang = np.array([np.degrees(np.arccos(np.clip(s.n @ prior, -1, 1))) for s in sols])
        order = np.argsort(ang)
        return sols[order[0]], DecompositionChoice(
            "normal_prior", float(ang[order[1]] - ang[order[0]]), len(sols),
            f"normal prior: kept normal {ang[order[0]]:.1f} deg from it, "
            f"rejected one {ang[order[1]]:.1f} deg")
    # Nothing decides: keep the most fronto-parallel plane and say so.
    order = np.argsort([-s.n[2] for s in sols])
    return sols[order[0]], DecompositionChoice(
        "undecided", 1.0, len(sols),
        f"{len(sols)} decompositions remain and nothing decides (no off-plane parallax, no "
        "normal prior): kept the one whose normal is closest to the goal optical axis")


def estimate_two_view_geometry(x_start_px, x_goal_px, K, *, normal_prior=None, motion: str = "auto",
                               plane_mask=None, threshold_px: float = 1.0) -> TwoViewGeometry:
    """Everything spec section 2 derives from two images' matched points.

    Parameters
    ----------
    x_start_px, x_goal_px : (n, 2) matched pixel coordinates, n >= 4 (planar and
        off-plane points mixed; the dominant plane is found robustly).
    K : (3, 3) intrinsics estimate K̂.
    normal_prior : optional (3,) plane normal in the goal frame, to break the
        two-fold ambiguity of a planar decomposition.
    motion : "auto" (detect from G0), "general", "rotation" or "translation".
    plane_mask : optional (n,) bool, the points known to be on the reference plane.
    threshold_px : inlier threshold of the robust collineation.
    """
    if motion not in MOTIONS:
        raise InputError(f"unknown motion {motion!r}; expected one of {', '.join(MOTIONS)}")
    K = check_intrinsics(K)
    x0, xf = check_matched_points(x_start_px, x_goal_px, "x_start", "x_goal")
    est: CollineationEstimate = estimate_collineation(xf, x0, threshold_px=threshold_px, plane_mask=plane_mask)
    inl = est.inlier_mask
    G = est.G_dst_src
    detected = detect_motion(G, xf, tol=motion_tolerance(xf[inl], est.rms_px))
    # A pure rotation maps every point, planar or not, with one collineation.
    if detected in ("rotation", "none") and inl.mean() < 0.9:
        detected = "general"
    use = detected if motion == "auto" else motion
    Kinv = np.linalg.inv(K)
    m0, mf = normalize_points(x0, K), normalize_points(xf, K)
    power = None
    if use == "general":
        H = euclidean_homography(G, K, mf[inl], m0[inl])
        sols = decompose_homography(H, mf[inl], m0[inl])
        if not np.any(sols[0].b_scaled):
            # H is a rotation: nothing to decompose, the start and goal centres coincide.
            if motion == "general":
                raise PlanningError("forced general motion, but the collineation is a pure rotation "
                                    "(no translation): plan it as a rotation")
            use = "rotation"

    if use in ("rotation", "none"):
        power = rotation_like_power(G, K)
        A0, L0 = power.A, power.L
        gamma0 = np.zeros(3)
        R0 = nearest_rotation(Kinv @ A0 @ K)
        b0 = np.zeros(3)
        n = None
        if normal_prior is not None:
            n = np.asarray(normal_prior, float) / np.linalg.norm(normal_prior)
        # Depth is not observable under pure rotation: points at depth d^f in the goal
        # view (zeta^f = 1) unless a normal prior places them on the plane.
        zeta_f = np.ones(len(x0)) if n is None else 1.0 / (mf @ n)
        y = to_homogeneous(xf) @ A0.T
        zeta_0 = zeta_f * np.einsum("ij,ij->i", to_homogeneous(x0), y) / np.einsum("ij,ij->i", to_homogeneous(x0), to_homogeneous(x0))
        resid = np.linalg.norm((zeta_0[:, None] * to_homogeneous(x0) - zeta_f[:, None] * y)[:, :2], axis=1) / zeta_f
        if use == "none":
            message = "start = goal: a constant plan (no motion to plan)"
        elif power.half_turn:
            u = rotvec_from_matrix(R0) / np.pi
            message = (f"pure rotation: A0 = G0 / det(G0)^(1/3); a half turn, both geodesics optimal: took "
                       f"the axis u = ({u[0]:.4f}, {u[1]:.4f}, {u[2]:.4f}) whose largest component is positive "
                       "(the sense of rotation from K)")
        else:
            message = "pure rotation: A0 = G0 / det(G0)^(1/3), no K needed"
        choice = DecompositionChoice("not_needed", np.inf, 0, message)
        G0s = A0
    elif use == "translation":
        alpha = _translation_scale(G)
        if alpha is None:
            raise PlanningError("forced pure translation, but G0 has no real scale root: not a translation")
        E = G / alpha - np.eye(3)  # = γ n'^T, n' = K^-T n
        U, s, Vt = np.linalg.svd(E)
        A0 = np.eye(3)
        L0 = np.zeros((3, 3))
        R0 = np.eye(3)
        if s[0] < 1e-12:
            gamma0, n = np.zeros(3), np.array([0.0, 0.0, 1.0])
        else:
            # Fix the split of γ n'^T with |n| = |K̂^T n'| = 1 and the plane in front.
            n_dir = K.T @ Vt[0]
            c = 1.0 / np.linalg.norm(n_dir)
            n = c * n_dir
            gamma0 = U[:, 0] * s[0] / c
            if np.mean(mf[inl] @ n > 0) < 0.5:
                n, gamma0 = -n, -gamma0
        b0 = Kinv @ gamma0
        G0s = np.eye(3) + np.outer(gamma0, Kinv.T @ n)
        zeta_0, zeta_f, resid = scaled_depths(A0, gamma0, x0, xf)
        choice = DecompositionChoice("not_needed", np.inf, 0,
                                     "pure translation: G0 / alpha0 - I = gamma0 n'^T, no K needed for the image path")
    else:
        sol, choice = _choose_solution(sols, K, x0, xf, inl, normal_prior)
        R0, b0, n = sol.R, sol.b_scaled, sol.n
        A0 = K @ R0 @ Kinv
        L0 = K @ skew(rotvec_from_matrix(R0)) @ Kinv
        gamma0 = K @ b0
        G0s = K @ H @ Kinv
        zeta_0, zeta_f, resid = scaled_depths(A0, gamma0, x0, xf)

    if use not in ("rotation", "none"):
        # Points with no parallax relative to A0 (on the baseline): their depth solve is
        # singular; plane points then take the plane's own depth (ζ^f = 1 / n^T m^f).
        bad = ~np.isfinite(zeta_0) | ~np.isfinite(zeta_f)
        if np.any(bad & inl) and n is not None:
            zf_plane = 1.0 / (mf @ n)
            y = to_homogeneous(xf) @ G0s.T
            idx = bad & inl
            zeta_f = np.where(idx, zf_plane, zeta_f)
            zeta_0 = np.where(idx, zf_plane * y[:, 2], zeta_0)
            resid = np.where(idx, 0.0, resid)
            bad = ~np.isfinite(zeta_0) | ~np.isfinite(zeta_f)
        if np.any(bad):
            raise PlanningError(f"the depth of points {np.flatnonzero(bad)[:10].tolist()} is undetermined "
                                "(no parallax: they lie on the baseline)")
    behind = (zeta_0 <= 0) | (zeta_f <= 0)
    if np.any(behind):
        rows = np.flatnonzero(behind)
        raise PointsBehindCameraError(
            f"{int(behind.sum())} of {len(x0)} points are behind a camera after decomposition "
            f"(rows {rows[:10].tolist()}): a wrong decomposition or wrong matches", rows.tolist())
    return TwoViewGeometry(
        motion=use, motion_detected=detected, G0=G0s, A0=A0, L0=L0, gamma0=gamma0, R0=R0,
        b0_scaled=b0, n=n, zeta_start=zeta_0, zeta_goal=zeta_f, plane_inliers=inl,
        homography_rms_px=est.rms_px, depth_residual_px=resid, choice=choice, power=power)


__all__ = ["DecompositionChoice", "TwoViewGeometry", "detect_motion", "estimate_two_view_geometry",
           "DegenerateGeometryError"]
