"""Scene descriptions: TOML files parsed into frozen dataclasses.

The built-in scenes and their textures ship with the package (``relaynav/datasets/scenes``,
``relaynav/datasets/textures``, found through :mod:`importlib.resources`, so they work
from a wheel as from a clone); a scene file elsewhere is loaded by its path, its textures
looked up next to it first, then among the built-in ones.

A scene is pure data (no PyBullet here): a textured reference plane, optional plain
table and textured upright blocks, lighting, the camera, the home (goal) camera view
and the region a database sweep may cover. Every TOML key is documented in the scene
files themselves; :func:`load_scene` checks each one and rejects unknown keys, so a typo
fails loudly instead of silently falling back to a default.

Frames and units: ``world`` is the robot base frame (z up); metres, degrees in the files
and radians nowhere in them; camera poses ``T_world_cam`` are 4x4 matrices in the OpenCV
optical frame (z forward, x right, y down), ``p_world = T_world_cam @ p_cam``.
"""

from __future__ import annotations

import atexit
import contextlib
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from relaynav.errors import SimulationError
from relaynav.geometry.camera import intrinsics_from_fov, make_pose
from relaynav.geometry.se3 import skew


def _package_data_dir() -> Path:
    """The package's ``datasets`` folder as a file-system path (PyBullet loads textures by
    path): the folder itself for a normal install, a temporary copy for a zipped one."""
    data = resources.files("relaynav") / "datasets"
    if isinstance(data, Path):
        return data
    stack = contextlib.ExitStack()  # pragma: no cover - zipped installs only
    atexit.register(stack.close)
    return Path(stack.enter_context(resources.as_file(data)))


#: The built-in scenes and textures (package data).
DATASETS_DIR = _package_data_dir()
SCENES_DIR = DATASETS_DIR / "scenes"
TEXTURES_DIR = DATASETS_DIR / "textures"


def _frozen_array(x: Any, shape: tuple[int, ...]) -> np.ndarray:
    a = np.array(x, dtype=float).reshape(shape)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Lighting:
    """Light passed to ``getCameraImage``.

    ``direction_world`` (3,) points from the scene TOWARDS the light (unit length);
    ``color`` (3,) RGB in [0, 1]; ``ambient``, ``diffuse``, ``specular`` coefficients.
    """

    direction_world: np.ndarray
    color: np.ndarray
    ambient: float
    diffuse: float
    specular: float
    shadows: bool


@dataclass(frozen=True, eq=False)
class Table:
    """Plain (untextured) horizontal support: top at ``height_m``, ``size_m`` (2,) x/y extent."""

    height_m: float
    size_m: np.ndarray
    rgba: np.ndarray


@dataclass(frozen=True, eq=False)
class Block:
    """An upright textured box standing on the plane.

    ``T_world_block`` (4, 4): pose of the box centre (box axes = block frame axes);
    ``size_m`` (3,): full extent along the block's x, y, z (z = height). Each face maps
    its own patch of ``texture_path``, whose full width covers ``texture_extent_m``.
    """

    T_world_block: np.ndarray
    size_m: np.ndarray
    texture_path: Path
    texture_extent_m: float


@dataclass(frozen=True, eq=False)
class SweepRegion:
    """Ranges a database sweep may cover (see :func:`sweep_pose` for their meaning).

    ``offset_u_m``, ``offset_v_m``, ``distance_m``, ``roll_deg``: (2,) [min, max] ranges;
    ``tilt_max_deg``: largest angle between the optical axis and the plane's -normal.
    """

    offset_u_m: np.ndarray
    offset_v_m: np.ndarray
    distance_m: np.ndarray
    tilt_max_deg: float
    roll_deg: np.ndarray


@dataclass(frozen=True, eq=False)
class Scene:
    """A parsed, validated scene (all arrays read-only).

    Reference plane: centre ``plane_point_world`` (3,), unit normal
    ``plane_normal_world`` (3,) towards the camera side, in-plane unit axes
    ``plane_u_world`` and ``plane_v_world = normal x u`` (3,), extent ``plane_size_m``
    (2,) along u and v [m]; the texture's columns run along u and its rows along -v (the
    top row of the image file is at +v). ``T_world_home_cam`` (4, 4): the goal camera
    pose, optical frame. Camera: ``width_px``, ``height_px``, vertical fov
    ``vfov_deg``, clipping planes ``near_m``/``far_m``.
    """

    name: str
    description: str
    path: Path
    width_px: int
    height_px: int
    vfov_deg: float
    near_m: float
    far_m: float
    plane_point_world: np.ndarray
    plane_normal_world: np.ndarray
    plane_u_world: np.ndarray
    plane_v_world: np.ndarray
    plane_size_m: np.ndarray
    plane_texture_path: Path
    T_world_home_cam: np.ndarray
    lighting: Lighting
    sweep: SweepRegion
    table: Table | None = None
    blocks: tuple[Block, ...] = ()

    def nominal_K(self, width_px: int | None = None, height_px: int | None = None) -> np.ndarray:
        """(3, 3) intrinsics with the textbook centre ``((W-1)/2, (H-1)/2)``.

        The simulator's ``K`` is the exact one for its renderer (principal points differ
        by up to a pixel); use this only where no simulator exists.
        """
        return intrinsics_from_fov(width_px or self.width_px, height_px or self.height_px,
                                   self.vfov_deg)


