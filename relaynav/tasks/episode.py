"""One simulated episode: the setup and the servo run that every task shares.

A task (two views, potential field, relays) differs only in how it plans and what it
tracks. Everything else is here, written once:

1. :func:`open_episode`: the scene, the simulator, the goal and start renders (with the
   reachability errors a user can act on);
2. :func:`run_episode`: the MCAP log, the progress bar, the servo loop, the metrics;
   with the steps the camera made before the servo (:class:`PreludeSteps`, a relay run's
   calibrating turn) first on the same timeline.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass

import numpy as np

from relaynav.errors import InputError, SimulationError
from relaynav.metrics import RunMetrics, compute_run_metrics, truth_errors
from relaynav.servo.loop import ServoConfig, ServoResult, run_servo
from relaynav.tasks.config import TaskConfig, pose_from_6


class FreeCamera:
    """The simulator's free camera as a :class:`relaynav.servo.protocols.Robot` (no joints)."""

    def __init__(self, sim):
        self.sim = sim

    def T_world_cam(self):
        return self.sim.T_world_cam()

    def apply_camera_twist(self, twist_cam, dt_s):
        return self.sim.apply_camera_twist(twist_cam, dt_s)

    def normalized_joints(self):
        return None

    def at_joint_limit(self):
        return False

    def in_self_collision(self):
        return False


@dataclass(frozen=True, eq=False)
class Episode:
    """A scene in a running simulator, with the camera's goal and start views rendered.

    sim : the open :class:`relaynav.sim.simulator.Simulator` (camera at the start pose).
    K_true : (3, 3) the simulated camera's intrinsics. width_px, height_px : image size.
    T_world_goal, T_world_start : (4, 4) camera poses. goal_frame, start_frame : renders.
    d_true_m : distance from the goal camera to the scene's reference plane.
    """

    cfg: TaskConfig
    scene: object
    sim: object
    K_true: np.ndarray
    width_px: int
    height_px: int
    T_world_goal: np.ndarray
    T_world_start: np.ndarray
    goal_frame: object
    start_frame: object
    d_true_m: float

    @property
    def robot(self):
        """The loop's robot: the arm itself, or the free camera."""
        return self.sim if self.cfg.robot == "xarm6" else FreeCamera(self.sim)

    @property
    def has_arm(self) -> bool:
        return self.cfg.robot == "xarm6"


def plane_distance_m(scene, T_world_cam: np.ndarray) -> float:
    """Distance from a camera centre to the scene's reference plane."""
    return float(abs(scene.plane_normal_world @ (T_world_cam[:3, 3] - scene.plane_point_world)))


def task_poses(cfg: TaskConfig, scene, goal=None) -> tuple[np.ndarray | None, np.ndarray]:
    """``(T_world_goal, T_world_start)`` of a task: the goal pose (that of the goal image
    ``goal`` when given, None if it has none; else ``cfg.goal_pose`` or the scene's home
    view) and the start: ``cfg.start_pose``, else the goal displaced by ``cfg.displacement``."""
    if goal is not None:
        T_world_goal = None if goal.T_world_cam is None else np.array(goal.T_world_cam, float)
    elif cfg.goal_pose is None:
        T_world_goal = scene.T_world_home_cam.copy()
    else:
        T_world_goal = pose_from_6(cfg.goal_pose, "goal pose")
    if cfg.start_pose is not None:
        return T_world_goal, pose_from_6(cfg.start_pose, "start pose")
    if T_world_goal is None:
        raise InputError(f"the goal image {goal.path} records no pose (and is no database image with a "
                         "stored pose), so there is nothing to displace the start from: give the start "
                         "with --start-pose X Y Z RX RY RZ")
    return T_world_goal, T_world_goal @ pose_from_6(cfg.displacement, "displacement")


