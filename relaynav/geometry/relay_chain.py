"""The geometry of a relay chain: links, composed homographies, one normal, poses, chain error.

A relay chain is a sequence of images ``I_0`` (start) ... ``I_N`` (goal), N >= 1, in which
consecutive images share matched points of one physical plane. Link ``i`` (1 <= i <= N)
is the pair ``(I_{i-1}, I_i)``; its collineation maps the goal side to the start side,
``x_prev ~ G_prev_next x_next`` (the convention of :mod:`relaynav.geometry.homography`).
With ``R_i`` the goal frame seen from camera ``i`` (``X_i = R_i X_f + b_i``) and
``c̄_i = -R_i^T b̄_i`` its centre in the goal frame over ``d^f`` (spec section 4):

1. each pairwise ``Ĥ_{i-1,i} = K̂^-1 G_{i-1,i} K̂`` is scaled (middle singular value 1)
   and signed on its own points (:func:`link_homography`); ``Ĥ_i = Ĥ_{i,i+1} ...
   Ĥ_{N-1,N}`` (paper eq. 37) renormalized by positive factors only
   (:func:`compose_homographies`, :func:`compose_chain` which checks ``det Ĥ_i > 0``);
2. one plane, one normal: every composed ``Ĥ_i`` is decomposed and the normal chosen by,
   in this order, off-plane parallax, consistency along the chain, a caller's prior
   (:func:`choose_normal`); then ``(R_i, b̄_i)`` with the normal fixed
   (:func:`poses_for_normal`);
3. chain error: each pair's collineation rebuilt from the chain poses is measured on the
   pair's own plane points (:func:`chain_errors`); :func:`localize_bad_link` says which
   link breaks an inconsistent chain.

Used by the relay planner (:mod:`relaynav.planning.relay`) and by the database's chains
(:mod:`relaynav.database.chain`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.errors import InputError, PlanningError
from relaynav.geometry.camera import normalize_points, to_homogeneous
from relaynav.geometry.homography import (
    check_normal_prior,
    decompose_homography,
    decompose_with_normal,
    estimate_collineation,
    euclidean_homography,
    fit_homography_dlt,
    transfer_error_px,
)

MIN_BASELINE_FOR_NORMAL = 1e-3


class ChainInconsistentError(PlanningError):
    """A pair's collineation rebuilt from the chain poses misses the pair's own points.

    ``link`` is the worst link (1..N), ``error_px`` its max transfer error, ``errors_px``
    the max transfer error of every link.
    """

    def __init__(self, message: str, link: int, error_px: float, errors_px):
        super().__init__(message)
        self.link = int(link)
        self.error_px = float(error_px)
        self.errors_px = tuple(float(e) for e in errors_px)


class ChainSignError(PlanningError):
    """``det Ĥ_i = 1 - n^T c̄_i`` is not positive: a sign flip (or the plane behind a camera).

    ``links`` lists the links (1..N) whose pairwise ``Ĥ`` has a non-positive determinant.
    """

    def __init__(self, message: str, links):
        super().__init__(message)
        self.links = tuple(int(i) for i in links)


@dataclass(frozen=True, eq=False)
class ChainLink:
    """One link ``(I_{i-1}, I_i)`` with its collineation (spec section 2, step 1).

    x_prev_px, x_next_px : (n, 2) matched points in ``I_{i-1}`` and ``I_i``.
    G_prev_next : (3, 3) ``x_prev ~ G x_next``. inliers : (n,) bool, the plane points.
    rms_px : transfer RMS of G on the inliers.
    """

    x_prev_px: np.ndarray
    x_next_px: np.ndarray
    G_prev_next: np.ndarray
    inliers: np.ndarray
    rms_px: float

    def plane_points(self):
        """``(x_prev (k, 2), x_next (k, 2))``: the link's plane points."""
        return self.x_prev_px[self.inliers], self.x_next_px[self.inliers]


