"""Seeded synthetic images and homography warps with known ground truth.

Used to estimate the default whitening, by the tests and by ``tools/bench_features.py``.
The images are procedural (no data set): smoothed noise texture, filled polygons and
ellipses, lines and text of random grey levels.
"""

from __future__ import annotations

import cv2
import numpy as np


def make_synthetic_image(seed: int, width: int = 640, height: int = 480) -> np.ndarray:
    """A textured (height, width) uint8 grayscale image, deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    base = rng.random((height // 8 + 1, width // 8 + 1)).astype(np.float32)
    img = cv2.resize(base, (width, height), interpolation=cv2.INTER_CUBIC) * 80 + 60
    fine = cv2.GaussianBlur(rng.random((height, width)).astype(np.float32), (0, 0), 1.5)
    img += (fine - 0.5) * 60
    img = np.clip(img, 0, 255).astype(np.uint8)
    n_shapes = int(40 * width * height / (640 * 480))
    for _ in range(n_shapes):
        g = int(rng.integers(0, 256))
        kind = rng.integers(4)
        if kind == 0:
            k = int(rng.integers(3, 7))
            c = rng.uniform([0, 0], [width, height])
            r = rng.uniform(10, 0.12 * width)
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            rad = r * rng.uniform(0.4, 1.0, k)
            pts = np.stack([c[0] + rad * np.cos(ang), c[1] + rad * np.sin(ang)], 1)
            cv2.fillPoly(img, [pts.astype(np.int32)], g, lineType=cv2.LINE_AA)
        elif kind == 1:
            c = tuple(int(v) for v in rng.uniform([0, 0], [width, height]))
            axes = tuple(int(v) for v in rng.uniform(5, 0.08 * width, 2))
            cv2.ellipse(img, c, axes, float(rng.uniform(0, 180)), 0, 360, g, -1, cv2.LINE_AA)
        elif kind == 2:
            p1 = tuple(int(v) for v in rng.uniform([0, 0], [width, height]))
            p2 = tuple(int(v) for v in rng.uniform([0, 0], [width, height]))
            cv2.line(img, p1, p2, g, int(rng.integers(1, 5)), cv2.LINE_AA)
        else:
            org = tuple(int(v) for v in rng.uniform([0, 20], [width - 60, height]))
            text = "".join(rng.choice(list("ABCDEFGHKMNPRSTWXYZ0123456789"), int(rng.integers(2, 6))))
            cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.5, 1.8)), g,
                        int(rng.integers(1, 4)), cv2.LINE_AA)
    return img


def random_homography(rng: np.random.Generator, width: int, height: int,
                      scale_range: tuple[float, float] = (0.7, 1.4), max_angle_deg: float = 180.0,
                      perspective: float = 1e-4) -> np.ndarray:
    """A homography about the image centre: rotation, zoom (log-uniform), mild perspective.

    Returns ``H_b_a`` (3, 3) mapping pixels of the source to the warped image.
    """
    c = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    s = np.exp(rng.uniform(np.log(scale_range[0]), np.log(scale_range[1])))
    a = np.deg2rad(rng.uniform(-max_angle_deg, max_angle_deg))
    A = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    A = A @ np.array([[1.0 + rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05)], [0.0, 1.0]])
    H = np.eye(3)
    H[:2, :2] = A
    H[2, :2] = rng.uniform(-perspective, perspective, 2)
    T_in = np.array([[1, 0, -c[0]], [0, 1, -c[1]], [0, 0, 1.0]])
    T_out = np.array([[1, 0, c[0] + rng.uniform(-20, 20)], [0, 1, c[1] + rng.uniform(-20, 20)], [0, 0, 1.0]])
    H = T_out @ H @ T_in
    return H / H[2, 2]


def warp_image(image: np.ndarray, H_b_a: np.ndarray, rng: np.random.Generator | None = None,
               photometric: bool = True, noise_std: float = 2.0) -> np.ndarray:
    """Warp a uint8 image by ``H_b_a`` (same size), with optional gain/offset and noise."""
    h, w = image.shape[:2]
    out = cv2.warpPerspective(image.astype(np.float32), H_b_a, (w, h), flags=cv2.INTER_CUBIC,
                              borderMode=cv2.BORDER_REFLECT_101)
    if rng is not None:
        if photometric:
            out = out * rng.uniform(0.7, 1.3) + rng.uniform(-25, 25)
        if noise_std > 0:
            out = out + rng.normal(0, noise_std, out.shape)
    return np.clip(out, 0, 255).astype(np.uint8)
