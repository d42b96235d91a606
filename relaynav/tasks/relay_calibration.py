"""The K of a relay run whose user does not trust their own (``--calibrate-on-the-way``).

A relay run goes through a database; the database's verified pairs are views of the
same plane from many orientations, usually far more of them, and better spread, than the
run's own path will show (a sweep of 100-150 views determines f to 0.05 %, spec section 9,
``relaynav db calibrate``). So the run's K is found before the relay plan is made:

- the database holds a calibration (``relaynav db calibrate``): that one is used, in both
  modes (it is what that command is run for), and the camera does not move;
- it holds none: it is self-calibrated now from its pairs, starting from the user's K
  (not the K stored with the database's camera, which for a rendered sweep is the
  truth), for this run only (the database is not written). With ``auto``, when that
  estimate is accepted and its 1-sigma is within the online acceptance bound
  (:class:`~relaynav.tasks.self_calibrating.OnlineCalibrationSettings` ``accept_rel_std``,
  1 % of f) it is used and the camera does not move before the run;
- the database's views do not determine K (the solver refuses: e.g. a sweep whose views all
  face the plane, fronto-parallel with rolls, which leaves the focal length free; or a few
  views only), or determine it badly (1-sigma above the bound), or the mode is
  ``explore``: the camera first turns about its centre, the two-view task's calibrating
  turn (:class:`~relaynav.tasks.self_calibrating.SelfCalibratingController`: out to its
  tilt and around the cone; ``auto`` turns back once an accepted K is confirmed by a later
  estimate, ``explore`` completes the cone), and every estimate is one joint planar
  self-calibration (:func:`~relaynav.geometry.self_calibration.estimate_intrinsics_planar`,
  the turn's refusal rules) of the turn's views and the database's together, all as
  collineations to the start image: the turn's from the points tracked from the start
  image, the database's chained to it through the start image's own links to the database
  images it matches (the localization's verified neighbours) and then along the database's
  verified pairs, every link of the chains aligned again by warp-and-align (at most
  ``MAX_HOPS`` links from the start image, as ``relaynav db calibrate`` keeps its chains
  short: errors multiply along them; :func:`database_views_to_image`).
  The relay run then starts where the turn ended (its start image taken again there),
  with the K of the last accepted estimate (the one of most views); if none was accepted,
  the database's own estimate if it had one (with its larger uncertainty), else the user's
  K, and the report says so. The database's views shorten the turn and sharpen its K: on
  two 10-view databases that refuse alone, ``auto`` accepted K after 0.92 s and 0.32 s of
  turn (2.48 s with the turn's views alone) and turned back at 3.6 s and 2.3 s (5.2 s),
  f within 0.17 % and 0.15 % (0.32 %) (``tools/eval_relay_calibration.py``).

The relay path's own views are not added during the servo: the relay plan (the chain
check, the feature sources) is made once, and the turn with the database's views already
gives f to a few tenths of a percent.

The choice is reported as an :class:`~relaynav.tasks.self_calibrating.OnlineCalibrationReport`
(``relaynav run --json``'s ``calibration``, the log's ``relaynav.calibration``) with a
``views`` entry (the database images and pairs, the start links and the turn's views the
estimate used, their inliers), ``turn_s`` and, after a turn, ``turn`` (its steps, tracked
points and path length). The run has one timeline: the turn from t = 0 to ``turn_s``, the
relay run after it (its plan made once, at ``turn_s``, with the final K, so nothing is
replanned); the events are at their times on it. The turn's steps
(:class:`~relaynav.tasks.episode.PreludeSteps`: the simulator's camera poses, the start
image's points it tracked, its commands, the renders when a log is written) go first into
the run's log and metrics (:func:`~relaynav.tasks.episode.run_episode`): its time and path
length count in the run's, its points are the log's first features (no goal position), its
steps' status ``calibrating_turn``; the tracking error is the relay plan's alone.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from relaynav.errors import DegenerateGeometryError, InputError
from relaynav.logs.review import TURN_STATUS
from relaynav.tasks.self_calibrating import (CalibrationEvent, OnlineCalibrationReport, OnlineCalibrationSettings,
                                             SelfCalibratingController, k_params)

__all__ = ["CalibratingTurn", "DatabaseViews", "RelayIntrinsics", "RelayTurnSetup", "TURN_STATUS",
           "database_views_to_image", "relay_intrinsics"]

#: the database's views are chained to the start image through at most this many links (its
#: link to a database image, then the database's pairs): ``relaynav db calibrate`` keeps its
#: chains within 2 pairs of each reference
MAX_HOPS = 3

#: start-image links refined by warp-and-align (the best verified neighbours, most inliers first)
MAX_START_LINKS = 6

#: database views in the estimate at most (each costs a warp-and-align link, ~0.1 s, and
#: the estimates during the turn grow with the views; the turn keeps at most 24 of its own)
MAX_DB_VIEWS = 24



@dataclass(frozen=True)
class RelayIntrinsics:
    """``K`` (3, 3) the relay run plans and servoes with; ``source``: "db" (the database's
    views), "db+turn" (a calibrating turn's views and the database's together) or "user";
    the ``report`` (:meth:`OnlineCalibrationReport.to_dict` plus ``views`` and ``turn_s``);
    ``database_calibration``: the :class:`~relaynav.database.calibrate.DatabaseCalibration`
    the K came from or was checked with (its ``K_nominal`` is the database's camera; None
    when the user's K was kept); ``episode``: the episode to run the relay servo in, its start
    at the turn's end (None: no turn, the original start); ``turn``: the turn's steps
    (:class:`~relaynav.tasks.episode.PreludeSteps`, for the run's log and metrics; None: no turn);
    ``d_start_m``, ``d_start_std_m``: the plane's distance from the start camera and its
    1-sigma, m, measured by the turn's probe (None: not measured, the user's is kept; the
    goal's follows through the chain: :func:`goal_plane_distance`)."""

    K: np.ndarray
    source: str
    report: dict
    database_calibration: object = None
    episode: object = None
    turn: object = None
    d_start_m: float | None = None
    d_start_std_m: float | None = None


@dataclass(frozen=True, eq=False)
class RelayTurnSetup:
    """What a calibrating turn before a relay run needs: the open ``episode``
    (:class:`~relaynav.tasks.episode.Episode`, camera at its start), the open ``db``
    (:class:`~relaynav.database.ImageDatabase`), the servo's ``gains`` (its angular speed
    limit times ``settings.excursion_speed`` is the turn's speed), the loop's ``period_s``,
    the ``settings`` of the turn and its estimates; ``keep_images``: keep the turn's renders
    (for the run's log; without a log they are not needed)."""

    episode: object
    db: object
    gains: object
    period_s: float
    settings: OnlineCalibrationSettings = dataclasses.field(default_factory=OnlineCalibrationSettings)
    keep_images: bool = False


@dataclass(frozen=True, eq=False)
class CalibratingTurn:
    """A calibrating turn before a relay run: the turn's ``controller``
    (:class:`~relaynav.tasks.self_calibrating.SelfCalibratingController`), ``turn_s`` (when
    it ended, s from its start: the relay run starts there), the ``episode`` at its end (the
    camera there, its image the relay run's start image) and its ``steps``
    (:class:`~relaynav.tasks.episode.PreludeSteps`)."""

    controller: object
    turn_s: float
    episode: object
    steps: object


@dataclass(frozen=True)
class DatabaseViews:
    """Database images as collineations to a query image (view 0).

    G_view_query : (m, 3, 3) ``x_view ~ G x_query`` (det 1); image_ids : (m,) their database
    ids; hops : (m,) links from the query along the chain used; start_links : ``[(image_id,
    n_inliers)]`` the query's own links (the localization's inliers); n_pairs : the
    database's verified pairs; K_nominal : (3, 3) the database's camera; message : what was left out and why.
    """

    G_view_query: np.ndarray
    image_ids: tuple
    hops: tuple
    start_links: tuple
    n_pairs: int
    K_nominal: np.ndarray | None
    message: str


def database_views_to_image(db, db_dir, image_rgb: np.ndarray, *, max_hops: int = MAX_HOPS,
                            max_links: int = MAX_START_LINKS, max_views: int = MAX_DB_VIEWS) -> DatabaseViews:
    """The database's views as collineations to ``image_rgb`` (H, W, 3) RGB, a view of the
    database's plane by the database's camera (module doc). No K is needed.

    The query's links are the localization's verified neighbours (``ImageDatabase.localize``,
    at most ``max_links``); the other images are reached along the database's verified pairs
    (breadth-first, the pair of most inliers first, at most ``max_hops`` links from the
    query, at most ``max_views`` images). Every link of that tree is measured again by
    warp-and-align (:func:`relaynav.servo.feature_sources.match_link`): a stored pair's
    SIFT homography, chained once, moved the start image's grid by 1-20 px against the
    truth on a 10-view sweep (the warp-and-align links: 0.01-0.03 px), and such views are
    then rejected as outliers next to a turn's tracked views, or pull the fit. A link that
    does not align is left out with the images beyond it. Raises
    :class:`DegenerateGeometryError` when the image matches no database image.
    """
    from relaynav.database.store import DatabaseStore

    neighbours = db.localize(db.extract(np.ascontiguousarray(image_rgb[..., ::-1])))
    if not neighbours:
        raise DegenerateGeometryError("the start image matches no database image: the database's views cannot "
                                      "be chained to it")
    st = DatabaseStore(db_dir)
    try:
        cams = st.read_cameras()
        pairs = st.verified_pairs()

        def read_H(a, b):
            return st.read_two_view_geometry(a, b).H_2_1

        return _chained_views(neighbours, cams, pairs, read_H, db, image_rgb, max_hops, max_links, max_views)
    finally:
        st.close()


def _chained_views(neighbours, cams, pairs, read_H, db, image_rgb, max_hops, max_links, max_views) -> DatabaseViews:
    from relaynav.features.alignment import to_gray

    adj: dict = {}
    for a, b, n in pairs:
        adj.setdefault(a, []).append((n, b))
        adj.setdefault(b, []).append((n, a))
    images: dict = {}

    def gray(iid):
        if iid not in images:
            images[iid] = to_gray(_read_bgr(db, iid)[..., ::-1])
        return images[iid]

    g_query = to_gray(image_rgb)

    G, hops, links, left_out = {}, {}, [], 0
    frontier = []
    for iid, m in neighbours[:max_links]:
        try:
            G[iid] = aligned_collineation(g_query, gray(iid), m.H_b_a)   # x_db ~ G x_query
        except DegenerateGeometryError:
            left_out += 1
            continue
        hops[iid] = 1
        links.append((int(iid), int(m.n_inliers)))
        frontier.append(iid)
        if len(G) >= max_views:
            break
    if not G:
        raise DegenerateGeometryError(f"the start image aligns with none of the database images it matches "
                                      f"({[i for i, _ in neighbours[:max_links]]})")
    for hop in range(2, max_hops + 1):
        nxt = []
        for parent in frontier:
            for _, child in sorted(adj.get(parent, []), reverse=True):
                if child in G or len(G) >= max_views:
                    continue
                try:
                    H = read_H(parent, child)                      # x_child ~ H x_parent (SIFT)
                    G[child] = _unit(aligned_collineation(gray(parent), gray(child), H) @ G[parent])
                except DegenerateGeometryError:
                    left_out += 1
                    continue
                hops[child] = hop
                nxt.append(child)
        frontier = nxt
    K_nom = np.array(next(iter(cams.values()))) if len(cams) == 1 else None
    ids = list(G)
    msg = (f"{len(ids)} database images within {max_hops} links of the start image (its links to "
           f"{[i for i, _ in links]}; at most {max_views}), every link aligned again by warp-and-align"
           + (f"; {left_out} links did not align" if left_out else ""))
    return DatabaseViews(np.stack([G[i] for i in ids]), tuple(int(i) for i in ids), tuple(hops[i] for i in ids),
                         tuple(links), len(pairs), K_nom, msg)


def aligned_collineation(gray_a: np.ndarray, gray_b: np.ndarray, G_b_a: np.ndarray, passes: int = 3) -> np.ndarray:
    """(3, 3) ``x_b ~ G x_a`` (det 1): the plane's collineation between two gray images
    measured by warp-and-align from the estimate ``G_b_a`` (a SIFT homography): a grid of
    A's textured pixels seen in B, each aligned by KLT in A warped by G, the collineation
    refitted on the alignments within :data:`~relaynav.servo.feature_sources.LINK_PLANE_TOL_PX`
    of it, ``passes`` times (:func:`relaynav.servo.feature_sources.align_plane`, the plane part
    of :func:`~relaynav.servo.feature_sources.match_link`, started from a given homography
    instead of a SIFT match of its own: SIFT is most of that function's cost). Raises
    :class:`DegenerateGeometryError` when too few points align."""
    from relaynav.features.alignment import AlignConfig
    from relaynav.servo.feature_sources import align_plane

    G, _, _ = align_plane(gray_a, gray_b, G_b_a, AlignConfig(), passes)
    return _unit(G)


def _unit(G: np.ndarray) -> np.ndarray:
    return G / np.cbrt(np.linalg.det(G))


def _read_bgr(db, image_id: int) -> np.ndarray:
    import cv2

    from relaynav.errors import SimulationError

    p = db.image_path(image_id)
    bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SimulationError(f"database image {p} cannot be read: check the database with `relaynav db info --check`")
    return bgr


class _StartView:
    """The turn's "plan": the start image's points, where the turn starts and ends."""

    def __init__(self, x_px: np.ndarray):
        self._x = np.asarray(x_px, dtype=float)

    def points(self, t):
        return self._x


def _run_turn(setup: RelayTurnSetup, K_start: np.ndarray, G_db: np.ndarray, mode: str,
              max_turn_s: float = 60.0) -> CalibratingTurn:
    """Turn the camera (the calibrating turn alone) from the episode's start, recording every
    step whose command was applied (the step at which the turn is over is the relay run's
    first: same time, same pose). The points are a grid of the start image tracked by
    warp-and-align against it (:class:`relaynav.features.alignment.WarpAlignTracker`)."""
    from relaynav.features.alignment import WarpAlignTracker, grid_points, to_gray
    from relaynav.tasks.episode import PreludeSteps
    from relaynav.tasks.groundtruth import FeatureTruth, points_from_depth

    ep = setup.episode
    start = ep.start_frame.rgb
    gray = to_gray(start)
    x = grid_points(gray, np.ones(gray.shape, bool))
    if len(x) < setup.settings.min_points:
        raise DegenerateGeometryError(f"only {len(x)} textured points in the start image to track during the turn")
    tracker = WarpAlignTracker(start, x, x, np.eye(3))
    # the two-view task's calibrating turn, its reference image the start image, every
    # estimate with the database's views, no plan at its end (the relay plan follows)
    ctrl = SelfCalibratingController(
        _StartView(x), x, K_start, 1.0, (ep.width_px, ep.height_px), criterion="energy",
        plan_v_max=setup.gains.v_max, plan_w_max=setup.gains.w_max, gains=setup.gains, period_s=setup.period_s,
        full_excursion=mode == "explore", settings=setup.settings, mode=mode, name="calibrating-turn",
        extra_views=list(G_db), turn_only=True, probe_distance=True)
    # EVALUATION ONLY (the log's true positions): the grid's points on the scene, through the
    # start view's rendered depth; the turn never sees them
    truth = FeatureTruth(points_from_depth(ep.K_true, ep.T_world_start, ep.start_frame.depth_m, x),
                         ep.K_true, ep.width_px, ep.height_px)
    robot, t = ep.robot, 0.0
    rec = {k: [] for k in ("t", "T", "link6", "s", "tw", "q", "qn", "rgb", "true")}
    ep.sim.set_camera_pose(ep.T_world_start)
    while t <= max_turn_s:
        T = np.array(robot.T_world_cam())
        frame = ep.sim.render()
        s, valid = tracker.measure(T, frame, t_s=t)
        ctrl.observe_robot(t, T)   # the probe's metric length: where the robot reports its camera
        out = ctrl.command(t, s, valid)
        if ctrl.turn_over:
            break
        qn = robot.normalized_joints()
        for key, val in (("t", t), ("T", T), ("link6", ep.sim.T_world_link6() if ep.has_arm else None),
                         ("s", np.where(np.asarray(valid, bool)[:, None], s, np.nan)), ("tw", out.twist_cam),
                         ("q", None if qn is None else ep.sim.joint_positions()), ("qn", qn),
                         ("rgb", frame.rgb if setup.keep_images else None),
                         ("true", truth.true_positions(T, frame.depth_m))):
            rec[key].append(val)
        robot.apply_camera_twist(out.twist_cam, setup.period_s)
        t += setup.period_s
    T_end = np.array(robot.T_world_cam())
    ep_end = dataclasses.replace(ep, T_world_start=T_end, start_frame=ep.sim.render())

    def stack(key):
        return None if not rec[key] or rec[key][0] is None else np.array(rec[key], dtype=float)

    steps = PreludeSteps(
        name="calibrating turn", status=TURN_STATUS, t_s=np.array(rec["t"]), end_s=float(t),
        T_world_cam=stack("T"), T_world_link6=stack("link6"), s_px=stack("s"), twist_cam=stack("tw"),
        q=stack("q"), q_norm=stack("qn"), images_rgb=tuple(rec["rgb"]) if setup.keep_images else None,
        s_true_px=stack("true")) if rec["t"] else None
    return CalibratingTurn(ctrl, float(t), ep_end, steps)


def _turn_summary(turn: CalibratingTurn) -> dict:
    """The report's ``turn``: where it is in the run's log and what the camera did."""
    st = turn.steps
    if st is None:
        return {"t_start_s": 0.0, "t_end_s": turn.turn_s, "steps": 0, "tracked_points": 0, "path_length_m": 0.0}
    c = np.vstack([st.T_world_cam[:, :3, 3], turn.episode.T_world_start[None, :3, 3]])
    return {"t_start_s": 0.0, "t_end_s": turn.turn_s, "steps": st.steps, "tracked_points": st.n_points,
            "path_length_m": float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum()),
            "log": f"the log's first {st.steps} steps (status {TURN_STATUS}) and its features "
                   f"0-{st.n_points - 1}, the relay run from t = {turn.turn_s:.2f} s"}


def _event(t_s, event, K, std, n_views, reason) -> dict:
    return CalibrationEvent(float(t_s), event, k_params(K), None if std is None else tuple(float(s) for s in std),
                            int(n_views), False, reason).to_dict()


def _report(mode, K_user, K, std, events, note, *, accepted_t_s, n_estimates, n_refused, n_views_kept=0,
            views=None, turn_s=0.0, turn=None) -> dict:
    rep = OnlineCalibrationReport(
        mode=mode, K_user_px=k_params(K_user), K_final_px=k_params(K),
        K_final_std_px=None if std is None else tuple(float(s) for s in std), accepted_t_s=accepted_t_s,
        n_replans=0, n_plan_switches=1, n_views_kept=int(n_views_kept), n_estimates=int(n_estimates),
        n_refused=int(n_refused), events=(), note=note).to_dict()
    rep["events"] = list(events)
    rep["views"] = views or {}
    rep["turn_s"] = float(turn_s)
    if turn is not None:
        rep["turn"] = turn
    return rep


def relay_intrinsics(mode: str, K_user: np.ndarray, db_dir, *, turn: RelayTurnSetup | None = None) -> RelayIntrinsics:
    """The K of a relay run through ``db_dir`` for ``--calibrate-on-the-way mode`` ("auto" or
    "explore", see the module doc). ``turn``: what a calibrating turn needs; without it the
    camera never turns (the database's views alone, else the user's K).

    Raises :class:`InputError` for another mode ("off" calibrates nothing).
    """
    from relaynav.database.calibrate import DatabaseCalibration, calibrate_database, read_calibrated_K

    if mode not in ("auto", "explore"):
        raise InputError(f"relay_intrinsics needs --calibrate-on-the-way auto or explore, got {mode!r}")
    K_user = np.asarray(K_user, dtype=float)
    start = _event(0.0, "start", K_user, None, 0, "the K given by the user")
    stored = read_calibrated_K(db_dir)
    if stored is not None:
        why = f"the database's stored self-calibration ({stored.n_views} views): no turn"
        return RelayIntrinsics(stored.K, "db", _report(
            mode, K_user, stored.K, stored.std_px,
            [start, _event(0.0, "accepted", stored.K, stored.std_px, stored.n_views, why)],
            "K from the database's stored self-calibration", accepted_t_s=0.0, n_estimates=0, n_refused=0,
            views={"database_images": stored.n_views, "path_views": 0}), stored)
    settings = turn.settings if turn is not None else OnlineCalibrationSettings()
    try:
        cal = calibrate_database(db_dir, K_init=K_user, store=False)
        rel = float(np.max(np.asarray(cal.std_px) / np.array([cal.K[0, 0], cal.K[1, 1], cal.K[0, 0], cal.K[1, 1]])))
        db_why = (f"self-calibrated from the database's {cal.n_views} views (the database holds no calibration; "
                  f"it is not written): 1-sigma {100 * rel:.3g} % of f")
    except DegenerateGeometryError as exc:
        cal, rel, db_why = None, np.inf, f"the database's views alone do not determine K: {exc}"
    db_event = _event(0.0, "accepted" if cal is not None else "kept_user_K", K_user if cal is None else cal.K,
                      None if cal is None else cal.std_px, 0 if cal is None else cal.n_views, db_why)
    good = cal is not None and rel <= settings.accept_rel_std
    if turn is None or (good and mode == "auto"):
        if cal is None:
            return RelayIntrinsics(K_user, "user", _report(
                mode, K_user, K_user, None, [start, db_event],
                "the user's K kept: the database's views do not determine K", accepted_t_s=None, n_estimates=1,
                n_refused=1, views={"database_images": 0, "path_views": 0}))
        note = ("K self-calibrated from the database's views before the run" + ("" if good else
                f" (1-sigma {100 * rel:.2g} % of f: no calibrating turn possible here)"))
        enough = f" <= {100 * settings.accept_rel_std:g} %: the database's views determine K, no turn"
        return RelayIntrinsics(cal.K, "db", _report(
            mode, K_user, cal.K, cal.std_px, [start, _with_reason(db_event, db_why + (enough if good else ""))],
            note, accepted_t_s=0.0, n_estimates=1, n_refused=0,
            views={"database_images": cal.n_views, "path_views": 0}), cal)

    # A calibrating turn, the database's views in every estimate.
    ep = turn.episode
    try:
        dbv = database_views_to_image(turn.db, db_dir, ep.start_frame.rgb)
        G_db, db_msg = dbv.G_view_query, dbv.message
    except DegenerateGeometryError as exc:
        dbv, G_db, db_msg = None, np.zeros((0, 3, 3)), f"no database view in the estimate: {exc}"
    K_start = cal.K if cal is not None else K_user
    done = _run_turn(turn, K_start, G_db, mode)
    ctrl, turn_s, ep_end, steps, turn_info = done.controller, done.turn_s, done.episode, done.steps, _turn_summary(done)
    why_turn = (("explore: " if mode == "explore" else "") + (db_why if not good else db_why + " (within the bound)")
                + "; the camera turns about its centre and K is estimated from the turn's views and the "
                  "database's together")
    # one timeline: the database's self-calibration tried before the turn (t = 0), the
    # turn's events at their times, the relay plan made at its end (turn_s)
    events = [start, _with_reason(db_event, why_turn)] + [e.to_dict() for e in ctrl.events]
    acc = ctrl.last_estimate if ctrl.accepted_t_s is not None else None
    views = {"reference": "the start image", "database_images_given": len(G_db), "path_views_kept": len(ctrl.G_views),
             "database": db_msg}
    if dbv is not None:
        views.update(database_image_ids=list(dbv.image_ids), database_pairs=dbv.n_pairs,
                     start_links=[{"image_id": i, "n_inliers": n} for i, n in dbv.start_links])
    if acc is not None:
        res, n_turn = acc
        inl = np.asarray(res.inlier_views, bool)
        views.update(path_views=int(inl[:n_turn].sum()), database_images=int(inl[n_turn:].sum()),
                     path_views_given=n_turn, inlier_views=int(inl.sum()))
        K, std = res.K, res.std
        joint = DatabaseCalibration(K=K, std_px=np.asarray(std, float), n_views=res.n_views,
                                    reference_image_id=-1 if dbv is None or not dbv.image_ids else dbv.image_ids[0],
                                    K_nominal=dbv.K_nominal if dbv is not None and dbv.K_nominal is not None
                                    else (cal.K_nominal if cal is not None else K_user),
                                    message=res.message)
        note = (f"K from a calibrating turn ({turn_s:.1f} s, {views['path_views']} of its views) and "
                f"{views['database_images']} database views together, before the run")
        final = _event(turn_s, "accepted", K, std, res.n_views,
                       f"the relay plan is made with the joint estimate of {views['path_views']} turn views and "
                       f"{views['database_images']} database views (of {len(G_db)}), reference the start image")
        rep = _report(mode, K_user, K, std, events + [final], note, accepted_t_s=ctrl.accepted_t_s,
                      n_estimates=ctrl.n_estimates + 1, n_refused=ctrl.n_refused + (cal is None),
                      n_views_kept=len(ctrl.G_views), views=views, turn_s=turn_s, turn=turn_info)
        probed = ctrl.d_source == "probe"
        # the turn's reference camera is the start's (its controller was given no distance)
        d_note = (f"the start camera's plane distance {ctrl.d_used:.4f} m ± {1e3 * ctrl.d_std_m:.2g} mm from the "
                  f"turn's {100 * turn.settings.probe_m:g} cm probe along the optical axis" if probed else
                  ctrl.report().d_note.replace("the user's plane distance is kept", "the one given is kept"))
        rep.update(d_source=ctrl.d_source, d_note=d_note,
                   d_start_m=float(ctrl.d_used) if probed else None, d_start_std_m=ctrl.d_std_m if probed else None)
        return RelayIntrinsics(K, "db+turn", rep, joint, ep_end, steps, float(ctrl.d_used) if probed else None,
                               ctrl.d_std_m if probed else None)
    refusal = ctrl.last_refusal.split(";")[0] if ctrl.last_refusal else "too few views"
    if cal is not None:
        note = (f"the turn's and the database's views together did not determine K better ({refusal}): the "
                f"database's own estimate is used (1-sigma {100 * rel:.2g} % of f)")
        final = _event(turn_s, "accepted", cal.K, cal.std_px, cal.n_views, note)
        return RelayIntrinsics(cal.K, "db", _report(
            mode, K_user, cal.K, cal.std_px, events + [final], note, accepted_t_s=turn_s,
            n_estimates=ctrl.n_estimates + 1, n_refused=ctrl.n_refused, n_views_kept=len(ctrl.G_views),
            views={**views, "database_images": cal.n_views, "path_views": 0}, turn_s=turn_s, turn=turn_info), cal,
            ep_end, steps)
    note = f"the user's K kept: the turn's and the database's views together do not determine K ({refusal})"
    final = _event(turn_s, "kept_user_K", K_user, None, 0, note)
    return RelayIntrinsics(K_user, "user", _report(
        mode, K_user, K_user, None, events + [final], note, accepted_t_s=None, n_estimates=ctrl.n_estimates + 1,
        n_refused=ctrl.n_refused + 1, n_views_kept=len(ctrl.G_views),
        views={**views, "database_images": 0, "path_views": 0}, turn_s=turn_s, turn=turn_info), None, ep_end, steps)


def goal_plane_distance(chain_data, K: np.ndarray, d_start_m: float) -> float:
    """The plane's distance from the goal camera, m, from the start camera's ``d_start_m``
    and the relay chain's plane collineations composed start to goal
    (:class:`~relaynav.planning.relay.RelayChainData`: ``x_prev ~ G x_next`` per link, given
    or estimated from its points): ``d_start / d_goal`` is ``|det|`` of the composition at
    its true scale (:func:`relaynav.geometry.plane_distance.plane_distance_ratio`)."""
    from relaynav.geometry.homography import estimate_collineation
    from relaynav.geometry.plane_distance import plane_distance_ratio

    G_start_goal = np.eye(3)
    given = chain_data.G or (None,) * len(chain_data.x_prev)
    masks = chain_data.plane_mask or (None,) * len(chain_data.x_prev)
    for G, x_prev, x_next, mask in zip(given, chain_data.x_prev, chain_data.x_next, masks):
        if G is None:
            G = estimate_collineation(x_next, x_prev, plane_mask=mask).G_dst_src
        G = np.asarray(G, dtype=float)
        G_start_goal = G_start_goal @ (G / np.cbrt(np.linalg.det(G)))
    return float(d_start_m) / plane_distance_ratio(G_start_goal, K)


def _with_reason(event: dict, reason: str) -> dict:
    return {**event, "reason": reason}
