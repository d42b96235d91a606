"""The N-image relay planner (spec section 4; paper section 7).

A relay chain is a sequence of images ``I_0`` (start) ... ``I_N`` (goal), N >= 1, in which
consecutive images share matched points of one physical plane while the start and the
goal may share none. Link ``i`` (1 <= i <= N) is the pair ``(I_{i-1}, I_i)``; segment
``i`` is the planned motion from relay ``i-1`` to relay ``i``. Links and segments are
numbered 1..N everywhere (messages, :meth:`RelayPlan.segment`, :meth:`RelayPlan.segment_index`);
the tuples of :class:`RelayChainData` are 0-based: ``chain.x_prev[i - 1]`` is link ``i``.

Pipeline (spec section 4), with ``R_i`` the goal frame seen from relay camera ``i``
(``X_i = R_i X_f + b_i``), ``c̄_i = -R_i^T b̄_i`` its centre in the goal frame over ``d^f``:

1. each pairwise ``Ĥ_{i-1,i} = K̂^-1 G_{i-1,i} K̂`` is scaled (middle singular value 1)
   and signed on its own points; ``Ĥ_i = Ĥ_{i,i+1} ... Ĥ_{N-1,N}`` (paper eq. 37),
   renormalized by positive factors only; ``det Ĥ_i = 1 - n^T c̄_i > 0`` is checked;
2. one plane, one normal: every composed ``Ĥ_i`` is decomposed and the normal is chosen
   by, in this order, off-plane parallax, consistency along the chain, a caller's prior;
   then ``(R_i, b̄_i)`` with the normal fixed;
3. chain error: each pair's collineation rebuilt from the chain poses is measured on the
   pair's own plane points; a chain over the bound raises :class:`ChainInconsistentError`;
4. segments straight in the goal frame with geodesic rotation, one timing law ``q(t)`` on
   the chain's normalized arc length ``σ`` (no stop at relays);
5. per segment, the pair geometry from the chain poses, ``A = K̂ R_{i-1} R_i^T K̂^-1``,
   ``γ = K̂ (b̄_{i-1} - R_{i-1} R_i^T b̄_i) d^f / d_i``, scaled depths (spec §2 step 4) and
   the two-view image trajectory of spec §3 with ``I_i`` as the pair's goal, evaluated at
   the pair's own path parameter ``τ`` (the chain's straight segment is the pair's own
   optimal path at ``q = τ``), depths ``Ẑ = d̂_i h_3`` with ``d̂_i = d̂^f (1 - n^T c̄_i)``.

Hand-over between segments (the servo's side). Segment ``i``'s points are tracked on its
interval ``[t_{i-1}, t_i]``; they are also *predicted* on the adjacent segments ``i-1``
and ``i+1`` (the camera path there is known, and so are their depths in ``I_{i-1}`` and
``I_i``), exactly as the projection of the chain path. Around each relay ``t_i``
(0 < i < N) a window ``[t_i - h_i, t_i + h_i]`` (``h_i = min(blend/2, half of each
adjacent segment's duration)``) blends the two feature sets: the servo computes the
control twist ``T_i`` from segment i's points and their references and ``T_{i+1}`` from
segment i+1's, and commands ``(1 - w) T_i + w T_{i+1}`` with
``w = smoothstep((t - t_i + h_i) / (2 h_i))`` (:meth:`RelayPlan.handover_weight`,
:meth:`RelayPlan.handover_references`). ``w`` is C1 and both references are exact images
of the same planned camera motion, so the feed-forward parts of ``T_i`` and ``T_{i+1}``
are the same twist and the switch of feature sets adds no jump; the feedback parts
(different points, different tracking errors) are faded, not switched.

What the blending cannot remove (**disagreement with the brief/spec wording** "the camera
does not stop at relays ... so that the velocity does not jump"): the planned path is
piecewise straight through the relays, so at a relay the *direction* of the camera's
linear and angular velocity changes abruptly unless consecutive segments are aligned on
one geodesic. The single timing law only makes the *normalized speed*
``max(|v| / v_max, |ω| / ω_max)`` continuous (equal to ``Σℓ q'(t) / T``; it is the
binding limit of each segment, so the magnitude of ``v`` or ``ω`` alone can still jump
when the binding limit changes). The size of the corner jump of the planned twist is
reported in :class:`RelayDiagnostics` (``corner_jump_v``, ``corner_jump_w``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.errors import InputError, PlanningError, PointsBehindCameraError
from relaynav.geometry.camera import check_intrinsics, normalize_points, to_homogeneous
from relaynav.geometry.homography import (
    check_matched_points,
    decompose_homography,
    decompose_with_normal,
    estimate_collineation,
    euclidean_homography,
    fit_homography_dlt,
    scaled_depths,
    transfer_error_px,
)
from relaynav.geometry.rotations import matrix_from_rotvec, nearest_rotation, rotvec_from_matrix
from relaynav.geometry.se3 import skew
from relaynav.planning.timing import (check_criterion, check_normalized_time, exp_similar_to_skew, timing_dq,
                                      timing_peak, timing_q)

#: a composed ``Ĥ_i`` with ``|b̄_i|`` below this carries no information on the normal.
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


# --------------------------------------------------------------------------------------
# Input
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class RelayChainData:
    """The matched points of a relay chain ``I_0`` (start) ... ``I_N`` (goal).

    Attributes (tuples of length N; entry ``i - 1`` is link ``i`` = ``(I_{i-1}, I_i)``)
    ----------
    x_prev : (n_i, 2) pixel points of link i in ``I_{i-1}`` (the pair's start side).
    x_next : (n_i, 2) the same points in ``I_i`` (the pair's goal side).
    G : optional pairwise collineations ``x_prev ~ G x_next`` (None, or a tuple with None
        entries for the links to estimate robustly from their points).
    plane_mask : optional (n_i,) bool per link: the points known to be on the plane. By
        default the plane points of a link are the inliers of its collineation (robust
        estimate, or the given ``G`` within ``threshold_px``).
    """

    x_prev: tuple
    x_next: tuple
    G: tuple | None = None
    plane_mask: tuple | None = None

    def __post_init__(self):
        xp, xn = tuple(self.x_prev), tuple(self.x_next)
        if len(xp) < 1:
            raise InputError("a relay chain needs at least one link (N >= 1)")
        if len(xp) != len(xn):
            raise InputError(f"x_prev has {len(xp)} links and x_next {len(xn)}: they must match")
        pts_p, pts_n = [], []
        for i, (a, b) in enumerate(zip(xp, xn), start=1):
            try:
                a, b = check_matched_points(a, b, f"x_prev of link {i}", f"x_next of link {i}")
            except InputError as exc:
                raise InputError(f"link {i} (I_{i - 1} -> I_{i}): {exc}") from None
            a.setflags(write=False)
            b.setflags(write=False)
            pts_p.append(a)
            pts_n.append(b)
        object.__setattr__(self, "x_prev", tuple(pts_p))
        object.__setattr__(self, "x_next", tuple(pts_n))
        N = len(pts_p)
        G = self.G
        if G is not None:
            G = tuple(G)
            if len(G) != N:
                raise InputError(f"G has {len(G)} entries for {N} links")
            out = []
            for i, g in enumerate(G, start=1):
                if g is None:
                    out.append(None)
                    continue
                g = np.array(g, dtype=float)
                if g.shape != (3, 3) or not np.all(np.isfinite(g)) or abs(np.linalg.det(g)) < 1e-300:
                    raise InputError(f"G of link {i} must be a finite invertible 3x3 matrix")
                g.setflags(write=False)
                out.append(g)
            object.__setattr__(self, "G", tuple(out))
        M = self.plane_mask
        if M is not None:
            M = tuple(M)
            if len(M) != N:
                raise InputError(f"plane_mask has {len(M)} entries for {N} links")
            out = []
            for i, m in enumerate(M, start=1):
                if m is None:
                    out.append(None)
                    continue
                m = np.array(m, dtype=bool)
                if m.shape != (len(pts_p[i - 1]),):
                    raise InputError(f"plane_mask of link {i} must have shape ({len(pts_p[i - 1])},), got {m.shape}")
                if m.sum() < 4:
                    raise InputError(f"plane_mask of link {i} selects {int(m.sum())} points; at least 4 are needed")
                m.setflags(write=False)
                out.append(m)
            object.__setattr__(self, "plane_mask", tuple(out))

    @property
    def n_links(self) -> int:
        """N, the number of links (images minus one)."""
        return len(self.x_prev)

    def link(self, i: int):
        """``(x_prev, x_next, G or None, plane_mask or None)`` of link ``i`` in 1..N."""
        if not 1 <= i <= self.n_links:
            raise InputError(f"link index {i} out of range 1..{self.n_links}")
        G = None if self.G is None else self.G[i - 1]
        m = None if self.plane_mask is None else self.plane_mask[i - 1]
        return self.x_prev[i - 1], self.x_next[i - 1], G, m


# --------------------------------------------------------------------------------------
# Geometry of the chain
# --------------------------------------------------------------------------------------

def _middle_sv(H):
    return float(np.linalg.svd(H, compute_uv=False)[1])


def _sign_and_scale(G, K, x_prev, x_next, inliers):
    """Pairwise ``Ĥ_{i-1,i}``: middle singular value 1, sign with ``m_prev^T Ĥ m_next > 0``."""
    return euclidean_homography(G, K, normalize_points(x_next[inliers], K), normalize_points(x_prev[inliers], K))


def compose_chain(H_pairs):
    """Compose correctly scaled and signed pairwise ``Ĥ_{i-1,i}`` (list of N) into ``Ĥ_i``.

    Returns ``(H (N+1, 3, 3), det (N+1,))`` with ``Ĥ_i = Ĥ_{i,i+1} ... Ĥ_{N-1,N}``
    (``Ĥ_N = I``), each renormalized by the positive factor that sets its middle singular
    value to 1 (exactly 1 already with the true K). Raises :class:`ChainSignError`
    naming the link(s) whose pairwise determinant is not positive when a composed
    ``det Ĥ_i = 1 - n^T c̄_i`` is not positive (spec section 4: a sign flip otherwise yields
    a rotation 180 degrees wrong without any error).
    """
    N = len(H_pairs)
    H = np.zeros((N + 1, 3, 3))
    H[N] = np.eye(3)
    for k in range(N - 1, -1, -1):
        P = np.asarray(H_pairs[k], dtype=float) @ H[k + 1]
        H[k] = P / _middle_sv(P)
    det = np.linalg.det(H)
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


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))))


def _poses_for_normal(H, n):
    """(R (N+1,3,3), b̄ (N+1,3)) from the composed ``Ĥ_i`` with the normal fixed."""
    Np1 = len(H)
    R = np.tile(np.eye(3), (Np1, 1, 1))
    b = np.zeros((Np1, 3))
    for k in range(Np1 - 1):
        R[k], b[k] = decompose_with_normal(H[k], n)
    return R, b


def _pair_geometry(R, b, n, K, i):
    """``(A, γ, d_i / d^f)`` of link i (1..N) from the chain poses (spec section 4)."""
    Kinv = np.linalg.inv(K)
    Rp = R[i - 1] @ R[i].T
    c_i = -R[i].T @ b[i]
    dr = 1.0 - n @ c_i
    A = K @ Rp @ Kinv
    gamma = K @ (b[i - 1] - Rp @ b[i]) / dr
    return A, gamma, Rp, dr


def _parallax_px(A, gamma, x_prev, x_next):
    lines = np.cross(to_homogeneous(x_next) @ A.T, gamma)
    norm = np.linalg.norm(lines[:, :2], axis=1)
    return np.abs(np.einsum("ij,ij->i", lines, to_homogeneous(x_prev))) / np.maximum(norm, 1e-300)


@dataclass(frozen=True)
class _NormalChoice:
    n: np.ndarray
    rule: str
    margin: float
    message: str
    spread_deg: float
    n_candidates: int


def _choose_normal(H, links, K, normal_prior):
    """One plane, one normal (spec sections 2 and 4): parallax, chain consistency, prior."""
    N = len(H) - 1
    m_goal = normalize_points(links[N - 1]["x_next"][links[N - 1]["inl"]], K)
    cands = []
    for k in range(N):
        mc = [links[k]["x_prev"][links[k]["inl"]]]
        if k >= 1:
            mc.append(links[k - 1]["x_next"][links[k - 1]["inl"]])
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
        return min(cands[k], key=lambda s: _angle_deg(h, s.n)).n

    cons = np.array([max((min(_angle_deg(h, s.n) for s in cands[k]) for k in others), default=0.0)
                     for h in hyps])
    # Parallax of the off-plane points of every link, with the chain poses of each hypothesis.
    par = np.full(len(hyps), np.nan)
    n_off = sum(int((~lk["inl"]).sum()) for lk in links)
    if n_off >= 2 and len(hyps) >= 2:
        for j, h in enumerate(hyps):
            R, b = _poses_for_normal(H, h)
            res = []
            for i, lk in enumerate(links, start=1):
                off = ~lk["inl"]
                if off.any():
                    A, g, _, _ = _pair_geometry(R, b, h, K, i)
                    res.append(_parallax_px(A, g, lk["x_prev"][off], lk["x_next"][off]))
            par[j] = float(np.median(np.concatenate(res)))

    def finish(j, rule, margin, message):
        h = hyps[j]
        picks = [(h, base[ref])] + [(closest(h, k), base[k]) for k in others]
        n = sum(w * p for p, w in picks)
        n = n / np.linalg.norm(n)
        spread = max(_angle_deg(n, p) for p, _ in picks)
        return _NormalChoice(n=n, rule=rule, margin=float(margin), message=message,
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
        prior = np.asarray(normal_prior, dtype=float)
        if prior.shape != (3,) or not np.all(np.isfinite(prior)) or np.linalg.norm(prior) == 0:
            raise InputError(f"normal_prior must be a non-zero finite 3-vector, got {normal_prior!r}")
        ang = np.array([_angle_deg(h, prior) for h in hyps])
        o = np.argsort(ang)
        return finish(o[0], "normal_prior", ang[o[1]] - ang[o[0]],
                      f"normal prior: kept normal {ang[o[0]]:.1f} deg from it, rejected one {ang[o[1]]:.1f} deg")
    o = np.argsort([-h[2] for h in hyps])
    return finish(o[0], "undecided", 1.0,
                  f"{len(hyps)} normals remain and nothing decides (no clear off-plane parallax, the chain "
                  "does not disagree, no normal prior): kept the one closest to the goal optical axis")


def _chain_errors(H, n, links, K):
    """Per link (max, rms) transfer error of the pair collineation rebuilt from the chain poses."""
    R, b = _poses_for_normal(H, n)
    Kinv = np.linalg.inv(K)
    mx, rms = np.zeros(len(links)), np.zeros(len(links))
    for i, lk in enumerate(links, start=1):
        Gre = K @ (R[i - 1] + np.outer(b[i - 1], n)) @ np.linalg.inv(R[i] + np.outer(b[i], n)) @ Kinv
        e = transfer_error_px(Gre, lk["x_next"][lk["inl"]], lk["x_prev"][lk["inl"]])
        mx[i - 1], rms[i - 1] = float(np.max(e)), float(np.sqrt(np.mean(e ** 2)))
    return mx, rms


def _localize_bad_link(H_pairs, links, K, normal_prior):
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
            ch = _choose_normal(Hs, sub, K, normal_prior)
            errs[(i, i + 1)] = float(np.max(_chain_errors(Hs, ch.n, sub, K)[0]))
        except PlanningError:
            errs[(i, i + 1)] = np.inf
    score = np.array([min(e for w, e in errs.items() if k in w) for k in range(1, N + 1)])
    o = np.argsort(score)[::-1]
    if score[o[0]] > 3.0 * max(score[o[1]], 1e-9):
        return int(o[0]) + 1, errs
    return None, errs


# --------------------------------------------------------------------------------------
# Evaluation helpers
# --------------------------------------------------------------------------------------

def _inverse_q(sigma, criterion):
    sigma = np.asarray(sigma, dtype=float)
    if criterion == "energy":
        return sigma.copy()
    # inverse of 3t^2 - 2t^3 on [0, 1]
    return 0.5 - np.sin(np.arcsin(np.clip(1.0 - 2.0 * sigma, -1.0, 1.0)) / 3.0)


def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


@dataclass(frozen=True, eq=False)
class _Timing:
    criterion: str
    sigma: np.ndarray  # (N+1,) normalized arc length at the relays
    t: np.ndarray  # (N+1,) normalized time at the relays

    def check_t(self, t):
        return check_normalized_time(t)

    def index(self, t1):
        """Segment (1..N) of each time: ``t_{i-1} <= t < t_i``, t = 1 in segment N."""
        N = len(self.t) - 1
        return np.clip(np.searchsorted(self.t, t1, side="right"), 1, N)

    def tau(self, t1, j):
        """``τ`` and ``dτ/dt`` of segment ``j`` ((m,) ints) at times t1 (any times)."""
        s0, s1 = self.sigma[j - 1], self.sigma[j]
        q = timing_q(t1, self.criterion)
        dq = timing_dq(t1, self.criterion)
        return (q - s0) / (s1 - s0), dq / (s1 - s0)


@dataclass(frozen=True, eq=False)
class _Piece:
    """Image of one feature set on one segment: ``h(τ) = A^-τ (u + τ w)``, depth ``d̂ h_3``."""

    L: np.ndarray  # log A
    u: np.ndarray  # (n, 3)
    w: np.ndarray  # (n, 3)
    d_hat: float

    def h(self, tau):
        M = exp_similar_to_skew(self.L, -tau)
        p = self.u[None] + tau[:, None, None] * self.w[None]
        h = np.einsum("mij,mnj->mni", M, p)
        dh = -np.einsum("ij,mnj->mni", self.L, h) + np.einsum("mij,nj->mni", M, self.w)
        return h, dh


# --------------------------------------------------------------------------------------
# Plan
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class RelaySegment:
    """Segment ``index`` (1..N): relay ``index-1`` at ``t_start`` to relay ``index`` at ``t_end``.

    Its features are link ``index``'s points. Valid times: its own interval
    ``[t_start, t_end]`` (two-view formula of spec §3 on the pair, exact end points) and,
    for the hand-over, the adjacent segments (``valid_interval``), where the points are
    predicted along the chain path from their depths in the relay image.

    Attributes
    ----------
    x_start_px, x_goal_px : (n, 2) the link's points in ``I_{index-1}`` and ``I_index``.
    zeta_start, zeta_goal : (n,) scaled depths ``Z / d_index`` in both images.
    A, gamma : the pair's collineation at infinity and epipole from the chain poses.
    d_hat : ``d̂_i = d̂^f (1 - n^T c̄_i)``, the plane distance of relay camera ``index``.
    plane_inliers : (n,) bool, the link's plane points.
    depth_residual_px : (n,) residual of each depth solve.
    """

    index: int
    t_start: float
    t_end: float
    valid_interval: tuple
    x_start_px: np.ndarray
    x_goal_px: np.ndarray
    zeta_start: np.ndarray
    zeta_goal: np.ndarray
    A: np.ndarray
    gamma: np.ndarray
    d_hat: float
    plane_inliers: np.ndarray
    depth_residual_px: np.ndarray
    _timing: _Timing
    _pieces: dict  # segment j -> _Piece (j in index-1, index, index+1)

    @property
    def n_points(self) -> int:
        return len(self.x_goal_px)

    def _eval(self, t):
        t1, scalar = self._timing.check_t(t)
        lo, hi = self.valid_interval
        if np.any(t1 < lo - 1e-12) or np.any(t1 > hi + 1e-12):
            raise InputError(f"segment {self.index} is defined on t in [{lo:.6g}, {hi:.6g}] "
                             "(its interval and the adjacent segments)")
        j = np.where(t1 < self.t_start, self.index - 1, np.where(t1 > self.t_end, self.index + 1, self.index))
        n = self.n_points
        h = np.zeros((len(t1), n, 3))
        dh = np.zeros((len(t1), n, 3))
        dtau = np.zeros(len(t1))
        dhat = np.zeros(len(t1))
        for jj in np.unique(j):
            sel = j == jj
            tau, dt = self._timing.tau(t1[sel], np.full(sel.sum(), jj))
            piece = self._pieces[int(jj)]
            h[sel], dh[sel] = piece.h(tau)
            dtau[sel] = dt
            dhat[sel] = piece.d_hat
        return h, dh, dtau, dhat, scalar

    def on_line(self, j: int, t: float):
        """``(x (n, 2) px, depth (n,))`` of this segment's points seen from the camera on
        segment ``j``'s straight line (and geodesic), EXTENDED beyond its interval.

        ``j`` in ``index - 1 .. index + 1``. Used to round the path's corner at a relay
        (:meth:`RelayPlan.blended_reference`).
        """
        piece = self._pieces.get(int(j))
        if piece is None:
            raise InputError(f"segment {self.index} has no points on segment {j}'s line")
        t1 = np.atleast_1d(np.asarray(t, dtype=float))
        tau, _ = self._timing.tau(t1, np.full(len(t1), int(j)))
        h, _ = piece.h(tau)
        return h[0, :, :2] / h[0, :, 2:3], piece.d_hat * h[0, :, 2]

    def points(self, t):
        """Planned pixel positions of the link's points: t scalar -> (n, 2); (m,) -> (m, n, 2)."""
        h, _, _, _, scalar = self._eval(t)
        x = h[..., :2] / h[..., 2:3]
        return x[0] if scalar else x

    def velocities(self, t):
        """d points / dt in px per unit of the chain's NORMALIZED time (divide by T for px/s)."""
        h, dh, dtau, _, scalar = self._eval(t)
        h3 = h[..., 2:3]
        v = dtau[:, None, None] * (h3 * dh[..., :2] - h[..., :2] * dh[..., 2:3]) / (h3 * h3)
        return v[0] if scalar else v

    def depths(self, t):
        """Planned depths ``Ẑ = d̂_j h_3`` (units of d_goal): (n,) or (m, n)."""
        h, _, _, dhat, scalar = self._eval(t)
        z = dhat[:, None] * h[..., 2]
        return z[0] if scalar else z

    def reference(self, t_s: float, duration_s: float):
        """``(s* (n, 2), ds*/dt px/s (n, 2), depths (n,))`` of this segment's points at real time t_s."""
        if not duration_s > 0:
            raise InputError(f"duration_s must be positive, got {duration_s}")
        t = min(max(t_s / duration_s, 0.0), 1.0)
        s = self.points(t)
        v = self.velocities(t) / duration_s if t_s < duration_s else np.zeros_like(s)
        return s, v, self.depths(t)


@dataclass(frozen=True)
class RelayDiagnostics:
    """How the relay plan was built (per-link tuples are indexed by link - 1).

    n_links : N; n_relays : N - 1, the intermediate relay images.
    normal : plane normal in the goal frame; normal_rule : "unique", "parallax",
        "consistency", "normal_prior" or "undecided"; normal_margin, normal_message: how
        clearly; normal_spread_deg : largest angle between the kept normal and the
        candidates it was averaged from.
    link_n_points, link_n_plane_inliers, link_homography_rms_px : per link, the pair's
        own collineation fit.
    link_transfer_rms_px, link_transfer_max_px : chain error, the rebuilt pair collineation
        on the pair's plane points.
    link_max_depth_residual_px : per link, the worst depth solve residual.
    link_n_plane_depth : per link, the plane points whose least-squares depth was not
        positive (or undetermined) and that took the plane's depth instead (0 noiseless).
    det_H : (N+1) ``det Ĥ_i`` of the composed matrices (``Ĥ_N = I``).
    plane_distance_ratio : (N+1) ``d_i / d^f = 1 - n^T c̄_i`` from the chain poses.
    segment_translation, segment_rotation_deg : per segment ``d̂^f |Δc̄|`` and ``|Δθ|``.
    segment_lengths_s : per segment ``max(d̂^f |Δc̄| / v_max, |Δθ| / ω_max)`` with the
        planning limits ``v_max``, ``w_max``.
    sigma, segment_times : (N+1) normalized arc length and normalized time at the relays.
    corner_jump_v, corner_jump_w : per interior relay (N-1), ``|Δv|`` (d_goal units) and
        ``|Δω|`` (rad) per unit normalized time of the planned camera twist at the relay.
    """

    n_links: int
    n_relays: int
    normal: tuple
    normal_rule: str
    normal_margin: float
    normal_message: str
    normal_spread_deg: float
    link_n_points: tuple
    link_n_plane_inliers: tuple
    link_homography_rms_px: tuple
    link_transfer_rms_px: tuple
    link_transfer_max_px: tuple
    link_max_depth_residual_px: tuple
    link_n_plane_depth: tuple
    link_n_dropped: tuple  # off-plane points dropped per link (no valid depth: wrong matches)
    det_H: tuple
    plane_distance_ratio: tuple
    segment_translation: tuple
    segment_rotation_deg: tuple
    segment_lengths_s: tuple
    v_max: float
    w_max: float
    sigma: tuple
    segment_times: tuple
    corner_jump_v: tuple
    corner_jump_w: tuple
    blend: float

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True, eq=False)
class RelayPlan:
    """A planned motion through a relay chain; normalized time ``t in [0, 1]``.

    R : (N+1, 3, 3) ``R_i``, goal frame seen from relay camera i (``R_N = I``).
    b_scaled : (N+1, 3) ``b̄_i``; c_scaled : (N+1, 3) ``c̄_i = -R_i^T b̄_i``.
    n : (3,) plane normal in the goal frame.
    """

    K: np.ndarray
    d_goal: float
    criterion: str
    blend: float
    R: np.ndarray
    b_scaled: np.ndarray
    c_scaled: np.ndarray
    n: np.ndarray
    diagnostics: RelayDiagnostics
    _timing: _Timing
    _segments: tuple
    _rotvec_rel: np.ndarray  # (N, 3) rotvec of R_{i-1}^T R_i
    _half_windows: np.ndarray  # (N+1,) half-width of the hand-over window at each relay

    @property
    def n_links(self) -> int:
        return len(self._segments)

    @property
    def segment_times(self) -> tuple:
        """``(t_0 = 0, t_1, ..., t_N = 1)`` normalized times at the relays."""
        return tuple(float(v) for v in self._timing.t)

    def segment(self, i: int) -> RelaySegment:
        """Segment ``i`` in 1..N (relay ``i-1`` to relay ``i``; link i's points)."""
        if not 1 <= int(i) <= self.n_links:
            raise InputError(f"segment index {i} out of range 1..{self.n_links}")
        return self._segments[int(i) - 1]

    def segment_index(self, t):
        """Segment (1..N) in which the camera is at t: ``t_{i-1} <= t < t_i`` (t = 1: N)."""
        t1, scalar = self._timing.check_t(t)
        j = self._timing.index(t1)
        return int(j[0]) if scalar else j

    def _pose_parts(self, t):
        t1, scalar = self._timing.check_t(t)
        j = self._timing.index(t1)
        tau, dtau = self._timing.tau(t1, j)
        rv = self._rotvec_rel[j - 1]
        Rrel = matrix_from_rotvec(tau[:, None] * rv).reshape(-1, 3, 3)
        Rt = np.einsum("mij,mjk->mik", self.R[j - 1], Rrel)  # goal seen from the camera
        c = (1.0 - tau)[:, None] * self.c_scaled[j - 1] + tau[:, None] * self.c_scaled[j]
        return t1, scalar, j, tau, dtau, Rt, c

    def camera_pose(self, t):
        """4x4 ``T_goal_cam`` (units of d_goal) on the whole chain; t (m,) gives (m, 4, 4).

        ``R(τ) = R_{i-1} (R_{i-1}^T R_i)^τ``, ``c̄(τ) = (1-τ) c̄_{i-1} + τ c̄_i`` on segment i.
        """
        t1, scalar, _, _, _, Rt, c = self._pose_parts(t)
        T = np.tile(np.eye(4), (len(t1), 1, 1))
        T[:, :3, :3] = np.transpose(Rt, (0, 2, 1))
        T[:, :3, 3] = self.d_goal * c
        return T[0] if scalar else T

    def camera_twist(self, t):
        """Planned twist ``(v, ω)`` (6,) in the camera frame per unit NORMALIZED time.

        ``v`` in d_goal units, ``ω`` in rad; right-continuous at relays (segment
        :meth:`segment_index`). ``v = R(τ) d̂^f Δc̄ dτ/dt``, ``ω = -R_{i-1} θ_rel dτ/dt``.
        """
        t1, scalar, j, tau, dtau, Rt, _ = self._pose_parts(t)
        dc = self.d_goal * (self.c_scaled[j] - self.c_scaled[j - 1])
        v = np.einsum("mij,mj->mi", Rt, dc) * dtau[:, None]
        w = -np.einsum("mij,mj->mi", self.R[j - 1], self._rotvec_rel[j - 1]) * dtau[:, None]
        tw = np.concatenate([v, w], axis=1)
        return tw[0] if scalar else tw

    def duration(self, v_max: float, w_max: float) -> float:
        """Seconds so that |v| <= v_max and |ω| <= w_max on every segment.

        ``T = peak(q') max_i max(d̂^f |Δc̄_i| / v_max, |Δθ_i| / ω_max) / Δσ_i``; with the
        limits the plan was partitioned with this is ``peak(q') Σ ℓ_i``.
        """
        for name, val in (("v_max", v_max), ("w_max", w_max)):
            if not np.isfinite(val) or val <= 0:
                raise InputError(f"{name} must be a positive finite speed, got {val!r}")
        dsig = np.diff(self._timing.sigma)
        trans = np.array(self.diagnostics.segment_translation)
        rot = np.deg2rad(np.array(self.diagnostics.segment_rotation_deg))
        need = np.maximum(trans / v_max, rot / w_max) / dsig
        return timing_peak(self.criterion) * float(np.max(need))

    def handover_weight(self, t):
        """``(i, w)``: the servo commands ``(1 - w) T_i + w T_{i+1}``.

        ``T_i`` is the control twist computed from segment i's points. Inside the window
        ``[t_i - h_i, t_i + h_i]`` of an interior relay i, ``w = smoothstep((t - t_i + h_i) /
        (2 h_i))`` (0 -> 1, C1); elsewhere ``(segment_index(t), 0.0)``.
        """
        t1, scalar = self._timing.check_t(t)
        if not scalar:
            raise InputError("handover_weight takes a scalar t")
        tt = float(t1[0])
        tk = self._timing.t
        for i in range(1, self.n_links):
            h = self._half_windows[i]
            if h > 0 and tk[i] - h <= tt <= tk[i] + h:
                return i, float(_smoothstep((tt - tk[i] + h) / (2 * h)))
        return int(self._timing.index(t1)[0]), 0.0

    def handover_references(self, t_s: float, duration_s: float):
        """References of every feature set the servo uses at real time t_s.

        List of ``(segment_index, weight, s* (n_i, 2), ds*/dt px/s, depths (n_i,))``:
        one entry (weight 1) outside the hand-over windows, two (weights ``1 - w``, ``w``)
        inside. The commanded twist is the weighted sum of each set's control twist.
        """
        if not duration_s > 0:
            raise InputError(f"duration_s must be positive, got {duration_s}")
        t = min(max(t_s / duration_s, 0.0), 1.0)
        i, w = self.handover_weight(t)
        sets = [(i, 1.0)] if w == 0.0 else [(i, 1.0 - w), (i + 1, w)]
        out = []
        for k, wk in sets:
            s, v, z = self.segment(k).reference(t_s, duration_s)
            out.append((k, float(wk), s, v, z))
        return out

    def blended_reference(self, k: int, t_s: float, duration_s: float):
        """``(s* (n_k, 2), depths (n_k,))`` of segment k's points on the path with rounded corners.

        The chain's path is straight between relays, so its velocity jumps at each relay
        (one timing law keeps only the speed continuous). Inside the hand-over window
        ``[t_i - h, t_i + h]`` of relay i the reference is ``(1 - w) x_on_line_i + w
        x_on_line_{i+1}`` with the hand-over weight ``w`` (smoothstep, C1): the image of a
        camera that leaves line i for line i+1 smoothly (to first order in the window),
        so the feed-forward velocity is continuous. Outside the windows it is the plan's
        own reference. Take the time derivative by differences (the servo's secant).
        """
        if not duration_s > 0:
            raise InputError(f"duration_s must be positive, got {duration_s}")
        t = min(max(t_s / duration_s, 0.0), 1.0)
        i, w = self.handover_weight(t)
        seg = self.segment(k)
        if w == 0.0 or k not in (i, i + 1):
            return seg.points(t), seg.depths(t)
        xa, za = seg.on_line(i, t)
        xb, zb = seg.on_line(i + 1, t)
        return (1.0 - w) * xa + w * xb, (1.0 - w) * za + w * zb

    def reference(self, t_s: float, duration_s: float):
        """``(segment_index, s* (n_i, 2), ds*/dt px/s (n_i, 2), depths (n_i,))`` at real time t_s.

        The current segment's points; after the plan's end it holds at the goal with zero
        velocity (spec section 5). For the blended hand-over use :meth:`handover_references`.
        """
        if not duration_s > 0:
            raise InputError(f"duration_s must be positive, got {duration_s}")
        t = min(max(t_s / duration_s, 0.0), 1.0)
        i = self.segment_index(t)
        s, v, z = self.segment(i).reference(t_s, duration_s)
        return i, s, v, z


# --------------------------------------------------------------------------------------
# Planner
# --------------------------------------------------------------------------------------

def _link_collineation(chain, i, K, threshold_px):
    x_prev, x_next, G, mask = chain.link(i)
    try:
        if G is None:
            est = estimate_collineation(x_next, x_prev, threshold_px=threshold_px, plane_mask=mask)
            G, inl, rms = est.G_dst_src, est.inlier_mask, est.rms_px
        else:
            if mask is None:
                err = transfer_error_px(G, x_next, x_prev)
                inl = err < threshold_px
                if inl.sum() < 4:
                    raise PlanningError(
                        f"the given G maps only {int(inl.sum())} of {len(x_prev)} points within "
                        f"{threshold_px} px (median error {np.median(err):.3g} px)")
            else:
                inl = np.asarray(mask, bool)
            fit_homography_dlt(x_next[inl], x_prev[inl])  # names a degenerate configuration
            rms = float(np.sqrt(np.mean(transfer_error_px(G, x_next[inl], x_prev[inl]) ** 2)))
    except (InputError, PlanningError) as exc:
        raise type(exc)(f"link {i} (I_{i - 1} -> I_{i}): {exc}") from None
    return {"x_prev": x_prev, "x_next": x_next, "G": np.asarray(G, float), "inl": inl, "rms": rms}


def plan_relay(chain: RelayChainData, K, d_goal: float = 1.0, criterion: str = "energy",
               max_transfer_error_px: float = 2.0, blend: float = 0.05, *,
               v_max: float = 1.0, w_max: float = 1.0, normal_prior=None,
               threshold_px: float = 1.0, depth_source: str = "plane") -> RelayPlan:
    """Plan the optimal camera motion through a relay chain (spec section 4).

    Parameters
    ----------
    chain : the links' matched points (and optional collineations / plane masks).
    K : (3, 3) intrinsics estimate K̂.
    d_goal : estimate ``d̂^f`` of the goal camera's distance to the plane (scales depths,
        poses and durations, never the image trajectories).
    criterion : "energy" (PC1, ``q = t``) or "acceleration" (PC2, ``q = 3t^2 - 2t^3``) for
        the chain's normalized arc length.
    max_transfer_error_px : bound on the chain error of every link (max over its plane
        points); over it the chain is refused with :class:`ChainInconsistentError`.
    blend : full width of the hand-over window around each interior relay, in normalized
        time (clamped to each adjacent segment's duration).
    v_max, w_max : speed limits (d_goal units/s, rad/s) used to split the timing law over
        the segments (``ℓ_i = max(d̂^f |Δc̄_i| / v_max, |Δθ_i| / ω_max)``); only their ratio
        shapes the plan. :meth:`RelayPlan.duration` takes the limits again.
    normal_prior : optional (3,) plane normal in the goal frame (third rule, spec §2).
    threshold_px : inlier threshold of the pairwise collineations.

    Raises
    ------
    InputError, DegenerateGeometryError, PlanningError (ChainSignError,
    ChainInconsistentError, PointsBehindCameraError), each naming the link concerned.
    """
    if not isinstance(chain, RelayChainData):
        raise InputError(f"chain must be a RelayChainData, got {type(chain).__name__}")
    criterion = check_criterion(criterion)
    if depth_source not in ("plane", "least_squares"):
        raise InputError(f"depth_source must be 'plane' or 'least_squares', got {depth_source!r}")
    K = check_intrinsics(K)
    for name, val in (("d_goal", d_goal), ("max_transfer_error_px", max_transfer_error_px),
                      ("v_max", v_max), ("w_max", w_max), ("threshold_px", threshold_px)):
        if not isinstance(val, (int, float, np.floating)) or not np.isfinite(val) or val <= 0:
            raise InputError(f"{name} must be a positive finite number, got {val!r}")
    if not isinstance(blend, (int, float, np.floating)) or not np.isfinite(blend) or blend < 0:
        raise InputError(f"blend must be a non-negative normalized time, got {blend!r}")
    N = chain.n_links
    Kinv = np.linalg.inv(K)

    # 1. pairwise collineations, signed and scaled on their own points; composition.
    links = [_link_collineation(chain, i, K, threshold_px) for i in range(1, N + 1)]
    H_pairs = [_sign_and_scale(lk["G"], K, lk["x_prev"], lk["x_next"], lk["inl"]) for lk in links]
    H, det = compose_chain(H_pairs)

    # 2. one plane, one normal; poses with the normal fixed.
    choice = _choose_normal(H, links, K, normal_prior)
    n = choice.n
    R, b = _poses_for_normal(H, n)
    c = -np.einsum("kji,kj->ki", R, b)
    d_ratio = 1.0 - c @ n
    if np.any(d_ratio <= 0):
        bad = np.flatnonzero(d_ratio <= 0).tolist()
        raise ChainSignError(f"the plane is behind relay camera(s) {bad} (1 - n^T c̄_i = "
                             f"{[round(float(d_ratio[k]), 6) for k in bad]})", [k + 1 for k in bad if k < N])

    # 3. chain error on each pair's own plane points.
    tr_max, tr_rms = _chain_errors(H, n, links, K)
    if np.any(tr_max > max_transfer_error_px):
        over = [(i + 1, float(tr_max[i])) for i in range(N) if tr_max[i] > max_transfer_error_px]
        bad, win = _localize_bad_link(H_pairs, links, K, normal_prior)
        worst = int(np.argmax(tr_max)) + 1
        if bad is not None:
            culprit = bad
            how = ("the two-link windows containing it are inconsistent, the others consistent: "
                   + ", ".join(f"links {a}-{b}: {e:.3g} px" for (a, b), e in win.items()))
        else:
            culprit = worst
            how = "the link with the largest chain error (the two-link windows do not single one out)"
        raise ChainInconsistentError(
            f"relay chain refused: link {culprit} (I_{culprit - 1} -> I_{culprit}) breaks the chain; chain "
            f"transfer error {tr_max[culprit - 1]:.3g} px on it, {tr_max[worst - 1]:.3g} px at worst (link {worst}), "
            f"bound {max_transfer_error_px:g} px. Its collineation does not fit the chain's plane and poses (a wrong "
            f"collineation or wrong matches; or K̂ too far from K for this chain). Located by: {how}. Links over "
            "the bound: " + ", ".join(f"link {i}: {e:.3g} px" for i, e in over),
            culprit, tr_max[culprit - 1], tr_max)

    # 4. timing: one law on the chain's normalized arc length.
    trans = d_goal * np.linalg.norm(np.diff(c, axis=0), axis=1)
    rotvec_rel = np.array([rotvec_from_matrix(R[i - 1].T @ R[i]) for i in range(1, N + 1)])
    rot = np.linalg.norm(rotvec_rel, axis=1)
    lengths = np.maximum(trans / v_max, rot / w_max)
    total = float(lengths.sum())
    if total <= 0 or np.any(lengths <= 1e-12 * max(total, 1e-300)):
        bad = [i + 1 for i in range(N) if lengths[i] <= 1e-12 * max(total, 1e-300)]
        raise PlanningError(f"relay images coincide: segment(s) {bad} have zero length (no motion between "
                            "consecutive relays); drop the duplicate relay")
    sigma = np.concatenate([[0.0], np.cumsum(lengths) / total])
    sigma[-1] = 1.0
    t_knots = _inverse_q(sigma, criterion)
    t_knots[0], t_knots[-1] = 0.0, 1.0
    timing = _Timing(criterion=criterion, sigma=sigma, t=t_knots)
    dt_seg = np.diff(t_knots)
    half = np.zeros(N + 1)
    for i in range(1, N):
        half[i] = min(0.5 * blend, 0.5 * dt_seg[i - 1], 0.5 * dt_seg[i])

    # 5. per-segment pair geometry from the chain poses, depths, pieces.
    geo = []
    n_dropped = [0] * N
    for i, lk in enumerate(links, start=1):
        A, gamma, Rp, dr = _pair_geometry(R, b, n, K, i)
        L = K @ skew(rotvec_from_matrix(Rp)) @ Kinv
        x0, xf, inl = lk["x_prev"], lk["x_next"], lk["inl"]
        z0, zf, resid = scaled_depths(A, gamma, x0, xf)
        # Plane points whose solve is undetermined (no parallax: on the baseline) or not
        # positive take the plane's own depth (ζ^f = 1 / n_i^T m^f, ζ^{i-1} through the
        # rebuilt collineation). Noiseless with the true K this never happens; with K̂ ≠ K
        # the pair geometry from the chain poses misses the pair's points by the chain
        # error, and the least-squares solve of near-degenerate points can flip sign.
        bad = ~np.isfinite(z0) | ~np.isfinite(zf) | (z0 <= 0) | (zf <= 0)
        # With depth_source="plane" every plane point takes the plane's depth: with noisy
        # matches and short relay baselines the per-point least-squares solve is badly
        # conditioned (measured on rendered chains: 10-20 px mid-segment errors of the
        # planned points against the planned camera path; 0.7 px with the plane depths).
        idx = (bad | (depth_source == "plane")) & inl
        if np.any(idx):
            n_i = R[i] @ n
            zf_plane = 1.0 / (normalize_points(xf, K) @ n_i)
            Gp = A + np.outer(gamma, Kinv.T @ n_i)
            y = to_homogeneous(xf) @ Gp.T
            zf = np.where(idx, zf_plane, zf)
            z0 = np.where(idx, zf_plane * y[:, 2], z0)
            resid = np.where(idx, np.linalg.norm(y[:, :2] / y[:, 2:3] - x0, axis=1), resid)
        n_plane_depth = int(idx.sum())
        bad = ~np.isfinite(z0) | ~np.isfinite(zf)
        behind = bad | (z0 <= 0) | (zf <= 0)
        # Off-plane points (not inliers of the link's collineation) with no valid depth are
        # wrong matches that passed matching: drop them. Plane points cannot be: their
        # depth comes from the plane.
        drop = behind & ~inl
        if np.any(drop) and (~drop).sum() >= 4:
            keep = ~drop
            lk["x_prev"], lk["x_next"], lk["inl"] = x0[keep], xf[keep], inl[keep]
            x0, xf, inl = lk["x_prev"], lk["x_next"], lk["inl"]
            z0, zf, resid, bad = z0[keep], zf[keep], resid[keep], bad[keep]
            behind = behind[keep]
            n_dropped[i - 1] = int(drop.sum())
        if np.any(bad):
            raise PlanningError(f"link {i} (I_{i - 1} -> I_{i}): the depth of points "
                                f"{np.flatnonzero(bad)[:10].tolist()} is undetermined (no parallax)")
        if np.any(behind):
            rows = np.flatnonzero(behind)
            raise PointsBehindCameraError(
                f"link {i} (I_{i - 1} -> I_{i}): {int(behind.sum())} of {len(x0)} points are behind a camera "
                f"with the chain geometry (rows {rows[:10].tolist()}): wrong matches or a wrong geometry",
                rows.tolist())
        geo.append(dict(A=A, gamma=gamma, L=L, dr=dr, z0=z0, zf=zf, resid=resid, n_plane_depth=n_plane_depth,
                        a=zf[:, None] * (to_homogeneous(xf) @ A.T), b=z0[:, None] * to_homogeneous(x0)))

    segments = []
    for i, lk in enumerate(links, start=1):
        g = geo[i - 1]
        pieces = {i: _Piece(L=g["L"], u=g["b"], w=g["a"] - g["b"], d_hat=d_goal * d_ratio[i])}
        lo, hi = t_knots[i - 1], t_knots[i]
        if i >= 2:  # on segment i-1: the points are known in its goal image I_{i-1}
            gp = geo[i - 2]
            p1 = g["b"] * (d_ratio[i] / d_ratio[i - 1])
            pieces[i - 1] = _Piece(L=gp["L"], u=p1 @ gp["A"].T + gp["gamma"], w=np.tile(-gp["gamma"], (len(p1), 1)),
                                   d_hat=d_goal * d_ratio[i - 1])
            lo = t_knots[i - 2]
        if i <= N - 1:  # on segment i+1: the points are known in its start image I_i
            gn = geo[i]
            p0 = g["zf"][:, None] * to_homogeneous(lk["x_next"]) * (d_ratio[i] / d_ratio[i + 1])
            pieces[i + 1] = _Piece(L=gn["L"], u=p0, w=np.tile(-gn["gamma"], (len(p0), 1)),
                                   d_hat=d_goal * d_ratio[i + 1])
            hi = t_knots[i + 1]
        for arr in (g["z0"], g["zf"], g["resid"]):
            arr.setflags(write=False)
        segments.append(RelaySegment(
            index=i, t_start=float(t_knots[i - 1]), t_end=float(t_knots[i]), valid_interval=(float(lo), float(hi)),
            x_start_px=lk["x_prev"], x_goal_px=lk["x_next"], zeta_start=g["z0"], zeta_goal=g["zf"],
            A=g["A"], gamma=g["gamma"], d_hat=float(d_goal * d_ratio[i]), plane_inliers=lk["inl"],
            depth_residual_px=g["resid"], _timing=timing, _pieces=pieces))

    plan = RelayPlan(K=K, d_goal=float(d_goal), criterion=criterion, blend=float(blend), R=R, b_scaled=b,
                     c_scaled=c, n=n, diagnostics=None, _timing=timing, _segments=tuple(segments),
                     _rotvec_rel=rotvec_rel, _half_windows=half)
    jv, jw = [], []
    for i in range(1, N):
        ti = t_knots[i]
        dq = float(timing_dq(ti, criterion))
        before_v = R[i] @ (d_goal * (c[i] - c[i - 1])) * dq / (sigma[i] - sigma[i - 1])
        after_v = R[i] @ (d_goal * (c[i + 1] - c[i])) * dq / (sigma[i + 1] - sigma[i])
        before_w = -R[i - 1] @ rotvec_rel[i - 1] * dq / (sigma[i] - sigma[i - 1])
        after_w = -R[i] @ rotvec_rel[i] * dq / (sigma[i + 1] - sigma[i])
        jv.append(float(np.linalg.norm(after_v - before_v)))
        jw.append(float(np.linalg.norm(after_w - before_w)))
    diag = RelayDiagnostics(
        n_links=N, n_relays=N - 1, normal=tuple(float(v) for v in n), normal_rule=choice.rule,
        normal_margin=choice.margin, normal_message=choice.message, normal_spread_deg=choice.spread_deg,
        link_n_points=tuple(len(lk["x_prev"]) for lk in links),
        link_n_plane_inliers=tuple(int(lk["inl"].sum()) for lk in links),
        link_homography_rms_px=tuple(float(lk["rms"]) for lk in links),
        link_transfer_rms_px=tuple(float(v) for v in tr_rms), link_transfer_max_px=tuple(float(v) for v in tr_max),
        link_max_depth_residual_px=tuple(float(np.max(g["resid"])) for g in geo),
        link_n_plane_depth=tuple(g["n_plane_depth"] for g in geo),
        link_n_dropped=tuple(n_dropped),
        det_H=tuple(float(v) for v in det), plane_distance_ratio=tuple(float(v) for v in d_ratio),
        segment_translation=tuple(float(v) for v in trans), segment_rotation_deg=tuple(float(v) for v in np.degrees(rot)),
        segment_lengths_s=tuple(float(v) for v in lengths), v_max=float(v_max), w_max=float(w_max),
        sigma=tuple(float(v) for v in sigma), segment_times=tuple(float(v) for v in t_knots),
        corner_jump_v=tuple(jv), corner_jump_w=tuple(jw), blend=float(blend))
    object.__setattr__(plan, "diagnostics", diag)
    return plan


__all__ = ["ChainInconsistentError", "ChainSignError", "RelayChainData", "RelayDiagnostics", "RelayPlan",
           "RelaySegment", "compose_chain", "plan_relay"]
