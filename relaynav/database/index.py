"""Retrieval of database images by voting of whitened invariants through a kd-tree.

Each descriptor of a query image looks up its ``n_neighbors`` nearest database
descriptors (Euclidean on whitened invariants = Mahalanobis) and gives one vote to every
database image owning one of them (at most one vote per image per query descriptor).
Images are ranked by votes. Optionally (``semi_local``, Schmid & Mohr 1997, section 4)
a vote ``(a, b)`` only counts if at least ``semi_local_min_support`` of the
``semi_local_neighbors`` spatial neighbours of ``a`` in the query also vote for one of
the spatial neighbours of ``b`` in the same database image (angle and length-ratio
tests are left out). It re-ranks the ``semi_local_candidates`` best images by raw votes.

Index: ``scipy.spatial.cKDTree`` over the descriptors projected on their first
``n_components`` principal axes (the whitening makes the matching noise isotropic, so the
axes of largest variance are the most discriminative). Why cKDTree: the project's notes
measure it exact and fastest to build for 9-D up to 1e6 vectors; for the 24-D whitened
descriptors a full-dimension tree degenerates towards brute force (measured here on
2.4e5 real descriptors: 2.0 ms per 5-NN query in 24-D, 0.11 ms in 12-D, 0.07 ms in 8-D),
which is why it is built on 12 principal components. ``tools/bench_index.py`` and
``tools/eval_database.py`` measure the speed and the precision.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from relaynav.errors import DatabaseError, InputError
from relaynav.features import Features


@dataclass(frozen=True)
class IndexConfig:
    """Parameters of :class:`RetrievalIndex`.

    Attributes
    ----------
    n_components : int
        Principal components of the whitened descriptors kept in the kd-tree (0: all).
    n_neighbors : int
        Nearest database descriptors looked up per query descriptor.
    eps : float
        cKDTree approximation (0: exact).
    semi_local : bool
        Filter votes by the semi-local constraint (see module doc).
    semi_local_neighbors : int
        Spatial neighbours ``p`` of a keypoint for the constraint.
    semi_local_min_support : int
        Votes among the neighbours needed to keep a vote.
    semi_local_candidates : int
        Images (best by raw votes) re-ranked with the constraint.
    """

    n_components: int = 12
    n_neighbors: int = 5
    eps: float = 0.0
    semi_local: bool = False
    semi_local_neighbors: int = 8
    semi_local_min_support: int = 1
    semi_local_candidates: int = 30

    def __post_init__(self) -> None:
        if self.n_components < 0 or self.n_neighbors < 1 or self.eps < 0:
            raise InputError(f"IndexConfig needs n_components >= 0, n_neighbors >= 1, eps >= 0; got "
                             f"{self.n_components}, {self.n_neighbors}, {self.eps}")
        if self.semi_local_neighbors < 1 or self.semi_local_min_support < 1 or self.semi_local_candidates < 1:
            raise InputError("semi-local parameters must be >= 1")


def fit_projection(descriptors: np.ndarray, n_components: int) -> tuple[np.ndarray, np.ndarray]:
    """``(mean (d,), P (k, d))``: the first ``k`` principal axes of (n, d) descriptors.

    ``k = d`` when ``n_components`` is 0 or exceeds d. Axes signs are fixed (largest entry
    positive) so that the projection is reproducible.
    """
    X = np.asarray(descriptors, dtype=np.float64)
    if X.ndim != 2 or len(X) < 2:
        raise DatabaseError(f"need at least 2 descriptors to index, got shape {X.shape}")
    d = X.shape[1]
    k = d if n_components in (0, None) or n_components > d else int(n_components)
    mean = X.mean(axis=0)
    C = (X - mean).T @ (X - mean) / len(X)
    evals, evecs = np.linalg.eigh(C)
    P = evecs[:, ::-1][:, :k].T
    signs = np.sign(P[np.arange(k), np.argmax(np.abs(P), axis=1)])
    return mean, P * signs[:, None]


def _neighbour_adjacency(points_px: np.ndarray, p: int) -> sparse.csr_matrix:
    """(n, n) 0/1 matrix: row i marks the ``p`` spatially nearest other keypoints of i."""
    n = len(points_px)
    if n < 2:
        return sparse.csr_matrix((n, n))
    kk = min(p + 1, n)
    _, idx = cKDTree(points_px).query(points_px, k=kk)
    idx = idx[:, 1:].reshape(n, -1)
    rows = np.repeat(np.arange(n), idx.shape[1])
    return sparse.csr_matrix((np.ones(rows.size), (rows, idx.ravel())), shape=(n, n))


class RetrievalIndex:
    """Vote-based retrieval over the descriptors of a set of images (see module doc).

    Parameters
    ----------
    image_ids : sequence of int
        Database ids, one per feature set.
    features : sequence of Features
        Their features (whitened descriptors of one dimension).
    config : IndexConfig
    mean, projection : ndarray, optional
        A stored projection ((d,), (k, d)); fitted on the descriptors if not given.
    """

    def __init__(self, image_ids, features, config: IndexConfig = IndexConfig(),
                 mean: np.ndarray | None = None, projection: np.ndarray | None = None):
        self.config = config
        self.image_ids = np.asarray(list(image_ids), dtype=np.int64)
        features = list(features)
        if len(features) != len(self.image_ids) or len(features) == 0:
            raise DatabaseError(f"need one feature set per image, got {len(features)} for {len(self.image_ids)}")
        counts = np.array([len(f) for f in features])
        self._start = np.r_[0, np.cumsum(counts)[:-1]]
        self._owner = np.repeat(np.arange(len(features)), counts)
        D = np.concatenate([f.descriptors for f in features]).astype(np.float64)
        if mean is None or projection is None:
            mean, projection = fit_projection(D, config.n_components)
        self.mean, self.projection = np.asarray(mean, float).reshape(-1), np.asarray(projection, float)
        if self.projection.shape[1] != D.shape[1]:
            raise DatabaseError(f"index projection is for {self.projection.shape[1]}-D descriptors, "
                                f"the database holds {D.shape[1]}-D")
        self.tree = cKDTree(self._project(D))
        self._keypoints = [f.keypoints_px for f in features]
        self._adjacency: dict[int, sparse.csr_matrix] = {}
        self.n_descriptors = int(len(D))

    def _project(self, D: np.ndarray) -> np.ndarray:
        return (np.asarray(D, dtype=np.float64) - self.mean) @ self.projection.T

    def _db_adjacency(self, j: int) -> sparse.csr_matrix:
        if j not in self._adjacency:
            self._adjacency[j] = _neighbour_adjacency(self._keypoints[j], self.config.semi_local_neighbors)
        return self._adjacency[j]

    def retrieve(self, features: Features, n_results: int = 10, exclude_image_id: int | None = None
                 ) -> list[tuple[int, float]]:
        """The ``n_results`` best database images for a query: ``[(image_id, votes), ...]``.

        ``exclude_image_id`` leaves one database image out (a database image queried
        against its own database); its self-matches are skipped by looking one
        neighbour further.
        """
        cfg = self.config
        if len(features) == 0:
            return []
        k = cfg.n_neighbors + (1 if exclude_image_id is not None else 0)
        k = min(k, self.n_descriptors)
        _, idx = self.tree.query(self._project(features.descriptors), k=k, eps=cfg.eps)
        idx = idx.reshape(len(features), -1)
        n_img = len(self.image_ids)
        owner = self._owner[idx]
        excl = None
        if exclude_image_id is not None:
            hits = np.nonzero(self.image_ids == exclude_image_id)[0]
            excl = int(hits[0]) if len(hits) else None
        rows = np.repeat(np.arange(len(features)), idx.shape[1])
        flat_owner, flat_idx = owner.ravel(), idx.ravel()
        keep = flat_owner != excl if excl is not None else np.ones(flat_owner.size, bool)
        rows, flat_owner, flat_idx = rows[keep], flat_owner[keep], flat_idx[keep]
        codes = np.unique(rows * n_img + flat_owner)
        votes = np.bincount(codes % n_img, minlength=n_img).astype(np.float64)
        if cfg.semi_local:
            votes = self._semi_local_votes(features, votes, rows, flat_owner, flat_idx)
        order = np.lexsort((self.image_ids, -votes))
        order = [j for j in order if votes[j] > 0 and j != excl][:n_results]
        return [(int(self.image_ids[j]), float(votes[j])) for j in order]

    def _semi_local_votes(self, features: Features, raw: np.ndarray, rows: np.ndarray,
                          owner: np.ndarray, gidx: np.ndarray) -> np.ndarray:
        """Votes of the best images by raw votes, recounted with the semi-local constraint."""
        cfg = self.config
        A_q = _neighbour_adjacency(features.keypoints_px, cfg.semi_local_neighbors)
        out = np.zeros_like(raw)
        cand = np.argsort(-raw, kind="stable")[:cfg.semi_local_candidates]
        n_q = len(features)
        for j in cand:
            if raw[j] <= 0:
                continue
            sel = owner == j
            a, b = rows[sel], gidx[sel] - self._start[j]
            n_j = len(self._keypoints[j])
            M = sparse.csr_matrix((np.ones(a.size), (a, b)), shape=(n_q, n_j))
            M.data[:] = 1.0
            S = (A_q @ M @ self._db_adjacency(j).T).tocsr()
            support = np.asarray(S[a, b]).ravel()
            ok = support >= cfg.semi_local_min_support
            out[j] = len(np.unique(a[ok]))
        return out
