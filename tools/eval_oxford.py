"""Homography accuracy on the Oxford affine pairs (boat, graf): relaynav vs OpenCV SIFT.

For every pair 1-N (N = 2..6) the estimated ``H_N_1`` is compared with the ground truth
``H1toNp``: the mean distance, over the 4 image corners of img1, between the two
mappings (pixels of imgN). SIFT runs through the same verification (ratio test 0.8,
mutual check, the same MAGSAC + guided refit). Usage::

    .venv/bin/python tools/eval_oxford.py [--data DIR] [--sequences boat graf]
    .venv/bin/python tools/eval_oxford.py --diagnose boat 4   # residuals of one pair's inliers

``--diagnose SEQ N`` prints, for relaynav and SIFT, the residuals ``H1toNp x_1 - x_N`` of
the verified matches against the ground truth: by detection level of the img1 point and
as the mean residual vector in a 5 x 5 grid of img1 (where the inliers are, and whether
their disagreement with the ground truth is spatially coherent).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from relaynav.errors import RelaynavError
from relaynav.features import (FeatureConfig, Features, MatchConfig, extract_features, match_features,
                               project_points)

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "oxford-affine"


def load_pair(data: Path, seq: str, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(img1, imgN, H1toN) of a sequence; images as read by OpenCV (gray or BGR uint8)."""
    folder = data / seq
    ext = next(p.suffix for p in folder.glob("img1.*"))
    img1 = cv2.imread(str(folder / f"img1{ext}"), cv2.IMREAD_UNCHANGED)
    imgn = cv2.imread(str(folder / f"img{n}{ext}"), cv2.IMREAD_UNCHANGED)
    H = np.loadtxt(folder / f"H1to{n}p")
    return img1, imgn, H


def corner_error_px(H_est: np.ndarray, H_true: np.ndarray, width: int, height: int) -> float:
    """Mean distance over the 4 corners of a (width x height) image between two mappings."""
    corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], float)
    return float(np.mean(np.linalg.norm(project_points(H_est, corners) - project_points(H_true, corners), axis=1)))


