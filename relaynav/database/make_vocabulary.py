"""Learn the default visual vocabulary (``default_vocabulary.npy``) from synthetic images.

Run ``python -m relaynav.database.make_vocabulary`` (about a minute on 2 cores). How it is
made, with no real data (so that evaluations on real or rendered scenes stay independent):

1. ``n_images`` procedural images (:func:`~relaynav.features.synthetic.make_synthetic_image`,
   seeds 5000.., 320x240, the database's image size);
2. their whitened descriptors with the database's default features (800 keypoints,
   the shipped whitening);
3. Lloyd's k-means (``n_words`` centroids, ``iterations`` rounds, initialized on a seeded
   sample of the descriptors; an emptied word is re-seeded on a random descriptor),
   assignments in float32 by :meth:`~relaynav.database.index.Vocabulary.nearest_words`.

Saved with ``numpy.save`` as float32 (K, d) (read with ``allow_pickle=False``). Every
database copies its vocabulary into its ``arrays`` table, so a new vocabulary never
changes an existing database.
"""

from __future__ import annotations

import argparse

import numpy as np

from relaynav.database.index import DEFAULT_VOCABULARY_PATH, Vocabulary
from relaynav.features import FeatureConfig, extract_features
from relaynav.features.synthetic import make_synthetic_image
from relaynav.features.whitening import default_whitening


def training_descriptors(n_images: int, seed: int = 5000, width: int = 320, height: int = 240,
                         max_keypoints: int = 800) -> np.ndarray:
    """(n, 24) float32 whitened descriptors of ``n_images`` synthetic images."""
    cfg, wh = FeatureConfig(max_keypoints=max_keypoints), default_whitening()
    return np.concatenate([extract_features(make_synthetic_image(seed + i, width, height), cfg, wh).descriptors
                           for i in range(n_images)]).astype(np.float32)


def kmeans(X: np.ndarray, n_words: int, iterations: int = 12, seed: int = 0) -> np.ndarray:
    """(n_words, d) float32 centroids of the (n, d) rows of ``X`` by Lloyd's algorithm."""
    rng = np.random.default_rng(seed)
    X = np.ascontiguousarray(X, dtype=np.float32)
    C = X[rng.choice(len(X), n_words, replace=False)].copy()
    for _ in range(iterations):
        voc = Vocabulary(C)
        labels = np.concatenate([voc.nearest_words(X[i:i + 20000], 1)[:, 0] for i in range(0, len(X), 20000)])
        counts = np.bincount(labels, minlength=n_words)
        sums = np.zeros(C.shape, dtype=np.float64)
        np.add.at(sums, labels, X)
        empty = counts == 0
        C = (sums / np.maximum(counts, 1)[:, None]).astype(np.float32)
        C[empty] = X[rng.choice(len(X), int(empty.sum()), replace=False)]
    return C


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-images", type=int, default=300)
    ap.add_argument("--n-words", type=int, default=4096)
    ap.add_argument("--iterations", type=int, default=12)
    ap.add_argument("--out", default=str(DEFAULT_VOCABULARY_PATH))
    args = ap.parse_args(argv)
    X = training_descriptors(args.n_images)
    C = kmeans(X, args.n_words, args.iterations)
    np.save(args.out, C, allow_pickle=False)
    print(f"{args.out}: {C.shape[0]} words of {C.shape[1]}-D from {len(X)} descriptors of {args.n_images} images")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
