"""The messages of a run log, built from numpy state: pure functions, no file, no channel.

:class:`relaynav.logs.writer.RunLogWriter` sends what these build. The well-known Foxglove
messages (``foxglove.messages``) are used where one fits (camera calibration, transforms,
image annotations, the scene's paths); relaynav's own JSON messages go through
:func:`dumps` (numpy arrays as lists, NaN as null). Frames are the ones of
:mod:`relaynav.logs.schemas`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from relaynav.errors import InputError, LogError
from relaynav.geometry.camera import T_CAM_CAMERALINK, invert_pose
from relaynav.geometry.se3 import quat_xyzw_from_matrix
from relaynav.logs import schemas as S

__all__ = ["COLOR_CURRENT", "COLOR_GOAL", "COLOR_PLANNED", "MAX_PATH_POINTS", "camera_calibration",
           "decimate", "dumps", "encode_jpeg", "frame_transforms", "image_annotations", "mean_dist",
           "nan_to_null", "pose_to_foxglove", "scene_paths", "stamp", "timestamp", "to_json_value"]

# Annotation colours (r, g, b, a): current, planned, goal.
COLOR_CURRENT = (0.0, 0.8, 0.0, 1.0)
COLOR_PLANNED = (0.1, 0.45, 1.0, 1.0)
COLOR_GOAL = (1.0, 0.15, 0.15, 1.0)
#: a path on ``/scene/paths`` is drawn with at most this many points.
MAX_PATH_POINTS = 1000


# --- JSON ------------------------------------------------------------------------------

def to_json_value(obj):
    """``json.dumps`` default: numpy arrays and scalars, paths, dataclasses, sets."""
    if isinstance(obj, np.ndarray):
        return nan_to_null(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


def nan_to_null(a) -> list:
    """Array -> nested lists of floats, with None where the value is not finite."""
    a = np.asarray(a, dtype=float)
    finite = np.isfinite(a)
    if finite.all():
        return a.tolist()
    obj = a.astype(object)
    obj[~finite] = None
    return obj.tolist()


def dumps(obj) -> bytes:
    """Compact JSON bytes of a message (NaN refused: use :func:`nan_to_null` first)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False,
                      default=to_json_value).encode()


def stamp(t_ns: int) -> dict:
    """A JSON message's ``timestamp`` field: ``{sec, nsec}`` of ``t_ns`` ns."""
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


# --- Foxglove messages -----------------------------------------------------------------

def timestamp(t_ns: int):
    """A Foxglove ``Timestamp`` of ``t_ns`` ns."""
    from foxglove.messages import Timestamp

    return Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


