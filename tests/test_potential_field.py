"""The potential-field planner (spec §6, paper §8) against ground truth.

Ground truth: synthetic scenes with known K, points and poses
(relaynav.geometry.synthetic), and the xArm6's kinematics (relaynav.sim.kinematics) for
the joint limits; the paper's §8.2 experiment is tools/potential_field_experiment.py.
"""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from relaynav.errors import InputError, PlanningError
from relaynav.geometry.camera import make_pose
from relaynav.geometry.rotations import matrix_from_rotvec
from relaynav.geometry.synthetic import make_scene, perturb_intrinsics
from relaynav.planning import plan_two_view
from relaynav.planning.potential_field import LocalMinimumError, plan_potential_field
from relaynav.planning.potential_terms import PotentialField

W, H = 640, 480
TT = np.linspace(0.0, 1.0, 401)


def border_margin(x):
    return float(np.nanmin(np.minimum.reduce([x[..., 0] + 0.5, x[..., 1] + 0.5, W - 0.5 - x[..., 0],
                                              H - 0.5 - x[..., 1]])))


@pytest.fixture(scope="module")
def wide_scene():
    """150 deg, 0.6 m at 1 m: the optimal plan takes points 59 px out of the image."""
    return make_scene(0, rotation_deg=150, translation_m=0.6, n_off=10)


def plan(scene, **kw):
    kw.setdefault("visibility_weight", 0.0)
    kw.setdefault("joint_weight", 0.0)
    return plan_potential_field(scene.x_start_px, scene.x_goal_px, scene.K, scene.d_goal_m, image_size=(W, H), **kw)


# ---------------------------------------------------------------------- prediction


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_predicted_positions_equal_true_projections(seed):
    scene = make_scene(seed, rotation_deg=120, translation_m=0.4)
    p = plan(scene)
    rng = np.random.default_rng(seed)
    for _ in range(10):
        rv, c = rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.2
        T = make_pose(matrix_from_rotvec(rv), c)
        x_true, z_true = scene.project(T)
        x, z = p.predict(T)
        front = z_true > 0.05
        assert front.sum() >= 10
        assert np.abs(x[front] - x_true[front]).max() < 1e-6
        assert np.abs(z - z_true).max() < 1e-10


def test_pixel_jacobian_matches_finite_differences():
    scene = make_scene(4, rotation_deg=90, translation_m=0.3)
    b = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K, scene.d_goal_m)
    g = b.geometry
    f = PotentialField(scene.K, b.x_goal_px, g.zeta_goal, g.R0, np.zeros((b.n_points, 3)), W, H, 50.0, 1.0, None, None,
               0.2, 1.0)
    rng = np.random.default_rng(0)
    for _ in range(5):
        Y = rng.normal(size=6) * 0.3
        J = f.pixel_jacobian(Y)
        Jn = np.zeros_like(J)
        for i in range(6):
            e = np.zeros(6)
            e[i] = 1e-6
            Jn[:, :, i] = (f.predict(Y + e)[0] - f.predict(Y - e)[0]) / 2e-6
        assert np.abs(J - Jn).max() < 1e-4 * np.abs(J).max()


# ---------------------------------------------------------------------- no constraint


def test_without_constraints_the_path_is_the_straight_descent(wide_scene):
    p = plan(wide_scene, step=0.01)
    d = p.diagnostics
    assert d.converged and d.local_minimum is None
    Y0 = p.upsilon[0]
    # analytic solution of Υ' = -Υ/|Υ| with steps ε: Υ_k = (1 - k ε / |Υ0|) Υ0, then Υ* exactly
    k = np.arange(len(p.upsilon))
    expected = np.clip(1 - k * 0.01 / np.linalg.norm(Y0), 0, None)[:, None] * Y0
    assert np.abs(p.upsilon - expected).max() < 1e-12
    assert len(p.upsilon) == int(np.ceil(np.linalg.norm(Y0) / 0.01)) + 1
    assert np.allclose(p.sigma, 1 - np.linalg.norm(expected, axis=1) / np.linalg.norm(Y0), atol=1e-12)
    # ... which is the optimal plan of spec §3 (geodesic + straight line, q = σ)
    b = plan_two_view(wide_scene.x_start_px, wide_scene.x_goal_px, wide_scene.K, wide_scene.d_goal_m)
    assert np.abs(p.predicted_px - b.points(p.sigma)).max() < 1e-9
    # spline through 41 knots (MAX_KNOTS: drops the barrier chatter) against the closed form
    assert np.abs(p.points(TT) - b.points(TT)).max() < 1e-3
    assert np.abs(p.camera_pose(TT) - b.camera_pose(TT)).max() < 1e-9
    assert np.abs(p.depths(TT) - b.depths(TT)).max() < 1e-6
    assert p.duration(0.1, 0.5) == pytest.approx(b.duration(0.1, 0.5), rel=1e-6)
    assert d.min_border_margin_px < -50  # the optimal path leaves the image here


