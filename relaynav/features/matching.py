"""Pairwise matching of features and geometric verification by a homography.

:func:`match_features` (features stored earlier, e.g. in a database) and
:func:`match_images` (two images) return a :class:`PairMatch`:

1. candidate matches: nearest neighbour of each descriptor of A among those of B
   (Euclidean on whitened invariants = Mahalanobis; exact, :func:`nearest_neighbours`:
   a float32 screen by BLAS products over blocks of rows, its few best ranked by float64
   distances), across all pyramid levels; kept if it passes a ratio test against the nearest neighbour
   lying elsewhere in B (the same corner detected at two adjacent levels does not count
   as an ambiguity) and is mutual (up to the same tolerance on location);
2. a robust homography (``cv2.findHomography`` with USAC_MAGSAC by default);
3. guided matching: every keypoint of A is mapped by the homography and paired with the
   closest-in-descriptor keypoint of B within ``guided_radius_px`` (found through a grid
   of cells of that size), at a consistent scale;
4. least-squares + Levenberg–Marquardt refit (``cv2.findHomography(method=0)``) on the
   matches within ``inlier_threshold_px``, repeated ``refine_iterations`` times, or until
   a round finds the inliers of the previous one (then every further round would return
   the same homography and matches).

Convention: ``x_b ~ H_b_a x_a`` in homogeneous pixel coordinates ``(u, v, 1)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from relaynav.blas import one_blas_thread
from relaynav.errors import DegenerateGeometryError, InputError
from relaynav.features.extract import FeatureConfig, Features, extract_features
from relaynav.features.whitening import Whitening

_METHODS = {"magsac": cv2.USAC_MAGSAC, "ransac": cv2.RANSAC, "usac": cv2.USAC_DEFAULT}


@dataclass(frozen=True)
class MatchConfig:
    """Parameters of :func:`match_features`.

    Attributes
    ----------
    ratio : float
        Lowe-style ratio: nearest / nearest-elsewhere descriptor distance must be below.
    mutual : bool
        Keep only matches that are also nearest neighbours from B to A.
    n_neighbors : int
        Neighbours searched for the ratio test.
    distinct_radius : float
        Two keypoints closer than ``distinct_radius * scale`` (input px) are the same corner.
    method : str
        ``"magsac"`` (``cv2.USAC_MAGSAC``), ``"ransac"`` or ``"usac"``.
    ransac_threshold_px : float
        Reprojection threshold of the robust estimator, input pixels of B.
    ransac_confidence : float
    ransac_max_iters : int
    guided : bool
        Run guided matching after the first homography.
    guided_radius_px : float
        Search radius of guided matching around the mapped point, pixels of B.
    guided_max_distance : float
        Largest whitened descriptor distance accepted by guided matching.
    guided_scale_ratio : float
        Largest ratio between a B keypoint's scale and the A scale mapped by H (1.32 =
        1.5 pyramid levels).
    inlier_threshold_px : float
        Reprojection error of the final inliers, pixels of B.
    refine_iterations : int
        Refit / re-select rounds.
    min_inliers : int
        Fewer verified matches raise :class:`DegenerateGeometryError`.
    seed : int
        OpenCV RNG seed set before the robust estimation (reproducible results).
    """

    ratio: float = 0.9
    mutual: bool = True
    n_neighbors: int = 6
    distinct_radius: float = 4.0
    method: str = "magsac"
    ransac_threshold_px: float = 3.0
    ransac_confidence: float = 0.999
    ransac_max_iters: int = 20000
    guided: bool = True
    guided_radius_px: float = 3.0
    guided_max_distance: float = 6.0
    guided_scale_ratio: float = 1.32
    inlier_threshold_px: float = 1.5
    refine_iterations: int = 3
    min_inliers: int = 20
    seed: int = 0

    def __post_init__(self) -> None:
        if self.method not in _METHODS:
            raise InputError(f"method must be one of {sorted(_METHODS)}, got {self.method!r}")
        if not 0 < self.ratio <= 1:
            raise InputError(f"ratio must be in (0, 1], got {self.ratio}")
        if self.n_neighbors < 2 or self.min_inliers < 4:
            raise InputError(f"need n_neighbors >= 2 and min_inliers >= 4, got {self.n_neighbors}, {self.min_inliers}")


@dataclass(frozen=True, eq=False)
class PairMatch:
    """Verified matches between images A and B.

    Attributes
    ----------
    n_keypoints_a, n_keypoints_b : int
        Keypoints in each image.
    n_candidates : int
        Descriptor matches passing the ratio and mutual tests (before geometry).
    n_inliers : int
        Verified matches (after guided matching and refit).
    H_b_a : ndarray, shape (3, 3)
        Homography with ``x_b ~ H_b_a x_a``, normalized to ``H[2, 2] = 1``.
    inlier_pairs : ndarray, shape (m, 2), int64
        ``(index in A, index in B)`` of the verified matches.
    x_a_px, x_b_px : ndarray, shape (m, 2)
        Their pixel coordinates in A and B.
    rms_error_px : float
        RMS reprojection error ``|x_b - H x_a|`` of the inliers, pixels of B.
    """

    n_keypoints_a: int
    n_keypoints_b: int
    n_candidates: int
    n_inliers: int
    H_b_a: np.ndarray
    inlier_pairs: np.ndarray
    x_a_px: np.ndarray
    x_b_px: np.ndarray
    rms_error_px: float

    @property
    def inlier_ratio(self) -> float:
        """Verified matches over candidate matches (can exceed 1 with guided matching)."""
        return self.n_inliers / max(self.n_candidates, 1)


def project_points(H_b_a: np.ndarray, x_a_px: np.ndarray) -> np.ndarray:
    """Map (n, 2) pixel points by a 3x3 homography: (n, 2)."""
    x = np.asarray(x_a_px, dtype=np.float64) @ H_b_a[:, :2].T + H_b_a[:, 2]
    return x[:, :2] / x[:, 2:3]


def nearest_descriptors(D2: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``(dist (n, k), idx (n, k))``: the k nearest columns of each row of a squared
    distance matrix (n, m), nearest first (ties to the smaller index), by repeated argmin.
    ``D2`` is overwritten (the chosen entries become inf).

    The distances of the descriptors of two images (800 x 800) make this exact search
    faster than a kd-tree, which degenerates in 24-D.
    """
    n = D2.shape[0]
    k = min(int(k), D2.shape[1])
    rows = np.arange(n)
    idx = np.empty((n, k), dtype=np.int64)
    dist = np.empty((n, k), dtype=D2.dtype)
    for j in range(k):
        c = np.argmin(D2, axis=1)
        idx[:, j] = c
        dist[:, j] = D2[rows, c]
        D2[rows, c] = np.inf
    return np.sqrt(np.maximum(dist, 0.0)), idx


