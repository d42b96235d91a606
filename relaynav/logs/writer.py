"""Write a servo run to an MCAP file that Foxglove opens and ``relaynav review`` reads.

The messages go through the Foxglove SDK (``foxglove-sdk``): one set of channels (the
well-known Foxglove messages where one fits, relaynav's JSON schemas for the rest; see
:mod:`relaynav.logs.schemas`) feeds an MCAP file and, with ``live_port``, a WebSocket
server that Foxglove connects to while the servo runs. ``log_time`` is the wall-clock
time of the run's start plus the simulated time (strictly increasing from step to step).
Chunks are zstd-compressed and small (256 KiB by default) and the open chunk is closed
at least every ``flush_every_s`` seconds, so a killed process loses at most that much:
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

import json
import platform
import sys
import time
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np

from relaynav.errors import InputError, LogError
from relaynav.logs import messages as M
from relaynav.logs import schemas as S
from relaynav.logs.messages import nan_to_null, to_json_value
from relaynav.metrics import RunMetrics, check_array, compute_run_metrics

__all__ = ["RunLogWriter", "DEFAULT_CHUNK_SIZE", "DEFAULT_LIVE_HOST", "DEFAULT_LIVE_PORT",
           "collect_versions", "to_json_value"]

DEFAULT_CHUNK_SIZE = 256 * 1024
"""Bytes of uncompressed messages per chunk: about 4 JPEG frames at 640x480."""

DEFAULT_LIVE_PORT = 8765
DEFAULT_LIVE_HOST = "127.0.0.1"


def collect_versions() -> dict[str, str]:
    """Versions of relaynav and the libraries a run depends on (no import of pybullet)."""
    import cv2

    from relaynav import __version__

    versions = {"relaynav": __version__, "python": platform.python_version(),
                "numpy": np.__version__, "opencv": cv2.__version__}
    for dist in ("foxglove-sdk", "mcap", "zstandard", "pybullet", "scipy"):
        try:
            versions[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            versions[dist] = "not installed"
    return versions


# --- the writer ------------------------------------------------------------------------

class RunLogWriter:
    """Context manager writing one run through the Foxglove SDK: MCAP file and live server.

    Parameters
    ----------
    path : str, Path or None
        Output MCAP file (overwritten); None: no file (e.g. a live view only).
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
    flush_every_s : float
        The open chunk is also closed (and the file flushed) when this many wall-clock
        seconds passed since the last time: a crash loses at most that much of the run.
    path_every : int
        The executed path on ``/scene/paths`` is republished every ``path_every`` steps.
    live_port : int, optional
        Serve the channels live on a Foxglove WebSocket server at this port (0: any free
        port, see :attr:`live_port`); None: no server.
    live_host : str
        The server's address (default 127.0.0.1, this machine only).
    start_unix_ns : int, optional
        Wall-clock time of the run's start, ns since the epoch (default: now).

    On an exception inside the ``with`` block the writer records the final status
    ``"error"`` (``"interrupted"`` for KeyboardInterrupt / SystemExit) and closes the
    file properly; the exception propagates.
    """

    def __init__(self, path, *, config: dict, K, width: int, height: int, T_world_goal,
                 s_goal_px, controller: str, features: str, robot: str | None = None,
                 joint_names=None, jpeg_quality: int = 90,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, flush_every_s: float = 1.0,
                 path_every: int = 5, live_port: int | None = None,
                 live_host: str = DEFAULT_LIVE_HOST, start_unix_ns: int | None = None):
        import foxglove
        from foxglove import channels as fc

        from relaynav.geometry.camera import check_intrinsics

        if not isinstance(config, dict):
            raise InputError(f"config must be a dict, got {type(config).__name__}")
        if path is None and live_port is None:
            raise InputError("RunLogWriter needs a path, a live_port or both")
        self.path = None if path is None else Path(path)
        self.K = check_intrinsics(K)
        self.width, self.height = int(width), int(height)
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"image size must be positive, got {width}x{height}")
        self.T_world_goal = check_array("T_world_goal", T_world_goal, (4, 4))
        self.s_goal_px = check_array("s_goal_px", s_goal_px, (-1, 2))
        self.n_features = self.s_goal_px.shape[0]
        self.controller, self.features = str(controller), str(features)
        self.robot = None if robot is None else str(robot)
        self.joint_names = None if joint_names is None else [str(j) for j in joint_names]
        self.jpeg_quality = int(jpeg_quality)
        self.path_every = max(1, int(path_every))
        self.flush_every_s = float(flush_every_s)
        try:
            config_meta = {str(k): json.dumps(v, default=to_json_value, allow_nan=True)
                           for k, v in config.items()}
        except (TypeError, ValueError) as exc:
            raise InputError(f"config is not JSON-serializable: {exc}") from exc
        self.start_ns = int(time.time_ns() if start_unix_ns is None else start_unix_ns)

        self._context = foxglove.Context()
        self._mcap = None
        self._server = None
        if self.path is not None:
            if self.path.is_dir():
                raise LogError(f"cannot write log {self.path}: it is a directory")
            if not self.path.parent.is_dir():
                raise LogError(f"cannot write log {self.path}: the folder "
                               f"{self.path.parent} does not exist")
            from foxglove.mcap import MCAPCompression, MCAPWriteOptions

            options = MCAPWriteOptions(compression=MCAPCompression.Zstd, profile=S.PROFILE,
                                       chunk_size=int(chunk_size), compression_threads=0)
            try:
                self._mcap = foxglove.open_mcap(self.path, allow_overwrite=True,
                                                context=self._context, writer_options=options)
            except Exception as exc:  # the SDK raises its own error types
                raise LogError(f"cannot write log {self.path}: {exc}") from exc
        self._ch = {
            "/camera/image/compressed": fc.CompressedImageChannel(
                "/camera/image/compressed", context=self._context),
            "/camera/calibration": fc.CameraCalibrationChannel(
                "/camera/calibration", context=self._context),
            "/tf": fc.FrameTransformsChannel("/tf", context=self._context),
            "/camera/annotations": fc.ImageAnnotationsChannel(
                "/camera/annotations", context=self._context),
            "/scene/paths": fc.SceneUpdateChannel("/scene/paths", context=self._context),
            "/robot/joints": fc.JointStatesChannel("/robot/joints", context=self._context),
            "/log": fc.LogChannel("/log", context=self._context),
        }
        for topic, schema in S.JSON_TOPICS.items():
            self._ch[topic] = foxglove.Channel(
                topic, message_encoding=S.MESSAGE_ENCODING, context=self._context,
                schema=foxglove.Schema(name=schema["title"], encoding=S.SCHEMA_ENCODING,
                                       data=S.schema_bytes(schema)))
        if live_port is not None:
            try:
                self._start_server(live_host, int(live_port))
            except LogError:
                if self._mcap is not None:
                    self._mcap.close()
                raise

        versions = collect_versions()
        self._metadata(S.META_RUN, {
            "format_version": S.LOG_FORMAT_VERSION,
            "controller": self.controller, "features": self.features,
            "robot": json.dumps(self.robot),
            "joint_names": json.dumps(self.joint_names),
            "width": str(self.width), "height": str(self.height),
            "K": json.dumps(self.K.tolist()),
            "T_world_goal": json.dumps(self.T_world_goal.tolist()),
            "s_goal_px": json.dumps(nan_to_null(self.s_goal_px)),
            "created_unix_s": repr(time.time()),
            "start_unix_ns": str(self.start_ns),
            "time_base": S.TIME_BASE,
            "argv": json.dumps(sys.argv),
        })
        self._metadata(S.META_CONFIG, config_meta)
        self._metadata(S.META_VERSIONS, versions)

        self._t_ns = -1          # simulated time of the last step
        self._last_status = "running"
        self._planned_c_world: np.ndarray | None = None
        self._steps: dict[str, list] = {k: [] for k in
                                        ("t_s", "T_world_cam", "s_px", "s_star_px", "q_norm")}
        self._finished = False
        self._last_flush = time.monotonic()
        # The run's first messages, at its start: the camera and the goal frame.
        stamp = M.timestamp(self.start_ns)
        self._ch["/camera/calibration"].log(M.camera_calibration(self.K, self.width, self.height, stamp), log_time=self.start_ns)
        self._log_text(self.start_ns, 2, f"run started: controller {self.controller}, "
                       f"features {self.features}, robot {self.robot or 'free camera'}")
        self._flush()

    # -- live server -----------------------------------------------------------------------
    def _start_server(self, host: str, port: int) -> None:
        import threading

        import foxglove

        subscribed = self._subscribed = threading.Event()

        class _Listener:
            def on_subscribe(self, client, channel):
                subscribed.set()

        try:
            self._server = foxglove.start_server(name="relaynav", host=host, port=port,
                                                 context=self._context,
                                                 server_listener=_Listener())
        except Exception as exc:
            raise LogError(f"cannot start the live server on {host}:{port}: {exc}") from exc
        self.live_host = host

    @property
    def live_port(self) -> int | None:
        """The live server's port (None without a server)."""
        return None if self._server is None else int(self._server.port)

    @property
    def live_url(self) -> str | None:
        """``ws://host:port`` of the live server (None without a server)."""
        return None if self._server is None else f"ws://{self.live_host}:{self.live_port}"

    def wait_for_viewer(self, timeout_s: float) -> bool:
        """Block until a client subscribed to a channel, or ``timeout_s``; True if one did."""
        if self._server is None:
            return False
        return self._subscribed.wait(timeout=max(0.0, float(timeout_s)))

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
    def _wall_ns(self, t_sim_ns: int) -> int:
        return self.start_ns + max(int(t_sim_ns), 0)

    def _publish_json(self, topic: str, t_ns: int, message: dict) -> None:
        self._ch[topic].log(M.dumps(message), log_time=t_ns)

    def _metadata(self, name: str, data: dict) -> None:
        if self._mcap is not None:
            self._mcap.write_metadata(name, {str(k): str(v) for k, v in data.items()})

    def _log_text(self, t_ns: int, level: int, text: str) -> None:
        from foxglove.messages import Log, LogLevel

        levels = {1: LogLevel.Debug, 2: LogLevel.Info, 3: LogLevel.Warning, 4: LogLevel.Error}
        self._ch["/log"].log(Log(timestamp=M.timestamp(t_ns), level=levels[level],
                                 message=text, name="relaynav"), log_time=t_ns)

    def _flush(self, force: bool = True) -> None:
        now = time.monotonic()
        if self._mcap is not None and (force or now - self._last_flush >= self.flush_every_s):
            self._mcap.flush()
            self._last_flush = now

    def _check_open(self) -> None:
        if self._finished:
            raise LogError(f"log {self.path} is already finished")

    @property
    def finished(self) -> bool:
        return self._finished

    @property
    def step_count(self) -> int:
        return len(self._steps["t_s"])

    # -- faults ---------------------------------------------------------------------------
    def log_fault_spec(self, spec: dict) -> None:
        """Record the faults injected into the run (metadata ``relaynav.faults``) and open
        the ``/faults`` topic (only a run with faults has it); call before the first step."""
        import foxglove

        self._check_open()
        self._metadata(S.META_FAULTS, {str(k): json.dumps(v, default=to_json_value) for k, v in spec.items()})
        for topic, schema in S.FAULT_TOPICS.items():
            if topic not in self._ch:
                self._ch[topic] = foxglove.Channel(
                    topic, message_encoding=S.MESSAGE_ENCODING, context=self._context,
                    schema=foxglove.Schema(name=schema["title"], encoding=S.SCHEMA_ENCODING,
                                           data=S.schema_bytes(schema)))
        self._log_text(self.start_ns, 3, "faults injected: " + ", ".join(
            f"{k}={v}" for k, v in spec.items() if v and k != "seed"))

    def log_calibration(self, report: dict) -> None:
        """Record what the self-calibration on the way did (metadata ``relaynav.calibration``:
        the K used at each stage, when and why it changed, its standard deviation, the
        replans); call before :meth:`finish`."""
        self._check_open()
        self._metadata(S.META_CALIBRATION, {str(k): json.dumps(v, default=to_json_value) for k, v in report.items()})

    def log_note(self, t_s: float, text: str, level: int = 2) -> None:
        """A line of text on ``/log`` at the run time ``t_s`` (s, >= 0): what a reader of the
        log should know from then on (e.g. where a calibrating turn ends). ``level``: 1 debug,
        2 info, 3 warning, 4 error."""
        self._check_open()
        if level not in (1, 2, 3, 4):
            raise InputError(f"log_note level must be 1, 2, 3 or 4, got {level!r}")
        t_s = float(t_s)
        if not np.isfinite(t_s) or t_s < 0:
            raise InputError(f"log_note t_s must be a finite time >= 0, got {t_s}")
        self._log_text(self._wall_ns(int(round(t_s * 1e9))), level, str(text))

    def log_faults(self, t_s: float, step: dict) -> None:
        """Record what the faults did at the step of time ``t_s`` (a
        :class:`relaynav.sim.faults.FaultStep` as a dict) on ``/faults``."""
        self._check_open()
        if "/faults" not in self._ch:
            raise LogError("log_faults before log_fault_spec: the run's faults are not recorded")
        t_ns = self._wall_ns(int(round(float(t_s) * 1e9)))
        self._publish_json("/faults", t_ns, {"timestamp": M.stamp(t_ns), **{
            k: to_json_value(v) if isinstance(v, np.generic) else v for k, v in step.items()}})

    # -- plan -----------------------------------------------------------------------------
    def log_plan(self, T_world_cam_planned, s_star_px_planned=None, *,
                 t_planned_s=None, summary: dict | None = None, t_start_s: float | None = None) -> None:
        """Record the planned trajectory (call before the first step), and again for each plan
        that replaces it during the run (a replan: ``t_start_s``, the run time it took over;
        the log keeps every plan, a reader's plan is the last one, the ``relaynav.plan``
        summary stays the first plan's). A run's first plan may also start later than its
        first step (``t_start_s``: a relay run's plan after its calibrating turn); it is
        then logged at that time, after the steps before it.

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
        t_start_s : float, optional
            A replan's start (s of run time); None for the run's first plan.
        """
        self._check_open()
        T_plan = check_array("T_world_cam_planned", T_world_cam_planned, (-1, 4, 4))
        p = T_plan.shape[0]
        s_plan = None
        if s_star_px_planned is not None:
            s_plan = check_array("s_star_px_planned", s_star_px_planned,
                               (p, self.n_features, 2))
        t_plan = None
        if t_planned_s is not None:
            t_plan = check_array("t_planned_s", t_planned_s, (p,))
        c_plan = T_plan[:, :3, 3]
        doc = {"T_world_cam": nan_to_null(T_plan),
               "s_star_px": None if s_plan is None else nan_to_null(s_plan),
               "t_s": None if t_plan is None else nan_to_null(t_plan),
               "t_start_s": None if t_start_s is None else float(t_start_s)}
        t_ns = self._wall_ns(self._t_ns if t_start_s is None else int(round(float(t_start_s) * 1e9)))
        if self._mcap is not None:
            self._mcap.attach(create_time=time.time_ns(), log_time=t_ns,
                              name=S.ATTACHMENT_PLAN, media_type="application/json",
                              data=M.dumps(doc))
        first = self._planned_c_world is None
        self._planned_c_world = c_plan
        if not first:  # a replan: the summary stays the first plan's
            self._flush()
            return
        info = {"poses": str(p),
                "has_image_trajectory": json.dumps(s_plan is not None),
                "path_length_m": repr(float(np.linalg.norm(np.diff(c_plan, axis=0),
                                                           axis=1).sum()))}
        for k, v in (summary or {}).items():
            info[str(k)] = json.dumps(v, default=to_json_value)
        self._metadata(S.META_PLAN, info)
        self._publish_paths(t_ns)
        self._flush()

    def _publish_paths(self, t_ns: int) -> None:
        executed = (np.array([T[:3, 3] for T in self._steps["T_world_cam"]])
                    if self._steps["T_world_cam"] else None)
        self._ch["/scene/paths"].log(M.scene_paths(M.timestamp(t_ns), self.T_world_goal,
                                                   self._planned_c_world, executed), log_time=t_ns)

    # -- steps ----------------------------------------------------------------------------
    def log_step(self, t_s: float, *, T_world_cam, T_world_link6=None, s_px, s_star_px=None,
                 v_cam, w_cam, q=None, q_norm=None, image_rgb=None,
                 status: str = "running", s_true_px=None) -> None:
        """Record one control step.

        Parameters
        ----------
        t_s : float
            Simulated time, seconds (>= 0, strictly increasing from step to step); the
            messages are stamped with the run's wall-clock start plus ``t_s``.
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
        from foxglove.messages import (CompressedImage, JointState, JointStates)

        self._check_open()
        n = self.n_features
        T_world_cam = check_array("T_world_cam", T_world_cam, (4, 4))
        T_world_link6 = (None if T_world_link6 is None
                         else check_array("T_world_link6", T_world_link6, (4, 4)))
        s_px = check_array("s_px", s_px, (n, 2))
        s_star_px = (np.full((n, 2), np.nan) if s_star_px is None
                     else check_array("s_star_px", s_star_px, (n, 2)))
        v_cam = check_array("v_cam", v_cam, (3,))
        w_cam = check_array("w_cam", w_cam, (3,))
        q = None if q is None else check_array("q", q, (-1,))
        q_norm = None if q_norm is None else check_array("q_norm", q_norm, (-1,))
        t_s = float(t_s)
        if not np.isfinite(t_s) or t_s < 0:
            raise InputError(f"t_s must be a finite time >= 0, got {t_s}")
        t_sim_ns = int(round(t_s * 1e9))
        if t_sim_ns <= self._t_ns:
            raise InputError(f"t_s must increase from step to step: got {t_s} s after "
                             f"{self._t_ns / 1e9} s")
        jpeg = None
        if image_rgb is not None:
            jpeg = M.encode_jpeg(image_rgb, self.jpeg_quality)

        k = self.step_count
        self._t_ns = t_sim_ns
        t_ns = self._wall_ns(t_sim_ns)
        status = str(status)
        if status != self._last_status:
            self._log_text(t_ns, 2, f"step {k}: status {status}")
        self._last_status = status
        stamp = M.timestamp(t_ns)
        jstamp = M.stamp(t_ns)

        if jpeg is not None:
            self._ch["/camera/image/compressed"].log(CompressedImage(
                timestamp=stamp, frame_id=S.FRAME_CAMERA_OPTICAL, data=jpeg, format="jpeg"),
                log_time=t_ns)
            self._ch["/camera/calibration"].log(M.camera_calibration(self.K, self.width, self.height, stamp), log_time=t_ns)
        self._ch["/tf"].log(M.frame_transforms(stamp, T_world_cam, T_world_link6, self.T_world_goal),
                           log_time=t_ns)
        self._ch["/camera/annotations"].log(M.image_annotations(stamp, self.s_goal_px, s_star_px, s_px),
                                            log_time=t_ns)
        d_goal, d_star = s_px - self.s_goal_px, s_px - s_star_px
        self._publish_json("/servo/errors", t_ns, {
            "timestamp": jstamp, "iteration": k,
            "tracking_error_px": M.mean_dist(s_px, s_star_px),
            "goal_error_px": M.mean_dist(s_px, self.s_goal_px),
            "goal_error_coords_px": nan_to_null(np.round(d_goal.ravel(), 3)),
            "tracking_error_coords_px": nan_to_null(np.round(d_star.ravel(), 3))})
        self._publish_json("/servo/velocity", t_ns, {
            "timestamp": jstamp, "frame_id": S.FRAME_CAMERA_OPTICAL,
            "v": dict(zip("xyz", nan_to_null(v_cam))), "w": dict(zip("xyz", nan_to_null(w_cam)))})
        if q is not None:
            names = self.joint_names or [f"joint{i + 1}" for i in range(len(q))]
            self._ch["/robot/joints"].log(JointStates(timestamp=stamp, joints=[
                JointState(name=name, position=float(x)) for name, x in zip(names, q)]),
                log_time=t_ns)
        self._publish_json("/servo/status", t_ns, {"timestamp": jstamp, "iteration": k,
                                                   "status": self._last_status, "final": False,
                                                   "detail": ""})
        self._publish_json("/servo/step", t_ns, {
            "timestamp": jstamp, "iteration": k, "t_s": t_s,
            "T_world_cam": nan_to_null(T_world_cam.ravel()),
            "T_world_link6": None if T_world_link6 is None else nan_to_null(T_world_link6.ravel()),
            "s_px": nan_to_null(s_px), "s_star_px": nan_to_null(s_star_px),
            "v_cam": nan_to_null(v_cam), "w_cam": nan_to_null(w_cam),
            "q": None if q is None else nan_to_null(q),
            "q_norm": None if q_norm is None else nan_to_null(q_norm),
            "s_true_px": None if s_true_px is None else nan_to_null(check_array("s_true_px", s_true_px, (n, 2))),
            "status": self._last_status})

        self._steps["t_s"].append(t_s)
        self._steps["T_world_cam"].append(T_world_cam)
        self._steps["s_px"].append(s_px)
        self._steps["s_star_px"].append(s_star_px)
        self._steps["q_norm"].append(q_norm)
        if k % self.path_every == 0:
            self._publish_paths(t_ns)
        self._flush(force=False)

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
        """Write the final status and the metrics, then close the file and the server.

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
            t_ns = self._wall_ns(self._t_ns)
            self._publish_json("/servo/status", t_ns, {
                "timestamp": M.stamp(t_ns), "iteration": max(self.step_count - 1, 0),
                "status": status, "final": True, "detail": str(detail)})
            self._log_text(t_ns, 2 if status == "converged" else 3,
                           f"run ended: {status}" + (f" ({detail})" if detail else ""))
            self._publish_paths(t_ns)
            result = {"status": status, "detail": str(detail),
                      "steps": str(self.step_count),
                      "finished_unix_s": repr(time.time())}
            if metrics is not None:
                metrics_dict = metrics.to_dict() if isinstance(metrics, RunMetrics) else metrics
                result["metrics"] = json.dumps(metrics_dict, default=to_json_value)
            self._metadata(S.META_RESULT, result)
        finally:
            self._finished = True
            self._close_quietly()
        return metrics if isinstance(metrics, RunMetrics) else None

    def _close_quietly(self) -> None:
        self._finished = True
        if self._mcap is not None:
            try:
                self._mcap.close()
            except Exception:  # noqa: BLE001 - closing must not raise over the run's error
                pass
            self._mcap = None
        for ch in self._ch.values():
            try:
                ch.close()
            except Exception:  # noqa: BLE001
                pass
        if self._server is not None:
            try:
                self._server.stop()
            except Exception:  # noqa: BLE001
                pass
            self._server = None
