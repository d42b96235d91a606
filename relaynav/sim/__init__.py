"""PyBullet workspace: scenes (TOML data) and the eye-in-hand camera simulator.

``scene`` is pure data and geometry (no PyBullet); ``simulator`` owns the PyBullet
clients. The built-in scenes ship with the package (``relaynav/datasets/scenes/*.toml``,
textures in ``relaynav/datasets/textures``); :func:`load_scene` also takes a scene file's path.

The names below are imported on first use, so that ``relaynav.sim.scene`` (and what
uses only it, e.g. the image database) does not load PyBullet.
"""

from importlib import import_module

_SCENE = ("Block", "Lighting", "Scene", "SweepRegion", "Table", "list_scenes", "load_scene",
          "sample_visible_points", "sweep_pose")
_SIMULATOR = ("CAMERA_OFFSET_LINK6_M", "T_LINK6_CAM", "Frame", "Simulator", "TwistResult",
              "egl_plugin_path", "pose_error", "se3_exp")

__all__ = [*_SCENE, *_SIMULATOR]


def __getattr__(name: str):
    if name in _SCENE:
        return getattr(import_module("relaynav.sim.scene"), name)
    if name in _SIMULATOR:
        return getattr(import_module("relaynav.sim.simulator"), name)
    raise AttributeError(f"module 'relaynav.sim' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
