"""Self-calibration of the database camera from its verified collineations (issue 9, item 2).

The database's verified pairs are collineations of one plane between views of one
camera: chained to a reference view (the best-connected image, shortest paths) they feed
the planar self-calibration of :mod:`relaynav.geometry.self_calibration`. The result (K,
its uncertainty, the number of views) is stored in the ``meta`` table under
``calibrated_K`` (JSON) in one transaction; :func:`read_calibrated_K` reads it back.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import networkx as nx
import numpy as np

from relaynav.errors import DatabaseError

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


def calibrate_database(db_dir, *, max_views: int = 80, K_init=None, store: bool = True) -> DatabaseCalibration:
    """Estimate the database camera's K from its verified pair collineations.

    ``max_views``: the views nearest the reference (fewest chained collineations, errors
    multiply along a chain) are used. ``K_init``: the start (default: the stored camera
    K, which for a folder of user images may be a guess). Raises
    :class:`DegenerateGeometryError` (refusal, with the reason) when the views do not
    determine K, :class:`DatabaseError` for a database with several cameras or no pairs.
    """
    from relaynav.database.store import DatabaseStore
    from relaynav.geometry.self_calibration import collineations_to_reference, estimate_intrinsics_planar

    with DatabaseStore(db_dir) as st:
        cams = st.read_cameras()
        if len(cams) != 1:
            raise DatabaseError(f"{db_dir}: self-calibration needs one camera, the database has {len(cams)}")
        K_nom = np.array(next(iter(cams.values())))
        images = st.read_images()
        size = (images[0].width, images[0].height)
        pairs = st.verified_pairs()
        if len(pairs) < 4:
            raise DatabaseError(f"{db_dir}: {len(pairs)} verified pairs; self-calibration needs at least 4")
        g = nx.Graph()
        g.add_edges_from((a, b) for a, b, _ in pairs)
        ref = max(g.degree, key=lambda kv: (kv[1], -kv[0]))[0]
        hops = nx.single_source_shortest_path_length(g, ref)
        chosen = sorted((h, i) for i, h in hops.items() if i != ref)[:max_views]
        keep = {ref} | {i for _, i in chosen}
        G = {}
        for a, b, _ in pairs:
            if a in keep and b in keep:
                tv = st.read_two_view_geometry(a, b)  # x_b ~ H x_a
                G[(a, b)] = tv.H_2_1
        to_ref = collineations_to_reference(G, ref, require_all=False)
        res = estimate_intrinsics_planar(list(to_ref.values()), size, K_init=K_nom if K_init is None else K_init)
        cal = DatabaseCalibration(K=np.array(res.K), std_px=np.array(res.std), n_views=int(res.n_views),
                                  reference_image_id=int(ref), K_nominal=K_nom, message=res.message)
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
