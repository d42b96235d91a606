"""Throughput and synthetic-warp accuracy of relaynav features vs OpenCV SIFT and ORB.

Prints two tables:

1. images/s at 640x480 of ``extract_features`` (Harris + invariants + whitening), OpenCV
   SIFT ``detectAndCompute`` and ORB ``detectAndCompute`` (500 and 3000 features), in the
   same run on the same procedural images;
2. matching on seeded synthetic homography warps (any rotation, zoom 0.6..1.6, gain,
   offset, noise): success rate, inlier ratio (verified / candidate matches), mean
   corner error of the estimated homography (pixels), for relaynav and for SIFT through
   the same verification.

Usage: ``.venv/bin/python tools/bench_features.py [--threads 1] [--repeats 3] [--warps 20]``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_oxford import SIFT_MATCH, corner_error_px, sift_features  # noqa: E402

from relaynav.errors import RelaynavError  # noqa: E402
from relaynav.features import candidate_matches, extract_features, match_features, project_points  # noqa: E402
from relaynav.features.synthetic import make_synthetic_image, random_homography, warp_image  # noqa: E402


def images_per_second(fn, images: list[np.ndarray], repeats: int) -> tuple[float, float]:
    """(images/s, mean keypoints) of ``fn`` over the images, best of ``repeats`` passes."""
    fn(images[0])  # warm-up
    best, counts = np.inf, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        counts = [fn(im) for im in images]
        best = min(best, time.perf_counter() - t0)
    return len(images) / best, float(np.mean(counts))


def throughput_table(n_images: int, repeats: int) -> str:
    images = [make_synthetic_image(500 + i, 640, 480) for i in range(n_images)]
    sift = cv2.SIFT_create()
    orb500 = cv2.ORB_create(nfeatures=500)
    orb3000 = cv2.ORB_create(nfeatures=3000)
    rows = [
        ("relaynav extract_features", lambda im: len(extract_features(im))),
        ("OpenCV SIFT detect+compute", lambda im: len(sift.detectAndCompute(im, None)[0])),
        ("OpenCV ORB 500 detect+compute", lambda im: len(orb500.detectAndCompute(im, None)[0])),
        ("OpenCV ORB 3000 detect+compute", lambda im: len(orb3000.detectAndCompute(im, None)[0])),
    ]
    results = [(name, *images_per_second(fn, images, repeats)) for name, fn in rows]
    sift_rate = results[1][1]
    lines = ["| method (640x480) | images/s | ms/image | keypoints | vs SIFT |", "|---|---|---|---|---|"]
    for name, rate, kp in results:
        lines.append(f"| {name} | {rate:.1f} | {1000 / rate:.1f} | {kp:.0f} | {rate / sift_rate:.2f}x |")
    return "\n".join(lines)


def accuracy_table(n_warps: int) -> str:
    rng = np.random.default_rng(2024)
    sift = cv2.SIFT_create()
    stats = {"relaynav": [], "SIFT": []}
    for i in range(n_warps):
        img = make_synthetic_image(700 + i, 640, 480)
        H = random_homography(rng, 640, 480, scale_range=(0.6, 1.6))
        warped = warp_image(img, H, rng)
        for name, fa, fb, cfg in (
                ("relaynav", extract_features(img), extract_features(warped), None),
                ("SIFT", sift_features(img, sift), sift_features(warped, sift), SIFT_MATCH)):
            try:
                m = match_features(fa, fb) if cfg is None else match_features(fa, fb, cfg)
                cand = candidate_matches(fa, fb) if cfg is None else candidate_matches(fa, fb, cfg)
                # inlier ratio of the candidates: correct under the TRUE homography (< 3 px)
                e = np.linalg.norm(project_points(H, fa.keypoints_px[cand[:, 0]]) - fb.keypoints_px[cand[:, 1]], axis=1)
                stats[name].append((True, float(np.mean(e < 3.0)), corner_error_px(m.H_b_a, H, 640, 480), m.n_inliers))
            except RelaynavError:
                stats[name].append((False, np.nan, np.nan, 0))
    lines = [f"| method ({n_warps} warps) | success | candidate inlier ratio | H corner err px (median / max) | verified matches |",
             "|---|---|---|---|---|"]
    for name, st in stats.items():
        ok = np.array([s[0] for s in st])
        ratio = np.nanmean([s[1] for s in st])
        err = np.array([s[2] for s in st if s[0]])
        inl = np.mean([s[3] for s in st if s[0]])
        lines.append(f"| {name} | {ok.sum()}/{len(ok)} | {ratio:.2f} | {np.median(err):.2f} / {err.max():.2f} | {inl:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=0, help="OpenCV threads (0: OpenCV's default)")
    parser.add_argument("--images", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--warps", type=int, default=20)
    args = parser.parse_args(argv)
    if args.threads > 0:
        cv2.setNumThreads(args.threads)
    print(f"OpenCV {cv2.__version__}, threads {cv2.getNumThreads()}")
    print(throughput_table(args.images, args.repeats))
    print()
    print(accuracy_table(args.warps))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
