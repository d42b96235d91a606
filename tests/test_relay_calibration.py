"""Relay runs with ``--calibrate-on-the-way`` through a database whose views do not determine K.

A small database of the default scene, all its views facing the plane (tilt 0, rolls of
up to 40 deg, two distances): fronto-parallel views leave the focal length free, so the
database's own self-calibration refuses. The relay run then turns the camera about its
centre first and estimates K from the turn's views and the database's together. Ground
truth: the simulator's K and poses (never given to the online part).
"""

import json
import shutil

import numpy as np
import pytest

from relaynav.database.build import SweepSource
from relaynav.database.calibrate import calibrate_database, read_calibrated_K
from relaynav.errors import DegenerateGeometryError
from relaynav.sim.scene import load_scene, sweep_pose
from relaynav.tasks.demo import DEMO_START

from dbtools import build_test_database, relay_runs_off_and_auto

N_VIEWS = 10


def _facing_views() -> np.ndarray:
    """(N_VIEWS, 6) sweep parameters: along the demo's start-goal line, all facing the plane."""
    v = np.linspace(-0.24, 0.24, N_VIEWS)
    roll = 40.0 * np.where(np.arange(N_VIEWS) % 2 == 0, 1, -1) * np.linspace(0.3, 1, N_VIEWS)
    return np.array([[0.0 if i % 3 else 0.03, v[i], 0.3 + 0.04 * (i % 2), 0.0, 0.0, roll[i]]
                     for i in range(N_VIEWS)])


@pytest.fixture(scope="module")
def facing_db(tmp_path_factory):

    scene = load_scene("poster-wall")

    class FacingSource(SweepSource):
        def __init__(self):
            super().__init__(scene, count=N_VIEWS)
            self._params = _facing_views()

        def settings(self):
            return {**super().settings(), "kind": "poses", "poses": self._params.tolist()}

    out = tmp_path_factory.mktemp("facingdb") / "db"
    return build_test_database(FacingSource(), out)


def test_the_facing_database_alone_does_not_determine_K(facing_db):
    db_dir, K_true = facing_db
    with pytest.raises(DegenerateGeometryError, match="do not determine K"):
        calibrate_database(db_dir, K_init=K_true, store=False)


def test_database_views_chained_to_the_start_image_match_the_truth(facing_db):
    """The database's views as collineations to a new image, against the collineations of
    the simulator's poses and plane (``K (R + t n^T / d) K^-1``): the start image's grid
    moved within a few hundredths of a pixel of the truth (mean) in the images the start
    image links to, about a pixel at most two links away, where the grid is mostly outside
    the view (measured: 0.006-0.02 px and 0.05-0.65 px)."""
    from relaynav.database import ImageDatabase
    from relaynav.database.groundtruth import plane_collineation
    from relaynav.sim.simulator import Simulator
    from relaynav.tasks.relay_calibration import database_views_to_image

    db_dir, K = facing_db
    scene = load_scene("poster-wall")
    T0 = sweep_pose(scene, *DEMO_START)
    with Simulator(scene, robot="free", width=320, height=240) as sim, ImageDatabase.open(db_dir) as db:
        sim.set_camera_pose(T0)
        views = database_views_to_image(db, db_dir, sim.render().rgb)
        T_views = [np.array(db.images[i].T_world_cam) for i in views.image_ids]
    assert len(views.image_ids) >= 8 and views.start_links and 1 in views.hops and 2 in views.hops
    grid = np.array([[x, y] for x in range(20, 320, 40) for y in range(20, 240, 40)], float)
    for G, T, hop in zip(views.G_view_query, T_views, views.hops):
        a = _apply(plane_collineation(scene, K, T, K, T0), grid)
        b = _apply(G, grid)
        err = np.linalg.norm(a - b, axis=1).mean()   # over the start image's grid, seen or not
        assert err < (0.05 if hop == 1 else 1.5), (hop, err)


def _apply(G, x):
    y = np.column_stack([x, np.ones(len(x))]) @ G.T
    return y[:, :2] / y[:, 2:]


