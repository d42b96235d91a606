"""Self-calibration of the database camera from its verified collineations.

The database's verified pairs are collineations of one plane between views of one
camera: chained to a reference view (the best-connected image, shortest paths) they feed
the planar self-calibration of :mod:`relaynav.geometry.self_calibration`. The result (K,
its uncertainty, the number of views) is stored in the ``meta`` table under
``calibrated_K`` (JSON) in one transaction; :func:`read_calibrated_K` reads it back.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import networkx as nx
import numpy as np

from relaynav.errors import DatabaseError, InputError

META_KEY = "calibrated_K"


@dataclass(frozen=True)
class DatabaseCalibration:
    """K estimated from a database: ``K`` (3, 3), ``std_px`` of (fx, fy, cx, cy),
    ``n_views`` used, ``reference_image_id``, ``K_nominal`` (the stored camera K) and the
    solver's message."""

    K: np.ndarray
    std_px: np.ndarray
    n_views: int
    reference_image_id: int
    K_nominal: np.ndarray
    message: str

    def to_dict(self) -> dict:
        return {"K": self.K.tolist(), "std_px": self.std_px.tolist(), "n_views": self.n_views,
                "reference_image_id": self.reference_image_id, "K_nominal": self.K_nominal.tolist(),
                "message": self.message}