def link_collineation(i: int, x_prev, x_next, G=None, plane_mask=None, threshold_px: float = 1.0) -> ChainLink:
    """Link ``i``'s collineation: estimated robustly, or the given ``G`` and its inliers.

    Raises :class:`InputError` or :class:`PlanningError` naming the link.
    """
    try:
        if G is None:
            est = estimate_collineation(x_next, x_prev, threshold_px=threshold_px, plane_mask=plane_mask)
            G, inl, rms = est.G_dst_src, est.inlier_mask, est.rms_px
        else:
            if plane_mask is None:
                err = transfer_error_px(G, x_next, x_prev)
                inl = err < threshold_px
                if inl.sum() < 4:
                    raise PlanningError(
                        f"the given G maps only {int(inl.sum())} of {len(x_prev)} points within "
                        f"{threshold_px} px (median error {np.median(err):.3g} px)")
            else:
                inl = np.asarray(plane_mask, bool)
            fit_homography_dlt(x_next[inl], x_prev[inl])  # names a degenerate configuration
            rms = float(np.sqrt(np.mean(transfer_error_px(G, x_next[inl], x_prev[inl]) ** 2)))
    except (InputError, PlanningError) as exc:
        raise type(exc)(f"link {i} (I_{i - 1} -> I_{i}): {exc}") from None
    return ChainLink(np.asarray(x_prev, float), np.asarray(x_next, float), np.asarray(G, float), inl, float(rms))


def link_homography(link: ChainLink, K: np.ndarray) -> np.ndarray:
    """Pairwise ``Ĥ_{i-1,i}``: middle singular value 1, sign with ``m_prev^T Ĥ m_next > 0``."""
    xp, xn = link.plane_points()
    return euclidean_homography(link.G_prev_next, K, normalize_points(xn, K), normalize_points(xp, K))

def middle_singular_value(H):
    return float(np.linalg.svd(H, compute_uv=False)[1])


def compose_homographies(H_pairs):
    """``(H (N+1, 3, 3), det (N+1,))``: ``Ĥ_i = Ĥ_{i,i+1} ... Ĥ_{N-1,N}`` (``Ĥ_N = I``).

    ``H_pairs``: the N correctly scaled and signed pairwise ``Ĥ_{i-1,i}``. Each product is
    renormalized by the positive factor that sets its middle singular value to 1 (exactly
    1 already with the true K); the determinants are returned unchecked.
    """
    N = len(H_pairs)
    H = np.zeros((N + 1, 3, 3))
    H[N] = np.eye(3)
    for k in range(N - 1, -1, -1):
        P = np.asarray(H_pairs[k], dtype=float) @ H[k + 1]
        H[k] = P / middle_singular_value(P)
    return H, np.linalg.det(H)


def compose_chain(H_pairs):
    """:func:`compose_homographies`, refusing a chain whose ``det Ĥ_i = 1 - n^T c̄_i <= 0``.

    Raises :class:`ChainSignError` naming the link(s) whose pairwise determinant is not
    positive (spec section 4: a sign flip otherwise yields a rotation 180 degrees wrong
    without any error).
    """
    N = len(H_pairs)
    H, det = compose_homographies(H_pairs)
    if np.any(det <= 0):
        pair_det = np.array([np.linalg.det(np.asarray(h, float)) for h in H_pairs])
        bad_links = [k + 1 for k in range(N) if pair_det[k] <= 0]
        bad_imgs = [k for k in range(N + 1) if det[k] <= 0]
        raise ChainSignError(
            f"det Ĥ_i = 1 - n^T c̄_i is not positive for images {bad_imgs} "
            f"(values {[round(float(det[k]), 6) for k in bad_imgs]}): pairwise det of link(s) "
            f"{bad_links} is not positive ({[float(pair_det[k - 1]) for k in bad_links]}); a sign flip "
            "of that link's collineation, or the plane behind a camera", bad_links)
    return H, det


def _front_fraction(sol, m_goal, m_cam):
    f_goal = float(np.mean(m_goal @ sol.n > 0))
    f_cam = float(np.mean(m_cam @ (sol.R @ sol.n) > 0))
    return min(f_goal, f_cam)


