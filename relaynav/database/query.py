"""Opening an image database and querying it for a relay chain.

:meth:`ImageDatabase.query` (the on-line step of the paper's section 7.1):

1. extract the start's and the goal's features with the database's own feature config
   and whitening;
2. retrieve each one's ``n_candidates`` best database images by votes (the inverted
   file, :class:`~relaynav.database.index.InvertedIndex`) and VERIFY them in rank order
   (:func:`relaynav.features.match_features`: at least ``min_inliers`` homography
   inliers; the retrieval score alone decides nothing) until ``n_neighbors`` verify for
   each; more are verified only if the verified ones of the start and of the goal lie
   in different components of the graph;
3. link the start and the goal to their verified neighbours with the same weight
   ``1 / n_inliers`` as the graph's edges and run Dijkstra (``scipy.sparse.csgraph``,
   over the stored edges plus these links) from start to goal;
4. assemble the links' inlier points (reading the keypoints of the relay images only)
   and compose the chain (:func:`~relaynav.database.chain.compose_relay_chain`).

The ground-truth poses stored with rendered images are never read here.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import networkx as nx
import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from relaynav.database.build import BuildConfig
from relaynav.database.chain import RelayChain, compose_relay_chain
from relaynav.database.index import InvertedIndex, RetrievalIndex, Vocabulary
from relaynav.database.store import DatabaseStore, ImageRecord
from relaynav.errors import DatabaseError, DegenerateGeometryError, InputError
from relaynav.features import Features, PairMatch, extract_features, match_features
from relaynav.geometry.camera import check_intrinsics, intrinsics_from_fov

_START, _GOAL = "start", "goal"


def read_image(image, name: str = "image") -> np.ndarray:
    """An image array as is, or a PNG/JPEG path read as BGR uint8."""
    if isinstance(image, (str, Path)):
        arr = cv2.imread(str(image), cv2.IMREAD_COLOR)
        if arr is None:
            raise InputError(f"cannot read {name} {image} (missing, or not a PNG/JPEG image)")
        return arr
    return np.asarray(image)


class ImageDatabase:
    """A built image database, opened read-only (use :meth:`open`, a context manager).

    Opening reads the settings, the cameras, the image rows and the graph edges; the
    retrieval index is loaded on first use (:attr:`index`: the inverted file's words, not
    the descriptors) and a database image's features only when a query verifies against
    it or a chain passes through it (:meth:`features`, cached).

    Attributes
    ----------
    db_dir : Path
    config : BuildConfig
        The build's settings (feature, match, index configs, top_k).
    images : dict of int -> ImageRecord
    cameras : dict of int -> ndarray (3, 3)
    vocabulary : Vocabulary or None
        The database's copy of the vocabulary (None for a kd-tree database, schema 1).
    """

    def __init__(self, store: DatabaseStore):
        self._store = store
        self.db_dir = store.db_dir
        state = store.get_meta("build_state")
        if state != "complete":
            raise DatabaseError(f"{self.db_dir}: the build is incomplete (state {state!r}); "
                                "finish it with `relaynav build-db ... --resume`")
        settings = store.settings()
        self.settings = settings
        self.config = BuildConfig.from_settings(settings.get("build", {}))
        self.whitening = store.read_whitening()
        self.cameras = store.read_cameras()
        self.images: dict[int, ImageRecord] = {r.image_id: r for r in store.read_images()}
        if not self.images:
            raise DatabaseError(f"{self.db_dir}: the database holds no images")
        self.vocabulary = None
        if self.config.index.method == "vocabulary":
            self.vocabulary = Vocabulary(store.read_array("vocabulary"))
        self._ids = np.array(sorted(self.images), dtype=np.int64)
        self._pos = {int(i): k for k, i in enumerate(self._ids)}
        self._features: dict[int, Features] = {}
        self._keypoints: dict[int, np.ndarray] = {}
        self._index = None
        self._graph = None
        self._lock = threading.RLock()  # the store's connection, shared by the query's threads
        self._pool: ThreadPoolExecutor | None = None
        edges = store.read_graph_edges()
        self._edges = edges
        n = len(self._ids)
        if edges:
            a = np.array([self._pos[e[0]] for e in edges], dtype=np.int64)
            b = np.array([self._pos[e[1]] for e in edges], dtype=np.int64)
        else:
            a = b = np.zeros(0, np.int64)
        self._edge_a, self._edge_b = a, b
        self._edge_n = np.array([e[2] for e in edges], dtype=np.int64)
        self._edge_w = np.array([e[3] for e in edges], dtype=np.float64)
        adj = sparse.csr_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
        self._n_components, self._component = csgraph.connected_components(adj, directed=False)

    @classmethod
    def open(cls, path: str | Path) -> "ImageDatabase":
        """Open the database directory ``path`` (raises :class:`DatabaseError` if missing,
        incomplete, corrupt or of a newer schema)."""
        store = DatabaseStore(path)
        try:
            return cls(store)
        except BaseException:
            store.close()
            raise

    def calibrated_K(self):
        """(3, 3) K self-calibrated by ``relaynav db calibrate``, or None."""
        from relaynav.database.calibrate import read_calibrated_K

        cal = read_calibrated_K(self.db_dir)
        return None if cal is None else cal.K

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        self._store.close()

    def _executor(self) -> ThreadPoolExecutor:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="relaynav-query")
        return self._pool

    def __enter__(self) -> "ImageDatabase":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------- access

    @property
    def n_images(self) -> int:
        return len(self.images)

    @property
    def index(self):
        """The retrieval index, loaded on first use: an :class:`InvertedIndex` over the
        stored words, or (kd-tree databases) a :class:`RetrievalIndex` over every
        descriptor."""
        with self._lock:
            return self._load_index()

    def _load_index(self):
        if self._index is None:
            cfg = self.config.index
            if cfg.method == "vocabulary":
                index = InvertedIndex(self.vocabulary.size, cfg, self.vocabulary)
                for iid, words in self._store.iter_words():
                    index.add(iid, words)
                if len(index) != self.n_images:
                    raise DatabaseError(f"{self.db_dir}: image_words holds {len(index)} images of {self.n_images}")
            else:
                ids = [int(i) for i in self._ids]
                index = RetrievalIndex(ids, [self.features(i) for i in ids], cfg,
                                       mean=self._store.read_array("index_mean").reshape(-1),
                                       projection=self._store.read_array("index_projection"))
            self._index = index
        return self._index

    @property
    def graph(self) -> nx.Graph:
        """networkx.Graph of the database: nodes image ids, edges the graph edges with
        ``n_inliers`` and ``weight`` = ``1 / n_inliers`` (built on first use)."""
        if self._graph is None:
            g = nx.Graph()
            g.add_nodes_from(int(i) for i in self._ids)
            for a, b, n, w in self._edges:
                g.add_edge(a, b, n_inliers=n, weight=w)
            self._graph = g
        return self._graph

    def image_path(self, image_id: int) -> Path:
        """Absolute path of a database image's PNG."""
        return (self.db_dir / self.images[image_id].name).resolve()

    def features(self, image_id: int) -> Features:
        """Features of a database image (read on first use, then cached)."""
        f = self._features.get(image_id)
        if f is None:
            if image_id not in self.images:
                raise DatabaseError(f"{self.db_dir}: no image with id {image_id}")
            with self._lock:
                f = self._features[image_id] = self._store.read_features(image_id)
        return f

    def keypoints_px(self, image_id: int) -> np.ndarray:
        """(n, 2) keypoints of a database image (without reading its descriptors)."""
        if image_id in self._features:
            return self._features[image_id].keypoints_px
        kp = self._keypoints.get(image_id)
        if kp is None:
            with self._lock:
                kp = self._keypoints[image_id] = self._store.read_keypoints(image_id)
        return kp

    def extract(self, image) -> Features:
        """Features of a query image (BGR array or path) with the database's settings."""
        return extract_features(read_image(image), self.config.feature, self.whitening)

    def default_K(self, image_size: tuple[int, int]) -> np.ndarray:
        """K of the database camera with this ``(width, height)``; else a 60 degree vfov guess."""
        for cid in sorted(self.cameras):
            rec = next(r for r in self.images.values() if r.camera_id == cid)
            if (rec.width, rec.height) == tuple(image_size):
                return self.cameras[cid]
        return intrinsics_from_fov(image_size[0], image_size[1], 60.0)

    def component_of(self, image_id: int) -> int:
        """Label of the graph component holding a database image."""
        return int(self._component[self._pos[int(image_id)]])

    def component_size(self, label: int) -> int:
        return int(np.count_nonzero(self._component == label))

    # ---------------------------------------------------------------- queries

    def _verify(self, features: Features, image_id: int) -> PairMatch | None:
        """Query -> database image match, or None if it does not verify."""
        try:
            return match_features(features, self.features(image_id), self.config.match)
        except DegenerateGeometryError:
            return None

    def localize(self, features: Features, n_candidates: int = 10, n_verified: int | None = None
                 ) -> list[tuple[int, PairMatch]]:
        """Verified database neighbours of a query: ``[(image_id, PairMatch query->db)]``,
        most inliers first: the ``n_candidates`` best retrieved images, matched in rank
        order until ``n_verified`` of them verify (None: all of them)."""
        out = _Neighbours(self, features, n_candidates)
        out.verify(n_verified)
        return sorted(out.verified, key=lambda t: (-t[1].n_inliers, t[0]))

    def query(self, start_image, goal_image, n_candidates: int = 10, K: np.ndarray | None = None,
              allow_direct: bool = False, hop_cost: float = 0.0, n_neighbors: int | None = 3,
              exclude_ids=()) -> RelayChain:
        """The shortest relay chain from ``start_image`` to ``goal_image`` (see module doc).

        Parameters
        ----------
        start_image, goal_image : ndarray (H, W[, 3]) BGR/gray, path, or Features
            Query images (not in the database).
        n_candidates : int
            Retrieved images, for each of start and goal, that may be verified.
        K : ndarray (3, 3), optional
            Intrinsics of the query camera; default :meth:`default_K` of the start's size.
        allow_direct : bool
            Also link start and goal directly if they match (a chain without relays).
        hop_cost : float
            Added to every link's weight ``1 / n_inliers`` in the search (0: the paper's
            weighting; > 0 trades inliers for fewer relays).
        n_neighbors : int or None
            The candidates are verified in retrieval order until this many verify for
            each of start and goal (the links the search may use); more are verified
            only if those are not in a common component of the graph. None: verify all
            ``n_candidates`` (the exhaustive query).
        exclude_ids : iterable of int
            Database images the chain must not go through (e.g. one whose link broke the
            chain check: the query then routes around it).

        Raises
        ------
        DatabaseError
            No database image verifies against the start (or the goal); start and goal
            neighbours in different components of the graph.
        """
        if n_neighbors is not None and n_neighbors < 1:
            raise InputError(f"n_neighbors must be >= 1 or None, got {n_neighbors}")
        if K is not None:
            K = check_intrinsics(K)
        self.index  # loaded here, not by both threads below

        def prepare(image):  # features, retrieval and first verifications of one end
            f = image if isinstance(image, Features) else self.extract(image)
            found = _Neighbours(self, f, n_candidates)
            found.verify(n_neighbors)
            return f, found

        # the start's and the goal's are independent: one in a second thread
        goal_future = self._executor().submit(prepare, goal_image)
        try:
            f_start, nb_start = prepare(start_image)
        finally:
            f_goal, nb_goal = goal_future.result()
        K = self.default_K(f_start.image_size) if K is None else K
        nb = {_START: nb_start, _GOAL: nb_goal}
        for name, f in ((_START, f_start), (_GOAL, f_goal)):
            if not nb[name].verified:
                raise DatabaseError(
                    f"no database image matches the {name} image: none of its {n_candidates} best retrieved "
                    f"images (of {self.n_images}) has >= {self.config.min_inliers} verified inliers "
                    f"({len(f)} keypoints in the {name} image)")

        def components(name):
            return {self.component_of(i) for i, _ in nb[name].verified}

        if not components(_START) & components(_GOAL) and not allow_direct:
            nb[_START].verify(None)
            nb[_GOAL].verify(None)
            cs, cg = components(_START), components(_GOAL)
            if not cs & cg:
                raise DatabaseError(
                    f"start and goal are in different components of the image graph ({self._n_components} "
                    f"components): the start's neighbours {[i for i, _ in nb[_START].verified]} lie in "
                    f"component(s) of size {sorted(self.component_size(c) for c in cs)}, the goal's "
                    f"{[i for i, _ in nb[_GOAL].verified]} in component(s) of size "
                    f"{sorted(self.component_size(c) for c in cg)}")
        start_nb, goal_nb = nb[_START].verified, nb[_GOAL].verified
        direct = None
        if allow_direct:
            try:
                direct = match_features(f_start, f_goal, self.config.match)
            except DegenerateGeometryError:
                pass
        exclude = {int(i) for i in exclude_ids}
        if exclude:
            start_nb = [(i, m) for i, m in start_nb if i not in exclude]
            goal_nb = [(i, m) for i, m in goal_nb if i not in exclude]
            if not start_nb or not goal_nb:
                raise DatabaseError(f"no chain avoids the images {sorted(exclude)}: the "
                                    f"{'start' if not start_nb else 'goal'} has no other verified neighbour")
        path, cost = self._shortest_path(start_nb, goal_nb, direct, hop_cost, exclude)
        start_m, goal_m = dict(start_nb), dict(goal_nb)
        x_prev, x_next = [], []
        for a, b in zip(path[:-1], path[1:]):
            if a == _START and b == _GOAL:
                xp, xn = direct.x_a_px, direct.x_b_px
            elif a == _START:
                xp, xn = start_m[b].x_a_px, start_m[b].x_b_px
            elif b == _GOAL:
                xp, xn = goal_m[a].x_b_px, goal_m[a].x_a_px
            else:
                geo = self._store.read_two_view_geometry(a, b)
                xp = self.keypoints_px(a)[geo.inlier_pairs[:, 0]]
                xn = self.keypoints_px(b)[geo.inlier_pairs[:, 1]]
            x_prev.append(np.array(xp, dtype=float))
            x_next.append(np.array(xn, dtype=float))
        comp = compose_relay_chain(x_prev, x_next, K)
        ids = tuple(None if p in (_START, _GOAL) else int(p) for p in path)
        paths = tuple(None if i is None else str(self.image_path(i)) for i in ids)
        return RelayChain(
            image_ids=ids, image_paths=paths, x_prev_px=tuple(x_prev), x_next_px=tuple(x_next),
            n_inliers=tuple(len(x) for x in x_prev), K=np.array(K), path_cost=cost,
            start_neighbors=tuple((i, m.n_inliers) for i, m in sorted(start_nb, key=lambda t: (-t[1].n_inliers, t[0]))),
            goal_neighbors=tuple((i, m.n_inliers) for i, m in sorted(goal_nb, key=lambda t: (-t[1].n_inliers, t[0]))),
            **comp)

    def _shortest_path(self, start_nb, goal_nb, direct, hop_cost: float, exclude=frozenset()) -> tuple[list, float]:
        """Dijkstra (scipy) from the start to the goal over the graph plus the query links.

        Nodes 0..N-1 are the database images (in id order), N the start, N+1 the goal;
        a link costs ``1 / n_inliers + hop_cost``. Returns the path as ``[_START, id...,
        _GOAL]`` and its cost.
        """
        n = len(self._ids)
        s_node, g_node = n, n + 1
        keep = np.ones(len(self._edge_n), dtype=bool)
        if exclude:
            bad = np.array([self._pos[i] for i in exclude if i in self._pos], dtype=np.int64)
            keep = ~(np.isin(self._edge_a, bad) | np.isin(self._edge_b, bad))
        ea, eb = self._edge_a[keep], self._edge_b[keep]
        rows = [ea, eb]
        cols = [eb, ea]
        w = 1.0 / self._edge_n[keep] + hop_cost
        wts = [w, w]
        sp = np.array([self._pos[i] for i, _ in start_nb], dtype=np.int64)
        gp = np.array([self._pos[i] for i, _ in goal_nb], dtype=np.int64)
        rows += [np.full(len(sp), s_node), gp]
        cols += [sp, np.full(len(gp), g_node)]
        wts += [np.array([1.0 / m.n_inliers for _, m in start_nb]) + hop_cost,
                np.array([1.0 / m.n_inliers for _, m in goal_nb]) + hop_cost]
        if direct is not None:
            rows.append(np.array([s_node]))
            cols.append(np.array([g_node]))
            wts.append(np.array([1.0 / direct.n_inliers + hop_cost]))
        M = sparse.csr_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))),
                              shape=(n + 2, n + 2))
        dist, pred = csgraph.dijkstra(M, directed=True, indices=s_node, return_predecessors=True)
        if not np.isfinite(dist[g_node]):
            raise DatabaseError("start and goal are not connected in the image graph")
        path, k = [], g_node
        while k != s_node:
            path.append(_GOAL if k == g_node else int(self._ids[k]))
            k = int(pred[k])
        path.append(_START)
        return path[::-1], float(dist[g_node])


class _Neighbours:
    """The retrieved candidates of one query image, verified lazily in rank order."""

    def __init__(self, db: ImageDatabase, features: Features, n_candidates: int):
        self._db, self._features = db, features
        self.candidates = [iid for iid, _ in db.index.retrieve(features, n_candidates)]
        self._next = 0
        self.verified: list[tuple[int, PairMatch]] = []

    def verify(self, n_verified: int | None) -> None:
        """Verify further candidates until ``n_verified`` are verified (None: all)."""
        while self._next < len(self.candidates) and (n_verified is None or len(self.verified) < n_verified):
            iid = self.candidates[self._next]
            self._next += 1
            m = self._db._verify(self._features, iid)
            if m is not None:
                self.verified.append((iid, m))
