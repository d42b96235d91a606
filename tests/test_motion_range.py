"""The whole motion range: rotations to exactly 180°, zero and tiny motions, every controller.

Ground truth: synthetic scenes with known poses (the optimal path built here with scipy,
independently of the planner) and the simulator's poses. Every test here turns numpy's
RuntimeWarnings into errors: a NaN or a division by zero inside the geometry is a defect.
"""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from relaynav.errors import DegenerateGeometryError, PlanningError, RelaynavError
from relaynav.geometry.homography import decompose_homography, euclidean_homography
from relaynav.geometry.rotations import HALF_TURN_TOL_RAD, rotvec_from_matrix
from relaynav.geometry.synthetic import make_scene
from relaynav.planning import plan_two_view
from relaynav.planning.timing import timing_q

pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

T_GRID = np.linspace(0.0, 1.0, 21)
OXFORD = Path(__file__).resolve().parents[2] / "shared" / "data" / "oxford-affine"


def rule_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vector of R with the half-turn rule, computed independently of relaynav.

    Off a half turn: scipy's (the shortest geodesic). At a half turn: pi times the unit
    eigenvector of R for eigenvalue 1, signed so that its largest-magnitude component is
    positive (spec section 3).
    """
    rv = Rotation.from_matrix(R).as_rotvec()
    if np.pi - np.linalg.norm(rv) >= HALF_TURN_TOL_RAD:
        return rv
    w, V = np.linalg.eig(R)
    u = np.real(V[:, np.argmin(np.abs(w - 1.0))])
    u /= np.linalg.norm(u)
    if u[np.argmax(np.abs(u))] < 0:
        u = -u
    return np.pi * u


def optimal_projection(scene, criterion: str, t=T_GRID):
    """(m, n, 2) projections of the scene from the optimal path: R_cam_goal(q) = R0^(1-q)
    on the rule's geodesic, the centre on the straight line."""
    R0 = scene.T_goal_start[:3, :3].T  # goal frame seen from the start camera
    rv0 = rule_rotvec(R0)
    q = timing_q(t, criterion)
    xs = []
    for qi in q:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec((1.0 - qi) * rv0).as_matrix().T
        T[:3, 3] = (1.0 - qi) * scene.T_goal_start[:3, 3]
        xs.append(scene.project(T)[0])
    return np.stack(xs)


def rotvec_about(angle_deg: float, tilt_deg: float, azimuth_deg: float) -> np.ndarray:
    """Rotation vector (deg) of an angle about an axis tilted from the optical axis."""
    tilt, az = np.radians(tilt_deg), np.radians(azimuth_deg)
    u = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
    return angle_deg * u


def draw(seed, rotvec_deg, t_m, **kw):
    try:
        return make_scene(seed, rotvec_deg=rotvec_deg, t_start_m=t_m, n_plane=24, n_off=8, max_tries=30, **kw)
    except ValueError:
        assume(False)


def first_scene(rotvec_deg, t_m):
    """The first seed whose points are visible in both views (a half turn about a tilted
    axis tilts the view by twice the axis' tilt)."""
    for seed in range(40):
        try:
            return make_scene(seed, rotvec_deg=rotvec_deg, t_start_m=t_m, n_plane=20, n_off=6, tilt_deg=10.0,
                              max_tries=20)
        except ValueError:
            continue
    raise AssertionError(f"no scene draws for {rotvec_deg}, {t_m}")


# Angles concentrated near 180°: a quarter exactly 180, the rest in [170, 180].
ANGLES = st.one_of(st.just(180.0), st.just(-180.0), st.floats(170.0, 180.0), st.floats(0.0, 180.0))
TRANSLATIONS = st.one_of(st.just(0.0), st.floats(0.01, 0.5))


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(seed=st.integers(0, 10_000), angle=ANGLES, tilt=st.floats(0.0, 35.0), azimuth=st.floats(0.0, 360.0),
       t_frac=TRANSLATIONS, t_dir=st.tuples(*[st.floats(-1, 1)] * 3),
       criterion=st.sampled_from(["energy", "acceleration"]))
