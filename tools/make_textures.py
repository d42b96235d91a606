"""Generate the procedural textures of the simulated scenes (fixed seeds, CC0).

Usage: ``python tools/make_textures.py [--out relaynav/datasets/textures]``

Why procedural "dead leaves": overlapping random shapes with a power-law size
distribution (density ~ r^-3) look alike at every scale, so the camera finds Harris
corners and trackable texture at 0.3 m as at 0.8 m, and every edge is sharp at the texel
level (no upscaled photo hiding aliasing). Shapes are drawn without anti-aliasing from a
small palette so the PNGs stay well under 1.5 MB. Re-running this script reproduces the
committed files bit for bit (same seeds, same OpenCV drawing code).

Textures written:
- ``poster.png`` (1024x1024): discs, ellipses and rotated squares, cool palette; the
  reference plane of every scene.
- ``blocks.png`` (1024x1024): rectangles and triangles, warm palette; the faces of the
  off-plane blocks.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

SIZE_PX = 1024
POSTER_SEED = 20030401
BLOCKS_SEED = 20030402


def _palette(rng: np.random.Generator, n: int, hue_range: tuple[float, float]) -> np.ndarray:
    """(n, 3) uint8 BGR colours: hues in ``hue_range`` (OpenCV 0-180), varied value/saturation.

    A wide spread of brightness matters more than hue: Harris runs on grey levels.
    """
    hsv = np.stack([
        rng.uniform(*hue_range, n),
        rng.uniform(60, 255, n),
        np.linspace(25, 250, n)[rng.permutation(n)],
    ], axis=1).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0]


def _radii(rng: np.random.Generator, n: int, r_min: float, r_max: float) -> np.ndarray:
    """(n,) radii with density ~ r^-3 on [r_min, r_max] (inverse-CDF sampling)."""
    u = rng.uniform(size=n)
    a, b = r_min ** -2, r_max ** -2
    return (a - u * (a - b)) ** -0.5


def make_dead_leaves(seed: int, shapes: str, hue_range: tuple[float, float],
                     n_leaves: int = 60000, size_px: int = SIZE_PX) -> np.ndarray:
    """(size, size, 3) uint8 BGR dead-leaves image.

    ``shapes`` is a string of shape codes drawn at random: ``c`` disc, ``e`` ellipse,
    ``s`` rotated square, ``r`` rotated rectangle, ``t`` triangle.
    """
    rng = np.random.default_rng(seed)
    colors = _palette(rng, 24, hue_range)
    img = np.full((size_px, size_px, 3), 128, np.uint8)
    radii = _radii(rng, n_leaves, 2.5, 120.0)
    centers = rng.uniform(-20, size_px + 20, (n_leaves, 2))
    kinds = rng.integers(0, len(shapes), n_leaves)
    angles = rng.uniform(0, 180, n_leaves)
    aspects = rng.uniform(0.35, 1.0, n_leaves)
    color_idx = rng.integers(0, len(colors), n_leaves)
    for r, (x, y), k, ang, asp, ci in zip(radii, centers, kinds, angles, aspects, color_idx):
        color = tuple(int(v) for v in colors[ci])
        kind = shapes[k]
        if kind == "c":
            cv2.circle(img, (int(x), int(y)), int(round(r)), color, -1, cv2.LINE_8)
        elif kind == "e":
            cv2.ellipse(img, ((float(x), float(y)), (2 * r, 2 * r * asp), float(ang)), color, -1,
                        cv2.LINE_8)
        elif kind in "sr":
            h = 2 * r * (1.0 if kind == "s" else asp)
            box = cv2.boxPoints(((float(x), float(y)), (2 * r, h), float(ang)))
            cv2.fillConvexPoly(img, np.round(box).astype(np.int32), color, cv2.LINE_8)
        elif kind == "t":
            phi = np.deg2rad(ang) + np.array([0.0, 2.1, 4.2]) + rng.uniform(-0.4, 0.4, 3)
            tri = np.stack([x + r * np.cos(phi), y + r * np.sin(phi)], axis=1)
            cv2.fillConvexPoly(img, np.round(tri).astype(np.int32), color, cv2.LINE_8)
    return img


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path,
                        default=Path(__file__).resolve().parents[1] / "relaynav" / "datasets" / "textures")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    textures = {
        "poster.png": make_dead_leaves(POSTER_SEED, "cces", (85.0, 135.0)),
        "blocks.png": make_dead_leaves(BLOCKS_SEED, "rrt", (0.0, 35.0)),
    }
    for name, img in textures.items():
        path = args.out / name
        cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        print(f"{path}: {img.shape[1]}x{img.shape[0]}, {path.stat().st_size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
