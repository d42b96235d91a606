"""The two-image positioning task in simulation (issue 3): the library behind ``relaynav run``.

A camera on the xArm6 (or free-flying) in a PyBullet scene is put at a start pose given
relative to the goal camera, sees the start image, is given the goal image, and servoes
to the goal with one of the controllers. Everything the task needs is in a frozen
:class:`TaskConfig`; the outcome is a frozen :class:`TaskResult` with the metrics of
``relaynav run --json``.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from relaynav.errors import InputError, PlanningError, RelaynavError, SimulationError
from relaynav.geometry.camera import invert_pose, make_pose, project_points
from relaynav.geometry.rotations import matrix_from_rotvec_deg
from relaynav.geometry.synthetic import perturb_intrinsics
from relaynav.servo.controllers import (CONTROLLERS, IBVSController, PBVSController, PlannedController,
                                        ServoGains)
from relaynav.servo.kinematic import IdealFeatures
from relaynav.servo.loop import ServoConfig, ServoResult, run_servo
from relaynav.servo.metrics import RunMetrics, compute_run_metrics


@dataclass(frozen=True)
class TaskConfig:
    """One positioning task.

    displacement : (6,) start camera pose in the goal camera frame: translation (m) and
        rotation vector theta*u (deg), as in the paper's tables.
    goal_pose : optional (6,) goal camera pose in the world: position (m) and rotation
        vector (deg) of the optical frame; default the scene's home view.
    k_error : the controller's intrinsics have fx, fy, cx, cy each times 1 +- k_error
        (signs from ``seed``). depth_error : factor on the plane distance it is given.
    """

    scene: str = "poster-wall"
    displacement: tuple = (0.1, 0.05, -0.1, 0.0, 0.0, 90.0)
    goal_pose: tuple | None = None
    robot: str = "xarm6"
    controller: str = "planned"
    criterion: str = "energy"
    features: str = "image"
    k_error: float = 0.0
    depth_error: float = 1.0
    seed: int = 0
    max_time_s: float = 40.0
    dt_s: float = 0.04
    gain: float = 5.0
    v_max: float = 0.1
    w_max: float = 0.6
    renderer: str = "auto"
    noise_px: float = 0.0
    n_ideal_points: int = 60
    width_px: int | None = None
    height_px: int | None = None
    visibility_weight: float = 1.0
    joint_weight: float = 1.0
    K_db: tuple | None = None  # (fx, fy, cx, cy) self-calibrated from a database: used instead of the user's K

    def __post_init__(self):
        if len(self.displacement) != 6 or not np.all(np.isfinite(self.displacement)):
            raise InputError(f"displacement must be 6 finite numbers TX TY TZ RX RY RZ, got {self.displacement}")
        if self.goal_pose is not None and (len(self.goal_pose) != 6 or not np.all(np.isfinite(self.goal_pose))):
            raise InputError(f"goal pose must be 6 finite numbers X Y Z RX RY RZ, got {self.goal_pose}")
        if self.controller not in CONTROLLERS:
            raise InputError(f"unknown controller {self.controller!r}; expected one of {', '.join(CONTROLLERS)}")
        if self.features not in ("image", "ideal"):
            raise InputError(f"features must be 'image' or 'ideal', got {self.features!r}")
        if not 0 <= self.k_error < 1:
            raise InputError(f"k_error must be in [0, 1), got {self.k_error}")
        if not self.depth_error > 0:
            raise InputError(f"depth_error must be positive, got {self.depth_error}")
        if not (self.max_time_s > 0 and self.dt_s > 0):
            raise InputError("max_time_s and dt_s must be positive")


@dataclass(frozen=True)
class TaskResult:
    """Outcome of a task: metrics, the servo record, and what the controller was given."""

    metrics: RunMetrics
    servo: ServoResult | None
    message: str
    K_true: np.ndarray
    K_hat: np.ndarray
    d_true_m: float
    d_hat_m: float
    T_world_goal: np.ndarray
    T_world_start: np.ndarray
    n_features: int
    plan_diagnostics: dict | None
    plan_duration_s: float | None
    log_path: Path | None = None
    cost_ms: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = self.metrics.to_dict()
        d.update(message=self.message, n_features=self.n_features, plan_duration_s=self.plan_duration_s,
                 log=str(self.log_path) if self.log_path else None,
                 cost_ms_per_step={k: round(v, 3) for k, v in self.cost_ms.items()})
        return d


def pose_from_6(values, name: str) -> np.ndarray:
    """4x4 pose from (x, y, z) metres and a rotation vector in degrees."""
    v = np.asarray(values, dtype=float)
    if v.shape != (6,) or not np.all(np.isfinite(v)):
        raise InputError(f"{name} must be 6 finite numbers, got {values!r}")
    return make_pose(matrix_from_rotvec_deg(v[3:]), v[:3])


def _ideal_points(sim, scene, T_world_goal, T_world_start, K, n, seed, start_frame):
    """World points visible (in the image, not occluded) in both the goal and start views."""
    from relaynav.sim.scene import sample_visible_points

    p, _ = sample_visible_points(scene, T_world_goal, K, sim.width, sim.height, 4 * n, seed)
    x, z = project_points(K, T_world_start, p)
    ok = (z > 0) & np.all(np.isfinite(x), axis=1)
    ok &= (x[:, 0] > 8) & (x[:, 0] < sim.width - 8) & (x[:, 1] > 8) & (x[:, 1] < sim.height - 8)
    if start_frame is not None:
        # occlusion in the start view: the rendered depth must agree with the point's
        u = np.clip(np.round(np.nan_to_num(x[:, 0])).astype(int), 0, sim.width - 1)
        v = np.clip(np.round(np.nan_to_num(x[:, 1])).astype(int), 0, sim.height - 1)
        ok &= np.abs(start_frame.depth_m[v, u] - z) < 0.01
    return p[ok][:n]


def plane_distance_m(scene, T_world_cam: np.ndarray) -> float:
    """Distance from a camera centre to the scene's reference plane."""
    return float(abs(scene.plane_normal_world @ (T_world_cam[:3, 3] - scene.plane_point_world)))


