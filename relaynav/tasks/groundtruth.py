"""Ground truth of the tracked features in a simulated run: EVALUATION ONLY.

Nothing the servo sees comes from here. A feature's physical point is the back-projection
of its position in the image it was defined in (the goal image; for the optimal relay
path, its source image) through that view's rendered depth; at each step its true image
position is the projection of that point from the camera's true pose, or NaN where the
point is behind the camera, outside the image, or hidden by the scene (the rendered depth
there is nearer than the point).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.geometry.camera import project_points, to_homogeneous

#: a point is hidden when the rendered depth at its pixel is nearer by more than this
#: fraction of its depth (plus OCCLUSION_MIN_M): the renderer's depth is exact to ~1e-4 m.
OCCLUSION_FRACTION = 0.01
OCCLUSION_MIN_M = 0.003


def sample_depth(depth_m: np.ndarray, x_px: np.ndarray) -> np.ndarray:
    """(n,) bilinear samples of an (H, W) depth image at (n, 2) pixel positions (NaN outside)."""
    h, w = depth_m.shape
    x = np.asarray(x_px, dtype=float)
    u, v = x[:, 0], x[:, 1]
    ok = (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1) & np.isfinite(u) & np.isfinite(v)
    out = np.full(len(x), np.nan)
    u0 = np.clip(np.floor(u[ok]).astype(int), 0, w - 2)
    v0 = np.clip(np.floor(v[ok]).astype(int), 0, h - 2)
    fu, fv = u[ok] - u0, v[ok] - v0
    d = depth_m.astype(float)
    out[ok] = ((1 - fu) * (1 - fv) * d[v0, u0] + fu * (1 - fv) * d[v0, u0 + 1]
               + (1 - fu) * fv * d[v0 + 1, u0] + fu * fv * d[v0 + 1, u0 + 1])
    return out


def points_from_depth(K: np.ndarray, T_world_cam: np.ndarray, depth_m: np.ndarray, x_px: np.ndarray) -> np.ndarray:
    """(n, 3) world points of pixels ``x_px`` (n, 2) through a view's rendered depth (z, metres)."""
    z = sample_depth(depth_m, x_px)
    p_cam = (to_homogeneous(np.asarray(x_px, float)) @ np.linalg.inv(K).T) * z[:, None]
    return p_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


@dataclass(frozen=True, eq=False)
class FeatureTruth:
    """The physical points of a run's features, (n, 3) in the world (NaN: unknown)."""

    p_world: np.ndarray
    K: np.ndarray
    width_px: int
    height_px: int

    def true_positions(self, T_world_cam: np.ndarray, depth_m: np.ndarray | None = None) -> np.ndarray:
        """(n, 2) true pixel positions from ``T_world_cam``; NaN where not visible (module doc)."""
        x, z = project_points(self.K, T_world_cam, self.p_world)
        ok = np.isfinite(z) & (z > 0) & np.all(np.isfinite(x), axis=1)
        ok &= (x[:, 0] >= -0.5) & (x[:, 0] <= self.width_px - 0.5) & (x[:, 1] >= -0.5) & (x[:, 1] <= self.height_px - 0.5)
        if depth_m is not None:
            d = sample_depth(depth_m, np.where(ok[:, None], x, np.nan))
            ok &= ~(d < z - np.maximum(OCCLUSION_FRACTION * z, OCCLUSION_MIN_M))
        return np.where(ok[:, None], x, np.nan)


__all__ = ["FeatureTruth", "points_from_depth", "sample_depth"]