def test_plan_is_the_optimal_path_over_the_whole_range(seed, angle, tilt, azimuth, t_frac, t_dir, criterion):
    """Planned points equal the projection of the optimal path (< 1e-6 px), the default
    path (dominant plane found robustly, motion detected, decomposition by parallax)."""
    d = np.asarray(t_dir)
    assume(np.linalg.norm(d) > 0.1)
    t_m = t_frac * d / np.linalg.norm(d)
    scene = draw(seed, rotvec_about(angle, tilt, azimuth), t_m)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K, d_goal=scene.d_goal_m, criterion=criterion)
    x_true = optimal_projection(scene, criterion)
    assert np.abs(plan.points(T_GRID) - x_true).max() < 1e-6, plan.diagnostics
    # the end points exactly, the camera path on the same geodesic
    assert np.abs(plan.points(0.0) - scene.x_start_px).max() < 1e-9
    assert np.abs(plan.points(1.0) - scene.x_goal_px).max() < 1e-9
    assert np.all(np.isfinite(plan.velocities(T_GRID)))


@pytest.mark.parametrize("tilt,azimuth", [(0, 0), (20, 45), (25, 200), (15, 270)])
@pytest.mark.parametrize("t_m", [(0.0, 0.0, 0.0), (0.02, 0.01, -0.03), (0.1, -0.05, 0.05), (0.2, -0.15, 0.1)])
def test_exact_half_turn_takes_the_rule_geodesic_and_says_so(tilt, azimuth, t_m):
    scene = first_scene(rotvec_about(180.0, tilt, azimuth), t_m)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K, d_goal=scene.d_goal_m)
    rv = rotvec_from_matrix(plan.geometry.R0)
    u = rv / np.linalg.norm(rv)
    assert u[np.argmax(np.abs(u))] > 0  # the rule
    assert np.abs(plan.points(T_GRID) - optimal_projection(scene, "energy")).max() < 1e-6
    assert plan.diagnostics.motion == ("rotation" if not any(t_m) else "general")
    if not any(t_m):
        assert "half turn" in plan.diagnostics.decomposition_message


def test_both_signs_of_a_half_turn_give_the_same_plan():
    a = make_scene(1, rotvec_deg=(0, 0, 180), t_start_m=(0, 0, 0))
    b = make_scene(1, rotvec_deg=(0, 0, -180), t_start_m=(0, 0, 0))
    assert np.allclose(a.x_start_px, b.x_start_px, atol=1e-9)
    pa = plan_two_view(a.x_start_px, a.x_goal_px, a.K)
    pb = plan_two_view(b.x_start_px, b.x_goal_px, b.K)
    assert np.abs(pa.points(T_GRID) - pb.points(T_GRID)).max() < 1e-9


@pytest.mark.parametrize("K_error", [0.0, 0.3])
def test_start_equal_to_goal_is_a_constant_plan(K_error):
    scene = make_scene(2, rotvec_deg=(0, 0, 0), t_start_m=(0, 0, 0))
    K_hat = scene.K * np.array([[1 + K_error, 1, 1 - K_error], [1, 1 - K_error, 1 + K_error], [1, 1, 1]])
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, K_hat, d_goal=0.8)
    assert plan.diagnostics.motion == "none"
    for t in T_GRID:
        assert np.abs(plan.points(t) - scene.x_goal_px).max() < 1e-9
    assert np.abs(plan.velocities(T_GRID)).max() < 1e-9
    assert np.allclose(plan.camera_pose(0.5), np.eye(4), atol=1e-12)
    assert plan.duration(0.1, 0.6) == 0.0


@pytest.mark.parametrize("seed", range(6))
def test_small_translation_keeps_sub_pixel_parallax_points_off_the_plane(seed):
    """A translation of 5 % of the plane distance: off-plane points whose parallax is under
    the 1 px inlier bound must not enter the plane (exact data: the bound follows the
    residuals), so the normal and the plan are exact."""
    scene = make_scene(seed, rotation_deg=40.0, translation_m=0.05, relief_m=0.05)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K, d_goal=scene.d_goal_m)
    g = plan.geometry
    assert np.array_equal(g.plane_inliers, scene.on_plane)
    assert np.degrees(np.arccos(np.clip(g.n @ scene.n_goal, -1, 1))) < 1e-6
    assert np.abs(plan.points(T_GRID) - optimal_projection(scene, "energy")).max() < 1e-6


