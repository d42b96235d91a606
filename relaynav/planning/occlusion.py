"""Occlusion by relief on the plane: a point hidden by a block in a planned view is not used there.

The chain's plane carries the scene; what stands on it (blocks) shows as off-plane points
(spec section 8, off-plane points, planned with their depths). Each group of them, close
together in space, is taken as a convex prism standing on the plane: its footprint the
convex hull of the points projected onto the plane, its height their largest. A feature
is hidden in a view when the segment from the camera centre to it passes through a
prism; to keep the weights smooth (spec section 8, continuity) each prism is inflated by
``margin`` and the feature's occlusion weight falls from 1 to 0 as the length of the
segment inside the inflated prism grows from 0 to ``margin``. A prism's own points are
not tested against it (their visibility on the block is the viewing-angle limit's). The
views that saw the plane's points bound the blocks: :func:`seen_prisms` drops the
off-plane points that would make a block hide a point from the camera that saw it.

Units are those of the plan's goal frame (``d^f``); the plane is ``n^T X = 1`` there and
a point's height above it (towards the cameras) is ``1 - n^T X``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.errors import InputError

#: off-plane points higher than this above the plane (units of d^f) stand on it.
MIN_HEIGHT = 0.01
#: points closer than this (units of d^f) belong to the same block.
LINK_DISTANCE = 0.08
DEFAULT_MARGIN = 0.02


@dataclass(frozen=True, eq=False)
class Prism:
    """A block: half-spaces ``A X <= b`` (k, 3), (k,) in the goal frame (units of d^f),
    already inflated by ``margin``; ``rows`` the plan's features that are its own points."""

    A: np.ndarray
    b: np.ndarray
    rows: np.ndarray
    height: float


def _plane_basis(n):
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def block_prisms(X_goal, n, rows, margin: float = DEFAULT_MARGIN, min_height: float = MIN_HEIGHT,
                 link_distance: float = LINK_DISTANCE) -> tuple:
    """The prisms of the off-plane features ``rows`` of ``X_goal`` (m, 3) (module doc)."""
    import cv2
    from scipy.cluster.hierarchy import fcluster, linkage

    n = np.asarray(n, dtype=float)
    rows = np.asarray(rows, dtype=int)
    h = 1.0 - X_goal[rows] @ n
    rows = rows[h > min_height]
    if len(rows) < 3:
        return ()
    P = X_goal[rows]
    labels = fcluster(linkage(P, "single"), link_distance, "distance") if len(P) > 1 else np.ones(1, int)
    e1, e2 = _plane_basis(n)
    out = []
    for lab in np.unique(labels):
        mine = labels == lab
        if mine.sum() < 3:
            continue
        uv = np.column_stack([P[mine] @ e1, P[mine] @ e2]).astype(np.float32)
        hull = cv2.convexHull(uv).reshape(-1, 2).astype(float)
        if len(hull) < 3 or cv2.contourArea(hull.astype(np.float32)) <= 1e-9:
            continue
        A, b = [], []
        centre = hull.mean(axis=0)
        for p, q in zip(hull, np.roll(hull, -1, axis=0)):
            d = q - p
            out2 = np.array([d[1], -d[0]]) / np.linalg.norm(d)
            if out2 @ (centre - p) > 0:
                out2 = -out2
            a3 = out2[0] * e1 + out2[1] * e2
            A.append(a3)
            b.append(out2 @ p + margin)
        top = float(np.max(1.0 - P[mine] @ n))
        A.append(-n)
        b.append(top - 1.0 + margin)   # height <= top
        A.append(n)
        b.append(1.0 + margin)         # height >= 0
        out.append(Prism(np.array(A), np.array(b), rows[mine], top))
    return tuple(out)


