"""The N-image relay planner (spec section 4; paper section 7).

A relay chain is a sequence of images ``I_0`` (start) ... ``I_N`` (goal), N >= 1, in which
consecutive images share matched points of one physical plane while the start and the
goal may share none. Link ``i`` (1 <= i <= N) is the pair ``(I_{i-1}, I_i)``; segment
``i`` is the planned motion from relay ``i-1`` to relay ``i``. Links and segments are
numbered 1..N everywhere (messages, :meth:`RelayPlan.segment`, :meth:`RelayPlan.segment_index`);
the tuples of :class:`RelayChainData` are 0-based: ``chain.x_prev[i - 1]`` is link ``i``.

Pipeline (spec section 4), with ``R_i`` the goal frame seen from relay camera ``i``
(``X_i = R_i X_f + b_i``), ``c̄_i = -R_i^T b̄_i`` its centre in the goal frame over ``d^f``:

1.-3. the chain geometry of :mod:`relaynav.geometry.relay_chain`: pairwise ``Ĥ``
   composed (``det Ĥ_i = 1 - n^T c̄_i > 0`` checked), one normal, the poses with it fixed,
   the chain error on each pair's own plane points (a chain over the bound raises
   :class:`ChainInconsistentError`);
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

from dataclasses import dataclass, replace

import numpy as np

from relaynav.errors import InputError, PlanningError, PointsBehindCameraError
from relaynav.geometry.camera import check_intrinsics, normalize_points, to_homogeneous
from relaynav.geometry.homography import check_matched_points, scaled_depths
from relaynav.geometry.relay_chain import (ChainInconsistentError, ChainLink, ChainSignError, NormalChoice,
                                           chain_errors, choose_normal, compose_chain, link_collineation,
                                           link_homography, localize_bad_link, pair_geometry, poses_for_normal)
from relaynav.geometry.rotations import rotvec_from_matrix
from relaynav.geometry.se3 import skew
from relaynav.planning.relay_plan import (ChainTiming, RelayDiagnostics, RelayPlan, RelaySegment, SegmentPiece,
                                          inverse_timing)
from relaynav.planning.timing import check_criterion, timing_dq

DEPTH_SOURCES = ("plane", "least_squares")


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

        def check_G(i: int, g) -> np.ndarray:
            g = np.array(g, dtype=float)
            if g.shape != (3, 3) or not np.all(np.isfinite(g)) or abs(np.linalg.det(g)) < 1e-300:
                raise InputError(f"G of link {i} must be a finite invertible 3x3 matrix")
            return g

        def check_mask(i: int, m) -> np.ndarray:
            m = np.array(m, dtype=bool)
            if m.shape != (len(pts_p[i - 1]),):
                raise InputError(f"plane_mask of link {i} must have shape ({len(pts_p[i - 1])},), got {m.shape}")
            if m.sum() < 4:
                raise InputError(f"plane_mask of link {i} selects {int(m.sum())} points; at least 4 are needed")
            return m

        for name, check in (("G", check_G), ("plane_mask", check_mask)):
            per_link = getattr(self, name)
            if per_link is None:
                continue
            per_link = tuple(per_link)
            if len(per_link) != N:
                raise InputError(f"{name} has {len(per_link)} entries for {N} links")
            out = []
            for i, value in enumerate(per_link, start=1):
                if value is not None:  # None: estimated from the link's points
                    value = check(i, value)
                    value.setflags(write=False)
                out.append(value)
            object.__setattr__(self, name, tuple(out))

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
# Steps of the planner
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class ChainPoses:
    """Steps 1-3: the links, the composed homographies, the normal and every chain image's pose."""

    links: tuple  # ChainLink per link
    det: np.ndarray  # (N+1,) det Ĥ_i
    choice: NormalChoice
    R: np.ndarray  # (N+1, 3, 3)
    b: np.ndarray  # (N+1, 3)
    c: np.ndarray  # (N+1, 3) c̄_i
    d_ratio: np.ndarray  # (N+1,) d_i / d^f = 1 - n^T c̄_i
    transfer_max_px: np.ndarray  # (N,)
    transfer_rms_px: np.ndarray  # (N,)

    @property
    def n(self) -> np.ndarray:
        return self.choice.n