def test_relay_run_with_a_wrong_K_turns_and_calibrates_with_the_database(facing_db, tmp_path):
    """K 50 % off (fy a third of fx), the database's views alone refused: with ``auto`` the
    camera turns about its centre, the turn's views and the database's give K within 2 % of
    the simulator's, the run converges on the true goal pose, and the report says which
    views were used. Without calibration the chain is refused.

    The run's log holds the turn and the relay run on one timeline, judged against the
    simulator: the first step at the episode's start pose, the turn's steps about the
    camera centre (free camera) with its tracked points measured within a pixel of their
    true positions (the start view's depth) and no reference, the relay run's first step
    at the turn's end time and where the turn's last command took the camera, each K event
    at its time inside the run, the final pose on the true goal; the metrics are the whole
    run's (the turn's time and path included, the tracking error the relay plan's), the
    same in the result, the log and the review, which names the turn."""
    from relaynav.geometry.se3 import se3_exp
    from relaynav.logs import format_review, review_log
    from relaynav.logs.review import TURN_STATUS
    from relaynav.metrics import compute_run_metrics
    from relaynav.tasks.config import pose_from_6
    from relaynav.tasks.demo import demo_poses

    db_dir, K_true = facing_db
    copy = tmp_path / "db"
    shutil.copytree(db_dir, copy)
    path = tmp_path / "auto.mcap"
    off, r = relay_runs_off_and_auto(copy, log_path=path, depth_error=2.0)
    assert off.metrics.status != "converged"
    m = r.metrics
    assert m.status == "converged", r.message
    assert m.final_position_error_m < 1e-3 and m.final_rotation_error_deg < 0.1
    cal = r.calibration
    fx, fy, cx, cy = cal["K_final_px"]
    assert abs(fx / K_true[0, 0] - 1) < 0.02 and abs(fy / K_true[1, 1] - 1) < 0.02
    assert abs(cx - K_true[0, 2]) < 3 and abs(cy - K_true[1, 2]) < 3
    assert abs(cal["K_user_px"][1] / K_true[1, 1] - 1) > 0.3                 # it started from a wrong K
    assert r.k_source == "db+turn" and np.allclose(r.K_hat[0, 0], fx)
    # what the report says: the database refused alone, a turn before the run, both kinds of views
    assert "do not determine K" in cal["events"][1]["reason"]
    turn_s = cal["turn_s"]
    assert turn_s > 0 and 0 < cal["accepted_t_s"] < turn_s and cal["n_replans"] == 0
    views = cal["views"]
    assert views["path_views"] >= 4 and views["database_images"] >= 4
    assert views["path_views"] <= views["path_views_kept"] and views["database_images"] <= len(
        views["database_image_ids"])
    assert cal["K_final_std_px"][0] < 0.01 * fx and "turn" in cal["note"] and "database" in cal["note"]
    assert read_calibrated_K(copy) is None                                   # the database is not written
    # the plane's distance: given 2x, measured by the turn's probe, the goal's through the chain
    from relaynav.tasks import TaskConfig
    from relaynav.tasks.episode import plane_distance_m

    scene = load_scene(TaskConfig().scene)
    goal6, disp = demo_poses()
    T_goal = pose_from_6(goal6, "goal")
    T_start = T_goal @ pose_from_6(disp, "displacement")
    assert cal["d_source"] == "probe", cal["d_note"]
    assert abs(cal["d_start_m"] / plane_distance_m(scene, T_start) - 1) < 0.02
    assert abs(cal["d_final_m"] / plane_distance_m(scene, T_goal) - 1) < 0.02
    assert abs(cal["d_user_m"] / plane_distance_m(scene, T_goal) - 2) < 1e-9

    # --- the log: the turn, then the relay run, on one timeline (truth: the simulator's poses)
    rev = review_log(path)   # the log read back, its metrics recomputed from it alone
    log = rev.log
    n_turn, p = cal["turn"]["steps"], cal["turn"]["tracked_points"]
    assert log.step_status[:n_turn] == (TURN_STATUS,) * n_turn and TURN_STATUS not in log.step_status[n_turn:]
    assert log.steps == n_turn + len(r.servo.t_s) == m.iterations
    assert np.allclose(log.T_world_cam[0], T_start, atol=1e-9)               # the episode's start pose
    c = log.T_world_cam[:, :3, 3]
    # a turn about the centre and the probe along the optical axis: off that axis by < 2 mm,
    # along it at most the probe's length, back at the start at the turn's end
    axis = T_start[:3, 2]
    off_axis = (c[: n_turn + 1] - c[0]) - np.outer((c[: n_turn + 1] - c[0]) @ axis, axis)
    assert np.linalg.norm(off_axis, axis=1).max() < 2e-3
    assert np.abs((c[: n_turn + 1] - c[0]) @ axis).max() < 0.04 + 2e-3
    assert np.linalg.norm(c[n_turn] - c[0]) < 2e-3
    turned = [np.degrees(np.arccos(np.clip((np.trace(T_start[:3, :3].T @ T[:3, :3]) - 1) / 2, -1, 1)))
              for T in log.T_world_cam[:n_turn]]
    assert max(turned) > 3.0                                                 # ... and a turn
    # the turn's steps: its own points measured (the first p features, no goal), no reference
    assert np.isnan(log.s_goal_px[:p]).all() and np.isfinite(log.s_goal_px[p:]).any()
    assert np.isfinite(log.s_px[0, :p]).all()
    assert np.isnan(log.s_star_px[:n_turn]).all() and np.isnan(log.s_px[:n_turn, p:]).all()
    assert np.isnan(log.s_px[n_turn:, :p]).all()
    err = np.linalg.norm(log.s_px[:n_turn, :p] - log.s_true_px[:n_turn, :p], axis=-1)
    assert np.isfinite(err).sum() > 0.5 * n_turn * p and np.nanmedian(err) < 0.1, np.nanmedian(err)
    assert log.topic("/camera/image/compressed").count == log.steps          # every step's image
    # the relay run starts at the turn's end time, where the turn's last command took the camera
    assert log.t_s[n_turn] == pytest.approx(turn_s) and log.t_s[n_turn - 1] < turn_s
    T_end = log.T_world_cam[n_turn - 1] @ se3_exp(np.r_[log.v_cam[n_turn - 1], log.w_cam[n_turn - 1]],
                                                    turn_s - log.t_s[n_turn - 1])
    assert np.allclose(log.T_world_cam[n_turn], T_end, atol=1e-9)
    assert np.allclose(log.T_world_cam[n_turn:], r.servo.T_world_cam, atol=1e-9)
    assert log.plan_start_s == pytest.approx((turn_s,)) and log.planned_t_s[0] == pytest.approx(turn_s)
    assert np.linalg.norm(log.T_world_cam[-1, :3, 3] - T_goal[:3, 3]) < 1e-3  # on the true goal
    # the K events: the log's report is the result's, in time order, inside the logged run
    assert log.calibration == json.loads(json.dumps(cal))
    t_ev = [e["t_s"] for e in cal["events"]]
    assert t_ev == sorted(t_ev) and log.t_s[0] <= t_ev[0] and t_ev[-1] <= log.t_s[-1]
    assert t_ev[-1] == pytest.approx(turn_s) and cal["events"][-1]["event"] == "accepted"
    # the metrics: the whole run's (the turn's time and path included), tracking the relay plan's
    assert m.sim_time_s == pytest.approx(turn_s + r.servo.t_s[-1])
    path_turn = np.linalg.norm(np.diff(c[: n_turn + 1], axis=0), axis=1).sum()
    assert path_turn == pytest.approx(cal["turn"]["path_length_m"])
    assert m.path_length_m == pytest.approx(path_turn + np.linalg.norm(np.diff(c[n_turn:], axis=0), axis=1).sum())
    sv = r.servo   # the relay servo alone: the turn adds nothing to the tracking error (no reference)
    relay_only = compute_run_metrics(sv.t_s, sv.T_world_cam[:, :3, 3], sv.T_world_cam[:, :3, :3], sv.s_px,
                                     sv.s_star_px, log.s_goal_px[p:], T_goal, log.width, log.height,
                                     status=m.status, controller=m.controller, features=m.features)
    assert m.max_tracking_error_px == pytest.approx(relay_only.max_tracking_error_px)
    assert m.final_error_px == pytest.approx(relay_only.final_error_px)
    assert rev.metrics.to_dict() == pytest.approx(m.to_dict()) and log.logged_metrics == pytest.approx(m.to_dict())
    text = format_review(rev)
    line = next(ln for ln in text.splitlines() if ln.startswith("  turn "))
    assert "calibrating turn" in line and f"t 0.00-{turn_s:.2f} s" in line and f"{n_turn} steps" in line
    assert "accepted" in text and "K (" in text


