"""Servo through a relay chain (spec sections 4 and 5).

All the chain's feature sets live in one concatenated array, segment ``i`` (1..N) in
``slices[i - 1]``, so the servo loop is the same as for two images: the features source
fills the slices of the segments in use and leaves the others NaN. The controller
computes the control twist of spec section 5 from each set in use and blends them with
the plan's hand-over weights, ``T = (1 - w) T_i + w T_{i+1}``: both sets' references
describe the same planned motion, so the hand-over adds no jump to the command.
"""

from __future__ import annotations

import numpy as np

from relaynav.errors import RelaynavError
from relaynav.servo.controllers import ControlOutput, ServoGains, mean_distance_px, solve_least_squares
from relaynav.servo.interaction import interaction_matrix, limit_twist


def segment_slices(plan) -> list[slice]:
    """Slices of each segment's features in the concatenated feature array."""
    out, k = [], 0
    for i in range(1, plan.n_links + 1):
        n = plan.segment(i).n_points
        out.append(slice(k, k + n))
        k += n
    return out


def segments_in_use(plan, t_s: float, duration_s: float, lead_s: float = 0.0) -> set[int]:
    """Segments whose features are needed at ``t_s`` (and ``lead_s`` ahead, to find them in time)."""
    used = set()
    for tt in (t_s, t_s + lead_s):
        t = min(max(tt / duration_s, 0.0), 1.0)
        i, w = plan.handover_weight(t)
        used.add(i)
        if w > 0:
            used.add(i + 1)
    return used


class RelayController:
    """Tracking of a :class:`relaynav.planning.relay.RelayPlan` with blended hand-overs."""

    name = "planned"

    def __init__(self, plan, K: np.ndarray, gains: ServoGains, duration_s: float, period_s: float | None = None,
                 round_corners: bool = True):
        self.plan = plan
        self.round_corners = round_corners
        self.K = np.asarray(K, dtype=float)
        self.gains = gains
        self.duration_s = float(duration_s)
        self.period_s = period_s
        self.slices = segment_slices(plan)
        self.n_total = self.slices[-1].stop
        # the goal position of each feature is its own segment's end image
        self.s_goal_px = np.concatenate([plan.segment(i).x_goal_px for i in range(1, plan.n_links + 1)])
        self.handovers = 0
        self._last_primary = 1

    def command(self, t_s: float, s_px: np.ndarray, valid: np.ndarray) -> ControlOutput:
        refs = self.plan.handover_references(t_s, self.duration_s)
        s_star_all = np.full((self.n_total, 2), np.nan)
        twists, weights = [], []
        primary = max(refs, key=lambda r: r[1])[0]
        for k, w, s_star, ds, z in refs:
            sl = self.slices[k - 1]
            if self.round_corners:
                # the path with rounded corners (continuous velocity at relays); secant
                # feed-forward over the control period
                s_star, z = self.plan.blended_reference(k, t_s, self.duration_s)
                dt = self.period_s or 1e-3
                ds = (self.plan.blended_reference(k, t_s + dt, self.duration_s)[0] - s_star) / dt
            elif self.period_s:
                ds = (self.plan.segment(k).reference(t_s + self.period_s, self.duration_s)[0] - s_star) / self.period_s
            s_star_all[sl] = s_star
            v = valid[sl] & np.all(np.isfinite(s_px[sl]), axis=1)
            if v.sum() < 4 or w <= 0:
                continue
            L = interaction_matrix(s_star[v], z[v], self.K)
            e = (s_px[sl][v] - s_star[v]).ravel()
            twists.append(-self.gains.gain * solve_least_squares(L, e) + solve_least_squares(L, ds[v].ravel()))
            weights.append(w)
        if not twists:
            raise RelaynavError(f"no segment has 4 valid features at t = {t_s:.2f} s")
        wsum = sum(weights)
        twist = sum(wk / wsum * tk for wk, tk in zip(weights, twists))
        twist, sat = limit_twist(twist, self.gains.v_max, self.gains.w_max)
        if primary != self._last_primary:
            self.handovers += 1
            self._last_primary = primary
        sl = self.slices[primary - 1]
        v = valid[sl] & np.all(np.isfinite(s_px[sl]), axis=1)
        te = mean_distance_px(s_px[sl], s_star_all[sl], v)
        ge = mean_distance_px(s_px[sl], self.s_goal_px[sl], v)
        return ControlOutput(twist, s_star_all, te, ge, sat)