def localize_chain(chain: RelayChainData, K, *, threshold_px: float = 1.0, normal_prior=None,
                   max_transfer_error_px: float = 2.0) -> ChainPoses:
    """The pose of every chain image in the goal frame (spec section 4, steps 1-3).

    Raises :class:`ChainSignError` or :class:`ChainInconsistentError` (naming the link)
    when the chain is inconsistent.
    """
    N = chain.n_links
    links = tuple(link_collineation(i, *chain.link(i), threshold_px=threshold_px) for i in range(1, N + 1))
    H_pairs = [link_homography(lk, K) for lk in links]
    H, det = compose_chain(H_pairs)
    choice = choose_normal(H, links, K, normal_prior)
    n = choice.n
    R, b = poses_for_normal(H, n)
    c = -np.einsum("kji,kj->ki", R, b)
    d_ratio = 1.0 - c @ n
    if np.any(d_ratio <= 0):
        bad = np.flatnonzero(d_ratio <= 0).tolist()
        raise ChainSignError(f"the plane is behind relay camera(s) {bad} (1 - n^T c̄_i = "
                             f"{[round(float(d_ratio[k]), 6) for k in bad]})", [k + 1 for k in bad if k < N])
    tr_max, tr_rms = chain_errors(H, n, links, K)
    if np.any(tr_max > max_transfer_error_px):
        _refuse_chain(H_pairs, links, K, normal_prior, tr_max, max_transfer_error_px)
    return ChainPoses(links, det, choice, R, b, c, d_ratio, tr_max, tr_rms)


def _refuse_chain(H_pairs, links, K, normal_prior, tr_max, bound_px):
    """Raise :class:`ChainInconsistentError` naming the link that breaks the chain."""
    N = len(links)
    over = [(i + 1, float(tr_max[i])) for i in range(N) if tr_max[i] > bound_px]
    bad, win = localize_bad_link(H_pairs, links, K, normal_prior)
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
        f"bound {bound_px:g} px. Its collineation does not fit the chain's plane and poses (a wrong "
        f"collineation or wrong matches; or K̂ too far from K for this chain). Located by: {how}. Links over "
        "the bound: " + ", ".join(f"link {i}: {e:.3g} px" for i, e in over),
        culprit, tr_max[culprit - 1], tr_max)


@dataclass(frozen=True, eq=False)
class _Timing:
    """Step 4: one timing law on the chain's normalized arc length."""

    timing: ChainTiming
    translation: np.ndarray  # (N,) d̂^f |Δc̄| per segment
    rotvec_rel: np.ndarray  # (N, 3) rotvec of R_{i-1}^T R_i
    lengths: np.ndarray  # (N,) max(translation / v_max, angle / w_max)
    half_windows: np.ndarray  # (N+1,) half-width of the hand-over window at each relay


def _chain_timing(poses: ChainPoses, d_goal, v_max, w_max, criterion, blend) -> _Timing:
    R, c = poses.R, poses.c
    N = len(R) - 1
    trans = d_goal * np.linalg.norm(np.diff(c, axis=0), axis=1)
    rotvec_rel = np.array([rotvec_from_matrix(R[i - 1].T @ R[i]) for i in range(1, N + 1)])
    lengths = np.maximum(trans / v_max, np.linalg.norm(rotvec_rel, axis=1) / w_max)
    total = float(lengths.sum())
    if total <= 0 or np.any(lengths <= 1e-12 * max(total, 1e-300)):
        bad = [i + 1 for i in range(N) if lengths[i] <= 1e-12 * max(total, 1e-300)]
        raise PlanningError(f"relay images coincide: segment(s) {bad} have zero length (no motion between "
                            "consecutive relays); drop the duplicate relay")
    sigma = np.concatenate([[0.0], np.cumsum(lengths) / total])
    sigma[-1] = 1.0
    t_knots = inverse_timing(sigma, criterion)
    t_knots[0], t_knots[-1] = 0.0, 1.0
    dt_seg = np.diff(t_knots)
    half = np.zeros(N + 1)
    for i in range(1, N):
        half[i] = min(0.5 * blend, 0.5 * dt_seg[i - 1], 0.5 * dt_seg[i])
    return _Timing(ChainTiming(criterion=criterion, sigma=sigma, t=t_knots), trans, rotvec_rel, lengths, half)


@dataclass(frozen=True, eq=False)
class _PairDepths:
    """Step 5 on one link: its pair geometry from the chain poses and its points' depths."""

    link: ChainLink  # with the dropped off-plane points removed
    A: np.ndarray
    gamma: np.ndarray
    L: np.ndarray  # log A
    z0: np.ndarray
    zf: np.ndarray
    resid: np.ndarray
    n_plane_depth: int
    n_dropped: int

    @property
    def a(self) -> np.ndarray:
        """(n, 3) ``ζ^f A x^f``."""
        return self.zf[:, None] * (to_homogeneous(self.link.x_next_px) @ self.A.T)

    @property
    def b(self) -> np.ndarray:
        """(n, 3) ``ζ^0 x^0``."""
        return self.z0[:, None] * to_homogeneous(self.link.x_prev_px)


