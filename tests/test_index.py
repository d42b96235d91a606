"""The inverted-file retrieval: vocabulary quantization, votes, exact sharding."""

from __future__ import annotations

import numpy as np
import pytest

from relaynav.database import InvertedIndex, IndexConfig, Vocabulary, default_vocabulary, merge_top
from relaynav.errors import InputError


def test_nearest_words_are_the_exact_nearest_centroids():
    rng = np.random.default_rng(0)
    voc = Vocabulary(rng.normal(size=(300, 24)))
    X = rng.normal(size=(200, 24)).astype(np.float32)
    got = voc.nearest_words(X, 3)
    d = ((X[:, None, :].astype(np.float64) - voc.centroids[None].astype(np.float64)) ** 2).sum(-1)
    want = np.argsort(d, axis=1, kind="stable")[:, :3]
    assert got.shape == (200, 3) and np.mean(got == want) > 0.99  # float32 vs float64 near-ties only
    assert np.array_equal(got, voc.nearest_words(X, 3))
    assert np.array_equal(got[:, :1], voc.nearest_words(X, 1))
    with pytest.raises(InputError, match=r"expected \(n, 24\)"):
        voc.nearest_words(X[:, :8], 2)


def test_default_vocabulary_fits_the_default_descriptors():
    voc = default_vocabulary()
    assert voc.size == 4096 and voc.dim == 24 and np.all(np.isfinite(voc.centroids))


def test_votes_count_query_entries_held_by_each_image():
    idx = InvertedIndex(10, IndexConfig(query_words=2))
    idx.add(1, np.array([0, 1, 2, 2, 2]))  # an image is the SET of its descriptors' words
    idx.add(2, np.array([5, 6]))
    q = np.array([[2, 5], [2, 1], [9, 8]])  # descriptor 0: a vote for each image; 1: two for image 1
    assert idx.votes(q).tolist() == [3.0, 1.0]
    assert idx.retrieve(q, 5) == [(1, 3.0), (2, 1.0)]
    assert idx.retrieve(q, 5, exclude_image_id=1) == [(2, 1.0)]


def test_sharded_retrieval_equals_the_whole_index():
    rng = np.random.default_rng(1)
    K, n = 64, 40
    words = {i: rng.integers(0, K, size=(rng.integers(20, 60), 2)) for i in range(1, n + 1)}
    whole = InvertedIndex(K)
    shards = [InvertedIndex(K) for _ in range(3)]
    for i, w in words.items():
        whole.add(i, w)
        shards[i % 3].add(i, w)
    for i, w in words.items():
        want = whole.retrieve(w, 6, exclude_image_id=i)
        got = merge_top([s.retrieve(w, 6, exclude_image_id=i) for s in shards], 6)
        assert got == want
