"""The paper's §8.2 experiment (figures 19-21) in simulation on the xArm6.

A very large displacement of the camera on the default scene (``poster-wall``: goal
camera 0.45 m above the poster, looking down) is planned three times with the potential
field of spec §6 (relaynav.planning.potential_field):

1. no repulsion (γ = χ = 0): the straight descent, i.e. the optimal path of spec §3;
2. visibility repulsion only (γ = 1, χ = 0);
3. both repulsions (γ = χ = 1).

Each plan is evaluated kinematically: the image points predicted along the planned poses
(with K̂ = K and exact points they are the true projections; checked) and the joints of
the IK continuation from the robot's start configuration along the planned camera poses
(normalized margin ``1 - |q_norm|``: < 0 means the joint passes its limit). Expected as
in the paper: (1) features leave the image and a joint reaches its limit; (2) the
features stay in view but a joint reaches its limit; (3) both constraints hold.
With ``--servo`` the plans are also tracked by ``relaynav.servo.loop.run_servo`` on a
``Simulator`` with ideal features (ground-truth projections of the world points).

    python tools/potential_field_experiment.py                 # the default displacement
    python tools/potential_field_experiment.py --servo         # + closed-loop runs
    python tools/potential_field_experiment.py --figure docs/figures/potential_field_section_8_2.png
    python tools/potential_field_experiment.py --search 300    # look for displacements (home goal)

Goal: a view of the sweep (``relaynav.sim.scene.sweep_pose`` of the scene's sweep
parameters: offsets on the poster, distance, tilt, tilt azimuth, roll), low beside the
arm's base, where the shoulder (joint 2) has room at both ends of the task but not in the
middle of the optimal path. Displacement: start camera pose in the goal camera frame,
TX TY TZ (m) and θu (deg), as in the paper's tables (82/80/45 cm, 37/45/125 deg at the
paper's scale). The joint limits are the xArm6 URDF's; ``--goal-home`` with
``--displacement`` and ``--joint3-upper`` gives other experiments.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from relaynav.errors import PlanningError, SimulationError
from relaynav.geometry.camera import intrinsics_from_fov, project_points
from relaynav.planning import plan_two_view
from relaynav.planning.potential_field import LocalMinimumError, plan_potential_field
from relaynav.tasks import pose_from_6
from relaynav.sim.kinematics import ArmKinematics
from relaynav.sim.scene import load_scene, sample_visible_points, sweep_pose

#: Found by a search over goal views and displacements (goals near the base, the arm
#: folded; 688 random goals and 1,710 straight-path screens, then hill-climbing), with
#: the URDF joint limits: |t| = 0.49 m at 0.36-0.40 m from the plane, θ = 132.5 deg.
#: The optimal path takes joint 2 (shoulder) 0.58 rad past its lower limit (-2.059 rad)
#: at a third of the path, and points 217 px out of the image.
DEFAULT_GOAL_SWEEP = (-0.0944707, 0.1298603, 0.3846024, 19.8743524, 335.4951261, 136.4911604)
DEFAULT_DISPLACEMENT = (0.377, -0.288, 0.135, 26.328, -70.779, -108.826)
#: The previous experiment: from the home view (0.45 m above the poster) no displacement
#: of several thousand tried brings a URDF limit into the middle of the optimal path, so
#: it needs joint 3's upper limit tightened to -1.0 rad (a safety range; URDF 0.192):
#: ``--goal-home --displacement 0.157 0.338 -0.085 -3.623 -40.154 121.759 --joint3-upper -1``.
HOME_DISPLACEMENT = (0.157, 0.338, -0.085, -3.623, -40.154, 121.759)
HOME_JOINT3_UPPER = -1.0
#: A joint "reaches its limit" when its normalized margin 1 - |q_norm| is under this (the
#: simulator stops a joint 1e-3 rad from its limit: ~4e-4 in normalized units).
JOINT_LIMIT_REACHED = 1e-3
CASES = (("no repulsion", 0.0, 0.0), ("visibility only", 1.0, 0.0), ("visibility + joints", 1.0, 1.0))


def make_kinematics(joint3_upper=None):
    """The arm's kinematics, with joint 3's upper limit replaced (None: the URDF limits)."""
    if joint3_upper is None:
        return ArmKinematics()
    with ArmKinematics() as k:
        lim = k.joint_limits.copy()
    lim[2, 1] = joint3_upper
    return ArmKinematics(joint_limits=lim)


def setup_task(displacement, *, scene_name="poster-wall", n_points=16, seed=0, window_margin_px=100.0, K=None,
               T_world_goal=None):
    """Goal/start poses, world points in a central window of the goal image, their images.

    ``T_world_goal``: the goal camera pose (default the scene's home view).
    """
    scene = load_scene(scene_name) if isinstance(scene_name, str) else scene_name
    W, H = scene.width_px, scene.height_px
    if K is None:  # the EGL renderer's intrinsics (the Simulator's K for renderer "egl")
        K = intrinsics_from_fov(W, H, scene.vfov_deg, W / 2 - 0.5, H / 2 - 0.5)
    T_world_goal = (scene.T_world_home_cam if T_world_goal is None else np.asarray(T_world_goal, float)).copy()
    T_world_start = T_world_goal @ pose_from_6(displacement, "displacement")
    p, on_plane = sample_visible_points(scene, T_world_goal, K, W, H, n_points, seed, margin_px=window_margin_px)
    x_goal = project_points(K, T_world_goal, p)[0]
    x_start, z_start = project_points(K, T_world_start, p)
    d = float(abs(scene.plane_normal_world @ (T_world_goal[:3, 3] - scene.plane_point_world)))
    return dict(scene=scene, K=K, W=W, H=H, T_world_goal=T_world_goal, T_world_start=T_world_start, p_world=p,
                x_goal=x_goal, x_start=x_start, z_start=z_start, d_goal=d, displacement=tuple(displacement))


def default_goal(scene_name="poster-wall") -> np.ndarray:
    """``T_world_goal`` of the default experiment (:data:`DEFAULT_GOAL_SWEEP`)."""
    return sweep_pose(load_scene(scene_name), *DEFAULT_GOAL_SWEEP)


def start_visible(task, margin_px=5.0) -> bool:
    x, z = task["x_start"], task["z_start"]
    W, H = task["W"], task["H"]
    return bool(np.all(z > 0.05) and np.all(np.isfinite(x)) and np.all((x > margin_px) & (x < W - margin_px))
                and np.all((x[:, 1] > margin_px) & (x[:, 1] < H - margin_px)))


def start_configuration(kin, task):
    """Joints at the start the way the Simulator gets there (goal first, then start; best
    margin under the URDF limits, whatever limits the planner is given)."""
    with ArmKinematics() as urdf:
        q_goal = urdf.solve(task["T_world_goal"])
        return urdf.solve(task["T_world_start"], seeds=[q_goal])


def border_margin(x, W, H):
    return float(np.nanmin(np.minimum.reduce([x[..., 0] + 0.5, x[..., 1] + 0.5, W - 0.5 - x[..., 0],
                                              H - 0.5 - x[..., 1]])))


def evaluate(task, kin, q_start, gamma, chi, base=None, **kw):
    """Plan one case; margins along the planned poses (predicted points and IK joints)."""
    W, H = task["W"], task["H"]
    t0 = time.perf_counter()
    try:
        plan = plan_potential_field(task["x_start"], task["x_goal"], task["K"], task["d_goal"],
                                    T_world_goal=task["T_world_goal"], kinematics=kin, q_start=q_start,
                                    visibility_weight=gamma, joint_weight=chi, image_size=(W, H), base_plan=base,
                                    **kw)
    except LocalMinimumError as exc:
        d = exc.diagnostics
        return dict(status="local_minimum", message=str(exc), constraint=exc.constraint,
                    min_border_margin_px=d.min_border_margin_px, min_joint_margin=d.min_joint_margin,
                    worst_joint=d.worst_joint, iterations=d.iterations, plan=None,
                    time_s=time.perf_counter() - t0)
    d = plan.diagnostics
    tt = np.linspace(0, 1, 401)
    x_plan = plan.points(tt)
    # the true projection of the world points from the planned poses (same K: must agree)
    T_world = task["T_world_goal"] @ plan.camera_pose(tt)
    x_true = np.stack([project_points(task["K"], T, task["p_world"])[0] for T in T_world])
    return dict(status="planned", constraint=None, message="",
                min_border_margin_px=min(d.min_border_margin_px, border_margin(x_plan, W, H)),
                min_border_margin_true_px=border_margin(x_true, W, H),
                max_plan_vs_projection_px=float(np.nanmax(np.abs(x_plan - x_true))),
                min_joint_margin=d.min_joint_margin, worst_joint=d.worst_joint, iterations=d.iterations,
                n_unreachable=d.n_unreachable, n_visibility_active=d.n_visibility_active,
                n_joint_active=d.n_joint_active, path_length_ratio=d.path_length / d.start_distance,
                plan=plan, time_s=time.perf_counter() - t0)


def outcome_ok(results) -> bool:
    """The paper's three outcomes (fig. 19, 20, 21)."""
    a, b, c = results
    if any(r["status"] != "planned" for r in results):
        return False
    lim = JOINT_LIMIT_REACHED
    return (a["min_border_margin_px"] < 0 and a["min_joint_margin"] < lim
            and b["min_border_margin_px"] > 0 and b["min_joint_margin"] < lim
            and c["min_border_margin_px"] > 0 and c["min_joint_margin"] > lim)


def run_cases(task, kin, q_start=None, **kw):
    q0 = start_configuration(kin, task) if q_start is None else np.asarray(q_start, dtype=float)
    base = plan_two_view(task["x_start"], task["x_goal"], task["K"], d_goal=task["d_goal"])
    return q0, [evaluate(task, kin, q0, g, c, base=base, **kw) for _, g, c in CASES]


def servo_case(task, plan, kin, *, dt_s=0.04, v_max=0.1, w_max=0.6, gain=5.0, max_time_s=90.0):
    """Track a plan with PlannedController on the Simulator (ideal features); metrics."""
    import contextlib

    from relaynav.geometry.rotations import rotvec_from_matrix
    from relaynav.servo.controllers import PlannedController, ServoGains
    from relaynav.servo.kinematic import IdealFeatures
    from relaynav.tasks import TaskConfig, open_episode, run_episode

    Tg = task["T_world_goal"]
    cfg = TaskConfig(scene=task["scene"].name, displacement=task["displacement"], robot="xarm6", renderer="egl",
                     goal_pose=tuple(np.concatenate([Tg[:3, 3], np.rad2deg(rotvec_from_matrix(Tg[:3, :3]))])),
                     features="ideal", dt_s=dt_s, v_max=v_max, w_max=w_max, gain=gain, max_time_s=max_time_s)
    with contextlib.ExitStack() as stack:
        ep = open_episode(cfg, stack)
        if np.abs(ep.K_true - task["K"]).max() > 1e-9:
            raise SimulationError("the simulator's K differs from the planning K")
        duration = plan.duration(cfg.plan_v_max, cfg.plan_w_max)
        ctrl = PlannedController(plan, task["K"], ServoGains(gain=gain, v_max=v_max, w_max=w_max),
                                 duration_s=duration, period_s=dt_s)
        feats = IdealFeatures(task["p_world"][plan.kept_rows], task["K"], task["W"], task["H"])
        res, m = run_episode(ep, feats, ctrl, s_goal_px=task["x_goal"][plan.kept_rows], controller_name="planned",
                             plan_end_s=duration, max_time_s=max(max_time_s, duration + 10), render_frames=False)
    jm = float(np.min(kin.margin(res.q))) if res.q is not None else None
    lost = int(np.sum(np.any(np.isnan(res.s_px[..., 0]), axis=0)))
    return dict(status=res.status, message=res.message, duration_s=duration, metrics=m.to_dict(),
                min_joint_margin_planner_limits=jm, n_features_lost=lost,
                q_start_sim=res.q[0].tolist() if res.q is not None else None)


def summarize(name, r):
    s = f"{name:22s} {r['status']:14s} border margin {r['min_border_margin_px']:8.1f} px  joint margin "
    jm = r["min_joint_margin"]
    s += f"{jm:7.3f} (joint {r['worst_joint']})" if jm is not None else "   n/a"
    s += f"  steps {r['iterations']:4d}  {r['time_s']:.2f} s"
    if r["status"] == "planned":
        s += f"  path/|Y0| {r['path_length_ratio']:.2f}  plan-vs-projection {r['max_plan_vs_projection_px']:.3f} px"
    else:
        s += f"  [{r['constraint']}]"
    return s


def look_at_displacement(c, aim, roll_deg):
    """(6,) displacement (t m, θu deg) of a start camera at ``c`` (goal frame) looking at ``aim``.

    The optical axis goes through ``aim``; ``roll_deg`` turns the camera about it from the
    orientation closest to the goal's. Makes large rotations whose view still holds the
    points (a random θu mostly looks away from the poster).
    """
    from relaynav.geometry.rotations import matrix_from_rotvec, rotvec_from_matrix

    z = np.asarray(aim, float) - np.asarray(c, float)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.column_stack([x, y, z]) @ matrix_from_rotvec(np.deg2rad(roll_deg) * np.array([0.0, 0.0, 1.0]))
    return np.concatenate([c, np.rad2deg(rotvec_from_matrix(R))])


def search(n, seed, kin, **kw):
    """Random look-at starts: |t_x|, |t_y| in [0.15, 0.4] m, t_z in [-0.3, 0.1] m, roll 100-170 deg."""
    rng = np.random.default_rng(seed)
    found = []
    for i in range(n):
        sgn = rng.choice([-1.0, 1.0], size=3)
        c = np.array([sgn[0] * rng.uniform(0.1, 0.45), sgn[1] * rng.uniform(0.1, 0.45), rng.uniform(-0.3, 0.15)])
        aim = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08), 0.45])
        disp = look_at_displacement(c, aim, sgn[2] * rng.uniform(90, 178))
        if np.linalg.norm(disp[3:]) < 120:
            continue
        disp = tuple(float(v) for v in np.round(disp, 3))
        task = setup_task(disp, **{k: v for k, v in kw.items() if k in ("n_points", "window_margin_px")})
        if not start_visible(task):
            continue
        try:
            q0, res = run_cases(task, kin)
        except (SimulationError, PlanningError) as exc:
            print(f"[{i}] {disp} skipped: {exc}")
            continue
        ok = outcome_ok(res)
        print(f"[{i}] {disp} q0 = {np.round(q0, 2).tolist()} {'THREE OUTCOMES' if ok else ''}")
        for (name, _, _), rr in zip(CASES, res):
            print("    " + summarize(name, rr))
        if ok:
            found.append(disp)
    return found


