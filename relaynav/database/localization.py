"""The database localized once: every image's pose relative to a reference view (planar case).

A relay query used to compose the collineations along its chain and decompose them at
query time (spec section 4), so every query localized the chain's database images again.
Here that work is done once per database and per intrinsics ``K`` and stored
(``localizations``, ``image_poses``, ``edge_checks``; ``docs/database-schema.md``):

1. **Link cost.** Each graph edge costs ``link_cost + 1 / n_inliers`` (:func:`link_costs`):
   a link's transfer error has a statistical part that falls as ``1 / n`` and a part that
   does not (model error: plane, K, lens), so composing N links adds N constants. With
   ``1 / n`` alone three strong links cost less than one good one.
2. **Reference and tree.** In each connected component the reference view is the middle
   of the component's longest shortest path (a double sweep of Dijkstra), and each image
   is reached from it by the shortest-path tree of those costs (few, strong links: the
   error of a composed collineation grows with each link).
3. **Composition** along the tree (spec section 4): each tree edge's collineation refit by
   normalized DLT on its inliers (the exact refit: composition multiplies errors), scaled
   and signed (:func:`relaynav.geometry.homography.euclidean_homography`), and
   ``Ĥ_i = Ĥ_{i,parent} Ĥ_parent`` renormalized by positive factors (``Ĥ_i`` maps the
   reference's normalized points to image i's: ``m_i ~ Ĥ_i m_ref``).
4. **One plane, one normal** per component: every translated image's ``Ĥ_i`` is
   decomposed; the reference normal ``n`` is the candidate common to them (spec section 4:
   the false ones differ from image to image). Then ``(R_i, b̄_i)`` with ``n`` fixed
   (``X_i = R_i X_ref + b_i``, ``b̄_i = b_i / d_ref``).
5. **Chain check** of EVERY graph edge (tree or not): its collineation rebuilt from the two
   poses, ``K (R_a + b̄_a n^T)(R_b + b̄_b n^T)^-1 K^-1``, on the edge's own inliers (max
   and RMS transfer error, px; the bound :data:`DEFAULT_BOUND_PX` is on the RMS). A tree
   edge over the bound is dropped and the tree rebuilt around it (up to :data:`MAX_ROUNDS`
   times); a non-tree edge over the bound is marked inconsistent, and the query routes
   around it. A wrong link that still fits one
   collineation (repeated texture) passes its own check and shifts everything beyond it
   in the tree: the other edges across it fail, and a vote over the cycles finds it
   (:func:`_suspect_tree_edges`).

The stored ground-truth poses (``images.pose_*``) are never read here.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from relaynav.blas import one_blas_thread
from relaynav.errors import DatabaseError, DegenerateGeometryError, InputError
from relaynav.geometry.camera import check_intrinsics, normalize_points
from relaynav.geometry.homography import (decompose_homography, decompose_with_normal, euclidean_homography,
                                          fit_homography_dlt, transfer_error_px)
from relaynav.geometry.relay_chain import MIN_BASELINE_FOR_NORMAL, angle_deg

log = logging.getLogger(__name__)

#: Per-link constant of the link cost ``link_cost + 1 / n_inliers``: a link's systematic
#: error counted as that of a fit on 100 inliers, so that one direct link of 100 inliers
#: costs as much as two perfect ones, and a direct link of 250 beats any chain of 2.
DEFAULT_LINK_COST = 0.01

#: Bound of the chain check: RMS transfer error (px) of an edge's collineation rebuilt from
#: the stored poses, on its inliers. RMS, not max: a chain whose poses are all a little off
#: (a guessed K, a zooming camera) spreads pixels of error over every edge, and a bound on
#: the max then cut such a database into pieces; a wrong link is off by far more (the
#: relay planner keeps its own max bound on the servo's points).
DEFAULT_BOUND_PX = 3.0

#: Times a tree edge that fails the chain check is dropped and the tree rebuilt.
MAX_ROUNDS = 8

#: ``K`` of a stored localization equals a query's ``K`` within this (relative, absolute).
K_TOLERANCE = 1e-9


class NoConsistentChainError(DatabaseError):
    """A query refused: the start and the goal match database images, but no chain of links
    that pass the chain check joins them (a wrong K, wrong links, or a gap in the database)."""


def link_costs(n_inliers, link_cost: float = DEFAULT_LINK_COST) -> np.ndarray:
    """``link_cost + 1 / n_inliers`` of each link (module doc, step 1)."""
    n = np.asarray(n_inliers, dtype=float)
    if np.any(n <= 0):
        raise InputError(f"link costs need positive inlier counts, got {n[n <= 0][:5].tolist()}")
    if not np.isfinite(link_cost) or link_cost < 0:
        raise InputError(f"link_cost must be finite and >= 0, got {link_cost}")
    return link_cost + 1.0 / n


@dataclass(frozen=True, eq=False)
class ImagePose:
    """One database image localized in its component's reference frame.

    ``R_cam_ref`` (3, 3) and ``b_cam_ref`` (3,): ``X_cam = R X_ref + b`` with ``b`` over the
    reference's plane distance ``d_ref``; ``normal_ref`` (3,) the plane normal in the
    reference frame (``n^T X_ref = d_ref``); ``parent_id`` the tree parent (None for the
    reference), ``hops`` the tree links to the reference, ``path_error_px`` the largest
    chain-check error of the tree edges on that path.
    """

    image_id: int
    reference_id: int
    parent_id: int | None
    hops: int
    R_cam_ref: np.ndarray
    b_cam_ref: np.ndarray
    normal_ref: np.ndarray
    path_error_px: float

    @property
    def H_cam_ref(self) -> np.ndarray:
        """``Ĥ = R + b̄ n^T``: ``m_cam ~ Ĥ m_ref`` for points of the plane."""
        return self.R_cam_ref + np.outer(self.b_cam_ref, self.normal_ref)

    @property
    def centre_ref(self) -> np.ndarray:
        """The camera centre in the reference frame, over ``d_ref``: ``c̄ = -R^T b̄``."""
        return -self.R_cam_ref.T @ self.b_cam_ref


@dataclass(frozen=True, eq=False)
class EdgeCheck:
    """The chain check of one graph edge: its collineation rebuilt from the two stored
    poses, measured on its inliers (px of the smaller id's image)."""

    image_id1: int
    image_id2: int
    error_max_px: float
    error_rms_px: float
    consistent: bool


@dataclass(frozen=True, eq=False)
class DatabaseLocalization:
    """Every localized database image's pose, and every edge's chain check, for one K."""

    K: np.ndarray
    bound_px: float
    link_cost: float
    poses: dict  # image_id -> ImagePose
    edges: dict  # (image_id1, image_id2), id1 < id2 -> EdgeCheck
    n_images: int
    localization_id: int | None = None
    message: str = ""

    def matches_K(self, K) -> bool:
        return bool(np.allclose(self.K, K, rtol=K_TOLERANCE, atol=K_TOLERANCE))

    @property
    def n_localized(self) -> int:
        return len(self.poses)

    @property
    def n_consistent_edges(self) -> int:
        return sum(e.consistent for e in self.edges.values())

    def summary(self) -> str:
        return (f"{self.n_localized} of {self.n_images} images localized, {self.n_consistent_edges} of "
                f"{len(self.edges)} graph edges consistent (chain check bound {self.bound_px:g} px)")


def rebuilt_collineation(K: np.ndarray, pa: ImagePose, pb: ImagePose) -> np.ndarray:
    """``x_a ~ G x_b`` rebuilt from two poses of one reference: ``K Ĥ_a Ĥ_b^-1 K^-1``."""
    return K @ pa.H_cam_ref @ np.linalg.inv(pb.H_cam_ref) @ np.linalg.inv(K)


def check_link(K: np.ndarray, pa: ImagePose, pb: ImagePose, x_a_px, x_b_px) -> tuple[float, float]:
    """(max, rms) px of the collineation rebuilt from two poses on a link's points."""
    e = transfer_error_px(rebuilt_collineation(K, pa, pb), x_b_px, x_a_px)
    return float(np.max(e)), float(np.sqrt(np.mean(e ** 2)))


def pose_through(K: np.ndarray, via: ImagePose, x_cam_px, x_via_px, image_id: int = 0) -> ImagePose:
    """The pose of a camera that matches ``via`` (a localized image) on the plane points
    ``x_cam_px`` <-> ``x_via_px``: ``Ĥ_cam = Ĥ_{cam,via} Ĥ_via`` decomposed with the
    reference normal (module doc, steps 3-4). Raises :class:`DegenerateGeometryError`."""
    G = fit_homography_dlt(x_via_px, x_cam_px)
    H_pair = euclidean_homography(G, K, normalize_points(x_via_px, K), normalize_points(x_cam_px, K))
    H = H_pair @ via.H_cam_ref
    H = H / np.linalg.svd(H, compute_uv=False)[1]
    R, b = decompose_with_normal(H, via.normal_ref)
    return ImagePose(int(image_id), via.reference_id, via.image_id, via.hops + 1, R, b, via.normal_ref.copy(),
                     via.path_error_px)


def plane_in_front(pose: ImagePose) -> bool:
    """``1 - n^T c̄ > 0``: the plane is in front of the camera (its distance ``d_ref (1 - n^T c̄)``)."""
    return bool(1.0 - pose.normal_ref @ pose.centre_ref > 0)


# --------------------------------------------------------------------------------------
# Localizing a database
# --------------------------------------------------------------------------------------

def _centre_of(adj, nodes: np.ndarray) -> int:
    """The middle (by cost) of a component's longest shortest path, by a double sweep."""
    sub = adj[nodes][:, nodes]
    d0 = csgraph.dijkstra(sub, directed=False, indices=0)
    a = int(np.argmax(np.where(np.isfinite(d0), d0, -1)))
    da, pred = csgraph.dijkstra(sub, directed=False, indices=a, return_predecessors=True)
    b = int(np.argmax(np.where(np.isfinite(da), da, -1)))
    path, k = [], b
    while k >= 0:
        path.append(k)
        k = int(pred[k])
    half = da[b] / 2
    mid = min(path, key=lambda k: abs(da[k] - half))
    return int(nodes[mid])


def _choose_normal(H: dict, points: dict, K: np.ndarray, ref: int) -> tuple[np.ndarray, str]:
    # ``points``: plane points (pixels) of each image; only the reference's are used
    """One plane normal in the reference frame for every image of a component (step 4)."""
    m_ref = normalize_points(points[ref], K)
    cands = {}
    for i, Hi in H.items():
        if i == ref:
            continue
        try:
            # the reference's plane points and their images in camera i (corresponding points)
            y = m_ref @ Hi.T
            sols = decompose_homography(Hi, m_ref, y / y[:, 2:3])
        except DegenerateGeometryError:
            continue
        base = min(float(np.linalg.norm(s.b_scaled)) for s in sols)
        if base > MIN_BASELINE_FOR_NORMAL and len(sols) <= 2:
            cands[i] = (base, [s.n for s in sols])
    if not cands:
        return np.array([0.0, 0.0, 1.0]), "no image is translated from the reference: any normal (pure rotations)"
    first = max(cands, key=lambda i: cands[i][0])
    hyps = cands[first][1]
    # each hypothesis: its median disagreement with the closest candidate of every other image
    score = [float(np.median([min(angle_deg(h, c) for c in cs) for _, cs in cands.values()])) for h in hyps]
    h = hyps[int(np.argmin(score))]
    picks = [(min(cs, key=lambda c: angle_deg(h, c)), base) for base, cs in cands.values()]
    agree = [(c, w) for c, w in picks if angle_deg(h, c) < 5.0]
    n = sum(w * c for c, w in agree)
    n = n / np.linalg.norm(n)
    other = (f"the other candidate {max(score):.3g} deg" if len(hyps) > 1
             else f"image {first} has one admissible decomposition")
    return n, (f"normal common to {len(agree)} of {len(cands)} translated images (median disagreement "
               f"{min(score):.3g} deg, {other})")


def _suspect_tree_edges(poses: dict, checks: dict) -> set:
    """The tree edges to drop before the next round (module doc, step 5).

    A tree edge that fails the chain check itself is dropped. Otherwise the inconsistent
    edges are voted on: every non-tree edge closes a cycle through the tree, and each tree
    edge on that cycle gets its vote (fails or passes); a tree edge is the culprit when more
    edges across it fail than pass, counting itself as one pass (a wrong link that fits one
    collineation, e.g. repeated texture, puts everything beyond it at a wrong pose; only the
    other edges across it show it). One culprit per round: the one with the clearest vote.
    """
    parent = {i: p.parent_id for i, p in poses.items()}
    hops = {i: p.hops for i, p in poses.items()}
    tree = {(min(i, q), max(i, q)) for i, q in parent.items() if q is not None}
    bad = {k for k in tree if not checks[k].consistent}
    if bad:
        return bad
    fail, passed = defaultdict(int), defaultdict(int)
    for (a, b), e in checks.items():
        if (a, b) in tree or a not in poses or b not in poses or poses[a].reference_id != poses[b].reference_id:
            continue
        votes = fail if not e.consistent else passed
        x, y = a, b
        while x != y:  # the tree path from a to b, by the child of each tree edge on it
            if hops[x] >= hops[y]:
                votes[x] += 1
                x = parent[x]
            else:
                votes[y] += 1
                y = parent[y]
    score = {c: fail[c] - passed[c] - 1 for c in fail}
    if not score:
        return set()
    c = max(score, key=lambda c: (score[c], -hops[c], -c))
    return {(min(c, parent[c]), max(c, parent[c]))} if score[c] > 0 else set()


def localize_database(store, K, *, link_cost: float = DEFAULT_LINK_COST,
                      bound_px: float = DEFAULT_BOUND_PX) -> DatabaseLocalization:
    """Localize every image of the database behind ``store`` (module doc). Reads the
    keypoints of the images that have edges and every edge's inliers, once."""
    with one_blas_thread():  # thousands of small SVDs: OpenBLAS's threads only slow them down
        return _localize_database(store, K, link_cost, bound_px)


def _localize_database(store, K, link_cost: float, bound_px: float) -> DatabaseLocalization:
    K = check_intrinsics(K)
    ids = store.image_ids()
    edges = store.read_graph_edges()
    if not ids:
        raise DatabaseError(f"{store.db_dir}: the database holds no images to localize")
    pos = {i: k for k, i in enumerate(ids)}
    kp = {}
    for i in sorted({e[0] for e in edges} | {e[1] for e in edges}):
        kp[i] = store.read_keypoints(i)
    pts = {}  # (a, b) -> (x_a, x_b) inlier points
    for a, b, pairs in store.iter_inlier_pairs([(e[0], e[1]) for e in edges]):
        pts[(a, b)] = (kp[a][pairs[:, 0]], kp[b][pairs[:, 1]])
    n_inl = {(a, b): n for a, b, n, _ in edges}
    n = len(ids)
    allowed = set(pts)
    poses: dict[int, ImagePose] = {}
    checks: dict[tuple[int, int], EdgeCheck] = {}
    messages = []
    for rnd in range(MAX_ROUNDS + 1):
        keys = sorted(allowed)
        ea = np.array([pos[a] for a, _ in keys], dtype=np.int64)
        eb = np.array([pos[b] for _, b in keys], dtype=np.int64)
        w = link_costs([n_inl[k] for k in keys], link_cost) if keys else np.zeros(0)
        adj = sparse.csr_matrix((w, (ea, eb)), shape=(n, n))
        adj = (adj + adj.T).tocsr()
        n_comp, label = csgraph.connected_components(adj, directed=False)
        poses, messages = {}, []
        for c in range(n_comp):
            nodes = np.flatnonzero(label == c)
            if len(nodes) < 2:
                continue
            ref = ids[_centre_of(adj, nodes)]
            dist, pred = csgraph.dijkstra(adj, directed=False, indices=pos[ref], return_predecessors=True)
            order = sorted((int(k) for k in nodes), key=lambda k: dist[k])
            H = {ref: np.eye(3)}
            parent, hops = {ref: None}, {ref: 0}
            for k in order[1:]:
                i, p = ids[k], ids[int(pred[k])]
                xa, xb = pts[(min(i, p), max(i, p))]
                x_i, x_p = (xa, xb) if i < p else (xb, xa)
                G = fit_homography_dlt(x_p, x_i)  # x_i ~ G x_p
                Hp = euclidean_homography(G, K, normalize_points(x_p, K), normalize_points(x_i, K))
                Hi = Hp @ H[p]
                H[i] = Hi / np.linalg.svd(Hi, compute_uv=False)[1]
                parent[i], hops[i] = p, hops[p] + 1
            # the plane points of each image: those of its tree edge (the reference: its first child's)
            points = {}
            for i, p in parent.items():
                if p is not None:
                    xa, xb = pts[(min(i, p), max(i, p))]
                    points[i] = xa if i < p else xb
                    points.setdefault(p, xb if i < p else xa)
            nrm, how = _choose_normal(H, points, K, ref)
            messages.append(f"component of {len(nodes)} images, reference {ref}: {how}")
            for i in order:
                i = ids[i]
                R, b = (np.eye(3), np.zeros(3)) if i == ref else decompose_with_normal(H[i], nrm)
                poses[i] = ImagePose(i, ref, parent[i], hops[i], R, b, nrm, 0.0)
        checks = {}
        for (a, b), (xa, xb) in pts.items():
            pa, pb = poses.get(a), poses.get(b)
            if pa is None or pb is None or pa.reference_id != pb.reference_id:
                checks[(a, b)] = EdgeCheck(a, b, np.inf, np.inf, False)
                continue
            mx, rms = check_link(K, pa, pb, xa, xb)
            ok = rms <= bound_px and plane_in_front(pa) and plane_in_front(pb)
            checks[(a, b)] = EdgeCheck(a, b, mx, rms, bool(ok))
        bad_tree = _suspect_tree_edges(poses, checks)
        if not bad_tree or rnd == MAX_ROUNDS:
            break
        log.info("localization round %d: %d tree edges fail the chain check, rebuilt without them", rnd, len(bad_tree))
        allowed -= bad_tree
    # path errors, and the images whose tree path still fails are left out
    out = {}
    for i in sorted(poses, key=lambda i: poses[i].hops):
        p = poses[i]
        if p.parent_id is None:
            out[i] = p
            continue
        if p.parent_id not in out:
            continue
        e = checks[(min(i, p.parent_id), max(i, p.parent_id))]
        if not e.consistent:
            continue
        out[i] = ImagePose(i, p.reference_id, p.parent_id, p.hops, p.R_cam_ref, p.b_cam_ref, p.normal_ref,
                           max(out[p.parent_id].path_error_px, e.error_max_px))
    checks = {k: (e if (k[0] in out and k[1] in out) or not e.consistent else
                  EdgeCheck(e.image_id1, e.image_id2, e.error_max_px, e.error_rms_px, False))
              for k, e in checks.items()}
    return DatabaseLocalization(K=K.copy(), bound_px=float(bound_px), link_cost=float(link_cost), poses=out,
                                edges=checks, n_images=len(ids), message="; ".join(messages))


def component_references(loc: DatabaseLocalization) -> dict:
    """``{reference_id: [image ids]}`` of a localization."""
    out = defaultdict(list)
    for i, p in loc.poses.items():
        out[p.reference_id].append(i)
    return dict(out)


__all__ = ["DEFAULT_BOUND_PX", "DEFAULT_LINK_COST", "DatabaseLocalization", "EdgeCheck", "ImagePose",
           "NoConsistentChainError",
           "check_link", "component_references", "link_costs", "localize_database", "plane_in_front",
           "pose_through", "rebuilt_collineation"]
