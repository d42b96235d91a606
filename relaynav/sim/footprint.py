"""Footprints of camera views on the scene's reference plane (ground truth for evaluation).

Used to say whether two views can share a feature at all: the share of one view's plane
footprint that the other view sees. Pure geometry from poses and K; never used online.
"""

from __future__ import annotations

import numpy as np

from relaynav.geometry.camera import project_points


def plane_points_in_view(scene, T_world_cam: np.ndarray, K: np.ndarray, width_px: int, height_px: int,
                         n: int = 2000, seed: int = 0) -> np.ndarray:
    """(k, 3) points of the reference plane (poster) seen by the view, uniform in its image."""
    rng = np.random.default_rng(seed)
    x = rng.uniform([0, 0], [width_px - 1, height_px - 1], size=(n, 2))
    rays = np.column_stack([x, np.ones(n)]) @ np.linalg.inv(K).T @ T_world_cam[:3, :3].T
    c = T_world_cam[:3, 3]
    nrm, p0 = scene.plane_normal_world, scene.plane_point_world
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (nrm @ (p0 - c)) / (rays @ nrm)
    p = c + rays * s[:, None]
    d = p - p0
    inside = (s > 0) & (np.abs(d @ scene.plane_u_world) <= scene.plane_size_m[0] / 2) \
        & (np.abs(d @ scene.plane_v_world) <= scene.plane_size_m[1] / 2)
    return p[inside]


def view_overlap(scene, T_world_a: np.ndarray, T_world_b: np.ndarray, K: np.ndarray, width_px: int,
                 height_px: int, n: int = 2000) -> float:
    """Share of view a's poster footprint that view b sees (0: nothing in common)."""
    p = plane_points_in_view(scene, T_world_a, K, width_px, height_px, n)
    if len(p) == 0:
        return 0.0
    x, z = project_points(K, T_world_b, p)
    ok = (z > 0) & (x[:, 0] >= 0) & (x[:, 0] <= width_px - 1) & (x[:, 1] >= 0) & (x[:, 1] <= height_px - 1)
    return float(np.mean(ok))