def test_the_turn_alone_ends_at_rest_off_its_start_image_without_a_plan():
    """``turn_only`` (the relay run's turn): a camera that does not turn about its centre (it
    drifts sideways by 2 cm per radian turned, as an arm damped near a singularity did) ends
    the turn off its start image; the turn
    alone ends there at rest, makes no plan (not even one back to the start image), holds
    still, and its K, from ideal projections of a plane with K off 50 %, is the true one.
    Ground truth: the projection model's K and the integrated poses."""
    from relaynav.geometry.se3 import se3_exp
    from relaynav.servo.controllers import ServoGains
    from relaynav.tasks.self_calibrating import OnlineCalibrationSettings, SelfCalibratingController

    K_true = np.array([[400.0, 0, 320], [0, 400, 240], [0, 0, 1]])
    K_user = np.array([[600.0, 0, 480], [0, 200, 120], [0, 0, 1]])
    P_world = np.array([[x, y, 1.0] for x in np.linspace(-0.3, 0.3, 7) for y in np.linspace(-0.2, 0.2, 5)])
    drift_m_per_rad = np.array([0.02, 0.0, 0.0])

    def project(T_world_cam):
        P = (P_world - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
        x = P @ K_true.T
        return x[:, :2] / x[:, 2:]

    T, period = np.eye(4), 0.04
    x0 = project(T)

    class _Start:
        def points(self, t):
            return x0

    ctrl = SelfCalibratingController(_Start(), x0, K_user, 1.0, (640, 480), criterion="energy", plan_v_max=0.1,
                                     plan_w_max=0.5, gains=ServoGains(), period_s=period,
                                     settings=OnlineCalibrationSettings(), turn_only=True, name="calibrating-turn")
    t, turned_at = 0.0, None
    while t < 30.0 and turned_at is None:
        out = ctrl.command(t, project(T), np.ones(len(x0), bool))
        v, w = out.twist_cam[:3], out.twist_cam[3:]
        T = T @ se3_exp(np.r_[v + np.linalg.norm(w) * drift_m_per_rad, w], period)
        turned_at = t if ctrl.turn_over else None
        t += period
    assert turned_at is not None, [e.event for e in ctrl.events]
    assert np.mean(np.linalg.norm(project(T) - x0, axis=1)) > ctrl.settings.return_px   # ended off the start image
    assert ctrl.plans_used == [] and ctrl.events[-1].event == "excursion_end"
    assert "return_to_start" not in [e.event for e in ctrl.events]
    K = ctrl.K_used
    assert abs(K[0, 0] / 400 - 1) < 0.01 and abs(K[1, 1] / 400 - 1) < 0.01
    assert np.hypot(K[0, 2] - 320, K[1, 2] - 240) < 2.0
    res, n_path = ctrl.last_estimate
    assert 4 <= n_path <= len(ctrl.G_views) and len(res.inlier_views) == n_path    # no extra views given
    for k in range(3):                                                       # it holds still from then on
        assert np.allclose(ctrl.command(t + k * period, project(T), np.ones(len(x0), bool)).twist_cam, 0.0)