def run_task(cfg: TaskConfig, *, log_path: str | Path | None = None, progress: bool = False) -> TaskResult:
    """Run one positioning task end to end (see the module doc). Raises on bad setup
    (unknown scene, unreachable pose...); a run that fails ends with a status instead."""
    from relaynav.sim.scene import load_scene
    from relaynav.sim.simulator import Simulator

    scene = load_scene(cfg.scene)
    T_world_goal = scene.T_world_home_cam.copy() if cfg.goal_pose is None else pose_from_6(cfg.goal_pose, "goal pose")
    T_goal_start = pose_from_6(cfg.displacement, "displacement")
    T_world_start = T_world_goal @ T_goal_start
    with Simulator(scene, robot=cfg.robot, renderer=cfg.renderer, width=cfg.width_px, height=cfg.height_px) as sim:
        K = np.array(sim.K)
        W, H = sim.width, sim.height
        try:
            sim.set_camera_pose(T_world_goal)
        except SimulationError as exc:
            raise SimulationError(f"the goal pose is unreachable for the {cfg.robot}: {exc}") from None
        goal_frame = sim.render()
        try:
            sim.set_camera_pose(T_world_start)
        except SimulationError as exc:
            raise SimulationError(f"the start pose (goal pose + displacement) is unreachable for the "
                                  f"{cfg.robot}: {exc}") from None
        start_frame = sim.render()
        d_true = plane_distance_m(scene, T_world_goal)
        K_hat = perturb_intrinsics(K, cfg.k_error, cfg.seed) if cfg.k_error else K.copy()
        if cfg.K_db is not None:  # --k-source db: the database's self-calibrated K replaces the user's
            fx, fy, cx, cy = cfg.K_db
            K_hat = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        d_hat = d_true * cfg.depth_error

        if cfg.features == "ideal":
            p_world = _ideal_points(sim, scene, T_world_goal, T_world_start, K, cfg.n_ideal_points, cfg.seed,
                                    start_frame)
            x_goal = project_points(K, T_world_goal, p_world)[0]
            x_start = project_points(K, T_world_start, p_world)[0]
            make_features = lambda rows: IdealFeatures(p_world[rows], K, W, H, cfg.noise_px, cfg.seed)  # noqa: E731
        else:
            from relaynav.features.tracking import ImageFeatureTracker, match_start_goal

            match = match_start_goal(start_frame.rgb, goal_frame.rgb)
            x_start, x_goal = match.x_start_px, match.x_goal_px
            make_features = lambda rows: ImageFeatureTracker(start_frame.rgb, x_start[rows], x_goal[rows],  # noqa: E731
                                                             goal_image=goal_frame.rgb)
        if len(x_start) < 4:
            raise SimulationError(f"only {len(x_start)} features are visible in both the start and goal views")

        gains = ServoGains(gain=cfg.gain, v_max=cfg.v_max, w_max=cfg.w_max)
        rows = np.arange(len(x_start))
        stack_kin = contextlib.ExitStack()
        plan, diag, duration, message = None, None, None, ""
        try:
            from relaynav.geometry.two_view import estimate_two_view_geometry
            from relaynav.planning import plan_two_view

            plan = plan_two_view(x_start, x_goal, K_hat, d_goal=d_hat, criterion=cfg.criterion, on_behind="drop")
            if cfg.controller == "potential":
                from relaynav.planning.potential_field import plan_potential_field

                kin = None
                if cfg.robot == "xarm6" and cfg.joint_weight > 0:
                    from relaynav.sim.kinematics import ArmKinematics

                    kin = stack_kin.enter_context(contextlib.closing(ArmKinematics(joint_limits=sim.joint_limits)))
                plan = plan_potential_field(x_start, x_goal, K_hat, d_hat, T_world_goal=T_world_goal, kinematics=kin,
                                            q_start=sim.joint_positions() if cfg.robot == "xarm6" else None,
                                            visibility_weight=cfg.visibility_weight, joint_weight=cfg.joint_weight,
                                            image_size=(W, H), criterion=cfg.criterion, base_plan=plan)
            rows = plan.kept_rows
            diag = plan.diagnostics.to_dict()
            # plan at 60 % of the limits: room for the feedback term
            duration = plan.duration(0.6 * cfg.v_max, 0.6 * cfg.w_max)
        except PlanningError as exc:
            plan, diag, duration = None, None, None
            message = f"no plan: {exc}"
        stack_kin.close()
        if plan is None:
            metrics = RunMetrics(status="no_plan", iterations=0, sim_time_s=0.0, final_error_px=None,
                                 max_tracking_error_px=None, final_position_error_m=None,
                                 final_rotation_error_deg=None, path_length_m=0.0, straight_line_deviation=None,
                                 min_border_margin_px=None, min_joint_margin=None, controller=cfg.controller,
                                 features=cfg.features)
            return TaskResult(metrics, None, message, K, K_hat, d_true, d_hat, T_world_goal, T_world_start,
                              len(x_start), None, None)
        xs, xg = x_start[rows], x_goal[rows]
        if cfg.controller in ("planned", "potential"):
            ctrl = PlannedController(plan, K_hat, gains, duration_s=duration, period_s=cfg.dt_s)
            ctrl.name = cfg.controller
        elif cfg.controller in ("ibvs", "ibvs-current"):
            ctrl = IBVSController(xg, plan.depths(1.0), K_hat, gains, at="goal" if cfg.controller == "ibvs" else "current")
        else:
            ctrl = PBVSController(xg, K_hat, d_hat, gains, normal_prior=plan.geometry.n)
        features = make_features(rows)
        plan_end = duration if cfg.controller in ("planned", "potential") else 0.0

        writer = None
        stack = contextlib.ExitStack()
        with stack:
            if log_path is not None:
                from relaynav.logs import RunLogWriter

                writer = stack.enter_context(RunLogWriter(
                    log_path, config=dataclasses.asdict(cfg), K=K, width=W, height=H, T_world_goal=T_world_goal,
                    s_goal_px=xg, controller=cfg.controller, features=cfg.features,
                    robot=cfg.robot if cfg.robot == "xarm6" else None))
                if plan is not None:
                    tt = np.linspace(0, 1, 101)
                    T_plan = T_world_goal @ plan.camera_pose(tt)
                    # the planned path is in the units of d_hat: show it in the goal frame's metres
                    writer.log_plan(T_plan, plan.points(tt), t_planned_s=tt * duration,
                                    summary={"criterion": cfg.criterion, "duration_s": duration, **(diag or {})})
            bar = None
            if progress:
                from tqdm import tqdm

                bar = stack.enter_context(tqdm(total=cfg.max_time_s, unit="sim s", desc=f"{cfg.controller} run",
                                               bar_format="{l_bar}{bar}| {n:.1f}/{total:.0f} sim s [{elapsed}]"))
            last_frame = {"f": start_frame}

            def render():
                f = sim.render()
                last_frame["f"] = f
                return f

            def on_step(k, t_s, rec):
                if writer is None:
                    return
                frame = rec["frame"]
                if frame is None:  # ideal mode: render for the log only
                    frame = sim.render()
                writer.log_step(t_s, T_world_cam=rec["T_world_cam"],
                                T_world_link6=sim.T_world_link6() if cfg.robot == "xarm6" else None,
                                s_px=rec["s_px"], s_star_px=rec["s_star_px"], v_cam=rec["twist_cam"][:3],
                                w_cam=rec["twist_cam"][3:], q=rec["q"], q_norm=rec["q_norm"],
                                image_rgb=frame.rgb)

            sim.set_camera_pose(T_world_start)
            res = run_servo(sim if cfg.robot == "xarm6" else _FreeCam(sim), features, ctrl,
                            ServoConfig(dt_s=cfg.dt_s, max_time_s=cfg.max_time_s),
                            render=render if cfg.features == "image" else None, on_step=on_step, progress=bar,
                            T_world_goal=T_world_goal, plan_end_s=plan_end)
            T = res.T_world_cam
            metrics = compute_run_metrics(res.t_s, T[:, :3, 3], T[:, :3, :3], res.s_px, res.s_star_px, xg,
                                          T_world_goal, W, H, q_norm=res.q_norm, status=res.status,
                                          controller=cfg.controller, features=cfg.features)
            if writer is not None:
                writer.finish(res.status, metrics, detail=res.message)
        return TaskResult(metrics, res, res.message or message, K, K_hat, d_true, d_hat, T_world_goal, T_world_start,
                          len(rows), diag, duration, Path(log_path) if log_path else None,
                          {k: 1e3 * v for k, v in res.cost_s.items()})


class _FreeCam:
    """The simulator's free camera seen through the loop's robot interface (no joints)."""

    def __init__(self, sim):
        self.sim = sim

    def T_world_cam(self):
        return self.sim.T_world_cam()

    def apply_camera_twist(self, twist, dt_s):
        return self.sim.apply_camera_twist(twist, dt_s)

    def normalized_joints(self):
        return None

    def at_joint_limit(self):
        return False

    def in_self_collision(self):
        return False
