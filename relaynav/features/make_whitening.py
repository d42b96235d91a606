"""Estimate the default whitening (``default_whitening.json``) from synthetic warps.

Run ``python -m relaynav.features.make_whitening`` (a few seconds). How it is made:

1. ``n_images`` procedural images (:func:`~relaynav.features.synthetic.make_synthetic_image`,
   seeds 1000..), 640x480 — no real data, so the Oxford evaluation stays independent;
2. each is warped ``n_warps`` times by a random homography (any rotation, zoom
   log-uniform in [0.5, 2], mild shear and perspective), with a random gain (0.7..1.3),
   offset (+-25 grey levels) and Gaussian noise (sigma 2);
3. un-whitened invariants (:func:`~relaynav.features.extract.extract_raw_features`) of
   both; a keypoint of the source and one of the warp correspond when the warped source
   point lies within 1 px and the detection scales agree within one level (the same
   discretized-scale slack that matching meets);
4. the covariance of the differences of corresponding vectors gives ``W = D^-1/2 P^T``
   (:func:`~relaynav.features.whitening.estimate_whitening`); the mean of all vectors is
   stored too.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial import cKDTree

from relaynav.features.extract import FeatureConfig, extract_raw_features
from relaynav.features.matching import project_points
from relaynav.features.synthetic import make_synthetic_image, random_homography, warp_image
from relaynav.features.whitening import DEFAULT_WHITENING_PATH, estimate_whitening


def corresponding_differences(config: FeatureConfig, n_images: int, n_warps: int, seed: int = 1000,
                              scale_range: tuple[float, float] = (0.5, 2.0)
                              ) -> tuple[np.ndarray, np.ndarray]:
    """(k, d) differences of corresponding raw vectors and (m, d) all raw vectors."""
    rng = np.random.default_rng(seed)
    diffs, vecs = [], []
    for i in range(n_images):
        img = make_synthetic_image(seed + i)
        pa, ra, _, sa, _ = extract_raw_features(img, config)
        vecs.append(ra)
        for _ in range(n_warps):
            H = random_homography(rng, img.shape[1], img.shape[0], scale_range=scale_range)
            warped = warp_image(img, H, rng)
            pb, rb, _, sb, _ = extract_raw_features(warped, config)
            proj = project_points(H, pa)
            zoom = np.sqrt(abs(np.linalg.det(H[:2, :2])))
            d, j = cKDTree(pb).query(proj, k=4, distance_upper_bound=1.0)
            for col in range(4):
                ok = np.isfinite(d[:, col])
                ia, jb = np.nonzero(ok)[0], j[ok, col]
                same_scale = np.abs(np.log(sb[jb] / (sa[ia] * zoom))) < np.log(config.scale_factor)
                diffs.append(ra[ia[same_scale]] - rb[jb[same_scale]])
    return np.concatenate(diffs), np.concatenate(vecs)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-images", type=int, default=12)
    parser.add_argument("--n-warps", type=int, default=4)
    parser.add_argument("--out", default=str(DEFAULT_WHITENING_PATH))
    args = parser.parse_args(argv)
    config = FeatureConfig()
    diffs, vecs = corresponding_differences(config, args.n_images, args.n_warps)
    wh = estimate_whitening(vecs, diffs)
    wh.save_json(args.out, description=(
        "Whitening W (v -> W (v - mean)) of relaynav Schmid-Mohr descriptors for the default "
        "FeatureConfig; made by python -m relaynav.features.make_whitening"),
        feature_config=repr(config), n_differences=int(len(diffs)), n_vectors=int(len(vecs)),
        n_images=args.n_images, n_warps=args.n_warps)
    print(f"{len(diffs)} corresponding pairs, {len(vecs)} vectors -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