def test_timed_at_the_speed_limits_the_same_path_takes_less_time(wide_scene):
    """``speed_limits`` changes only the parametrization: the same discrete path, the same
    images at its knots, a shorter duration at those limits (the zig-zag of the barrier
    and the path's translational parts no longer set the pace of the rest); on the
    straight descent the parameter is the arc length either way."""
    v, w = 0.06, 0.36
    a = plan(wide_scene, visibility_weight=1.0)
    b = plan(wide_scene, visibility_weight=1.0, speed_limits=(v, w))
    assert a.diagnostics.n_visibility_active > 0
    assert np.array_equal(a.upsilon, b.upsilon) and np.array_equal(a.predicted_px, b.predicted_px)
    assert b.duration(v, w) < 0.9 * a.duration(v, w)
    # its image trajectories are the true projections from its poses, as the plain plan's
    x_true = np.stack([wide_scene.project(T)[0] for T in b.camera_pose(TT)])
    assert np.abs(x_true - b.points(TT)).max() < 0.5
    assert np.abs(b.points(1.0) - wide_scene.x_goal_px[b.kept_rows]).max() < 1e-9
    straight_a, straight_b = plan(wide_scene), plan(wide_scene, speed_limits=(v, w))
    assert np.allclose(straight_a.sigma, straight_b.sigma, atol=1e-12)
    with pytest.raises(InputError, match="speed_limits"):
        plan(wide_scene, speed_limits=(0.0, 1.0))


# ---------------------------------------------------------------------- splines


@pytest.mark.parametrize("criterion", ["energy", "acceleration"])
def test_spline_trajectories_are_continuous_and_differentiable(wide_scene, criterion):
    p = plan(wide_scene, visibility_weight=1.0, criterion=criterion)
    x = p.points(TT)
    v = p.velocities(TT)
    assert x.shape == (len(TT), p.n_points, 2) and v.shape == x.shape
    h = 1e-6
    t = np.linspace(h, 1 - h, 97)
    fd = (p.points(t + h) - p.points(t - h)) / (2 * h)
    assert np.abs(fd - p.velocities(t)).max() < 1e-4 * np.abs(v).max()
    # continuity: the largest jump between samples 1/4000 apart is bounded by the speed
    tf = np.linspace(0, 1, 4001)
    jumps = np.linalg.norm(np.diff(p.points(tf), axis=0), axis=2).max()
    assert jumps < 1.5 * np.abs(v).max() / 4000 * np.sqrt(2)
    if criterion == "acceleration":
        assert np.abs(p.velocities(0.0)).max() < 1e-9 and np.abs(p.velocities(1.0)).max() < 1e-9
    # depths and poses follow the same path: project the scene from the planned poses
    T = p.camera_pose(TT)
    x_true = np.stack([wide_scene.project(Ti)[0] for Ti in T])
    z_true = np.stack([wide_scene.project(Ti)[1] for Ti in T])
    assert np.abs(x_true - x).max() < 0.5
    assert np.abs(z_true - p.depths(TT)).max() < 1e-3
    s, ds, z = p.reference(2.0, 10.0)
    assert np.allclose(s, p.points(0.2)) and np.allclose(ds, p.velocities(0.2) / 10.0)
    s, ds, _ = p.reference(11.0, 10.0)
    assert np.allclose(s, wide_scene.x_goal_px) and not ds.any()


