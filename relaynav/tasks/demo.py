"""The demo task: a relay run on the default scene between views that share no feature.

``relaynav demo`` is :func:`demo_database` (build once, then reuse from the cache) and
:func:`demo_task_config` run with :func:`relaynav.tasks.relay.run_relay_task`.
"""

from __future__ import annotations

import os
from pathlib import Path

#: The demo task: goal view low over one end of the poster, start over the other end
#: (``sweep_pose`` parameters: offset u, offset v, distance, tilt, azimuth, roll).
DEMO_GOAL = (0.0, -0.19, 0.3, 0.0, 0.0, 0.0)
DEMO_START = (0.0, 0.2, 0.3, 0.0, 0.0, 0.0)
DEMO_SCENE = "poster-wall"


def default_cache() -> Path:
    """The cache directory: ``$RELAYNAV_CACHE`` or ``~/.cache/relaynav``."""
    return Path(os.environ.get("RELAYNAV_CACHE", Path.home() / ".cache" / "relaynav"))


def demo_poses():
    """``(goal_pose (6,), displacement (6,))`` of the demo task: metres and degrees."""
    import numpy as np

    from relaynav.geometry.camera import invert_pose
    from relaynav.geometry.rotations import rotvec_from_matrix
    from relaynav.sim.scene import load_scene, sweep_pose

    scene = load_scene(DEMO_SCENE)
    T_goal = sweep_pose(scene, *DEMO_GOAL)
    T_start = sweep_pose(scene, *DEMO_START)
    T_gs = invert_pose(T_goal) @ T_start
    disp = np.concatenate([T_gs[:3, 3], np.rad2deg(rotvec_from_matrix(T_gs[:3, :3]))])
    goal6 = np.concatenate([T_goal[:3, 3], np.rad2deg(rotvec_from_matrix(T_goal[:3, :3]))])
    return tuple(float(v) for v in goal6), tuple(float(v) for v in disp)


def demo_task_config(k_error: float = 0.0, seed: int = 0):
    """The :class:`~relaynav.tasks.config.TaskConfig` of the demo (xArm6, image features)."""
    from relaynav.tasks.config import TaskConfig

    goal6, disp = demo_poses()
    return TaskConfig(scene=DEMO_SCENE, displacement=disp, goal_pose=goal6, robot="xarm6", features="image",
                      k_error=k_error, seed=seed, max_time_s=60.0)


def demo_database(cache: Path | None = None, count: int = 150, seed: int = 0, progress: bool = True):
    """``(db_dir, reused)``: the demo's sweep database in the cache, built (or resumed) if needed."""
    from relaynav.database.build import BuildConfig, build_database
    from relaynav.database.sources import SweepSource
    from relaynav.database.store import DatabaseStore
    from relaynav.errors import DatabaseError

    db_dir = (cache or default_cache()) / f"db-{DEMO_SCENE}-{count}-seed{seed}"
    if (db_dir / "database.sqlite").exists():
        try:
            with DatabaseStore(db_dir) as st:
                if st.get_meta("build_state") == "complete":
                    return db_dir, True
        except DatabaseError:
            pass
    src = SweepSource(DEMO_SCENE, count=count, seed=seed)
    try:
        build_database(src, db_dir, BuildConfig(), resume=(db_dir / "database.sqlite").exists(), progress=progress)
    finally:
        src.close()
    return db_dir, False


__all__ = ["DEMO_GOAL", "DEMO_SCENE", "DEMO_START", "default_cache", "demo_database", "demo_poses",
           "demo_task_config"]
