"""Input images: validation and conversion to grayscale float32.

Conventions (shared by the whole subpackage): pixel coordinates ``x_px = (u, v)`` =
(column, row) with the centre of the top-left pixel at (0, 0), as in OpenCV.
"""

from __future__ import annotations

import cv2
import numpy as np

from relaynav.errors import InputError

#: Smallest accepted image side, in pixels (the local jet needs a neighbourhood).
MIN_SIDE_PX = 16


def check_image(image: np.ndarray, name: str = "image") -> np.ndarray:
    """Return ``image`` as a C-contiguous float32 (H, W) grayscale array, or raise.

    Accepted: (H, W), (H, W, 1), (H, W, 3) BGR (OpenCV order) or (H, W, 4) BGRA; dtypes
    uint8 (scaled by 1/255), uint16 (by 1/65535), any float or signed integer (kept as
    is). The intensity scale does not matter downstream: the invariants are normalized
    for affine intensity changes and the Harris threshold is relative.

    Raises
    ------
    InputError
        Empty image, wrong number of dimensions or channels, boolean or complex dtype,
        non-finite values, a side shorter than :data:`MIN_SIDE_PX`.
    """
    arr = np.asarray(image)
    if arr.size == 0:
        raise InputError(f"{name} is empty (shape {arr.shape})")
    if arr.dtype == bool or np.iscomplexobj(arr) or not np.issubdtype(arr.dtype, np.number):
        raise InputError(f"{name} must have a real numeric dtype, got {arr.dtype}")
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim == 3:
        if arr.shape[2] not in (3, 4):
            raise InputError(f"{name} must have 1, 3 (BGR) or 4 (BGRA) channels, got shape {arr.shape}")
    elif arr.ndim != 2:
        raise InputError(f"{name} must be (H, W) or (H, W, C), got shape {arr.shape}")
    if arr.dtype == np.uint8:  # (one pass: cast and scale in float32)
        gray = np.multiply(arr, np.float32(1.0 / 255.0), dtype=np.float32)
    elif arr.dtype == np.uint16:
        gray = np.multiply(arr, np.float32(1.0 / 65535.0), dtype=np.float32)
    else:
        gray = arr.astype(np.float32)
    if gray.ndim == 3:
        code = cv2.COLOR_BGR2GRAY if gray.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        gray = cv2.cvtColor(gray, code)
    # (integers are always finite, but a float64 beyond the float32 range is not once cast)
    if not np.issubdtype(arr.dtype, np.integer) and not np.all(np.isfinite(gray)):
        raise InputError(f"{name} has non-finite values")
    h, w = gray.shape
    if min(h, w) < MIN_SIDE_PX:
        raise InputError(f"{name} is too small: {w}x{h} px, need at least {MIN_SIDE_PX} px a side")
    return np.ascontiguousarray(gray)
