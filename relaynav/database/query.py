"""Opening an image database and querying it for a relay chain.

:meth:`ImageDatabase.query` (the on-line step of the paper's section 7.1):

0. the database is localized once per intrinsics ``K`` (:meth:`ImageDatabase.localization`:
   every image's pose in a reference view's frame, every graph edge's chain check; stored,
   :mod:`relaynav.database.localization`), on the first query that needs it;
1. extract the start's and the goal's features with the database's own feature config
   and whitening;
2. retrieve each one's ``n_candidates`` best database images by votes (the inverted
   file, :class:`~relaynav.database.index.InvertedIndex`) and VERIFY them in rank order
   (:func:`relaynav.features.match_features`: at least ``min_inliers`` homography
   inliers; the retrieval score alone decides nothing), each verified one localizing the
   query image through its stored pose (the link's chain check against it), until
   ``n_neighbors`` pass for each end; more are verified only if the start's and the
   goal's lie in different components;
3. start = goal (the same array, or two images whose poses coincide and whose own
   collineation is the identity within :data:`SAME_VIEW_PX`): a chain of no link; an end
   that shows the same view as its neighbour IS that database image (no link to itself);
4. Dijkstra (``scipy.sparse.csgraph``) from start to goal over the graph edges that pass
   the stored chain check, plus the query's links, each costing ``hop_cost + 1 /
   n_inliers`` (:func:`~relaynav.database.localization.link_costs`: the composed error of
   a chain grows with each link, so a direct link with ample inliers beats several);
5. assemble the links' inlier points (reading the keypoints of the relay images only);
   the relay poses are the stored ones, the ends' through their links, and each link is
   checked against them (:func:`~relaynav.database.chain.chain_from_poses`). A refusal
   (:class:`DatabaseError`) only when no consistent chain exists.

The ground-truth poses stored with rendered images are never read here.
"""

from __future__ import annotations

import dataclasses
import logging
import sqlite3
import threading
from dataclasses import dataclass
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import networkx as nx
import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from relaynav.blas import one_blas_thread
from relaynav.database.build import BuildConfig
from relaynav.database.chain import RelayChain, chain_from_poses
from relaynav.database.localization import (DEFAULT_LINK_COST, DatabaseLocalization, ImagePose,
                                            NoConsistentChainError, check_link,
                                            link_costs, localize_database, plane_in_front, pose_through,
                                            rebuilt_collineation)
from relaynav.database.index import InvertedIndex, RetrievalIndex, Vocabulary
from relaynav.database.store import DatabaseStore, ImageRecord
from relaynav.errors import DatabaseError, DegenerateGeometryError, InputError
from relaynav.features import Features, PairMatch, extract_features, match_features
from relaynav.geometry.camera import check_intrinsics, intrinsics_from_fov
from relaynav.geometry.homography import transfer_error_px

