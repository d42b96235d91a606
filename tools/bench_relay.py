"""Relay benchmark: seeded start/goal pairs that share no feature, servoed through a database.

Each pair: a start and a goal pose drawn from the scene's sweep region (with another seed
than the database's sweep) whose poster footprints do not overlap, both reachable by the
xArm6; the relay task runs in image mode (relaynav.tasks.relay), along the optimal
start-to-goal path and/or the paper's path through the relays, on the same pairs. Per
pair and in summary: success, relays, path length and rotation travelled against the
straight distance and the geodesic angle, the camera centre's distance from the line,
the tracking error, the final image error and the final pose error against the
simulator's ground truth; on a scene with blocks, the features used while a block hides
them (ray casting against the scene's boxes). Every failure is named with its reason,
every bend of an optimal path with its own (the interval lacking coverage, the joint near its limit, the
links touching).

``--hole U V R`` leaves a region of the sweep out of the database: the images whose
optical axis meets the plane within R m of the plane point (U, V) (offsets along the
plane's u and v axes from its centre, as the sweep's) are excluded from every query.
``--no-bends`` keeps the optimal path straight (to compare); ``--no-relief`` plans the plane's
points only (by default the links' off-plane points are planned too and the blocks they show
hide the plane points behind them).

    python tools/bench_relay.py --db DB_DIR [--scene poster-wall] [--pairs 30] [--seed 1]
        [--path optimal,relays] [--workers 2] [--k-error 0.3 --k-source db] [--out R.json]
        [--hole 0 0.025 0.15] [--no-bends] [--no-relief]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def draw_pairs(n: int, seed: int, scene_name: str = "poster-wall"):
    from relaynav.errors import SimulationError
    from relaynav.geometry.camera import invert_pose, intrinsics_from_fov
    from relaynav.geometry.rotations import rotvec_from_matrix
    from relaynav.sim.footprint import view_overlap
    from relaynav.sim.scene import load_scene, sweep_pose
    from relaynav.sim.simulator import Simulator

    scene = load_scene(scene_name)
    K = intrinsics_from_fov(320, 240, scene.vfov_deg)
    rng = np.random.default_rng(seed)
    out = []
    # Start and goal aimed at opposite sides of the poster centre, low over it (footprints
    # small enough not to overlap), away from the arm's base (joint limits), any roll.
    with Simulator(scene, renderer="tiny", width=320, height=240) as sim:
        tries = 0
        while len(out) < n and tries < 3000:
            tries += 1
            phi = rng.uniform(0, 2 * np.pi)
            r = rng.uniform(0.19, 0.23)
            cu, cv = rng.uniform(-0.02, 0.02), rng.uniform(0.0, 0.05)
            a = (cu + r * np.cos(phi), cv + r * np.sin(phi), rng.uniform(0.28, 0.33), rng.uniform(0, 10),
                 rng.uniform(0, 360), rng.uniform(-90, 90))
            b = (cu - r * np.cos(phi), cv - r * np.sin(phi), rng.uniform(0.28, 0.33), rng.uniform(0, 10),
                 rng.uniform(0, 360), rng.uniform(-90, 90))
            if min(a[1], b[1]) < -0.16:
                continue
            Ta, Tb = sweep_pose(scene, *a), sweep_pose(scene, *b)
            if view_overlap(scene, Ta, Tb, K, 320, 240) > 0 or view_overlap(scene, Tb, Ta, K, 320, 240) > 0:
                continue
            try:
                sim.set_camera_pose(Tb)
                sim.set_camera_pose(Ta)
            except SimulationError:
                continue
            T_gs = invert_pose(Tb) @ Ta
            disp = np.concatenate([T_gs[:3, 3], np.rad2deg(rotvec_from_matrix(T_gs[:3, :3]))])
            goal = np.concatenate([Tb[:3, 3], np.rad2deg(rotvec_from_matrix(Tb[:3, :3]))])
            out.append((tuple(map(float, goal)), tuple(map(float, disp)), float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]))))
    return out


def hole_image_ids(db_dir, scene_name: str, u_m: float, v_m: float, radius_m: float) -> list:
    """Ids of the database images whose optical axis meets the scene's plane within
    ``radius_m`` of the plane point at offsets (u_m, v_m) from its centre (their stored,
    ground-truth poses: the benchmark's side, never the task's)."""
    from relaynav.database import ImageDatabase
    from relaynav.sim.scene import load_scene

    sc = load_scene(scene_name)
    p0, n = sc.plane_point_world, sc.plane_normal_world
    out = []
    with ImageDatabase.open(db_dir) as db:
        for iid, im in db.images.items():
            T = im.T_world_cam
            if T is None:
                continue
            c, z = T[:3, 3], T[:3, 2]
            s = float(n @ (p0 - c)) / float(n @ z)
            p = c + s * z - p0
            if np.hypot(p @ sc.plane_u_world - u_m, p @ sc.plane_v_world - v_m) < radius_m:
                out.append(int(iid))
    return sorted(out)


def hidden_features_used(scene, r, db_dir, T_world_start, T_world_goal, inset_m: float = 0.0):
    """``(used while hidden, hidden on the way)``: feature x steps of an optimal-path run whose
    feature a block hides (the segment from the camera to its physical point crosses one of
    the scene's boxes, shrunk by ``inset_m``), used with weight > 0 / in all. A feature's
    physical point: the first scene point (plane or box) on the ray of its pixel in its source
    image, from the true poses (start, goal, the database's stored ones). Evaluation only."""
    from relaynav.database import ImageDatabase

    plan = r.plan
    with ImageDatabase.open(db_dir) as db:
        poses = [T_world_start] + [db.images[i].T_world_cam for i in r.relay_ids] + [T_world_goal]
    from relaynav.sim.scene import first_scene_points, hidden_by_blocks

    K = np.asarray(r.K_hat, float)
    P = np.full((plan.n_points, 3), np.nan)
    for k, T in enumerate(poses):
        rows = np.flatnonzero(plan.source_of == k)
        P[rows] = first_scene_points(scene, K, T, plan.x_source_px[rows])
    used = np.all(np.isfinite(r.servo.s_star_px), axis=2)
    n_used = n_all = 0
    for k, T in enumerate(r.servo.T_world_cam):
        hidden = hidden_by_blocks(scene, T[:3, 3], P, inset_m)
        n_all += int(hidden.sum())
        n_used += int(np.sum(hidden & used[k]))
    return n_used, n_all


def run_one(job):
    """One relay run (in a worker process): the metrics of the run and its path against the truth."""
    k, goal, disp, straight, path, db, scene, k_error, k_source, exclude, bends, relief = job
    from scipy.spatial.transform import Rotation

    from relaynav.errors import RelaynavError
    from relaynav.tasks import TaskConfig, run_relay_task

    t0 = time.time()
    cfg = TaskConfig(scene=scene, displacement=disp, goal_pose=goal, features="image", k_error=k_error, seed=k,
                     max_time_s=60.0, relay_path=path, relay_bends=bends,
                     relay_relief=relief)
    geodesic = float(np.linalg.norm(disp[3:]))
    try:
        r = run_relay_task(cfg, db, k_source=k_source, exclude_image_ids=exclude)
    except RelaynavError as exc:
        return dict(pair=k, path=path, status="error", message=str(exc), straight=straight, geodesic_deg=geodesic,
                    wall_s=time.time() - t0)
    m = r.metrics
    row = dict(pair=k, path=path, status=m.status, message=r.message, relays=r.relays, straight=straight,
               geodesic_deg=geodesic, tracking=m.max_tracking_error_px, final=m.final_error_px,
               path_m=m.path_length_m, deviation=m.straight_line_deviation,
               position_error_mm=None if m.final_position_error_m is None else 1e3 * m.final_position_error_m,
               rotation_error_deg=m.final_rotation_error_deg, true_tracking=m.true_tracking_error_max_px,
               true_tracking_median=m.true_tracking_error_median_px,
               measurement=m.measurement_error_median_px, wall_s=time.time() - t0)
    if r.servo is not None and len(r.servo.t_s) > 1:
        Rs = Rotation.from_matrix(r.servo.T_world_cam[:, :3, :3])
        row["rotation_travelled_deg"] = float(np.degrees(np.sum((Rs[:-1].inv() * Rs[1:]).magnitude())))
    if path == "optimal" and r.plan is not None and r.servo is not None:
        from relaynav.sim.scene import load_scene
        from relaynav.tasks.config import pose_from_6

        sc = load_scene(scene)
        if sc.blocks:
            T_goal = pose_from_6(goal, "goal pose")
            T_start = T_goal @ pose_from_6(disp, "displacement")
            row["hidden_used"], row["hidden_on_the_way"] = hidden_features_used(sc, r, db, T_start, T_goal)
            row["hidden_used_1mm"] = hidden_features_used(sc, r, db, T_start, T_goal, inset_m=1e-3)[0]
            row["hidden_used_2mm"] = hidden_features_used(sc, r, db, T_start, T_goal, inset_m=2e-3)[0]
    if path == "optimal" and r.plan_diagnostics:
        row["covered_everywhere"] = r.plan_diagnostics.get("covered_everywhere")
        row["blocks"] = len(r.plan_diagnostics.get("blocks") or [])
        b = r.plan_diagnostics.get("bends")
        if b is not None:
            row["bent"] = not b["straight"]
            row["bends"] = b
    return row


def _median(rows, key):
    v = [r[key] for r in rows if r.get(key) is not None]
    return (float(np.median(v)), float(np.max(v))) if v else (None, None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--db", required=True)
    ap.add_argument("--scene", default="poster-wall")
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--path", default="optimal,relays", help="comma-separated: optimal, relays")
    ap.add_argument("--workers", type=int, default=1, help="processes running pairs in parallel")
    ap.add_argument("--k-error", type=float, default=0.0)
    ap.add_argument("--k-source", choices=["auto", "user", "db"], default="user")
    ap.add_argument("--out", help="write the results as JSON")
    ap.add_argument("--hole", type=float, nargs=3, metavar=("U", "V", "R"),
                    help="leave out the database images aimed within R m of the plane point (U, V) m")
    ap.add_argument("--no-bends", action="store_true", help="keep the optimal path straight")
    ap.add_argument("--relief", action=argparse.BooleanOptionalAction, default=True,
                    help="plan the off-plane points and let the blocks hide the points behind them (default)")
    args = ap.parse_args()
    import multiprocessing as mp

    paths = [p.strip() for p in args.path.split(",") if p.strip()]
    pairs = draw_pairs(args.pairs, args.seed, args.scene)
    print(f"{len(pairs)} start/goal pairs of {args.scene} with no common footprint (seed {args.seed}); "
          f"paths {', '.join(paths)}; {args.workers} worker(s)")
    exclude = hole_image_ids(args.db, args.scene, *args.hole) if args.hole else []
    if args.hole:
        print(f"hole: {len(exclude)} database images left out (aimed within {args.hole[2]} m of "
              f"({args.hole[0]}, {args.hole[1]}) m on the plane)")
    jobs = [(k, goal, disp, straight, p, args.db, args.scene, args.k_error, args.k_source, exclude,
             not args.no_bends, args.relief) for k, (goal, disp, straight) in enumerate(pairs) for p in paths]
    t_all = time.time()
    rows = []
    with mp.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
        for row in pool.imap_unordered(run_one, jobs):
            rows.append(row)
            if args.out:  # after every run: an interrupted benchmark keeps what it measured
                Path(args.out).write_text(json.dumps(sorted(rows, key=lambda r: (r["pair"], r["path"])), indent=1))
            f = lambda v, s: "-" if v is None else format(v, s)  # noqa: E731
            print(f"{row['pair']:3d} {row['path']:8s} {row['status']:14s} relays {f(row.get('relays'), 'd'):>2} "
                  f"path/line {f(row['path_m'] / row['straight'] if row.get('path_m') else None, '.3f')} "
                  f"rot {f(row.get('rotation_travelled_deg'), '.1f')}/{row['geodesic_deg']:.1f} deg "
                  f"dev {f(row.get('deviation'), '.4f')} track {f(row.get('tracking'), '.2f')} px "
                  f"final {f(row.get('final'), '.3f')} px pos {f(row.get('position_error_mm'), '.3f')} mm "
                  f"rot {f(row.get('rotation_error_deg'), '.3f')} deg  {row['wall_s']:.0f} s", flush=True)
            if row["status"] != "converged":
                print(f"      {row['message'][:240]}")
            if row.get("bent"):
                b = row["bends"]
                print(f"      bent through {' -> '.join(b['route'])}"
                      + ("" if b["feasible"] else " (no route keeps every check: the least bad)"))
                for bend in b["bends"]:
                    print(f"        at {bend['label']} (instead of {bend['instead_of']}): {'; '.join(bend['reasons'])[:300]}")
    print(f"\ntotal {time.time() - t_all:.0f} s (K error {args.k_error}, k-source {args.k_source})")
    for p in paths:
        rp = [r for r in rows if r["path"] == p]
        ok = [r for r in rp if r["status"] == "converged"]
        for r in ok:
            r["length_ratio"] = r["path_m"] / r["straight"]
            if r.get("rotation_travelled_deg") is not None:
                r["rotation_excess_deg"] = r["rotation_travelled_deg"] - r["geodesic_deg"]
        print(f"{p}: success {len(ok)}/{len(rp)} = {100 * len(ok) / max(len(rp), 1):.0f} %; "
              f"joint_limit endings {sum(r['status'] == 'joint_limit' for r in rp)}")
        if p == "optimal":
            bent = [r for r in rp if r.get("bent")]
            print(f"  bent paths: {len(bent)} of {len(rp)}")
            for sub, label in (([r for r in ok if not r.get("bent")], "straight"), ([r for r in ok if r.get("bent")], "bent")):
                med, mx = _median(sub, "length_ratio")
                if med is not None:
                    print(f"  path length / straight distance where {label}: median {med:.4g}, max {mx:.4g} ({len(sub)} runs)")
            rel = {r["pair"]: r for r in rows if r["path"] == "relays" and r["status"] == "converged"}
            for r in [r for r in ok if r.get("bent") and r["pair"] in rel]:
                print(f"  pair {r['pair']}: bent path {r['path_m']:.3f} m, relays path {rel[r['pair']]['path_m']:.3f} m")
        if any("hidden_used" in r for r in rp):
            print(f"  features used while a block hides them (feature x steps, ray casting): "
                  f"{sum(r.get('hidden_used', 0) for r in rp)} of {sum(r.get('hidden_on_the_way', 0) for r in rp)} "
                  f"hidden on the way; hidden by more than 1 mm: {sum(r.get('hidden_used_1mm', 0) for r in rp)}, "
                  f"2 mm: {sum(r.get('hidden_used_2mm', 0) for r in rp)}")
        for key, label in (("length_ratio", "path length / straight distance"),
                           ("rotation_excess_deg", "rotation travelled - geodesic angle (deg)"),
                           ("deviation", "camera centre off the line (fraction of the distance)"),
                           ("tracking", "max tracking error (px)"),
                           ("true_tracking", "max true tracking error, true vs planned (px)"),
                           ("true_tracking_median", "median true tracking error, true vs planned (px)"),
                           ("measurement", "median measurement error, measured vs true (px)"),
                           ("final", "final error (px)"),
                           ("position_error_mm", "final position error (mm)"),
                           ("rotation_error_deg", "final rotation error (deg)")):
            med, mx = _median(ok, key)
            if med is not None:
                print(f"  {label}: median {med:.4g}, max {mx:.4g}")
        for r in rp:
            if r["status"] != "converged":
                print(f"  failure, pair {r['pair']}: {r['status']}: {r['message'][:200]}")
    if args.out:
        Path(args.out).write_text(json.dumps(sorted(rows, key=lambda r: (r["pair"], r["path"])), indent=1))


if __name__ == "__main__":
    main()