@pytest.mark.parametrize("k_error", [0.0, 0.3])
def test_end_points_equal_the_measured_points(wide_scene, k_error):
    K_hat = perturb_intrinsics(wide_scene.K, k_error, 3) if k_error else wide_scene.K
    p = plan_potential_field(wide_scene.x_start_px, wide_scene.x_goal_px, K_hat, 2.0 * wide_scene.d_goal_m,
                             visibility_weight=1.0, joint_weight=0.0, image_size=(W, H))
    rows = p.kept_rows
    assert np.abs(p.points(0.0) - wide_scene.x_start_px[rows]).max() < 1e-9
    assert np.abs(p.points(1.0) - wide_scene.x_goal_px[rows]).max() < 1e-9
    assert np.abs(p.camera_pose(1.0) - np.eye(4)).max() < 1e-12


# ---------------------------------------------------------------------- visibility


def test_visibility_repulsion_keeps_points_in_the_image(wide_scene):
    b = plan_two_view(wide_scene.x_start_px, wide_scene.x_goal_px, wide_scene.K, wide_scene.d_goal_m)
    assert border_margin(b.points(TT)) < -50  # the optimal plan leaves the image
    p = plan(wide_scene, visibility_weight=1.0)
    d = p.diagnostics
    assert d.converged and d.n_visibility_active > 0
    assert d.min_border_margin_px > 0
    assert border_margin(p.points(np.linspace(0, 1, 2001))) > 0
    # and the camera at the planned poses really sees them (true projections)
    x_true = np.stack([wide_scene.project(T)[0] for T in p.camera_pose(TT)])
    assert border_margin(x_true) > 0
    assert d.path_length > d.start_distance  # the constraint bends the path


def test_tracked_by_the_planned_controller(wide_scene):
    """PlannedController tracks the plan unchanged; no feature is lost on the way."""
    from relaynav.servo.controllers import PlannedController, ServoGains
    from relaynav.servo.kinematic import IdealFeatures, KinematicCamera
    from relaynav.servo.loop import ServoConfig, run_servo

    p = plan(wide_scene, visibility_weight=1.0)
    gains = ServoGains(gain=5.0, v_max=1.0, w_max=3.0)
    dur = p.duration(0.6, 1.8)
    ctrl = PlannedController(p, wide_scene.K, gains, duration_s=dur, period_s=0.05)
    res = run_servo(KinematicCamera(wide_scene.T_goal_start), IdealFeatures(wide_scene.p_goal, wide_scene.K, W, H),
                    ctrl, ServoConfig(dt_s=0.05, max_time_s=dur + 5), T_world_goal=np.eye(4), plan_end_s=dur)
    assert len(res.t_s) > 50
    assert res.status == "converged"
    assert np.all(np.isfinite(res.s_px))
    assert border_margin(res.s_px) > 0
    assert np.nanmax(res.tracking_error_px) < 2.0


# ---------------------------------------------------------------------- failures


def test_local_minimum_is_reported_with_the_active_constraint(wide_scene):
    # a barrier reaching past the goal points: attraction and repulsion balance near the goal
    goal_margin = border_margin(wide_scene.x_goal_px)
    with pytest.raises(LocalMinimumError) as exc:
        plan(wide_scene, visibility_weight=1.0, border_influence_px=3 * goal_margin, patience=100)
    e = exc.value
    assert isinstance(e, PlanningError)
    assert e.constraint == "visibility"
    assert "visibility" in str(e) and "local minimum" in str(e)
    assert 0 < e.best_distance < 0.5 * e.diagnostics.start_distance
    assert e.upsilon.shape[1] == 6


def test_bad_inputs_are_rejected(wide_scene):
    with pytest.raises(InputError, match="visibility_weight"):
        plan(wide_scene, visibility_weight=-1.0)
    with pytest.raises(InputError, match="T_world_goal"):
        plan(wide_scene, kinematics=object())
    with pytest.raises(InputError, match="step"):
        plan(wide_scene, step=0.0)


# ---------------------------------------------------------------------- the arm (paper §8.2)


