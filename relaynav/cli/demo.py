"""``relaynav demo``: the main job on the default scene, in one command.

1. builds (or reuses from the cache directory) an image database of a sweep of the
   default scene ``poster-wall``;
2. runs a relay positioning task on the simulated xArm6 whose start and goal views share
   no feature (their footprints on the poster do not overlap), in image mode;
3. writes the MCAP log and the review figures, and prints where they are.

The cache directory is ``$RELAYNAV_CACHE`` or ``~/.cache/relaynav`` (``--cache``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

#: The demo task: goal view low over one end of the poster, start over the other end,
#: rolled by 60 deg (sweep_pose parameters: offset u, offset v, distance, tilt, azimuth, roll).
DEMO_GOAL = (0.0, -0.19, 0.3, 0.0, 0.0, 0.0)
DEMO_START = (0.0, 0.2, 0.3, 0.0, 0.0, 0.0)


def default_cache() -> Path:
    return Path(os.environ.get("RELAYNAV_CACHE", Path.home() / ".cache" / "relaynav"))


DESCRIPTION = """\
The main job on the default scene, in one command:

1. build (or reuse from the cache directory) an image database of a sweep of the
   default scene poster-wall;
2. run a relay positioning task on the simulated xArm6 whose start and goal views share
   no feature (their footprints on the poster do not overlap), with image features
   (Harris corners tracked with KLT);
3. write the MCAP log and the review figures, and print where they are.

The cache directory is $RELAYNAV_CACHE, else ~/.cache/relaynav (or --cache). Exit
status 0 when the run converges."""

EPILOG = """\
examples:
  relaynav demo                          # log and figures in relaynav-demo/
  relaynav demo --out my-demo --json     # also print the run's metrics as JSON
  relaynav demo --k-error 0.3            # the controller given intrinsics 30 % off"""


def register(sub) -> None:
    p = sub.add_parser("demo", help="the main job: database of the default scene, a relay run, log and figures",
                       description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="relaynav-demo", help="where the log and figures go (default relaynav-demo)")
    p.add_argument("--cache", help="cache directory for the database (default $RELAYNAV_CACHE or ~/.cache/relaynav)")
    p.add_argument("--count", type=int, default=150, help="sweep size of the database (default 150)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the database sweep and of the run's random choices (default 0)")
    p.add_argument("--k-error", type=float, default=0.0, metavar="FRACTION",
                   help="intrinsics given to the controller: fx, fy, cx, cy times 1 +- FRACTION (default 0)")
    p.add_argument("--json", action="store_true", help="print the run's metrics as JSON at the end")
    p.set_defaults(func=run)


def demo_poses():
    """(T_world_goal, displacement (6,)) of the demo task."""
    import numpy as np

    from relaynav.geometry.camera import invert_pose
    from relaynav.geometry.rotations import rotvec_from_matrix
    from relaynav.sim.scene import load_scene, sweep_pose

    scene = load_scene("poster-wall")
    T_goal = sweep_pose(scene, *DEMO_GOAL)
    T_start = sweep_pose(scene, *DEMO_START)
    T_gs = invert_pose(T_goal) @ T_start
    disp = np.concatenate([T_gs[:3, 3], np.rad2deg(rotvec_from_matrix(T_gs[:3, :3]))])
    goal6 = np.concatenate([T_goal[:3, 3], np.rad2deg(rotvec_from_matrix(T_goal[:3, :3]))])
    return tuple(float(v) for v in goal6), tuple(float(v) for v in disp)


def run(args) -> int:
    from relaynav.database.build import BuildConfig, SweepSource, build_database
    from relaynav.database.store import DatabaseStore
    from relaynav.errors import DatabaseError
    from relaynav.logs.plots import write_review_plots
    from relaynav.logs.reader import read_run_log
    from relaynav.servo.relay_task import run_relay_task
    from relaynav.servo.task import TaskConfig

    t0 = time.time()
    progress = sys.stderr.isatty()  # progress bars on a terminal only
    cache = Path(args.cache) if args.cache else default_cache()
    db_dir = cache / f"db-poster-wall-{args.count}-seed{args.seed}"
    complete = False
    if (db_dir / "database.sqlite").exists():
        try:
            with DatabaseStore(db_dir) as st:
                complete = st.get_meta("build_state") == "complete"
        except DatabaseError:
            complete = False
    if complete:
        print(f"[1/3] reusing the image database {db_dir}")
    else:
        print(f"[1/3] building an image database of {args.count} views of poster-wall in {db_dir} "
              "(once; later runs reuse it)")
        src = SweepSource("poster-wall", count=args.count, seed=args.seed)
        try:
            build_database(src, db_dir, BuildConfig(), resume=(db_dir / "database.sqlite").exists(), progress=progress)
        finally:
            src.close()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "demo.mcap"
    goal6, disp = demo_poses()
    print("[2/3] relay run on the xArm6: start and goal views share no feature; image features (Harris + KLT)")
    cfg = TaskConfig(scene="poster-wall", displacement=disp, goal_pose=goal6, robot="xarm6", features="image",
                     k_error=args.k_error, seed=args.seed, max_time_s=60.0)
    res = run_relay_task(cfg, db_dir, log_path=log, progress=progress)
    m = res.metrics
    print(f"      status {m.status}: {res.message}")
    print(f"      {res.relays} relay images, {res.handovers} hand-overs; max tracking error "
          f"{m.max_tracking_error_px if m.max_tracking_error_px is None else round(m.max_tracking_error_px, 2)} px, "
          f"final error {m.final_error_px if m.final_error_px is None else round(m.final_error_px, 3)} px")
    print("[3/3] review figures")
    figs = write_review_plots(read_run_log(log), out / "figures")
    print(f"log:     {log}   (open in Foxglove, or `relaynav review {log}`)")
    print(f"figures: {out / 'figures'} ({len(figs)} PNG files)")
    print(f"done in {time.time() - t0:.0f} s")
    if args.json:
        print(json.dumps(res.to_dict(), indent=1))
    return 0 if m.status == "converged" else 1