def _pair_depths(poses: ChainPoses, i: int, K, depth_source: str) -> _PairDepths:
    R, b, n = poses.R, poses.b, poses.n
    lk = poses.links[i - 1]
    Kinv = np.linalg.inv(K)
    A, gamma, Rp, _ = pair_geometry(R, b, n, K, i)
    L = K @ skew(rotvec_from_matrix(Rp)) @ Kinv
    x0, xf, inl = lk.x_prev_px, lk.x_next_px, lk.inliers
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
    n_dropped = 0
    if np.any(drop) and (~drop).sum() >= 4:
        keep = ~drop
        lk = replace(lk, x_prev_px=x0[keep], x_next_px=xf[keep], inliers=inl[keep])
        z0, zf, resid, bad, behind = z0[keep], zf[keep], resid[keep], bad[keep], behind[keep]
        n_dropped = int(drop.sum())
    if np.any(bad):
        raise PlanningError(f"link {i} (I_{i - 1} -> I_{i}): the depth of points "
                            f"{np.flatnonzero(bad)[:10].tolist()} is undetermined (no parallax)")
    if np.any(behind):
        rows = np.flatnonzero(behind)
        raise PointsBehindCameraError(
            f"link {i} (I_{i - 1} -> I_{i}): {int(behind.sum())} of {len(lk.x_prev_px)} points are behind a camera "
            f"with the chain geometry (rows {rows[:10].tolist()}): wrong matches or a wrong geometry",
            rows.tolist())
    for arr in (z0, zf, resid):
        arr.setflags(write=False)
    return _PairDepths(lk, A, gamma, L, z0, zf, resid, n_plane_depth, n_dropped)


def _segments(poses: ChainPoses, pairs, tm: _Timing, d_goal: float) -> tuple:
    """Step 5, the pieces: each link's points on its own segment and predicted on the adjacent ones."""
    N = len(pairs)
    d_ratio, t_knots = poses.d_ratio, tm.timing.t
    segments = []
    for i, g in enumerate(pairs, start=1):
        pieces = {i: SegmentPiece(L=g.L, u=g.b, w=g.a - g.b, d_hat=d_goal * d_ratio[i])}
        lo, hi = t_knots[i - 1], t_knots[i]
        if i >= 2:  # on segment i-1: the points are known in its goal image I_{i-1}
            gp = pairs[i - 2]
            p1 = g.b * (d_ratio[i] / d_ratio[i - 1])
            pieces[i - 1] = SegmentPiece(L=gp.L, u=p1 @ gp.A.T + gp.gamma, w=np.tile(-gp.gamma, (len(p1), 1)),
                                         d_hat=d_goal * d_ratio[i - 1])
            lo = t_knots[i - 2]
        if i <= N - 1:  # on segment i+1: the points are known in its start image I_i
            gn = pairs[i]
            p0 = g.zf[:, None] * to_homogeneous(g.link.x_next_px) * (d_ratio[i] / d_ratio[i + 1])
            pieces[i + 1] = SegmentPiece(L=gn.L, u=p0, w=np.tile(-gn.gamma, (len(p0), 1)),
                                         d_hat=d_goal * d_ratio[i + 1])
            hi = t_knots[i + 1]
        segments.append(RelaySegment(
            index=i, t_start=float(t_knots[i - 1]), t_end=float(t_knots[i]), valid_interval=(float(lo), float(hi)),
            x_start_px=g.link.x_prev_px, x_goal_px=g.link.x_next_px, zeta_start=g.z0, zeta_goal=g.zf,
            A=g.A, gamma=g.gamma, d_hat=float(d_goal * d_ratio[i]), plane_inliers=g.link.inliers,
            depth_residual_px=g.resid, _timing=tm.timing, _pieces=pieces))
    return tuple(segments)


