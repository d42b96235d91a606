"""Synthetic scenes with known K, points and poses: the ground truth of spec section 7.

Frames: the goal camera frame ``F^f`` is the reference; a scene holds points expressed
in it, the reference plane ``n^T X_f = d^f`` and the start camera pose ``T_goal_start``
(pose of the start camera in the goal frame). The ideal camera path is computed here
independently of the planner (scipy's Slerp for the rotation, linear interpolation of
the centre), so tests can compare the two.

Self-calibration's ground truth: :func:`sweep_pose` (random views of the world plane
``z = 0``) and :func:`plane_collineations` (their collineations to view 0, by DLT on
noisy pixels).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from relaynav.errors import DegenerateGeometryError
from relaynav.geometry.camera import intrinsics_from_fov, invert_pose, make_pose, project_points
from relaynav.geometry.homography import fit_homography_dlt
from relaynav.geometry.self_calibration.model import check_image_size


@dataclass(frozen=True)
class SyntheticScene:
    """A scene in the goal camera frame.

    K : (3, 3) true intrinsics; width_px, height_px: image size.
    p_goal : (n, 3) points in the goal camera frame (metres).
    on_plane : (n,) bool, points on the reference plane.
    n_goal : (3,) unit plane normal in the goal frame; d_goal_m its distance.
    T_goal_start : (4, 4) pose of the start camera in the goal frame.
    """

    K: np.ndarray
    width_px: int
    height_px: int
    p_goal: np.ndarray
    on_plane: np.ndarray
    n_goal: np.ndarray
    d_goal_m: float
    T_goal_start: np.ndarray

    def project(self, T_goal_cam: np.ndarray):
        """(n, 2) pixels and (n,) depths of the points seen from ``T_goal_cam``."""
        return project_points(self.K, T_goal_cam, self.p_goal)

    @property
    def x_goal_px(self) -> np.ndarray:
        return self.project(np.eye(4))[0]

    @property
    def x_start_px(self) -> np.ndarray:
        return self.project(self.T_goal_start)[0]


def ideal_camera_pose(T_goal_start: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(m, 4, 4) poses on the optimal path at path parameters ``q`` (m,): 0 start, 1 goal.

    Rotation by spherical linear interpolation (the geodesic), centre on the straight line.
    """
    q = np.atleast_1d(np.asarray(q, dtype=float))
    rots = Rotation.from_matrix(np.stack([T_goal_start[:3, :3], np.eye(3)]))
    R = Slerp([0.0, 1.0], rots)(q).as_matrix()
    T = np.tile(np.eye(4), (len(q), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = (1.0 - q)[:, None] * T_goal_start[:3, 3]
    return T


def make_scene(seed: int = 0, *, n_plane: int = 30, n_off: int = 10, d_goal_m: float = 1.0,
               tilt_deg: float = 20.0, rotation_deg: float | None = None,
               translation_m: float | None = None, rotvec_deg=None, t_start_m=None,
               width_px: int = 640, height_px: int = 480, vfov_deg: float = 60.0,
               relief_m: float = 0.25, max_tries: int = 200) -> SyntheticScene:
    """A random scene: a tilted plane at ``d_goal_m``, off-plane points, a start pose.

    The start pose is ``(rotvec_deg, t_start_m)`` if given (rotation vector in degrees
    and start camera centre in the goal frame), otherwise random with the given angle and
    distance. Points are drawn so that they are visible (inside the image, in front) in
    both views; the start pose is re-drawn until at least the requested points are.
    """
    rng = np.random.default_rng(seed)
    K = intrinsics_from_fov(width_px, height_px, vfov_deg)
    Kinv = np.linalg.inv(K)
    for _ in range(max_tries):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        n = np.array([0.0, 0.0, 1.0])
        tilt = np.deg2rad(tilt_deg) * rng.uniform(0, 1)
        n = Rotation.from_rotvec(tilt * axis).apply(n) if tilt_deg else n
        if rotvec_deg is not None:
            rv = np.deg2rad(np.asarray(rotvec_deg, dtype=float))
        else:
            ang = np.deg2rad(rotation_deg if rotation_deg is not None else rng.uniform(10, 170))
            u = rng.normal(size=3)
            # Keep most rotations about the optical axis: large tilts lose the plane.
            u[2] += 2.0 * np.sign(u[2] or 1.0)
            rv = ang * u / np.linalg.norm(u)
        R_goal_start = Rotation.from_rotvec(rv).as_matrix()
        if t_start_m is not None:
            c = np.asarray(t_start_m, dtype=float)
        else:
            dist = translation_m if translation_m is not None else rng.uniform(0.05, 0.5) * d_goal_m
            v = rng.normal(size=3)
            c = dist * v / np.linalg.norm(v)
        T_gs = make_pose(R_goal_start, c)
        # Rays of the goal image hit the plane: planar points.
        m = 4 * (n_plane + n_off) + 50
        x = rng.uniform([20, 20], [width_px - 20, height_px - 20], size=(m, 2))
        rays = np.column_stack([x, np.ones(m)]) @ Kinv.T
        depth_plane = d_goal_m / (rays @ n)
        P = rays * depth_plane[:, None]
        off = np.zeros(m, dtype=bool)
        off[n_plane * 2:] = True
        # Off-plane points: in front of the plane by up to relief_m.
        P[off] = rays[off] * (depth_plane[off] - rng.uniform(0.3, 1.0, off.sum()) * relief_m)[:, None]
        ok_goal = P[:, 2] > 0.05
        xs, zs = project_points(K, T_gs, P)
        ok = ok_goal & (zs > 0.05) & np.all(np.isfinite(xs), axis=1)
        ok &= (xs[:, 0] > 5) & (xs[:, 0] < width_px - 5) & (xs[:, 1] > 5) & (xs[:, 1] < height_px - 5)
        idx_p = np.flatnonzero(ok & ~off)[:n_plane]
        idx_o = np.flatnonzero(ok & off)[:n_off]
        if len(idx_p) == n_plane and len(idx_o) == n_off:
            idx = np.concatenate([idx_p, idx_o])
            on = np.zeros(len(idx), dtype=bool)
            on[:n_plane] = True
            return SyntheticScene(K=K, width_px=width_px, height_px=height_px, p_goal=P[idx],
                                  on_plane=on, n_goal=n, d_goal_m=d_goal_m, T_goal_start=T_gs)
        if rotvec_deg is not None and t_start_m is not None:
            continue  # fixed pose: only the points are re-drawn
    raise ValueError("could not draw a scene with enough points visible in both views; "
                     "reduce the rotation or the translation")


def perturb_intrinsics(K: np.ndarray, error: float, seed: int = 0) -> np.ndarray:
    """K with fx, fy, cx, cy each multiplied by 1 + error or 1 - error (signs from ``seed``)."""
    rng = np.random.default_rng(seed)
    s = rng.choice([-1.0, 1.0], size=4)
    K2 = np.array(K, dtype=float)
    K2[0, 0] *= 1 + s[0] * error
    K2[1, 1] *= 1 + s[1] * error
    K2[0, 2] *= 1 + s[2] * error
    K2[1, 2] *= 1 + s[3] * error
    return K2


# ------------------------------------------- views of one plane (self-calibration)

def sweep_pose(rng: np.random.Generator, distance_m=(0.35, 0.55), max_tilt_deg: float = 25.0,
               target_jitter_m: float = 0.05) -> np.ndarray:
    """``T_world_cam`` of a random workspace-sweep view of the plane ``z = 0`` (world).

    The camera looks at a point of the plane within ``target_jitter_m`` of the origin from
    a distance in ``distance_m``, its optical axis tilted from the plane normal by up to
    ``max_tilt_deg`` (uniform in angle, any azimuth), with any roll.
    """
    target = np.array([*rng.uniform(-target_jitter_m, target_jitter_m, 2), 0.0])
    dist = rng.uniform(*distance_m)
    tilt = np.deg2rad(rng.uniform(0.0, max_tilt_deg))
    az = rng.uniform(0, 2 * np.pi)
    d = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
    z = -d
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    roll = rng.uniform(0, 2 * np.pi)
    x = np.cos(roll) * x + np.sin(roll) * np.cross(z, x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = target + dist * d
    return T


def plane_collineations(K: np.ndarray, image_size, T_world_cams: Sequence[np.ndarray],
                        rng: np.random.Generator | None = None, noise_px: float = 0.0,
                        n_points: int = 60, margin_px: float = 10.0) -> list[np.ndarray]:
    """Collineations ``G_i_0`` of the plane ``z = 0`` from view 0 to views 1..m, by DLT.

    ``n_points`` pixels drawn uniformly in view 0 are back-projected onto the plane and
    projected into view i; those inside image i (at least 8) get Gaussian noise of
    ``noise_px`` in both images and :func:`~relaynav.geometry.homography.fit_homography_dlt`
    gives ``G_i_0``. Raises :class:`DegenerateGeometryError` if a view sees fewer than 8.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    W, H = check_image_size(image_size)
    T0 = T_world_cams[0]
    x0 = rng.uniform([margin_px, margin_px], [W - 1 - margin_px, H - 1 - margin_px], size=(n_points, 2))
    rays_cam = np.column_stack([x0, np.ones(n_points)]) @ np.linalg.inv(K).T
    rays = rays_cam @ T0[:3, :3].T
    lam = -T0[2, 3] / rays[:, 2]
    P = T0[:3, 3] + lam[:, None] * rays
    out = []
    for i, T in enumerate(T_world_cams[1:], start=1):
        xi, zi = project_points(K, T, P)
        ok = (zi > 0) & np.all(np.isfinite(xi), axis=1)
        ok &= (xi[:, 0] >= 0) & (xi[:, 0] <= W - 1) & (xi[:, 1] >= 0) & (xi[:, 1] <= H - 1)
        if ok.sum() < 8:
            raise DegenerateGeometryError(f"view {i} sees only {int(ok.sum())} of the plane points")
        a = x0[ok] + noise_px * rng.normal(size=(ok.sum(), 2))
        b = xi[ok] + noise_px * rng.normal(size=(ok.sum(), 2))
        out.append(fit_homography_dlt(a, b))
    return out


__all__ = ["SyntheticScene", "ideal_camera_pose", "make_scene", "perturb_intrinsics", "invert_pose",
           "sweep_pose", "plane_collineations"]