log = logging.getLogger(__name__)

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
                                f"finish it with `relaynav build-db --out {self.db_dir} --resume`")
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
        self._localizations = None  # read on the first query
        self._usable: dict = {}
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
                stored = list(self._store.iter_words())
                index.add_many([i for i, _ in stored], [w for _, w in stored])
                del stored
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

    def localization(self, K: np.ndarray) -> DatabaseLocalization:
        """The database localized with ``K`` (module doc): the stored one, or computed once
        (:func:`~relaynav.database.localization.localize_database`) and stored, on first use
        (a schema-2 database gets the schema-3 tables then; a read-only one keeps it in
        memory for this process)."""
        K = check_intrinsics(K)
        with self._lock:
            if self._localizations is None:
                self._localizations = self._store.read_localizations()
            for loc in self._localizations:
                if loc.matches_K(K):
                    return loc
            loc = localize_database(self._store, K)
            try:
                lid = self._store.write_localization(loc)
                loc = dataclasses.replace(loc, localization_id=lid)
            except (DatabaseError, sqlite3.DatabaseError) as exc:
                # e.g. a read-only copy: the localization is used, not stored
                log.warning("%s: localization not stored (%s); it is kept for this process only", self.db_dir, exc)
            self._localizations.append(loc)
            return loc

    def _end_link(self, loc: DatabaseLocalization, K, image_id: int, m: PairMatch, image_size) -> _EndLink | None:
        """The query image localized through one verified database neighbour, if that link
        passes the chain check against the neighbour's stored pose (None otherwise)."""
        via = loc.poses.get(int(image_id))
        if via is None:
            return None
        try:
            pose = pose_through(K, via, m.x_a_px, m.x_b_px)
        except (DegenerateGeometryError, np.linalg.LinAlgError):
            return None
        err_max, err_rms = check_link(K, pose, via, m.x_a_px, m.x_b_px)
        ok = err_rms <= loc.bound_px and plane_in_front(pose)
        return _EndLink(int(image_id), m, pose, err_max, err_rms, bool(ok),
                        _same_view(m.H_b_a, image_size))

    def query(self, start_image, goal_image, n_candidates: int = 10, K: np.ndarray | None = None,
              allow_direct: bool = False, hop_cost: float = DEFAULT_LINK_COST, n_neighbors: int | None = 1,
              exclude_ids=()) -> RelayChain:
        """The relay chain of least composed error from ``start_image`` to ``goal_image``
        (see module doc).

        Parameters
        ----------
        start_image, goal_image : ndarray (H, W[, 3]) BGR/gray, path, or Features
            Query images (database images too: one that shows the same view as a database
            image is that image).
        n_candidates : int
            Retrieved images, for each of start and goal, that may be verified.
        K : ndarray (3, 3), optional
            Intrinsics of the query camera; default :meth:`default_K` of the start's size.
            The database is localized with it once (:meth:`localization`).
        allow_direct : bool
            Also link start and goal directly if they match (a chain without relays).
        hop_cost : float
            The per-link constant of the link cost ``hop_cost + 1 / n_inliers`` (default
            :data:`~relaynav.database.localization.DEFAULT_LINK_COST`; 0 is the paper's
            ``1 / n`` alone, under which three strong links cost less than one good one).
        n_neighbors : int or None
            The candidates are verified in retrieval order until this many verify AND pass
            the chain check for each of start and goal; more are verified only if those
            are not in a common component. None: verify all ``n_candidates``.
        exclude_ids : iterable of int
            Database images the chain must not go through (e.g. one whose link broke the
            chain check: the query then routes around it).

        Returns a chain of 0 links (``same_view``) when start and goal show the same view.

        Raises
        ------
        DatabaseError
            No database image verifies against the start (or the goal); none of those that
            do passes the chain check; start and goal in different components; no chain of
            consistent links joins them.
        """
        if n_neighbors is not None and n_neighbors < 1:
            raise InputError(f"n_neighbors must be >= 1 or None, got {n_neighbors}")
        # BLAS in the calling threads: OpenBLAS's own threads made a small SVD (the DLT of a
        # link, 1600 x 9) 70x slower on this loaded 2-core machine (relaynav.blas)
        with one_blas_thread():
            return self._query(start_image, goal_image, n_candidates, K, allow_direct, hop_cost, n_neighbors,
                               exclude_ids)

    def _query(self, start_image, goal_image, n_candidates, K, allow_direct, hop_cost, n_neighbors,
               exclude_ids) -> RelayChain:
        start_image = start_image if isinstance(start_image, Features) else read_image(start_image, "start image")
        goal_image = goal_image if isinstance(goal_image, Features) else read_image(goal_image, "goal image")
        size = _image_size(start_image)
        K = self.default_K(size) if K is None else check_intrinsics(K)
        if _identical(start_image, goal_image):
            return _same_view_chain(K, "the start and goal images are identical")
        loc = self.localization(K)
        self.index  # loaded here, not by both threads below
        exclude = frozenset(int(i) for i in exclude_ids)

        def prepare(image):  # features, retrieval and the first localized neighbours of one end
            f = image if isinstance(image, Features) else self.extract(image)
            found = _Neighbours(self, f, n_candidates, lambda i, m: self._end_link(loc, K, i, m, f.image_size),
                                exclude)
            found.verify(n_neighbors)
            return f, found

        # the start's and the goal's are independent: one in a second thread
        goal_future = self._executor().submit(prepare, goal_image)
        try:
            f_start, nb_start = prepare(start_image)
        finally:
            f_goal, nb_goal = goal_future.result()
        nb = {_START: nb_start, _GOAL: nb_goal}
        for name, f in ((_START, f_start), (_GOAL, f_goal)):
            if not nb[name].verified:
                raise DatabaseError(
                    f"no database image matches the {name} image: none of its {n_candidates} best retrieved "
                    f"images (of {self.n_images}) has >= {self.config.min_inliers} verified inliers "
                    f"({len(f)} keypoints in the {name} image)")

        def refs(name):
            return {e.pose.reference_id for e in nb[name].accepted}

        if not (refs(_START) & refs(_GOAL)):
            nb[_START].verify(None)
            nb[_GOAL].verify(None)
        for name in (_START, _GOAL):
            if not nb[name].accepted:
                tried = ", ".join(f"{e.image_id}: rms {e.error_rms_px:.3g} px" for e in nb[name].links if e is not None)
                raise NoConsistentChainError(
                    f"no consistent chain: the {name} image matches database images "
                    f"{[i for i, _ in nb[name].verified]}, but no link to them passes the chain check against "
                    f"their stored poses (bound {loc.bound_px:g} px; {tried or 'none of them is localized'}"
                    f"{'; excluded ' + str(sorted(exclude)) if exclude else ''})")
        if not (refs(_START) & refs(_GOAL)):
            cs = {self.component_of(e.image_id) for e in nb[_START].accepted}
            cg = {self.component_of(e.image_id) for e in nb[_GOAL].accepted}
            if cs & cg:
                raise NoConsistentChainError(
                    f"no consistent chain: the start's neighbours {[e.image_id for e in nb[_START].accepted]} and "
                    f"the goal's {[e.image_id for e in nb[_GOAL].accepted]} are in one component of the image graph, "
                    f"but the chain check splits it (localized relative to reference image(s) "
                    f"{sorted(refs(_START))} and {sorted(refs(_GOAL))}; {loc.summary()})")
            raise DatabaseError(
                f"start and goal are in different components of the image graph ({self._n_components} "
                f"components): the start's neighbours {[e.image_id for e in nb[_START].accepted]} lie in "
                f"component(s) of size {sorted(self.component_size(c) for c in cs)}, the goal's "
                f"{[e.image_id for e in nb[_GOAL].accepted]} in component(s) of size "
                f"{sorted(self.component_size(c) for c in cg)}")
        start_links, goal_links = nb[_START].accepted, nb[_GOAL].accepted
        # start = goal: their poses coincide, confirmed by their own match
        same = _same_pose_view(K, start_links[0].pose, goal_links[0].pose, f_start.image_size)
        direct = None
        if same or allow_direct:
            try:
                direct = match_features(f_start, f_goal, self.config.match)
            except DegenerateGeometryError:
                direct = None
            if same and direct is not None and _same_view(direct.H_b_a, f_start.image_size):
                return _same_view_chain(K, f"the start and goal images show the same view ({direct.n_inliers} "
                                           "matches, their collineation the identity within "
                                           f"{SAME_VIEW_PX} px)", direct)
        direct_link = None
        if direct is not None and allow_direct:
            ps = start_links[0].pose
            gp = next((e.pose for e in goal_links if e.pose.reference_id == ps.reference_id), None)
            if gp is not None and check_link(K, ps, gp, direct.x_a_px, direct.x_b_px)[1] <= loc.bound_px:
                direct_link = direct
        path, cost, s_end, g_end = self._shortest_path(loc, start_links, goal_links, direct_link, hop_cost, exclude)
        return self._assemble(loc, K, path, cost, s_end, g_end, direct_link, start_links, goal_links)

    def _shortest_path(self, loc, start_links, goal_links, direct, hop_cost: float, exclude=frozenset()):
        """Dijkstra (scipy) from the start to the goal over the consistent graph edges plus
        the query's links (cost ``hop_cost + 1 / n_inliers``; 0 for an end that shows the
        same view as its neighbour: it IS that image).

        Nodes 0..N-1 are the database images (in id order), N the start, N+1 the goal.
        Returns ``([_START, id..., _GOAL], cost, start link, goal link)``.
        """
        n = len(self._ids)
        s_node, g_node = n, n + 1
        usable = self._consistent_edges(loc)
        if exclude:
            bad = np.array([self._pos[i] for i in exclude if i in self._pos], dtype=np.int64)
            usable &= ~(np.isin(self._edge_a, bad) | np.isin(self._edge_b, bad))
        ea, eb = self._edge_a[usable], self._edge_b[usable]
        w = link_costs(self._edge_n[usable], hop_cost)
        rows, cols, wts = [ea, eb], [eb, ea], [w, w]
        tiny = 1e-12  # a zero would be no edge for scipy's sparse graphs

        def end_cost(e):
            return tiny if e.same_view else float(link_costs([e.match.n_inliers], hop_cost)[0])

        rows += [np.full(len(start_links), s_node), np.array([self._pos[e.image_id] for e in goal_links])]
        cols += [np.array([self._pos[e.image_id] for e in start_links]), np.full(len(goal_links), g_node)]
        wts += [np.array([end_cost(e) for e in start_links]), np.array([end_cost(e) for e in goal_links])]
        if direct is not None:
            rows.append(np.array([s_node]))
            cols.append(np.array([g_node]))
            wts.append(link_costs([direct.n_inliers], hop_cost))
        M = sparse.csr_matrix((np.concatenate(wts), (np.concatenate(rows).astype(np.int64),
                                                     np.concatenate(cols).astype(np.int64))), shape=(n + 2, n + 2))
        dist, pred = csgraph.dijkstra(M, directed=True, indices=s_node, return_predecessors=True)
        if not np.isfinite(dist[g_node]):
            n_bad = int(np.count_nonzero(~self._consistent_edges(loc)))
            raise NoConsistentChainError(
                f"no consistent chain joins the start and the goal: the start's neighbours "
                f"{[e.image_id for e in start_links]} and the goal's {[e.image_id for e in goal_links]} are not "
                f"connected by graph edges that pass the chain check ({n_bad} of {len(self._edge_n)} edges fail it"
                f"{'; excluded images ' + str(sorted(exclude)) if exclude else ''})")
        path, k = [], g_node
        while k != s_node:
            path.append(_GOAL if k == g_node else int(self._ids[k]))
            k = int(pred[k])
        path.append(_START)
        path = path[::-1]
        s_end = next((e for e in start_links if len(path) > 2 and e.image_id == path[1]), None)
        g_end = next((e for e in goal_links if len(path) > 2 and e.image_id == path[-2]), None)
        return path, float(dist[g_node]), s_end, g_end

    def _consistent_edges(self, loc: DatabaseLocalization) -> np.ndarray:
        """(E,) bool: the graph edges that pass the chain check of ``loc`` (cached per localization)."""
        key = id(loc)
        got = self._usable.get(key)
        if got is None:
            got = np.array([bool(loc.edges.get((a, b)) and loc.edges[(a, b)].consistent)
                            for a, b, _, _ in self._edges], dtype=bool)
            self._usable[key] = got
        return got.copy()

    def _assemble(self, loc, K, path, cost, s_end, g_end, direct, start_links, goal_links) -> RelayChain:
        """The chain along ``path``: each link's points, the stored relay poses, the ends'
        poses through their links, and every link's chain check (spec section 4)."""
        # An end that shows the same view as its neighbour is that image: no link to it.
        nodes = list(path)
        if s_end is not None and s_end.same_view:
            nodes.pop(0)
        if g_end is not None and g_end.same_view:
            nodes.pop()
        if len(nodes) < 2:  # both ends merged into one image: the same view
            return _same_view_chain(K, f"start and goal both show database image {nodes[0]}")
        poses, x_prev, x_next = [], [], []
        for u in nodes:
            if u == _START:
                poses.append(s_end.pose if s_end is not None else start_links[0].pose)
            elif u == _GOAL:
                poses.append(g_end.pose if g_end is not None else goal_links[0].pose)
            else:
                poses.append(loc.poses[u])
        if nodes[0] != _START:  # merged: the start's pose is its own, through the merged link
            poses[0] = s_end.pose
        if nodes[-1] != _GOAL:
            poses[-1] = g_end.pose
        for u, v in zip(nodes[:-1], nodes[1:]):
            if u == _START and v == _GOAL:
                xp, xn = direct.x_a_px, direct.x_b_px
            elif u == _START:
                xp, xn = s_end.match.x_a_px, s_end.match.x_b_px
            elif v == _GOAL:
                xp, xn = g_end.match.x_b_px, g_end.match.x_a_px
            else:
                geo = self._store_call(lambda: self._store.read_two_view_geometry(u, v))
                xp = self.keypoints_px(u)[geo.inlier_pairs[:, 0]]
                xn = self.keypoints_px(v)[geo.inlier_pairs[:, 1]]
            x_prev.append(np.array(xp, dtype=float))
            x_next.append(np.array(xn, dtype=float))
        comp = chain_from_poses(x_prev, x_next, poses, K)
        ids = [None if p in (_START, _GOAL) else int(p) for p in nodes]
        ids[0] = ids[-1] = None
        paths = tuple(None if i is None else str(self.image_path(i)) for i in ids)
        if comp["chain_error_px"] > loc.bound_px:
            bad = int(np.argmax(comp["chain_rms_px"])) + 1
            raise NoConsistentChainError(f"no consistent chain: link {bad} of the chain through {ids[1:-1]} fails the "
                                         f"chain check (rms {comp['chain_rms_px'][bad - 1]:.3g} px, bound "
                                         f"{loc.bound_px:g} px)")
        del comp["chain_max_px"]

        def nbs(links):
            return tuple((e.image_id, e.match.n_inliers) for e in sorted(links, key=lambda e: (-e.match.n_inliers,
                                                                                               e.image_id)))

        return RelayChain(
            image_ids=tuple(ids), image_paths=paths, x_prev_px=tuple(x_prev), x_next_px=tuple(x_next),
            n_inliers=tuple(len(x) for x in x_prev), K=np.array(K), path_cost=cost,
            start_neighbors=nbs(start_links), goal_neighbors=nbs(goal_links),
            reference_id=poses[0].reference_id, localization_id=loc.localization_id, **comp)

    def _store_call(self, fn):
        with self._lock:
            return fn()


