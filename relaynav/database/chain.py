"""A relay chain and its composed collineation (spec sections 1 and 4).

Images ``I_0`` (start, a query image) ... ``I_N`` (goal, a query image); ``I_1 .. I_{N-1}``
are database images. Link ``i`` (1..N) is the pair ``(I_{i-1}, I_i)``; the 0-based tuples
hold link ``i`` at index ``i - 1``.

What :func:`compose_relay_chain` computes, for the calibration ``K``:

1. per link, ``G_{i-1,i}`` with ``x_prev ~ G x_next`` by normalized DLT on the link's
   inliers (spec section 2, step 1: the exact refit, since composition multiplies
   errors), and its transfer RMS on those points (``link_rms_px``);
2. per link, ``Ĥ_{i-1,i} = K^-1 G K`` scaled to middle singular value 1 and signed so
   that ``m_prev^T Ĥ m_next > 0`` (:func:`relaynav.geometry.homography.euclidean_homography`);
3. ``Ĥ_i = Ĥ_{i,i+1} ... Ĥ_{N-1,N}`` renormalized by positive factors only;
   ``G_start_goal = K Ĥ_0 K^-1`` (``x_start ~ G_start_goal x_goal`` for points of the
   plane); ``det Ĥ_i = 1 - n^T c̄_i`` must be positive (``det_composed``);
4. one plane, one normal (:func:`relaynav.geometry.relay_chain.choose_normal`: the
   candidates of the most translated camera, decided by their consistency along the
   chain); ``(R_i, b̄_i)`` are solved with that normal fixed. A camera that shares the
   goal's centre constrains no normal; a chain of pure rotations needs none (any normal
   gives ``b̄_i = 0``);
5. chain error: each link's collineation rebuilt from the chain poses,
   ``K (R_{i-1} + b̄_{i-1} n^T)(R_i + b̄_i n^T)^-1 K^-1``, measured on the link's own points
   (``chain_rms_px`` per link, ``chain_error_px`` their maximum). This is the test that
   means something: the composed product shares no points with the goal image.

The relay planner (:mod:`relaynav.planning.relay`) runs the same chain geometry on the
servo's own features; :meth:`RelayChain.to_chain_data` hands the points and collineations
over to it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.errors import DegenerateGeometryError, InputError, PlanningError
from relaynav.geometry.camera import normalize_points
from relaynav.geometry.homography import euclidean_homography, fit_homography_dlt, transfer_error_px
from relaynav.geometry.relay_chain import (ChainLink, chain_errors, choose_normal, compose_homographies,
                                           link_homography)


@dataclass(frozen=True, eq=False)
class RelayChain:
    """An ordered chain of relay images from a start image to a goal image.

    Attributes (N = number of links, N + 1 images)
    ----------
    image_ids : tuple of (int or None), length N + 1
        ``None`` for the start (index 0) and the goal (index N), database ids between.
    image_paths : tuple of (str or None), length N + 1
        Absolute PNG paths of the database images (``None`` for start and goal).
    x_prev_px, x_next_px : tuple of ndarray (n_i, 2), length N
        Inlier matches of link i: in ``I_{i-1}`` and in ``I_i``.
    G_prev_next : tuple of ndarray (3, 3), length N
        ``x_prev ~ G x_next`` (maps the goal-side image to the start-side one, spec §1),
        normalized DLT on the link's inliers, Frobenius norm 1.
    n_inliers : tuple of int, length N
    link_rms_px : tuple of float, length N
        Transfer RMS of ``G_prev_next[i]`` on its own points, px of ``I_{i-1}``.
    H_prev_next : tuple of ndarray (3, 3), length N
        Signed, scaled Euclidean homographies ``K^-1 G K``.
    H_composed : ndarray (N + 1, 3, 3)
        ``Ĥ_i = Ĥ_{i,i+1} ... Ĥ_{N-1,N}`` (``Ĥ_N = I``).
    det_composed : ndarray (N + 1,)
        ``det Ĥ_i`` (all > 0 for a consistent chain).
    G_start_goal : ndarray (3, 3)
        ``K Ĥ_0 K^-1``: ``x_start ~ G x_goal`` for points of the plane.
    normal_goal : ndarray (3,) or None
        The plane normal in the goal frame chosen in step 4 (None if undecidable).
    chain_rms_px : tuple of float, length N
        Transfer RMS of each link's collineation rebuilt from the chain poses (step 5).
    chain_error_px : float
        ``max(chain_rms_px)`` (0 for a chain of no link). A query never returns a chain whose
        links' max error exceeds the chain check's bound: it refuses instead
        (:class:`~relaynav.database.localization.NoConsistentChainError`).
    K : ndarray (3, 3)
        Intrinsics used for steps 2-5.
    path_cost : float
        Sum of the link costs ``hop_cost + 1 / n_inliers`` (what Dijkstra minimized; an end
        that shows the same view as its database image adds nothing).
    start_neighbors, goal_neighbors : tuple of (int, int)
        Verified database neighbours ``(image_id, n_inliers)`` of the start and the goal
        that passed the chain check.
    same_view : bool
        Start and goal show the same view: N = 0, no link, nothing to plan.
    message : str
        Why the chain is what it is (the same view's reason), or "".
    R_cam_ref, b_cam_ref : ndarray (N + 1, 3, 3), (N + 1, 3), or None
        Every chain image's pose in the database's reference frame (``X_i = R X_ref + b``,
        ``b`` over the reference's plane distance): the relays' stored ones
        (:mod:`relaynav.database.localization`), the start's and the goal's through their links.
    normal_ref : ndarray (3,) or None
        The plane normal in the reference frame.
    reference_id, localization_id : int or None
        The reference image and the stored localization the poses come from.
    """

    image_ids: tuple
    image_paths: tuple
    x_prev_px: tuple
    x_next_px: tuple
    G_prev_next: tuple
    n_inliers: tuple
    link_rms_px: tuple
    H_prev_next: tuple
    H_composed: np.ndarray
    det_composed: np.ndarray
    G_start_goal: np.ndarray
    normal_goal: np.ndarray | None
    chain_rms_px: tuple
    chain_error_px: float
    K: np.ndarray
    path_cost: float = 0.0
    start_neighbors: tuple = ()
    goal_neighbors: tuple = ()
    same_view: bool = False
    message: str = ""
    R_cam_ref: np.ndarray | None = None
    b_cam_ref: np.ndarray | None = None
    normal_ref: np.ndarray | None = None
    reference_id: int | None = None
    localization_id: int | None = None

    @property
    def n_links(self) -> int:
        """N."""
        return len(self.x_prev_px)

    @property
    def relay_ids(self) -> tuple:
        """Database ids of ``I_1 .. I_{N-1}``."""
        return tuple(self.image_ids[1:-1])

    @property
    def worst_link_inliers(self) -> int:
        """Inliers of the weakest link (0 for a chain of no link)."""
        return int(min(self.n_inliers, default=0))

    def to_chain_data(self):
        """The chain as :class:`relaynav.planning.relay.RelayChainData` (for ``plan_relay``)."""
        from relaynav.planning.relay import RelayChainData

        if self.n_links == 0:
            raise InputError(f"no chain to plan: {self.message or 'start and goal show the same view'}")

        return RelayChainData(x_prev=self.x_prev_px, x_next=self.x_next_px, G=self.G_prev_next)

    def to_dict(self) -> dict:
        """JSON-able summary (no point arrays)."""
        return {
            "n_links": self.n_links,
            "image_ids": list(self.image_ids),
            "image_paths": list(self.image_paths),
            "inliers_per_link": [int(n) for n in self.n_inliers],
            "link_rms_px": [float(x) for x in self.link_rms_px],
            "chain_rms_px": [float(x) for x in self.chain_rms_px],
            "chain_error_px": float(self.chain_error_px),
            "det_composed": [float(x) for x in self.det_composed],
            "G_start_goal": np.asarray(self.G_start_goal).tolist(),
            "normal_goal": None if self.normal_goal is None else np.asarray(self.normal_goal).tolist(),
            "path_cost": float(self.path_cost),
            "start_neighbors": [list(x) for x in self.start_neighbors],
            "goal_neighbors": [list(x) for x in self.goal_neighbors],
            "same_view": bool(self.same_view),
            "message": self.message,
            "reference_id": self.reference_id,
            "localization_id": self.localization_id,
        }


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(e)))) if len(e) else float("nan")


def compose_relay_chain(x_prev, x_next, K: np.ndarray) -> dict:
    """Steps 1-5 of the module doc for the links' points (tuples of (n_i, 2) inlier arrays).

    The chain geometry is :mod:`relaynav.geometry.relay_chain`'s (the relay planner's):
    composition, the normal (parallax, consistency along the chain; a chain whose cameras
    all share the goal's centre needs none), the poses with the normal fixed, the chain
    error of each link on its own points.

    Returns a dict with the :class:`RelayChain` fields ``G_prev_next``, ``link_rms_px``,
    ``H_prev_next``, ``H_composed``, ``det_composed``, ``G_start_goal``, ``normal_goal``,
    ``chain_rms_px``, ``chain_error_px``.

    Raises :class:`DegenerateGeometryError` if a link's points do not fix a homography.
    """
    K = np.asarray(K, dtype=float)
    if any(len(x) < 4 for x in x_prev):
        raise DegenerateGeometryError("a link has fewer than 4 matches")
    links = []
    for i, (xp, xn) in enumerate(zip(x_prev, x_next), start=1):
        g = fit_homography_dlt(xn, xp)
        links.append(ChainLink(np.asarray(xp, float), np.asarray(xn, float), g, np.ones(len(xp), bool),
                               _rms(transfer_error_px(g, xn, xp))))
    Hp = [link_homography(lk, K) for lk in links]
    H, det = compose_homographies(Hp)
    G_sg = K @ H[0] @ np.linalg.inv(K)
    G_sg = G_sg / np.linalg.norm(G_sg)
    try:
        n = choose_normal(H, links, K, None).n
    except PlanningError:
        # Every camera shares the goal's centre (pure rotations): no normal is needed, any
        # normal gives b̄_i = (Ĥ_i - R_i) n = 0 (spec section 3).
        n = np.array([0.0, 0.0, 1.0])
    chain_rms = chain_errors(H, n, links, K)[1] if np.all(det[:-1] > 0) else np.full(len(links), np.inf)
    return {"G_prev_next": tuple(lk.G_prev_next for lk in links), "link_rms_px": tuple(lk.rms_px for lk in links),
            "H_prev_next": tuple(Hp), "H_composed": H, "det_composed": det, "G_start_goal": G_sg,
            "normal_goal": n, "chain_rms_px": tuple(float(v) for v in chain_rms),
            "chain_error_px": float(np.max(chain_rms))}


def chain_from_poses(x_prev, x_next, poses, K: np.ndarray) -> dict:
    """The :class:`RelayChain` fields of a chain whose images are already localized.

    ``poses``: the N + 1 :class:`~relaynav.database.localization.ImagePose` of one reference
    (the relays' stored ones, the start's and the goal's through their links). Instead of
    composing and decomposing along the chain (:func:`compose_relay_chain`), the composed
    homographies are the poses' own, relative to the goal,
    ``Ĥ_i = Ĥ_{i,ref} Ĥ_{N,ref}^-1`` renormalized by positive factors, and each link's chain
    check rebuilds its collineation from the two poses (spec section 4, chain error) on its
    own points. Each link's ``G_prev_next`` is still the normalized DLT on its inliers (for the
    planner). Also returns ``chain_max_px`` (each link's max error, px).
    """
    from relaynav.database.localization import check_link

    K = np.asarray(K, dtype=float)
    G, Hp, link_rms, ch_max, ch_rms = [], [], [], [], []
    for i, (xp, xn) in enumerate(zip(x_prev, x_next), start=1):
        try:
            g = fit_homography_dlt(xn, xp)
        except DegenerateGeometryError as exc:
            raise DegenerateGeometryError(f"link {i} (I_{i - 1} -> I_{i}): {exc}") from None
        G.append(g / np.linalg.norm(g))
        link_rms.append(_rms(transfer_error_px(g, xn, xp)))
        Hp.append(euclidean_homography(g, K, normalize_points(xn, K), normalize_points(xp, K)))
        mx, rms = check_link(K, poses[i - 1], poses[i], xp, xn)
        ch_max.append(mx)
        ch_rms.append(rms)
    H_goal_inv = np.linalg.inv(poses[-1].H_cam_ref)
    H = np.array([p.H_cam_ref @ H_goal_inv for p in poses])
    H = H / np.linalg.svd(H, compute_uv=False)[:, 1][:, None, None]
    det = np.linalg.det(H)
    G_sg = K @ H[0] @ np.linalg.inv(K)
    n_goal = poses[-1].R_cam_ref @ poses[-1].normal_ref
    return {"G_prev_next": tuple(G), "link_rms_px": tuple(link_rms), "H_prev_next": tuple(Hp),
            "H_composed": H, "det_composed": det, "G_start_goal": G_sg / np.linalg.norm(G_sg),
            "normal_goal": n_goal / np.linalg.norm(n_goal), "chain_rms_px": tuple(ch_rms),
            "chain_error_px": float(max(ch_rms)), "chain_max_px": tuple(ch_max),
            "R_cam_ref": np.array([p.R_cam_ref for p in poses]), "b_cam_ref": np.array([p.b_cam_ref for p in poses]),
            "normal_ref": np.array(poses[-1].normal_ref)}
