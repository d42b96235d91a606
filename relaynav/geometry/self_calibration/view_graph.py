"""A view graph's pairwise collineations chained to one reference view."""

from __future__ import annotations

from collections import deque
from typing import Mapping

import numpy as np

from relaynav.errors import DegenerateGeometryError, InputError
from relaynav.geometry.self_calibration.model import check_collineations


def collineations_to_reference(G_dst_src: Mapping[tuple, np.ndarray], reference,
                               require_all: bool = True) -> dict:
    """Chain the pairwise collineations of a view graph to one reference view.

    Parameters
    ----------
    G_dst_src : mapping ``(src, dst) -> (3, 3)`` collineation with ``x_dst ~ G x_src``
        (e.g. the edges of a relay-image graph). An edge is used in both directions (the
        inverse for ``dst -> src``).
    reference : the view that becomes view 0.
    require_all : raise :class:`DegenerateGeometryError` if some view of the graph is not
        connected to ``reference``; otherwise those views are left out.

    Returns
    -------
    dict ``view -> G_view_ref`` (``x_view ~ G x_ref``, det 1) for every connected view
    except the reference, each along a path with the fewest edges from the reference
    (breadth-first): errors multiply along a chain, so shorter chains are better. Feed
    ``list(result.values())`` to
    :func:`~relaynav.geometry.self_calibration.planar.estimate_intrinsics_planar`.
    """
    adj: dict = {}
    for key, G in G_dst_src.items():
        try:
            src, dst = key
        except (TypeError, ValueError):
            raise InputError(f"keys of G_dst_src must be (src, dst) pairs, got {key!r}") from None
        Gc = check_collineations(G, name=f"G_dst_src[{key!r}]")[0]
        adj.setdefault(src, []).append((dst, Gc))
        adj.setdefault(dst, []).append((src, np.linalg.inv(Gc)))
    if reference not in adj:
        raise InputError(f"reference view {reference!r} is in no edge of the graph")
    out = {reference: np.eye(3)}
    queue = deque([reference])
    while queue:
        u = queue.popleft()
        for v, G_v_u in adj[u]:
            if v not in out:
                G = G_v_u @ out[u]
                out[v] = G / np.cbrt(np.linalg.det(G))
                queue.append(v)
    missing = [v for v in adj if v not in out]
    if missing and require_all:
        raise DegenerateGeometryError(
            f"views {missing[:20]} are not connected to the reference view {reference!r}")
    del out[reference]
    return out
