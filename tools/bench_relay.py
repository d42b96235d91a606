"""Relay benchmark: seeded start/goal pairs that share no feature, servoed through a database.

Each pair: a start and a goal pose drawn from the scene's sweep region (with another seed
than the database's sweep) whose poster footprints do not overlap, both reachable by the
xArm6; the relay task runs in image mode (relaynav.servo.relay_task). Prints success rate,
relays used, worst tracking error and path length against the straight start-goal
distance, per pair and in summary.

    python tools/bench_relay.py --db DB_DIR [--pairs 20] [--seed 1] [--k-error 0.3 --k-source db]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def draw_pairs(n: int, seed: int):
    from relaynav.errors import SimulationError
    from relaynav.geometry.camera import invert_pose, intrinsics_from_fov
    from relaynav.geometry.rotations import rotvec_from_matrix
    from relaynav.sim.footprint import view_overlap
    from relaynav.sim.scene import load_scene, sweep_pose
    from relaynav.sim.simulator import Simulator

    scene = load_scene("poster-wall")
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--db", required=True)
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--k-error", type=float, default=0.0)
    ap.add_argument("--k-source", choices=["auto", "user", "db"], default="user")
    ap.add_argument("--out", help="write the results as JSON")
    args = ap.parse_args()
    from relaynav.errors import RelaynavError
    from relaynav.tasks.relay import run_relay_task
    from relaynav.tasks import TaskConfig

    pairs = draw_pairs(args.pairs, args.seed)
    print(f"{len(pairs)} start/goal pairs with no common footprint (seed {args.seed})")
    print(f"{'#':>3} {'status':12s} {'relays':>6} {'track px':>9} {'final px':>9} {'path m':>7} {'straight m':>10} "
          f"{'ratio':>6} {'wall s':>7}")
    rows = []
    t_all = time.time()
    for k, (goal, disp, straight) in enumerate(pairs):
        t0 = time.time()
        cfg = TaskConfig(displacement=disp, goal_pose=goal, features="image", k_error=args.k_error, seed=k,
                         max_time_s=60.0)
        try:
            r = run_relay_task(cfg, args.db, k_source=args.k_source)
            m = r.metrics
            row = dict(status=m.status, relays=r.relays, tracking=m.max_tracking_error_px, final=m.final_error_px,
                       path=m.path_length_m, straight=straight, message=r.message)
        except RelaynavError as exc:
            row = dict(status="error", relays=None, tracking=None, final=None, path=None, straight=straight,
                       message=str(exc))
        row["wall_s"] = time.time() - t0
        rows.append(row)
        f = lambda v, s: "-" if v is None else format(v, s)  # noqa: E731
        print(f"{k:3d} {row['status']:12s} {f(row['relays'], 'd'):>6} {f(row['tracking'], '.2f'):>9} "
              f"{f(row['final'], '.3f'):>9} {f(row['path'], '.3f'):>7} {straight:10.3f} "
              f"{f(row['path'] / straight if row['path'] else None, '.2f'):>6} {row['wall_s']:7.0f}", flush=True)
        if row["status"] != "converged":
            print(f"      {row['message'][:200]}")
    ok = [r for r in rows if r["status"] == "converged"]
    print(f"\nsuccess {len(ok)}/{len(rows)} = {100 * len(ok) / max(len(rows), 1):.0f} %  (K error {args.k_error}, "
          f"k-source {args.k_source})")
    if ok:
        print(f"relays used: median {np.median([r['relays'] for r in ok]):.0f}, range "
              f"{min(r['relays'] for r in ok)}-{max(r['relays'] for r in ok)}")
        print(f"worst tracking error: {max(r['tracking'] for r in ok):.2f} px (median of runs "
              f"{np.median([r['tracking'] for r in ok]):.2f} px)")
        print(f"path length / straight distance: median {np.median([r['path'] / r['straight'] for r in ok]):.2f}, "
              f"max {max(r['path'] / r['straight'] for r in ok):.2f}")
    print(f"total {time.time() - t_all:.0f} s")
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
