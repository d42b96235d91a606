"""Opening an image database and querying it for a relay chain.

:meth:`ImageDatabase.query` (the on-line step of the paper's section 7.1):

1. extract the start's and the goal's features with the database's own feature config
   and whitening;
2. retrieve each one's ``n_candidates`` best database images by votes
   (:class:`~relaynav.database.index.RetrievalIndex`) and keep those that VERIFY:
   :func:`relaynav.features.match_features` finds at least ``min_inliers`` homography
   inliers (the retrieval score alone decides nothing);
3. add the start and the goal to (a copy of) the graph, linked to their verified
   neighbours with the same weight ``1 / n_inliers``, and run Dijkstra (networkx) from
   start to goal;
4. assemble the links' inlier points and compose the chain
   (:func:`~relaynav.database.chain.compose_relay_chain`).

The ground-truth poses stored with rendered images are never read here.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import networkx as nx
import numpy as np

from relaynav.database.build import BuildConfig
from relaynav.database.chain import RelayChain, compose_relay_chain
from relaynav.database.index import RetrievalIndex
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

    Attributes
    ----------
    db_dir : Path
    config : BuildConfig
        The build's settings (feature, match, index configs, top_k).
    images : dict of int -> ImageRecord
    cameras : dict of int -> ndarray (3, 3)
    graph : networkx.Graph
        Nodes: image ids; edges: verified pairs with ``n_inliers`` and ``weight`` =
        ``1 / n_inliers``.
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
        ids = sorted(self.images)
        self._features = {i: store.read_features(i) for i in ids}
        self.index = RetrievalIndex(ids, [self._features[i] for i in ids], self.config.index,
                                    mean=store.read_array("index_mean").reshape(-1),
                                    projection=store.read_array("index_projection"))
        self.graph = nx.Graph()
        self.graph.add_nodes_from(ids)
        for a, b, n, w in store.read_graph_edges():
            self.graph.add_edge(a, b, n_inliers=n, weight=w)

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
        self._store.close()

    def __enter__(self) -> "ImageDatabase":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------- access

    @property
    def n_images(self) -> int:
        return len(self.images)

    def image_path(self, image_id: int) -> Path:
        """Absolute path of a database image's PNG."""
        return (self.db_dir / self.images[image_id].name).resolve()

    def features(self, image_id: int) -> Features:
        return self._features[image_id]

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

    # ---------------------------------------------------------------- queries

    def localize(self, features: Features, n_candidates: int = 10) -> list[tuple[int, PairMatch]]:
        """Verified database neighbours of a query: ``[(image_id, PairMatch query->db)]``,
        most inliers first (the ``n_candidates`` best retrieved images, matched)."""
        out = []
        for iid, _ in self.index.retrieve(features, n_candidates):
            try:
                m = match_features(features, self._features[iid], self.config.match)
            except DegenerateGeometryError:
                continue
            out.append((iid, m))
        out.sort(key=lambda t: (-t[1].n_inliers, t[0]))
        return out

    def query(self, start_image, goal_image, n_candidates: int = 10, K: np.ndarray | None = None,
              allow_direct: bool = False, hop_cost: float = 0.0) -> RelayChain:
        """The shortest relay chain from ``start_image`` to ``goal_image`` (see module doc).

        Parameters
        ----------
        start_image, goal_image : ndarray (H, W[, 3]) BGR/gray, or path
            Query images (not in the database).
        n_candidates : int
            Retrieved images verified by matching, for each of start and goal.
        K : ndarray (3, 3), optional
            Intrinsics of the query camera; default :meth:`default_K` of the start's size.
        allow_direct : bool
            Also link start and goal directly if they match (a chain without relays).
        hop_cost : float
            Added to every link's weight ``1 / n_inliers`` in the search (0: the paper's
            weighting; > 0 trades inliers for fewer relays).

        Raises
        ------
        DatabaseError
            No database image verifies against the start (or the goal); start and goal
            neighbours in different components of the graph.
        """
        f_start = self.extract(start_image) if not isinstance(start_image, Features) else start_image
        f_goal = self.extract(goal_image) if not isinstance(goal_image, Features) else goal_image
        K = self.default_K(f_start.image_size) if K is None else check_intrinsics(K)
        nb = {}
        for name, f in ((_START, f_start), (_GOAL, f_goal)):
            nb[name] = self.localize(f, n_candidates)
            if not nb[name]:
                raise DatabaseError(
                    f"no database image matches the {name} image: none of its {n_candidates} best retrieved "
                    f"images (of {self.n_images}) has >= {self.config.min_inliers} verified inliers "
                    f"({len(f)} keypoints in the {name} image)")
        comps = {n: c for c in nx.connected_components(self.graph) for n in c}
        cs = {id(comps[i]): comps[i] for i, _ in nb[_START]}
        cg = {id(comps[i]): comps[i] for i, _ in nb[_GOAL]}
        if not set(cs) & set(cg) and not allow_direct:
            n_comp = nx.number_connected_components(self.graph)
            raise DatabaseError(
                f"start and goal are in different components of the image graph ({n_comp} components): "
                f"the start's neighbours {[i for i, _ in nb[_START]]} lie in component(s) of size "
                f"{sorted(len(c) for c in cs.values())}, the goal's {[i for i, _ in nb[_GOAL]]} in "
                f"component(s) of size {sorted(len(c) for c in cg.values())}")
        g = self.graph.copy()
        for iid, m in nb[_START]:
            g.add_edge(_START, iid, n_inliers=m.n_inliers, weight=1.0 / m.n_inliers)
        for iid, m in nb[_GOAL]:
            g.add_edge(iid, _GOAL, n_inliers=m.n_inliers, weight=1.0 / m.n_inliers)
        direct = None
        if allow_direct:
            try:
                direct = match_features(f_start, f_goal, self.config.match)
                g.add_edge(_START, _GOAL, n_inliers=direct.n_inliers, weight=1.0 / direct.n_inliers)
            except DegenerateGeometryError:
                pass
        try:
            path = nx.dijkstra_path(g, _START, _GOAL, weight=lambda u, v, d: d["weight"] + hop_cost)
        except nx.NetworkXNoPath:
            raise DatabaseError("start and goal are not connected in the image graph") from None
        cost = float(nx.path_weight(g, path, weight="weight")) + hop_cost * (len(path) - 1)
        start_m, goal_m = dict(nb[_START]), dict(nb[_GOAL])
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
                xp = self._features[a].keypoints_px[geo.inlier_pairs[:, 0]]
                xn = self._features[b].keypoints_px[geo.inlier_pairs[:, 1]]
            x_prev.append(np.array(xp, dtype=float))
            x_next.append(np.array(xn, dtype=float))
        comp = compose_relay_chain(x_prev, x_next, K)
        ids = tuple(None if p in (_START, _GOAL) else int(p) for p in path)
        paths = tuple(None if i is None else str(self.image_path(i)) for i in ids)
        return RelayChain(
            image_ids=ids, image_paths=paths, x_prev_px=tuple(x_prev), x_next_px=tuple(x_next),
            n_inliers=tuple(len(x) for x in x_prev), K=np.array(K), path_cost=cost,
            start_neighbors=tuple((i, m.n_inliers) for i, m in nb[_START]),
            goal_neighbors=tuple((i, m.n_inliers) for i, m in nb[_GOAL]), **comp)
