"""Retrieval of database images: an inverted file over a visual vocabulary (the default),
or the exact voting of whitened invariants through a kd-tree (databases of schema 1).

**Inverted file** (``IndexConfig.method = "vocabulary"``, :class:`InvertedIndex`). A
:class:`Vocabulary` of ``K`` visual words (k-means centroids of whitened invariants,
learnt once from synthetic images, :mod:`relaynav.database.make_vocabulary`, and copied
into each database) quantizes every descriptor to its ``query_words`` nearest words
(:meth:`Vocabulary.nearest_words`, shape (n, w), nearest first). A database image is
indexed by the set of the nearest words of its descriptors; each (query descriptor,
word) entry gives one vote to every database image holding that word (so up to ``w``
votes per image per query descriptor). Images are ranked by votes, ties by id. The votes
are one sparse product, ``P^T u`` with ``P`` the (K, N) 0/1 word-image matrix and ``u``
the query's word counts; counting at most one vote per query descriptor (as the kd-tree
voting below) needs a (descriptors x images) product instead, measured here 6x slower
at 3000 images (18.3 against 2.9 ms per query) for the same precision (precision@5 at
IoU > 0.5 on 150 queries of a 3000-view sweep: 0.988 with these votes, 0.989 with one
vote per descriptor).
The words of an image depend on that image alone, so the index is built incrementally
(each image's words are computed with its features, on whichever worker extracted them,
and stored with them) and it shards exactly: a shard holds the postings of some images,
scores them without any other image, and the merge of the shards' top lists is the top
list of the whole (:func:`merge_top`). A query costs the quantization (``K`` distances per
descriptor, independent of the database size) plus the postings of its words (about
``N * n_distinct``, the postings of the whole index, streamed once: linear in the
database size ``N`` with a constant of a few ns per posting, about 3 ms at 3000 images
of 640 distinct words; ``tools/bench_index.py`` prints it per size).

**kd-tree voting** (``method = "kdtree"``, :class:`RetrievalIndex`; every database built
with schema 1). Each descriptor of a query image looks up its ``n_neighbors`` nearest
database descriptors (Euclidean on whitened invariants = Mahalanobis) and gives one vote
to every database image owning one of them. Optionally (``semi_local``, Schmid & Mohr
1997, section 4) a vote ``(a, b)`` only counts if at least ``semi_local_min_support`` of
the ``semi_local_neighbors`` spatial neighbours of ``a`` in the query also vote for one of
the spatial neighbours of ``b`` in the same database image (angle and length-ratio tests
are left out). It re-ranks the ``semi_local_candidates`` best images by raw votes. The
tree (``scipy.spatial.cKDTree``) is built over the descriptors projected on their first
``n_components`` principal axes (measured here on 2.4e5 real descriptors: 2.0 ms per 5-NN
query in 24-D, 0.11 ms in 12-D). It holds every descriptor of the database and its query
cost grows with it (build retrieval stage ~ n^1.6), which is why it is no longer the
default.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from relaynav.blas import one_blas_thread
from relaynav.errors import DatabaseError, InputError
from relaynav.features import Features


#: ``IndexConfig.method`` values.
INDEX_METHODS = ("vocabulary", "kdtree")

#: Index settings added with schema 2, with the values every schema-1 build used.
LEGACY_INDEX_SETTINGS = {"method": "kdtree", "query_words": 2}


@dataclass(frozen=True)
class IndexConfig:
    """Parameters of the retrieval index (see the module doc).

    Attributes
    ----------
    method : {"vocabulary", "kdtree"}
        Inverted file over the vocabulary (:class:`InvertedIndex`, the default) or the
        kd-tree voting of schema-1 databases (:class:`RetrievalIndex`).
    query_words : int
        ``vocabulary``: nearest words of each query descriptor (multiple assignment).
    n_components : int
        ``kdtree``: principal components of the whitened descriptors kept in the tree (0: all).
    n_neighbors : int
        ``kdtree``: nearest database descriptors looked up per query descriptor.
    eps : float
        ``kdtree``: cKDTree approximation (0: exact).
    semi_local : bool
        ``kdtree``: filter votes by the semi-local constraint (see module doc).
    semi_local_neighbors : int
        Spatial neighbours ``p`` of a keypoint for the constraint.
    semi_local_min_support : int
        Votes among the neighbours needed to keep a vote.
    semi_local_candidates : int
        Images (best by raw votes) re-ranked with the constraint.
    """

    method: str = "vocabulary"
    query_words: int = 2
    n_components: int = 12
    n_neighbors: int = 5
    eps: float = 0.0
    semi_local: bool = False
    semi_local_neighbors: int = 8
    semi_local_min_support: int = 1
    semi_local_candidates: int = 30

    def __post_init__(self) -> None:
        if self.method not in INDEX_METHODS:
            raise InputError(f"IndexConfig.method must be one of {INDEX_METHODS}, got {self.method!r}")
        if self.query_words < 1:
            raise InputError(f"IndexConfig.query_words must be >= 1, got {self.query_words}")
        if self.n_components < 0 or self.n_neighbors < 1 or self.eps < 0:
            raise InputError(f"IndexConfig needs n_components >= 0, n_neighbors >= 1, eps >= 0; got "
                             f"{self.n_components}, {self.n_neighbors}, {self.eps}")
        if self.semi_local_neighbors < 1 or self.semi_local_min_support < 1 or self.semi_local_candidates < 1:
            raise InputError("semi-local parameters must be >= 1")


# ----------------------------------------------------------------------- vocabulary

#: The vocabulary shipped with the package (``python -m relaynav.database.make_vocabulary``).
DEFAULT_VOCABULARY_PATH = Path(__file__).with_name("default_vocabulary.npy")


@dataclass(frozen=True, eq=False)
class Vocabulary:
    """``K`` visual words: centroids of whitened invariant descriptors.

    Attributes
    ----------
    centroids : ndarray, shape (K, d), float32
        Word ``k`` is row ``k``.
    """

    centroids: np.ndarray

    def __post_init__(self) -> None:
        C = np.ascontiguousarray(self.centroids, dtype=np.float32)
        if C.ndim != 2 or len(C) < 2 or not np.all(np.isfinite(C)):
            raise InputError(f"a vocabulary needs (K >= 2, d) finite centroids, got shape {C.shape}")
        object.__setattr__(self, "centroids", C)
        object.__setattr__(self, "_sq_norms", (C.astype(np.float64) ** 2).sum(axis=1).astype(np.float32))
        object.__setattr__(self, "_CT", np.ascontiguousarray(C.T))

    @property
    def size(self) -> int:
        """Number of words K."""
        return int(self.centroids.shape[0])

    @property
    def dim(self) -> int:
        return int(self.centroids.shape[1])

    def nearest_words(self, descriptors: np.ndarray, n_words: int) -> np.ndarray:
        """The ``n_words`` nearest words of each descriptor, nearest first: (n, w) int64.

        Squared distances ``|c|^2 - 2 x.c`` (the ``|x|^2`` term does not change the
        order) in float32, BLAS in one thread (:func:`relaynav.blas.one_blas_thread`);
        the ``w`` nearest by repeated
        ``argmin``, whose ties go to the smaller word id: the result depends on the
        descriptors alone.
        """
        X = np.ascontiguousarray(descriptors, dtype=np.float32)
        if X.ndim != 2 or X.shape[1] != self.dim:
            raise InputError(f"expected (n, {self.dim}) descriptors for this vocabulary, got shape {X.shape}")
        w = int(min(max(1, n_words), self.size))
        n = len(X)
        out = np.empty((n, w), dtype=np.int64)
        if n == 0:
            return out
        D = np.empty((n, self.size), dtype=np.float32)
        with one_blas_thread():
            np.matmul(X * np.float32(-2.0), self._CT, out=D)
        D += self._sq_norms
        rows = np.arange(n)
        for k in range(w):
            out[:, k] = np.argmin(D, axis=1)
            D[rows, out[:, k]] = np.inf
        return out

    def to_array(self) -> np.ndarray:
        """The (K, d) centroids (what the database stores, ``arrays.vocabulary``)."""
        return self.centroids

    @classmethod
    def load(cls, path: str | Path = DEFAULT_VOCABULARY_PATH) -> "Vocabulary":
        """A vocabulary saved by ``numpy.save`` (no pickle: ``allow_pickle=False``)."""
        try:
            return cls(np.load(path, allow_pickle=False))
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read the vocabulary {path}: {exc}") from None


@lru_cache(maxsize=1)
def default_vocabulary() -> Vocabulary:
    """The package's vocabulary (learnt from synthetic images, see make_vocabulary)."""
    return Vocabulary.load(DEFAULT_VOCABULARY_PATH)


