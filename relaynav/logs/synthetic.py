"""A synthetic servo run with known geometry, to test and demonstrate the log layer.

The camera looks down at points on the plane z = 0 and moves along a straight line from
the start to the goal while rolling about its optical axis; the executed path deviates
from the plan by a small known bump. Images are drawn with OpenCV (discs at the
projected points on a textured background).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.geometry.camera import intrinsics_from_fov, make_pose, project_points

__all__ = ["SyntheticRun", "make_synthetic_run", "write_synthetic_log"]


@dataclass(frozen=True, eq=False)
class SyntheticRun:
    """Per-step arrays of a synthetic run (shapes as in :class:`relaynav.logs.RunLog`)."""

    K: np.ndarray
    width: int
    height: int
    p_world: np.ndarray            # (n, 3)
    t_s: np.ndarray                # (m,)
    T_world_cam: np.ndarray        # (m, 4, 4) executed
    T_world_cam_planned: np.ndarray  # (m, 4, 4)
    T_world_link6: np.ndarray | None
    s_px: np.ndarray               # (m, n, 2) with NaN where lost
    s_star_px: np.ndarray          # (m, n, 2)
    s_goal_px: np.ndarray          # (n, 2)
    T_world_goal: np.ndarray       # (4, 4)
    v_cam: np.ndarray              # (m, 3)
    w_cam: np.ndarray              # (m, 3)
    q: np.ndarray | None           # (m, 6)
    q_norm: np.ndarray | None      # (m, 6)
    status: tuple[str, ...]        # (m,)
    controller: str = "synthetic"
    features: str = "points"

    @property
    def steps(self) -> int:
        return len(self.t_s)

    def image(self, k: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB image of step k."""
        import cv2

        H, W = self.height, self.width
        yy, xx = np.mgrid[0:H, 0:W]
        img = np.stack([(xx * 255 // max(W - 1, 1)), (yy * 255 // max(H - 1, 1)),
                        ((xx // 16 + yy // 16) % 2) * 60 + 90], axis=-1).astype(np.uint8)
        for u, v in self.s_px[k]:
            if np.isfinite(u) and np.isfinite(v):
                cv2.circle(img, (int(round(u)), int(round(v))), max(3, W // 80),
                           (255, 255, 255), -1, lineType=cv2.LINE_AA)
        return img


def _rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_synthetic_run(steps: int = 40, *, n_points: int = 6, width: int = 320,
                       height: int = 240, dt_s: float = 0.05, robot: bool = True,
                       lost: bool = True, seed: int = 0) -> SyntheticRun:
    """A run of ``steps`` steps from a start pose to the goal pose (seeded)."""
    rng = np.random.default_rng(seed)
    K = intrinsics_from_fov(width, height, 60.0)
    ang = np.linspace(0, 2 * np.pi, n_points, endpoint=False)
    p_world = np.column_stack([0.08 * np.cos(ang), 0.06 * np.sin(ang),
                               np.zeros(n_points)]) + rng.normal(0, 0.005, (n_points, 3))
    p_world[:, 2] = 0.0
    R_down = np.diag([1.0, -1.0, -1.0])   # optical z along -world z
    c_start, c_goal = np.array([0.12, -0.06, 0.65]), np.array([0.0, 0.0, 0.45])
    roll_start, roll_goal = np.deg2rad(25.0), 0.0
    lam = np.linspace(0.0, 1.0, steps)
    lam_smooth = 3 * lam**2 - 2 * lam**3
    bump = np.array([0.0, 0.0, 0.01]) * np.sin(np.pi * lam)[:, None]   # 1 cm off the chord
    T_plan, T_exec = [], []
    for k in range(steps):
        roll = roll_start + (roll_goal - roll_start) * lam_smooth[k]
        R = _rot_z(roll) @ R_down
        c = c_start + (c_goal - c_start) * lam_smooth[k]
        T_plan.append(make_pose(R, c))
        T_exec.append(make_pose(_rot_z(0.02 * np.sin(np.pi * lam[k])) @ R, c + bump[k]))
    T_plan, T_exec = np.array(T_plan), np.array(T_exec)
    T_goal = make_pose(_rot_z(roll_goal) @ R_down, c_goal)
    s_star = np.array([project_points(K, T, p_world)[0] for T in T_plan])
    s = np.array([project_points(K, T, p_world)[0] for T in T_exec])
    s = s + rng.normal(0.0, 0.2, s.shape)
    if lost and steps > 4:
        s[steps // 3: steps // 3 + 3, 0] = np.nan     # feature 0 lost for 3 steps
    s_goal = project_points(K, T_goal, p_world)[0]
    t_s = dt_s * np.arange(1, steps + 1)
    # Camera-frame velocities by finite differences of the executed poses.
    v_cam, w_cam = np.zeros((steps, 3)), np.zeros((steps, 3))
    for k in range(steps - 1):
        R0 = T_exec[k, :3, :3]
        v_cam[k] = R0.T @ (T_exec[k + 1, :3, 3] - T_exec[k, :3, 3]) / dt_s
        dR = R0.T @ T_exec[k + 1, :3, :3]
        angle = np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))
        axis = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
        if angle > 1e-12:
            w_cam[k] = axis / (2 * np.sin(angle)) * angle / dt_s
    q = q_norm = T_link6 = None
    if robot:
        lo = np.array([-6.28, -2.06, -3.93, -6.28, -1.69, -6.28])
        hi = np.array([6.28, 2.09, 0.19, 6.28, 3.14, 6.28])
        q = np.array([0.0, -0.3, -1.2, 0.0, 1.5, 0.0]) + np.outer(
            np.sin(np.pi * lam), [0.2, 0.3, -0.4, 0.1, 1.3, -0.2])
        q_norm = 2 * (q - lo) / (hi - lo) - 1
        T_link6_cam = make_pose(np.eye(3), [0.0, 0.0, 0.06])
        T_link6 = np.array([T @ np.linalg.inv(T_link6_cam) for T in T_exec])
    status = tuple(["running"] * (steps - 1) + ["converged"])
    return SyntheticRun(K=K, width=width, height=height, p_world=p_world, t_s=t_s,
                        T_world_cam=T_exec, T_world_cam_planned=T_plan, T_world_link6=T_link6,
                        s_px=s, s_star_px=s_star, s_goal_px=s_goal, T_world_goal=T_goal,
                        v_cam=v_cam, w_cam=w_cam, q=q, q_norm=q_norm, status=status)


def write_synthetic_log(path, run: SyntheticRun, *, images: bool = True, plan: bool = True,
                        config: dict | None = None, finish: bool = True, **writer_kw):
    """Write ``run`` with :class:`RunLogWriter`; returns the metrics written (or None)."""
    from relaynav.logs.writer import RunLogWriter

    cfg = config if config is not None else {
        "controller": run.controller, "gain": 0.5, "dt_s": float(run.t_s[1] - run.t_s[0]),
        "scene": {"name": "synthetic", "points": int(len(run.p_world))}}
    writer = RunLogWriter(path, config=cfg, K=run.K, width=run.width, height=run.height,
                          T_world_goal=run.T_world_goal, s_goal_px=run.s_goal_px,
                          controller=run.controller, features=run.features,
                          robot="xarm6" if run.q is not None else None,
                          joint_names=[f"joint{i}" for i in range(1, 7)] if run.q is not None
                          else None, **writer_kw)
    if plan:
        writer.log_plan(run.T_world_cam_planned, run.s_star_px, t_planned_s=run.t_s,
                        summary={"criterion": "straight line"})
    for k in range(run.steps):
        writer.log_step(
            run.t_s[k], T_world_cam=run.T_world_cam[k],
            T_world_link6=None if run.T_world_link6 is None else run.T_world_link6[k],
            s_px=run.s_px[k], s_star_px=run.s_star_px[k], v_cam=run.v_cam[k],
            w_cam=run.w_cam[k], q=None if run.q is None else run.q[k],
            q_norm=None if run.q_norm is None else run.q_norm[k],
            image_rgb=run.image(k) if images else None, status=run.status[k])
    if not finish:
        return writer
    return writer.finish(run.status[-1])
