"""Ground truth from stored poses and the scene geometry: EVALUATION AND TESTS ONLY.

Nothing on-line (build, retrieval, query) imports this module: it reads the poses that a
sweep stores for evaluation.

- :func:`plane_collineation`: ``G_a_b`` with ``x_a ~ G x_b`` for points of the scene's
  reference plane, from the two poses and K;
- :func:`footprint_masks`: the part of the poster each view sees, rasterized on the
  poster (a grid of ``cell_m``), from which :func:`overlap_matrix` gives the IoU of every
  pair of views (occlusion by blocks ignored: the default scene has none).
"""

from __future__ import annotations

import cv2
import numpy as np

from relaynav.geometry.camera import invert_pose
from relaynav.sim.scene import Scene


def plane_collineation(scene: Scene, K_a: np.ndarray, T_world_a: np.ndarray,
                       K_b: np.ndarray, T_world_b: np.ndarray) -> np.ndarray:
    """(3, 3) ``G_a_b``: ``x_a ~ G x_b`` for pixels of points on the reference plane.

    ``G = K_a (R + t n^T / d) K_b^-1`` with ``(R, t)`` = pose of b seen from a and the
    plane ``n^T X_b = d`` in camera b's frame. Normalized to Frobenius norm 1.
    """
    T_a_b = invert_pose(T_world_a) @ T_world_b
    R, t = T_a_b[:3, :3], T_a_b[:3, 3]
    T_b_world = invert_pose(T_world_b)
    n_b = T_b_world[:3, :3] @ scene.plane_normal_world
    p_b = T_b_world[:3, :3] @ scene.plane_point_world + T_b_world[:3, 3]
    d = float(n_b @ p_b)
    G = K_a @ (R + np.outer(t, n_b) / d) @ np.linalg.inv(K_b)
    return G / np.linalg.norm(G)


def _plane_coords(scene: Scene, K: np.ndarray, T_world_cam: np.ndarray, x_px: np.ndarray) -> np.ndarray:
    """(n, 2) poster (u, v) coordinates [m] of the pixel rays' hits on the plane (nan: miss)."""
    rays = np.c_[x_px, np.ones(len(x_px))] @ np.linalg.inv(K).T @ T_world_cam[:3, :3].T
    o = T_world_cam[:3, 3]
    n = scene.plane_normal_world
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((scene.plane_point_world - o) @ n) / (rays @ n)
    p = o + t[:, None] * rays - scene.plane_point_world
    uv = np.c_[p @ scene.plane_u_world, p @ scene.plane_v_world]
    uv[~(t > 0)] = np.nan
    return uv


def footprint_masks(scene: Scene, K: np.ndarray, poses: np.ndarray, width: int, height: int,
                    cell_m: float = 0.004) -> np.ndarray:
    """(n_views, rows, cols) bool: poster cells seen by each view (image border sampled)."""
    su, sv = scene.plane_size_m
    cols, rows = int(np.ceil(su / cell_m)), int(np.ceil(sv / cell_m))
    k = 16
    t = np.linspace(0.0, 1.0, k, endpoint=False)
    W, H = width - 1.0, height - 1.0
    border = np.concatenate([np.c_[t * W, np.zeros(k)], np.c_[np.full(k, W), t * H],
                             np.c_[W - t * W, np.full(k, H)], np.c_[np.zeros(k), H - t * H]])
    out = np.zeros((len(poses), rows, cols), bool)
    for i, T in enumerate(poses):
        uv = _plane_coords(scene, K, T, border)
        if np.any(~np.isfinite(uv)):
            continue  # a view above the horizon: not in the sweep region
        px = np.c_[(uv[:, 0] + su / 2) / cell_m, (uv[:, 1] + sv / 2) / cell_m]
        m = np.zeros((rows, cols), np.uint8)
        cv2.fillPoly(m, [np.round(px * 16).astype(np.int32)], 1, shift=4)
        out[i] = m.astype(bool)
    return out


def overlap_matrix(masks_a: np.ndarray, masks_b: np.ndarray | None = None) -> np.ndarray:
    """(n_a, n_b) IoU of footprint masks (``masks_b`` defaults to ``masks_a``)."""
    a = masks_a.reshape(len(masks_a), -1).astype(np.float32)
    b = a if masks_b is None else masks_b.reshape(len(masks_b), -1).astype(np.float32)
    inter = a @ b.T
    union = a.sum(1)[:, None] + b.sum(1)[None, :] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / union, 0.0)
