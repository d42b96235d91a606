"""Corner matching and frame-to-frame tracking (the paper's relay path and the relay links).

The two-image task and the optimal relay path measure their features with
:mod:`relaynav.features.alignment` instead: a grid of reference-image points placed on the
plane's photometrically refined collineation and re-aligned each frame against the
reference image warped into the live view (a tenth of a pixel of the truth, where the
corners paired here are off by 0.9 px in far views, measured). What follows is kept for
:mod:`relaynav.servo.relay` and the database's relay links.

1. :func:`match_start_goal`: Harris points of the start image matched to Harris points of
   the goal image. OpenCV SIFT matches (ratio test, USAC homography) give the collineation
   of the dominant plane; each start corner is transferred with it and paired with the
   goal corner within ``match_radius_px`` (so both ends of a pair are real corners).
2. :class:`ImageFeatureTracker`: pyramidal KLT frame to frame, with a forward-backward
   check, then each track is *snapped* to a fresh Harris corner (``cornerSubPix``) of the
   current frame within ``snap_radius_px`` of the KLT position. Frame-to-frame KLT drifts
   3-4 px over a 40 deg roll; fresh corners matched to the prediction are within 0.2-0.4 px
   with EGL (measured, shared notes): snapping removes the drift, and near the goal the
   fresh corners are those of the goal image, so the final error is the controller's.
   Tracks whose KLT status fails, whose forward-backward error is large, or which leave
   the dominant plane's homography by far are dropped for good.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from relaynav.errors import DegenerateGeometryError, InputError
from relaynav.geometry.homography import fit_homography_dlt, transfer_error_px


@dataclass(frozen=True)
class TrackerConfig:
    """Detection, matching and tracking parameters (pixels unless named otherwise)."""

    max_corners: int = 300
    quality_level: float = 0.001
    min_distance_px: float = 8.0
    border_px: int = 12
    match_radius_px: float = 2.0
    ransac_threshold_px: float = 2.0  # the SIFT collineation's inlier bound
    klt_window_px: int = 21
    klt_levels: int = 3
    fb_max_px: float = 1.0
    snap_radius_px: float = 1.5
    outlier_px: float = 2.0
    min_matches: int = 8
    lock_radius_px: float = 10.0
    lock_window_px: int = 15


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W) uint8 grayscale from a gray or RGB image."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3].astype(np.uint8), cv2.COLOR_RGB2GRAY)
    if img.ndim != 2 or img.size == 0:
        raise InputError(f"expected a (H, W) or (H, W, 3) image, got shape {np.shape(image)}")
    return img.astype(np.uint8) if img.dtype != np.uint8 else img


def frame_gray(frame) -> np.ndarray:
    """(H, W) uint8 grayscale of a rendered frame (its ``rgb``) or an image; a tracker's
    measurement needs one at every step after the first."""
    if frame is None:
        raise InputError("image features need a rendered frame at each step")
    return to_gray(frame.rgb if hasattr(frame, "rgb") else frame)


def first_measurement(pts_px: np.ndarray, valid: np.ndarray):
    """The first frame's measurement ``(points (n, 2), valid (n,))``: the start positions
    themselves (the frame they were found in), NaN where a point was not found (absent,
    never a position)."""
    return np.where(valid[:, None], pts_px, np.nan), valid.copy()


def detect_corners(gray: np.ndarray, cfg: TrackerConfig, max_corners: int | None = None) -> np.ndarray:
    """(k, 2) sub-pixel Harris corners, away from the border by ``cfg.border_px``."""
    pts = cv2.goodFeaturesToTrack(gray, max_corners or cfg.max_corners, cfg.quality_level, cfg.min_distance_px,
                                  useHarrisDetector=True, k=0.04, blockSize=5)
    if pts is None:
        return np.zeros((0, 2))
    pts = cv2.cornerSubPix(gray, pts.astype(np.float32), (5, 5), (-1, -1),
                           (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 0.001)).reshape(-1, 2)
    h, w = gray.shape
    b = cfg.border_px
    keep = (pts[:, 0] >= b) & (pts[:, 0] < w - b) & (pts[:, 1] >= b) & (pts[:, 1] < h - b)
    return pts[keep].astype(float)


@dataclass(frozen=True)
class StartGoalMatch:
    """Matched corners: ``x_start_px`` (n, 2) with ``x_goal_px`` (n, 2); ``G_start_goal``
    (3, 3) maps goal pixels to start pixels; ``n_sift_inliers`` supports it."""

    x_start_px: np.ndarray
    x_goal_px: np.ndarray
    G_start_goal: np.ndarray
    n_sift_inliers: int


def match_start_goal(img_start, img_goal, cfg: TrackerConfig = TrackerConfig()) -> StartGoalMatch:
    """Harris corners of the start image paired with those of the goal image (module doc)."""
    g0, gf = to_gray(img_start), to_gray(img_goal)
    sift = cv2.SIFT_create(nfeatures=2000)
    k0, d0 = sift.detectAndCompute(g0, None)
    kf, df = sift.detectAndCompute(gf, None)
    if d0 is None or df is None or len(k0) < cfg.min_matches or len(kf) < cfg.min_matches:
        raise DegenerateGeometryError("too few SIFT features to relate the start and goal images")
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(df, d0, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < 0.75 * m[1].distance]
    if len(good) < cfg.min_matches:
        raise DegenerateGeometryError(
            f"only {len(good)} SIFT matches between the start and goal images: they share too little")
    pf = np.array([kf[m.queryIdx].pt for m in good])
    p0 = np.array([k0[m.trainIdx].pt for m in good])
    G, mask = cv2.findHomography(pf, p0, cv2.USAC_MAGSAC, cfg.ransac_threshold_px, maxIters=5000,
                                 confidence=0.9999)
    if G is None or mask.sum() < cfg.min_matches:
        raise DegenerateGeometryError("no consistent homography between the start and goal images")
    n_sift = int(mask.sum())
    c0, cf = detect_corners(g0, cfg), detect_corners(gf, cfg)
    if len(c0) < cfg.min_matches or len(cf) < cfg.min_matches:
        raise DegenerateGeometryError("too few Harris corners in the start or goal image")
    tree = cKDTree(cf)
    for radius in (3.0 * cfg.match_radius_px, cfg.match_radius_px):
        y = np.column_stack([c0, np.ones(len(c0))]) @ np.linalg.inv(G).T
        pred = y[:, :2] / y[:, 2:3]
        dist, idx = tree.query(pred, distance_upper_bound=radius)
        ok = np.isfinite(dist)
        # one goal corner for one start corner: keep the closest claimant
        order = np.argsort(dist[ok])
        used, sel = set(), []
        for j in np.flatnonzero(ok)[order]:
            if idx[j] not in used:
                used.add(idx[j])
                sel.append(j)
        sel = np.array(sorted(sel), dtype=int)
        if len(sel) < cfg.min_matches:
            raise DegenerateGeometryError(
                f"only {len(sel)} Harris corners of the start image have a partner in the goal image")
        xs, xg = c0[sel], cf[idx[sel]]
        G = fit_homography_dlt(xg, xs)
    return StartGoalMatch(x_start_px=xs, x_goal_px=xg, G_start_goal=G / G[2, 2], n_sift_inliers=n_sift)


def transfer_points(img_src, img_dst, x_src_px: np.ndarray, cfg: TrackerConfig = TrackerConfig()):
    """Find points of one image in another: the SIFT homography of the dominant plane
    predicts each point, and pyramidal KLT from the source image warped by it (at the
    prediction) to ``img_dst`` refines it. The points may come from any detector: KLT
    finds the same physical point, where snapping to this module's corners would not.

    Returns ``(x_dst_px (n, 2), found (n,) bool)``; used at a relay hand-over to find the
    next segment's points (given in the relay image) in the current frame.
    """
    m = match_start_goal(img_dst, img_src, cfg)  # G maps src pixels to dst pixels
    y = np.column_stack([x_src_px, np.ones(len(x_src_px))]) @ m.G_start_goal.T
    pred = y[:, :2] / y[:, 2:3]
    g_src, g_dst = to_gray(img_src), to_gray(img_dst)
    # The source image warped into the destination's geometry by the collineation: its
    # patch at each predicted position is the point's patch as the destination sees it
    # (rotation, scale and perspective removed for plane points), which KLT from the raw
    # source image cannot match once the views differ by more than a few tens of degrees.
    h, wd = g_dst.shape
    warped = cv2.warpPerspective(g_src, m.G_start_goal, (wd, h), flags=cv2.INTER_LINEAR)
    w = cfg.klt_window_px
    p0 = pred.astype(np.float32).reshape(-1, 1, 2)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(warped, g_dst, p0, p0.copy(),
                                         winSize=(w, w), maxLevel=cfg.klt_levels,
                                         criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 0.003),
                                         flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p1 = p1.reshape(-1, 2).astype(float)
    found = (st.ravel() == 1) & (np.linalg.norm(p1 - pred, axis=1) < 3.0)
    found &= (p1[:, 0] >= cfg.border_px) & (p1[:, 0] < wd - cfg.border_px)
    found &= (p1[:, 1] >= cfg.border_px) & (p1[:, 1] < h - cfg.border_px)
    return np.where(found[:, None], p1, pred), found


class ImageFeatureTracker:
    """Tracks the matched start corners through the rendered frames (module doc).

    ``measure(T_world_cam, frame)`` returns ``(s_px (n, 2), valid (n,))``; the pose is
    ignored (it is there so that the ideal and image modes share one interface).
    """

    name = "image"

    def __init__(self, img_start, x_start_px: np.ndarray, x_goal_px: np.ndarray,
                 cfg: TrackerConfig = TrackerConfig(), valid=None, goal_image=None):
        self.cfg = cfg
        # Near the goal each point is measured by KLT from the goal image at its goal
        # position ("re-match to the goal image's points"): the measurement is then the
        # same physical point as the goal position, whatever detector produced it, so
        # the servo's final error is the controller's, not the detectors' disagreement.
        self.goal_gray = None if goal_image is None else to_gray(goal_image)
        self.n_locked = 0
        self.lost = {"klt": 0, "forward_backward": 0, "border": 0, "outlier": 0}
        self.prev = to_gray(img_start)
        self.x_goal_px = np.asarray(x_goal_px, dtype=float)
        self.pts = np.asarray(x_start_px, dtype=float).copy()
        self.valid = np.ones(len(self.pts), dtype=bool) if valid is None else np.asarray(valid, bool).copy()
        self.pts[~self.valid] = 0.0
        self.first = True
        self.n_snapped = 0

    def measure(self, T_world_cam=None, frame=None, t_s=None):
        if self.first:
            # The start image is the first frame: the matched corners are the measurement.
            self.first = False
            return first_measurement(self.pts, self.valid)
        gray = frame_gray(frame)
        cfg = self.cfg
        idx = np.flatnonzero(self.valid)
        if len(idx):
            p0 = self.pts[idx].astype(np.float32).reshape(-1, 1, 2)
            lk = dict(winSize=(cfg.klt_window_px, cfg.klt_window_px), maxLevel=cfg.klt_levels,
                      criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
            p1, st1, _ = cv2.calcOpticalFlowPyrLK(self.prev, gray, p0, None, **lk)
            p0b, st2, _ = cv2.calcOpticalFlowPyrLK(gray, self.prev, p1, None, **lk)
            fb = np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1)
            ok_klt = (st1.ravel() == 1) & (st2.ravel() == 1)
            ok_fb = fb < cfg.fb_max_px
            new = p1.reshape(-1, 2).astype(float)
            h, w = gray.shape
            ok_border = (new[:, 0] >= 2) & (new[:, 0] < w - 2) & (new[:, 1] >= 2) & (new[:, 1] < h - 2)
            ok = ok_klt & ok_fb & ok_border
            self.lost["klt"] += int((~ok_klt).sum())
            self.lost["forward_backward"] += int((ok_klt & ~ok_fb).sum())
            self.lost["border"] += int((ok_klt & ok_fb & ~ok_border).sum())
            # Snap to fresh corners: removes the frame-to-frame drift (only for points that
            # are this module's corners: snap_radius_px = 0 turns it off).
            corners = detect_corners(gray, cfg, max_corners=4 * cfg.max_corners) if cfg.snap_radius_px > 0 else []
            if len(corners):
                dist, j = cKDTree(corners).query(new, distance_upper_bound=cfg.snap_radius_px)
                snap = np.isfinite(dist) & ok
                new[snap] = corners[j[snap]]
                self.n_snapped = int(snap.sum())
            self.pts[idx] = new
            self.valid[idx[~ok]] = False
            self._reject_outliers()
            self._lock_to_goal(gray)
        self.prev = gray
        s = np.where(self.valid[:, None], self.pts, np.nan)
        return s, self.valid.copy()

    def _lock_to_goal(self, gray: np.ndarray) -> None:
        v = np.flatnonzero(self.valid)
        self.n_locked = 0
        if self.goal_gray is None or len(v) < 4:
            return
        err = np.linalg.norm(self.pts[v] - self.x_goal_px[v], axis=1)
        if np.median(err) > self.cfg.lock_radius_px:
            return
        w = self.cfg.lock_window_px
        p0 = self.x_goal_px[v].astype(np.float32).reshape(-1, 1, 2)
        init = self.pts[v].astype(np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(
            self.goal_gray, gray, p0, init.copy(), winSize=(w, w), maxLevel=2,
            criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 0.003),
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        p1 = p1.reshape(-1, 2).astype(float)
        ok = (st.ravel() == 1) & (np.linalg.norm(p1 - self.pts[v], axis=1) < 2.0)
        self.pts[v[ok]] = p1[ok]
        self.n_locked = int(ok.sum())

    def _reject_outliers(self) -> None:
        """Drop tracks far off the dominant plane's homography (when the scene is mostly planar)."""
        v = np.flatnonzero(self.valid)
        if len(v) < 8:
            return
        try:
            G, mask = cv2.findHomography(self.x_goal_px[v], self.pts[v], cv2.USAC_MAGSAC, self.cfg.outlier_px)
        except cv2.error:
            return
        if G is None:
            return
        err = transfer_error_px(G, self.x_goal_px[v], self.pts[v])
        if np.mean(err < self.cfg.outlier_px) > 0.7:
            self.valid[v[err >= self.cfg.outlier_px]] = False
            self.lost["outlier"] += int((err >= self.cfg.outlier_px).sum())