@pytest.mark.parametrize("rotvec,t_m,motion", [
    ((0, 0, 90), (0, 0, 0), "rotation"), ((0, 0, 180), (0, 0, 0), "rotation"),
    ((0, 0, 179.9), (0, 0, 0), "rotation"), ((10, 0, 175), (0, 0, 0), "rotation"),
    ((0, 0, 0), (0.1, 0.05, 0.0), "translation"), ((0, 0, 0), (0, 0, 0), "none"),
    ((0, 0, 180), (0.3, 0, 0), "general"), ((0, 0, 179.9), (0.01, 0, 0), "general"),
])
def test_pure_motions_detected_without_K(rotvec, t_m, motion):
    """A half turn is "identity plus rank 1" like a translation, but with determinant -1:
    it must not be taken for one (it was, and planned with 60 points behind the camera)."""
    scene = make_scene(4, rotvec_deg=rotvec, t_start_m=t_m)
    K_wrong = np.diag([1.4, 0.7, 1.0]) @ scene.K
    for K in (scene.K, K_wrong):
        plan = plan_two_view(scene.x_start_px, scene.x_goal_px, K)
        assert plan.diagnostics.motion_detected == motion


def test_pure_rotation_plans_do_not_depend_on_K_off_the_half_turn():
    scene = make_scene(5, rotvec_deg=(5, -3, 150), t_start_m=(0, 0, 0))
    a = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K)
    b = plan_two_view(scene.x_start_px, scene.x_goal_px, np.diag([1.5, 0.6, 1.0]) @ scene.K)
    assert np.abs(a.points(T_GRID) - b.points(T_GRID)).max() < 1e-7


def test_half_turn_with_a_wrong_K_keeps_exact_end_points():
    """At a half turn the images fix the rotation's axis and plane but not its sense, so
    the plan's middle depends on K̂ (the generator is K̂ [u] K̂^-1 projected on the plane):
    its end points still must not."""
    scene = make_scene(6, rotvec_deg=(0, 0, 180), t_start_m=(0, 0, 0))
    K_wrong = np.diag([1.3, 0.8, 1.0]) @ scene.K
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, K_wrong)
    assert np.abs(plan.points(0.0) - scene.x_start_px).max() < 1e-9
    assert np.abs(plan.points(1.0) - scene.x_goal_px).max() < 1e-9
    assert np.all(np.isfinite(plan.points(T_GRID)))
    # the specification's "no K needed" for pure rotations fails here: the middle moves with K̂
    exact = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K)
    assert np.abs(plan.points(0.5) - exact.points(0.5)).max() > 1.0


def test_decomposition_at_a_half_turn_with_translation_is_finite_and_exact():
    """OpenCV's decomposeHomographyMat returns NaN here (seen: 170° + 5 cm gave a
    LinAlgError through nearest_rotation); the SVD closed form does not."""
    scene = make_scene(0, rotvec_deg=(0, 0, 180), t_start_m=(0.3, 0, 0))
    from relaynav.geometry.camera import normalize_points
    mf, m0 = normalize_points(scene.x_goal_px, scene.K), normalize_points(scene.x_start_px, scene.K)
    R_true = scene.T_goal_start[:3, :3].T
    b_true = -R_true @ scene.T_goal_start[:3, 3] / scene.d_goal_m
    H = R_true + np.outer(b_true, scene.n_goal)
    sols = decompose_homography(euclidean_homography(H, np.eye(3), mf[:24], m0[:24]), mf[:24], m0[:24])
    assert any(np.allclose(s.R, R_true, atol=1e-9) and np.allclose(s.b_scaled, b_true, atol=1e-9)
               and np.allclose(s.n, scene.n_goal, atol=1e-9) for s in sols)
    for s in sols:
        assert np.all(np.isfinite(s.R)) and np.all(np.isfinite(s.n))


def test_numerical_failures_are_named_errors():
    with pytest.raises(DegenerateGeometryError):
        decompose_homography(np.full((3, 3), np.nan))
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 640, (12, 2))
    for y in (x[::-1].copy(), rng.uniform(0, 640, (12, 2)), x + rng.normal(0, 40, x.shape)):
        try:
            plan = plan_two_view(x, y, np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]))
        except RelaynavError as exc:
            assert isinstance(exc, (PlanningError, DegenerateGeometryError, ValueError))
        else:
            assert np.all(np.isfinite(plan.points(T_GRID)))


# ---------------------------------------------------------------------------------------
# Closed loop on the simulator: free camera, ideal features (fast), true K.
# ---------------------------------------------------------------------------------------