def _experiment():
    path = Path(__file__).resolve().parents[1] / "tools" / "potential_field_experiment.py"
    spec = importlib.util.spec_from_file_location("potential_field_experiment", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module", params=["urdf_limits", "home_safety_limit"])
def section_8_2(request):
    """The paper's §8.2 on the xArm6, two ways (tools/potential_field_experiment.py):
    ``urdf_limits``, the tool's default: goal view low beside the base, 0.49 m and 132 deg
    of displacement, the URDF joint limits (joint 2 passes its lower limit mid-path);
    ``home_safety_limit``: goal at the home view, 0.38 m and 128 deg, with joint 3's upper
    limit tightened to -1.0 rad (from home no URDF limit falls mid-path)."""
    exp = _experiment()
    if request.param == "urdf_limits":
        task = exp.setup_task(exp.DEFAULT_DISPLACEMENT, T_world_goal=exp.default_goal())
        j3 = None
    else:
        task = exp.setup_task(exp.HOME_DISPLACEMENT)
        j3 = exp.HOME_JOINT3_UPPER
    assert exp.start_visible(task)
    with exp.make_kinematics(j3) as kin:
        q0, res = exp.run_cases(task, kin)
        yield exp, task, kin, q0, res


def test_arm_kinematics_matches_the_simulator():
    from relaynav.sim.kinematics import ArmKinematics
    from relaynav.sim.simulator import Simulator

    with Simulator(renderer="tiny") as sim, ArmKinematics() as kin:
        q = sim.joint_positions() + np.array([0.2, -0.1, 0.15, 0.3, -0.2, 0.5])
        sim.set_joint_positions(q)
        assert np.abs(kin.fk(q) - sim.T_world_cam()).max() < 1e-12
        r = kin.ik(sim.T_world_cam(), q + 0.05)
        assert r.ok and np.abs(r.q - q).max() < 1e-6
        assert np.allclose(kin.normalized(q), sim.normalized_joints(q))


def test_joint_repulsion_keeps_joints_inside_their_limits(section_8_2):
    exp, task, kin, q0, (free, vis, both) = section_8_2
    assert free["min_joint_margin"] < 0  # the unconstrained plan passes a joint limit
    assert both["status"] == "planned" and both["min_joint_margin"] > 0
    assert both["n_joint_active"] > 0
    plan = both["plan"]
    # every planned pose is reached within the limits from the start configuration
    q = q0
    for Y in plan.upsilon:
        T = task["T_world_goal"] @ make_pose(matrix_from_rotvec(Y[3:]), task["d_goal"] * Y[:3])
        r = kin.ik(T, q)
        assert r.reached and r.within_limits
        q = r.q
    assert kin.margin(plan.joint_path).min() > 0


def test_section_8_2_three_outcomes(section_8_2):
    exp, task, kin, q0, (free, vis, both) = section_8_2
    disp = np.asarray(task["displacement"])
    assert np.linalg.norm(disp[3:]) > 120 and np.linalg.norm(disp[:3]) > 0.8 * task["d_goal"]
    assert kin.margin(q0) > 0.05  # the start configuration is inside the limits
    # fig. 19: no repulsion -> features leave the image and a joint reaches its limit
    assert free["min_border_margin_px"] < 0 and free["min_joint_margin"] < 0
    # fig. 20: visibility only -> in view, but a joint reaches its limit
    assert vis["status"] == "planned" and vis["min_border_margin_px"] > 0 and vis["min_joint_margin"] < 0
    for r in (free, vis):  # ... in the middle of the path: both ends are inside the limits
        Q = r["plan"].joint_path
        assert kin.margin(Q[0]) > 0.05 and kin.margin(Q[-1]) > 0.05 and kin.margin(Q).min() < 0
    # fig. 21: both -> in view and within the limits
    assert both["min_border_margin_px"] > 0 and both["min_joint_margin"] > 0
    assert both["min_border_margin_true_px"] > 0 and both["max_plan_vs_projection_px"] < 0.5


def test_the_robot_start_anchors_the_plan_when_K_is_wrong():
    """With K̂ 10 % off the estimated start pose is 16 cm from the true one (it made the
    planner refuse: "q_start does not reach the start pose"): the planner places the
    planned displacements on the start pose the joints give (q_start), so the joint path
    starts at q_start; with the true K both anchors agree."""
    from relaynav.sim.kinematics import ArmKinematics

    exp = _experiment()
    task = exp.setup_task((0.02, 0.01, -0.1, 3.0, -3.0, 80.0))
    with ArmKinematics() as kin:
        q0 = exp.start_configuration(kin, task)
        assert np.abs(kin.fk(q0) - task["T_world_start"]).max() < 1e-6
        common = dict(T_world_goal=task["T_world_goal"], kinematics=kin, q_start=q0,
                      image_size=(task["W"], task["H"]))
        good = plan_potential_field(task["x_start"], task["x_goal"], task["K"], task["d_goal"], **common)
        T_goal_pred = kin.fk(good.joint_path[-1])
        assert np.abs(T_goal_pred[:3, 3] - task["T_world_goal"][:3, 3]).max() < 2e-3  # m
        K_hat = perturb_intrinsics(task["K"], 0.1, seed=2)
        bad = plan_potential_field(task["x_start"], task["x_goal"], K_hat, task["d_goal"], **common)
        assert np.abs(bad.joint_path[0] - q0).max() < 1e-6
        assert bad.diagnostics.converged
        assert np.abs(bad.points(1.0) - task["x_goal"]).max() < 1e-6  # the image end points stay exact


# ---------------------------------------------------------------------- the arm's reach

#: A start of tools/bench_servo.py's seeded suite (its 13th reachable start, seed 0): 151 deg
#: mostly about the optical axis and 0.2 m, from the home view of the xArm6. The border
#: barrier asks for a backward motion that takes the arm to full stretch, where no joint
#: is near a limit (the optimal plan of the same start converges).
STRETCH_START = (-0.0997, -0.1694, 0.0288, -6.4938, 35.5753, 150.6398)


def test_the_field_keeps_the_arm_off_its_singular_configurations():
    """Without the barrier on the camera Jacobian's smallest singular value the descent walks
    the arm onto the boundary of its workspace and every further step is unreachable; with it
    the plan converges, and every planned pose is reached by an independent IK continuation
    within the limits, away from the singular configurations, the points in view (true
    projections) and the last pose at the true goal."""
    import contextlib

    from relaynav.geometry.camera import project_points
    from relaynav.sim.kinematics import ArmKinematics
    from relaynav.tasks import TaskConfig
    from relaynav.tasks.episode import open_episode
    from relaynav.tasks.two_view import ideal_points

    cfg = TaskConfig(displacement=STRETCH_START, robot="xarm6", features="ideal", controller="potential", seed=12,
                     renderer="tiny")
    with contextlib.ExitStack() as stack:
        ep = open_episode(cfg, stack)
        K, W_, H_ = ep.K_true, ep.width_px, ep.height_px
        p_world = ideal_points(ep, K, cfg.n_ideal_points, cfg.seed)
        x_goal = project_points(K, ep.T_world_goal, p_world)[0]
        x_start = project_points(K, ep.T_world_start, p_world)[0]
        q0 = ep.sim.joint_positions()
        kin = stack.enter_context(contextlib.closing(ArmKinematics(joint_limits=ep.sim.joint_limits)))
        common = dict(T_world_goal=ep.T_world_goal, kinematics=kin, q_start=q0, image_size=(W_, H_))
        with pytest.raises(LocalMinimumError) as exc:
            plan_potential_field(x_start, x_goal, K, ep.d_true_m, singularity_influence=1e-12, **common)
        assert exc.value.constraint == "reachability"
        assert exc.value.diagnostics.min_singular_value < 0.01  # it stopped at full stretch
        plan = plan_potential_field(x_start, x_goal, K, ep.d_true_m, **common)
        d = plan.diagnostics
        assert d.converged and d.n_singularity_active > 0 and d.n_unreachable == 0
        q, sv = q0, []
        T_plan = plan.camera_pose(np.linspace(0.0, 1.0, 201))
        for T in T_plan:
            r = kin.ik(ep.T_world_goal @ T, q, iterations=100)
            assert r.reached and r.within_limits
            q = r.q
            sv.append(np.linalg.svd(kin.jacobian(q), compute_uv=False)[-1])
        assert min(sv) > 0.02
        # the planner's own last joints (anchored at the robot's start) at the true goal
        assert np.abs(kin.fk(plan.joint_path[-1])[:3, 3] - ep.T_world_goal[:3, 3]).max() < 2e-3  # m
        assert np.abs(kin.fk(q) - ep.T_world_goal).max() < 1e-6
        x_true = np.stack([project_points(K, ep.T_world_goal @ T, p_world[plan.kept_rows])[0] for T in T_plan])
        assert float(np.min(np.minimum.reduce([x_true[..., 0] + 0.5, x_true[..., 1] + 0.5, W_ - 0.5 - x_true[..., 0],
                                               H_ - 0.5 - x_true[..., 1]]))) > 0