# --------------------------------------------------------------------------- parsing

class _Reader:
    """Reads one TOML table, checking types, and reports unknown keys with the file name."""

    def __init__(self, table: dict, where: str):
        self.table, self.where, self.used = table, where, set()

    def _get(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.table:
            if default is ...:
                raise SimulationError(f"{self.where}: missing key '{key}'")
            return default
        return self.table[key]

    def number(self, key: str, lo: float | None = None, hi: float | None = None,
               default: Any = ...) -> float:
        v = self._get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise SimulationError(f"{self.where}: '{key}' must be a number, got {v!r}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise SimulationError(f"{self.where}: '{key}' = {v} is outside [{lo}, {hi}]")
        return float(v)

    def integer(self, key: str, lo: int) -> int:
        v = self._get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise SimulationError(f"{self.where}: '{key}' must be an integer >= {lo}, got {v!r}")
        return v

    def string(self, key: str, default: Any = ...) -> str:
        v = self._get(key, default)
        if not isinstance(v, str):
            raise SimulationError(f"{self.where}: '{key}' must be a string, got {v!r}")
        return v

    def boolean(self, key: str) -> bool:
        v = self._get(key)
        if not isinstance(v, bool):
            raise SimulationError(f"{self.where}: '{key}' must be true or false, got {v!r}")
        return v

    def vector(self, key: str, n: int) -> np.ndarray:
        v = self._get(key)
        if (not isinstance(v, list) or len(v) != n
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
            raise SimulationError(f"{self.where}: '{key}' must be a list of {n} numbers, got {v!r}")
        a = np.array(v, dtype=float)
        if not np.all(np.isfinite(a)):
            raise SimulationError(f"{self.where}: '{key}' has non-finite entries: {v!r}")
        return a

    def unit(self, key: str) -> np.ndarray:
        a = self.vector(key, 3)
        norm = np.linalg.norm(a)
        if norm < 1e-9:
            raise SimulationError(f"{self.where}: '{key}' must be a non-zero direction, got {a.tolist()}")
        return a / norm

    def range(self, key: str) -> np.ndarray:
        a = self.vector(key, 2)
        if a[0] > a[1]:
            raise SimulationError(f"{self.where}: '{key}' must be [min, max], got {a.tolist()}")
        return a

    def table_(self, key: str, optional: bool = False) -> "_Reader | None":
        v = self._get(key, None if optional else ...)
        if v is None:
            return None
        if not isinstance(v, dict):
            raise SimulationError(f"{self.where}: '[{key}]' must be a table, got {v!r}")
        return _Reader(v, f"{self.where} [{key}]")

    def finish(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            raise SimulationError(f"{self.where}: unknown key(s) {unknown}")


def _texture(r: _Reader, key: str, scene_dir: Path) -> Path:
    """A texture named in a scene file: next to the file (or relative to it, for a user's
    scene), else among the built-in textures."""
    name = r.string(key)
    for folder in dict.fromkeys((scene_dir, TEXTURES_DIR)):
        path = folder / name
        if path.is_file():
            return path
    raise SimulationError(f"{r.where}: texture '{name}' not found next to the scene file "
                          f"({scene_dir}) nor among the built-in textures ({TEXTURES_DIR})")


def _rotation_from_forward_right(forward: np.ndarray, right: np.ndarray, where: str) -> np.ndarray:
    """(3, 3) ``R_world_cam`` with columns (x right, y down, z forward)."""
    if abs(forward @ right) > 1e-6:
        raise SimulationError(f"{where}: 'forward_world' and 'right_world' must be orthogonal, "
                              f"their dot product is {forward @ right:.3g}")
    down = np.cross(forward, right)
    return np.column_stack([right, down, forward])


def list_scenes() -> list[str]:
    """Names (file stems) of the built-in scenes, sorted."""
    return sorted(p.stem for p in SCENES_DIR.glob("*.toml"))


def load_scene(name_or_path: str | Path) -> Scene:
    """Load and validate a built-in scene by name (see :func:`list_scenes`) or a scene file by path.

    Raises
    ------
    SimulationError
        Unknown scene (the message lists the available names), invalid TOML, or a
        missing, mistyped, out-of-range or unknown key (the message names file and key).
    """
    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or candidate.is_file():
        path = candidate
        if not path.is_file():
            raise SimulationError(f"scene file not found: {path}")
    else:
        path = SCENES_DIR / f"{name_or_path}.toml"
        if not path.is_file():
            raise SimulationError(f"unknown scene {str(name_or_path)!r}; available scenes: "
                                  f"{', '.join(list_scenes()) or '(none)'}")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise SimulationError(f"{path}: invalid TOML: {exc}") from exc
    return _parse_scene(data, path)


def _parse_scene(data: dict, path: Path) -> Scene:
    top = _Reader(data, str(path))
    name = top.string("name")
    description = top.string("description", "")

    cam = top.table_("camera")
    width, height = cam.integer("width_px", 8), cam.integer("height_px", 8)
    vfov = cam.number("vfov_deg", 1.0, 170.0)
    near, far = cam.number("near_m", 1e-4), cam.number("far_m", 1e-3)
    if far <= near:
        raise SimulationError(f"{cam.where}: far_m ({far}) must exceed near_m ({near})")
    cam.finish()

    pl = top.table_("plane")
    center = pl.vector("center_world_m", 3)
    normal = pl.unit("normal_world")
    u_axis = pl.unit("u_axis_world")
    if abs(normal @ u_axis) > 1e-6:
        raise SimulationError(f"{pl.where}: 'u_axis_world' must lie in the plane "
                              f"(dot with the normal is {normal @ u_axis:.3g})")
    size = pl.vector("size_m", 2)
    if np.any(size <= 0):
        raise SimulationError(f"{pl.where}: 'size_m' must be positive, got {size.tolist()}")
    plane_texture = _texture(pl, "texture", path.parent)
    pl.finish()

    tb = top.table_("table", optional=True)
    table = None
    if tb is not None:
        table = Table(tb.number("height_m"), _frozen_array(tb.vector("size_m", 2), (2,)),
                      _frozen_array(tb.vector("rgba", 4), (4,)))
        tb.finish()

    li = top.table_("lighting")
    lighting = Lighting(
        direction_world=_frozen_array(li.unit("direction_world"), (3,)),
        color=_frozen_array(li.vector("color", 3), (3,)),
        ambient=li.number("ambient", 0.0), diffuse=li.number("diffuse", 0.0),
        specular=li.number("specular", 0.0), shadows=li.boolean("shadows"))
    li.finish()

    ho = top.table_("home")
    position = ho.vector("position_world_m", 3)
    R_world_home = _rotation_from_forward_right(ho.unit("forward_world"), ho.unit("right_world"),
                                                ho.where)
    ho.finish()
    distance = (center - position) @ normal
    if distance >= 0:
        raise SimulationError(f"{ho.where}: the home camera must be on the normal's side of the "
                              f"plane, it is {-distance:.3f} m from it")

    sw = top.table_("sweep")
    sweep = SweepRegion(
        offset_u_m=_frozen_array(sw.range("offset_u_m"), (2,)),
        offset_v_m=_frozen_array(sw.range("offset_v_m"), (2,)),
        distance_m=_frozen_array(sw.range("distance_m"), (2,)),
        tilt_max_deg=sw.number("tilt_max_deg", 0.0, 89.0),
        roll_deg=_frozen_array(sw.range("roll_deg"), (2,)))
    if sweep.distance_m[0] <= near:
        raise SimulationError(f"{sw.where}: 'distance_m' must stay beyond near_m = {near}")
    sw.finish()

    blocks = []
    raw_blocks = top._get("blocks", [])
    if not isinstance(raw_blocks, list):
        raise SimulationError(f"{path}: 'blocks' must be an array of tables ([[blocks]])")
    for i, raw in enumerate(raw_blocks):
        if not isinstance(raw, dict):
            raise SimulationError(f"{path}: blocks[{i}] must be a table")
        bk = _Reader(raw, f"{path} [[blocks]] #{i}")
        xy = bk.vector("center_xy_world_m", 2)
        bsize = bk.vector("size_m", 3)
        if np.any(bsize <= 0):
            raise SimulationError(f"{bk.where}: 'size_m' must be positive, got {bsize.tolist()}")
        yaw = np.deg2rad(bk.number("yaw_deg"))
        c, s = np.cos(yaw), np.sin(yaw)
        # The block stands on the (horizontal) plane: its bottom face at the plane height.
        T = make_pose(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
                      [xy[0], xy[1], center[2] + bsize[2] / 2])
        blocks.append(Block(_frozen_array(T, (4, 4)), _frozen_array(bsize, (3,)),
                            _texture(bk, "texture", path.parent), bk.number("texture_extent_m", 1e-3)))
        bk.finish()
    if blocks and abs(normal[2]) < 1 - 1e-9:
        raise SimulationError(f"{path}: blocks stand on a horizontal plane; this plane's normal "
                              f"is {normal.tolist()}")
    top.finish()
    if name != path.stem:
        raise SimulationError(f"{path}: 'name' = {name!r} must equal the file stem {path.stem!r}")

    return Scene(
        name=name, description=description, path=path,
        width_px=width, height_px=height, vfov_deg=vfov, near_m=near, far_m=far,
        plane_point_world=_frozen_array(center, (3,)),
        plane_normal_world=_frozen_array(normal, (3,)),
        plane_u_world=_frozen_array(u_axis, (3,)),
        plane_v_world=_frozen_array(np.cross(normal, u_axis), (3,)),
        plane_size_m=_frozen_array(size, (2,)),
        plane_texture_path=plane_texture,
        T_world_home_cam=_frozen_array(make_pose(R_world_home, position), (4, 4)),
        lighting=lighting, sweep=sweep, table=table, blocks=tuple(blocks))


# --------------------------------------------------------------------------- geometry

def _rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues: (3, 3) rotation by ``angle_rad`` about the unit ``axis``."""
    Kx = skew(np.asarray(axis, dtype=float))
    return np.eye(3) + np.sin(angle_rad) * Kx + (1 - np.cos(angle_rad)) * Kx @ Kx


def sweep_pose(scene: Scene, offset_u_m: float, offset_v_m: float, distance_m: float,
               tilt_deg: float = 0.0, tilt_azimuth_deg: float = 0.0,
               roll_deg: float = 0.0) -> np.ndarray:
    """(4, 4) ``T_world_cam`` of a camera aimed at a plane point (the sweep parametrization).

    The optical axis goes through ``aim = plane_point + offset_u u + offset_v v``; the
    optical centre sits at ``aim + distance (cos(tilt) n + sin(tilt) a)`` with
    ``a = cos(azimuth) u + sin(azimuth) v``. The orientation is the home orientation
    carried by the smallest rotation taking the home optical axis to the new one, then
    rolled by ``roll_deg`` about the optical axis (right-handed about +z, forward).
    Ranges are not enforced: compare with ``scene.sweep``.
    """
    n, u, v = scene.plane_normal_world, scene.plane_u_world, scene.plane_v_world
    aim = scene.plane_point_world + offset_u_m * u + offset_v_m * v
    tilt, az = np.deg2rad(tilt_deg), np.deg2rad(tilt_azimuth_deg)
    d = np.cos(tilt) * n + np.sin(tilt) * (np.cos(az) * u + np.sin(az) * v)
    R_home = scene.T_world_home_cam[:3, :3]
    z_old, z_new = R_home[:, 2], -d
    axis = np.cross(z_old, z_new)
    s, c = np.linalg.norm(axis), float(z_old @ z_new)
    if s < 1e-12:
        R_align = np.eye(3) if c > 0 else _rotation_about(R_home[:, 0], np.pi)
    else:
        R_align = _rotation_about(axis / s, np.arctan2(s, c))
    R = R_align @ R_home @ _rotation_about(np.array([0.0, 0.0, 1.0]), np.deg2rad(roll_deg))
    return make_pose(R, aim + distance_m * d)


def _ray_plane_rect(scene: Scene, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(n,) ray parameter of the hit on the plane rectangle (inf where it misses)."""
    n = scene.plane_normal_world
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((scene.plane_point_world - o) @ n) / (d @ n)
    p = o + t[:, None] * d - scene.plane_point_world
    inside = ((np.abs(p @ scene.plane_u_world) <= scene.plane_size_m[0] / 2)
              & (np.abs(p @ scene.plane_v_world) <= scene.plane_size_m[1] / 2))
    return np.where(inside & (t > 0), t, np.inf)


def ray_box_entry(o: np.ndarray, d: np.ndarray, T_world_box: np.ndarray, half_m,
                  *, from_inside: bool = True) -> np.ndarray:
    """(n,) ray parameter ``s`` where the rays ``o + s d`` (``o`` (3,) or (n, 3), ``d`` (n, 3),
    world frame) enter the box of pose ``T_world_box`` and half-sizes ``half_m`` (3,) (slab
    method); inf where a ray misses it. A ray that starts inside the box enters it at 0 with
    ``from_inside``, misses it without."""
    R, c = T_world_box[:3, :3], T_world_box[:3, 3]
    o_b, d_b = (o - c) @ R, d @ R
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half_m - o_b) / d_b, (half_m - o_b) / d_b
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    if from_inside:
        return np.where((t_near <= t_far) & (t_far > 0), np.maximum(t_near, 0.0), np.inf)
    return np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)


def _ray_box(block: Block, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(n,) ray parameter of the entry into the box (inf where it misses or starts inside)."""
    return ray_box_entry(o, d, block.T_world_block, block.size_m / 2, from_inside=False)


def first_scene_points(scene: Scene, K: np.ndarray, T_world_cam: np.ndarray, x_px: np.ndarray) -> np.ndarray:
    """(n, 3) world point of the scene (the plane, unbounded, or a block's face, whichever
    comes first) seen at each of the pixels ``x_px`` (n, 2) by the camera ``K``, ``T_world_cam``:
    the truth of what a pixel shows. Pure geometry (analytic ray casting)."""
    x_px = np.asarray(x_px, float).reshape(-1, 2)
    d = (np.column_stack([x_px, np.ones(len(x_px))]) @ np.linalg.inv(K).T) @ T_world_cam[:3, :3].T
    o = T_world_cam[:3, 3]
    n = scene.plane_normal_world
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (scene.plane_point_world - o) @ n / (d @ n)
    for b in scene.blocks:
        t = np.minimum(t, ray_box_entry(o, d, b.T_world_block, b.size_m / 2))
    return o + t[:, None] * d


def hidden_by_blocks(scene: Scene, c_world: np.ndarray, P_world: np.ndarray, inset_m: float = 0.0) -> np.ndarray:
    """(n,) bool: the segment from the camera centre ``c_world`` (3,) to each point ``P_world``
    (n, 3) passes through one of the scene's blocks, each shrunk by ``inset_m`` on every side
    (hidden by more than that)."""
    d = np.asarray(P_world, float) - c_world
    s = np.full(len(d), np.inf)
    for b in scene.blocks:
        half_m = b.size_m / 2 - inset_m
        if np.any(half_m <= 0):           # shrunk to nothing: hides nothing
            continue
        s = np.minimum(s, ray_box_entry(c_world, d, b.T_world_block, half_m))
    return s < 1.0 - 1e-6


def sample_visible_points(scene: Scene, T_world_cam: np.ndarray, K: np.ndarray,
                          width_px: int, height_px: int, n: int, seed: int = 0,
                          margin_px: float = 8.0):
    """Sample ``n`` textured scene points visible from a camera, uniformly in its image.

    Casts rays through uniformly random pixels (at least ``margin_px`` inside the image)
    and keeps the first hit when it lies on the textured plane or on a block face; rays
    that reach only the plain table or nothing are redrawn. Pure geometry (analytic ray
    casting), independent of any renderer.

    Returns ``(p_world, on_plane)``: (n, 3) points [m] and (n,) bool mask, True for
    points on the reference plane, False for points on blocks.
    """
    rng = np.random.default_rng(seed)
    K_inv = np.linalg.inv(K)
    R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
    points, on_plane = [], []
    count = 0
    for _ in range(100):
        m = max(64, 2 * (n - count))
        x_px = np.column_stack([rng.uniform(margin_px, width_px - 1 - margin_px, m),
                                rng.uniform(margin_px, height_px - 1 - margin_px, m),
                                np.ones(m)])
        d = (x_px @ K_inv.T) @ R.T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(c, d.shape)
        t_plane = _ray_plane_rect(scene, o, d)
        t_blocks = (np.min([_ray_box(b, o, d) for b in scene.blocks], axis=0)
                    if scene.blocks else np.full(m, np.inf))
        t = np.minimum(t_plane, t_blocks)
        hit = np.isfinite(t)
        points.append(o[hit] + t[hit, None] * d[hit])
        on_plane.append(t_plane[hit] <= t_blocks[hit])
        count += int(hit.sum())
        if count >= n:
            break
    else:
        raise SimulationError(f"cannot find {n} textured points in view of the camera at "
                              f"{np.round(c, 3).tolist()} (found {count})")
    return np.concatenate(points)[:n], np.concatenate(on_plane)[:n]