def open_episode(cfg: TaskConfig, stack: contextlib.ExitStack, *, width_px: int | None = None,
                 height_px: int | None = None, goal=None) -> Episode:
    """Open the simulator of ``cfg`` in ``stack`` and render the goal and start views.

    The image size is ``width_px x height_px`` when given (a relay task renders at its
    database's size), else the configuration's. ``goal``: a
    :class:`~relaynav.tasks.goal_image.GoalImage`, the goal view itself (the camera takes
    its size); its pose, if known, is the goal pose, else ``T_world_goal`` is NaN (no
    pose errors in the metrics). Raises :class:`SimulationError` for an unknown scene or
    a pose the robot cannot reach, naming which.
    """
    from relaynav.sim.scene import load_scene
    from relaynav.sim.simulator import Frame, Simulator

    scene = load_scene(cfg.scene)
    T_world_goal, T_world_start = task_poses(cfg, scene, goal)
    if goal is not None:
        gw, gh = goal.size
        want = (width_px or cfg.width_px, height_px or cfg.height_px)
        if want[0] is not None and (want[0], want[1]) != (gw, gh):
            raise InputError(f"the goal image {goal.path} is {gw}x{gh}, the camera "
                             f"{'(the database images) ' if width_px else ''}is {want[0]}x{want[1]}")
        width_px, height_px = gw, gh
    sim = stack.enter_context(Simulator(scene, robot=cfg.robot, renderer=cfg.renderer,
                                        width=width_px or cfg.width_px, height=height_px or cfg.height_px))
    if T_world_goal is not None:
        try:
            sim.set_camera_pose(T_world_goal)
        except SimulationError as exc:
            raise SimulationError(f"the goal pose is unreachable for the {cfg.robot}: {exc}") from None
        goal_frame = sim.render()
        if goal is not None:
            goal_frame = Frame(rgb=goal.rgb, depth_m=goal_frame.depth_m, T_world_cam=T_world_goal)
    else:
        T_world_goal = np.full((4, 4), np.nan)
        goal_frame = Frame(rgb=goal.rgb, depth_m=np.full(goal.rgb.shape[:2], np.inf, np.float32),
                           T_world_cam=T_world_goal)
    try:
        sim.set_camera_pose(T_world_start)
    except SimulationError as exc:
        what = "--start-pose" if cfg.start_pose is not None else "goal pose + displacement"
        raise SimulationError(f"the start pose ({what}) is unreachable for the "
                              f"{cfg.robot}: {exc}") from None
    start_frame = sim.render()
    known = bool(np.all(np.isfinite(T_world_goal)))
    # Without the goal's pose the controller is given the start's distance to the plane.
    return Episode(cfg=cfg, scene=scene, sim=sim, K_true=np.array(sim.K), width_px=sim.width, height_px=sim.height,
                   T_world_goal=T_world_goal, T_world_start=T_world_start, goal_frame=goal_frame,
                   start_frame=start_frame,
                   d_true_m=plane_distance_m(scene, T_world_goal if known else T_world_start))


def no_run_metrics(cfg: TaskConfig, status: str, controller: str | None = None) -> RunMetrics:
    """The metrics of a task that ended before its first step (e.g. ``no_plan``)."""
    return RunMetrics(status=status, iterations=0, sim_time_s=0.0, final_error_px=None, max_tracking_error_px=None,
                      final_position_error_m=None, final_rotation_error_deg=None, path_length_m=0.0,
                      straight_line_deviation=None, min_border_margin_px=None, min_joint_margin=None,
                      controller=controller or cfg.controller, features=cfg.features)


@dataclass(frozen=True)
class EpisodeLog:
    """What the log of a run records besides its steps: the run's settings and its plan.

    config : JSON-able settings. s_goal_px : (n, 2) goal features. controller : its name.
    T_world_plan : (m, 4, 4) planned camera poses, x_plan_px : optional (m, n, 2) planned
    features, t_plan_s : (m,) their times; plan_summary : JSON-able facts of the plan.
    """

    config: dict
    s_goal_px: np.ndarray
    controller: str
    T_world_plan: np.ndarray | None = None
    x_plan_px: np.ndarray | None = None
    t_plan_s: np.ndarray | None = None
    plan_summary: dict | None = None


