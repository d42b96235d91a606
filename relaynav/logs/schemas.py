"""The message schemas of a relaynav run log: Foxglove's JSON schemas, written out by hand.

A run log is an MCAP file whose messages are JSON (message encoding ``json``, schema
encoding ``jsonschema``). Foxglove recognises its own message types by the schema name
(``foxglove.CompressedImage``...); the schema text below follows Foxglove's published
JSON schemas (github.com/foxglove/schemas, ``schemas/jsonschema``), restricted to the
fields relaynav writes. ``bytes`` fields are base64 strings (``contentEncoding``).
The ``relaynav.*`` schemas are plain JSON objects for Foxglove's Plot panel and for
``relaynav review``; NaN is written as ``null``.

Log contract (version :data:`LOG_FORMAT_VERSION`):

===========================  ==========================  ==================================
topic                        schema                      one message
===========================  ==========================  ==================================
/camera/image/compressed     foxglove.CompressedImage    per step with an image (JPEG)
/camera/calibration          foxglove.CameraCalibration  per image (K, P, size)
/tf                          foxglove.FrameTransform     world->link6->camera_link->
                                                         camera_optical, world->goal_camera
/camera/annotations          foxglove.ImageAnnotations   per step: current, planned, goal
/scene/paths                 foxglove.SceneUpdate        planned and executed camera path
/servo/errors                relaynav.ServoErrors        per step (pixels)
/servo/velocity              relaynav.CameraTwist        per step (camera frame, m/s, rad/s)
/robot/joints                relaynav.JointState         per step of a robot run
/servo/status                relaynav.ServoStatus        per step, and the final status
/servo/step                  relaynav.ServoStep          per step: every raw array
===========================  ==========================  ==================================

Metadata records: ``relaynav.run`` (camera, goal, names), ``relaynav.config``,
``relaynav.versions``, ``relaynav.plan`` (summary) and, at the end, ``relaynav.result``;
attachment ``planned_path.json`` holds the planned camera poses and image trajectory.
"""

from __future__ import annotations

import json

__all__ = [
    "LOG_FORMAT_VERSION", "MESSAGE_ENCODING", "SCHEMA_ENCODING", "TOPICS",
    "schema_bytes",
]

LOG_FORMAT_VERSION = "1"
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
PROFILE = ""  # no ROS profile: plain JSON messages

# Frames (REP-103): world -> link6 -> camera_link -> camera_optical (OpenCV optical frame).
FRAME_WORLD = "world"
FRAME_LINK6 = "link6"
FRAME_CAMERA_LINK = "camera_link"
FRAME_CAMERA_OPTICAL = "camera_optical"
FRAME_GOAL = "goal_camera"

# Metadata record names and the attachment.
META_RUN = "relaynav.run"
META_CONFIG = "relaynav.config"
META_VERSIONS = "relaynav.versions"
META_PLAN = "relaynav.plan"
META_RESULT = "relaynav.result"
META_RECOVERY = "relaynav.recovery"
ATTACHMENT_PLAN = "planned_path.json"


# --- building blocks (Foxglove's titles and descriptions, shortened) -------------------

def _num(desc: str) -> dict:
    return {"type": "number", "description": desc}


