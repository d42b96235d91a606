"""The exact searches behind retrieval and verification, against independent brute force.

- ``nearest_neighbours`` (float32 screen + float64 ranking) against the full float64
  distance matrix sorted by numpy;
- the guided matching's point grid against ``scipy.spatial.cKDTree.query_ball_point``;
- ``Vocabulary.nearest_words`` against a float64 brute force over every word.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from relaynav.database.index import Vocabulary
from relaynav.features.matching import _PointGrid, nearest_neighbours


def _brute_knn(A, B, k):
    D = np.sqrt(((A.astype(np.float64)[:, None, :] - B.astype(np.float64)[None, :, :]) ** 2).sum(-1))
    idx = np.argsort(D, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(D, idx, 1), idx


@pytest.mark.parametrize("n, m, d", [(500, 700, 24), (300, 5, 24), (130, 129, 8)])
def test_nearest_neighbours_equal_brute_force(n, m, d):
    rng = np.random.default_rng(n + m)
    A = rng.normal(size=(n, d)).astype(np.float32)
    B = rng.normal(size=(m, d)).astype(np.float32)
    B[: min(3, m)] = A[: min(3, m)]  # exact matches (distance 0)
    dist, idx = nearest_neighbours(A, B, 6)
    ref_d, ref_i = _brute_knn(A, B, min(6, m))
    assert np.array_equal(idx, ref_i)
    assert np.allclose(dist, ref_d, rtol=0, atol=1e-12)


def test_nearest_neighbours_ties_go_to_the_smaller_index():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(40, 24)).astype(np.float32)
    B = np.repeat(rng.normal(size=(10, 24)).astype(np.float32), 3, axis=0)  # every row three times
    _, idx = nearest_neighbours(A, B, 6)
    # the three copies come in index order, each triple after the previous one
    assert np.all(idx[:, 0] % 3 == 0) and np.all(idx[:, 1] == idx[:, 0] + 1) and np.all(idx[:, 2] == idx[:, 0] + 2)


def test_point_grid_equals_ball_query():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 320, size=(900, 2))
    pts[:50] = np.round(pts[:50])          # points on cell borders
    q = np.r_[rng.uniform(-5, 325, size=(800, 2)), pts[:60] + [3.0, 0.0], [[1e4, 1e4]]]
    for r in (3.0, 1.5):
        rows, idx = _PointGrid(pts, r).within(q)
        near = cKDTree(pts).query_ball_point(q, r)
        ref = [(i, j) for i, lst in enumerate(near) for j in sorted(lst)]
        assert list(zip(rows.tolist(), idx.tolist())) == ref


def test_point_grid_empty_and_bad_radius():
    rows, idx = _PointGrid(np.zeros((0, 2)), 3.0).within(np.ones((4, 2)))
    assert rows.size == 0 and idx.size == 0
    with pytest.raises(Exception, match="radius"):
        _PointGrid(np.ones((3, 2)), 0.0)


def test_nearest_words_equal_brute_force():
    rng = np.random.default_rng(3)
    voc = Vocabulary(rng.normal(size=(1000, 24)).astype(np.float32))
    X = rng.normal(size=(700, 24)).astype(np.float32)
    got = voc.nearest_words(X, 2)
    D = ((X.astype(np.float64)[:, None, :] - voc.centroids.astype(np.float64)[None]) ** 2).sum(-1)
    ref = np.argsort(D, axis=1, kind="stable")[:, :2]
    # float32 distances may swap words whose distances agree to float32 precision only
    diff = got != ref
    gap = np.abs(np.take_along_axis(D, got, 1) - np.take_along_axis(D, ref, 1))
    assert np.all(gap[diff] < 1e-4 * D.max())
    assert diff.mean() < 1e-3


def test_inverted_index_add_many_equals_one_by_one():
    from relaynav.database.index import InvertedIndex

    rng = np.random.default_rng(4)
    words = [rng.integers(0, 500, size=(int(rng.integers(0, 300)), 2)) for _ in range(40)]
    ids = list(range(7, 47))
    one, many = InvertedIndex(500), InvertedIndex(500)
    for i, w in zip(ids, words):
        one.add(i, w)
    many.add_many(ids, words)
    assert (one._postings() != many._postings()).nnz == 0 and np.array_equal(one.image_ids, many.image_ids)
    q = rng.integers(0, 500, size=(200, 2))
    assert one.retrieve(q, 10) == many.retrieve(q, 10)
    with pytest.raises(Exception, match="image 9: word ids outside"):
        InvertedIndex(500).add_many([8, 9], [np.array([1, 2]), np.array([3, 500])])
