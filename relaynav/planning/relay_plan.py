"""The plan through a relay chain: its timing, segments and their image trajectories (spec section 4).

:class:`RelayPlan` is what :func:`relaynav.planning.relay.plan_relay` builds: the chain's
camera poses, one timing law on the chain's normalized arc length, and per segment the
image trajectories of the link's points (:class:`RelaySegment`), with the hand-over
between consecutive segments described in :mod:`relaynav.planning.relay`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.errors import InputError
from relaynav.geometry.interpolation import smoothstep
from relaynav.geometry.rotations import matrix_from_rotvec
from relaynav.planning.timing import check_normalized_time, exp_similar_to_skew, timing_dq, timing_peak, timing_q


def inverse_timing(sigma, criterion):
    """Normalized time at which ``q(t) = sigma`` (the inverse of the timing law)."""
    sigma = np.asarray(sigma, dtype=float)
    if criterion == "energy":
        return sigma.copy()
    # inverse of 3t^2 - 2t^3 on [0, 1]
    return 0.5 - np.sin(np.arcsin(np.clip(1.0 - 2.0 * sigma, -1.0, 1.0)) / 3.0)


@dataclass(frozen=True, eq=False)
class ChainTiming:
    """One timing law on the chain: relay i at arc length ``sigma[i]`` and time ``t[i]``."""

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
class SegmentPiece:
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
    _timing: ChainTiming
    _pieces: dict  # segment j -> SegmentPiece (j in index-1, index, index+1)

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
    _timing: ChainTiming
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
                return i, float(smoothstep((tt - tk[i] + h) / (2 * h)))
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


__all__ = ["ChainTiming", "RelayDiagnostics", "RelayPlan", "RelaySegment", "SegmentPiece", "inverse_timing",
           "smoothstep"]
