"""PyBullet workspace: scenes (TOML data) and the eye-in-hand camera simulator.

``scene`` is pure data and geometry (no PyBullet); ``simulator`` owns the PyBullet
clients. Scenes live in ``datasets/scenes/*.toml``, textures in ``datasets/textures``.
"""

from relaynav.sim.scene import (Block, Lighting, Scene, SweepRegion, Table, list_scenes,
                                load_scene, sample_visible_points, sweep_pose)
from relaynav.sim.simulator import (CAMERA_OFFSET_LINK6_M, T_LINK6_CAM, Frame, Simulator,
                                    TwistResult, egl_plugin_path, pose_error, se3_exp)

__all__ = [
    "Block", "Lighting", "Scene", "SweepRegion", "Table", "list_scenes", "load_scene",
    "sample_visible_points", "sweep_pose",
    "CAMERA_OFFSET_LINK6_M", "T_LINK6_CAM", "Frame", "Simulator", "TwistResult",
    "egl_plugin_path", "pose_error", "se3_exp",
]