class RelayIdealFeatures:
    """Ideal measurements of each segment's known world points ((n_i, 3) each)."""

    name = "ideal"

    def __init__(self, plan, duration_s: float, p_world_per_segment, K_true, width_px, height_px):
        from relaynav.servo.kinematic import IdealFeatures

        self.plan, self.duration_s = plan, duration_s
        self.slices = segment_slices(plan)
        self.sources = [IdealFeatures(p, K_true, width_px, height_px) for p in p_world_per_segment]

    def measure(self, T_world_cam, frame=None, t_s=0.0):
        s = np.full((self.slices[-1].stop, 2), np.nan)
        valid = np.zeros(len(s), dtype=bool)
        for i in segments_in_use(self.plan, t_s, self.duration_s):
            x, v = self.sources[i - 1].measure(T_world_cam)
            s[self.slices[i - 1]], valid[self.slices[i - 1]] = x, v
        return s, valid


class RelayImageFeatures:
    """Image measurements through the chain: one tracker per segment in use.

    Segment 1 starts from the matched points of the start image. Each next segment is
    started ``lead_s`` before its hand-over window by finding its points (given in the
    relay image ``I_{i-1}``) in the current frame (:func:`transfer_points`).
    """

    name = "image"

    def __init__(self, plan, duration_s: float, relay_images, start_frame_rgb, lead_s: float = 0.5,
                 tracker_config=None):
        from relaynav.features.tracking import ImageFeatureTracker, TrackerConfig

        # The links' points must be the tracker's own corners (relaynav.features.tracking.
        # match_start_goal): snapping to fresh corners would move any other detector's
        # points off their physical points (measured: most tracks then fail the outlier gate).
        self.cfg = tracker_config or TrackerConfig()

        self.plan, self.duration_s, self.lead_s = plan, duration_s, lead_s
        self.relay_images = relay_images  # I_0 .. I_N (RGB or gray)
        self.slices = segment_slices(plan)
        seg1 = plan.segment(1)
        self.trackers = {1: ImageFeatureTracker(start_frame_rgb, seg1.x_start_px, seg1.x_goal_px, self.cfg,
                                                goal_image=relay_images[1])}
        self.started = {1}
        self.handover_found = []  # (segment, found, total) at each start
        self.lost_per_segment = {}  # segment -> tracks lost by cause

    def measure(self, T_world_cam, frame=None, t_s=0.0):
        from relaynav.errors import DegenerateGeometryError
        from relaynav.features.tracking import ImageFeatureTracker, transfer_points

        need = segments_in_use(self.plan, t_s, self.duration_s, self.lead_s)
        for i in sorted(need - self.started):
            seg = self.plan.segment(i)
            img = frame.rgb if hasattr(frame, "rgb") else frame
            try:
                x, found = transfer_points(self.relay_images[i - 1], img, seg.x_start_px, self.cfg)
            except DegenerateGeometryError:
                x, found = seg.x_start_px.copy(), np.zeros(seg.n_points, dtype=bool)
            self.handover_found.append((i, int(found.sum()), seg.n_points))
            tr = ImageFeatureTracker(img, x, seg.x_goal_px, self.cfg, valid=found, goal_image=self.relay_images[i])
            self.trackers[i] = tr
            self.started.add(i)
        for i in list(self.trackers):
            if i not in need and i < max(need):
                self.lost_per_segment[i] = dict(self.trackers[i].lost)
                del self.trackers[i]  # a finished segment: stop tracking its points
        s = np.full((self.slices[-1].stop, 2), np.nan)
        valid = np.zeros(len(s), dtype=bool)
        for i, tr in self.trackers.items():
            x, v = tr.measure(T_world_cam, frame)
            s[self.slices[i - 1]], valid[self.slices[i - 1]] = x, v
        return s, valid