def _corner_jumps(poses: ChainPoses, tm: _Timing, d_goal: float, criterion: str):
    """``|Δv|``, ``|Δω|`` of the planned twist at each interior relay (per unit normalized time)."""
    R, c, rv = poses.R, poses.c, tm.rotvec_rel
    sigma, t_knots = tm.timing.sigma, tm.timing.t
    jv, jw = [], []
    for i in range(1, len(R) - 1):
        dq = float(timing_dq(t_knots[i], criterion))
        before_v = R[i] @ (d_goal * (c[i] - c[i - 1])) * dq / (sigma[i] - sigma[i - 1])
        after_v = R[i] @ (d_goal * (c[i + 1] - c[i])) * dq / (sigma[i + 1] - sigma[i])
        before_w = -R[i - 1] @ rv[i - 1] * dq / (sigma[i] - sigma[i - 1])
        after_w = -R[i] @ rv[i] * dq / (sigma[i + 1] - sigma[i])
        jv.append(float(np.linalg.norm(after_v - before_v)))
        jw.append(float(np.linalg.norm(after_w - before_w)))
    return tuple(jv), tuple(jw)


def _check_planner_inputs(chain, K, criterion, depth_source, numbers: dict, blend):
    if not isinstance(chain, RelayChainData):
        raise InputError(f"chain must be a RelayChainData, got {type(chain).__name__}")
    criterion = check_criterion(criterion)
    if depth_source not in DEPTH_SOURCES:
        raise InputError(f"depth_source must be 'plane' or 'least_squares', got {depth_source!r}")
    K = check_intrinsics(K)
    for name, val in numbers.items():
        if not isinstance(val, (int, float, np.floating)) or not np.isfinite(val) or val <= 0:
            raise InputError(f"{name} must be a positive finite number, got {val!r}")
    if not isinstance(blend, (int, float, np.floating)) or not np.isfinite(blend) or blend < 0:
        raise InputError(f"blend must be a non-negative normalized time, got {blend!r}")
    return K, criterion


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
    K, criterion = _check_planner_inputs(
        chain, K, criterion, depth_source, {"d_goal": d_goal, "max_transfer_error_px": max_transfer_error_px,
                                            "v_max": v_max, "w_max": w_max, "threshold_px": threshold_px}, blend)
    poses = localize_chain(chain, K, threshold_px=threshold_px, normal_prior=normal_prior,
                           max_transfer_error_px=max_transfer_error_px)
    tm = _chain_timing(poses, d_goal, v_max, w_max, criterion, blend)
    pairs = [_pair_depths(poses, i, K, depth_source) for i in range(1, chain.n_links + 1)]
    segments = _segments(poses, pairs, tm, d_goal)
    jv, jw = _corner_jumps(poses, tm, d_goal, criterion)
    N, choice = chain.n_links, poses.choice
    diag = RelayDiagnostics(
        n_links=N, n_relays=N - 1, normal=tuple(float(v) for v in choice.n), normal_rule=choice.rule,
        normal_margin=choice.margin, normal_message=choice.message, normal_spread_deg=choice.spread_deg,
        link_n_points=tuple(len(g.link.x_prev_px) for g in pairs),
        link_n_plane_inliers=tuple(int(g.link.inliers.sum()) for g in pairs),
        link_homography_rms_px=tuple(float(lk.rms_px) for lk in poses.links),
        link_transfer_rms_px=tuple(float(v) for v in poses.transfer_rms_px),
        link_transfer_max_px=tuple(float(v) for v in poses.transfer_max_px),
        link_max_depth_residual_px=tuple(float(np.max(g.resid)) for g in pairs),
        link_n_plane_depth=tuple(g.n_plane_depth for g in pairs), link_n_dropped=tuple(g.n_dropped for g in pairs),
        det_H=tuple(float(v) for v in poses.det), plane_distance_ratio=tuple(float(v) for v in poses.d_ratio),
        segment_translation=tuple(float(v) for v in tm.translation),
        segment_rotation_deg=tuple(float(v) for v in np.degrees(np.linalg.norm(tm.rotvec_rel, axis=1))),
        segment_lengths_s=tuple(float(v) for v in tm.lengths), v_max=float(v_max), w_max=float(w_max),
        sigma=tuple(float(v) for v in tm.timing.sigma), segment_times=tuple(float(v) for v in tm.timing.t),
        corner_jump_v=jv, corner_jump_w=jw, blend=float(blend))
    return RelayPlan(K=K, d_goal=float(d_goal), criterion=criterion, blend=float(blend), R=poses.R,
                     b_scaled=poses.b, c_scaled=poses.c, n=choice.n, diagnostics=diag, _timing=tm.timing,
                     _segments=segments, _rotvec_rel=tm.rotvec_rel, _half_windows=tm.half_windows)


__all__ = ["ChainInconsistentError", "ChainPoses", "ChainSignError", "DEPTH_SOURCES", "localize_chain", "RelayChainData", "RelayDiagnostics",
           "RelayPlan", "RelaySegment", "compose_chain", "plan_relay"]
