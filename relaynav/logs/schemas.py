"""The topics of a relaynav run log: Foxglove's well-known messages, and relaynav's own.

Since log format 2 the log is written through the Foxglove SDK (``foxglove-sdk``): every
topic that a well-known Foxglove message fits carries that message (protobuf, the schema
maintained by the SDK); the ``relaynav.*`` topics are plain JSON objects (schema encoding
``jsonschema``) for Foxglove's Plot panel and for ``relaynav review``; NaN is written as
``null``. Format 1 logs (JSON messages with hand-written copies of Foxglove's JSON
schemas, ``log_time`` = simulated time from 0) are still read.

Log contract (version :data:`LOG_FORMAT_VERSION`):

===========================  ==========================  ==================================
topic                        schema                      one message
===========================  ==========================  ==================================
/camera/image/compressed     foxglove.CompressedImage    per step with an image (JPEG)
/camera/calibration          foxglove.CameraCalibration  at the start and per image
/tf                          foxglove.FrameTransforms    per step: world->link6->
                                                         camera_link->camera_optical,
                                                         world->goal_camera
/camera/annotations          foxglove.ImageAnnotations   per step: current, planned, goal
/scene/paths                 foxglove.SceneUpdate        planned and executed camera path
/robot/joints                foxglove.JointStates        per step of a robot run (rad)
/log                         foxglove.Log                start, status changes, the end
/servo/errors                relaynav.ServoErrors        per step (pixels)
/servo/velocity              relaynav.CameraTwist        per step (camera frame, m/s, rad/s)
/servo/status                relaynav.ServoStatus        per step, and the final status
/servo/step                  relaynav.ServoStep          per step: every raw array
===========================  ==========================  ==================================

Times: every message's ``log_time`` and ``timestamp`` is the wall-clock time of the run's
start (``relaynav.run`` metadata ``start_unix_ns``, the first message's time) plus the
simulated time of the step (``time_base`` = ``"wall_clock_start+sim_time"``).

Metadata records: ``relaynav.run`` (camera, goal, names, time base), ``relaynav.config``,
``relaynav.versions``, ``relaynav.plan`` (summary) and, at the end, ``relaynav.result``;
attachment ``planned_path.json`` holds the planned camera poses and image trajectory.
"""

from __future__ import annotations

import json

__all__ = [
    "FAULT_TOPICS", "FOXGLOVE_TOPICS", "JSON_TOPICS", "LOG_FORMAT_VERSION", "MESSAGE_ENCODING",
    "SCHEMA_ENCODING", "TIME_BASE", "schema_bytes",
]

LOG_FORMAT_VERSION = "2"
MESSAGE_ENCODING = "json"       # of the relaynav.* topics
SCHEMA_ENCODING = "jsonschema"
PROFILE = ""  # no ROS profile
TIME_BASE = "wall_clock_start+sim_time"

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
META_FAULTS = "relaynav.faults"
META_CALIBRATION = "relaynav.calibration"  # the camera self-calibrated on the way
ATTACHMENT_PLAN = "planned_path.json"


# --- JSON schema building blocks -----------------------------------------------------

def _num(desc: str) -> dict:
    return {"type": "number", "description": desc}


