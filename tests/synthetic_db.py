"""Image databases written through the store API from a synthetic plane (not a test module).

A grid of physical points on the world plane z = 0, each with its own random descriptor
(the same in every view, so matching is exact) and that descriptor's vocabulary words;
cameras looking down at it from known poses. Each database image stores the ideal
projections of the points it sees; each listed pair stores its common points as inliers
and their exact collineation; the graph has an edge per pair. Nothing is rendered: a
1000-view database takes a few seconds, and the truth is exact.
"""

from __future__ import annotations

import json

import numpy as np

from relaynav.database.build import BuildConfig
from relaynav.database.index import Vocabulary
from relaynav.database.schema import CONFIG_PLANAR
from relaynav.database.store import DatabaseStore, ImageRecord, TwoViewGeometry
from relaynav.features import Features, default_whitening
from relaynav.geometry.homography import fit_homography_dlt

WIDTH, HEIGHT = 320, 240
K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]])
#: camera looking straight down (optical z along world -z, x along world x)
R_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def _rot(axis, deg):
    a = np.radians(deg)
    x, y, z = np.asarray(axis, float) / np.linalg.norm(axis)
    c, s, C = np.cos(a), np.sin(a), 1 - np.cos(a)
    return np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                     [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                     [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])


def camera_pose(x_m, y_m, height_m=0.3, roll_deg=0.0, tilt_x_deg=0.0, tilt_y_deg=0.0) -> np.ndarray:
    """T_world_cam of a camera above (x, y) looking down, rolled about its axis and tilted."""
    T = np.eye(4)
    T[:3, :3] = _rot([1, 0, 0], tilt_x_deg) @ _rot([0, 1, 0], tilt_y_deg) @ R_DOWN @ _rot([0, 0, 1], roll_deg)
    T[:3, 3] = [x_m, y_m, height_m]
    return T


class PlaneWorld:
    """The physical points of the plane z = 0 and their descriptors."""

    def __init__(self, x_range, y_range, spacing_m=0.02, seed=0, dim=24, vocabulary_size=16384):
        xs = np.arange(x_range[0], x_range[1] + 1e-9, spacing_m)
        ys = np.arange(y_range[0], y_range[1] + 1e-9, spacing_m)
        gx, gy = np.meshgrid(xs, ys)
        self.spacing_m = spacing_m
        self.points_w = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
        rng = np.random.default_rng(seed)
        self.descriptors = rng.normal(size=(len(self.points_w), dim)).astype(np.float32)
        # a vocabulary of random words, large enough that two views share few words by
        # chance (with dense views over 4096 words a view's neighbours can outvote it)
        self.vocabulary = Vocabulary(rng.normal(size=(vocabulary_size, dim)).astype(np.float32))
        self.words = self.vocabulary.nearest_words(self.descriptors, BuildConfig().index.query_words)

    def project(self, T_world_cam, margin_px=2.0):
        """(point ids, (n, 2) pixels) of the points a camera sees."""
        R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
        Xc = (self.points_w - t) @ R
        ok = Xc[:, 2] > 1e-6
        x = (Xc @ K.T)[:, :2] / np.where(ok, Xc[:, 2], 1.0)[:, None]
        ok &= (x[:, 0] >= margin_px) & (x[:, 0] <= WIDTH - 1 - margin_px)
        ok &= (x[:, 1] >= margin_px) & (x[:, 1] <= HEIGHT - 1 - margin_px)
        ids = np.flatnonzero(ok)
        return ids, x[ids]

    def features(self, T_world_cam, point_shift=0) -> tuple[np.ndarray, Features]:
        """(point ids, Features) of a view; ``point_shift`` gives each seen point the
        descriptor of the point that many indices further (a wrong-identity view)."""
        ids, x = self.project(T_world_cam)
        desc = self.descriptors[(ids + point_shift) % len(self.descriptors)]
        return ids, Features(keypoints_px=x, descriptors=desc, level=np.zeros(len(ids), np.int64),
                             scale=np.ones(len(ids)), image_size=(WIDTH, HEIGHT))


