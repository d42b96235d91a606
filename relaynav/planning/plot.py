"""Figures of a plan: image trajectories (paper fig. 6a style) and the camera path in 3D."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_plan(plan, path_png: str | Path, width_px: int, height_px: int, steps: int = 101,
              title: str = "Planned image trajectories") -> Path:
    """Write a PNG with the planned image trajectories and the camera path in the goal frame.

    Start points are marked with circles, goal points with crosses; the image border is drawn.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.linspace(0.0, 1.0, steps)
    x = plan.points(t)
    T = plan.camera_pose(t)
    fig = plt.figure(figsize=(12, 5.6))
    ax = fig.add_subplot(1, 2, 1)
    ax.add_patch(plt.Rectangle((0, 0), width_px, height_px, fill=False, color="k", lw=1))
    for i in range(x.shape[1]):
        ax.plot(x[:, i, 0], x[:, i, 1], "-", lw=0.8, color="tab:blue" if i < 1000 else None)
    ax.plot(plan.x_start_px[:, 0], plan.x_start_px[:, 1], "o", ms=4, mfc="none", color="tab:green", label="start")
    ax.plot(plan.x_goal_px[:, 0], plan.x_goal_px[:, 1], "x", ms=5, color="tab:red", label="goal")
    ax.set_xlim(min(-20, np.nanmin(x[..., 0]) - 20), max(width_px + 20, np.nanmax(x[..., 0]) + 20))
    ax.set_ylim(max(height_px + 20, np.nanmax(x[..., 1]) + 20), min(-20, np.nanmin(x[..., 1]) - 20))
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.set_title(title)
    ax.legend(loc="upper right")

    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    c = T[:, :3, 3]
    ax3.plot(c[:, 0], c[:, 1], c[:, 2], "-", color="tab:blue", label="camera centre")
    ax3.scatter(*c[0], color="tab:green", label="start")
    ax3.scatter(*c[-1], color="tab:red", label="goal")
    L = 0.1 * max(np.linalg.norm(c[0]), plan.d_goal * 0.5)
    for k in np.linspace(0, steps - 1, 6).astype(int):
        for axis, col in zip(range(3), ("r", "g", "b")):
            e = T[k, :3, axis] * L
            ax3.plot([c[k, 0], c[k, 0] + e[0]], [c[k, 1], c[k, 1] + e[1]], [c[k, 2], c[k, 2] + e[2]], col, lw=1)
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")
    ax3.set_zlabel("z (m)")
    ax3.set_title("Camera path in the goal camera frame")
    ax3.legend(loc="upper left")
    fig.tight_layout()
    path_png = Path(path_png)
    path_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path_png, dpi=110)
    plt.close(fig)
    return path_png