#: Extra neighbours screened in float32 before the exact float64 ranking of
#: :func:`_refine_nearest`.
_SCREEN_EXTRA = 1

#: Rows of the distance matrix screened at a time (a block stays in the CPU's cache
#: through its repeated argmin).
_SCREEN_ROWS = 128


def _screen_nearest(A: np.ndarray, B: np.ndarray, k: int) -> np.ndarray:
    """(n, k) int64: the ``k`` nearest rows of B (m, d) for each row of A (n, d), nearest
    first, by float32 squared distances ``|b|^2 - 2 a.b`` (``|a|^2`` does not change a
    row's order), in blocks of :data:`_SCREEN_ROWS` rows. A screen: its rounding (about
    1e-6 of ``|b|^2``) can swap near ties, which :func:`_refine_nearest` decides."""
    A = np.ascontiguousarray(A, dtype=np.float32)
    Bt = np.ascontiguousarray(np.asarray(B, dtype=np.float32).T * np.float32(-2.0))
    b2 = np.einsum("ij,ij->i", B, B, dtype=np.float32)
    n = len(A)
    idx = np.empty((n, k), np.int64)
    D = np.empty((min(_SCREEN_ROWS, n), Bt.shape[1]), np.float32)
    with one_blas_thread():
        for s in range(0, n, _SCREEN_ROWS):
            e = min(s + _SCREEN_ROWS, n)
            Db = D[:e - s]
            np.matmul(A[s:e], Bt, out=Db)
            Db += b2
            idx[s:e] = nearest_descriptors(Db, k)[1]
    return idx