def merge_top(lists, n_results: int) -> list[tuple[int, float]]:
    """The ``n_results`` best of several ``[(image_id, votes), ...]`` lists (shards).

    Ranked by votes, ties by the smaller id (the order of one unsharded index).
    """
    allv = [t for lst in lists for t in lst]
    allv.sort(key=lambda t: (-t[1], t[0]))
    return allv[:n_results]


class InvertedIndex:
    """Inverted file over a vocabulary: votes of query words for database images.

    Parameters
    ----------
    vocabulary_size : int
        Number of words K.
    config : IndexConfig
        ``query_words`` is used when :meth:`retrieve` is given features.
    vocabulary : Vocabulary, optional
        Needed only to retrieve from :class:`Features` (else pass query words).

    Images are added with :meth:`add` (their nearest word per descriptor, (n,) or the
    (n, w) array of :meth:`Vocabulary.nearest_words`, of which column 0 is used); the
    posting matrix is (re)built on the next :meth:`retrieve`. An index over some of the
    images of a database is a shard (see the module doc).
    """

    def __init__(self, vocabulary_size: int, config: IndexConfig = IndexConfig(),
                 vocabulary: Vocabulary | None = None):
        self.vocabulary_size = int(vocabulary_size)
        self.config = config
        self.vocabulary = vocabulary
        self._ids: list[int] = []
        self._words: list[np.ndarray] = []
        self._matrix: sparse.csr_matrix | None = None
        self._image_ids = np.zeros(0, np.int64)

    def __len__(self) -> int:
        return len(self._ids)

    @property
    def image_ids(self) -> np.ndarray:
        return np.asarray(self._ids, dtype=np.int64)

    def add(self, image_id: int, words: np.ndarray) -> None:
        """Index one image by the words of its descriptors ((n,) or (n, w): column 0)."""
        w = np.asarray(words)
        w = w[:, 0] if w.ndim == 2 else w.reshape(-1)
        if len(w) and (w.min() < 0 or w.max() >= self.vocabulary_size):
            raise DatabaseError(f"image {image_id}: word ids outside [0, {self.vocabulary_size})")
        self._ids.append(int(image_id))
        self._words.append(np.unique(w.astype(np.int64)))
        self._matrix = None

    def add_many(self, image_ids, words_list) -> None:
        """:meth:`add` for many images at once (one sort of all their words instead of one
        ``np.unique`` per image)."""
        ids = [int(i) for i in image_ids]
        cols = [np.asarray(w) for w in words_list]
        cols = [w[:, 0] if w.ndim == 2 else w.reshape(-1) for w in cols]
        if len(cols) != len(ids):
            raise DatabaseError(f"add_many: {len(ids)} image ids for {len(cols)} word arrays")
        if not ids:
            return
        counts = np.array([len(w) for w in cols], dtype=np.int64)
        flat = np.concatenate(cols).astype(np.int64) if counts.sum() else np.zeros(0, np.int64)
        if len(flat) and (flat.min() < 0 or flat.max() >= self.vocabulary_size):
            bad = np.repeat(np.arange(len(ids)), counts)[(flat < 0) | (flat >= self.vocabulary_size)][0]
            raise DatabaseError(f"image {ids[bad]}: word ids outside [0, {self.vocabulary_size})")
        # (image position, word) codes sorted once and deduplicated: each image's sorted
        # unique words (an explicit sort: numpy's hash-based unique was 100x slower here)
        codes = np.repeat(np.arange(len(ids), dtype=np.int64), counts) * self.vocabulary_size + flat
        codes.sort()
        codes = codes[np.r_[True, codes[1:] != codes[:-1]]] if len(codes) else codes
        pos, words = np.divmod(codes, self.vocabulary_size)
        bounds = np.searchsorted(pos, np.arange(len(ids) + 1))
        out = [words[bounds[j]:bounds[j + 1]] for j in range(len(ids))]
        self._ids.extend(ids)
        self._words.extend(out)
        self._matrix = None

    def _postings(self) -> sparse.csr_matrix:
        """(N, K) 0/1 CSR: row j marks the words of image j (index position); its
        transpose is the inverted file."""
        if self._matrix is None:
            counts = np.array([len(w) for w in self._words], dtype=np.int64)
            indptr = np.r_[0, np.cumsum(counts)]
            indices = np.concatenate(self._words) if self._words else np.zeros(0, np.int64)
            self._matrix = sparse.csr_matrix((np.ones(indices.size, np.float32), indices, indptr),
                                             shape=(len(self._words), self.vocabulary_size))
            self._image_ids = np.asarray(self._ids, dtype=np.int64)
        return self._matrix

    def votes(self, query_words: np.ndarray) -> np.ndarray:
        """(N,) votes of a query given as (m, w) word ids, in :attr:`image_ids` order:
        for each image, the number of (descriptor, word) entries of the query whose word
        it holds."""
        q = np.asarray(query_words, dtype=np.int64).reshape(-1)
        P = self._postings()
        if len(q) == 0 or P.shape[0] == 0:
            return np.zeros(P.shape[0])
        u = np.bincount(q, minlength=self.vocabulary_size).astype(np.float32)
        return (P @ u).astype(np.float64)

    def retrieve(self, query, n_results: int = 10, exclude_image_id: int | None = None
                 ) -> list[tuple[int, float]]:
        """The ``n_results`` best images for a query: ``[(image_id, votes), ...]``.

        ``query``: :class:`Features` (quantized with the index's vocabulary and
        ``config.query_words``) or (m, w) word ids. ``exclude_image_id`` leaves one
        database image out (a database image queried against its own database).
        """
        if isinstance(query, Features):
            if self.vocabulary is None:
                raise DatabaseError("this inverted index has no vocabulary: pass query words, not features")
            if len(query) == 0:
                return []
            query = self.vocabulary.nearest_words(query.descriptors, self.config.query_words)
        v = self.votes(query)
        ids = self._image_ids
        if exclude_image_id is not None:
            v = np.where(ids == int(exclude_image_id), 0.0, v)
        if not len(v):
            return []
        k = min(int(n_results), len(v))
        cand = np.argpartition(-v, k - 1)[:k] if k < len(v) else np.arange(len(v))
        # widen to every image tied with the k-th, so that ties go to the smaller id
        kth = np.min(v[cand])
        cand = np.nonzero(v >= kth)[0]
        order = cand[np.lexsort((ids[cand], -v[cand]))]
        return [(int(ids[j]), float(v[j])) for j in order[:k] if v[j] > 0]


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