def _candidates(H, m_goal, m_cam):
    """Decompositions of a composed ``Ĥ_i`` with the plane in front of the goal and camera i."""
    sols = decompose_homography(H)
    fr = [_front_fraction(s, m_goal, m_cam) for s in sols]
    best = max(fr)
    return [s for s, f in zip(sols, fr) if f >= best - 1e-12]


def angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))))


def poses_for_normal(H, n):
    """(R (N+1,3,3), b̄ (N+1,3)) from the composed ``Ĥ_i`` with the normal fixed."""
    Np1 = len(H)
    R = np.tile(np.eye(3), (Np1, 1, 1))
    b = np.zeros((Np1, 3))
    for k in range(Np1 - 1):
        R[k], b[k] = decompose_with_normal(H[k], n)
    return R, b


def pair_geometry(R, b, n, K, i):
    """``(A, γ, d_i / d^f)`` of link i (1..N) from the chain poses (spec section 4)."""
    Kinv = np.linalg.inv(K)
    Rp = R[i - 1] @ R[i].T
    c_i = -R[i].T @ b[i]
    dr = 1.0 - n @ c_i
    A = K @ Rp @ Kinv
    gamma = K @ (b[i - 1] - Rp @ b[i]) / dr
    return A, gamma, Rp, dr


def parallax_residual_px(A, gamma, x_prev, x_next):
    lines = np.cross(to_homogeneous(x_next) @ A.T, gamma)
    norm = np.linalg.norm(lines[:, :2], axis=1)
    return np.abs(np.einsum("ij,ij->i", lines, to_homogeneous(x_prev))) / np.maximum(norm, 1e-300)


@dataclass(frozen=True)
class NormalChoice:
    n: np.ndarray
    rule: str
    margin: float
    message: str
    spread_deg: float
    n_candidates: int


def choose_normal(H, links, K, normal_prior):
    """One plane, one normal (spec sections 2 and 4): parallax, chain consistency, prior."""
    N = len(H) - 1
    m_goal = normalize_points(links[N - 1].plane_points()[1], K)
    cands = []
    for k in range(N):
        mc = [links[k].plane_points()[0]]
        if k >= 1:
            mc.append(links[k - 1].plane_points()[1])
        cands.append(_candidates(H[k], m_goal, normalize_points(np.vstack(mc), K)))
    base = [min(np.linalg.norm(s.b_scaled) for s in c) for c in cands]
    informative = [k for k in range(N) if base[k] > MIN_BASELINE_FOR_NORMAL]
    if not informative:
        raise PlanningError("no relay is translated relative to the goal: the plane normal is "
                            "not observable from the chain (pure rotations)")
    ref = max(informative, key=lambda k: base[k])
    hyps = [s.n for s in cands[ref]]
    others = [k for k in informative if k != ref]

    def closest(h, k):
        return min(cands[k], key=lambda s: angle_deg(h, s.n)).n

    cons = np.array([max((min(angle_deg(h, s.n) for s in cands[k]) for k in others), default=0.0)
                     for h in hyps])
    # Parallax of the off-plane points of every link, with the chain poses of each hypothesis.
    par = np.full(len(hyps), np.nan)
    n_off = sum(int((~lk.inliers).sum()) for lk in links)
    if n_off >= 2 and len(hyps) >= 2:
        for j, h in enumerate(hyps):
            R, b = poses_for_normal(H, h)
            res = []
            for i, lk in enumerate(links, start=1):
                off = ~lk.inliers
                if off.any():
                    A, g, _, _ = pair_geometry(R, b, h, K, i)
                    res.append(parallax_residual_px(A, g, lk.x_prev_px[off], lk.x_next_px[off]))
            par[j] = float(np.median(np.concatenate(res)))

    def finish(j, rule, margin, message):
        h = hyps[j]
        picks = [(h, base[ref])] + [(closest(h, k), base[k]) for k in others]
        n = sum(w * p for p, w in picks)
        n = n / np.linalg.norm(n)
        spread = max(angle_deg(n, p) for p, _ in picks)
        return NormalChoice(n=n, rule=rule, margin=float(margin), message=message,
                             spread_deg=spread, n_candidates=len(hyps))

    if len(hyps) == 1:
        return finish(0, "unique", np.inf, f"one admissible decomposition of Ĥ_{ref}")
    if np.all(np.isfinite(par)):
        o = np.argsort(par)
        best, second = par[o[0]], par[o[1]]
        margin = second / max(best, 1e-12)
        if second > 0.5 and margin > 3.0:
            return finish(o[0], "parallax", margin,
                          f"off-plane parallax of {n_off} points: median residual {best:.3g} px vs "
                          f"{second:.3g} px for the other normal (chain consistency {cons[o[0]]:.3g} deg "
                          f"vs {cons[o[1]]:.3g} deg)")
    if others:
        o = np.argsort(cons)
        best, second = cons[o[0]], cons[o[1]]
        margin = second / max(best, 1e-12)
        if second > 2.0 and margin > 3.0:
            return finish(o[0], "consistency", margin,
                          f"normal common to the {len(others) + 1} informative composed Ĥ_i: worst "
                          f"disagreement {best:.3g} deg vs {second:.3g} deg for the other candidate")
    if normal_prior is not None:
        prior = check_normal_prior(normal_prior)
        ang = np.array([angle_deg(h, prior) for h in hyps])
        o = np.argsort(ang)
        return finish(o[0], "normal_prior", ang[o[1]] - ang[o[0]],
                      f"normal prior: kept normal {ang[o[0]]:.1f} deg from it, rejected one {ang[o[1]]:.1f} deg")
    o = np.argsort([-h[2] for h in hyps])
    return finish(o[0], "undecided", 1.0,
                  f"{len(hyps)} normals remain and nothing decides (no clear off-plane parallax, the chain "
                  "does not disagree, no normal prior): kept the one closest to the goal optical axis")


