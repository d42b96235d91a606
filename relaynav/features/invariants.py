"""Local jet and the Schmid–Mohr differential invariants, computed only at given points.

The local jet at scale ``sigma`` is the set of Gaussian derivatives
``L_{x^a y^b} = I * d^a/dx^a d^b/dy^b G_sigma`` up to third order, evaluated at sub-pixel
points. It is computed by extracting a (2R+1)^2 patch around each point and contracting it
with separable sampled Gaussian-derivative kernels centred on the exact (sub-pixel)
position, vectorized over all points (no loop over pixels or points). With
``moment_corrected=False`` it equals ``scipy.ndimage.gaussian_filter(image, sigma,
order=(b, a), mode="mirror")`` at integer points (same sampled, sum-normalized kernels,
radius ``int(4 sigma + 0.5)``); the default corrects the kernels' discrete moments so that
derivatives ignore a constant intensity offset exactly (about 1e-3 relative from scipy).

Jet layout, shape (n, 10), column index -> derivative (x = column, y = row)::

    0 L   1 Lx   2 Ly   3 Lxx   4 Lxy   5 Lyy   6 Lxxx   7 Lxxy   8 Lxyy   9 Lyyy

Invariants (Schmid & Mohr, PAMI 1997), shape (n, 9), formulas in
``shared/notes/image-database-facts.md``: 0 = L, 1 = |grad L|^2, ... 8 = L_ijk L_i L_j L_k.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from relaynav.errors import InputError

#: Sub-pixel steps per pixel of the kernel tables (kernels in between are interpolated
#: linearly; integer points use exact table entries).
KERNEL_TABLE_STEPS = 64

#: (order in x, order in y) of each jet column.
JET_ORDERS: tuple[tuple[int, int], ...] = (
    (0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2), (3, 0), (2, 1), (1, 2), (0, 3))

#: Names of the jet columns.
JET_NAMES = ("L", "Lx", "Ly", "Lxx", "Lxy", "Lyy", "Lxxx", "Lxxy", "Lxyy", "Lyyy")


def kernel_radius(sigma: float) -> int:
    """Half-width in pixels of the sampled kernels (scipy's default truncation, 4 sigma)."""
    return int(4.0 * sigma + 0.5)


def gaussian_derivative_kernels(offsets: np.ndarray, sigma: float, radius: int,
                                moment_corrected: bool = True) -> np.ndarray:
    """Sampled 1-D Gaussian derivatives of orders 0..3 centred at sub-pixel offsets.

    Parameters
    ----------
    offsets : array-like, shape (n,)
        Sub-pixel position of each point relative to its integer centre pixel.
    sigma : float
        Gaussian scale in pixels.
    radius : int
        Taps span ``t = -radius..radius`` pixels around the centre pixel.
    moment_corrected : bool
        If True (default), each kernel of order k is minimally corrected (in the
        Gaussian-weighted norm) so that its discrete moments are exact:
        ``sum_t w_t u_t^m = k! [m == k]`` for ``m = 0..k+1``, ``u_t = t - offset``. Then a
        derivative of order >= 1 ignores any constant intensity offset exactly (truncated,
        sampled Gaussians do not: their second derivative sums to about -1e-4/sigma^2),
        and the smoothing kernel is centred exactly on the sub-pixel point. If False, the
        kernels are scipy's (sum-normalized sampled Gaussian times the Hermite polynomial).

    Returns
    -------
    kernels : ndarray, shape (n, 4, 2 radius + 1)
        ``kernels[i, k, t] ~ G^(k)(offsets[i] - t)``: ``sum_t I[c + t] kernels[i, k, t]`` is
        the k-th derivative of the smoothed signal at ``c + offsets[i]``.
    """
    t = np.arange(-radius, radius + 1, dtype=np.float64)
    v = np.asarray(offsets, dtype=np.float64)[:, None] - t[None, :]  # (n, T): x0 - p
    g = np.exp(-0.5 * (v / sigma) ** 2)
    g /= g.sum(axis=1, keepdims=True)
    s2 = sigma * sigma
    # d^k/dv^k exp(-v^2 / 2 s^2) = (-1)^k He_k(v / s) / s^k * exp(...)
    k1 = -v / s2 * g
    k2 = (v * v - s2) / (s2 * s2) * g
    k3 = -(v ** 3 - 3.0 * s2 * v) / (s2 ** 3) * g
    kernels = np.stack([g, k1, k2, k3], axis=1)
    if moment_corrected:
        u = -v  # p - x0
        for k in range(4):
            m = np.arange(k + 2)
            V = u[:, None, :] ** m[None, :, None]  # (n, k+2, T)
            target = np.zeros(k + 2)
            target[k] = float(np.prod(np.arange(1, k + 1)))
            resid = target[None, :] - np.einsum("nmt,nt->nm", V, kernels[:, k])
            A = np.einsum("nmt,nt,nlt->nml", V, g, V)
            lam = np.linalg.solve(A, resid[:, :, None])[:, :, 0]
            kernels[:, k] += g * np.einsum("nm,nmt->nt", lam, V)
    return kernels


@lru_cache(maxsize=64)
def _kernel_table(sigma: float, radius: int, moment_corrected: bool) -> np.ndarray:
    """Kernels at offsets ``-0.5 .. 0.5`` in ``1 / KERNEL_TABLE_STEPS`` steps: (S + 1, 4, T)."""
    offsets = np.linspace(-0.5, 0.5, KERNEL_TABLE_STEPS + 1)
    table = gaussian_derivative_kernels(offsets, sigma, radius, moment_corrected)
    table.setflags(write=False)
    return table


def interpolated_kernels(offsets: np.ndarray, sigma: float, radius: int,
                         moment_corrected: bool = True) -> np.ndarray:
    """:func:`gaussian_derivative_kernels` for offsets in [-0.5, 0.5], from a cached table.

    Linear interpolation between table entries keeps the order-0 sums and the moment
    conditions of orders 0 and 1 exact; the error elsewhere is ~1e-5 relative.
    """
    table = _kernel_table(float(sigma), int(radius), bool(moment_corrected))
    f = (np.clip(offsets, -0.5, 0.5) + 0.5) * KERNEL_TABLE_STEPS
    i0 = np.minimum(np.floor(f).astype(np.intp), KERNEL_TABLE_STEPS - 1)
    w = (f - i0)[:, None, None]
    return table[i0] * (1.0 - w) + table[i0 + 1] * w


def local_jet(image: np.ndarray, points_px: np.ndarray, sigma: float,
              moment_corrected: bool = True) -> np.ndarray:
    """Gaussian derivatives up to third order at sub-pixel points.

    Parameters
    ----------
    image : ndarray, shape (H, W)
        Grayscale float image.
    points_px : array-like, shape (n, 2)
        Points ``(u, v)`` = (column, row) in pixels; outside points are allowed (the image
        is extended by reflection, OpenCV's ``BORDER_REFLECT_101``).
    sigma : float
        Scale in pixels (> 0).
    moment_corrected : bool
        See :func:`gaussian_derivative_kernels`; False reproduces
        ``scipy.ndimage.gaussian_filter`` exactly at integer points.

    Returns
    -------
    jet : ndarray, shape (n, 10), float64
        Columns as in :data:`JET_NAMES`; derivatives are NOT scale-normalized.
    """
    img = np.asarray(image)
    if img.ndim != 2:
        raise InputError(f"image must be (H, W), got shape {img.shape}")
    if not sigma > 0:
        raise InputError(f"sigma must be > 0, got {sigma}")
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    n = pts.shape[0]
    if n == 0:
        return np.zeros((0, 10))
    radius = kernel_radius(sigma)
    h, w = img.shape
    cx = np.rint(pts[:, 0]).astype(np.intp)
    cy = np.rint(pts[:, 1]).astype(np.intp)
    kx = interpolated_kernels(pts[:, 0] - cx, sigma, radius, moment_corrected)
    ky = interpolated_kernels(pts[:, 1] - cy, sigma, radius, moment_corrected)
    t = np.arange(-radius, radius + 1)
    cols = _reflect101(cx[:, None] + t[None, :], w)
    rows = _reflect101(cy[:, None] + t[None, :], h)
    # float32 images are contracted in float32 (relative error ~1e-7, twice as fast)
    dtype = np.float32 if img.dtype == np.float32 else np.float64
    patches = img[rows[:, :, None], cols[:, None, :]].astype(dtype, copy=False)  # (n, T, T)
    # tmp[n, b, s] = sum_t ky[n, b, t] patch[n, t, s]  (y-derivative of order b)
    tmp = np.matmul(ky.astype(dtype), patches)
    full = np.matmul(kx.astype(dtype), tmp.transpose(0, 2, 1)).astype(np.float64)  # [n, a, b]: x order a, y order b
    a = np.array([o[0] for o in JET_ORDERS])
    b = np.array([o[1] for o in JET_ORDERS])
    return full[:, a, b]


def _reflect101(idx: np.ndarray, size: int) -> np.ndarray:
    """Indices reflected into ``[0, size)`` without repeating the edge (gfedcb|abcdefgh|gfedcba)."""
    if size == 1:
        return np.zeros_like(idx)
    period = 2 * (size - 1)
    idx = np.mod(idx, period)
    return np.where(idx >= size, period - idx, idx)


def scale_normalize_jet(jet: np.ndarray, sigma: float) -> np.ndarray:
    """Multiply each derivative of order k by ``sigma**k`` (scale-normalized jet), (n, 10)."""
    orders = np.array([a + b for a, b in JET_ORDERS], dtype=np.float64)
    return np.asarray(jet, dtype=np.float64) * sigma ** orders


def invariants_from_jet(jet: np.ndarray) -> np.ndarray:
    """The 9 Schmid–Mohr rotation invariants of each jet, (n, 10) -> (n, 9).

    Expanded formulas (Schmid & Mohr 1997; checked against the tensor contractions in the
    tests). 0 = L; 1 = Lx^2 + Ly^2; 2 = L_i L_ij L_j; 3 = Lxx + Lyy; 4 = L_ij L_ji;
    5..8 = third-order invariants (5 and 7 change sign under a mirror reflection).
    """
    j = np.asarray(jet, dtype=np.float64)
    L, Lx, Ly, Lxx, Lxy, Lyy, Lxxx, Lxxy, Lxyy, Lyyy = (j[..., i] for i in range(10))
    x2, y2 = Lx * Lx, Ly * Ly
    inv = np.stack([
        L,
        x2 + y2,
        x2 * Lxx + 2.0 * Lx * Ly * Lxy + y2 * Lyy,
        Lxx + Lyy,
        Lxx * Lxx + 2.0 * Lxy * Lxy + Lyy * Lyy,
        Lxxx * Ly ** 3 - 3.0 * Lxxy * Lx * y2 + 3.0 * Lxyy * x2 * Ly - Lyyy * Lx ** 3,
        (Lxyy * Lx ** 3 - 2.0 * Lxxy * x2 * Ly + Lyyy * x2 * Ly + Lxxx * Lx * y2
         - 2.0 * Lxyy * Lx * y2 + Lxxy * Ly ** 3),
        (Lxxx * x2 * Ly - Lxxy * Lx ** 3 - 2.0 * Lxyy * x2 * Ly + 2.0 * Lxxy * Lx * y2
         - Lyyy * Lx * y2 + Lxyy * Ly ** 3),
        Lxxx * Lx ** 3 + 3.0 * Lxxy * x2 * Ly + 3.0 * Lxyy * Lx * y2 + Lyyy * Ly ** 3,
    ], axis=-1)
    return inv


#: Degree of each invariant in the derivatives (homogeneity under I -> a I).
INVARIANT_DEGREES = np.array([1, 2, 3, 1, 2, 4, 4, 4, 4], dtype=np.float64)


def photometric_invariants(jets_sn: np.ndarray) -> np.ndarray:
    """Invariants 1..8, invariant to affine intensity changes ``I -> a I + b`` (a > 0).

    Parameters
    ----------
    jets_sn : array-like, shape (n, k, 10)
        Scale-normalized jets of each point at ``k`` scales.

    Returns
    -------
    ndarray, shape (n, k, 8)
        Invariants 1..8 of the jets divided by a per-point contrast ``c`` (the RMS over
        the k scales of ``sqrt(|grad|^2 + |Hessian|_F^2)``), each then mapped to degree 1
        by the signed root ``sign(v) |v|^(1/deg)``, so that every component scales
        like an intensity and differences are comparable. Invariant 0 (raw intensity)
        is dropped: it has no photometric invariance.
    """
    j = np.asarray(jets_sn, dtype=np.float64)
    g2 = j[..., 1] ** 2 + j[..., 2] ** 2
    h2 = j[..., 3] ** 2 + 2.0 * j[..., 4] ** 2 + j[..., 5] ** 2
    c = np.sqrt(np.mean(g2 + h2, axis=-1)) + 1e-12  # (n,)
    jn = j / c[:, None, None]
    inv = invariants_from_jet(jn)[..., 1:]
    deg = INVARIANT_DEGREES[1:]
    return np.sign(inv) * np.abs(inv) ** (1.0 / deg)
