"""A rendered relay run that bends for coverage (spec section 8, bends only where needed).

Scene ``poster-narrow`` (the poster of poster-wall through a 36-degree lens: at 0.3 m a
view sees about 0.26 x 0.19 m of the poster). The database is a small set of rendered views in an
arc round a hole: nothing of it looks at the poster's middle, over which the straight
start-to-goal path passes, while consecutive views of the arc overlap (the graph stays
connected round the hole). Start and goal share no feature.

Ground truth (never given to the task): the simulator's camera poses (start, goal, the
executed path) and the database images' stored poses. Coverage is recounted here, not
by the plan's coverage function: each feature the plan takes from a source image is put
on the plane by the truth (the ray of its pixel in that image, from the image's true pose,
met with the scene's plane), projected into the true camera, and counted where the
plan's weights would be one half or more by the spec's bounds (5 px inside the 320 px
image, viewing rays within 37.5 deg of each other, depth ratio within 2^+-0.75); a view
is covered when >= 12 features span >= 10 % of the image.
"""

import cv2
import numpy as np
import pytest

from relaynav.geometry.camera import invert_pose, project_points
from relaynav.geometry.rotations import matrix_from_rotvec, rotvec_from_matrix
from relaynav.planning.optimal_relay import COVERAGE_AREA, COVERAGE_MIN_FEATURES
from relaynav.sim.scene import load_scene, sweep_pose

SCENE = "poster-narrow"
W, H = 320, 240
# (offset_u_m, offset_v_m, distance_m, tilt_deg, tilt_azimuth_deg, roll_deg) of sweep_pose
START = (-0.25, 0.0, 0.30, 4.0, 30.0, 10.0)
GOAL = (0.25, 0.0, 0.30, 4.0, 200.0, -15.0)
# the database: an arc on the +v side of the line; its middle views aim 0.25 m off it, so
# that none sees the poster within ~0.1 m of the line's middle
ARC = [(-0.27, 0.07), (-0.23, 0.14), (-0.17, 0.2), (-0.1, 0.24), (-0.03, 0.255), (0.04, 0.25), (0.11, 0.235),
       (0.18, 0.2), (0.23, 0.14), (0.27, 0.07)]


def _arc_params():
    rng = np.random.default_rng(4)
    return np.array([(u, v, rng.uniform(0.29, 0.31), rng.uniform(0, 5), rng.uniform(0, 360), rng.uniform(-20, 20))
                     for u, v in ARC])


def _pose6(T):
    return tuple(map(float, np.concatenate([T[:3, 3], np.degrees(rotvec_from_matrix(T[:3, :3]))])))


def _plane_points(scene, T_world_cam, K, x_px):
    """(n, 3) world points of pixels ``x_px`` (n, 2) of a view at its true pose: their rays
    met with the scene's plane (analytic; the scene has no relief)."""
    rays = np.column_stack([x_px, np.ones(len(x_px))]) @ np.linalg.inv(K).T @ T_world_cam[:3, :3].T
    c, n = T_world_cam[:3, 3], scene.plane_normal_world
    s = ((scene.plane_point_world - c) @ n) / (rays @ n)
    return c + s[:, None] * rays


def true_coverage(K, T_world_cam, P_world, c_source_world, R_source_world):
    """(n usable, hull fraction of the image) of the view ``T_world_cam`` (module doc):
    ``P_world`` (m, 3) the features' true points, ``c_source_world`` (m, 3) and
    ``R_source_world`` (m, 3, 3) the true pose of the image each comes from."""
    x, z = project_points(K, T_world_cam, P_world)
    c_t = T_world_cam[:3, 3]
    a, b = P_world - c_source_world, P_world - c_t
    ang = np.degrees(np.arccos(np.clip(np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1),
                                       -1, 1)))
    z_r = np.einsum("mi,mi->m", a, R_source_world[:, :, 2])
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = (z > 0) & (x[:, 0] >= 4.5) & (x[:, 0] <= W - 5.5) & (x[:, 1] >= 4.5) & (x[:, 1] <= H - 5.5)
        ok &= (ang <= 37.5) & (np.abs(np.log2(z / z_r)) <= 0.75)
    if ok.sum() < 3:
        return int(ok.sum()), 0.0
    return int(ok.sum()), float(cv2.contourArea(cv2.convexHull(x[ok].astype(np.float32)))) / (W * H)


