"""The relay positioning task: start and goal views that share nothing.

The start image is acquired in the simulator, the goal image rendered at the goal pose;
the image database gives the relay chain (``ImageDatabase.query``), the N-image planner
the trajectories (``plan_relay``), and the servo goes through the chain with blended
hand-overs (:mod:`relaynav.servo.relay`), or, by default, along the straight
start-to-goal path with the chain images as feature sources
(:mod:`relaynav.planning.optimal_relay`, :mod:`relaynav.servo.feature_sources`), bent
only where that path lacks coverage or the arm cannot follow it
(:mod:`relaynav.planning.bends`, the arm checked by :mod:`relaynav.sim.collision`). The
camera renders at the database's image size: the relays were taken by the same camera.
Nothing here uses the database's ground-truth poses.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from relaynav.errors import DatabaseError, DegenerateGeometryError, PlanningError, SimulationError
from relaynav.geometry.relay_chain import ChainInconsistentError
from relaynav.metrics import RunMetrics
from relaynav.servo.controllers import ServoGains
from relaynav.tasks.config import TaskConfig
from relaynav.tasks.episode import EpisodeLog, no_run_metrics, open_episode, run_episode
from relaynav.tasks.two_view import controller_intrinsics

#: the relay controller's name in logs and metrics.
RELAY_CONTROLLER = "planned-relay"

#: how many times a query is routed around a link that breaks the chain check
MAX_REROUTES = 3


@dataclass(frozen=True)
class RelayTaskResult:
    """A relay run: the metrics of ``relaynav run --json`` plus the chain's figures.

    ``plan``: the plan the servo followed (None without one); ``relay_ids``: the database
    ids of its relay images, in the chain's order (start and goal excluded). After a
    calibrating turn (``calibration["turn"]``) the metrics are the whole run's, the turn
    included (its time, steps and path; the tracking error is the relay plan's), as the
    log's; ``servo`` is the relay servo's record alone, in its own time from the turn's end.
    """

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
    k_source: str = "user"
    plan: object = None
    relay_ids: tuple = ()
    calibration: dict | None = None   # --calibrate-on-the-way: relaynav.tasks.relay_calibration.RelayIntrinsics.report

    def to_dict(self) -> dict:
        d = self.metrics.to_dict()
        d.update(message=self.message, relays=self.relays, handovers=self.handovers, chain=self.chain,
                 plan_duration_s=self.plan_duration_s, k_source=self.k_source,
                 log=str(self.log_path) if self.log_path else None)
        if self.calibration is not None:
            d["calibration"] = self.calibration
        return d


def _check_db_camera(cal, K: np.ndarray, scene, db_dir, sim, W: int, H: int) -> None:
    """The database's K describes the camera that took its images: refuse another camera's."""
    from relaynav.sim.renderer import renderer_with_intrinsics

    if cal is None or np.allclose(cal.K_nominal, K, rtol=0, atol=1e-6):
        return
    # The two renderers differ by half a pixel in the principal point, which alone moves
    # the path off the straight line by ~0.3 % (tools/bench_servo.py).
    other = renderer_with_intrinsics(scene, cal.K_nominal, W, H)
    raise SimulationError(
        f"{db_dir} was taken with another camera (K {cal.K_nominal.round(2).tolist()}) than this "
        f"simulator's ({sim.renderer_name}: {K.round(2).tolist()}): its self-calibrated K does not "
        f"describe this camera" + (f"; run with --renderer {other}" if other else ""))


def _same_view(a: np.ndarray, b: np.ndarray, max_mean_diff: float = 1.0) -> bool:
    """Two images of (practically) the same view: mean absolute difference under one grey level."""
    return a.shape == b.shape and float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean()) < max_mean_diff


def _relay_images(chain, start_rgb, goal_rgb):
    """``(images, ids)``: the chain's images (start, relays, goal; RGB) and the relays' ids,
    without a relay that repeats the previous view or is the goal view itself."""
    relay_imgs, relay_ids = [start_rgb], []
    for iid, p in zip(chain.image_ids[1:-1], chain.image_paths[1:-1]):
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SimulationError(f"relay image {p} cannot be read: check the database with `relaynav db info --check`")
        rgb = bgr[..., ::-1]
        if _same_view(rgb, goal_rgb) or _same_view(rgb, relay_imgs[-1]):
            continue  # the goal view itself is a database image (or a relay repeats): no motion to it
        relay_imgs.append(rgb)
        relay_ids.append(iid)
    relay_imgs.append(goal_rgb)
    return relay_imgs, relay_ids


def _feature_truth(ep, db, relay_ids, plan, relay_path: str):
    """The features' physical points (EVALUATION ONLY): each source image's positions
    back-projected through that view's rendered depth, the database images rendered again
    at their stored poses; None when a pose is unknown (a goal image without one)."""
    from relaynav.errors import SimulationError as _SimError
    from relaynav.tasks.groundtruth import FeatureTruth, points_from_depth

    poses = [ep.T_world_start] + [db.images[i].T_world_cam for i in relay_ids] + [ep.T_world_goal]
    if any(T is None or not np.all(np.isfinite(T)) for T in poses):
        return None
    depths = [ep.start_frame.depth_m]
    # The relay views are rendered where the camera is about to start: the arm is put back
    # in the very joints it had, so that evaluating the truth cannot change the run.
    q0 = ep.sim.joint_positions() if ep.has_arm else None
    for T in poses[1:-1]:
        try:
            ep.sim.set_camera_pose(T)
            depths.append(ep.sim.render().depth_m)
        except _SimError:  # a relay pose the arm cannot reach: its features' truth unknown
            depths.append(None)
    if q0 is not None:
        ep.sim.set_joint_positions(q0)
    else:
        ep.sim.set_camera_pose(ep.T_world_start)
    depths.append(ep.goal_frame.depth_m)
    if relay_path == "optimal":
        groups = [(np.flatnonzero(plan.source_of == r), r) for r in range(plan.n_sources)]
        x_of = plan.x_source_px
    else:  # the paper's path: segment i's points are given in its goal image I_i
        from relaynav.servo.relay import segment_slices

        groups = [(np.arange(sl.start, sl.stop), i + 1) for i, sl in enumerate(segment_slices(plan))]
        x_of = np.concatenate([plan.segment(i).x_goal_px for i in range(1, plan.n_links + 1)])
    p = np.full((len(x_of), 3), np.nan)
    for rows, r in groups:
        if depths[r] is not None:
            p[rows] = points_from_depth(ep.K_true, poses[r], depths[r], x_of[rows])
    return FeatureTruth(p, ep.K_true, ep.width_px, ep.height_px)


def arm_path_check(kinematics, T_world_goal):
    """The arm check of the bends' search (:mod:`relaynav.planning.bends`): planned poses
    ``T_goal_cam`` [m] taken to the world through ``T_world_goal`` and checked by
    :func:`relaynav.sim.collision.check_arm_path` from the joints the state holds."""
    from relaynav.planning.bends import ArmVerdict
    from relaynav.sim.collision import check_arm_path

    T_wg = np.asarray(T_world_goal, dtype=float)

    def check(T_goal_cam, q_rad):
        if q_rad is None:  # the segment before this one ended where the arm cannot reach
            return ArmVerdict(False, ("the arm does not reach the segment's start",), None)
        chk = check_arm_path(kinematics, T_wg @ T_goal_cam, q_rad)
        return ArmVerdict(chk.ok, tuple(i.describe() for i in chk.issues), chk.q_end)

    return check


def _servo_parts(cfg, plan, K_hat, gains, duration, relay_imgs, start_rgb, relays, d_hat):
    """``(controller, feature source, diagnostics, log summary)`` of the relay path's plan."""
    from relaynav.servo.feature_sources import SourceImageFeatures, WeightedPlannedController
    from relaynav.servo.relay import RelayController, RelayImageFeatures

    if cfg.relay_path == "optimal":
        ctrl = WeightedPlannedController(plan, K_hat, gains, duration, period_s=cfg.dt_s)
        feats = SourceImageFeatures(plan, duration, relay_imgs, start_rgb)
        coverage = [plan.coverage(t) for t in np.linspace(0, 1, 21)]
        bends = plan.bends.to_dict() if plan.bends is not None else None
        diagnostics = {"path": "optimal", "straight": plan.is_straight, "bends": bends,
                       "blocks": [{"height_m": float(d_hat * p.height)} for p in plan.prisms],
                       "n_sources": plan.n_sources, "n_features": plan.n_points,
                       "chain_error_px": [float(e) for e in plan.chain_error_px],
                       "coverage": [dataclasses.asdict(c) for c in coverage],
                       "covered_everywhere": all(c.covered for c in coverage),
                       "theta0_deg": float(np.degrees(plan.theta0_rad)),
                       "start_distance_m": float(d_hat * np.linalg.norm(plan.c0_scaled))}
        summary = {"relays": relays, "path": "optimal", "coverage": diagnostics["coverage"], "bends": bends}
    else:
        ctrl = RelayController(plan, K_hat, gains, duration, period_s=cfg.dt_s)
        feats = RelayImageFeatures(plan, duration, relay_imgs, start_rgb)
        diagnostics = {"path": "relays", **plan.diagnostics.to_dict()}
        summary = {"relays": relays, "path": "relays",
                   "segment_times_s": [t * duration for t in plan.segment_times]}
    return ctrl, feats, diagnostics, summary


def _link_points(relay_path: str, relay_imgs):
    """The chain's matched points (:class:`relaynav.planning.relay.RelayChainData`) between
    consecutive images of ``relay_imgs`` (start, relays, goal), by the front end of the
    servo of ``relay_path`` (see :func:`run_relay_task`)."""
    from relaynav.planning.relay import RelayChainData

    pairs = list(zip(relay_imgs[:-1], relay_imgs[1:]))
    if relay_path == "optimal":
        from relaynav.servo.feature_sources import match_link

        links = [match_link(a, b) for a, b in pairs]
        return RelayChainData(tuple(m.x_prev_px for m in links), tuple(m.x_next_px for m in links),
                              G=tuple(m.G_prev_next for m in links), plane_mask=tuple(m.on_plane for m in links))
    from relaynav.features.tracking import match_start_goal

    links = [match_start_goal(a, b) for a, b in pairs]
    return RelayChainData(tuple(m.x_start_px for m in links), tuple(m.x_goal_px for m in links))


def _bend_where_needed(plan, ep, cfg, kinematics):
    """The optimal plan bent where the straight path lacks coverage or the arm cannot follow
    it (:func:`relaynav.planning.bends.bend_where_needed`). The goal's place in the world
    is what the robot knows: its own camera pose now (forward kinematics) and the plan's
    start pose in the goal frame."""
    from relaynav.geometry.camera import invert_pose
    from relaynav.planning.bends import bend_where_needed

    check = state = None
    if kinematics is not None:
        T_world_goal = ep.sim.T_world_cam() @ invert_pose(plan.camera_pose(0.0))
        check, state = arm_path_check(kinematics, T_world_goal), ep.sim.joint_positions()
    return bend_where_needed(plan, v_max=cfg.plan_v_max, w_max=cfg.plan_w_max, arm_check=check, arm_state=state)


def run_relay_task(cfg: TaskConfig, db_dir, *, log_path=None, progress: bool = False,
                   k_source: str | None = None, max_chain_error_px: float = 3.0,
                   live=None, exclude_image_ids=()) -> RelayTaskResult:
    """Run the relay task of ``cfg`` through the database ``db_dir`` (module doc).

    Parameters
    ----------
    cfg : the task (``controller`` "planned", ``features`` "image").
    db_dir : the image database of the scene.
    log_path : optional MCAP file. progress : show a progress bar.
    live : serve the run to Foxglove while it runs (:class:`~relaynav.tasks.episode.LiveView`).
    k_source : overrides ``cfg.k_source`` ("user", "db" or "auto", see
        :func:`relaynav.database.calibrate.resolve_intrinsics`); the database read for
        "db" and "auto" is ``cfg.k_db`` or else ``db_dir``.
    max_chain_error_px : bound of the chain check (spec section 4).
    exclude_image_ids : database images the query leaves out (a database with a hole).
    """
    from relaynav.database import ImageDatabase
    from relaynav.database.localization import NoConsistentChainError
    from relaynav.planning.optimal_relay import plan_optimal_relay
    from relaynav.planning.relay import plan_relay
    if cfg.controller != "planned":
        raise SimulationError(f"a relay run needs the planned controller, got {cfg.controller!r}")
    if cfg.features != "image":
        raise SimulationError("a relay run measures features in images (--features image)")
    cfg = dataclasses.replace(cfg, k_source=k_source or cfg.k_source, k_db=cfg.k_db or str(db_dir))
    with ImageDatabase.open(db_dir) as db, contextlib.ExitStack() as stack:
        first = next(iter(db.images.values()))
        goal = None
        if cfg.goal_image is not None:
            from relaynav.tasks.goal_image import load_goal_image

            goal = load_goal_image(cfg.goal_image, db, db_dir)   # localized in the database
        ep = open_episode(cfg, stack, width_px=first.width, height_px=first.height, goal=goal)
        K_hat, used = controller_intrinsics(cfg, ep.K_true)
        calibration, db_cal, turn, d_start_m = None, None, None, None
        if cfg.calibrate_on_the_way != "off":
            # The user does not trust their K: the database's views determine it before the
            # run, or, where they do not, a calibrating turn's views and the database's
            # together; the run then starts where the turn ended
            # (relaynav.tasks.relay_calibration).
            from relaynav.tasks.relay_calibration import RelayTurnSetup, relay_intrinsics

            # The turn's steps go first into the run's log and metrics, its renders kept only
            # for a log.
            chosen = relay_intrinsics(cfg.calibrate_on_the_way, K_hat, db_dir, turn=RelayTurnSetup(
                ep, db, ServoGains(gain=cfg.gain, v_max=cfg.v_max, w_max=cfg.w_max), cfg.dt_s,
                keep_images=log_path is not None or live is not None))
            K_hat, used, calibration = chosen.K, chosen.source, chosen.report
            db_cal, turn = chosen.database_calibration, chosen.turn
            ep = chosen.episode or ep
            d_start_m = chosen.d_start_m
        if used in ("db", "db+turn"):
            from relaynav.database.calibrate import read_calibrated_K

            _check_db_camera(db_cal or read_calibrated_K(cfg.k_db), ep.K_true, ep.scene, cfg.k_db, ep.sim, ep.width_px,
                             ep.height_px)
        d_hat = ep.d_true_m * cfg.depth_error
        start_rgb, goal_rgb = ep.start_frame.rgb, ep.goal_frame.rgb
        gains = ServoGains(gain=cfg.gain, v_max=cfg.v_max, w_max=cfg.w_max)
        tt = np.linspace(0, 1, 201)
        excluded, reroutes, broken = {int(i) for i in exclude_image_ids}, [], None
        kinematics = None
        if cfg.relay_path == "optimal" and cfg.relay_bends and ep.has_arm:
            from relaynav.sim.kinematics import ArmKinematics

            kinematics = stack.enter_context(contextlib.closing(ArmKinematics(joint_limits=ep.sim.joint_limits)))
        relays, chain_info = 0, {}
        while True:
            # The database works on BGR images (OpenCV's convention); the simulator renders RGB.
            try:
                chain = db.query(start_rgb[..., ::-1], goal_rgb[..., ::-1], K=K_hat, exclude_ids=excluded)
            except DatabaseError as exc:
                if broken is None and not isinstance(exc, NoConsistentChainError):
                    raise
                # no other route: the refusal of the chain that broke (or the database's own
                # chain check's), and why no route avoids it
                why = f"{broken} ({exc})" if broken is not None else f"relay chain refused by the database: {exc}"
                return RelayTaskResult(no_run_metrics(cfg, "no_plan"), f"no plan: {why}", relays, 0,
                                       chain_info, None, None, K_hat, None, k_source=used,
                                       calibration=calibration)
            chain_info = {**chain.to_dict(), "rerouted_around": reroutes}
            relay_imgs, relay_ids = _relay_images(chain, start_rgb, goal_rgb)
            relays = len(relay_imgs) - 2

            def refused(message):
                return RelayTaskResult(no_run_metrics(cfg, "no_plan"), message, relays, 0, chain_info, None, None,
                                       K_hat, None, k_source=used, calibration=calibration)

            # The database chose the images; the servo's own front end gives each link's
            # points, so that tracked and planned points are the same points. On the optimal
            # path the sources are measured by warp-and-align against the source images
            # (relaynav.servo.feature_sources): each link is the photometric (ECC) alignment
            # of the plane, a grid of I_i's plane points placed on its collineation in
            # I_{i-1}, and the points off the plane (a block's) matched apart from it
            # (relaynav.features.alignment.match_start_goal_dense), the collineation and the
            # plane points given to the chain as such. The paper's path tracks corners: its
            # links are Harris corners matched through a SIFT homography, the corners its
            # tracker snaps to.
            try:
                chain_data = _link_points(cfg.relay_path, relay_imgs)
            except DegenerateGeometryError as exc:
                return refused(f"no plan: a relay link does not match with the servo's features: {exc}")
            if d_start_m is not None:
                # the turn's probe measured the start camera's distance: the goal's through the
                # chain's plane collineations, instead of the one given
                from relaynav.tasks.relay_calibration import goal_plane_distance

                d_hat = goal_plane_distance(chain_data, K_hat, d_start_m)
                calibration.update(d_user_m=float(ep.d_true_m * cfg.depth_error), d_final_m=d_hat,
                                   d_note=(f"{calibration['d_note']}; the goal camera's {d_hat:.4f} m through the "
                                           f"chain's plane collineations (given {ep.d_true_m * cfg.depth_error:.4f} m)"),
                                   d_final_std_m=(None if chosen.d_start_std_m is None
                                                  else chosen.d_start_std_m * d_hat / d_start_m))
            try:
                if cfg.relay_path == "optimal":
                    plan = plan_optimal_relay(chain_data, K_hat, d_goal=d_hat, criterion=cfg.criterion,
                                              image_size=(ep.width_px, ep.height_px),
                                              max_transfer_error_px=max_chain_error_px,
                                              off_plane=cfg.relay_relief)
                    plan = plan.plane_only()
                    if cfg.relay_bends:
                        plan = _bend_where_needed(plan, ep, cfg, kinematics)
                else:
                    plan = plan_relay(chain_data, K_hat, d_goal=d_hat, criterion=cfg.criterion,
                                      max_transfer_error_px=max_chain_error_px, v_max=cfg.plan_v_max,
                                      w_max=cfg.plan_w_max)
                break
            except ChainInconsistentError as exc:
                # route around the relay image(s) of the link that breaks the chain
                ends = {relay_ids[j - 1] for j in (exc.link - 1, exc.link) if 1 <= j <= len(relay_ids)}
                if not ends or len(reroutes) >= MAX_REROUTES:
                    return refused(f"no plan: {exc}" + (f" (after routing around {reroutes})" if reroutes else ""))
                reroutes.append({"link": exc.link, "error_px": exc.error_px, "excluded": sorted(ends)})
                excluded |= ends
                broken = exc
            except PlanningError as exc:
                return refused(f"no plan: {exc}")
        duration = plan.duration(cfg.plan_v_max, cfg.plan_w_max)
        ctrl, feats, diagnostics, summary = _servo_parts(cfg, plan, K_hat, gains, duration, relay_imgs, start_rgb,
                                                         relays, d_hat)
        if turn is not None and "segment_times_s" in summary:
            # the log's timeline: the relay run starts at the turn's end
            summary = {**summary, "segment_times_s": [turn.end_s + t for t in summary["segment_times_s"]]}
        log = EpisodeLog(config={**dataclasses.asdict(cfg), "db": str(db_dir), "k_source_used": used,
                                 **({} if goal is None else {"goal_pose_source": goal.pose_source}),
                                 "relays": relays, "chain": chain_info},
                         s_goal_px=ctrl.s_goal_px, controller=RELAY_CONTROLLER,
                         T_world_plan=ep.T_world_goal @ plan.camera_pose(tt), t_plan_s=tt * duration,
                         plan_summary=summary)
        truth = _feature_truth(ep, db, relay_ids, plan, cfg.relay_path)
        res, metrics = run_episode(ep, feats, ctrl, s_goal_px=ctrl.s_goal_px, controller_name=RELAY_CONTROLLER,
                                   plan_end_s=duration, max_time_s=max(cfg.max_time_s, duration + 10),
                                   log_path=log_path, log=log, progress=progress, live=live,
                                   truth=truth, prelude=turn,
                                   before_finish=(None if calibration is None else
                                                  (lambda writer: writer.log_calibration(calibration))))
        if cfg.relay_path == "optimal":
            chain_info = {**chain_info, "sources_found": feats.found,
                          "tracks_lost": {str(k): v for k, v in feats.lost.items()}}
        else:
            for i, tr in feats.trackers.items():
                feats.lost_per_segment[i] = dict(tr.lost)
            chain_info = {**chain_info, "handover_found": feats.handover_found,
                          "tracks_lost": {str(k): v for k, v in feats.lost_per_segment.items()}}
        return RelayTaskResult(metrics, res.message, relays, ctrl.handovers, chain_info, diagnostics,
                               duration, K_hat, Path(log_path) if log_path else None, res, k_source=used, plan=plan,
                               relay_ids=tuple(int(i) for i in relay_ids), calibration=calibration)


__all__ = ["RELAY_CONTROLLER", "RelayTaskResult", "arm_path_check", "run_relay_task"]