def chain_errors(H, n, links, K):
    """Per link (max, rms) transfer error of the pair collineation rebuilt from the chain poses."""
    R, b = poses_for_normal(H, n)
    Kinv = np.linalg.inv(K)
    mx, rms = np.zeros(len(links)), np.zeros(len(links))
    for i, lk in enumerate(links, start=1):
        Gre = K @ (R[i - 1] + np.outer(b[i - 1], n)) @ np.linalg.inv(R[i] + np.outer(b[i], n)) @ Kinv
        xp, xn = lk.plane_points()
        e = transfer_error_px(Gre, xn, xp)
        mx[i - 1], rms[i - 1] = float(np.max(e)), float(np.sqrt(np.mean(e ** 2)))
    return mx, rms


def localize_bad_link(H_pairs, links, K, normal_prior):
    """Which link breaks the chain: check every window of two consecutive links alone.

    A corrupted link k makes the windows (k-1, k) and (k, k+1) inconsistent and leaves the
    others consistent. Each link scores the smallest error of the windows containing it;
    the culprit is the link whose score clearly (3x) exceeds every other link's. Returns
    (link or None, {window: error px}); None when nothing singles a link out (N = 2, or
    several corrupted links).
    """
    N = len(links)
    errs = {}
    if N < 3:
        return None, errs
    for i in range(1, N):
        sub = [links[i - 1], links[i]]
        try:
            Hs, _ = compose_chain([H_pairs[i - 1], H_pairs[i]])
            ch = choose_normal(Hs, sub, K, normal_prior)
            errs[(i, i + 1)] = float(np.max(chain_errors(Hs, ch.n, sub, K)[0]))
        except PlanningError:
            errs[(i, i + 1)] = np.inf
    score = np.array([min(e for w, e in errs.items() if k in w) for k in range(1, N + 1)])
    o = np.argsort(score)[::-1]
    if score[o[0]] > 3.0 * max(score[o[1]], 1e-9):
        return int(o[0]) + 1, errs
    return None, errs


__all__ = ["ChainInconsistentError", "ChainLink", "ChainSignError", "MIN_BASELINE_FOR_NORMAL", "NormalChoice",
           "angle_deg", "chain_errors", "choose_normal", "compose_chain", "compose_homographies",
           "link_collineation", "link_homography", "localize_bad_link", "pair_geometry", "parallax_residual_px",
           "poses_for_normal"]
