"""PyBullet workspace: scenes (TOML data) and the eye-in-hand camera simulator.

``scene`` is pure data and geometry (no PyBullet); ``simulator`` owns the PyBullet
clients, with the arm (``arm``), its inverse kinematics (``ik``) and the renderers
(``renderer``) beside it; ``kinematics`` is the arm alone for planners. Scenes live in
``datasets/scenes/*.toml``, textures in ``datasets/textures``.
"""

from relaynav.sim.scene import (Block, Lighting, Scene, SweepRegion, Table, list_scenes,
                                load_scene, sample_visible_points, sweep_pose)
from relaynav.sim.arm import CAMERA_OFFSET_LINK6_M, T_LINK6_CAM
from relaynav.sim.renderer import egl_plugin_path
from relaynav.sim.simulator import Frame, Simulator, TwistResult

__all__ = [
    "Block", "Lighting", "Scene", "SweepRegion", "Table", "list_scenes", "load_scene",
    "sample_visible_points", "sweep_pose",
    "CAMERA_OFFSET_LINK6_M", "T_LINK6_CAM", "Frame", "Simulator", "TwistResult",
    "egl_plugin_path",
]
