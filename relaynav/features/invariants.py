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

import cv2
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
                         moment_corrected: bool = True, dtype=np.float64) -> np.ndarray:
    """:func:`gaussian_derivative_kernels` for offsets in [-0.5, 0.5], from a cached table.

    Linear interpolation between table entries keeps the order-0 sums and the moment
    conditions of orders 0 and 1 exact; the error elsewhere is ~1e-5 relative.
    ``dtype`` (float64 or float32) is the type of the result and of the arithmetic.
    """
    table, step = _kernel_table_and_steps(float(sigma), int(radius), bool(moment_corrected), np.dtype(dtype).str)
    f = (np.clip(offsets, -0.5, 0.5) + 0.5) * KERNEL_TABLE_STEPS
    i0 = np.minimum(np.floor(f).astype(np.intp), KERNEL_TABLE_STEPS - 1)
    w = (f - i0).astype(dtype)[:, None, None]
    # table[i0] * (1 - w) + table[i0 + 1] * w, as table[i0] + w * (table[i0 + 1] - table[i0])
    out = step[i0]
    out *= w
    out += table[i0]
    return out


@lru_cache(maxsize=64)
def _kernel_table_and_steps(sigma: float, radius: int, moment_corrected: bool, dtype: str
                            ) -> tuple[np.ndarray, np.ndarray]:
    """The kernel table (S + 1, 4, T) in ``dtype`` and its forward differences (S, 4, T)."""
    table = _kernel_table(sigma, radius, moment_corrected)
    step = np.diff(table, axis=0).astype(dtype)
    table = table.astype(dtype)
    table.setflags(write=False)
    step.setflags(write=False)
    return table, step


_JET_A = np.array([o[0] for o in JET_ORDERS])
_JET_B = np.array([o[1] for o in JET_ORDERS])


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
    # float32 images are contracted in float32 (relative error ~1e-7, twice as fast)
    dtype = np.float32 if img.dtype == np.float32 else np.float64
    img = img.astype(dtype, copy=False)
    cx = np.rint(pts[:, 0]).astype(np.intp)
    cy = np.rint(pts[:, 1]).astype(np.intp)
    # one call for the x and the y kernels: (2n, 4, T)
    k = interpolated_kernels(np.concatenate([pts[:, 0] - cx, pts[:, 1] - cy]), sigma, radius,
                             moment_corrected, dtype)
    kx, ky = k[:n], k[n:]
    patches = _patches(img, cx, cy, radius)  # (n, T, T): patches[i, t, s] = I[cy_i + t, cx_i + s]
    # tmp[n, b, s] = sum_t ky[n, b, t] patch[n, t, s]  (y-derivative of order b)
    tmp = np.matmul(ky, patches)
    full = np.matmul(kx, tmp.transpose(0, 2, 1))  # [n, a, b]: x order a, y order b
    return full[:, _JET_A, _JET_B].astype(np.float64)


def _patches(img: np.ndarray, cx: np.ndarray, cy: np.ndarray, radius: int) -> np.ndarray:
    """(n, T, T) windows of ``img`` centred on the integer pixels ``(cx, cy)``, reflect-101 border.

    Windows of centres inside the image are read from a view of windows of the image
    padded once by ``radius`` (a copy of T contiguous rows per point); the others (centres
    outside the image) by reflecting each index.
    """
    h, w = img.shape
    T = 2 * radius + 1
    inside = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
    out = np.empty((cx.shape[0], T, T), img.dtype)
    if inside.any():
        if min(h, w) > radius + 1:
            padded = cv2.copyMakeBorder(img, radius, radius, radius, radius, cv2.BORDER_REFLECT_101)
        else:  # tiny image: the border is reflected more than once
            r = _reflect101(np.arange(-radius, h + radius), h)
            c = _reflect101(np.arange(-radius, w + radius), w)
            padded = img[r[:, None], c[None, :]]
        # windows[y, x] = padded[y:y + T, x:x + T] (a read-only strided view, as
        # sliding_window_view makes, without its per-call overhead)
        s0, s1 = padded.strides
        windows = np.lib.stride_tricks.as_strided(
            padded, (padded.shape[0] - T + 1, padded.shape[1] - T + 1, T, T), (s0, s1, s0, s1), writeable=False)
        if inside.all():
            return windows[cy, cx]
        out[inside] = windows[cy[inside], cx[inside]]
    out_idx = np.flatnonzero(~inside)
    if out_idx.size:
        t = np.arange(-radius, radius + 1)
        cols = _reflect101(cx[out_idx, None] + t[None, :], w)
        rows = _reflect101(cy[out_idx, None] + t[None, :], h)
        out[out_idx] = img[rows[:, :, None], cols[:, None, :]]
    return out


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
    Any leading shape ``(..., 10) -> (..., 9)`` is accepted.
    """
    j = np.asarray(jet, dtype=np.float64)
    # derivative-major copy: every product below runs on contiguous arrays
    c = np.moveaxis(j, -1, 0).reshape(10, -1).copy()
    L, Lx, Ly, Lxx, Lxy, Lyy, Lxxx, Lxxy, Lxyy, Lyyy = c
    x2, y2, xy = Lx * Lx, Ly * Ly, Lx * Ly
    x3, y3, x2y, xy2 = x2 * Lx, y2 * Ly, x2 * Ly, Lx * y2
    out = np.empty((9, c.shape[1]))
    out[0] = L
    out[1] = x2 + y2
    out[2] = x2 * Lxx + 2.0 * xy * Lxy + y2 * Lyy
    out[3] = Lxx + Lyy
    out[4] = Lxx * Lxx + 2.0 * Lxy * Lxy + Lyy * Lyy
    out[5] = Lxxx * y3 - 3.0 * Lxxy * xy2 + 3.0 * Lxyy * x2y - Lyyy * x3
    out[6] = Lxyy * x3 - 2.0 * Lxxy * x2y + Lyyy * x2y + Lxxx * xy2 - 2.0 * Lxyy * xy2 + Lxxy * y3
    out[7] = Lxxx * x2y - Lxxy * x3 - 2.0 * Lxyy * x2y + 2.0 * Lxxy * xy2 - Lyyy * xy2 + Lxyy * y3
    out[8] = Lxxx * x3 + 3.0 * Lxxy * x2y + 3.0 * Lxyy * xy2 + Lyyy * y3
    return np.moveaxis(out.reshape((9,) + j.shape[:-1]), 0, -1)


#: Degree of each invariant in the derivatives (homogeneity under I -> a I).
INVARIANT_DEGREES = np.array([1, 2, 3, 1, 2, 4, 4, 4, 4], dtype=np.float64)


def _signed_root(v: np.ndarray, degree: int) -> np.ndarray:
    """``sign(v) |v|^(1 / degree)`` for degree 1, 2, 3 or 4 (sqrt / cbrt, no pow)."""
    if degree == 1:
        return v
    if degree == 3:
        return np.cbrt(v)
    r = np.sqrt(np.abs(v))
    if degree == 4:
        np.sqrt(r, out=r)
    return np.copysign(r, v)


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
    out = np.empty(inv.shape)
    for i, deg in enumerate(INVARIANT_DEGREES[1:].astype(int)):
        out[..., i] = _signed_root(inv[..., i], int(deg))
    return out
