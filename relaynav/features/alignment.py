"""Photometric alignment of a reference image to another view: sub-pixel features of a plane.

Features detected separately in two views disagree by the detectors' noise (Harris
corners paired across a far, tilted view: 0.9 px median against the rendered truth,
measured); a pose computed from a small, far poster is very sensitive to it. Here every
feature is a position chosen in a *reference* image (the goal image, a relay image) and
found in the other view through the reference image itself, warped by the collineation
of the plane (spec section 2: ``x_dst ~ G_dst_src x_src``):

1. :func:`match_start_goal_dense`: the SIFT collineation of the dominant plane initializes
   OpenCV's ECC alignment (``MOTION_HOMOGRAPHY``) of the goal image to the start image over
   the plane's region (pixels that the first alignment leaves far from photometric
   agreement are taken out of the region, then it is aligned again). The features are a
   grid over the goal image (the best-textured pixel of each cell, so hundreds, spread over
   the whole plane), and each plane point is placed on the refined collineation in the
   start image. Points off the plane are refined by KLT against the goal image warped by
   the collineation (the local patch as the start camera sees it, up to the parallax).
2. :class:`WarpAlignTracker`: each frame the reference image is warped ONCE by the
   predicted collineation (constant velocity on the last two), every point is aligned
   against it at once by pyramidal KLT (the warped patch is the point's patch as the live
   camera sees it: no drift, whatever the rotation or scale change since the reference),
   and one least-squares refit of the collineation on the plane points places them. A
   point is measured afresh each frame: one that leaves the view or fails once comes back
   when it is seen again.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from relaynav.errors import DegenerateGeometryError, InputError
from relaynav.features.tracking import first_measurement, frame_gray, to_gray


@dataclass(frozen=True)
class AlignConfig:
    """Alignment parameters (pixels unless named otherwise)."""

    grid_cell_px: int = 16  # one feature per cell of the reference image at most
    min_texture: float = 0.05  # a cell's best min-eigenvalue, as a fraction of the image's 90th percentile
    border_px: int = 12
    max_points: int = 400
    # ECC's Gaussian prefilter: larger ones bias a tilted view (max 0.06 px with 1, 0.19 with 3: measured)
    ecc_gauss_px: int = 1
    ecc_iterations: int = 100
    ecc_eps: float = 1e-6
    region_residual: float = 4.0  # plane region: pixels within this many MADs of the median residual
    klt_window_px: int = 15
    # one pyramid level: the prediction is within pixels, and coarser levels of a warped image
    # (empty borders, aliasing) send points astray (10 % lost, measured, against 0.3 % with one)
    klt_levels: int = 1
    plane_tol_px: float = 1.0  # a point whose own alignment stays this close to the refined collineation is the plane's
    max_parallax_px: float = 25.0  # off-plane points farther than this from the collineation are dropped
    gate_px: float = 3.0  # a tracked point this far from its prediction is not measured this frame
    fb_max_px: float = 0.3  # forward-backward bound of the off-plane points' alignments
    fit_tol_px: float = 0.5  # plane points beyond it from the refitted collineation are not measured
    repredict_px: float = 0.5  # a refit this far from the prediction: warp and align once more
    sift_ratio: float = 0.75
    sift_threshold_px: float = 2.0
    min_matches: int = 8


def apply_collineation(G_dst_src: np.ndarray, x_src_px: np.ndarray) -> np.ndarray:
    """(n, 2) transfer ``G x_src`` (NaN where it is at infinity)."""
    x = np.asarray(x_src_px, dtype=float).reshape(-1, 2)
    y = np.column_stack([x, np.ones(len(x))]) @ np.asarray(G_dst_src, float).T
    with np.errstate(divide="ignore", invalid="ignore"):
        out = y[:, :2] / y[:, 2:3]
    return np.where(np.isfinite(out), out, np.nan)


def _normalized(G: np.ndarray) -> np.ndarray:
    G = np.asarray(G, dtype=float)
    return G / G[2, 2]


def sift_collineation(gray_src: np.ndarray, gray_dst: np.ndarray, cfg: AlignConfig = AlignConfig(),
                      with_matches: bool = False):
    """``(G_dst_src, n_inliers)``: the dominant plane's collineation from SIFT matches (ratio
    test, MAGSAC++); with ``with_matches`` also ``(x_src (m, 2), x_dst (m, 2), inlier (m,))``.
    Raises :class:`DegenerateGeometryError` when the images share too little."""
    sift = cv2.SIFT_create(nfeatures=2000)
    ks, ds = sift.detectAndCompute(gray_src, None)
    kd, dd = sift.detectAndCompute(gray_dst, None)
    if ds is None or dd is None or len(ks) < cfg.min_matches or len(kd) < cfg.min_matches:
        raise DegenerateGeometryError("too few SIFT features to relate the two images")
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(ds, dd, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < cfg.sift_ratio * m[1].distance]
    if len(good) < cfg.min_matches:
        raise DegenerateGeometryError(f"only {len(good)} SIFT matches between the two images: they share too little")
    ps = np.array([ks[m.queryIdx].pt for m in good])
    pd = np.array([kd[m.trainIdx].pt for m in good])
    G, mask = cv2.findHomography(ps, pd, cv2.USAC_MAGSAC, cfg.sift_threshold_px, maxIters=5000, confidence=0.9999)
    if G is None or mask.sum() < cfg.min_matches:
        raise DegenerateGeometryError("no consistent homography between the two images")
    if with_matches:
        return _normalized(G), int(mask.sum()), (ps, pd, mask.ravel().astype(bool))
    return _normalized(G), int(mask.sum())


def _pixel_grid(w: int, h: int) -> np.ndarray:
    return np.column_stack([np.tile(np.arange(w, dtype=float), h), np.repeat(np.arange(h, dtype=float), w)])


def visible_region(G_dst_src: np.ndarray, src_shape, dst_shape, margin_px: float) -> np.ndarray:
    """(H, W) uint8 mask of the source pixels that ``G`` sends inside the destination image
    (``margin_px`` from its border) and in front of it."""
    h, w = src_shape
    hd, wd = dst_shape
    g = _pixel_grid(w, h)
    y = np.column_stack([g, np.ones(len(g))]) @ np.asarray(G_dst_src, float).T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = y[:, 0] / y[:, 2], y[:, 1] / y[:, 2]
    ok = (y[:, 2] > 0) & (u >= margin_px) & (u <= wd - 1 - margin_px) & (v >= margin_px) & (v <= hd - 1 - margin_px)
    return ok.reshape(h, w).astype(np.uint8)


def refine_collineation(template_gray: np.ndarray, input_gray: np.ndarray, G_input_template: np.ndarray,
                        mask: np.ndarray, cfg: AlignConfig = AlignConfig()):
    """``(G_input_template, correlation)``: ECC alignment (``MOTION_HOMOGRAPHY``) of the
    template over ``mask`` to the input image, from ``G_input_template`` (which maps
    template pixels to input pixels). Raises :class:`DegenerateGeometryError` if it diverges."""
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, cfg.ecc_iterations, cfg.ecc_eps)
    try:
        cc, W = cv2.findTransformECC(template_gray.astype(np.float32), input_gray.astype(np.float32),
                                     _normalized(G_input_template).astype(np.float32), cv2.MOTION_HOMOGRAPHY,
                                     crit, mask.astype(np.uint8), cfg.ecc_gauss_px)
    except cv2.error as exc:
        raise DegenerateGeometryError(f"the photometric alignment of the plane did not converge: {exc.err}") from None
    return _normalized(W.astype(float)), float(cc)


def plane_region(template_gray: np.ndarray, input_gray: np.ndarray, G_input_template: np.ndarray,
                 mask: np.ndarray, cfg: AlignConfig = AlignConfig()) -> np.ndarray:
    """The part of ``mask`` where the input warped onto the template agrees with it: pixels
    off the plane (another surface, a moving arm) disagree under the plane's collineation."""
    h, w = template_gray.shape
    back = cv2.warpPerspective(input_gray.astype(np.float32), _normalized(G_input_template), (w, h),
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    t = template_gray.astype(np.float32)
    m = mask.astype(bool)
    # ECC is invariant to gain and offset: compare zero-mean, unit-variance intensities
    a, b = t[m], back[m]
    a = (a - a.mean()) / max(a.std(), 1e-6)
    b = (b - b.mean()) / max(b.std(), 1e-6)
    r = np.zeros((h, w), np.float32)
    r[m] = np.abs(a - b)
    r = cv2.blur(r, (9, 9))
    med = float(np.median(r[m]))
    mad = float(np.median(np.abs(r[m] - med))) + 1e-6
    off = (m & (r > med + cfg.region_residual * 1.4826 * mad)).astype(np.uint8)
    # an off-plane surface disagrees in patches, with speckles of chance agreement inside:
    # close them, and widen it by a KLT window (its edge pixels mix both surfaces)
    k = cfg.klt_window_px | 1
    off = cv2.morphologyEx(off, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    off = cv2.dilate(off, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    return (m & (off == 0)).astype(np.uint8)


def grid_points(gray: np.ndarray, mask: np.ndarray, cfg: AlignConfig = AlignConfig()) -> np.ndarray:
    """(k, 2) integer pixel positions: in each ``grid_cell_px`` cell of ``mask``, the pixel of
    largest min-eigenvalue of the structure tensor (the best one for alignment), when it is
    textured enough; at most ``max_points``, the best-textured kept."""
    h, w = gray.shape
    lam = cv2.cornerMinEigenVal(gray, blockSize=7, ksize=3)
    b = cfg.border_px
    m = mask.astype(bool).copy()
    m[:b], m[h - b:], m[:, :b], m[:, w - b:] = False, False, False, False
    lam = np.where(m, lam, -1.0)
    if not m.any():
        return np.zeros((0, 2))
    thr = cfg.min_texture * float(np.percentile(lam[m], 90))
    c = cfg.grid_cell_px
    pts, score = [], []
    for y0 in range(0, h, c):
        for x0 in range(0, w, c):
            cell = lam[y0:y0 + c, x0:x0 + c]
            k = int(np.argmax(cell))
            val = float(cell.flat[k])
            if val > thr and val > 0:
                pts.append((x0 + k % cell.shape[1], y0 + k // cell.shape[1]))
                score.append(val)
    pts = np.array(pts, dtype=float).reshape(-1, 2)
    if len(pts) > cfg.max_points:
        pts = pts[np.sort(np.argsort(score)[::-1][: cfg.max_points])]
    return pts


def _klt(warped: np.ndarray, live: np.ndarray, x_warped: np.ndarray, x_init: np.ndarray, cfg: AlignConfig):
    """KLT of points at ``x_warped`` in the warped reference into ``live`` from ``x_init``."""
    p0 = x_warped.astype(np.float32).reshape(-1, 1, 2)
    p1 = x_init.astype(np.float32).reshape(-1, 1, 2).copy()
    w = cfg.klt_window_px
    p1, st, _ = cv2.calcOpticalFlowPyrLK(warped, live, p0, p1, winSize=(w, w), maxLevel=cfg.klt_levels,
                                         criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 0.003),
                                         flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    return p1.reshape(-1, 2).astype(float), st.ravel() == 1


def _inside(x: np.ndarray, shape, margin: float) -> np.ndarray:
    h, w = shape
    with np.errstate(invalid="ignore"):
        return (np.all(np.isfinite(x), axis=1) & (x[:, 0] >= margin) & (x[:, 0] <= w - 1 - margin)
                & (x[:, 1] >= margin) & (x[:, 1] <= h - 1 - margin))


def align_points(ref_gray: np.ndarray, live_gray: np.ndarray, G_live_ref: np.ndarray, x_ref_px: np.ndarray,
                 x_init_px: np.ndarray | None = None, cfg: AlignConfig = AlignConfig(), check_back=None):
    """Points of the reference image found in the live one: the reference warped once by
    ``G_live_ref``, each point aligned by KLT from its warped position (``G x_ref``) starting
    at ``x_init_px`` (default ``G x_ref``: exact for plane points).

    ``check_back`` ((n,) bool): those points are aligned back from the live image to the
    warped reference and kept only if they return within ``fb_max_px`` (points off the plane
    have no collineation to check them against).

    Returns ``(x_live_px (n, 2), ok (n,) bool)``; not ok: outside the view or KLT failed.
    """
    h, w = live_gray.shape
    G = _normalized(G_live_ref)
    warped = cv2.warpPerspective(ref_gray, G, (w, h), flags=cv2.INTER_LINEAR)
    xw = apply_collineation(G, x_ref_px)
    x0 = xw if x_init_px is None else np.asarray(x_init_px, float)
    ok = _inside(xw, (h, w), cfg.border_px) & _inside(x0, (h, w), cfg.border_px)
    out = np.full((len(xw), 2), np.nan)
    if ok.any():
        x1, st = _klt(warped, live_gray, xw[ok], x0[ok], cfg)
        idx = np.flatnonzero(ok)
        ok[idx[~st]] = False
        out[idx[st]] = x1[st]
    ok &= _inside(out, (h, w), cfg.border_px)
    back = ok & (np.zeros(len(ok), bool) if check_back is None else np.asarray(check_back, bool))
    if back.any():
        xb, stb = _klt(live_gray, warped, out[back], xw[back], cfg)
        bad = ~stb | (np.linalg.norm(xb - xw[back], axis=1) > cfg.fb_max_px)
        ok[np.flatnonzero(back)[bad]] = False
    return out, ok


def fit_plane_collineation(x_ref_px: np.ndarray, x_live_px: np.ndarray, tol_px: float):
    """``(G_live_ref, inliers)``: robust (RANSAC at ``2 tol_px``) then least-squares refits of
    the collineation on the points within ``tol_px``; None when fewer than 8 agree."""
    if len(x_ref_px) < 8:
        return None, np.zeros(len(x_ref_px), dtype=bool)
    G, m = cv2.findHomography(x_ref_px, x_live_px, cv2.RANSAC, 2.0 * tol_px, maxIters=2000, confidence=0.999)
    if G is None or m.sum() < 8:
        return None, np.zeros(len(x_ref_px), dtype=bool)
    inl = m.ravel().astype(bool)
    for _ in range(2):
        G2, _ = cv2.findHomography(x_ref_px[inl], x_live_px[inl], 0)
        if G2 is None:
            break
        G = G2
        err = np.linalg.norm(apply_collineation(G, x_ref_px) - x_live_px, axis=1)
        new = err < tol_px
        if new.sum() < 8:
            break
        inl = new
    return _normalized(G), inl


def _off_plane_points(gg, gs, G, region, pg_sift, ps_sift, cfg: AlignConfig):
    """Points off the plane: SIFT matches outside the plane's region, consistent with the
    epipolar geometry of all matches, each refined by KLT of its goal patch warped by the
    plane's collineation (the local warp predicted, up to the surface's slant) from the
    SIFT position (the parallax predicted), and checked forward-backward."""
    xg_off, xs_off = np.zeros((0, 2)), np.zeros((0, 2))
    if len(pg_sift) < 8:
        return xg_off, xs_off
    F, fm = cv2.findFundamentalMat(pg_sift, ps_sift, cv2.USAC_MAGSAC, 1.0, 0.999, 5000)
    if F is None or F.shape != (3, 3):
        return xg_off, xs_off
    par = np.linalg.norm(apply_collineation(G, pg_sift) - ps_sift, axis=1)
    u = np.clip(np.round(pg_sift).astype(int), 0, [gg.shape[1] - 1, gg.shape[0] - 1])
    dist = cv2.distanceTransform((1 - region).astype(np.uint8), cv2.DIST_L2, 3)
    cand = fm.ravel().astype(bool) & (par > cfg.plane_tol_px) & (dist[u[:, 1], u[:, 0]] > cfg.klt_window_px)
    cand &= _inside(pg_sift, gg.shape, cfg.border_px) & _inside(ps_sift, gs.shape, cfg.border_px)
    if not cand.any():
        return xg_off, xs_off
    xg, xs0 = pg_sift[cand], ps_sift[cand]
    # one point per grid cell, as for the plane
    cell = (xg // cfg.grid_cell_px).astype(int)
    _, first = np.unique(cell[:, 0] * 10000 + cell[:, 1], return_index=True)
    xg, xs0 = xg[first], xs0[first]
    x, ok = align_points(gg, gs, G, xg, xs0, cfg=cfg, check_back=np.ones(len(xg), bool))
    with np.errstate(invalid="ignore"):
        ok &= np.linalg.norm(x - xs0, axis=1) < 2.0  # SIFT and the alignment agree
    return xg[ok], x[ok]


@dataclass(frozen=True)
class DenseMatch:
    """Start-goal correspondences from the photometric alignment of the plane.

    ``x_start_px``, ``x_goal_px`` (n, 2); ``G_start_goal`` (3, 3) maps goal pixels to start
    pixels (refined); ``on_plane`` (n,) bool: placed on it (else refined by KLT);
    ``correlation``: ECC's final correlation; ``n_sift_inliers`` supported the initial G.
    """

    x_start_px: np.ndarray
    x_goal_px: np.ndarray
    G_start_goal: np.ndarray
    on_plane: np.ndarray
    correlation: float
    n_sift_inliers: int


def match_start_goal_dense(img_start, img_goal, cfg: AlignConfig = AlignConfig()) -> DenseMatch:
    """Sub-pixel start-goal correspondences on a grid over the goal image's plane (module doc).

    Raises :class:`DegenerateGeometryError` when the images share too little or the alignment fails.
    """
    gs, gg = to_gray(img_start), to_gray(img_goal)
    G0, n_sift, (pg_sift, ps_sift, _) = sift_collineation(gg, gs, cfg, with_matches=True)
    vis = visible_region(G0, gg.shape, gs.shape, cfg.border_px)
    if vis.sum() < 100:
        raise DegenerateGeometryError("the plane seen in the goal image is hardly seen in the start image")
    G, cc = refine_collineation(gg, gs, G0, vis, cfg)
    region = plane_region(gg, gs, G, visible_region(G, gg.shape, gs.shape, cfg.border_px), cfg)
    G, cc = refine_collineation(gg, gs, G, region, cfg)
    vis = visible_region(G, gg.shape, gs.shape, cfg.border_px)
    region = plane_region(gg, gs, G, vis, cfg)
    # plane points: the grid over the plane region, each placed on the refined collineation
    xg_plane = grid_points(gg, region, cfg)
    x_plane = apply_collineation(G, xg_plane)
    keep = _inside(x_plane, gs.shape, cfg.border_px)
    xg_plane, x_plane = xg_plane[keep], x_plane[keep]
    # each plane point checked on its own: its patch aligned under the collineation must stay
    # on it (a point of another surface inside the region moves by its parallax)
    x_chk, ok_chk = align_points(gg, gs, G, xg_plane, cfg=cfg)
    with np.errstate(invalid="ignore"):
        on = ok_chk & (np.linalg.norm(x_chk - x_plane, axis=1) < cfg.plane_tol_px)
    xg_plane, x_plane = xg_plane[on], x_plane[on]  # the others: at a surface's edge, dropped
    xg_off, xs_off = _off_plane_points(gg, gs, G, region, pg_sift, ps_sift, cfg)
    if len(xg_plane) < cfg.min_matches:
        raise DegenerateGeometryError(f"only {len(xg_plane)} textured points of the goal image's plane are seen "
                                      "in the start image")
    xg = np.vstack([xg_plane, xg_off])
    xs = np.vstack([x_plane, xs_off])
    on = np.concatenate([np.ones(len(xg_plane), bool), np.zeros(len(xg_off), bool)])
    return DenseMatch(x_start_px=xs, x_goal_px=xg, G_start_goal=G, on_plane=on, correlation=cc,
                      n_sift_inliers=n_sift)


class WarpAlignTracker:
    """Measures a reference image's points in each live frame by warp-and-align (module doc).

    ref_image : the reference image (gray or RGB) the points ``x_ref_px`` (n, 2) belong to.
    x_first_px : (n, 2) their positions in the first frame (NaN: not seen there).
    G_first_ref : (3, 3) the first frame's collineation (``x_first ~ G x_ref`` on the plane).
    on_plane : (n,) bool, the plane's points (placed on the refitted collineation; the others
        are measured by KLT alone).
    first_is_measured : the first ``measure`` returns ``x_first_px`` (the start image is the
        first frame of a two-view task) instead of aligning.

    ``measure(T_world_cam, frame, t_s)`` returns ``(s_px (n, 2), valid (n,))``, NaN where not
    measured; the pose is ignored (the ideal and image modes share one interface).
    ``lost`` counts the points not measured per frame, by cause.
    """

    name = "image"

    def __init__(self, ref_image, x_ref_px: np.ndarray, x_first_px: np.ndarray, G_first_ref: np.ndarray,
                 on_plane=None, cfg: AlignConfig = AlignConfig(), first_is_measured: bool = True):
        self.cfg = cfg
        self.ref = to_gray(ref_image)
        self.x_ref_px = np.asarray(x_ref_px, dtype=float).reshape(-1, 2)
        n = len(self.x_ref_px)
        self.on_plane = np.ones(n, bool) if on_plane is None else np.asarray(on_plane, bool).copy()
        self.pts = np.asarray(x_first_px, dtype=float).reshape(-1, 2).copy()
        if self.pts.shape != (n, 2) or self.on_plane.shape != (n,):
            raise InputError(f"x_first_px {self.pts.shape} and on_plane {self.on_plane.shape} must match "
                             f"x_ref_px ({n}, 2)")
        self.valid = np.all(np.isfinite(self.pts), axis=1)
        self.G = _normalized(G_first_ref)
        self._G_prev = self.G.copy()
        self.first = bool(first_is_measured)
        self.lost = {"outside": 0, "klt": 0, "gate": 0, "fit": 0}
        self.n_measured = 0

    def predicted_collineation(self) -> np.ndarray:
        """The next frame's collineation: the last inter-frame motion applied once more."""
        return _normalized(self.G @ np.linalg.inv(self._G_prev) @ self.G)

    def measure(self, T_world_cam=None, frame=None, t_s=None):
        if self.first:
            self.first = False
            return first_measurement(self.pts, self.valid)
        return self.align(frame_gray(frame))

    def _klt_pass(self, gray: np.ndarray, Gp: np.ndarray):
        pred = apply_collineation(Gp, self.x_ref_px)
        # off-plane points: their last position moved as the plane's prediction moved
        prev_plane = apply_collineation(self.G, self.x_ref_px)
        off = (~self.on_plane & self.valid)[:, None]
        init = np.where(off, self.pts + (pred - prev_plane), pred)
        x, ok = align_points(self.ref, gray, Gp, self.x_ref_px, init, self.cfg, check_back=~self.on_plane)
        return pred, init, x, ok

    def align(self, gray: np.ndarray, G_pred: np.ndarray | None = None, classify: bool = False):
        """Measure the points in ``gray`` from ``G_pred`` (default: the constant-velocity prediction).

        The plane points' collineation is refitted on their alignments (robustly: the fit is
        their gate); when it moved them by more than ``repredict_px`` from the prediction
        (a sudden change of motion), the reference is warped again by the refitted
        collineation and aligned once more, so that the patches match the live view.
        ``classify``: the points that KLT finds but the refitted collineation does not explain
        are taken as off the plane from now on (measured by KLT alone), instead of not measured.
        """
        cfg = self.cfg
        Gp = self.predicted_collineation() if G_pred is None else _normalized(G_pred)
        pred, init, x, ok = self._klt_pass(gray, Gp)
        pl = ok & self.on_plane
        G_new, inl = fit_plane_collineation(self.x_ref_px[pl], x[pl], 2.0 * cfg.fit_tol_px)
        if G_new is not None:
            with np.errstate(invalid="ignore"):
                moved = np.nanmedian(np.linalg.norm(apply_collineation(G_new, self.x_ref_px[pl]) - pred[pl], axis=1))
            if moved > cfg.repredict_px:
                Gp = G_new
                pred, init, x, ok = self._klt_pass(gray, Gp)
                pl = ok & self.on_plane
            G_new, inl = fit_plane_collineation(self.x_ref_px[pl], x[pl], cfg.fit_tol_px)
        outside = ~_inside(pred, gray.shape, cfg.border_px)
        klt_fail = ~ok & ~outside
        with np.errstate(invalid="ignore"):
            gate = ok & ~self.on_plane & (np.linalg.norm(x - init, axis=1) > cfg.gate_px)
        ok &= ~gate
        fit_fail = np.zeros(len(ok), bool)
        if G_new is not None:
            # measured: the plane points whose alignment the fit explains (within twice the
            # fit's own bound: a point's single alignment is noisier than the fit)
            with np.errstate(invalid="ignore"):
                res = np.linalg.norm(x - apply_collineation(G_new, self.x_ref_px), axis=1)
            fit_fail = pl & ~(res < 2.0 * cfg.fit_tol_px)
            if classify:
                with np.errstate(invalid="ignore"):
                    par = np.linalg.norm(x - apply_collineation(G_new, self.x_ref_px), axis=1)
                off = fit_fail & (par < cfg.max_parallax_px)
                self.on_plane &= ~off
                fit_fail &= ~off
            ok &= ~fit_fail
            # plane points placed on the refitted collineation: hundreds of alignments
            # average into it, each point then as exact as the plane's fit
            x = np.where(self.on_plane[:, None], apply_collineation(G_new, self.x_ref_px), x)
            # a prediction from elsewhere (or a fit on few points) says nothing of the motion
            # between the last two frames: predict the next one without velocity
            steady = G_pred is None and self.n_measured >= 12
            self._G_prev, self.G = (self.G if steady else G_new), G_new
        else:
            # no plane fit: the alignments alone, gated by the prediction
            with np.errstate(invalid="ignore"):
                far = ok & (np.linalg.norm(x - init, axis=1) > cfg.gate_px)
            gate |= far
            ok &= ~far
            self._G_prev, self.G = Gp, Gp
        for k, m in (("outside", outside), ("klt", klt_fail), ("gate", gate), ("fit", fit_fail)):
            self.lost[k] += int(m.sum())
        self.valid = ok
        self.pts = np.where(ok[:, None], x, self.pts)
        self.n_measured = int(ok.sum())
        return np.where(ok[:, None], x, np.nan), ok.copy()


__all__ = ["AlignConfig", "DenseMatch", "WarpAlignTracker", "align_points", "apply_collineation",
           "fit_plane_collineation", "grid_points", "match_start_goal_dense", "plane_region", "refine_collineation",
           "sift_collineation", "to_gray", "visible_region"]