@pytest.fixture(scope="module")
def bent_run(tmp_path_factory):
    """The database round the hole, and one relay run through it (free camera, image
    features), with what the task planned (seen by a pass-through of its own functions)."""
    import relaynav.tasks.relay as relay_task
    from relaynav.database.build import BuildConfig, SweepSource, build_database
    from relaynav.sim.footprint import view_overlap
    from relaynav.sim.simulator import Simulator
    from relaynav.tasks import TaskConfig

    scene = load_scene(SCENE)
    T_ws, T_wg = sweep_pose(scene, *START), sweep_pose(scene, *GOAL)
    with Simulator(scene, robot="free", width=W, height=H) as sim:
        K = np.array(sim.K)
    # the relay task's premise: start and goal share no feature
    assert view_overlap(scene, T_ws, T_wg, K, W, H) == 0 and view_overlap(scene, T_wg, T_ws, K, W, H) == 0

    class ArcSource(SweepSource):
        def __init__(self):
            super().__init__(scene, count=len(ARC), width=W, height=H)
            self._params = _arc_params()

        def settings(self):
            return {**super().settings(), "kind": "poses", "poses": self._params.tolist()}

    db = tmp_path_factory.mktemp("holedb") / "db"
    build_database(ArcSource(), db, BuildConfig(), progress=False)

    seen = {}
    feature_truth = relay_task._feature_truth

    def spy(ep, db_, relay_ids, plan, relay_path):
        seen.update(plan=plan, relay_ids=list(relay_ids))
        return feature_truth(ep, db_, relay_ids, plan, relay_path)

    T_gs = invert_pose(T_wg) @ T_ws
    cfg = TaskConfig(scene=SCENE, goal_pose=_pose6(T_wg), displacement=_pose6(T_gs), robot="free",
                     features="image", max_time_s=60.0)
    mp = pytest.MonkeyPatch()
    mp.setattr(relay_task, "_feature_truth", spy)
    try:
        r = relay_task.run_relay_task(cfg, db)
    finally:
        mp.undo()
    from relaynav.database import ImageDatabase

    with ImageDatabase.open(db) as d:
        assert "relay_ids" in seen, r.message
        T_relays = [np.array(d.images[i].T_world_cam) for i in seen["relay_ids"]]
    T_sources = np.stack([T_ws] + T_relays + [T_wg])
    plan = seen["plan"]
    assert plan.n_sources == len(T_sources)
    # every feature of the plan on the plane, by the truth of the image it comes from
    P = np.vstack([_plane_points(scene, T_sources[s], K, plan.x_source_px[plan.source_of == s])
                   for s in range(plan.n_sources)])
    order = np.concatenate([np.flatnonzero(plan.source_of == s) for s in range(plan.n_sources)])
    P_world = np.empty_like(P)
    P_world[order] = P
    return dict(r=r, plan=plan, K=K, T_ws=T_ws, T_wg=T_wg, P=P_world, T_sources=T_sources,
                c_src=T_sources[plan.source_of][:, :3, 3], R_src=T_sources[plan.source_of][:, :3, :3])


def _straight_poses(T_ws, T_wg, n):
    """The straight start-to-goal path by the truth (spec section 3): the centre on the
    line, the rotation on the geodesic."""
    T_gs = invert_pose(T_wg) @ T_ws
    r = rotvec_from_matrix(T_gs[:3, :3])
    out = []
    for q in np.linspace(0, 1, n):
        T = np.eye(4)
        T[:3, :3] = matrix_from_rotvec((1 - q) * r)
        T[:3, 3] = (1 - q) * T_gs[:3, 3]
        out.append(T_wg @ T)
    return np.stack(out)


def test_the_hole_bends_the_path_and_the_straight_one_would_lack_coverage(bent_run):
    b = bent_run["r"].plan_diagnostics["bends"]
    assert not b["straight"] and b["feasible"] and not b["final_reasons"], b
    assert b["route"][0] == "start" and b["route"][-1] == "goal" and len(b["route"]) >= 3
    # the bend's reason names the interval of the straight path that lacks coverage
    assert b["straight_reasons"] and all(r.startswith("coverage lacking on start -> goal over t in [")
                                         for r in b["straight_reasons"])
    assert all(bend["reasons"] and all("coverage lacking" in r for r in bend["reasons"]) for bend in b["bends"])
    # by the truth, the straight path on the same pair would not have been covered
    cov = [true_coverage(bent_run["K"], T, bent_run["P"], bent_run["c_src"], bent_run["R_src"])
           for T in _straight_poses(bent_run["T_ws"], bent_run["T_wg"], 101)]
    bad = [(k, n, a) for k, (n, a) in enumerate(cov) if n < COVERAGE_MIN_FEATURES or a < COVERAGE_AREA]
    assert len(bad) >= 5, cov
    assert min(n for n, _ in cov) < COVERAGE_MIN_FEATURES


def test_the_rendered_run_along_the_bend_converges_covered_everywhere(bent_run):
    r = bent_run["r"]
    m = r.metrics
    assert m.status == "converged", r.message
    T_end = r.servo.T_world_cam[-1]
    T_wg = bent_run["T_wg"]
    # the simulator's truth: the camera where the goal image was taken
    assert np.linalg.norm(T_end[:3, 3] - T_wg[:3, 3]) < 1e-3
    assert np.degrees(np.linalg.norm(rotvec_from_matrix(T_wg[:3, :3].T @ T_end[:3, :3]))) < 0.1
    # along the executed path every view was covered, recounted from the truth
    worst_n, worst_a = np.inf, np.inf
    for T in r.servo.T_world_cam:
        n, a = true_coverage(bent_run["K"], T, bent_run["P"], bent_run["c_src"], bent_run["R_src"])
        worst_n, worst_a = min(worst_n, n), min(worst_a, a)
    assert worst_n >= COVERAGE_MIN_FEATURES and worst_a >= COVERAGE_AREA, (worst_n, worst_a)
    # it bent round the hole: longer than the line, shorter than through every relay
    line = np.linalg.norm(bent_run["T_ws"][:3, 3] - T_wg[:3, 3])
    C = bent_run["T_sources"][:, :3, 3]
    relays = np.sum(np.linalg.norm(np.diff(C, axis=0), axis=1))
    assert 1.05 * line < m.path_length_m < relays, (line, m.path_length_m, relays)
