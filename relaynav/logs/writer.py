"""Write a servo run to an MCAP file that Foxglove opens and ``relaynav review`` reads.

Messages are JSON with Foxglove's JSON schemas (see :mod:`relaynav.logs.schemas` for the
topic list); ``log_time`` is the simulated time in nanoseconds, strictly increasing
from step to step. Chunks are zstd-compressed and small (256 KiB by default), and the
file is flushed after each step, so a killed process loses at most the open chunk:
:func:`relaynav.logs.reader.read_run_log` recovers the rest.

Example
-------
>>> with RunLogWriter("run.mcap", config=cfg, K=K, width=640, height=480,
...                   T_world_goal=T_goal, s_goal_px=s_goal, controller="ibvs",
...                   features="points") as log:                       # doctest: +SKIP
...     log.log_plan(T_world_cam_planned, s_star_px_planned)
...     for k in range(m):
...         log.log_step(t_s[k], T_world_cam=T[k], s_px=s[k], s_star_px=s_star[k],
...                      v_cam=v[k], w_cam=w[k], image_rgb=images[k])
...     metrics = log.finish("converged")
"""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import platform
import sys
import time
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np

from relaynav.errors import InputError, LogError
from relaynav.geometry.camera import T_CAM_CAMERALINK, invert_pose
from relaynav.logs import schemas as S
from relaynav.geometry.se3 import quat_xyzw_from_matrix
from relaynav.metrics import RunMetrics, compute_run_metrics

__all__ = ["RunLogWriter", "DEFAULT_CHUNK_SIZE", "collect_versions", "to_json_value"]

DEFAULT_CHUNK_SIZE = 256 * 1024
"""Bytes of uncompressed messages per chunk: about 4 JPEG frames at 640x480."""

# Annotation colours (also used by the review plots): current, planned, goal.
COLOR_CURRENT = {"r": 0.0, "g": 0.8, "b": 0.0, "a": 1.0}
COLOR_PLANNED = {"r": 0.1, "g": 0.45, "b": 1.0, "a": 1.0}
COLOR_GOAL = {"r": 1.0, "g": 0.15, "b": 0.15, "a": 1.0}
_MAX_PATH_POINTS = 1000


# --- JSON helpers ----------------------------------------------------------------------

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


def _dumps(obj) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False,
                      default=to_json_value).encode()


