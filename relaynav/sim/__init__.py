"""PyBullet workspace: scenes (TOML data) and the eye-in-hand camera simulator.

``scene`` is pure data and geometry (no PyBullet); ``simulator`` owns the PyBullet
clients, with the arm (``arm``), its inverse kinematics (``ik``) and the renderers
(``renderer``) beside it; ``kinematics`` is the arm alone for planners. The built-in
scenes ship with the package (``relaynav/datasets/scenes/*.toml``, textures in
``relaynav/datasets/textures``); :func:`load_scene` also takes a scene file's path.

The names below are imported on first use, so that ``relaynav.sim.scene`` (and what
uses only it, e.g. the image database) does not load PyBullet.
"""

from importlib import import_module

_HOMES = {
    "relaynav.sim.scene": ("Block", "Lighting", "Scene", "SweepRegion", "Table", "list_scenes", "load_scene",
                           "sample_visible_points", "sweep_pose"),
    "relaynav.sim.arm": ("CAMERA_OFFSET_LINK6_M", "T_LINK6_CAM"),
    "relaynav.sim.renderer": ("egl_plugin_path",),
    "relaynav.sim.simulator": ("Frame", "Simulator", "TwistResult"),
}
_HOME_OF = {name: module for module, names in _HOMES.items() for name in names}

__all__ = sorted(_HOME_OF)


def __getattr__(name: str):
    module = _HOME_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'relaynav.sim' has no attribute {name!r}")
    return getattr(import_module(module), name)


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
