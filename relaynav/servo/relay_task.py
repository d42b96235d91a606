"""The relay positioning task (issue 6, item 3): start and goal views that share nothing.

The start image is acquired in the simulator, the goal image rendered at the goal pose;
the image database gives the relay chain (``ImageDatabase.query``), the N-image planner
the trajectories (``plan_relay``), and the servo goes through the chain with blended
hand-overs (:mod:`relaynav.servo.relay`). The camera renders at the database's image
size: the relays were taken by the same camera. Nothing here uses the database's
ground-truth poses.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from relaynav.errors import PlanningError, SimulationError
from relaynav.geometry.synthetic import perturb_intrinsics
from relaynav.servo.controllers import ServoGains
from relaynav.servo.loop import ServoConfig, run_servo
from relaynav.servo.metrics import RunMetrics, compute_run_metrics
from relaynav.servo.task import TaskConfig, _FreeCam, plane_distance_m, pose_from_6


@dataclass(frozen=True)
class RelayTaskResult:
    """A relay run: the metrics of ``relaynav run --json`` plus the chain's figures."""

    metrics: RunMetrics
    message: str
    relays: int
    handovers: int
    chain: dict
    plan_diagnostics: dict | None
    plan_duration_s: float | None
    K_hat: np.ndarray
    log_path: Path | None
    servo: object = None

    def to_dict(self) -> dict:
        d = self.metrics.to_dict()
        d.update(message=self.message, relays=self.relays, handovers=self.handovers, chain=self.chain,
                 plan_duration_s=self.plan_duration_s, log=str(self.log_path) if self.log_path else None)
        return d


def _no_run(cfg, status, message, relays=0, chain=None, K_hat=None):
    m = RunMetrics(status=status, iterations=0, sim_time_s=0.0, final_error_px=None, max_tracking_error_px=None,
                   final_position_error_m=None, final_rotation_error_deg=None, path_length_m=0.0,
                   straight_line_deviation=None, min_border_margin_px=None, min_joint_margin=None,
                   controller=cfg.controller, features=cfg.features)
    return RelayTaskResult(m, message, relays, 0, chain or {}, None, None, K_hat, None)