def seen_prisms(X_goal, n, rows, seen, cameras, margin: float = DEFAULT_MARGIN, max_rounds: int = 50) -> tuple:
    """The prisms of the off-plane features ``rows`` that hide no feature from the camera that
    saw it: ``seen`` (k,) rows of features each seen by camera ``cameras`` (k, 3) (centres,
    units of d^f), e.g. every plane point from its own source camera.

    A wrong off-plane point (a plane pixel taken for a block's, a depth gone astray) widens
    its block's hull over the plane; the views themselves say where it cannot be. While a
    prism (not inflated) hides a feature from the camera that saw it, the prism's point
    nearest to that segment is dropped (for up to 8 segments at once) and the prisms built
    again (at most ``max_rounds`` times).
    """
    rows = np.asarray(rows, dtype=int)
    seen = np.asarray(seen, dtype=int)
    cameras = np.asarray(cameras, dtype=float).reshape(-1, 3)
    # the check on the blocks themselves (not inflated): a feature seen just past a block's
    # edge is no contradiction
    tight = 0.1 * margin
    for _ in range(max_rounds):
        prisms = block_prisms(X_goal, n, rows, margin=tight)
        drop = set()
        for pr in prisms:
            w = _segment_weights(pr, X_goal[seen], cameras, tight)
            bad = np.flatnonzero(w < 0.5)
            # the prism's point nearest to each offending segment (a few at a time)
            P = X_goal[pr.rows]
            for k in bad[:: max(1, len(bad) // 8)]:
                c, y = cameras[k], X_goal[seen[k]]
                u = np.clip((P - c) @ (y - c) / max(float((y - c) @ (y - c)), 1e-300), 0.0, 1.0)
                dist = np.linalg.norm(P - (c + u[:, None] * (y - c)), axis=1)
                drop.add(int(pr.rows[int(np.argmin(dist))]))
        if not drop:
            break
        rows = np.setdiff1d(rows, np.fromiter(drop, int))
    return block_prisms(X_goal, n, rows, margin=margin)


def _segment_weights(pr, Y, C, margin):
    """(k,) occlusion weight of prism ``pr`` on the segments from ``C`` (k, 3) to ``Y`` (k, 3)."""
    D = Y - C
    num = pr.b[None, :] - C @ pr.A.T
    den = D @ pr.A.T
    with np.errstate(divide="ignore", invalid="ignore"):
        sv = num / den
    lo = np.where(den < 0, sv, -np.inf).max(axis=1)
    hi = np.where(den > 0, sv, np.inf).min(axis=1)
    never = np.any((np.abs(den) < 1e-15) & (num < 0), axis=1)
    inside = np.where(never, 0.0, np.maximum(np.clip(hi, 0, 1) - np.clip(lo, 0, 1), 0.0)) * np.linalg.norm(D, axis=1)
    u = np.clip(inside / margin, 0.0, 1.0)
    return 1.0 - u * u * (3.0 - 2.0 * u)


def occlusion_weights(prisms, X_goal, c, margin: float = DEFAULT_MARGIN) -> np.ndarray:
    """(m, n_feat) weights in [0, 1] of features ``X_goal`` (n_feat, 3) seen from camera
    centres ``c`` (m, 3): 0 where the segment to the feature runs ``margin`` or more
    inside an (inflated) prism, 1 where it misses them all (module doc)."""
    c = np.atleast_2d(np.asarray(c, dtype=float))
    if c.shape[1] != 3:
        raise InputError(f"c must be (m, 3) camera centres, got shape {c.shape}")
    w = np.ones((len(c), len(X_goal)))
    for pr in prisms:
        D = X_goal[None] - c[:, None, :]                     # (m, n, 3) segment directions
        num = pr.b[None, :] - c @ pr.A.T                      # (m, k)
        den = np.einsum("mnj,kj->mnk", D, pr.A)               # (m, n, k)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = num[:, None, :] / den
        lo = np.where(den < 0, s, -np.inf).max(axis=2)
        hi = np.where(den > 0, s, np.inf).min(axis=2)
        never = np.any((np.abs(den) < 1e-15) & (num[:, None, :] < 0), axis=2)
        s_in, s_out = np.clip(lo, 0.0, 1.0), np.clip(hi, 0.0, 1.0)
        inside = np.where(never, 0.0, np.maximum(s_out - s_in, 0.0)) * np.linalg.norm(D, axis=2)
        u = np.clip(inside / margin, 0.0, 1.0)
        wk = 1.0 - u * u * (3.0 - 2.0 * u)
        wk[:, pr.rows] = 1.0   # a block's own points: not tested against it
        w *= wk
    return w


__all__ = ["DEFAULT_MARGIN", "Prism", "block_prisms", "occlusion_weights", "seen_prisms"]
