"""Rendering with PyBullet: which renderer, its exact intrinsics, its matrices.

EGL (hardware OpenGL path, here Mesa's software rasterizer) when its plugin loads, else
PyBullet's TinyRenderer. Their principal points differ (measured, see
:data:`PRINCIPAL_POINT_OFFSET_PX` and ``tests/test_sim.py``): use the K of the renderer
actually used (:func:`renderer_intrinsics`, :attr:`Simulator.K`).

Only one PyBullet client per process may own the EGL plugin (:func:`choose_renderer`,
:func:`release_renderer`).
"""

from __future__ import annotations

import pkgutil
import warnings

import numpy as np

from relaynav.errors import SimulationError
from relaynav.geometry.camera import intrinsics_from_fov
from relaynav.sim.native_output import native_output_quiet
from relaynav.sim.native_output import pybullet as pb
from relaynav.sim.scene import Lighting, Scene

#: Principal point of each renderer as (W/2 + dx, H/2 + dy) in OpenCV pixels (centre of
#: the top-left pixel at (0, 0)). EGL is the textbook ((W-1)/2, (H-1)/2); the TinyRenderer
#: is shifted (measured with rendered markers, < 0.1 px mean residual; see tests).
PRINCIPAL_POINT_OFFSET_PX = {"egl": (-0.5, -0.5), "tiny": (0.0, -1.0)}

#: Client id of the one open client that uses EGL (see :func:`choose_renderer`).
_EGL_OWNER: int | None = None


def renderer_intrinsics(scene: Scene, renderer_name: str, width: int, height: int) -> np.ndarray:
    """(3, 3) exact K of a renderer ("egl" or "tiny") for ``scene``'s field of view at
    ``width`` x ``height`` (:data:`PRINCIPAL_POINT_OFFSET_PX`)."""
    dx, dy = PRINCIPAL_POINT_OFFSET_PX[renderer_name]
    return intrinsics_from_fov(width, height, scene.vfov_deg, width / 2 + dx, height / 2 + dy)


def renderer_with_intrinsics(scene: Scene, K, width: int, height: int, atol: float = 1e-6) -> str | None:
    """The renderer whose camera is ``K`` at ``width`` x ``height`` (e.g. a database's
    stored camera), or None: the renderers differ by half a pixel in the principal point."""
    for name in PRINCIPAL_POINT_OFFSET_PX:
        if np.allclose(renderer_intrinsics(scene, name, width, height), K, rtol=0, atol=atol):
            return name
    return None


def egl_plugin_path() -> str | None:
    """File of PyBullet's EGL renderer plugin, or None if this install has none."""
    loader = pkgutil.get_loader("eglRenderer")
    return loader.get_filename() if loader is not None else None




def choose_renderer(client: int, requested: str) -> str:
    """Renderer name ("egl" or "tiny") for ``client`` given ``requested`` ("auto", "egl",
    "tiny"); loads the EGL plugin into ``client`` when it is chosen.

    Must run before any body exists in ``client`` (else EGL images come out empty).
    Raises :class:`SimulationError` when "egl" is requested and cannot be had.
    """
    global _EGL_OWNER
    if requested == "tiny":
        return "tiny"
    if _EGL_OWNER is not None:
        why = ("PyBullet's EGL plugin shares its state between the clients of a process "
               "(closing or resetting one EGL client crashes or empties the others), so "
               "only one Simulator at a time may use it")
        if requested == "egl":
            raise SimulationError(f"renderer='egl' is already in use by another open "
                                  f"Simulator: {why}; close it or use renderer='tiny'")
        # stacklevel 3: the warning names the code that opened the Simulator.
        warnings.warn(f"EGL busy ({why}); this Simulator uses the TinyRenderer",
                      RuntimeWarning, stacklevel=3)
        return "tiny"
    path = egl_plugin_path()
    with native_output_quiet():
        plugin = (pb.loadPlugin(path, "_eglRendererPlugin", physicsClientId=client)
                  if path else -1)
    if plugin >= 0:
        _EGL_OWNER = client
        return "egl"
    if requested == "egl":
        raise SimulationError("renderer='egl' requested but PyBullet's EGL plugin "
                              f"could not be loaded (plugin file: {path})")
    return "tiny"


def release_renderer(client: int) -> None:
    """Forget ``client`` as the EGL owner (call before disconnecting it)."""
    global _EGL_OWNER
    if _EGL_OWNER == client:
        _EGL_OWNER = None


def projection_matrix(scene: Scene, width: int, height: int, client: int):
    """PyBullet's (OpenGL) projection matrix for ``scene``'s vertical fov and clip planes."""
    return pb.computeProjectionMatrixFOV(scene.vfov_deg, width / height, scene.near_m, scene.far_m,
                                         physicsClientId=client)


def view_matrix(T_world_cam: np.ndarray, client: int):
    """PyBullet's (OpenGL) view matrix of an optical-frame camera pose (4, 4)."""
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    # Optical frame -> OpenGL eye frame (x right, y up, z backwards): flip y and z.
    return pb.computeViewMatrix(t.tolist(), (t + R[:, 2]).tolist(), (-R[:, 1]).tolist(),
                                physicsClientId=client)


def render_view(client: int, renderer_name: str, width: int, height: int, view, projection,
                light: Lighting, near_m: float, far_m: float, with_segmentation: bool):
    """Render one image: ``(rgb (H, W, 3) uint8, depth_m (H, W) float32, segmentation)``.

    ``depth_m`` is metric depth along the optical axis, ``inf`` where nothing was hit;
    ``segmentation`` (H, W) int32 body ids (-1 background) when asked for, else None.
    """
    flags = 0 if with_segmentation else pb.ER_NO_SEGMENTATION_MASK
    # EGL renders print a banner on stdout (the first ones): silence them (~10 us).
    with native_output_quiet():
        _, _, rgba, depth_buffer, seg = pb.getCameraImage(
            width, height, view, projection,
            renderer=pb.ER_BULLET_HARDWARE_OPENGL if renderer_name == "egl" else pb.ER_TINY_RENDERER,
            lightDirection=light.direction_world.tolist(), lightColor=light.color.tolist(),
            lightAmbientCoeff=light.ambient, lightDiffuseCoeff=light.diffuse,
            lightSpecularCoeff=light.specular, shadow=int(light.shadows), flags=flags,
            physicsClientId=client)
    rgb = np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3])
    d = np.asarray(depth_buffer, dtype=np.float64).reshape(height, width)
    # OpenGL depth buffer -> metric z: z = far*near / (far - (far - near) * depth).
    depth_m = (far_m * near_m / (far_m - (far_m - near_m) * d)).astype(np.float32)
    depth_m[d >= 1.0 - 1e-7] = np.inf
    segmentation = None
    if with_segmentation:
        segmentation = np.asarray(seg, dtype=np.int32).reshape(height, width)
        # Low 24 bits hold the body id, the rest the link index (+1).
        segmentation = np.where(segmentation >= 0, segmentation & ((1 << 24) - 1), -1)
    return rgb, depth_m, segmentation
