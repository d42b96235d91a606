"""Multi-scale Harris points described by Schmid–Mohr invariants at several scales.

Pipeline of :func:`extract_features`:

1. grayscale float32 image (:func:`~relaynav.features.image.check_image`);
2. a Gaussian pyramid with ratio ``scale_factor`` (1.2) between levels: level ``l`` is
   the image smoothed to ``base_sigma`` (in level pixels) and resized by
   ``1 / scale_factor**l``;
3. Harris points (OpenCV ``goodFeaturesToTrack(useHarrisDetector=True)`` + ``cornerSubPix``)
   on each detection level ``0 .. n_levels - 1``, the keypoint budget spread over the
   levels in proportion to their area (the levels run on ``cv2.getNumThreads()`` threads,
   OpenCV's own thread budget; the result does not depend on it);
4. for a point detected at level ``l``, the scale-normalized local jet at ``jet_sigma``
   (level pixels) on levels ``l + o`` for each ``o`` in ``descriptor_level_offsets``
   (default (0, 2, 4): scales 1, 1.44, 2.07 times the detection scale), reduced to the
   8 photometric invariants of each (:func:`~relaynav.features.invariants.photometric_invariants`);
5. whitening (Mahalanobis -> Euclidean).

Because the detection levels are 1.2 apart and the invariants tolerate about 20 % of scale
change, a point seen at level ``l`` in one image and ``l'`` in another compare well when
``1.2**(l' - l)`` is the scale change between the images: matching across all levels
handles zooms up to ``1.2**(n_levels - 1)``.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from relaynav.errors import InputError
from relaynav.features.image import check_image
from relaynav.features.invariants import local_jet, photometric_invariants, scale_normalize_jet
from relaynav.features.whitening import Whitening, default_whitening

#: Number of invariants per scale in a descriptor (invariants 1..8 of Schmid–Mohr).
N_INVARIANTS = 8


@dataclass(frozen=True)
class FeatureConfig:
    """Parameters of :func:`extract_features` (lengths in pixels of the pyramid level).

    Attributes
    ----------
    max_keypoints : int
        Total Harris budget, spread over the detection levels by area.
    n_levels : int
        Detection levels ``0 .. n_levels - 1`` (8 levels at 1.2 cover zooms to 3.6x).
    scale_factor : float
        Size ratio between consecutive pyramid levels.
    base_sigma : float
        Smoothing of each pyramid level, in its own pixels (the input is assumed to be
        blurred by 0.5 px).
    jet_sigma : float
        Scale of the local jet, in level pixels.
    descriptor_level_offsets : tuple of int
        Levels, relative to the detection level, whose jets make up the descriptor.
    harris_quality : float
        ``qualityLevel`` of ``goodFeaturesToTrack`` (relative to the best corner of a level).
    harris_k : float
        Harris' ``k``.
    harris_block_size : int
        Harris integration window, pixels.
    min_distance : float
        Minimum distance between corners of one level, pixels.
    border : int
        Corners closer than this to a level's border are dropped, pixels.
    subpix_window : int
        Half-size of the ``cornerSubPix`` window, pixels (0 disables refinement).
    subpix_iterations : int
        Most ``cornerSubPix`` iterations per corner.
    subpix_epsilon : float
        ``cornerSubPix`` stops when an iteration moves the corner by less than this, pixels.
    grid_cells : int
        Spread the corners of a level over a grid about this many cells wide, taking
        them round-robin by strength (0: just the strongest).
    level_budget_exponent : float
        Level ``l`` gets a share of ``max_keypoints`` proportional to ``area_l ** exponent``
        (1: by area, as ORB; 0: the same for every level).
    grid_oversample : int
        With a grid, ``goodFeaturesToTrack`` is asked for this many times the budget.
    """

    max_keypoints: int = 3000
    n_levels: int = 8
    scale_factor: float = 1.2
    base_sigma: float = 1.0
    jet_sigma: float = 2.0
    descriptor_level_offsets: tuple[int, ...] = (0, 2, 4)
    harris_quality: float = 0.005
    harris_k: float = 0.04
    harris_block_size: int = 5
    min_distance: float = 3.0
    border: int = 4
    subpix_window: int = 2
    subpix_iterations: int = 5
    subpix_epsilon: float = 0.05
    grid_cells: int = 16
    level_budget_exponent: float = 0.5
    grid_oversample: int = 4

    def __post_init__(self) -> None:
        if self.max_keypoints < 1 or self.n_levels < 1:
            raise InputError(f"max_keypoints and n_levels must be >= 1, got {self.max_keypoints}, {self.n_levels}")
        if not self.scale_factor > 1.0:
            raise InputError(f"scale_factor must be > 1, got {self.scale_factor}")
        if not (self.base_sigma > 0.5 and self.jet_sigma > 0):
            raise InputError(f"need base_sigma > 0.5 and jet_sigma > 0, got {self.base_sigma}, {self.jet_sigma}")
        if not self.descriptor_level_offsets or min(self.descriptor_level_offsets) < 0:
            raise InputError(f"descriptor_level_offsets must be non-empty and >= 0, got {self.descriptor_level_offsets}")

    @property
    def descriptor_dim(self) -> int:
        """Length of a descriptor: 8 invariants per offset."""
        return N_INVARIANTS * len(self.descriptor_level_offsets)


@dataclass(frozen=True, eq=False)
class Features:
    """Keypoints of one image and their descriptors.

    Attributes
    ----------
    keypoints_px : ndarray, shape (n, 2), float64
        ``(u, v)`` pixel coordinates in the input image (centre of the top-left pixel at
        (0, 0)).
    descriptors : ndarray, shape (n, d), float32
        Whitened invariants; ``d = 8 * len(descriptor_level_offsets)``; columns
        ``8 k .. 8 k + 7`` (before whitening mixes them) are invariants 1..8 at level
        ``level + descriptor_level_offsets[k]``.
    level : ndarray, shape (n,), int
        Pyramid level at which the point was detected.
    scale : ndarray, shape (n,), float64
        Pixel size of that level in input pixels (about ``scale_factor**level``); the
        point's scale is ``jet_sigma * scale``.
    image_size : tuple of int
        ``(width, height)`` of the input image, pixels.
    """

    keypoints_px: np.ndarray
    descriptors: np.ndarray
    level: np.ndarray
    scale: np.ndarray
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return int(self.keypoints_px.shape[0])


@dataclass(frozen=True)
class _Pyramid:
    images: list[np.ndarray]
    scale_xy: list[tuple[float, float]]  # input pixels per level pixel, (sx, sy)


def build_pyramid(gray: np.ndarray, n_levels: int, config: FeatureConfig) -> _Pyramid:
    """Gaussian pyramid of ``n_levels`` levels (see module doc); ``gray`` is (H, W) float32."""
    h0, w0 = gray.shape
    pre = np.sqrt(config.base_sigma ** 2 - 0.25)
    level = cv2.GaussianBlur(gray, (0, 0), pre, borderType=cv2.BORDER_REFLECT_101)
    extra = config.base_sigma * np.sqrt(config.scale_factor ** 2 - 1.0)
    images, scales = [level], [(1.0, 1.0)]
    for lev in range(1, n_levels):
        w = max(1, int(round(w0 / config.scale_factor ** lev)))
        h = max(1, int(round(h0 / config.scale_factor ** lev)))
        blurred = cv2.GaussianBlur(images[-1], (0, 0), extra, borderType=cv2.BORDER_REFLECT_101)
        images.append(cv2.resize(blurred, (w, h), interpolation=cv2.INTER_LINEAR))
        scales.append((w0 / w, h0 / h))
    return _Pyramid(images, scales)


def _level_to_input(x: np.ndarray, s: tuple[float, float]) -> np.ndarray:
    return (x + 0.5) * np.asarray(s) - 0.5


def _input_to_level(x: np.ndarray, s: tuple[float, float]) -> np.ndarray:
    return (x + 0.5) / np.asarray(s) - 0.5


def detect_harris_level(image: np.ndarray, max_corners: int, config: FeatureConfig) -> np.ndarray:
    """Harris corners of one (H, W) float32 level, refined to sub-pixel: (n, 2) level px."""
    h, w = image.shape
    b = config.border
    if max_corners < 1 or min(h, w) <= 2 * b + config.harris_block_size:
        return np.zeros((0, 2))
    spread = config.grid_cells > 0
    corners = cv2.goodFeaturesToTrack(
        image, maxCorners=int(max_corners * (config.grid_oversample if spread else 1)),
        qualityLevel=config.harris_quality,
        minDistance=config.min_distance, mask=_border_mask(h, w, b), blockSize=config.harris_block_size,
        useHarrisDetector=True, k=config.harris_k)
    if corners is None or len(corners) == 0:
        return np.zeros((0, 2))
    corners = corners.reshape(-1, 2)
    if spread and len(corners) > max_corners:
        corners = corners[_spread_over_grid(corners, w, h, int(max_corners), config.grid_cells)]
    if config.subpix_window > 0:
        # Only the corners kept by the grid spread are refined.
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, config.subpix_iterations, config.subpix_epsilon)
        win = (config.subpix_window, config.subpix_window)
        refined = cv2.cornerSubPix(image, corners.reshape(-1, 1, 2).copy(), win, (-1, -1), crit).reshape(-1, 2)
        # A refinement that wanders off (no real corner nearby) keeps the integer corner.
        moved = np.linalg.norm(refined - corners, axis=1) > config.subpix_window
        corners = np.where(moved[:, None], corners, refined)
    pts = corners.astype(np.float64)
    keep = (pts[:, 0] >= b) & (pts[:, 0] <= w - 1 - b) & (pts[:, 1] >= b) & (pts[:, 1] <= h - 1 - b)
    return pts[keep]


@lru_cache(maxsize=64)
def _border_mask(h: int, w: int, b: int) -> np.ndarray:
    """(h, w) uint8 mask, 255 except for a ``b``-pixel margin (cached, read-only)."""
    mask = np.zeros((h, w), np.uint8)
    mask[b:h - b, b:w - b] = 255
    mask.setflags(write=False)
    return mask


def _spread_over_grid(pts: np.ndarray, w: int, h: int, n_keep: int, cells: int) -> np.ndarray:
    """Indices of ``n_keep`` of the (strongest-first) points, taken round-robin over a grid.

    The image is cut into about ``cells`` columns of square cells; the k-th strongest
    point of every cell comes before the (k+1)-th of any cell, so weakly textured regions
    keep some points (a better spread gives better-conditioned homographies).
    """
    side = max(w, h) / cells
    cell = (pts[:, 1] // side).astype(np.int64) * (cells + 1) + (pts[:, 0] // side).astype(np.int64)
    # rank of each point within its cell (points arrive sorted by response; a stable
    # sort keeps that order within a cell)
    srt = np.argsort(cell, kind="stable")
    c_sorted = cell[srt]
    start = np.r_[0, np.nonzero(c_sorted[1:] != c_sorted[:-1])[0] + 1]
    rank_sorted = np.arange(len(pts)) - np.repeat(start, np.diff(np.r_[start, len(pts)]))
    rank = np.empty(len(pts), np.int64)
    rank[srt] = rank_sorted
    return np.sort(np.argsort(rank, kind="stable")[:n_keep])


def compute_invariants(pyramid: _Pyramid, keypoints_px: np.ndarray, level: np.ndarray,
                       config: FeatureConfig) -> np.ndarray:
    """Un-whitened descriptors (n, 8 K) of points (n, 2) input px detected at ``level`` (n,)."""
    n = keypoints_px.shape[0]
    offsets = config.descriptor_level_offsets
    K = len(offsets)
    top = len(pyramid.images) - 1
    # (point, offset) pairs flattened as i * K + k; one local_jet call per pyramid level
    target = np.minimum(level[:, None] + np.asarray(offsets)[None, :], top).reshape(-1)
    point = np.repeat(np.arange(n), K)
    jets = np.empty((n * K, 10))
    order = np.argsort(target, kind="stable")
    bounds = np.searchsorted(target[order], np.arange(top + 2))
    for m in range(top + 1):
        sel = order[bounds[m]:bounds[m + 1]]
        if sel.size:
            x_m = _input_to_level(keypoints_px[point[sel]], pyramid.scale_xy[m])
            jets[sel] = local_jet(pyramid.images[m], x_m, config.jet_sigma)
    jets = scale_normalize_jet(jets, config.jet_sigma).reshape(n, K, 10)
    return photometric_invariants(jets).reshape(n, K * 8)


def _level_budgets(pyramid: _Pyramid, config: FeatureConfig) -> np.ndarray:
    """Keypoint budget of each detection level, (n_det,) int (``level_budget_exponent``)."""
    n_det = min(config.n_levels, len(pyramid.images))
    areas = np.array([im.size for im in pyramid.images[:n_det]], dtype=np.float64)
    weights = areas ** config.level_budget_exponent
    return np.maximum(1, np.round(config.max_keypoints * weights / weights.sum())).astype(int)


def _map_levels(fn, n: int) -> list:
    """``[fn(0), ..., fn(n - 1)]``, on ``cv2.getNumThreads()`` threads when that is > 1.

    The levels are independent and OpenCV releases the GIL, so they run in parallel with
    the thread budget OpenCV's own parallel code uses (1 where OpenCV is limited to one
    thread, as in the distributed build's workers); largest level first. The result does
    not depend on the number of threads.
    """
    n_threads = min(cv2.getNumThreads(), n)
    if n_threads > 1:
        return list(_thread_pool(n_threads).map(fn, range(n)))
    return [fn(i) for i in range(n)]


def detect_keypoints(pyramid: _Pyramid, config: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    """Harris points of every detection level: (n, 2) input px and (n,) levels."""
    budget = _level_budgets(pyramid, config)

    def detect(lev: int) -> tuple[np.ndarray, np.ndarray]:
        pts = detect_harris_level(pyramid.images[lev], int(budget[lev]), config)
        return _level_to_input(pts, pyramid.scale_xy[lev]), np.full(len(pts), lev, dtype=np.int64)

    per_level = _map_levels(detect, len(budget))
    return np.concatenate([p for p, _ in per_level]), np.concatenate([v for _, v in per_level])


_POOL: dict[str, object] = {"pool": None, "size": 0, "pid": 0}
_POOL_LOCK = threading.Lock()


def _thread_pool(n_threads: int) -> ThreadPoolExecutor:
    """The module's pool of ``n_threads`` worker threads (re-made if the count changes or
    after a fork: a forked child has the pool object but not its threads)."""
    with _POOL_LOCK:
        if _POOL["pool"] is None or _POOL["size"] != n_threads or _POOL["pid"] != os.getpid():
            # (a replaced pool finishes what it was given; its idle threads exit once it is
            # garbage-collected)
            _POOL.update(pool=ThreadPoolExecutor(n_threads, thread_name_prefix="relaynav-features"),
                         size=n_threads, pid=os.getpid())
        return _POOL["pool"]


def extract_raw_features(image: np.ndarray, config: FeatureConfig = FeatureConfig()
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[int, int]]:
    """Keypoints (n, 2), un-whitened invariants (n, d), levels (n,), scales (n,), (W, H).

    What :func:`extract_features` does before whitening (used to estimate a whitening).
    """
    gray = check_image(image)
    n_total = config.n_levels + max(config.descriptor_level_offsets)
    pyramid = build_pyramid(gray, n_total, config)
    pts, lev = detect_keypoints(pyramid, config)
    raw = compute_invariants(pyramid, pts, lev, config)
    level_scale = np.sqrt(np.prod(np.asarray(pyramid.scale_xy, dtype=np.float64), axis=1))
    return pts, raw, lev, level_scale[lev], (gray.shape[1], gray.shape[0])


def extract_features(image: np.ndarray, config: FeatureConfig = FeatureConfig(),
                     whitening: Whitening | None = None) -> Features:
    """Multi-scale Harris points and whitened Schmid–Mohr invariants of one image.

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, 3|4)
        Gray or BGR(A) image, uint8 / uint16 / float, any size >= 16 px a side.
    config : FeatureConfig
    whitening : Whitening, optional
        Defaults to the shipped :func:`~relaynav.features.whitening.default_whitening`
        (estimated for the default config; pass your own for another config).

    Returns
    -------
    Features
        May hold zero points (a flat image); matching then raises.

    Raises
    ------
    InputError
        Bad image (see :func:`~relaynav.features.image.check_image`), or a whitening of
        the wrong dimension.
    """
    pts, raw, lev, scale, size = extract_raw_features(image, config)
    wh = default_whitening() if whitening is None else whitening
    if wh.dim != raw.shape[1]:
        raise InputError(f"whitening is {wh.dim}-D but the config makes {raw.shape[1]}-D descriptors; "
                         "estimate one with relaynav.features.make_whitening")
    return Features(keypoints_px=pts, descriptors=wh.apply(raw), level=lev, scale=scale, image_size=size)