def _stamp(t_ns: int) -> dict:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def pose_to_foxglove(T_a_b: np.ndarray) -> tuple[dict, dict]:
    """(4, 4) pose -> (translation {x, y, z}, rotation {x, y, z, w}) as Foxglove stores them."""
    t = T_a_b[:3, 3]
    qx, qy, qz, qw = quat_xyzw_from_matrix(T_a_b[:3, :3])
    return ({"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
            {"x": qx, "y": qy, "z": qz, "w": qw})


def collect_versions() -> dict[str, str]:
    """Versions of relaynav and the libraries a run depends on (no import of pybullet)."""
    import cv2

    from relaynav import __version__

    versions = {"relaynav": __version__, "python": platform.python_version(),
                "numpy": np.__version__, "opencv": cv2.__version__}
    for dist in ("mcap", "zstandard", "pybullet", "scipy"):
        try:
            versions[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            versions[dist] = "not installed"
    return versions


def _as_array(name: str, a, shape: tuple) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != len(shape) or any(s not in (-1, d) for s, d in zip(shape, a.shape)):
        want = "(" + ", ".join("n" if s == -1 else str(s) for s in shape) + ")"
        raise InputError(f"{name} must have shape {want}, got {a.shape}")
    return a


def _mean_dist(a: np.ndarray, b: np.ndarray) -> float | None:
    d = np.linalg.norm(a - b, axis=-1)
    d = d[np.isfinite(d)]
    return float(d.mean()) if d.size else None


def _decimate(points: np.ndarray, max_points: int = _MAX_PATH_POINTS) -> np.ndarray:
    if len(points) <= max_points:
        return points
    idx = np.unique(np.linspace(0, len(points) - 1, max_points).round().astype(int))
    return points[idx]


# --- the writer ------------------------------------------------------------------------

class RunLogWriter:
    """Context manager writing one run to an MCAP file (JSON messages, zstd chunks).

    Parameters
    ----------
    path : str or Path
        Output file (overwritten).
    config : dict
        The run's configuration (JSON-serializable; numpy values are converted).
    K : array-like, shape (3, 3)
        Camera intrinsics (OpenCV pixel convention).
    width, height : int
        Image size, pixels.
    T_world_goal : array-like, shape (4, 4)
        Goal camera (optical frame) pose.
    s_goal_px : array-like, shape (n, 2)
        Goal feature positions, pixels.
    controller, features : str
        Names of the control law and of the feature type.
    robot : str, optional
        Robot name (e.g. ``"xarm6"``); None for a free-flying camera.
    joint_names : sequence of str, optional
        Names of the joints logged on ``/robot/joints``.
    jpeg_quality : int
        JPEG quality of ``/camera/image/compressed`` (OpenCV scale, 0-100).
    chunk_size : int
        Uncompressed bytes per MCAP chunk: what a crash can lose at most.
    path_every : int
        The executed path on ``/scene/paths`` is republished every ``path_every`` steps.

    On an exception inside the ``with`` block the writer records the final status
    ``"error"`` (``"interrupted"`` for KeyboardInterrupt / SystemExit) and closes the
    file properly; the exception propagates.
    """

    def __init__(self, path, *, config: dict, K, width: int, height: int, T_world_goal,
                 s_goal_px, controller: str, features: str, robot: str | None = None,
                 joint_names=None, jpeg_quality: int = 90,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, path_every: int = 5):
        from mcap.writer import CompressionType, Writer

        from relaynav.geometry.camera import check_intrinsics

        if not isinstance(config, dict):
            raise InputError(f"config must be a dict, got {type(config).__name__}")
        self.path = Path(path)
        self.K = check_intrinsics(K)
        self.width, self.height = int(width), int(height)
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"image size must be positive, got {width}x{height}")
        self.T_world_goal = _as_array("T_world_goal", T_world_goal, (4, 4))
        self.s_goal_px = _as_array("s_goal_px", s_goal_px, (-1, 2))
        self.n_features = self.s_goal_px.shape[0]
        self.controller, self.features = str(controller), str(features)
        self.robot = None if robot is None else str(robot)
        self.joint_names = None if joint_names is None else [str(j) for j in joint_names]
        self.jpeg_quality = int(jpeg_quality)
        self.path_every = max(1, int(path_every))
        try:
            config_meta = {str(k): json.dumps(v, default=to_json_value, allow_nan=True)
                           for k, v in config.items()}
        except (TypeError, ValueError) as exc:
            raise InputError(f"config is not JSON-serializable: {exc}") from exc

        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise LogError(f"cannot write log {self.path}: {exc.strerror or exc}") from exc
        self._writer = Writer(self._file, chunk_size=int(chunk_size),
                              compression=CompressionType.ZSTD)
        versions = collect_versions()
        self._writer.start(profile=S.PROFILE,
                           library=f"relaynav {versions['relaynav']}; mcap {versions['mcap']}")
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        for topic, schema in S.TOPICS.items():
            schema_id = self._writer.register_schema(
                name=schema["title"], encoding=S.SCHEMA_ENCODING,
                data=S.schema_bytes(schema))
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=S.MESSAGE_ENCODING, schema_id=schema_id)
            self._sequence[topic] = 0

        self._writer.add_metadata(S.META_RUN, {
            "format_version": S.LOG_FORMAT_VERSION,
            "controller": self.controller, "features": self.features,
            "robot": json.dumps(self.robot),
            "joint_names": json.dumps(self.joint_names),
            "width": str(self.width), "height": str(self.height),
            "K": json.dumps(self.K.tolist()),
            "T_world_goal": json.dumps(self.T_world_goal.tolist()),
            "s_goal_px": json.dumps(nan_to_null(self.s_goal_px)),
            "created_unix_s": repr(time.time()),
            "argv": json.dumps(sys.argv),
        })
        self._writer.add_metadata(S.META_CONFIG, config_meta)
        self._writer.add_metadata(S.META_VERSIONS, versions)
        self._file.flush()

        self._t_ns = -1          # log time of the last step
        self._last_status = "running"
        self._planned_c_world: np.ndarray | None = None
        self._steps: dict[str, list] = {k: [] for k in
                                        ("t_s", "T_world_cam", "s_px", "s_star_px", "q_norm")}
        self._finished = False

    # -- context manager ---------------------------------------------------------------
    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if self._finished:
            return False
        if exc_type is None:
            status = self._last_status if self._last_status != "running" else "unfinished"
            self.finish(status)
        else:
            interrupted = issubclass(exc_type, (KeyboardInterrupt, SystemExit))
            try:
                self.finish("interrupted" if interrupted else "error",
                            detail=f"{exc_type.__name__}: {exc}")
            except Exception:  # never mask the original exception
                self._close_quietly()
        return False

    # -- low-level -----------------------------------------------------------------------
    def _publish(self, topic: str, t_ns: int, message: dict) -> None:
        seq = self._sequence[topic]
        self._sequence[topic] = seq + 1
        self._writer.add_message(channel_id=self._channels[topic], log_time=t_ns,
                                 data=_dumps(message), publish_time=t_ns, sequence=seq)

    def _check_open(self) -> None:
        if self._finished:
            raise LogError(f"log {self.path} is already finished")

    @property
    def finished(self) -> bool:
        return self._finished

    @property
    def step_count(self) -> int:
        return len(self._steps["t_s"])

    # -- plan -----------------------------------------------------------------------------
    def log_plan(self, T_world_cam_planned, s_star_px_planned=None, *,
                 t_planned_s=None, summary: dict | None = None) -> None:
        """Record the planned trajectory (call before the first step).

        Parameters
        ----------
        T_world_cam_planned : array-like, shape (p, 4, 4)
            Planned camera poses.
        s_star_px_planned : array-like, shape (p, n, 2), optional
            Planned image trajectories of the features.
        t_planned_s : array-like, shape (p,), optional
            Time (or path parameter) of each planned sample.
        summary : dict, optional
            Extra plan summary (criterion, cost...) for the ``relaynav.plan`` metadata.
        """
        self._check_open()
        T_plan = _as_array("T_world_cam_planned", T_world_cam_planned, (-1, 4, 4))
        p = T_plan.shape[0]
        s_plan = None
        if s_star_px_planned is not None:
            s_plan = _as_array("s_star_px_planned", s_star_px_planned,
                               (p, self.n_features, 2))
        t_plan = None
        if t_planned_s is not None:
            t_plan = _as_array("t_planned_s", t_planned_s, (p,))
        c_plan = T_plan[:, :3, 3]
        self._planned_c_world = c_plan
        doc = {"T_world_cam": nan_to_null(T_plan),
               "s_star_px": None if s_plan is None else nan_to_null(s_plan),
               "t_s": None if t_plan is None else nan_to_null(t_plan)}
        t_ns = max(self._t_ns, 0)
        self._writer.add_attachment(create_time=time.time_ns(), log_time=t_ns,
                                    name=S.ATTACHMENT_PLAN, media_type="application/json",
                                    data=_dumps(doc))
        info = {"poses": str(p),
                "has_image_trajectory": json.dumps(s_plan is not None),
                "path_length_m": repr(float(np.linalg.norm(np.diff(c_plan, axis=0),
                                                           axis=1).sum()))}
        for k, v in (summary or {}).items():
            info[str(k)] = json.dumps(v, default=to_json_value)
        self._writer.add_metadata(S.META_PLAN, info)
        self._publish_paths(t_ns)
        self._file.flush()

    def _publish_paths(self, t_ns: int) -> None:
        def line(points, color, width):
            return {"type": 0, "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                                        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                    "thickness": width, "scale_invariant": True,
                    "points": [{"x": p[0], "y": p[1], "z": p[2]} for p in points.tolist()],
                    "color": color, "colors": [], "indices": []}

        def sphere(c, color, d=0.02):
            return {"pose": {"position": {"x": c[0], "y": c[1], "z": c[2]},
                             "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                    "size": {"x": d, "y": d, "z": d}, "color": color}

        def entity(eid, lines=(), spheres=()):
            return {"timestamp": _stamp(t_ns), "frame_id": S.FRAME_WORLD, "id": eid,
                    "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
                    "metadata": [], "lines": list(lines), "spheres": list(spheres)}

        goal = self.T_world_goal[:3, 3].tolist()
        entities = [entity("goal", spheres=[sphere(goal, COLOR_GOAL)])]
        if self._planned_c_world is not None and len(self._planned_c_world) >= 2:
            entities.append(entity("planned_path", lines=[
                line(_decimate(self._planned_c_world), COLOR_PLANNED, 3.0)]))
        if self._steps["T_world_cam"]:
            c = np.array([T[:3, 3] for T in self._steps["T_world_cam"]])
            entities.append(entity("start", spheres=[sphere(c[0].tolist(), COLOR_CURRENT)]))
            if len(c) >= 2:
                entities.append(entity("executed_path", lines=[
                    line(_decimate(c), COLOR_CURRENT, 3.0)]))
        self._publish("/scene/paths", t_ns, {"deletions": [], "entities": entities})

    # -- steps ----------------------------------------------------------------------------
    def log_step(self, t_s: float, *, T_world_cam, T_world_link6=None, s_px, s_star_px=None,
                 v_cam, w_cam, q=None, q_norm=None, image_rgb=None,
                 status: str = "running") -> None:
        """Record one control step.

        Parameters
        ----------
        t_s : float
            Simulated time, seconds (>= 0, strictly increasing from step to step).
        T_world_cam : array-like, shape (4, 4)
            Camera (optical frame) pose.
        T_world_link6 : array-like, shape (4, 4), optional
            Flange pose of the arm (None for a free camera).
        s_px, s_star_px : array-like, shape (n, 2)
            Current and planned feature positions, pixels (NaN where lost / none).
        v_cam, w_cam : array-like, shape (3,)
            Commanded camera velocity in the camera frame, m/s and rad/s.
        q, q_norm : array-like, shape (k,), optional
            Joint positions (rad) and the same normalized by the limits to [-1, 1].
        image_rgb : ndarray, shape (H, W, 3) uint8 or (H, W), optional
            The camera image, JPEG-encoded on ``/camera/image/compressed``.
        status : str
            Controller status after this step.
        """
        self._check_open()
        n = self.n_features
        T_world_cam = _as_array("T_world_cam", T_world_cam, (4, 4))
        T_world_link6 = (None if T_world_link6 is None
                         else _as_array("T_world_link6", T_world_link6, (4, 4)))
        s_px = _as_array("s_px", s_px, (n, 2))
        s_star_px = (np.full((n, 2), np.nan) if s_star_px is None
                     else _as_array("s_star_px", s_star_px, (n, 2)))
        v_cam = _as_array("v_cam", v_cam, (3,))
        w_cam = _as_array("w_cam", w_cam, (3,))
        q = None if q is None else _as_array("q", q, (-1,))
        q_norm = None if q_norm is None else _as_array("q_norm", q_norm, (-1,))
        t_s = float(t_s)
        if not np.isfinite(t_s) or t_s < 0:
            raise InputError(f"t_s must be a finite time >= 0, got {t_s}")
        t_ns = int(round(t_s * 1e9))
        if t_ns <= self._t_ns:
            raise InputError(f"t_s must increase from step to step: got {t_s} s after "
                             f"{self._t_ns / 1e9} s")
        jpeg = None
        if image_rgb is not None:
            jpeg = self._encode_jpeg(image_rgb)

        k = self.step_count
        self._t_ns = t_ns
        self._last_status = str(status)
        stamp = _stamp(t_ns)

        if jpeg is not None:
            self._publish("/camera/image/compressed", t_ns, {
                "timestamp": stamp, "frame_id": S.FRAME_CAMERA_OPTICAL,
                "data": base64.b64encode(jpeg).decode("ascii"), "format": "jpeg"})
            self._publish("/camera/calibration", t_ns, self._calibration(stamp))
        self._publish_tf(stamp, t_ns, T_world_cam, T_world_link6)
        self._publish("/camera/annotations", t_ns, self._annotations(stamp, s_px, s_star_px))
        d_goal, d_star = s_px - self.s_goal_px, s_px - s_star_px
        self._publish("/servo/errors", t_ns, {
            "timestamp": stamp, "iteration": k,
            "tracking_error_px": _mean_dist(s_px, s_star_px),
            "goal_error_px": _mean_dist(s_px, self.s_goal_px),
            "goal_error_coords_px": nan_to_null(np.round(d_goal.ravel(), 3)),
            "tracking_error_coords_px": nan_to_null(np.round(d_star.ravel(), 3))})
        self._publish("/servo/velocity", t_ns, {
            "timestamp": stamp, "frame_id": S.FRAME_CAMERA_OPTICAL,
            "v": dict(zip("xyz", nan_to_null(v_cam))), "w": dict(zip("xyz", nan_to_null(w_cam)))})
        if q is not None or q_norm is not None:
            count = len(q if q is not None else q_norm)
            names = self.joint_names or [f"joint{i + 1}" for i in range(count)]
            self._publish("/robot/joints", t_ns, {
                "timestamp": stamp, "name": names,
                "q_rad": [] if q is None else nan_to_null(q),
                "q_norm": [] if q_norm is None else nan_to_null(q_norm)})
        self._publish("/servo/status", t_ns, {"timestamp": stamp, "iteration": k,
                                              "status": self._last_status, "final": False,
                                              "detail": ""})
        self._publish("/servo/step", t_ns, {
            "timestamp": stamp, "iteration": k, "t_s": t_s,
            "T_world_cam": nan_to_null(T_world_cam.ravel()),
            "T_world_link6": None if T_world_link6 is None else nan_to_null(T_world_link6.ravel()),
            "s_px": nan_to_null(s_px), "s_star_px": nan_to_null(s_star_px),
            "v_cam": nan_to_null(v_cam), "w_cam": nan_to_null(w_cam),
            "q": None if q is None else nan_to_null(q),
            "q_norm": None if q_norm is None else nan_to_null(q_norm),
            "status": self._last_status})

        self._steps["t_s"].append(t_s)
        self._steps["T_world_cam"].append(T_world_cam)
        self._steps["s_px"].append(s_px)
        self._steps["s_star_px"].append(s_star_px)
        self._steps["q_norm"].append(q_norm)
        if k % self.path_every == 0:
            self._publish_paths(t_ns)
        self._file.flush()

    def _encode_jpeg(self, image) -> bytes:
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
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise LogError(f"JPEG encoding failed for an image of shape {image.shape}")
        return buf.tobytes()

    def _calibration(self, stamp: dict) -> dict:
        K = self.K
        P = np.hstack([K, np.zeros((3, 1))])
        return {"timestamp": stamp, "frame_id": S.FRAME_CAMERA_OPTICAL,
                "width": self.width, "height": self.height, "distortion_model": "plumb_bob",
                "D": [0.0] * 5, "K": K.ravel().tolist(), "R": np.eye(3).ravel().tolist(),
                "P": P.ravel().tolist()}

    def _publish_tf(self, stamp, t_ns, T_world_cam, T_world_link6) -> None:
        def tf(parent, child, T):
            translation, rotation = pose_to_foxglove(T)
            return {"timestamp": stamp, "parent_frame_id": parent, "child_frame_id": child,
                    "translation": translation, "rotation": rotation}

        T_optical_camlink = T_CAM_CAMERALINK
        if T_world_link6 is not None:
            T_link6_camlink = invert_pose(T_world_link6) @ T_world_cam @ T_optical_camlink
            self._publish("/tf", t_ns, tf(S.FRAME_WORLD, S.FRAME_LINK6, T_world_link6))
            self._publish("/tf", t_ns, tf(S.FRAME_LINK6, S.FRAME_CAMERA_LINK, T_link6_camlink))
        else:
            self._publish("/tf", t_ns, tf(S.FRAME_WORLD, S.FRAME_CAMERA_LINK,
                                          T_world_cam @ T_optical_camlink))
        self._publish("/tf", t_ns, tf(S.FRAME_CAMERA_LINK, S.FRAME_CAMERA_OPTICAL,
                                      invert_pose(T_CAM_CAMERALINK)))
        self._publish("/tf", t_ns, tf(S.FRAME_WORLD, S.FRAME_GOAL, self.T_world_goal))

    def _annotations(self, stamp, s_px, s_star_px) -> dict:
        def points(x_px, color, size):
            ok = np.isfinite(x_px).all(axis=1)
            # Foxglove counts from the top-left pixel's corner; 0.001 px is plenty here.
            pts = np.round(x_px[ok] + 0.5, 3).tolist()
            return {"timestamp": stamp, "type": 1,
                    "points": [{"x": u, "y": v} for u, v in pts],
                    "outline_color": color, "outline_colors": [], "fill_color": color,
                    "thickness": size}

        return {"circles": [], "texts": [], "points": [
            points(self.s_goal_px, COLOR_GOAL, 7.0),
            points(s_star_px, COLOR_PLANNED, 6.0),
            points(s_px, COLOR_CURRENT, 5.0)]}

    # -- end ------------------------------------------------------------------------------
    def compute_metrics(self, status: str) -> RunMetrics | None:
        """Metrics of the steps logged so far (None if there is none)."""
        if not self._steps["t_s"]:
            return None
        T = np.array(self._steps["T_world_cam"])
        qn = self._steps["q_norm"]
        q_norm = None if any(x is None for x in qn) else np.array(qn)
        return compute_run_metrics(
            np.array(self._steps["t_s"]), T[:, :3, 3], T[:, :3, :3],
            np.array(self._steps["s_px"]), np.array(self._steps["s_star_px"]),
            self.s_goal_px, self.T_world_goal, self.width, self.height, q_norm,
            status=status, controller=self.controller, features=self.features)

    def finish(self, status: str, metrics: RunMetrics | None = None, *,
               detail: str = "") -> RunMetrics | None:
        """Write the final status and the metrics, then close the file.

        If ``metrics`` is None they are computed from the logged steps. Returns the
        metrics written (None if no step was logged).
        """
        self._check_open()
        status = str(status)
        try:
            if metrics is None:
                try:
                    metrics = self.compute_metrics(status)
                except InputError:
                    metrics = None
            t_ns = max(self._t_ns, 0)
            self._publish("/servo/status", t_ns, {
                "timestamp": _stamp(t_ns), "iteration": max(self.step_count - 1, 0),
                "status": status, "final": True, "detail": str(detail)})
            self._publish_paths(t_ns)
            result = {"status": status, "detail": str(detail),
                      "steps": str(self.step_count),
                      "finished_unix_s": repr(time.time())}
            if metrics is not None:
                metrics_dict = metrics.to_dict() if isinstance(metrics, RunMetrics) else metrics
                result["metrics"] = json.dumps(metrics_dict, default=to_json_value)
            self._writer.add_metadata(S.META_RESULT, result)
            self._writer.finish()
        finally:
            self._finished = True
            self._close_quietly()
        return metrics if isinstance(metrics, RunMetrics) else None

    def _close_quietly(self) -> None:
        self._finished = True
        try:
            self._file.flush()
            os.fsync(self._file.fileno())
        except (OSError, ValueError):
            pass
        try:
            self._file.close()
        except OSError:
            pass