@dataclass(frozen=True)
class LiveView:
    """Serve a run live to Foxglove (a WebSocket server on the log's channels).

    port : 0 for any free port. host : the address to bind (default this machine only).
    wait_s : before the servo starts, wait up to this long for a viewer to subscribe.
    on_ready : called with the server's ``ws://host:port`` URL once it listens.
    """

    port: int = 8765
    host: str = "127.0.0.1"
    wait_s: float = 0.0
    on_ready: object = None


@dataclass(frozen=True, eq=False)
class PreludeSteps:
    """Steps the camera made before the servo run, with features of their own (a relay run's
    calibrating turn about the camera centre, :mod:`relaynav.tasks.relay_calibration`).

    :func:`run_episode` logs them first, from t = 0, and the servo run after them: its time
    t on the log's timeline is ``end_s + t``. Their features are the log's first ``p``
    features (no goal position, no planned position), the servo's follow them.

    name : in words ("calibrating turn"). status : each step's status in the log.
    t_s : (m,) times from 0, strictly increasing, all before ``end_s``; end_s : when the
    prelude ended and the servo started, s. T_world_cam : (m, 4, 4) camera poses;
    T_world_link6 : (m, 4, 4) the arm's flange or None (free camera). s_px : (m, p, 2) the
    features measured (NaN: lost). twist_cam : (m, 6) the command, camera frame, m/s and
    rad/s. q, q_norm : (m, k) joints (rad, and normalized to [-1, 1]) or None.
    images_rgb : m (H, W, 3) uint8 renders, or None (not kept: no log was written).
    s_true_px : (m, p, 2) the features' true positions (simulation, EVALUATION ONLY) or None.
    """

    name: str
    status: str
    t_s: np.ndarray
    end_s: float
    T_world_cam: np.ndarray
    T_world_link6: np.ndarray | None
    s_px: np.ndarray
    twist_cam: np.ndarray
    q: np.ndarray | None = None
    q_norm: np.ndarray | None = None
    images_rgb: tuple | None = None
    s_true_px: np.ndarray | None = None

    def __post_init__(self):
        m = len(self.t_s)
        if m == 0:
            raise InputError(f"the {self.name} has no step")
        if self.s_px.shape[:1] != (m,) or self.T_world_cam.shape != (m, 4, 4) or self.twist_cam.shape != (m, 6):
            raise InputError(f"the {self.name}'s arrays do not have one row per step ({m}): s_px "
                             f"{self.s_px.shape}, T_world_cam {self.T_world_cam.shape}, twist_cam {self.twist_cam.shape}")
        if np.any(np.diff(self.t_s) <= 0) or self.t_s[0] < 0 or not self.end_s > self.t_s[-1]:
            raise InputError(f"the {self.name}'s times must increase from 0 and end before end_s "
                             f"({self.t_s[0]:.3f}-{self.t_s[-1]:.3f} s, end_s {self.end_s:.3f} s)")

    @property
    def steps(self) -> int:
        return len(self.t_s)

    @property
    def n_points(self) -> int:
        return int(self.s_px.shape[1])


def _servo_in_log(prelude: PreludeSteps | None, x_px: np.ndarray | None) -> np.ndarray | None:
    """``x_px`` (..., n, 2) of the servo's features as the log's columns: after the
    prelude's own features (NaN there); unchanged without a prelude."""
    if prelude is None or x_px is None:
        return x_px
    x_px = np.asarray(x_px, dtype=float)
    pad = np.full(x_px.shape[:-2] + (prelude.n_points, 2), np.nan)
    return np.concatenate([pad, x_px], axis=-2)


def _prelude_in_log(prelude: PreludeSteps, x_px: np.ndarray, n: int) -> np.ndarray:
    """The prelude's features (m, p, 2) as the log's columns: before the servo's ``n`` (NaN there)."""
    return np.concatenate([np.asarray(x_px, dtype=float), np.full((len(x_px), n, 2), np.nan)], axis=1)


#: The nominal run duration the faults are timed on when the law has no plan (IBVS), s.
NOMINAL_FAULT_DURATION_S = 6.0


@dataclass(frozen=True, eq=False)
class FaultSetup:
    """A run's faults in place: the injector, the features and the law the loop is given."""

    injector: object
    features: object
    controller: object
    render: object