def pose_to_foxglove(T_a_b: np.ndarray) -> tuple[dict, dict]:
    """(4, 4) pose -> (translation {x, y, z}, rotation {x, y, z, w}) as Foxglove stores them."""
    t = T_a_b[:3, 3]
    qx, qy, qz, qw = quat_xyzw_from_matrix(T_a_b[:3, :3])
    return ({"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
            {"x": qx, "y": qy, "z": qz, "w": qw})


def encode_jpeg(image, quality: int) -> bytes:
    """``image`` (H, W, 3) RGB, (H, W, 4) RGBA or (H, W) gray, uint8 -> JPEG bytes."""
    import cv2

    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise InputError(f"image_rgb must be uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_RGBA2BGR)
    elif image.ndim != 2:
        raise InputError(f"image_rgb must be (H, W, 3), (H, W, 4) or (H, W), "
                         f"got shape {image.shape}")
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise LogError(f"JPEG encoding failed for an image of shape {image.shape}")
    return buf.tobytes()


def camera_calibration(K: np.ndarray, width: int, height: int, stamp_):
    """The pinhole camera ``K`` (3, 3), no distortion, as a Foxglove ``CameraCalibration``."""
    from foxglove.messages import CameraCalibration

    P = np.hstack([K, np.zeros((3, 1))])
    return CameraCalibration(timestamp=stamp_, frame_id=S.FRAME_CAMERA_OPTICAL,
                             width=int(width), height=int(height),
                             distortion_model="plumb_bob", D=[0.0] * 5,
                             K=K.ravel().tolist(), R=np.eye(3).ravel().tolist(),
                             P=P.ravel().tolist())


def frame_transforms(stamp_, T_world_cam: np.ndarray, T_world_link6: np.ndarray | None,
                     T_world_goal: np.ndarray):
    """The ``/tf`` tree of one step: world -> link6 -> camera_link -> camera optical frame
    (world -> camera_link for a free camera), and world -> goal when the goal's pose is
    known (finite)."""
    from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Vector3

    def tf(parent, child, T):
        translation, rotation = pose_to_foxglove(T)
        return FrameTransform(timestamp=stamp_, parent_frame_id=parent, child_frame_id=child,
                              translation=Vector3(**translation),
                              rotation=Quaternion(**rotation))

    T_optical_camlink = T_CAM_CAMERALINK
    transforms = []
    if T_world_link6 is not None:
        T_link6_camlink = invert_pose(T_world_link6) @ T_world_cam @ T_optical_camlink
        transforms += [tf(S.FRAME_WORLD, S.FRAME_LINK6, T_world_link6),
                       tf(S.FRAME_LINK6, S.FRAME_CAMERA_LINK, T_link6_camlink)]
    else:
        transforms.append(tf(S.FRAME_WORLD, S.FRAME_CAMERA_LINK, T_world_cam @ T_optical_camlink))
    transforms.append(tf(S.FRAME_CAMERA_LINK, S.FRAME_CAMERA_OPTICAL, invert_pose(T_CAM_CAMERALINK)))
    if np.all(np.isfinite(T_world_goal)):     # NaN: a goal image of unknown pose
        transforms.append(tf(S.FRAME_WORLD, S.FRAME_GOAL, T_world_goal))
    return FrameTransforms(transforms=transforms)


def image_annotations(stamp_, s_goal_px: np.ndarray, s_star_px: np.ndarray, s_px: np.ndarray):
    """The goal (red), planned (blue) and current (green) features, each (n, 2) pixels
    (NaN rows left out), as Foxglove ``ImageAnnotations``."""
    from foxglove.messages import (Color, ImageAnnotations, Point2, PointsAnnotation,
                                   PointsAnnotationType)

    def points(x_px, c, size):
        ok = np.isfinite(x_px).all(axis=1)
        # Foxglove counts from the top-left pixel's corner; 0.001 px is plenty here.
        pts = np.round(x_px[ok] + 0.5, 3).tolist()
        col = Color(r=c[0], g=c[1], b=c[2], a=c[3])
        return PointsAnnotation(timestamp=stamp_, type=PointsAnnotationType.Points,
                                points=[Point2(x=u, y=v) for u, v in pts],
                                outline_color=col, fill_color=col, thickness=size)

    return ImageAnnotations(points=[points(s_goal_px, COLOR_GOAL, 7.0),
                                    points(s_star_px, COLOR_PLANNED, 6.0),
                                    points(s_px, COLOR_CURRENT, 5.0)])


def scene_paths(stamp_, T_world_goal: np.ndarray, c_world_planned: np.ndarray | None,
                c_world_executed: np.ndarray | None):
    """``/scene/paths``: the goal's centre (a sphere, when known), the planned path and the
    executed one ((m, 3) camera centres in the world frame, each decimated to
    :data:`MAX_PATH_POINTS`), its start a sphere, as a Foxglove ``SceneUpdate``."""
    from foxglove.messages import (Color, LinePrimitive, Point3, Pose, Quaternion,
                                   SceneEntity, SceneUpdate, SpherePrimitive, Vector3)

    origin = Pose(position=Vector3(x=0.0, y=0.0, z=0.0),
                  orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))

    def color(c):
        return Color(r=c[0], g=c[1], b=c[2], a=c[3])

    def line(points, c, width):
        return LinePrimitive(pose=origin, thickness=width, scale_invariant=True,
                             points=[Point3(x=p[0], y=p[1], z=p[2]) for p in points.tolist()],
                             color=color(c))

    def sphere(p, c, d=0.02):
        return SpherePrimitive(pose=Pose(position=Vector3(x=p[0], y=p[1], z=p[2]),
                                         orientation=Quaternion(w=1.0)),
                               size=Vector3(x=d, y=d, z=d), color=color(c))

    def entity(eid, lines=(), spheres=()):
        return SceneEntity(timestamp=stamp_, frame_id=S.FRAME_WORLD, id=eid,
                           lines=list(lines), spheres=list(spheres))

    entities = ([entity("goal", spheres=[sphere(T_world_goal[:3, 3].tolist(), COLOR_GOAL)])]
                if np.all(np.isfinite(T_world_goal)) else [])
    planned = None if c_world_planned is None else decimate(c_world_planned)
    if planned is not None and len(planned) >= 2:
        entities.append(entity("planned_path", lines=[line(planned, COLOR_PLANNED, 3.0)]))
    if c_world_executed is not None and len(c_world_executed):
        c = np.asarray(c_world_executed, float)
        entities.append(entity("start", spheres=[sphere(c[0].tolist(), COLOR_CURRENT)]))
        if len(c) >= 2:
            entities.append(entity("executed_path", lines=[line(decimate(c), COLOR_CURRENT, 3.0)]))
    return SceneUpdate(entities=entities)


# --- numbers ---------------------------------------------------------------------------

def mean_dist(a: np.ndarray, b: np.ndarray) -> float | None:
    """Mean distance between the rows of ``a`` and ``b`` (n, d) where both are finite; None
    when no row is."""
    d = np.linalg.norm(a - b, axis=-1)
    d = d[np.isfinite(d)]
    return float(d.mean()) if d.size else None


def decimate(points: np.ndarray, max_points: int = MAX_PATH_POINTS) -> np.ndarray:
    """The finite rows of ``points`` (m, d), at most ``max_points`` of them evenly spaced
    (the first and the last kept)."""
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) <= max_points:
        return points
    idx = np.unique(np.linspace(0, len(points) - 1, max_points).round().astype(int))
    return points[idx]