def calibrate_database(db_dir, *, n_references: int = 5, max_hops: int = 2, K_init=None,
                       refine: bool = True, store: bool = True) -> DatabaseCalibration:
    """Estimate the database camera's K from its verified pair collineations.

    Several reference views, none adjacent to another (the best-connected first), each
    with the views within ``max_hops`` verified pairs of it (errors multiply along a chain
    of collineations, so chains stay short): one self-calibration per reference, combined
    by inverse-variance weighting. One reference alone scatters by +-0.2-0.5 % on f on a
    200-view sweep; five give -0.04 %. With ``refine`` (default) that average is the start
    of a joint fit on every verified pair (each view's plane normal an unknown,
    :func:`~relaynav.geometry.self_calibration.all_pairs.refine_intrinsics_all_pairs`), which
    keeps no chain of collineations at all. ``K_init``: the start (default the stored camera K,
    for a folder of user images a guess). Raises :class:`DegenerateGeometryError` when no
    reference's views determine K, :class:`DatabaseError` for an unfinished build, several
    cameras or no pairs.
    """
    from relaynav.database.store import DatabaseStore
    from relaynav.errors import DegenerateGeometryError
    from relaynav.geometry.self_calibration.all_pairs import refine_intrinsics_all_pairs, view_normals_from_pairs
    from relaynav.geometry.self_calibration.planar import estimate_intrinsics_planar
    from relaynav.geometry.self_calibration.view_graph import collineations_to_reference

    with DatabaseStore(db_dir) as st:
        if st.get_meta("build_state") != "complete":
            # its cameras and pairs are those of the images done so far (none, maybe)
            raise DatabaseError(f"{db_dir} is an unfinished build ({st.count('images')} images, "
                                f"{st.count('matches')} pairs tried so far): finish it with "
                                f"`relaynav build-db --out {db_dir} --resume`, then calibrate")
        cams = st.read_cameras()
        if len(cams) != 1:
            sizes = ", ".join(f"{w}x{h}" for w, h in st.conn.execute(
                "SELECT width, height FROM cameras ORDER BY camera_id"))
            raise DatabaseError(f"{db_dir}: self-calibration needs the images of one camera (one size and K), "
                                f"the database has {len(cams)} cameras ({sizes or 'none'})")
        K_nom = np.array(next(iter(cams.values())))
        images = st.read_images()
        size = (images[0].width, images[0].height)
        pairs = st.verified_pairs()
        if len(pairs) < 4:
            raise DatabaseError(f"{db_dir}: {len(pairs)} verified pairs; self-calibration needs at least 4")
        g = nx.Graph()
        g.add_edges_from((a, b) for a, b, _ in pairs)
        H = {(a, b): st.read_two_view_geometry(a, b).H_2_1 for a, b, _ in pairs}  # x_b ~ H x_a
        refs = []
        for r, _ in sorted(g.degree, key=lambda kv: (-kv[1], kv[0])):
            if all(not g.has_edge(r, c) for c in refs):
                refs.append(r)
            if len(refs) == n_references:
                break
        params, weights, used, refusals = [], [], set(), []
        for ref in refs:
            keep = set(nx.single_source_shortest_path_length(g, ref, cutoff=max_hops))
            G = {k: v for k, v in H.items() if k[0] in keep and k[1] in keep}
            try:
                res = estimate_intrinsics_planar(list(collineations_to_reference(G, ref, require_all=False).values()),
                                                 size, K_init=K_nom if K_init is None else K_init)
            except DegenerateGeometryError as exc:
                refusals.append(f"reference {ref}: {exc}")
                continue
            K = res.K
            params.append([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
            weights.append(1.0 / np.maximum(np.asarray(res.std, float), 1e-9) ** 2)
            used |= keep
        if not params:
            raise DegenerateGeometryError(f"{db_dir}: no reference view determines K: " + "; ".join(refusals))
        p, w = np.array(params), np.array(weights)
        mean = (p * w).sum(0) / w.sum(0)
        std = 1.0 / np.sqrt(w.sum(0))
        K = np.array([[mean[0], 0.0, mean[2]], [0.0, mean[1], mean[3]], [0.0, 0.0, 1.0]])
        msg = (f"{len(params)} reference views {refs[:len(params)]}, each with its views within {max_hops} pairs; "
               f"fx per reference {np.round(p[:, 0], 2).tolist()}" + (f"; refused: {refusals}" if refusals else ""))
        if refine:
            # Every verified pair at once, each view's plane normal an unknown: no chain of
            # collineations, so no multiplied error (the references' fx scatter by ~0.4 %).
            try:
                normals = view_normals_from_pairs(H, size, K)
                ref = refine_intrinsics_all_pairs(H, size, K, normals, weights={(a, b): n for a, b, n in pairs})
            except DegenerateGeometryError as exc:
                msg += f"; all-pairs refinement refused ({exc}), kept the references' average"
            else:
                msg = (f"{ref.n_pairs} of {ref.n_pairs_given} verified pairs jointly, from the average of "
                       f"{len(params)} reference views (fx {K[0, 0]:.2f} -> {ref.K[0, 0]:.2f}); {ref.message}; {msg}")
                K, std = ref.K, ref.std
                used |= set(ref.normals)
        cal = DatabaseCalibration(K=K, std_px=std, n_views=len(used), reference_image_id=int(refs[0]),
                                  K_nominal=K_nom, message=msg)
        if store:
            st.set_meta(META_KEY, json.dumps(cal.to_dict()))
    return cal


def read_calibrated_K(db_dir) -> DatabaseCalibration | None:
    """The stored calibration of a database, or None if it was never calibrated."""
    from relaynav.database.store import DatabaseStore

    with DatabaseStore(db_dir) as st:
        raw = st.get_meta(META_KEY)
    if raw is None:
        return None
    try:
        d = json.loads(raw)
        return DatabaseCalibration(K=np.array(d["K"], float), std_px=np.array(d["std_px"], float),
                                   n_views=int(d["n_views"]), reference_image_id=int(d["reference_image_id"]),
                                   K_nominal=np.array(d["K_nominal"], float), message=str(d["message"]))
    except (ValueError, KeyError, TypeError) as exc:
        raise DatabaseError(f"{db_dir}: the stored calibration is corrupt ({exc})") from None


@dataclass(frozen=True)
class ResolvedIntrinsics:
    """The intrinsics a controller or a query is given, and where they came from.

    K : (3, 3). source : "user" or "db" (what "auto" became). calibration : the
    database's calibration when "db" was used, else None.
    """

    K: np.ndarray
    source: str
    calibration: DatabaseCalibration | None = None


def resolve_intrinsics(k_source: str, K_user: np.ndarray, db_dir=None) -> ResolvedIntrinsics:
    """One meaning of ``--k-source`` for every command.

    - "user": ``K_user``, the camera's intrinsics as the user knows them (in simulation the
      camera's nominal K, spoiled by ``--k-error``; for a query, the K stored with the
      database's camera: given to ``build-db --K`` or its field-of-view guess);
    - "db": the K self-calibrated from the database ``db_dir`` (``relaynav db calibrate``);
      an error if there is none;
    - "auto": "db" when ``db_dir`` holds a calibration, else "user".
    """
    if k_source not in ("user", "db", "auto"):
        raise InputError(f"unknown K source {k_source!r}; expected user, db or auto")
    if k_source == "user":
        return ResolvedIntrinsics(np.asarray(K_user, dtype=float), "user")
    if db_dir is None:
        if k_source == "db":
            raise InputError("the K source 'db' needs a database (--db DB_DIR, whose self-calibrated K to use)")
        return ResolvedIntrinsics(np.asarray(K_user, dtype=float), "user")
    cal = read_calibrated_K(db_dir)
    if cal is None:
        if k_source == "db":
            raise DatabaseError(f"{db_dir} holds no calibrated K: run `relaynav db calibrate {db_dir}`")
        return ResolvedIntrinsics(np.asarray(K_user, dtype=float), "user")
    return ResolvedIntrinsics(cal.K, "db", cal)