#: An image shows the same view as another when their collineation moves no image corner
#: by more than this (px).
SAME_VIEW_PX = 0.5


def _image_size(image) -> tuple[int, int]:
    if isinstance(image, Features):
        return tuple(image.image_size)
    return int(image.shape[1]), int(image.shape[0])


def _identical(a, b) -> bool:
    if isinstance(a, Features) and isinstance(b, Features):
        return a is b or (a.keypoints_px.shape == b.keypoints_px.shape and np.array_equal(a.keypoints_px, b.keypoints_px)
                          and np.array_equal(a.descriptors, b.descriptors))
    if isinstance(a, np.ndarray) and isinstance(b, np.ndarray):
        return a.shape == b.shape and np.array_equal(a, b)
    return False


def _corner_shift_px(G: np.ndarray, image_size) -> float:
    """Largest move of an image corner under ``G`` (px)."""
    w, h = image_size
    c = np.array([[0.0, 0.0], [w - 1.0, 0.0], [0.0, h - 1.0], [w - 1.0, h - 1.0]])
    return float(np.max(transfer_error_px(G, c, c)))


def _same_view(G: np.ndarray, image_size) -> bool:
    return _corner_shift_px(G, image_size) < SAME_VIEW_PX


def _same_pose_view(K, pa, pb, image_size) -> bool:
    """Two localized cameras that (nearly) coincide: their rebuilt collineation is close to the
    identity (a direct match then decides)."""
    if pa.reference_id != pb.reference_id:
        return False
    return _corner_shift_px(rebuilt_collineation(K, pa, pb), image_size) < 10 * SAME_VIEW_PX