def _time(desc: str) -> dict:
    return {"type": "object", "title": "time", "description": desc, "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _xyz(title: str, desc: str) -> dict:
    return {"title": title, "description": desc, "type": "object", "properties": {
        "x": _num("x coordinate"), "y": _num("y coordinate"), "z": _num("z coordinate")}}


def _array(items: dict, desc: str) -> dict:
    return {"type": "array", "items": items, "description": desc}


def _object(title: str, desc: str, properties: dict) -> dict:
    return {"title": title, "description": desc, "type": "object", "properties": properties}


# --- relaynav's plot-ready schemas ----------------------------------------------------

_NUM_OR_NULL = {"type": ["number", "null"]}
_POINTS_PX = _array({"type": "array", "items": _NUM_OR_NULL, "minItems": 2, "maxItems": 2},
                    "(n, 2) pixel coordinates, OpenCV origin (centre of the top-left "
                    "pixel); null where a feature is lost")

SERVO_ERRORS = _object("relaynav.ServoErrors", "Image errors of one control step", {
    "timestamp": _time("Wall-clock start + simulated time of the step"),
    "iteration": {"type": "integer"},
    "tracking_error_px": {**_NUM_OR_NULL, "description":
                          "Mean distance of the features to their planned positions"},
    "goal_error_px": {**_NUM_OR_NULL, "description":
                      "Mean distance of the features to their goal positions"},
    "goal_error_coords_px": _array(_NUM_OR_NULL, "s - s_goal, (u0, v0, u1, v1, ...)"),
    "tracking_error_coords_px": _array(_NUM_OR_NULL, "s - s_star, (u0, v0, u1, v1, ...)"),
})

CAMERA_TWIST = _object("relaynav.CameraTwist", "Commanded camera velocity (camera frame)", {
    "timestamp": _time("Wall-clock start + simulated time of the step"),
    "frame_id": {"type": "string"},
    "v": _xyz("relaynav.Vector3", "Linear velocity, m/s"),
    "w": _xyz("relaynav.Vector3", "Angular velocity, rad/s"),
})

SERVO_STATUS = _object("relaynav.ServoStatus", "Controller status", {
    "timestamp": _time("Wall-clock start + simulated time"),
    "iteration": {"type": "integer"},
    "status": {"type": "string", "description": "running, converged, error, interrupted..."},
    "final": {"type": "boolean", "description": "True on the last message of the run"},
    "detail": {"type": "string"},
})

SERVO_STEP = _object("relaynav.ServoStep", "Every raw array of one control step", {
    "timestamp": _time("Wall-clock start + simulated time of the step"),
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


FAULT_STEP = _object("relaynav.FaultStep", "The faults injected at one control step (simulation)", {
    "timestamp": _time("Wall-clock start + simulated time of the step"),
    "t_s": _num("Simulated time of the step, s"),
    "frame_lost": {"type": "boolean", "description": "The step's frame was dropped"},
    "measured_t_s": {**_NUM_OR_NULL, "description": "Time of the frame the controller's features came from "
                     "(null: none arrived)"},
    "occluder_offset_m": {**_NUM_OR_NULL, "description": "The occluder's offset from its in-place position, m "
                          "(null: no occluder)"},
    "occluder_in_place": {"type": "boolean"},
    "hidden": {"type": "integer", "description": "Features hidden by the scene (true count; -1 unknown)"},
    "gain": _num("Image gain"),
    "gamma": _num("Image gamma"),
    "light_turn_deg": _num("How far the light direction has turned, deg"),
})


FOXGLOVE_TOPICS: dict[str, str] = {
    "/camera/image/compressed": "foxglove.CompressedImage",
    "/camera/calibration": "foxglove.CameraCalibration",
    "/tf": "foxglove.FrameTransforms",
    "/camera/annotations": "foxglove.ImageAnnotations",
    "/scene/paths": "foxglove.SceneUpdate",
    "/robot/joints": "foxglove.JointStates",
    "/log": "foxglove.Log",
}
"""Topic -> well-known Foxglove message (protobuf, written by the SDK's typed channels)."""

JSON_TOPICS: dict[str, dict] = {
    "/servo/errors": SERVO_ERRORS,
    "/servo/velocity": CAMERA_TWIST,
    "/servo/status": SERVO_STATUS,
    "/servo/step": SERVO_STEP,
}
"""Topic -> relaynav's own JSON schema (its ``title`` is the MCAP schema name)."""

FAULT_TOPICS: dict[str, dict] = {"/faults": FAULT_STEP}
"""The topic of a run with injected faults (only such a run has it), and its JSON schema."""


def schema_bytes(schema: dict) -> bytes:
    """The schema text stored in the MCAP Schema record."""
    return json.dumps(schema, separators=(",", ":")).encode()