def run_relay_task(cfg: TaskConfig, db_dir, *, log_path=None, progress: bool = False,
                   k_source: str = "user", max_chain_error_px: float = 3.0) -> RelayTaskResult:
    """Run the relay task of ``cfg`` through the database ``db_dir`` (module doc).

    ``k_source``: "user" gives the controller ``cfg``'s intrinsics (the true ones spoiled
    by ``k_error``); "db" uses the intrinsics self-calibrated from the database
    (``relaynav db calibrate``).
    """
    from relaynav.database import ImageDatabase
    from relaynav.database.calibrate import read_calibrated_K
    from relaynav.planning.relay import plan_relay
    from relaynav.servo.relay import RelayController, RelayImageFeatures
    from relaynav.sim.scene import load_scene
    from relaynav.sim.renderer import renderer_with_intrinsics
    from relaynav.sim.simulator import Simulator

    if cfg.controller != "planned":
        raise SimulationError(f"a relay run needs the planned controller, got {cfg.controller!r}")
    if cfg.features != "image":
        raise SimulationError("a relay run measures features in images (--features image)")
    scene = load_scene(cfg.scene)
    T_world_goal = scene.T_world_home_cam.copy() if cfg.goal_pose is None else pose_from_6(cfg.goal_pose, "goal pose")
    T_world_start = T_world_goal @ pose_from_6(cfg.displacement, "displacement")
    with ImageDatabase.open(db_dir) as db, contextlib.ExitStack() as stack:
        W, H = next(iter(db.images.values())).width, next(iter(db.images.values())).height
        sim = stack.enter_context(Simulator(scene, robot=cfg.robot, renderer=cfg.renderer, width=W, height=H))
        K = np.array(sim.K)
        try:
            sim.set_camera_pose(T_world_goal)
        except SimulationError as exc:
            raise SimulationError(f"the goal pose is unreachable for the {cfg.robot}: {exc}") from None
        goal_rgb = sim.render().rgb
        try:
            sim.set_camera_pose(T_world_start)
        except SimulationError as exc:
            raise SimulationError(f"the start pose (goal pose + displacement) is unreachable for the "
                                  f"{cfg.robot}: {exc}") from None
        start_rgb = sim.render().rgb
        cal = read_calibrated_K(db_dir) if k_source in ("auto", "db") else None
        if k_source == "auto":
            k_source = "db" if cal is not None else "user"
        if k_source == "db":
            if cal is None:
                raise SimulationError(f"{db_dir} holds no calibrated K: run `relaynav db calibrate {db_dir}`")
            if not np.allclose(cal.K_nominal, K, rtol=0, atol=1e-6):
                # The database's K describes the camera that took its images; the two
                # renderers differ by half a pixel in the principal point, which alone
                # moves the path off the straight line by ~0.3 % (tools/bench_servo.py).
                other = renderer_with_intrinsics(scene, cal.K_nominal, W, H)
                raise SimulationError(
                    f"{db_dir} was taken with another camera (K {cal.K_nominal.round(2).tolist()}) than this "
                    f"simulator's ({sim.renderer_name}: {K.round(2).tolist()}): its self-calibrated K does not "
                    f"describe this camera" + (f"; run with --renderer {other}" if other else ""))
            K_hat = cal.K
        else:
            K_hat = perturb_intrinsics(K, cfg.k_error, cfg.seed) if cfg.k_error else K.copy()
        d_hat = plane_distance_m(scene, T_world_goal) * cfg.depth_error
        # The database works on BGR images (OpenCV's convention); the simulator renders RGB.
        chain = db.query(start_rgb[..., ::-1], goal_rgb[..., ::-1], K=K_hat)
        relays = chain.n_links - 1
        chain_info = chain.to_dict()
        relay_imgs = [start_rgb]
        for p in chain.image_paths[1:-1]:
            bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if bgr is None:
                raise SimulationError(f"relay image {p} cannot be read: check the database with `relaynav db info --check`")
            relay_imgs.append(bgr[..., ::-1])
        relay_imgs.append(goal_rgb)
        # The database chose the images; the servo's own front end (Harris corners matched
        # through a SIFT homography, the corners its tracker snaps to) gives each link's
        # points, so that tracked and planned points are the same corners.
        from relaynav.errors import DegenerateGeometryError
        from relaynav.features.tracking import match_start_goal
        from relaynav.planning.relay import RelayChainData

        try:
            links = [match_start_goal(a, b) for a, b in zip(relay_imgs[:-1], relay_imgs[1:])]
        except DegenerateGeometryError as exc:
            return _no_run(cfg, "no_plan", f"no plan: a relay link does not match with the servo's features: {exc}",
                           relays, chain_info, K_hat)
        chain_data = RelayChainData(tuple(m.x_start_px for m in links), tuple(m.x_goal_px for m in links))
        try:
            plan = plan_relay(chain_data, K_hat, d_goal=d_hat, criterion=cfg.criterion,
                              max_transfer_error_px=max_chain_error_px, v_max=0.6 * cfg.v_max, w_max=0.6 * cfg.w_max)
        except PlanningError as exc:
            return _no_run(cfg, "no_plan", f"no plan: {exc}", relays, chain_info, K_hat)
        duration = plan.duration(0.6 * cfg.v_max, 0.6 * cfg.w_max)
        gains = ServoGains(gain=cfg.gain, v_max=cfg.v_max, w_max=cfg.w_max)
        ctrl = RelayController(plan, K_hat, gains, duration, period_s=cfg.dt_s)
        feats = RelayImageFeatures(plan, duration, relay_imgs, start_rgb)
        writer = None
        if log_path is not None:
            from relaynav.logs import RunLogWriter

            writer = stack.enter_context(RunLogWriter(
                log_path, config={**dataclasses.asdict(cfg), "db": str(db_dir), "k_source": k_source,
                                  "relays": relays, "chain": chain_info},
                K=K, width=W, height=H, T_world_goal=T_world_goal, s_goal_px=ctrl.s_goal_px,
                controller="planned-relay", features=cfg.features,
                robot=cfg.robot if cfg.robot == "xarm6" else None))
            tt = np.linspace(0, 1, 201)
            writer.log_plan(T_world_goal @ plan.camera_pose(tt), t_planned_s=tt * duration,
                            summary={"relays": relays, "segment_times_s": [t * duration for t in plan.segment_times]})
        bar = None
        if progress:
            from tqdm import tqdm

            bar = stack.enter_context(tqdm(total=cfg.max_time_s, unit="sim s", desc="relay run",
                                           bar_format="{l_bar}{bar}| {n:.1f}/{total:.0f} sim s [{elapsed}]"))

        def on_step(k, t_s, rec):
            if writer is not None:
                writer.log_step(t_s, T_world_cam=rec["T_world_cam"],
                                T_world_link6=sim.T_world_link6() if cfg.robot == "xarm6" else None,
                                s_px=rec["s_px"], s_star_px=rec["s_star_px"], v_cam=rec["twist_cam"][:3],
                                w_cam=rec["twist_cam"][3:], q=rec["q"], q_norm=rec["q_norm"],
                                image_rgb=rec["frame"].rgb)

        res = run_servo(sim if cfg.robot == "xarm6" else _FreeCam(sim), feats, ctrl,
                        ServoConfig(dt_s=cfg.dt_s, max_time_s=max(cfg.max_time_s, duration + 10)),
                        render=sim.render, on_step=on_step, progress=bar, T_world_goal=T_world_goal,
                        plan_end_s=duration)
        T = res.T_world_cam
        metrics = compute_run_metrics(res.t_s, T[:, :3, 3], T[:, :3, :3], res.s_px, res.s_star_px, ctrl.s_goal_px,
                                      T_world_goal, W, H, q_norm=res.q_norm, status=res.status,
                                      controller="planned-relay", features=cfg.features)
        if writer is not None:
            writer.finish(res.status, metrics, detail=res.message)
        for i, tr in feats.trackers.items():
            feats.lost_per_segment[i] = dict(tr.lost)
        chain_info = {**chain_info, "handover_found": feats.handover_found,
                      "tracks_lost": {str(k): v for k, v in feats.lost_per_segment.items()}}
        return RelayTaskResult(metrics, res.message, relays, ctrl.handovers, chain_info, plan.diagnostics.to_dict(),
                               duration, K_hat, Path(log_path) if log_path else None, res)
