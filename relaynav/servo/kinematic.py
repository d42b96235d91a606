"""A free-flying camera without a simulator: the kinematic ground truth of the servo.

It integrates the commanded twist exactly (exponential map of SE(3), twist constant over
a period) and projects known points with the true intrinsics. Used by the ``ideal``
feature mode's fast tests and benchmarks, where rendering would only add time.
"""

from __future__ import annotations

import numpy as np

from relaynav.geometry.camera import project_points
from relaynav.geometry.se3 import se3_exp


class KinematicCamera:
    """A camera pose ``T_world_cam`` moved by body twists; no joints, no limits."""

    joint_names = ()

    def __init__(self, T_world_cam: np.ndarray):
        self._T = np.array(T_world_cam, dtype=float)

    def T_world_cam(self) -> np.ndarray:
        return self._T.copy()

    def apply_camera_twist(self, twist_cam: np.ndarray, dt_s: float):
        self._T = self._T @ se3_exp(twist_cam, dt_s)
        return None

    def normalized_joints(self):
        return None

    def at_joint_limit(self, tol: float = 1e-3) -> bool:
        return False

    def in_self_collision(self) -> bool:
        return False


class IdealFeatures:
    """Projections of known world points (n, 3) with the true K, plus optional noise.

    A point is valid while it is in front of the camera and inside the image.
    """

    def __init__(self, p_world: np.ndarray, K_true: np.ndarray, width_px: int, height_px: int,
                 noise_px: float = 0.0, seed: int = 0):
        self.p_world = np.asarray(p_world, dtype=float)
        self.K = np.asarray(K_true, dtype=float)
        self.width_px, self.height_px = width_px, height_px
        self.noise_px = noise_px
        self.rng = np.random.default_rng(seed)
        self.name = "ideal"

    def measure(self, T_world_cam: np.ndarray, frame=None, t_s=None):
        x, z = project_points(self.K, T_world_cam, self.p_world)
        if self.noise_px > 0:
            x = x + self.rng.normal(scale=self.noise_px, size=x.shape)
        valid = (z > 0) & np.all(np.isfinite(x), axis=1)
        valid &= (x[:, 0] >= -0.5) & (x[:, 0] <= self.width_px - 0.5)
        valid &= (x[:, 1] >= -0.5) & (x[:, 1] <= self.height_px - 0.5)
        x = np.where(valid[:, None], x, np.nan)
        return x, valid