def setup_faults(ep: Episode, features, controller, *, plan_end_s: float, log: EpisodeLog | None,
                 truth) -> FaultSetup | None:
    """The faults of ``ep.cfg.faults`` injected into the episode (None without faults).

    The occluder is placed to hide its fraction of the features (their physical points:
    ``truth``) from the planned camera pose in the middle of the occlusion; the features
    pass through the faults (the image tracker aligns every feature against the goal image
    warped to each frame, :class:`relaynav.features.alignment.WarpAlignTracker`, so a feature
    hidden for a while comes back when it is visible); the law is replaced by its fault-tolerant form
    (:class:`relaynav.servo.safety.FaultTolerantLaw`) when it has one.
    """
    from relaynav.servo.safety import FaultTolerantLaw
    from relaynav.sim.faults import FaultInjector, parse_faults

    cfg = ep.cfg
    spec = parse_faults(cfg.faults, cfg.seed)
    if not spec.active:
        return None
    law = FaultTolerantLaw.wrap(controller, cfg.dt_s)
    if law is None:
        raise InputError(f"--fault: the {getattr(controller, 'name', 'given')} control law has no answer to faults "
                         "(the planned, potential and ibvs controllers of a two-view task have one)")
    duration = plan_end_s if plan_end_s > 0 else NOMINAL_FAULT_DURATION_S
    injector = FaultInjector(spec, ep.sim, duration, cfg.dt_s)
    if spec.occlusion:
        if truth is None:
            raise InputError("--fault occlusion places its occluder from the features' true points, which need "
                             "the goal pose: give a goal with a known pose")
        _, t1, t2, _ = injector.schedule_s()
        T_ref = ep.T_world_start
        if log is not None and log.T_world_plan is not None and log.t_plan_s is not None:
            k = int(np.argmin(np.abs(np.asarray(log.t_plan_s) - 0.5 * (t1 + t2))))
            T_ref = np.asarray(log.T_world_plan)[k]
        injector.add_occluder(truth.p_world, T_ref)
    step = {"k": 0}

    def render():
        # the loop renders once per step, before it measures: the k-th render is at k dt
        injector.set_time(step["k"] * cfg.dt_s)
        step["k"] += 1
        return injector.render()

    return FaultSetup(injector=injector, features=injector.wrap_features(features, ep.K_true),
                      controller=law, render=render)