def sift_features(image: np.ndarray, sift: cv2.SIFT) -> Features:
    """OpenCV SIFT packed as relaynav Features (scale = keypoint size / 2 / 1.6 ~ octave)."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    kps, desc = sift.detectAndCompute(gray, None)
    pts = np.array([k.pt for k in kps], float).reshape(-1, 2)
    size = np.array([k.size for k in kps], float) / (2 * 1.6 * 2.0)
    # Root-SIFT would be better; plain L2 on normalized SIFT is the common baseline.
    d = desc.astype(np.float32) / 512.0 if desc is not None else np.zeros((0, 128), np.float32)
    return Features(keypoints_px=pts, descriptors=d, level=np.zeros(len(pts), int),
                    scale=np.maximum(size, 1e-3), image_size=(gray.shape[1], gray.shape[0]))


#: SIFT through the same pipeline: ratio 0.8, guided matching with a SIFT-scaled
#: descriptor threshold, and a looser scale check (ratio 2) for SIFT's continuous scales.
SIFT_MATCH = MatchConfig(ratio=0.8, guided_max_distance=0.5, distinct_radius=1.0, guided_scale_ratio=2.0)
#: SIFT with ratio test + MAGSAC + least-squares refit only (no guided matching).
SIFT_MATCH_PLAIN = dataclasses.replace(SIFT_MATCH, guided=False)


@dataclass
class Row:
    seq: str
    n: int
    ours_err: float
    ours_inl: int
    ours_kp: int
    sift_err: float
    sift_inl: int
    sift_kp: int
    sift_plain_err: float = float("nan")


def evaluate(data: Path, sequences: list[str], feature_config: FeatureConfig = FeatureConfig(),
             match_config: MatchConfig = MatchConfig(), with_sift: bool = True) -> list[Row]:
    sift = cv2.SIFT_create()
    rows = []
    for seq in sequences:
        img1 = load_pair(data, seq, 2)[0]
        h, w = img1.shape[:2]
        f1 = extract_features(img1, feature_config)
        s1 = sift_features(img1, sift) if with_sift else None
        for n in range(2, 7):
            _, imgn, H_true = load_pair(data, seq, n)
            fn = extract_features(imgn, feature_config)
            try:
                m = match_features(f1, fn, match_config)
                oe, oi = corner_error_px(m.H_b_a, H_true, w, h), m.n_inliers
            except RelaynavError:
                oe, oi = float("nan"), 0
            se, si, skp = float("nan"), 0, 0
            if with_sift:
                sn = sift_features(imgn, sift)
                skp = len(s1)
                try:
                    m = match_features(s1, sn, SIFT_MATCH)
                    se, si = corner_error_px(m.H_b_a, H_true, w, h), m.n_inliers
                except RelaynavError:
                    pass
                try:
                    sp = corner_error_px(match_features(s1, sn, SIFT_MATCH_PLAIN).H_b_a, H_true, w, h)
                except RelaynavError:
                    sp = float("nan")
            rows.append(Row(seq, n, oe, oi, len(f1), se, si, skp, sp if with_sift else float("nan")))
    return rows


def format_table(rows: list[Row]) -> str:
    lines = ["| pair | relaynav err px | inliers | kp img1 | SIFT err px | inliers | kp img1 "
             "| SIFT no-guided err px |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.seq} 1-{r.n} | {r.ours_err:.2f} | {r.ours_inl} | {r.ours_kp} | "
                     f"{r.sift_err:.2f} | {r.sift_inl} | {r.sift_kp} | {r.sift_plain_err:.2f} |")
    return "\n".join(lines)


def diagnose(data: Path, seq: str, n: int) -> str:
    """Ground-truth residuals of the inliers of pair ``seq`` 1-``n`` (see module doc)."""
    img1, imgn, H_true = load_pair(data, seq, n)
    h, w = img1.shape[:2]
    sift = cv2.SIFT_create()
    runs = {"relaynav": (extract_features(img1), extract_features(imgn), MatchConfig()),
            "SIFT": (sift_features(img1, sift), sift_features(imgn, sift), SIFT_MATCH)}
    lines = []
    for name, (fa, fb, cfg) in runs.items():
        m = match_features(fa, fb, cfg)
        r = project_points(H_true, m.x_a_px) - m.x_b_px
        rn = np.linalg.norm(r, axis=1)
        lines.append(f"{name} {seq} 1-{n}: corner error {corner_error_px(m.H_b_a, H_true, w, h):.2f} px, "
                     f"{m.n_inliers} inliers, GT residual rms {np.sqrt(np.mean(rn ** 2)):.2f} "
                     f"median {np.median(rn):.2f} px (own-H rms {m.rms_error_px:.2f})")
        if name == "relaynav":
            lev = fa.level[m.inlier_pairs[:, 0]]
            lines.append("  by img1 level: " + ", ".join(
                f"L{v}: n={np.sum(lev == v)} rms={np.sqrt(np.mean(rn[lev == v] ** 2)):.2f}" for v in np.unique(lev)))
        iy = np.clip((m.x_a_px[:, 1] * 5 / h).astype(int), 0, 4)
        ix = np.clip((m.x_a_px[:, 0] * 5 / w).astype(int), 0, 4)
        lines.append("  5x5 grid of img1: inliers / mean GT residual (du, dv) px of img" + str(n))
        for y in range(5):
            cells = []
            for x in range(5):
                k = (iy == y) & (ix == x)
                cells.append(f"{k.sum():4d} ({r[k, 0].mean():+.2f},{r[k, 1].mean():+.2f})" if k.any()
                             else f"{0:4d}      --      ")
            lines.append("   " + " | ".join(cells))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--sequences", nargs="+", default=["boat", "graf"])
    parser.add_argument("--no-sift", action="store_true")
    parser.add_argument("--diagnose", nargs=2, metavar=("SEQ", "N"),
                        help="print the ground-truth residuals of the inliers of one pair")
    args = parser.parse_args(argv)
    if not args.data.is_dir():
        print(f"data folder not found: {args.data}")
        return 2
    if args.diagnose:
        print(diagnose(args.data, args.diagnose[0], int(args.diagnose[1])))
        return 0
    t0 = time.perf_counter()
    rows = evaluate(args.data, args.sequences, with_sift=not args.no_sift)
    print(format_table(rows))
    print(f"({time.perf_counter() - t0:.1f} s; error = mean corner distance vs H1toNp; nan = no homography)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