def _same_view_chain(K, reason: str, direct: PairMatch | None = None) -> RelayChain:
    """Start = goal: a chain of no link (nothing to plan)."""
    G = np.eye(3) if direct is None else np.linalg.inv(direct.H_b_a)  # x_start ~ G x_goal
    return RelayChain(image_ids=(None,), image_paths=(None,), x_prev_px=(), x_next_px=(), G_prev_next=(),
                      n_inliers=(), link_rms_px=(), H_prev_next=(), H_composed=np.eye(3)[None],
                      det_composed=np.ones(1), G_start_goal=G / np.linalg.norm(G), normal_goal=None,
                      chain_rms_px=(), chain_error_px=0.0, K=np.array(K), same_view=True, message=reason)


@dataclass(frozen=True, eq=False)
class _EndLink:
    """A query image localized through one verified database neighbour."""

    image_id: int
    match: PairMatch  # query (a) -> database image (b)
    pose: ImagePose
    error_max_px: float
    error_rms_px: float
    consistent: bool
    same_view: bool


class _Neighbours:
    """The retrieved candidates of one query image, verified lazily in rank order; with a
    localization, each verified one also localizes the query (``accepted``: the links that
    pass the chain check)."""

    def __init__(self, db: ImageDatabase, features: Features, n_candidates: int, localize=None,
                 exclude=frozenset()):
        self._db, self._features, self._localize = db, features, localize
        self.candidates = [iid for iid, _ in db.index.retrieve(features, n_candidates) if iid not in exclude]
        self._next = 0
        self.verified: list[tuple[int, PairMatch]] = []
        self.links: list = []
        self.accepted: list[_EndLink] = []

    def verify(self, n_verified: int | None) -> None:
        """Verify further candidates until ``n_verified`` are verified, or with a
        localization accepted (None: all)."""
        def enough():
            got = self.accepted if self._localize is not None else self.verified
            return n_verified is not None and len(got) >= n_verified

        while self._next < len(self.candidates) and not enough():
            iid = self.candidates[self._next]
            self._next += 1
            m = self._db._verify(self._features, iid)
            if m is not None:
                self.verified.append((iid, m))
                if self._localize is not None:
                    e = self._localize(iid, m)
                    self.links.append(e)
                    if e is not None and e.consistent:
                        self.accepted.append(e)