def write_database(out_dir, world: PlaneWorld, poses, pairs, *, inlier_limit=None, shifted=None,
                   config: BuildConfig = BuildConfig()):
    """A complete database of the views ``poses`` (ids 1..n) with the graph edges ``pairs``
    (1-based id pairs). ``inlier_limit``: {pair: k} keeps k common points of that pair;
    ``shifted``: {pair: s} makes that pair's inliers the points of the first image matched
    with the points ``s`` grid columns further in the second (a wrong link whose points still
    fit one collineation: repeated texture). Returns the store's directory."""
    inlier_limit, shifted = dict(inlier_limit or {}), dict(shifted or {})
    store = DatabaseStore(out_dir, create=True)
    try:
        settings = {"build": config.to_settings(), "source": {"kind": "synthetic"}, "schema_version": 3}
        store.write_whitening(default_whitening())
        store.write_array("vocabulary", world.vocabulary.to_array())
        store.set_meta("build_state", "building")
        store.write_settings(json.loads(json.dumps(settings)))
        cam = store.add_camera(WIDTH, HEIGHT, K, "synthetic")
        seen = {}
        with store.batch():
            for i, T in enumerate(poses, start=1):
                ids, f = world.features(T)
                seen[i] = (ids, f.keypoints_px)
                store.add_image(ImageRecord(i, f"images/{i:06d}.png", WIDTH, HEIGHT, cam, f"synthetic:{i}", "-", T),
                                f, world.words[ids])
            edges = []
            n_cols = len(np.unique(np.round(world.points_w[:, 0], 9)))
            for a, b in pairs:
                a, b = min(a, b), max(a, b)
                ia, xa = seen[a]
                ib, xb = seen[b]
                s = shifted.get((a, b), 0)
                pos_b = {int(p): k for k, p in enumerate(ib)}
                ka = [k for k, p in enumerate(ia) if int(p) + s in pos_b
                      and (int(p) % n_cols) + s < n_cols]  # the shift stays on the same grid row
                kb = [pos_b[int(ia[k]) + s] for k in ka]
                if (a, b) in inlier_limit:
                    keep = np.linspace(0, len(ka) - 1, inlier_limit[(a, b)]).round().astype(int)
                    ka, kb = [ka[k] for k in keep], [kb[k] for k in keep]
                inl = np.column_stack([ka, kb]).astype(np.int64)
                H = fit_homography_dlt(xa[ka], xb[kb])
                store.add_pair_result(a, b, 1.0, len(inl), TwoViewGeometry(a, b, inl, H / H[2, 2], CONFIG_PLANAR, 0.0),
                                      "verified")
                edges.append((a, b, len(inl), 1.0 / len(inl)))
        store.write_graph_edges(edges)
        store.finish_writing()
    finally:
        store.close()
    return out_dir


def grid_database(out_dir, nx=40, ny=25, step_m=0.02, seed=0):
    """``nx * ny`` views on a grid (rolled and tilted a little at random), each paired with
    its grid neighbours; returns ``(world, poses)``."""
    rng = np.random.default_rng(seed)
    poses, where = [], {}
    for j in range(ny):
        for i in range(nx):
            poses.append(camera_pose(i * step_m, j * step_m, 0.3 + rng.uniform(-0.02, 0.02), rng.uniform(-20, 20),
                                     rng.uniform(-5, 5), rng.uniform(-5, 5)))
            where[(i, j)] = len(poses)
    pairs = []
    for (i, j), a in where.items():
        for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
            b = where.get((i + di, j + dj))
            if b is not None:
                pairs.append((a, b))
    world = PlaneWorld((-0.25, nx * step_m + 0.25), (-0.2, ny * step_m + 0.2), seed=seed)
    write_database(out_dir, world, poses, pairs)
    return world, poses