def _time(desc: str) -> dict:
    return {"type": "object", "title": "time", "description": desc, "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _duration(desc: str) -> dict:
    return {"type": "object", "title": "duration", "description": desc, "properties": {
        "sec": {"type": "integer"},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _xyz(title: str, desc: str) -> dict:
    return {"title": title, "description": desc, "type": "object", "properties": {
        "x": _num("x coordinate"), "y": _num("y coordinate"), "z": _num("z coordinate")}}


def _quaternion(desc: str) -> dict:
    return {"title": "foxglove.Quaternion", "description": desc, "type": "object",
            "properties": {k: _num(f"{k} value") for k in "xyzw"}}


def _color(desc: str) -> dict:
    return {"title": "foxglove.Color", "description": desc, "type": "object",
            "properties": {k: _num(f"{k} value between 0 and 1") for k in "rgba"}}


def _point2() -> dict:
    return {"title": "foxglove.Point2", "description": "A point in 2D image coordinates",
            "type": "object", "properties": {"x": _num("x coordinate position"),
                                             "y": _num("y coordinate position")}}


def _pose(desc: str) -> dict:
    return {"title": "foxglove.Pose", "description": desc, "type": "object", "properties": {
        "position": _xyz("foxglove.Vector3", "Point denoting position in 3D space"),
        "orientation": _quaternion("Quaternion denoting orientation in 3D space")}}


def _array(items: dict, desc: str) -> dict:
    return {"type": "array", "items": items, "description": desc}


def _enum(title: str, desc: str, values: list[tuple[str, int]]) -> dict:
    return {"title": title, "description": desc,
            "oneOf": [{"title": name, "const": value} for name, value in values]}


def _object(title: str, desc: str, properties: dict) -> dict:
    return {"title": title, "description": desc,
            "$comment": "relaynav, after https://github.com/foxglove/schemas",
            "type": "object", "properties": properties}


# --- Foxglove schemas -----------------------------------------------------------------

COMPRESSED_IMAGE = _object("foxglove.CompressedImage", "A compressed image", {
    "timestamp": _time("Timestamp of image"),
    "frame_id": {"type": "string", "description": "Frame of reference for the image."},
    "data": {"type": "string", "contentEncoding": "base64",
             "description": "Compressed image data"},
    "format": {"type": "string", "description": "Image format: jpeg, png, webp or avif"},
})

CAMERA_CALIBRATION = _object("foxglove.CameraCalibration", "Camera calibration parameters", {
    "timestamp": _time("Timestamp of calibration data"),
    "frame_id": {"type": "string", "description": "Frame of reference for the camera "
                 "(optical centre; +x right, +y down, +z into the image)."},
    "width": {"type": "integer", "minimum": 0, "description": "Image width"},
    "height": {"type": "integer", "minimum": 0, "description": "Image height"},
    "distortion_model": {"type": "string", "description": "Name of distortion model"},
    "D": _array({"type": "number"}, "Distortion parameters"),
    "K": {**_array({"type": "number"}, "Intrinsic camera matrix (3x3 row-major matrix)"),
          "minItems": 9, "maxItems": 9},
    "R": {**_array({"type": "number"}, "Rectification matrix (3x3 row-major matrix)"),
          "minItems": 9, "maxItems": 9},
    "P": {**_array({"type": "number"}, "Projection/camera matrix (3x4 row-major matrix)"),
          "minItems": 12, "maxItems": 12},
})

FRAME_TRANSFORM = _object("foxglove.FrameTransform",
                          "A transform between two reference frames in 3D space", {
    "timestamp": _time("Timestamp of transform"),
    "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
    "child_frame_id": {"type": "string", "description": "Name of the child frame"},
    "translation": _xyz("foxglove.Vector3", "Translation component of the transform"),
    "rotation": _quaternion("Rotation component of the transform"),
})

_POINTS_ANNOTATION = _object("foxglove.PointsAnnotation", "An array of points on a 2D image", {
    "timestamp": _time("Timestamp of annotation"),
    "type": _enum("foxglove.PointsAnnotationType", "Type of points annotation to draw",
                  [("UNKNOWN", 0), ("POINTS", 1), ("LINE_LOOP", 2), ("LINE_STRIP", 3),
                   ("LINE_LIST", 4)]),
    "points": _array(_point2(), "Points in 2D image coordinates (pixels); origin at the "
                     "top-left corner of the top-left pixel"),
    "outline_color": _color("Outline color"),
    "outline_colors": _array(_color("A color in RGBA format"), "Per-point colors"),
    "fill_color": _color("Fill color"),
    "thickness": _num("Stroke thickness in pixels"),
})

IMAGE_ANNOTATIONS = _object("foxglove.ImageAnnotations", "Array of annotations for a 2D image", {
    "circles": _array({"type": "object"}, "Circle annotations (unused)"),
    "points": _array(_POINTS_ANNOTATION, "Points annotations"),
    "texts": _array({"type": "object"}, "Text annotations (unused)"),
})

_LINE_PRIMITIVE = _object("foxglove.LinePrimitive",
                          "A primitive representing a series of points connected by lines", {
    "type": _enum("foxglove.LineType", "Drawing primitive to use for lines",
                  [("LINE_STRIP", 0), ("LINE_LOOP", 1), ("LINE_LIST", 2)]),
    "pose": _pose("Origin of lines relative to reference frame"),
    "thickness": _num("Line thickness"),
    "scale_invariant": {"type": "boolean",
                        "description": "Whether thickness is in screen pixels"},
    "points": _array(_xyz("foxglove.Point3", "A point in 3D space"), "Points along the line"),
    "color": _color("Solid color to use for the whole line"),
    "colors": _array(_color("A color in RGBA format"), "Per-point colors"),
    "indices": _array({"type": "integer", "minimum": 0}, "Indices into points"),
})

_SPHERE_PRIMITIVE = _object("foxglove.SpherePrimitive",
                            "A primitive representing a sphere or ellipsoid", {
    "pose": _pose("Position of the center of the sphere and orientation of the sphere"),
    "size": _xyz("foxglove.Vector3", "Size (diameter) of the sphere along each axis"),
    "color": _color("Color of the sphere"),
})

_SCENE_ENTITY = _object("foxglove.SceneEntity", "A visual element in a 3D scene", {
    "timestamp": _time("Timestamp of the entity"),
    "frame_id": {"type": "string", "description": "Frame of reference"},
    "id": {"type": "string", "description": "Identifier for the entity"},
    "lifetime": _duration("Zero: visible until replaced or deleted"),
    "frame_locked": {"type": "boolean", "description": "Follow frame_id when it moves"},
    "metadata": _array({"title": "foxglove.KeyValuePair", "type": "object", "properties": {
        "key": {"type": "string"}, "value": {"type": "string"}}}, "Metadata"),
    "lines": _array(_LINE_PRIMITIVE, "Line primitives"),
    "spheres": _array(_SPHERE_PRIMITIVE, "Sphere primitives"),
})

SCENE_UPDATE = _object("foxglove.SceneUpdate", "An update to the entities displayed in a 3D scene", {
    "deletions": _array({"title": "foxglove.SceneEntityDeletion", "type": "object"},
                        "Scene entities to delete"),
    "entities": _array(_SCENE_ENTITY, "Scene entities to add or replace"),
})


# --- relaynav's plot-ready schemas ----------------------------------------------------

_NUM_OR_NULL = {"type": ["number", "null"]}
_POINTS_PX = _array({"type": "array", "items": _NUM_OR_NULL, "minItems": 2, "maxItems": 2},
                    "(n, 2) pixel coordinates, OpenCV origin (centre of the top-left "
                    "pixel); null where a feature is lost")

SERVO_ERRORS = _object("relaynav.ServoErrors", "Image errors of one control step", {
    "timestamp": _time("Simulated time of the step"),
    "iteration": {"type": "integer"},
    "tracking_error_px": {**_NUM_OR_NULL, "description":
                          "Mean distance of the features to their planned positions"},
    "goal_error_px": {**_NUM_OR_NULL, "description":
                      "Mean distance of the features to their goal positions"},
    "goal_error_coords_px": _array(_NUM_OR_NULL, "s - s_goal, (u0, v0, u1, v1, ...)"),
    "tracking_error_coords_px": _array(_NUM_OR_NULL, "s - s_star, (u0, v0, u1, v1, ...)"),
})

CAMERA_TWIST = _object("relaynav.CameraTwist", "Commanded camera velocity (camera frame)", {
    "timestamp": _time("Simulated time of the step"),
    "frame_id": {"type": "string"},
    "v": _xyz("relaynav.Vector3", "Linear velocity, m/s"),
    "w": _xyz("relaynav.Vector3", "Angular velocity, rad/s"),
})

JOINT_STATE = _object("relaynav.JointState", "Joint positions of the arm", {
    "timestamp": _time("Simulated time of the step"),
    "name": _array({"type": "string"}, "Joint names"),
    "q_rad": _array(_NUM_OR_NULL, "Joint positions, rad"),
    "q_norm": _array(_NUM_OR_NULL, "Joint positions normalized by the limits to [-1, 1]"),
})

SERVO_STATUS = _object("relaynav.ServoStatus", "Controller status", {
    "timestamp": _time("Simulated time"),
    "iteration": {"type": "integer"},
    "status": {"type": "string", "description": "running, converged, error, interrupted..."},
    "final": {"type": "boolean", "description": "True on the last message of the run"},
    "detail": {"type": "string"},
})

SERVO_STEP = _object("relaynav.ServoStep", "Every raw array of one control step", {
    "timestamp": _time("Simulated time of the step"),
    "iteration": {"type": "integer"},
    "t_s": _num("Simulated time, s"),
    "T_world_cam": _array({"type": "number"}, "Camera (optical) pose, 4x4 row-major"),
    "T_world_link6": {"type": ["array", "null"], "items": {"type": "number"},
                      "description": "Flange pose, 4x4 row-major (null: free camera)"},
    "s_px": _POINTS_PX,
    "s_star_px": _POINTS_PX,
    "v_cam": _array(_NUM_OR_NULL, "Linear velocity in the camera frame, m/s"),
    "w_cam": _array(_NUM_OR_NULL, "Angular velocity in the camera frame, rad/s"),
    "q": {"type": ["array", "null"], "items": _NUM_OR_NULL, "description": "Joints, rad"},
    "q_norm": {"type": ["array", "null"], "items": _NUM_OR_NULL,
               "description": "Joints normalized to [-1, 1]"},
    "status": {"type": "string"},
})


TOPICS: dict[str, dict] = {
    "/camera/image/compressed": COMPRESSED_IMAGE,
    "/camera/calibration": CAMERA_CALIBRATION,
    "/tf": FRAME_TRANSFORM,
    "/camera/annotations": IMAGE_ANNOTATIONS,
    "/scene/paths": SCENE_UPDATE,
    "/servo/errors": SERVO_ERRORS,
    "/servo/velocity": CAMERA_TWIST,
    "/robot/joints": JOINT_STATE,
    "/servo/status": SERVO_STATUS,
    "/servo/step": SERVO_STEP,
}
"""Topic -> JSON schema (the schema's ``title`` is the MCAP schema name)."""


def schema_bytes(schema: dict) -> bytes:
    """The schema text stored in the MCAP Schema record."""
    return json.dumps(schema, separators=(",", ":")).encode()
