"""The two-image positioning task in simulation: the library behind ``relaynav run``.

A camera on the xArm6 (or free-flying) in a PyBullet scene is put at a start pose given
relative to the goal camera, sees the start image, is given the goal image, and servoes
to the goal with one of the controllers (the optimal plan, the potential-field plan,
classical IBVS or PBVS). Everything the task needs is in a frozen
:class:`~relaynav.tasks.config.TaskConfig`; the outcome is a frozen :class:`TaskResult`
with the metrics of ``relaynav run --json``.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from relaynav.errors import InputError, PlanningError, SimulationError
from relaynav.geometry.camera import project_points
from relaynav.geometry.synthetic import perturb_intrinsics
from relaynav.metrics import RunMetrics
from relaynav.servo.controllers import IBVSController, PBVSController, PlannedController, ServoGains
from relaynav.servo.kinematic import IdealFeatures
from relaynav.servo.loop import ServoResult
from relaynav.tasks.config import TaskConfig
from relaynav.tasks.episode import Episode, EpisodeLog, LiveView, no_run_metrics, open_episode, run_episode
from relaynav.tasks.groundtruth import FeatureTruth, points_from_depth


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
    k_source: str = "user"
    calibration: dict | None = None  # OnlineCalibrationReport.to_dict() of --calibrate-on-the-way

    def to_dict(self) -> dict:
        d = self.metrics.to_dict()
        d.update(message=self.message, n_features=self.n_features, plan_duration_s=self.plan_duration_s,
                 k_source=self.k_source, log=str(self.log_path) if self.log_path else None,
                 cost_ms_per_step={k: round(v, 3) for k, v in self.cost_ms.items()})
        if self.calibration is not None:
            d["calibration"] = self.calibration
        return d


def ideal_points(ep: Episode, K: np.ndarray, n: int, seed: int) -> np.ndarray:
    """(n', 3) world points visible (in the image, not occluded) in both the goal and start views."""
    from relaynav.sim.scene import sample_visible_points

    p, _ = sample_visible_points(ep.scene, ep.T_world_goal, K, ep.width_px, ep.height_px, 4 * n, seed)
    x, z = project_points(K, ep.T_world_start, p)
    ok = (z > 0) & np.all(np.isfinite(x), axis=1)
    ok &= (x[:, 0] > 8) & (x[:, 0] < ep.width_px - 8) & (x[:, 1] > 8) & (x[:, 1] < ep.height_px - 8)
    # occlusion in the start view: the rendered depth must agree with the point's
    u = np.clip(np.round(np.nan_to_num(x[:, 0])).astype(int), 0, ep.width_px - 1)
    v = np.clip(np.round(np.nan_to_num(x[:, 1])).astype(int), 0, ep.height_px - 1)
    ok &= np.abs(ep.start_frame.depth_m[v, u] - z) < 0.01
    return p[ok][:n]


def controller_intrinsics(cfg: TaskConfig, K_true: np.ndarray):
    """``(K_hat, source)``: the intrinsics the controller is given (see ``TaskConfig.k_source``)."""
    from relaynav.database.calibrate import resolve_intrinsics

    K_user = perturb_intrinsics(K_true, cfg.k_error, cfg.seed) if cfg.k_error else K_true.copy()
    r = resolve_intrinsics(cfg.k_source, K_user, cfg.k_db)
    return r.K, r.source


def _plan(cfg: TaskConfig, ep: Episode, x_start, x_goal, K_hat, d_hat):
    """The plan of ``cfg.controller`` (the optimal one; for "potential" the field's)."""
    from relaynav.planning import plan_two_view

    plan = plan_two_view(x_start, x_goal, K_hat, d_goal=d_hat, criterion=cfg.criterion, on_behind="drop")
    if cfg.controller != "potential":
        return plan
    from relaynav.planning.potential_field import plan_potential_field

    with contextlib.ExitStack() as stack:
        kin = None
        if ep.has_arm and cfg.joint_weight > 0:
            from relaynav.sim.kinematics import ArmKinematics

            kin = stack.enter_context(contextlib.closing(ArmKinematics(joint_limits=ep.sim.joint_limits)))
        return plan_potential_field(x_start, x_goal, K_hat, d_hat, T_world_goal=ep.T_world_goal, kinematics=kin,
                                    q_start=ep.sim.joint_positions() if ep.has_arm else None,
                                    visibility_weight=cfg.visibility_weight, joint_weight=cfg.joint_weight,
                                    image_size=(ep.width_px, ep.height_px), criterion=cfg.criterion, base_plan=plan,
                                    speed_limits=(cfg.plan_v_max, cfg.plan_w_max))


def run_task(cfg: TaskConfig, *, log_path: str | Path | None = None, progress: bool = False,
             live: LiveView | None = None) -> TaskResult:
    """Run one two-image positioning task end to end (see the module doc).

    Parameters
    ----------
    cfg : the task.
    log_path : optional MCAP file to write the run to.
    progress : show a progress bar on stderr.
    live : serve the run to Foxglove while it runs (:class:`~relaynav.tasks.episode.LiveView`).

    Returns
    -------
    TaskResult : a run that fails ends with a status (``no_plan``, ``features_lost``...),
    never an exception.

    Raises
    ------
    SimulationError, InputError : a setup that cannot run (unknown scene, unreachable pose,
    fewer than 4 features seen in both views, an unreadable goal image).
    """
    goal = None
    if cfg.goal_image is not None:
        from relaynav.tasks.goal_image import load_goal_image

        goal = load_goal_image(cfg.goal_image)
        if cfg.features == "ideal" and goal.T_world_cam is None:
            raise InputError(f"--features ideal projects scene points into the goal view, which needs its pose; "
                             f"the goal image {goal.path} records none: use --features image")
    with contextlib.ExitStack() as stack:
        ep = open_episode(cfg, stack, goal=goal)
        K = ep.K_true
        K_hat, k_source = controller_intrinsics(cfg, K)
        d_hat = ep.d_true_m * cfg.depth_error
        if cfg.features == "ideal":
            p_world = ideal_points(ep, K, cfg.n_ideal_points, cfg.seed)
            x_goal = project_points(K, ep.T_world_goal, p_world)[0]
            x_start = project_points(K, ep.T_world_start, p_world)[0]
            make_features = lambda rows: IdealFeatures(p_world[rows], K, ep.width_px, ep.height_px,  # noqa: E731
                                                       cfg.noise_px, cfg.seed)
        else:
            from relaynav.features.alignment import WarpAlignTracker, match_start_goal_dense

            # a grid of goal-image points, placed in the start image on the plane's
            # photometrically refined collineation, then measured each frame against the
            # goal image warped into the live view (relaynav.features.alignment)
            match = match_start_goal_dense(ep.start_frame.rgb, ep.goal_frame.rgb)
            x_start, x_goal = match.x_start_px, match.x_goal_px
            make_features = lambda rows: WarpAlignTracker(ep.goal_frame.rgb, x_goal[rows], x_start[rows],  # noqa: E731
                                                          match.G_start_goal, match.on_plane[rows])
        if len(x_start) < 4:
            raise SimulationError(f"only {len(x_start)} features are visible in both the start and goal views")

        def result(metrics, servo, message, n, diag, duration, log=None, cost=None):
            return TaskResult(metrics, servo, message, K, K_hat, ep.d_true_m, d_hat, ep.T_world_goal,
                              ep.T_world_start, n, diag, duration, log, cost or {}, k_source)

        calibrating = cfg.calibrate_on_the_way != "off" and cfg.controller in ("planned", "potential")
        try:
            if calibrating:
                # Self-calibration on the way: when the optimal plan depends on K, the
                # controller turns the camera to calibrate first and makes its own plans
                # (the potential field's too) with the K it finds; the plan made here with
                # the user's K only says whether K matters, and is logged as the first one.
                from relaynav.planning import plan_two_view
                from relaynav.tasks.self_calibrating import plan_depends_on_K

                plan = plan_two_view(x_start, x_goal, K_hat, d_goal=d_hat, criterion=cfg.criterion, on_behind="drop")
                calibrating = plan_depends_on_K(plan)
                if not calibrating and cfg.controller == "potential":
                    plan = _plan(cfg, ep, x_start, x_goal, K_hat, d_hat)
            else:
                plan = _plan(cfg, ep, x_start, x_goal, K_hat, d_hat)
        except PlanningError as exc:
            return result(no_run_metrics(cfg, "no_plan"), None, f"no plan: {exc}", len(x_start), None, None)
        rows = plan.kept_rows
        diag = plan.diagnostics.to_dict()
        duration = plan.duration(cfg.plan_v_max, cfg.plan_w_max)
        xg = x_goal[rows]
        gains = ServoGains(gain=cfg.gain, v_max=cfg.v_max, w_max=cfg.w_max)
        if cfg.controller in ("planned", "potential"):
            ctrl = PlannedController(plan, K_hat, gains, duration_s=duration, period_s=cfg.dt_s)
            ctrl.name = cfg.controller
        elif cfg.controller in ("ibvs", "ibvs-current"):
            ctrl = IBVSController(xg, plan.depths(1.0), K_hat, gains, at="goal" if cfg.controller == "ibvs" else "current")
        else:
            ctrl = PBVSController(xg, K_hat, d_hat, gains, normal_prior=plan.geometry.n)
        calib, plan_end = None, duration if cfg.controller in ("planned", "potential") else 0.0
        if cfg.calibrate_on_the_way != "off" and cfg.controller in ("planned", "potential"):
            from relaynav.tasks.self_calibrating import OnlineCalibrationSettings, wrap_with_online_calibration

            def make_plan(x_px, x_goal_px, K_new, d_new):
                # the controller's plans, from where it is (the arm's joints now, for the
                # field), with its K and plane distance (the probe's once measured)
                return _plan(cfg, ep, x_px, x_goal_px, K_new, d_new)

            # The potential field's plan after the turn is its last: a replan on the path for
            # a refined K (0.02-0.1 % on the turn's, image features) is a new field from where
            # the arm is, its path apart from the one followed, and the switch's blend left the
            # features up to 7.6 px off it (0.09 px at most without, its path's line deviation
            # within 1.02 of the true K's, 20 xArm6 image-mode starts, measured); the planned
            # controller's replans continue its path (0.09 px at most with them).
            settings = OnlineCalibrationSettings(max_replans=1) if cfg.controller == "potential" \
                else OnlineCalibrationSettings()
            ctrl, plan_end, calib = wrap_with_online_calibration(
                cfg.calibrate_on_the_way, plan, ctrl, xg, K_hat, d_hat, (ep.width_px, ep.height_px),
                criterion=cfg.criterion, plan_v_max=cfg.plan_v_max, plan_w_max=cfg.plan_w_max, gains=gains,
                period_s=cfg.dt_s, plan_end_s=plan_end, make_plan=make_plan, name=cfg.controller, settings=settings)
        tt = np.linspace(0, 1, 101)
        extra = {} if goal is None else {"goal_pose_source": goal.pose_source}
        log = EpisodeLog(config={**dataclasses.asdict(cfg), "k_source_used": k_source, **extra}, s_goal_px=xg,
                         controller=cfg.controller, T_world_plan=ep.T_world_goal @ plan.camera_pose(tt),
                         x_plan_px=plan.points(tt), t_plan_s=tt * duration,
                         plan_summary={"criterion": cfg.criterion, "duration_s": duration, **diag})
        truth = None
        if np.all(np.isfinite(ep.T_world_goal)):
            # the features' physical points: known in ideal mode, else the goal image's
            # positions back-projected through the goal view's rendered depth
            p_true = p_world[rows] if cfg.features == "ideal" else points_from_depth(
                K, ep.T_world_goal, ep.goal_frame.depth_m, xg)
            truth = FeatureTruth(p_true, K, ep.width_px, ep.height_px)
        res, metrics = run_episode(ep, make_features(rows), ctrl, s_goal_px=xg, controller_name=cfg.controller,
                                   plan_end_s=plan_end,
                                   max_time_s=cfg.max_time_s, log_path=log_path, log=log, progress=progress,
                                   render_frames=cfg.features == "image", live=live, truth=truth,
                                   before_finish=None if calib is None else
                                   (lambda writer: _log_calibration(writer, calib, ep.T_world_goal, len(xg))))
        out = result(metrics, res, res.message, len(rows), diag, duration, Path(log_path) if log_path else None,
                     {k: 1e3 * v for k, v in res.cost_s.items()})
        return out if calib is None else dataclasses.replace(out, calibration=calib.report().to_dict())


def _log_calibration(writer, calib, T_world_goal: np.ndarray, n: int) -> None:
    """The self-calibration's report and every plan it switched to (the log's plan is then
    the one that brought the camera to the goal; each one's start time is kept)."""
    writer.log_calibration(calib.report().to_dict())
    tt = np.linspace(0, 1, 101)
    for used in calib.plans_used:
        s_px = np.full((len(tt), n, 2), np.nan)
        s_px[:, used.rows] = used.plan.points(tt)
        writer.log_plan(T_world_goal @ used.plan.camera_pose(tt), s_px,
                        t_planned_s=used.t_start_s + tt * used.duration_s, t_start_s=used.t_start_s)


__all__ = ["TaskResult", "controller_intrinsics", "ideal_points", "run_task"]
