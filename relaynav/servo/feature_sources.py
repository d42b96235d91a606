"""Servo on the optimal relay path: weighted features from several source images (spec section 8).

The plan (:class:`relaynav.planning.optimal_relay.OptimalRelayPlan`) stacks the features
of every chain image with a visibility weight ``W`` each. The control law is the
weighted one of Garcia-Aracil et al. (T-RO 2005):

    e_W = W (s - s*),   L_W = W L̂,   T_c = -λ L_W^+ e_W + L_W^+ W ds*/dt

so features enter and leave without a jump in the command. Two factors only the
measurement knows multiply the plan's visibility weights: a feature newly measured (found
when its source enters, or re-found) ramps in over a few control periods rather than at
once, and near the goal the goal image's own features take over from the other sources
(theirs are predicted through the chain, with its error). :class:`SourceImageFeatures`
measures each source's features from the moment their weight rises (found in the live
image from the source image, then tracked) until it has fallen back to zero. A feature
that is not measured is NaN, never a number. :func:`match_link` gives the chain's links
their points the same way: each found by its own alignment against the relay image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.errors import DegenerateGeometryError, RelaynavError
from relaynav.geometry.interpolation import smoothstep
from relaynav.servo.controllers import ControlOutput, ServoGains, mean_distance_px
from relaynav.servo.interaction import interaction_matrix, limit_twist


@dataclass(frozen=True, eq=False)
class LinkMatch:
    """One link's points as the sources measure them (:func:`match_link`).

    x_prev_px, x_next_px : (n, 2) the points in ``I_{i-1}`` and ``I_i``; G_prev_next : (3, 3)
    the plane's collineation (``x_prev ~ G x_next``); on_plane : (n,) bool, the plane's
    points (placed on G in ``I_{i-1}``), the others a surface off it (a block's).
    """

    x_prev_px: np.ndarray
    x_next_px: np.ndarray
    G_prev_next: np.ndarray
    on_plane: np.ndarray


#: residual (px) of a point's own alignment to the link's collineation under which it is the plane's
LINK_PLANE_TOL_PX = 0.5


#: grid (px) of the off-plane points kept: one per cell, dense enough to outline a block
OFF_PLANE_CELL_PX = 6


def _off_plane_matches(gn, gp, G, xn_sift, xp_sift, cfg, x_plane=None):
    """``(x_next (k, 2), x_prev (k, 2))``: the surfaces off the plane (a block's top and
    sides) in a link: the SIFT matches that the plane's collineation misses by more than
    twice :data:`LINK_PLANE_TOL_PX` and the epipolar geometry of all matches keeps (a
    wrong match is neither), at most one per :data:`OFF_PLANE_CELL_PX` cell, each refined
    by KLT of ``I_i``'s patch warped by the plane's collineation from its SIFT position (a
    block's top is parallel to the plane: the warp is its own up to the parallax) and
    kept when it aligns back within ``fb_max_px``, agrees with SIFT within 2 px and stays
    off the plane. Enough of them outline each block for the occlusion model
    (:mod:`relaynav.planning.occlusion`)."""
    import cv2

    from relaynav.features.alignment import align_points, apply_collineation

    none = np.zeros((0, 2)), np.zeros((0, 2))
    if len(xn_sift) < 8:
        return none
    F, fm = cv2.findFundamentalMat(xn_sift, xp_sift, cv2.USAC_MAGSAC, 1.0, 0.999, 5000)
    if F is None or F.shape != (3, 3):
        return none
    par = np.linalg.norm(apply_collineation(G, xn_sift) - xp_sift, axis=1)
    cand = fm.ravel().astype(bool) & (par > 2.0 * LINK_PLANE_TOL_PX)
    if not cand.any():
        return none
    xn, xp0 = xn_sift[cand], xp_sift[cand]
    cell = (xn // OFF_PLANE_CELL_PX).astype(int)
    _, first = np.unique(cell[:, 0] * 100000 + cell[:, 1], return_index=True)
    xn, xp0 = xn[first], xp0[first]
    x, ok = align_points(gn, gp, G, xn, xp0, cfg=cfg, check_back=np.ones(len(xn), bool))
    with np.errstate(invalid="ignore"):
        ok &= np.linalg.norm(x - xp0, axis=1) < 2.0
        ok &= np.linalg.norm(x - apply_collineation(G, xn), axis=1) > 2.0 * LINK_PLANE_TOL_PX
    xn, x = xn[ok], x[ok]
    if len(xn) and x_plane is not None:
        xn2, x2 = _grow_off_plane(gn, gp, G, F, xn, x, x_plane, cfg)
        xn, x = np.vstack([xn, xn2]), np.vstack([x, x2])
    return xn, x


def _grow_off_plane(gn, gp, G, F, xn_seed, xp_seed, x_plane, cfg):
    """More points of the surfaces the off-plane matches ``(xn_seed, xp_seed)`` lie on: the
    textured pixels of ``I_i`` (a grid of :data:`OFF_PLANE_CELL_PX` cells) away from the
    plane's points ``x_plane`` and within 3 cells of a seed, each aligned by KLT from the
    plane's prediction plus its nearest seed's parallax (a block's top moves as one), kept
    when it aligns back, lies on its epipolar line within a pixel and stays off the plane;
    the others whose patch does not align on the plane either are placed at their seed's
    parallax. A block is then outlined by its top as ``I_i`` sees it, not by its few SIFT
    matches."""
    import dataclasses

    import cv2
    from scipy.spatial import cKDTree

    from relaynav.features.alignment import align_points, apply_collineation, grid_points

    h, w = gn.shape
    mask = np.ones((h, w), np.uint8)
    for u, v in np.round(x_plane).astype(int):
        cv2.circle(mask, (int(u), int(v)), OFF_PLANE_CELL_PX, 0, -1)
    cand = grid_points(gn, mask, dataclasses.replace(cfg, grid_cell_px=OFF_PLANE_CELL_PX, max_points=2000))
    if not len(cand):
        return np.zeros((0, 2)), np.zeros((0, 2))
    dist, idx = cKDTree(xn_seed).query(cand)
    near = dist < 3 * OFF_PLANE_CELL_PX
    cand, idx = cand[near], idx[near]
    par = xp_seed - apply_collineation(G, xn_seed)
    init = apply_collineation(G, cand) + par[idx]
    x, ok = align_points(gn, gp, G, cand, init, cfg=cfg, check_back=np.ones(len(cand), bool))
    with np.errstate(invalid="ignore"):
        lines = np.column_stack([cand, np.ones(len(cand))]) @ F.T  # x_prev^T F x_next = 0
        epi = (np.abs(np.sum(lines * np.column_stack([x, np.ones(len(x))]), axis=1))
               / np.linalg.norm(lines[:, :2], axis=1))
        ok &= (epi < 1.0) & (np.linalg.norm(x - init, axis=1) < 3.0)
        ok &= np.linalg.norm(x - apply_collineation(G, cand), axis=1) > 2.0 * LINK_PLANE_TOL_PX
    # the others that are not the plane's either (their patch does not align on the plane's
    # collineation: a block's side at another parallax, its top's plainer parts): at their
    # seed's parallax, where the block's top would put them; their only use is to outline
    # the block (towards the camera for a side's pixel: the block then hides more, never
    # less; :func:`relaynav.planning.occlusion.seen_prisms` keeps it off what the cameras saw)
    x_pl, ok_pl = align_points(gn, gp, G, cand, cfg=cfg)
    with np.errstate(invalid="ignore"):
        plane = ok_pl & (np.linalg.norm(x_pl - apply_collineation(G, cand), axis=1) < 2.0 * LINK_PLANE_TOL_PX)
    keep = ok | ~plane
    return cand[keep], np.where(ok[:, None], x, init)[keep]


def align_plane(gray_a: np.ndarray, gray_b: np.ndarray, G_b_a: np.ndarray, cfg, passes: int = 3,
                names: tuple = ("one image", "the other")):
    """The plane's collineation ``x_b ~ G x_a`` refined by warp-and-align from an estimate
    ``G_b_a`` (3, 3) (a SIFT homography, a stored one): a grid of A's textured pixels seen
    in B, each aligned by KLT in A warped by G, the collineation refitted robustly on the
    alignments within :data:`LINK_PLANE_TOL_PX` of it, ``passes`` times (the first pass
    from the estimate, within a pixel or two, the others from the fit).

    Returns ``(G (3, 3), x_a (m, 2) the grid, plane (m,) bool: the points on the final
    collineation)``. Raises :class:`DegenerateGeometryError` (naming the images as
    ``names``) when fewer than ``cfg.min_matches`` points are seen or on the plane.
    """
    from relaynav.features.alignment import align_points, apply_collineation, fit_plane_collineation, grid_points, \
        visible_region

    G = np.asarray(G_b_a, dtype=float)
    xa = grid_points(gray_a, visible_region(G, gray_a.shape, gray_b.shape, cfg.border_px), cfg)
    if len(xa) < cfg.min_matches:
        raise DegenerateGeometryError(f"only {len(xa)} textured points of {names[0]} are seen in {names[1]}")
    plane = np.zeros(len(xa), dtype=bool)
    for k in range(passes):
        x, ok = align_points(gray_a, gray_b, G, xa, cfg=cfg)
        with np.errstate(invalid="ignore"):
            res = np.linalg.norm(x - apply_collineation(G, xa), axis=1)
        near = ok & (res < (4.0 if k == 0 else 2.0) * LINK_PLANE_TOL_PX)
        G_new, inl = fit_plane_collineation(xa[near], x[near], LINK_PLANE_TOL_PX)
        if G_new is None:
            raise DegenerateGeometryError(f"only {int(near.sum())} points of {names[0]} align with the plane "
                                          f"in {names[1]}")
        G = G_new
        plane = np.zeros(len(xa), dtype=bool)
        plane[np.flatnonzero(near)[inl]] = True
    if plane.sum() < cfg.min_matches:
        raise DegenerateGeometryError(f"only {int(plane.sum())} points of {names[0]} are on the plane in {names[1]}")
    return G, xa, plane


def match_link(img_prev, img_next, cfg=None, passes: int = 3) -> LinkMatch:
    """The points of the link ``(I_{i-1}, I_i)``: a grid of ``I_i``'s textured pixels found in
    ``I_{i-1}`` each by its own alignment, the plane's collineation fitted on them.

    The SIFT collineation of the dominant plane predicts every point; the image ``I_i`` is
    warped by it into ``I_{i-1}``'s view and each point aligned there by KLT (the patch as
    ``I_{i-1}`` sees it: exact for the plane's points); the collineation is refitted
    robustly on the alignments that agree with it within :data:`LINK_PLANE_TOL_PX` and the
    warp-and-align repeated from it. Each alignment is local: a textured surface off the
    plane (a block standing on it) cannot pull the plane's collineation, as it pulls one
    photometric alignment of the whole view (the mean distance to the true collineation
    over the view, per link of relief-blocks chains, measured: 0.01-0.06 px with this,
    0.07-5.3 px with the ECC alignment of
    :func:`relaynav.features.alignment.match_start_goal_dense`, 0.16-1.7 px with Harris
    corners matched through SIFT). The plane's points are placed on the
    final collineation; the points off it are the SIFT matches of the other surfaces, each
    refined by KLT and checked forward-backward (:func:`_off_plane_matches`).

    Raises :class:`DegenerateGeometryError` when the images share too little.
    """
    from relaynav.features.alignment import AlignConfig, apply_collineation, sift_collineation, to_gray

    cfg = cfg or AlignConfig()
    gp, gn = to_gray(img_prev), to_gray(img_next)
    G, _, (xn_sift, xp_sift, _) = sift_collineation(gn, gp, cfg, with_matches=True)  # x_prev ~ G x_next
    G, xn, plane = align_plane(gn, gp, G, cfg, passes, names=("I_i", "I_(i-1)"))
    xn_off, xp_off = _off_plane_matches(gn, gp, G, xn_sift, xp_sift, cfg, x_plane=xn[plane])
    x_next = np.vstack([xn[plane], xn_off])
    x_prev = np.vstack([apply_collineation(G, xn[plane]), xp_off])
    on = np.concatenate([np.ones(int(plane.sum()), bool), np.zeros(len(xn_off), bool)])
    return LinkMatch(x_prev, x_next, G, on)


class WeightedPlannedController:
    """Tracks an optimal relay plan with the weighted control law (module doc)."""

    name = "planned"

    def __init__(self, plan, K: np.ndarray, gains: ServoGains, duration_s: float, period_s: float,
                 ramp_steps: int = 10, goal_takeover: float = 12.0, takeover_steps: int = 50):
        self.plan = plan
        self.ramp_steps, self.goal_takeover = int(ramp_steps), float(goal_takeover)
        self.takeover_steps, self._fade = int(takeover_steps), 1.0
        self._age = np.zeros(plan.n_points)
        self.K = np.asarray(K, dtype=float)
        self.gains = gains
        self.duration_s = float(duration_s)
        self.period_s = float(period_s)
        self.goal_rows = plan.goal_rows
        # the goal is the goal image's own features; the other sources' have no goal position
        self.s_goal_px = np.full((plan.n_points, 2), np.nan)
        self.s_goal_px[self.goal_rows] = plan.points(1.0)[self.goal_rows]
        self.handovers = 0
        self._primary = 0

    def update_weights(self, w_plan: np.ndarray, measured: np.ndarray) -> np.ndarray:
        """The weights the law uses this period (the call advances the features' measured ages):
        the plan's visibility weights (m,), times what only the
        measurement knows (module doc): a feature newly measured ramps in over
        ``ramp_steps`` control periods, and the other sources fade out as the goal image's
        measured features (exact near the goal, where the others carry the chain's error)
        reach ``goal_takeover`` in weight."""
        self._age = np.where(measured, self._age + 1, 0)
        w = w_plan * smoothstep(self._age / self.ramp_steps)
        goal = np.zeros(len(w), dtype=bool)
        goal[self.goal_rows] = True
        s_goal = float(np.sum(w[goal & measured]))
        target = 1.0 - float(smoothstep((s_goal - self.goal_takeover) / self.goal_takeover))
        # at most 1/takeover_steps per period: the sources disagree by the chain's error
        # (a pixel or two), and a quick swap of their weights would move the feedback term
        # by that much at once
        step = 1.0 / self.takeover_steps
        self._fade = float(np.clip(target, self._fade - step, self._fade + step))
        return np.where(goal, w, w * self._fade)

    def command(self, t_s: float, s_px: np.ndarray, valid: np.ndarray) -> ControlOutput:
        s_star, ds, z, w_plan = self.plan.reference(t_s, self.duration_s, self.period_s)
        measured = valid & np.all(np.isfinite(s_px), axis=1)
        w = self.update_weights(w_plan, measured)
        v = measured & (w > 0) & np.all(np.isfinite(s_star), axis=1) & (z > 0)
        if v.sum() < 4:
            raise RelaynavError(f"fewer than 4 weighted features measured at t = {t_s:.2f} s: the view is not "
                                "covered")
        W = np.repeat(w[v], 2)
        L = W[:, None] * interaction_matrix(s_star[v], z[v], self.K)
        Lp = np.linalg.pinv(L, rcond=1e-10)
        twist = -self.gains.gain * Lp @ (W * (s_px[v] - s_star[v]).ravel()) + Lp @ (W * ds[v].ravel())
        twist, sat = limit_twist(twist, self.gains.v_max, self.gains.w_max)
        # the source that weighs most: a hand-over when it changes
        src = self.plan.source_of
        primary = int(np.argmax(np.bincount(src[v], weights=w[v], minlength=self.plan.n_sources)))
        if primary != self._primary:
            self.handovers += 1
            self._primary = primary
        used = v & (w >= 0.5)
        s_ref = np.where((w > 0)[:, None], s_star, np.nan)
        goal = np.zeros(len(v), dtype=bool)
        goal[self.goal_rows] = True
        goal_err = mean_distance_px(s_px, self.s_goal_px, valid & goal & np.all(np.isfinite(s_px), axis=1))
        return ControlOutput(twist, s_ref, mean_distance_px(s_px, s_star, used if used.any() else v),
                             goal_err, sat)


#: a source's features are measured in a frame only when this many agree on its collineation
#: (the least the tracker fits one on: relaynav.features.alignment.fit_plane_collineation)
MIN_SOURCE_MEASURED = 8


def _on_collineation(tracker, x, valid) -> bool:
    """The tracker placed its measured features on a collineation it refitted on them this
    frame (it had enough agreeing alignments); False when it fell back to KLT alone."""
    from relaynav.features.alignment import apply_collineation

    x = np.asarray(x, dtype=float)[valid]
    return bool(np.allclose(x, apply_collineation(tracker.G, tracker.x_ref_px[valid]), atol=1e-6))


class SourceImageFeatures:
    """Measures the features of every source image whose weight is, or is about to be, non-zero.

    ``source_images``: RGB images of the chain, index r = plan's source (0 the start image,
    the last the goal image). A source's features are found in the live frame when its
    weight rises (``lead_s`` ahead): the source image is warped by the plan's predicted
    collineation into the live view and every feature aligned there at once by KLT (the
    warped patch looks as the live camera sees it). From then on the same warp-and-align
    measures them each frame against the source image itself, from the collineation of the
    last frames (:class:`relaynav.features.alignment.WarpAlignTracker`): no frame-to-frame
    drift, and a feature that left the view or failed once is measured again when it is
    seen. Every feature is a plane point, placed on the refitted collineation; one whose own
    alignment the collineation does not explain (hidden by a block, or a surface's edge
    crossing its patch) is not measured in that frame, never taken for a point off the
    plane (it would then be measured by KLT alone, on whatever now covers it). The bound is
    tight (``fit_tol_px``: an alignment within twice it of the refitted collineation; 99 %
    of the visible features' alignments are within 0.5 px, measured on relief-blocks) so
    that a feature hidden by a block, whose KLT wanders on the block's texture, is seldom
    taken; and a source is measured only in a frame where at least
    :data:`MIN_SOURCE_MEASURED` of its features agree on one collineation, refitted on them
    (fewer cannot check each other: KLT alone, gated by the prediction, follows whatever
    is there).
    """

    name = "image"

    def __init__(self, plan, duration_s: float, source_images, start_frame_rgb, lead_s: float = 0.5,
                 tracker_config=None, find_radius_px: float = 4.0, fit_tol_px: float = 0.25):
        import dataclasses

        from relaynav.features.alignment import AlignConfig, WarpAlignTracker

        self.cfg = dataclasses.replace(tracker_config or AlignConfig(), gate_px=float(find_radius_px),
                                       fit_tol_px=float(fit_tol_px))
        self.plan, self.duration_s, self.lead_s = plan, float(duration_s), float(lead_s)
        self.images = list(source_images)
        if len(self.images) != plan.n_sources:
            raise RelaynavError(f"{len(self.images)} source images for a plan of {plan.n_sources} sources")
        self.rows = [np.flatnonzero(plan.source_of == r) for r in range(plan.n_sources)]
        x0 = plan.x_source_px[self.rows[0]]
        # source 0 is the start image, the first frame: its features are where they were found
        self.trackers = {0: WarpAlignTracker(self.images[0], x0, x0, np.eye(3), cfg=self.cfg)}
        self.min_self_predicted = 12
        self.found = []  # (source, t_s, found, total) each time a source's features are looked for
        self.lost = {}  # source -> features not measured, frames x features, by cause

    def _needed(self, t_s: float) -> set:
        need = set()
        for tt in (t_s, t_s + self.lead_s):
            t = min(max(tt / self.duration_s, 0.0), 1.0) if self.duration_s > 0 else 1.0
            w = self.plan.weights(t)
            need |= {r for r in range(self.plan.n_sources) if np.any(w[self.rows[r]] > 0)}
        return need

    def _plan_collineation(self, r: int, t_s: float):
        """``(G_live_source, predicted (k, 2))``: source r's features where the plan puts them at
        ``t_s`` (NaN behind the camera) and their collineation (None for fewer than 4). The
        servo keeps the camera within pixels of the plan, which is exact for the plane points."""
        from relaynav.geometry.homography import fit_homography_dlt

        t = min(max(t_s / self.duration_s, 0.0), 1.0) if self.duration_s > 0 else 1.0
        rows = self.rows[r]
        pred = self.plan.points(t)[rows]
        ok = np.all(np.isfinite(pred), axis=1) & (self.plan.depths(t)[rows] > 0)
        if ok.sum() < 4:
            return None, pred
        try:
            G = fit_homography_dlt(self.plan.x_source_px[rows][ok], pred[ok])  # x_live ~ G x_source
        except DegenerateGeometryError:
            return None, pred
        return G, np.where(ok[:, None], pred, np.nan)

    def _find(self, r: int, gray: np.ndarray, t_s: float):
        """A tracker of source r's features, started in the live image from the plan's
        collineation at ``t_s``; None when the plan predicts too few of them in front of the camera.

        Returns ``(tracker or None, found (k,) bool)``.
        """
        from relaynav.features.alignment import WarpAlignTracker

        G, pred = self._plan_collineation(r, t_s)
        if G is None:
            return None, np.zeros(len(self.rows[r]), dtype=bool)
        tr = WarpAlignTracker(self.images[r], self.plan.x_source_px[self.rows[r]], pred, G, cfg=self.cfg,
                              first_is_measured=False)
        _, found = tr.align(gray, G_pred=G)
        return tr, found

    def measure(self, T_world_cam, frame=None, t_s=0.0):
        from relaynav.features.alignment import to_gray

        need = self._needed(t_s)
        img = frame.rgb if hasattr(frame, "rgb") else frame
        gray = None if img is None else to_gray(img)
        s = np.full((self.plan.n_points, 2), np.nan)
        valid = np.zeros(self.plan.n_points, dtype=bool)
        fresh = set()
        for r in sorted(need - set(self.trackers)):
            if gray is None:
                continue
            tr, found = self._find(r, gray, t_s)
            self.found.append((r, float(t_s), int(found.sum()), len(self.rows[r])))
            if tr is not None and found.any():
                self.trackers[r] = tr
                fresh.add(r)
                if found.sum() >= MIN_SOURCE_MEASURED and _on_collineation(tr, tr.pts, found):
                    s[self.rows[r]] = np.where(found[:, None], tr.pts, np.nan)
                    valid[self.rows[r]] = found
        for r in [r for r in self.trackers if r not in need]:
            self.lost[r] = dict(self.trackers[r].lost)
            del self.trackers[r]  # weight back to zero: stop measuring (found again if it rises)
        for r, tr in self.trackers.items():
            if r in fresh:
                continue
            G_plan = None
            if not tr.first and tr.n_measured < self.min_self_predicted and gray is not None:
                # too few measured last frame for the tracker's own prediction (the source's
                # features are entering the view): the plan predicts them
                G_plan, _ = self._plan_collineation(r, t_s)
            if G_plan is not None:
                x, v = tr.align(gray, G_pred=G_plan)
            else:
                x, v = tr.measure(T_world_cam, frame)
            if v.sum() >= MIN_SOURCE_MEASURED and _on_collineation(tr, x, v):
                s[self.rows[r]], valid[self.rows[r]] = x, v
        return s, valid


__all__ = ["LINK_PLANE_TOL_PX", "LinkMatch", "MIN_SOURCE_MEASURED", "SourceImageFeatures", "WeightedPlannedController",
           "match_link"]