def run_episode(ep: Episode, features, controller, *, s_goal_px: np.ndarray, controller_name: str,
                plan_end_s: float, max_time_s: float, log_path=None, log: EpisodeLog | None = None,
                progress: bool = False, render_frames: bool = True,
                live: LiveView | None = None, truth=None,
                before_finish=None, prelude: PreludeSteps | None = None) -> tuple[ServoResult, RunMetrics]:
    """Servo from the start pose, logging and showing progress; return the record and metrics.

    ``render_frames``: the features need the rendered image (image mode); in ideal mode
    the simulator renders only for the log. ``live``: also serve the log's channels to
    Foxglove while the servo runs (with or without a log file). ``truth``: a
    :class:`relaynav.tasks.groundtruth.FeatureTruth`; the metrics then hold the errors
    against it (measured vs true, true vs planned). With ``ep.cfg.faults`` the run meets them
    (:func:`setup_faults`) and each step's faults go to the log's ``/faults`` topic.
    ``before_finish(writer)``: called with the log's writer after the last step, before the
    file is closed (what only the end of the run knows, e.g. the self-calibration's report).

    ``prelude``: steps the camera made before (:class:`PreludeSteps`), at their own times
    from 0; the servo starts at ``prelude.end_s`` of the log's timeline, and its steps, its
    plan (``log.t_plan_s`` are the servo's times, offset here) and its faults are logged at
    that offset. The metrics are then those of the whole run, the prelude included (time,
    steps, path length, border margin, measurement errors; the tracking error is the plan's
    only: a prelude has no reference), as the log's are. The returned record is the servo's,
    in its own time from 0. Without a prelude nothing changes.
    """
    cfg, sim = ep.cfg, ep.sim
    faults = setup_faults(ep, features, controller, plan_end_s=plan_end_s, log=log, truth=truth) \
        if cfg.faults else None
    render = sim.render if render_frames else None
    if faults is not None:
        features, controller, render = faults.features, faults.controller, faults.render
    t0_s = 0.0 if prelude is None else float(prelude.end_s)   # the servo's t = 0 on the log's timeline
    with contextlib.ExitStack() as stack:
        writer = None
        if log is not None and (log_path is not None or live is not None):
            from relaynav.logs import RunLogWriter

            writer = stack.enter_context(RunLogWriter(
                log_path, config=log.config, K=ep.K_true, width=ep.width_px, height=ep.height_px,
                T_world_goal=ep.T_world_goal, s_goal_px=_servo_in_log(prelude, log.s_goal_px),
                controller=log.controller,
                features=cfg.features, robot=cfg.robot if ep.has_arm else None,
                live_port=None if live is None else live.port,
                live_host="127.0.0.1" if live is None else live.host))
            if live is not None:
                if live.on_ready is not None:
                    live.on_ready(writer.live_url)
                if live.wait_s > 0:
                    writer.wait_for_viewer(live.wait_s)
            if prelude is not None:
                _log_prelude(writer, prelude, len(log.s_goal_px), truth is not None)
            if log.T_world_plan is not None:
                t_plan = log.t_plan_s if prelude is None or log.t_plan_s is None else log.t_plan_s + t0_s
                writer.log_plan(log.T_world_plan, _servo_in_log(prelude, log.x_plan_px), t_planned_s=t_plan,
                                summary=log.plan_summary or {}, t_start_s=None if prelude is None else t0_s)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = stack.enter_context(tqdm(total=max_time_s, unit="sim s", desc=f"{controller_name} run",
                                           bar_format="{l_bar}{bar}| {n:.1f}/{total:.0f} sim s [{elapsed}]"))

        s_true = []

        def on_step(k, t_s, rec):
            if truth is not None:
                depth = None if rec["frame"] is None else rec["frame"].depth_m
                s_true.append(truth.true_positions(rec["T_world_cam"], depth))
            if faults is not None:
                hidden = -1
                if truth is not None and rec["frame"] is not None:
                    seen = np.all(np.isfinite(truth.true_positions(rec["T_world_cam"])), axis=1)
                    hidden = int(np.sum(seen & ~np.all(np.isfinite(s_true[-1]), axis=1)))
                # (no frame: the steps of a safe stop, which neither render nor measure)
                meas = faults.features.last_measurement if rec["frame"] is not None else None
                fs = faults.injector.record(t_s, rec["frame"] is not None and faults.features.frame_lost,
                                            None if meas is None else meas.t_measured_s, hidden)
                if writer is not None:
                    writer.log_faults(t_s + t0_s, fs.to_dict())
            if writer is None:
                return
            frame = rec["frame"] if rec["frame"] is not None else sim.render()  # ideal mode: for the log only
            writer.log_step(t_s + t0_s, T_world_cam=rec["T_world_cam"],
                            T_world_link6=sim.T_world_link6() if ep.has_arm else None,
                            s_px=_servo_in_log(prelude, rec["s_px"]),
                            s_star_px=_servo_in_log(prelude, rec["s_star_px"]), v_cam=rec["twist_cam"][:3],
                            w_cam=rec["twist_cam"][3:], q=rec["q"], q_norm=rec["q_norm"], image_rgb=frame.rgb,
                            s_true_px=_servo_in_log(prelude, s_true[-1]) if truth is not None else None)

        sim.set_camera_pose(ep.T_world_start)
        safety = None
        if faults is not None:
            from relaynav.servo.safety import SafetyLimits

            safety = SafetyLimits()
            if writer is not None:
                writer.log_fault_spec(faults.injector.spec.to_dict())
        res = run_servo(ep.robot, features, controller,
                        ServoConfig(dt_s=cfg.dt_s, max_time_s=max_time_s, safety=safety),
                        render=render, on_step=on_step, progress=bar,
                        T_world_goal=ep.T_world_goal, plan_end_s=plan_end_s)
        t, T, s_px, s_star, q_norm = res.t_s, res.T_world_cam, res.s_px, res.s_star_px, res.q_norm
        s_goal, s_true_all = s_goal_px, (np.stack(s_true) if s_true else None)
        if prelude is not None:
            # the whole run: the prelude's steps, then the servo's at its offset, on the log's columns
            n = np.asarray(s_goal_px).shape[0]
            t = np.concatenate([prelude.t_s, res.t_s + t0_s])
            T = np.concatenate([prelude.T_world_cam, res.T_world_cam])
            s_px = np.concatenate([_prelude_in_log(prelude, prelude.s_px, n), _servo_in_log(prelude, res.s_px)])
            s_star = np.concatenate([np.full((prelude.steps, prelude.n_points + n, 2), np.nan),
                                     _servo_in_log(prelude, res.s_star_px)])
            q_norm = None if prelude.q_norm is None or res.q_norm is None else np.concatenate([prelude.q_norm,
                                                                                                res.q_norm])
            s_goal = _servo_in_log(prelude, s_goal_px)
            if s_true_all is not None:
                pre = (np.full((prelude.steps, prelude.n_points, 2), np.nan) if prelude.s_true_px is None
                       else prelude.s_true_px)
                s_true_all = np.concatenate([_prelude_in_log(prelude, pre, n), _servo_in_log(prelude, s_true_all)])
        metrics = compute_run_metrics(t, T[:, :3, 3], T[:, :3, :3], s_px, s_star, s_goal,
                                      ep.T_world_goal, ep.width_px, ep.height_px, q_norm=q_norm,
                                      status=res.status, controller=controller_name, features=cfg.features)
        if truth is not None and s_true:
            te = truth_errors(s_px, s_star, s_true_all)
            metrics = dataclasses.replace(
                metrics, measurement_error_median_px=te.measurement_median_px,
                measurement_error_max_px=te.measurement_max_px, true_tracking_error_median_px=te.tracking_median_px,
                true_tracking_error_max_px=te.tracking_max_px)
        if writer is not None:
            if before_finish is not None:
                before_finish(writer)  # what only the end of the run knows, written before the file closes
            detail = res.message if prelude is None else (
                f"{res.message} (times from the {prelude.name}'s end, t = {t0_s:.2f} s of the log)")
            writer.finish(res.status, metrics, detail=detail)
    return res, metrics