ROTATION = (0.0, 0.0, 0.0, 0.0, 0.0, 90.0)
TRANSLATION = (0.08, -0.05, 0.06, 0.0, 0.0, 0.0)
HALF_TURN = (0.0, 0.0, 0.0, 0.0, 0.0, 180.0)
ZERO = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def free_task(displacement, controller="planned", **kw):
    from relaynav.tasks import TaskConfig, run_task

    return run_task(TaskConfig(displacement=displacement, controller=controller, robot="free", features="ideal",
                               renderer="tiny", width_px=320, height_px=240, max_time_s=30.0, **kw))


@pytest.mark.parametrize("displacement", [HALF_TURN, (0, 0, 0, 0, 0, -180.0), (0.02, 0.01, -0.03, 0, 0, 180.0),
                                          (0.05, 0.0, 0.0, 30.0, 0.0, 170.0)])
def test_the_cases_that_failed_converge(displacement):
    r = free_task(displacement)
    assert r.metrics.status == "converged", r.message
    assert r.metrics.final_error_px < 0.5
    assert r.metrics.final_position_error_m < 1e-3 and r.metrics.final_rotation_error_deg < 0.1


@pytest.mark.parametrize("controller", ["planned", "potential", "ibvs", "ibvs-current", "pbvs"])
@pytest.mark.parametrize("case", ["rotation", "translation", "half_turn", "zero"])
def test_every_controller_ends_with_a_status(controller, case):
    displacement = {"rotation": ROTATION, "translation": TRANSLATION, "half_turn": HALF_TURN, "zero": ZERO}[case]
    r = free_task(displacement, controller=controller)
    must_converge = controller in ("planned", "potential") or (controller == "pbvs" and case != "half_turn") \
        or case in ("zero", "translation")
    if must_converge:
        assert r.metrics.status == "converged", r.message
        assert r.metrics.final_error_px < 0.5
    else:
        # classical IBVS at a half turn about the optical axis: its known failure, named
        assert r.metrics.status in ("converged", "features_lost", "diverged", "timeout"), r.message
        assert r.message


def test_start_equal_to_goal_on_the_arm_with_image_features():
    """The default task (xArm6, Harris + KLT in rendered images) with start = goal."""
    from relaynav.tasks import TaskConfig, run_task

    r = run_task(TaskConfig(displacement=ZERO, width_px=320, height_px=240, max_time_s=5.0))
    assert r.metrics.status == "converged", r.message
    assert r.metrics.final_error_px < 0.5
    assert r.metrics.final_position_error_m < 1e-3
    # the arm reaches the start pose to ~1e-7 m: "none" or a rotation of that size
    assert r.plan_diagnostics["motion"] in ("none", "rotation", "general")
    assert r.plan_diagnostics["theta0_deg"] < 0.01


# ---------------------------------------------------------------------------------------
# Relay chains through a camera that turns about its centre.
# ---------------------------------------------------------------------------------------

def test_chain_of_pure_rotations_is_checked_without_a_normal():
    from relaynav.database.chain import compose_relay_chain

    base = make_scene(7, rotvec_deg=(0, 0, 0), t_start_m=(0, 0, 0), n_plane=40, n_off=0, tilt_deg=10)
    Ts = []
    for rv in ((0, 0, 60), (4, 0, 30), (0, 3, 12)):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(np.radians(rv)).as_matrix()
        Ts.append(T)
    views = [base.project(T)[0] for T in Ts] + [base.x_goal_px]
    out = compose_relay_chain(tuple(views[:-1]), tuple(views[1:]), base.K)
    assert np.isfinite(out["chain_error_px"]) and out["chain_error_px"] < 1e-6


@pytest.mark.skipif(not (OXFORD / "boat").is_dir(), reason="the Oxford boat sequence is not beside the repository")
def test_boat_chain_has_a_finite_chain_error(tmp_path):
    """The boat sequence: the camera turns and zooms about its centre."""
    import cv2

    from relaynav.database import ImageDatabase, read_image
    from relaynav.database.build import FolderSource, build_database

    src = tmp_path / "boat"
    src.mkdir()
    for i in range(1, 7):
        cv2.imwrite(str(src / f"img{i}.png"), cv2.imread(str(OXFORD / "boat" / f"img{i}.pgm"), cv2.IMREAD_GRAYSCALE))
    db = tmp_path / "db"
    build_database(FolderSource(src), db, progress=False)
    with ImageDatabase.open(db) as database:
        chain = database.query(read_image(src / "img1.png"), read_image(src / "img6.png"))
    assert np.isfinite(chain.chain_error_px) and chain.chain_error_px < 5.0
    assert all(np.isfinite(chain.chain_rms_px))
