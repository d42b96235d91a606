"""``relaynav match IMG_A IMG_B [--json]``: features, matches and the homography x_B ~ H x_A."""

from __future__ import annotations

import argparse
import json

DESCRIPTION = """\
Match two images: Harris corners described by local invariants, candidate matches,
then the matches verified by a collineation (homography) fitted robustly. Prints the
number of features of each image, candidate matches, inliers, their RMS transfer error
and the collineation H with x_B ~ H x_A (pixels, OpenCV convention). Fewer inliers than
--min-inliers is an error (exit status 2)."""

EPILOG = """\
examples:
  relaynav match a.png b.png
  relaynav match a.png b.jpg --json              # H as a 3x3 list, counts, RMS
  relaynav match a.png b.png --max-keypoints 800 # faster on small images"""


def register(subparsers) -> None:
    p = subparsers.add_parser("match", help="match two images; print inliers and H (x_B ~ H x_A)",
                              description=DESCRIPTION, epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("image_a", metavar="IMG_A", help="first image, PNG or JPEG")
    p.add_argument("image_b", metavar="IMG_B", help="second image, PNG or JPEG")
    p.add_argument("--max-keypoints", type=int, default=3000, help="Harris budget per image (default 3000)")
    p.add_argument("--min-inliers", type=int, default=20,
                   help="fewer verified matches is an error (default 20)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: inliers, H, n_features_a/b, n_candidates, rms_px")
    p.set_defaults(func=run)


def run(args) -> int:
    from relaynav.database import read_image
    from relaynav.features import FeatureConfig, MatchConfig, extract_features, match_features

    cfg = FeatureConfig(max_keypoints=args.max_keypoints)
    fa = extract_features(read_image(args.image_a, "IMG_A"), cfg)
    fb = extract_features(read_image(args.image_b, "IMG_B"), cfg)
    m = match_features(fa, fb, MatchConfig(min_inliers=args.min_inliers))
    out = {"inliers": m.n_inliers, "H": m.H_b_a.tolist(), "n_features_a": len(fa), "n_features_b": len(fb),
           "n_candidates": m.n_candidates, "rms_px": m.rms_error_px}
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"features: A {len(fa)}, B {len(fb)}; candidate matches {m.n_candidates}; inliers {m.n_inliers} "
          f"(rms {m.rms_error_px:.3f} px)")
    print("H (x_B ~ H x_A):")
    for row in m.H_b_a:
        print("  " + "  ".join(f"{v: .6e}" for v in row))
    return 0