def plot_cases(task, kin, res, path_png) -> None:
    """One column per case: planned image trajectories inside the image border (top) and
    the planned joints normalized to [-1, 1] by their limits (bottom), as figs. 19-21."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    W, H = task["W"], task["H"]
    fig, axes = plt.subplots(2, len(res), figsize=(4.6 * len(res), 8.2), squeeze=False)
    for col, ((name, g, c), r) in enumerate(zip(CASES, res)):
        ax, axj = axes[0, col], axes[1, col]
        ax.set_title(f"{name} (γ = {g:g}, χ = {c:g})\nborder margin {r['min_border_margin_px']:+.0f} px, "
                     f"joint margin {r['min_joint_margin']:+.3f}", fontsize=9)
        ax.add_patch(matplotlib.patches.Rectangle((-0.5, -0.5), W, H, fill=False, lw=1.5, color="k"))
        plan = r["plan"]
        if plan is None:
            ax.text(0.5, 0.5, r["status"], transform=ax.transAxes, ha="center")
            continue
        x = plan.points(np.linspace(0.0, 1.0, 201))
        for k in range(x.shape[1]):
            ax.plot(x[:, k, 0], x[:, k, 1], lw=0.8, color="tab:blue")
        ax.plot(x[0, :, 0], x[0, :, 1], "o", ms=3, color="tab:green", label="start")
        ax.plot(x[-1, :, 0], x[-1, :, 1], "s", ms=3, color="tab:red", label="goal")
        ax.set_xlim(min(-0.5, x[..., 0].min()) - 20, max(W, x[..., 0].max()) + 20)
        ax.set_ylim(max(H, x[..., 1].max()) + 20, min(-0.5, x[..., 1].min()) - 20)
        ax.set_aspect("equal")
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
        ax.legend(loc="lower right", fontsize=7)
        qn = kin.normalized(plan.joint_path)
        for j in range(qn.shape[1]):
            axj.plot(plan.sigma, qn[:, j], label=f"joint {j + 1}")
        axj.axhline(1.0, color="k", lw=1)
        axj.axhline(-1.0, color="k", lw=1)
        axj.set_ylim(min(-1.2, qn.min() - 0.05), max(1.2, qn.max() + 0.05))
        axj.set_xlabel("path parameter σ (knots of the plan)")
        axj.set_ylabel("joint, normalized to [-1, 1] by its limits")
        axj.legend(loc="best", fontsize=7, ncol=2)
    fig.suptitle(f"§8.2 on the xArm6: |t| = {np.linalg.norm(task['displacement'][:3]):.2f} m, "
                 f"θ = {np.linalg.norm(task['displacement'][3:]):.0f}° at {task['d_goal']:.2f} m from the poster")
    fig.tight_layout()
    fig.savefig(path_png, dpi=90)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--displacement", type=float, nargs=6, default=DEFAULT_DISPLACEMENT,
                    metavar=("TX", "TY", "TZ", "RX", "RY", "RZ"))
    ap.add_argument("--n-points", type=int, default=16)
    ap.add_argument("--servo", action="store_true", help="also track each plan on the Simulator")
    ap.add_argument("--search", type=int, default=0, metavar="N", help="try N random large displacements")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--goal-home", action="store_true", help="goal at the scene's home view (default: the "
                    "sweep view DEFAULT_GOAL_SWEEP beside the base)")
    ap.add_argument("--joint3-upper", type=float, default=None,
                    help="a tighter upper limit of joint 3 for the planner and the evaluation [rad] (default: "
                    "the URDF's 0.192)")
    ap.add_argument("--figure", metavar="PNG", help="draw the three plans (image trajectories, joints)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    with make_kinematics(a.joint3_upper) as kin:
        if a.search:
            found = search(a.search, a.seed, kin, n_points=a.n_points)
            print(f"{len(found)} displacements show the three outcomes: {found}")
            return 0
        task = setup_task(a.displacement, n_points=a.n_points, T_world_goal=None if a.goal_home else default_goal())
        if not start_visible(task):
            print("some points are not visible in the start view", file=sys.stderr)
            return 2
        q0, res = run_cases(task, kin)
        if a.figure:
            plot_cases(task, kin, res, a.figure)
    out = {"displacement": list(a.displacement), "q_start": q0.tolist(), "cases": {}}
    print(f"displacement (start in goal frame): t = {a.displacement[:3]} m, θu = {a.displacement[3:]} deg "
          f"(|t| = {np.linalg.norm(a.displacement[:3]):.3f} m, θ = {np.linalg.norm(a.displacement[3:]):.0f} deg), "
          f"viewing distance {task['d_goal']:.3f} m, {len(task['x_goal'])} points")
    for (name, g, c), r in zip(CASES, res):
        print(summarize(name, r))
        out["cases"][name] = {k: v for k, v in r.items() if k != "plan"}
    print("three outcomes of the paper:", "YES" if outcome_ok(res) else "NO")
    if a.servo:
        with make_kinematics(a.joint3_upper) as kin:
            for (name, _, _), r in zip(CASES, res):
                if r["plan"] is None:
                    continue
                s = servo_case(task, r["plan"], kin)
                m = s["metrics"]
                print(f"servo {name:22s} {s['status']:14s} ({s['message']}) {s['n_features_lost']} of "
                      f"{r['plan'].n_points} features lost at some step, min border "
                      f"{m['min_border_margin_px']:.1f} px, min joint margin {s['min_joint_margin_planner_limits']:.3f} "
                      f"(URDF limits {m['min_joint_margin']:.3f}), final error {m['final_error_px']:.3f} px, "
                      f"max tracking {m['max_tracking_error_px']:.2f} px, {len(m) and s['duration_s']:.1f} s plan")
                out["cases"][name]["servo"] = s
    if a.json:
        print(json.dumps(out, default=float, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