def _refine_nearest(A: np.ndarray, B: np.ndarray, idx: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest of the screened columns ``idx`` (n, k') of each row, ranked by
    their distances computed directly in float64 (``|a - b|``), ties to the smaller
    index: ``(dist (n, k), idx (n, k))``."""
    A = np.asarray(A, dtype=np.float64)
    diff = A[:, None, :] - np.asarray(B, dtype=np.float64)[idx]
    d = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    # stable: equal distances keep the screen's order, which put the smaller index first
    order = np.argsort(d, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(d, order, 1), np.take_along_axis(idx, order, 1)


def nearest_neighbours(A: np.ndarray, B: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact k nearest rows of B (m, d) for each row of A (n, d): ``(dist (n, k) float64,
    idx (n, k) int64)``, nearest first, ties to the smaller index.

    A float32 screen (:func:`_screen_nearest`, BLAS products by blocks of rows) keeps
    ``k + 1`` candidates per row, ranked then by their float64 distances; the same
    neighbours as the full float64 distance matrix unless float32 rounding (about 1e-6
    relative) moved a true neighbour past two others at once: not seen on 540 database
    pairs (identical matches).
    """
    k = min(int(k), len(B))
    idx = _screen_nearest(A, B, min(k + _SCREEN_EXTRA, len(B)))
    return _refine_nearest(A, B, idx, k)


def candidate_matches(fa: Features, fb: Features, config: MatchConfig = MatchConfig()) -> np.ndarray:
    """Ratio-tested (mutual) nearest-neighbour matches, (m, 2) int64 index pairs (A, B)."""
    _check_pair(fa, fb)
    k = min(config.n_neighbors, len(fb))
    # nearest B descriptors of each A one and (mutual) nearest A descriptor of each B one
    dist, idx = nearest_neighbours(fa.descriptors, fb.descriptors, k)
    first = idx[:, 0]
    # Nearest neighbour lying elsewhere: skip neighbours at the first one's location.
    gap = np.linalg.norm(fb.keypoints_px[idx] - fb.keypoints_px[first][:, None, :], axis=2)
    tol = config.distinct_radius * fb.scale[first][:, None]
    elsewhere = gap > tol
    elsewhere[:, 0] = False
    has = elsewhere.any(axis=1)
    j2 = np.where(has, np.argmax(elsewhere, axis=1), k - 1)
    d2 = dist[np.arange(len(fa)), j2]
    ok = dist[:, 0] < config.ratio * d2
    pairs = np.stack([np.arange(len(fa)), first], axis=1)[ok]
    if config.mutual and len(pairs):
        # nearest A descriptor of each B one that a kept match uses (only those)
        cols, inv = np.unique(pairs[:, 1], return_inverse=True)
        back = nearest_neighbours(fb.descriptors[cols], fa.descriptors, 1)[1][:, 0][inv.reshape(-1)]
        gap_a = np.linalg.norm(fa.keypoints_px[back] - fa.keypoints_px[pairs[:, 0]], axis=1)
        pairs = pairs[gap_a <= config.distinct_radius * fa.scale[pairs[:, 0]]]
    return pairs.astype(np.int64)


def _check_pair(fa: Features, fb: Features) -> None:
    if not isinstance(fa, Features) or not isinstance(fb, Features):
        raise InputError(f"expected two Features, got {type(fa).__name__} and {type(fb).__name__}")
    if fa.descriptors.shape[1] != fb.descriptors.shape[1]:
        raise InputError(f"descriptor dimensions differ: {fa.descriptors.shape[1]} vs {fb.descriptors.shape[1]}")
    for name, f in (("A", fa), ("B", fb)):
        if len(f) < 4:
            raise DegenerateGeometryError(f"image {name} has {len(f)} keypoints; a homography needs at least 4")


def _fit_homography(x_a: np.ndarray, x_b: np.ndarray) -> np.ndarray | None:
    H, _ = cv2.findHomography(x_a, x_b, 0)
    if H is None or not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
        return None
    return H / H[2, 2]


class _PointGrid:
    """Points (m, 2) binned in square cells of side ``r`` (px): :meth:`within` lists every
    point within ``r`` of each query point from the 3 x 3 cells around it, in a few array
    operations (a kd-tree's ball query builds a Python list per query point)."""

    def __init__(self, points_px: np.ndarray, r: float):
        self.points = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
        self.r = float(r)
        if not self.r > 0:
            raise InputError(f"the grid's radius must be > 0, got {r}")
        c = self._cells(self.points)
        # the cells of the points' bounding box and a border of one cell; a cell's points
        # are _order[_start[c]:_start[c + 1]] (by point index)
        self._c0 = c.min(axis=0) - 1 if len(c) else np.zeros(2, np.int64)
        self._shape = (c.max(axis=0) - self._c0 + 2) if len(c) else np.ones(2, np.int64)
        flat = self._flat(c)
        self._order = np.argsort(flat, kind="stable")
        self._start = np.r_[0, np.cumsum(np.bincount(flat, minlength=int(np.prod(self._shape))))]

    def _cells(self, x: np.ndarray) -> np.ndarray:
        return np.floor(x / self.r).astype(np.int64)

    def _flat(self, c: np.ndarray) -> np.ndarray:
        """Flat index of cells (n, 2) (column, row) inside the box; -1 outside."""
        rel = c - self._c0
        inside = np.all((rel >= 0) & (rel < self._shape), axis=1)
        return np.where(inside, rel[:, 1] * self._shape[0] + rel[:, 0], -1)

    def within(self, query_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(rows, idx)``, int64: every point ``idx`` with ``|p_idx - q_row| <= r``,
        sorted by row then index (what ``cKDTree.query_ball_point`` lists, flat)."""
        q = np.asarray(query_px, dtype=np.float64).reshape(-1, 2)
        if len(q) == 0 or len(self.points) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        around = np.stack(np.meshgrid(np.arange(-1, 2), np.arange(-1, 2)), axis=-1).reshape(-1, 2)
        cells = self._flat((self._cells(q)[:, None, :] + around[None, :, :]).reshape(-1, 2))
        lo = np.where(cells >= 0, self._start[np.maximum(cells, 0)], 0)
        counts = np.where(cells >= 0, self._start[np.maximum(cells, 0) + 1], 0) - lo
        total = int(counts.sum())
        if total == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        rows = np.repeat(np.arange(len(cells)) // len(around), counts)
        starts = np.repeat(lo - (np.cumsum(counts) - counts), counts)
        idx = self._order[starts + np.arange(total)]
        d = self.points[idx] - q[rows]
        ok = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] <= self.r * self.r
        rows, idx = rows[ok], idx[ok]
        order = np.lexsort((idx, rows))
        return rows[order], idx[order]


def _guided_matches(fa: Features, fb: Features, H_b_a: np.ndarray, config: MatchConfig,
                    grid_b: _PointGrid | None = None) -> np.ndarray:
    """Pairs (A, B) with B within ``guided_radius_px`` of ``H x_a`` and the closest descriptor."""
    proj = project_points(H_b_a, fa.keypoints_px)
    w, h = fb.image_size
    r = config.guided_radius_px
    inside = np.all(np.isfinite(proj), axis=1) & (proj[:, 0] > -r) & (proj[:, 0] < w + r) \
        & (proj[:, 1] > -r) & (proj[:, 1] < h + r)
    ia = np.nonzero(inside)[0]
    if len(ia) == 0:
        return np.zeros((0, 2), np.int64)
    # Local scale of H at each point (sqrt of the Jacobian determinant) -> expected level ratio.
    eps = 1.0
    pa = fa.keypoints_px[ia]
    jx = (project_points(H_b_a, pa + [eps, 0]) - proj[ia]) / eps
    jy = (project_points(H_b_a, pa + [0, eps]) - proj[ia]) / eps
    local_scale = np.sqrt(np.abs(jx[:, 0] * jy[:, 1] - jx[:, 1] * jy[:, 0]))
    grid = _PointGrid(fb.keypoints_px, r) if grid_b is None else grid_b
    rows, cand_b = grid.within(proj[ia])
    if len(rows) == 0:
        return np.zeros((0, 2), np.int64)
    rep_a = ia[rows]
    rep_s = local_scale[rows]
    dd = np.linalg.norm(fa.descriptors[rep_a] - fb.descriptors[cand_b], axis=1)
    # Scale consistency: the B level should be the A level zoomed by H (one level slack).
    expected = fa.scale[rep_a] * rep_s
    ok = (dd < config.guided_max_distance) & (np.abs(np.log(fb.scale[cand_b] / expected))
                                              < np.log(config.guided_scale_ratio))
    rep_a, cand_b, dd = rep_a[ok], cand_b[ok], dd[ok]
    if len(rep_a) == 0:
        return np.zeros((0, 2), np.int64)
    # Best B per A, then best A per B (one-to-one).
    order = np.lexsort((dd, rep_a))
    rep_a, cand_b, dd = rep_a[order], cand_b[order], dd[order]
    first = np.r_[True, rep_a[1:] != rep_a[:-1]]
    rep_a, cand_b, dd = rep_a[first], cand_b[first], dd[first]
    order = np.lexsort((dd, cand_b))
    rep_a, cand_b = rep_a[order], cand_b[order]
    first = np.r_[True, cand_b[1:] != cand_b[:-1]]
    return np.stack([rep_a[first], cand_b[first]], axis=1)


def verify_homography(x_a_px: np.ndarray, x_b_px: np.ndarray, config: MatchConfig = MatchConfig()
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Robust homography of candidate matches: ``(H_b_a (3, 3), inlier mask (m,) bool)``.

    Raises :class:`DegenerateGeometryError` if fewer than 4 matches are given or no
    homography is found.
    """
    x_a = np.asarray(x_a_px, dtype=np.float64).reshape(-1, 2)
    x_b = np.asarray(x_b_px, dtype=np.float64).reshape(-1, 2)
    if len(x_a) < 4 or len(x_a) != len(x_b):
        raise DegenerateGeometryError(f"need >= 4 candidate matches for a homography, got {len(x_a)}")
    cv2.setRNGSeed(config.seed)
    H, mask = cv2.findHomography(x_a, x_b, _METHODS[config.method], config.ransac_threshold_px,
                                 maxIters=config.ransac_max_iters, confidence=config.ransac_confidence)
    if H is None or mask is None or not np.all(np.isfinite(H)):
        raise DegenerateGeometryError(f"no homography found from {len(x_a)} candidate matches")
    return H / H[2, 2], mask.reshape(-1).astype(bool)


def match_features(fa: Features, fb: Features, config: MatchConfig = MatchConfig()) -> PairMatch:
    """Match two feature sets and verify them by a homography (see module doc).

    Raises
    ------
    InputError
        Descriptor dimensions differ.
    DegenerateGeometryError
        Fewer than 4 keypoints in an image, too few candidate matches, or fewer than
        ``config.min_inliers`` verified matches.
    """
    cand = candidate_matches(fa, fb, config)
    if len(cand) < max(4, config.min_inliers):
        raise DegenerateGeometryError(
            f"only {len(cand)} candidate matches between {len(fa)} and {len(fb)} keypoints "
            f"(need {max(4, config.min_inliers)})")
    H, mask = verify_homography(fa.keypoints_px[cand[:, 0]], fb.keypoints_px[cand[:, 1]], config)
    pairs = cand[mask]
    grid_b = _PointGrid(fb.keypoints_px, config.guided_radius_px) if config.guided else None
    if config.guided:
        guided = _guided_matches(fa, fb, H, config, grid_b)
        if len(guided) >= len(pairs):
            pairs = guided
    prev_inl = None
    for _ in range(config.refine_iterations):
        err = np.linalg.norm(project_points(H, fa.keypoints_px[pairs[:, 0]]) - fb.keypoints_px[pairs[:, 1]], axis=1)
        inl = pairs[err < config.inlier_threshold_px]
        if len(inl) < 4:
            break
        if prev_inl is not None and np.array_equal(inl, prev_inl):
            # a fixed point: H was fitted to these very inliers and the guided matches
            # came from it, so every further round returns the same (H, pairs)
            break
        prev_inl = inl
        H_new = _fit_homography(fa.keypoints_px[inl[:, 0]], fb.keypoints_px[inl[:, 1]])
        if H_new is None:
            break
        H, pairs = H_new, inl
        if config.guided:
            guided = _guided_matches(fa, fb, H, config, grid_b)
            if len(guided) >= len(pairs):
                pairs = guided
    x_a, x_b = fa.keypoints_px[pairs[:, 0]], fb.keypoints_px[pairs[:, 1]]
    err = np.linalg.norm(project_points(H, x_a) - x_b, axis=1)
    keep = err < config.inlier_threshold_px
    pairs, x_a, x_b, err = pairs[keep], x_a[keep], x_b[keep], err[keep]
    if len(pairs) < config.min_inliers:
        raise DegenerateGeometryError(
            f"only {len(pairs)} verified matches (need {config.min_inliers}) from {len(cand)} candidates")
    return PairMatch(
        n_keypoints_a=len(fa), n_keypoints_b=len(fb), n_candidates=len(cand), n_inliers=len(pairs),
        H_b_a=H, inlier_pairs=pairs, x_a_px=x_a, x_b_px=x_b,
        rms_error_px=float(np.sqrt(np.mean(err ** 2))))


def match_images(img_a: np.ndarray, img_b: np.ndarray, config: MatchConfig = MatchConfig(),
                 feature_config: FeatureConfig = FeatureConfig(),
                 whitening: Whitening | None = None) -> PairMatch:
    """Extract features of two images and match them (:func:`match_features`).

    Parameters
    ----------
    img_a, img_b : ndarray, shape (H, W) or (H, W, 3|4)
        Gray or BGR images of any size, uint8 / uint16 / float.

    Returns
    -------
    PairMatch
        With ``x_b ~ H_b_a x_a``.
    """
    fa = extract_features(img_a, feature_config, whitening)
    fb = extract_features(img_b, feature_config, whitening)
    return match_features(fa, fb, config)
