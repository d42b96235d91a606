"""The optimal two-view plan against the ground truth of spec section 7.

Ground truth: project the synthetic scene's points from the ideal camera path, computed
independently of the planner (scipy Slerp for the rotation, a straight line for the
centre; relaynav.geometry.synthetic.ideal_camera_pose).
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from relaynav.errors import DegenerateGeometryError, InputError, PlanningError
from relaynav.geometry.synthetic import ideal_camera_pose, make_scene, perturb_intrinsics
from relaynav.planning import plan_two_view
from relaynav.planning.timing import timing_q

T_GRID = np.linspace(0.0, 1.0, 21)


def ideal_projection(scene, criterion, t=T_GRID):
    T = ideal_camera_pose(scene.T_goal_start, timing_q(t, criterion))
    x = np.stack([scene.project(Ti)[0] for Ti in T])
    z = np.stack([scene.project(Ti)[1] for Ti in T])
    return T, x, z


def draw_scene(seed, rotation_deg, translation_m, **kw):
    try:
        return make_scene(seed, rotation_deg=rotation_deg, translation_m=translation_m, **kw)
    except ValueError:
        assume(False)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), rotation_deg=st.floats(0.5, 170.0),
       translation_m=st.floats(0.02, 1.0), criterion=st.sampled_from(["energy", "acceleration"]))
def test_plan_equals_projection_of_optimal_path(seed, rotation_deg, translation_m, criterion):
    scene = draw_scene(seed, rotation_deg, translation_m)
    # the prior only acts when the off-plane parallax does not decide (tiny motions)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K, d_goal=scene.d_goal_m,
                         criterion=criterion, motion="general", plane_mask=scene.on_plane,
                         normal_prior=scene.n_goal)
    T, x_true, z_true = ideal_projection(scene, criterion)
    assert np.abs(plan.points(T_GRID) - x_true).max() < 1e-6
    assert np.abs(plan.camera_pose(T_GRID) - T).max() < 1e-8
    assert np.abs(plan.depths(T_GRID) - z_true).max() < 1e-6 * scene.d_goal_m


@pytest.mark.parametrize("seed", range(12))
def test_robust_plan_without_plane_mask(seed):
    """The default path: the dominant plane found by USAC + DLT refit, decomposition chosen by parallax."""
    scene = make_scene(seed, rotation_deg=20 + 12 * seed, translation_m=0.3, relief_m=0.4)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K, d_goal=scene.d_goal_m)
    assert np.array_equal(plan.geometry.plane_inliers, scene.on_plane)
    assert plan.diagnostics.decomposition_rule in ("unique", "parallax")
    _, x_true, _ = ideal_projection(scene, "energy")
    assert np.abs(plan.points(T_GRID) - x_true).max() < 1e-6


@pytest.mark.parametrize("k_error", [0.0, 0.3, 0.5])
@pytest.mark.parametrize("criterion", ["energy", "acceleration"])
def test_end_points_are_the_measured_points_for_any_K(k_error, criterion):
    scene = make_scene(3, rotation_deg=150, translation_m=0.3)
    K_hat = perturb_intrinsics(scene.K, k_error, seed=7)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, K_hat, criterion=criterion,
                         plane_mask=scene.on_plane, normal_prior=[0, 0, 1])
    assert np.abs(plan.points(0.0) - scene.x_start_px).max() < 1e-9
    assert np.abs(plan.points(1.0) - scene.x_goal_px).max() < 1e-9


@pytest.mark.parametrize("seed", range(4))
def test_pure_rotation_plan_does_not_depend_on_K(seed):
    scene = make_scene(seed, rotation_deg=40 + 30 * seed, t_start_m=[0, 0, 0], rotvec_deg=None,
                       translation_m=0.0)
    plans = [plan_two_view(scene.x_start_px, scene.x_goal_px, perturb_intrinsics(scene.K, e, seed=s))
             for e, s in [(0.0, 0), (0.3, 1), (0.5, 2), (0.5, 3)]]
    assert all(p.diagnostics.motion == "rotation" for p in plans)
    ref = plans[0].points(T_GRID)
    _, x_true, _ = ideal_projection(scene, "energy")
    assert np.abs(ref - x_true).max() < 1e-6
    for p in plans[1:]:
        assert np.abs(p.points(T_GRID) - ref).max() < 1e-6


@pytest.mark.parametrize("seed", range(4))
def test_pure_translation_plan_does_not_depend_on_K(seed):
    scene = make_scene(seed, rotvec_deg=[0, 0, 0], t_start_m=np.array([0.2, -0.1, -0.3]) * (1 + 0.3 * seed))
    plans = [plan_two_view(scene.x_start_px, scene.x_goal_px, perturb_intrinsics(scene.K, e, seed=s))
             for e, s in [(0.0, 0), (0.3, 1), (0.5, 2), (0.5, 3)]]
    assert all(p.diagnostics.motion == "translation" for p in plans)
    ref = plans[0].points(T_GRID)
    _, x_true, z_true = ideal_projection(scene, "energy")
    assert np.abs(ref - x_true).max() < 1e-6
    assert np.abs(plans[0].depths(T_GRID) - z_true).max() < 1e-6
    for p in plans[1:]:
        assert np.abs(p.points(T_GRID) - ref).max() < 1e-6


def test_forced_special_case_is_used():
    scene = make_scene(1, rotation_deg=60, translation_m=0.2)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K, motion="rotation")
    assert plan.diagnostics.motion == "rotation" and plan.diagnostics.motion_detected == "general"
    # still exact at both ends, whatever the (wrong) model in between
    assert np.abs(plan.points(0.0) - scene.x_start_px).max() < 1e-9
    assert np.abs(plan.points(1.0) - scene.x_goal_px).max() < 1e-9


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), criterion=st.sampled_from(["energy", "acceleration"]),
       k_error=st.sampled_from([0.0, 0.5]))
def test_velocities_match_finite_differences(seed, criterion, k_error):
    scene = draw_scene(seed, 120.0, 0.4, n_off=0 if k_error else 10)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, perturb_intrinsics(scene.K, k_error, seed),
                         criterion=criterion, plane_mask=scene.on_plane, normal_prior=scene.n_goal,
                         on_behind="drop")
    t = np.linspace(0.05, 0.95, 7)
    h = 1e-6
    fd = (plan.points(t + h) - plan.points(t - h)) / (2 * h)
    assert np.abs(plan.velocities(t) - fd).max() < 1e-4 * max(1.0, np.abs(fd).max())


def test_scalar_and_vector_evaluation_agree():
    scene = make_scene(5, rotation_deg=90, translation_m=0.3)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K)
    xs = plan.points(T_GRID)
    for i, t in enumerate(T_GRID):
        assert np.array_equal(plan.points(float(t)).shape, (scene.on_plane.size, 2))
        assert np.allclose(plan.points(float(t)), xs[i], atol=1e-12)
    assert plan.camera_pose(0.5).shape == (4, 4) and plan.depths(0.5).shape == (scene.on_plane.size,)


@pytest.mark.parametrize("criterion,peak", [("energy", 1.0), ("acceleration", 1.5)])
def test_duration_respects_velocity_limits(criterion, peak):
    scene = make_scene(2, rotation_deg=100, translation_m=0.4)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K, criterion=criterion)
    v_max, w_max = 0.1, 0.5
    T_s = plan.duration(v_max, w_max)
    dist = np.linalg.norm(scene.T_goal_start[:3, 3])
    theta = np.linalg.norm(np.deg2rad(100))
    assert T_s == pytest.approx(peak * max(dist / v_max, theta / w_max), rel=1e-9)
    # camera speeds along the plan, by finite differences of the poses, stay within the limits
    t = np.linspace(0, 1, 2001)
    P = plan.camera_pose(t)
    v = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1) / (np.diff(t) * T_s)
    assert v.max() <= v_max * (1 + 1e-3)


def test_reference_holds_after_the_end():
    scene = make_scene(2, rotation_deg=30, translation_m=0.2)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K)
    s, v, z = plan.reference(12.0, 10.0)
    assert np.allclose(s, scene.x_goal_px, atol=1e-9) and np.all(v == 0)
    s, v, z = plan.reference(5.0, 10.0)
    assert np.allclose(v, plan.velocities(0.5) / 10.0)


def test_wrong_K_deviates_from_ideal_path_and_is_measured():
    """With K off by 30 % and 50 % the plan leaves the ideal trajectory (spec §2 correction).

    The numbers are reported in the issue note; here we check the effect exists and that
    the plan is still exact at both ends.
    """
    scene = make_scene(11, rotation_deg=150, translation_m=0.3)
    _, x_true, _ = ideal_projection(scene, "energy")
    dev = {}
    for e in (0.3, 0.5):
        devs = []
        for s in range(4):
            plan = plan_two_view(scene.x_start_px, scene.x_goal_px, perturb_intrinsics(scene.K, e, s),
                                 plane_mask=scene.on_plane, normal_prior=scene.n_goal, on_behind="drop")
            assert plan.diagnostics.n_dropped_behind < 0.25 * len(scene.on_plane)
            devs.append(np.linalg.norm(plan.points(T_GRID) - x_true[:, plan.kept_rows], axis=-1).max())
        dev[e] = max(devs)
    print(f"max deviation from ideal: K 30 % -> {dev[0.3]:.1f} px, K 50 % -> {dev[0.5]:.1f} px")
    assert dev[0.3] > 1.0 and dev[0.5] > 1.0


# --- decomposition choice --------------------------------------------------------------

def test_planar_scene_needs_a_prior_and_says_so():
    scene = make_scene(4, n_off=0, rotation_deg=60, translation_m=0.4, tilt_deg=25)
    undecided = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K)
    assert undecided.diagnostics.decomposition_rule in ("undecided", "unique")
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K, normal_prior=scene.n_goal)
    if plan.diagnostics.decomposition_rule != "unique":
        assert plan.diagnostics.decomposition_rule == "normal_prior"
    _, x_true, _ = ideal_projection(scene, "energy")
    assert np.abs(plan.points(T_GRID) - x_true).max() < 1e-6


# --- bad input -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def scene():
    return make_scene(0, rotation_deg=80, translation_m=0.3)


def test_fewer_than_four_points(scene):
    with pytest.raises(ValueError, match="at least 4"):
        plan_two_view(scene.x_start_px[:3], scene.x_goal_px[:3], scene.K)


def test_nan_and_inf(scene):
    x = scene.x_start_px.copy()
    x[2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN or infinite"):
        plan_two_view(x, scene.x_goal_px, scene.K)
    x[2, 1] = np.inf
    with pytest.raises(ValueError, match="NaN or infinite"):
        plan_two_view(scene.x_start_px, x, scene.K)


def test_mismatched_shapes(scene):
    with pytest.raises(ValueError, match="same shape"):
        plan_two_view(scene.x_start_px[:10], scene.x_goal_px[:11], scene.K)
    with pytest.raises(ValueError, match=r"\(n, 2\)"):
        plan_two_view(scene.x_start_px.ravel(), scene.x_goal_px.ravel(), scene.K)


def test_collinear_and_coincident_points(scene):
    t = np.linspace(0, 1, 8)[:, None]
    line_a = np.hstack([100 + 300 * t, 50 + 200 * t])
    line_b = np.hstack([120 + 280 * t, 60 + 150 * t])
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        plan_two_view(line_a, line_b, scene.K)
    same = np.tile([[200.0, 100.0]], (6, 1))
    with pytest.raises(DegenerateGeometryError, match="coincide"):
        plan_two_view(same, same + 3, scene.K)


def test_singular_K(scene):
    K = scene.K.copy()
    K[1, 1] = 0.0
    with pytest.raises(InputError, match="singular"):
        plan_two_view(scene.x_start_px, scene.x_goal_px, K)
    with pytest.raises(InputError, match="3x3"):
        plan_two_view(scene.x_start_px, scene.x_goal_px, np.eye(2))


def test_points_behind_a_camera(scene):
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K)
    g = plan.geometry
    # A wrong match for one off-plane point: on the epipolar line, but on the far side of
    # the epipole, so its depth solve gives a negative depth.
    i = np.flatnonzero(~scene.on_plane)[0]
    y = g.A0 @ np.append(scene.x_goal_px[i], 1.0)
    p = g.gamma0 - 0.5 * y / y[2] * abs(g.gamma0[2] if g.gamma0[2] else 1.0)
    x_bad = scene.x_start_px.copy()
    x_bad[i] = p[:2] / p[2]
    with pytest.raises(PlanningError, match="behind a camera"):
        plan_two_view(x_bad, scene.x_goal_px, scene.K)


def test_unknown_criterion_motion_and_bad_distance(scene):
    with pytest.raises(ValueError, match="unknown criterion"):
        plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K, criterion="fastest")
    with pytest.raises(ValueError, match="unknown motion"):
        plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K, motion="spin")
    with pytest.raises(ValueError, match="d_goal"):
        plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K, d_goal=-1.0)


def test_time_outside_unit_interval(scene):
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        plan.points(1.5)