def _log_prelude(writer, prelude: PreludeSteps, n: int, with_truth: bool) -> None:
    """The prelude's steps (its features the log's first columns, before the servo's ``n``),
    with a note at its start and end on ``/log``."""
    p = prelude.n_points
    writer.log_note(0.0, f"{prelude.name}: {prelude.steps} steps, its {p} tracked points are the log's "
                         f"features 0-{p - 1} (no goal, no planned position); the servo from t = "
                         f"{prelude.end_s:.2f} s")
    s_px = _prelude_in_log(prelude, prelude.s_px, n)
    s_true = None
    if with_truth:   # every step or none has true positions (the reader keeps them only then)
        pre = np.full(prelude.s_px.shape, np.nan) if prelude.s_true_px is None else prelude.s_true_px
        s_true = _prelude_in_log(prelude, pre, n)
    for k in range(prelude.steps):
        tw = prelude.twist_cam[k]
        writer.log_step(prelude.t_s[k], T_world_cam=prelude.T_world_cam[k],
                        T_world_link6=None if prelude.T_world_link6 is None else prelude.T_world_link6[k],
                        s_px=s_px[k], s_star_px=None, v_cam=tw[:3], w_cam=tw[3:],
                        q=None if prelude.q is None else prelude.q[k],
                        q_norm=None if prelude.q_norm is None else prelude.q_norm[k],
                        image_rgb=None if prelude.images_rgb is None else prelude.images_rgb[k],
                        status=prelude.status, s_true_px=None if s_true is None else s_true[k])
    writer.log_note(prelude.end_s, f"{prelude.name} over at t = {prelude.end_s:.2f} s: the servo starts")


__all__ = ["Episode", "EpisodeLog", "FaultSetup", "FreeCamera", "LiveView", "PreludeSteps", "no_run_metrics",
           "open_episode", "plane_distance_m", "run_episode", "setup_faults", "task_poses"]
