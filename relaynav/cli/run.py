"""``relaynav run``: the two-image positioning task in simulation (issue 3).

The start camera pose is given relative to the goal camera frame (--displacement: metres,
and the rotation vector theta*u in degrees, as in the paper's tables); the goal pose
defaults to the scene's home view. The run is logged to MCAP (--log, default a
timestamped file under runs/) and ends with a status: converged, features_lost,
joint_limit, diverged, timeout or no_plan (exit code 0 only for converged).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from relaynav.errors import InputError


def register(sub) -> None:
    p = sub.add_parser("run", help="servo a simulated eye-in-hand camera from a start view to a goal view",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default="poster-wall", help="built-in scene name (poster-wall, relief-blocks) or the path of a scene TOML file")
    p.add_argument("--displacement", type=float, nargs=6, metavar=("TX", "TY", "TZ", "RX", "RY", "RZ"),
                   default=[0.1, 0.05, -0.1, 0.0, 0.0, 90.0],
                   help="start pose in the goal camera frame: m and rotation vector in deg "
                        "(default 0.1 0.05 -0.1 0 0 90)")
    p.add_argument("--goal-pose", type=float, nargs=6, metavar=("X", "Y", "Z", "RX", "RY", "RZ"),
                   help="goal camera pose in the world (m, rotation vector deg); default: the scene's home view")
    p.add_argument("--robot", choices=["xarm6", "free"], default="xarm6")
    p.add_argument("--controller", choices=["planned", "potential", "ibvs", "ibvs-current", "pbvs"],
                   default="planned",
                   help="planned: optimal path (spec section 3); potential: potential-field plan keeping "
                        "features in view and joints in their limits (spec section 6); classical baselines")
    p.add_argument("--visibility-weight", type=float, default=1.0,
                   help="potential controller: weight of the image-border repulsion (0 turns it off)")
    p.add_argument("--joint-weight", type=float, default=1.0,
                   help="potential controller: weight of the joint-limit repulsion (0 turns it off)")
    p.add_argument("--db", metavar="DB_DIR", help="servo through relay images of this image database "
                   "(start and goal may share nothing); without it: the two-image task")
    p.add_argument("--k-source", choices=["auto", "user", "db"], default="auto",
                   help="with --db: intrinsics self-calibrated from the database (db; relaynav db calibrate) "
                        "or the user's (the simulator's, spoiled by --k-error); auto (default): db when "
                        "the database is calibrated, else user")
    p.add_argument("--criterion", choices=["energy", "acceleration"], default="energy")
    p.add_argument("--features", choices=["image", "ideal"], default="image")
    p.add_argument("--k-error", type=float, default=0.0, metavar="FRACTION",
                   help="intrinsics given to the planner/controller: fx, fy, cx, cy times 1 +- FRACTION")
    p.add_argument("--depth-error", type=float, default=1.0, metavar="FACTOR",
                   help="factor on the plane distance given to the planner/controller")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-time", type=float, default=40.0, metavar="S", help="timeout in simulated seconds")
    p.add_argument("--gain", type=float, default=5.0, help="control gain lambda (1/s)")
    p.add_argument("--v-max", type=float, default=0.1, help="camera speed limit (m/s)")
    p.add_argument("--w-max", type=float, default=0.6, help="camera angular speed limit (rad/s)")
    p.add_argument("--noise-px", type=float, default=0.0, help="Gaussian pixel noise in ideal mode")
    p.add_argument("--renderer", choices=["auto", "egl", "tiny"], default="auto")
    p.add_argument("--log", metavar="PATH.mcap", help="MCAP log (default: runs/run-YYYYmmdd-HHMMSS.mcap)")
    p.add_argument("--no-log", action="store_true", help="do not write a log")
    p.add_argument("--json", action="store_true", help="print one JSON object with the metrics")
    p.set_defaults(func=run)


def run(args) -> int:
    from relaynav.servo.task import TaskConfig, run_task

    if args.log and args.no_log:
        raise InputError("--log and --no-log exclude each other")
    cfg = TaskConfig(scene=args.scene, displacement=tuple(args.displacement),
                     goal_pose=tuple(args.goal_pose) if args.goal_pose else None, robot=args.robot,
                     controller=args.controller, criterion=args.criterion, features=args.features,
                     k_error=args.k_error, depth_error=args.depth_error, seed=args.seed, max_time_s=args.max_time,
                     gain=args.gain, v_max=args.v_max, w_max=args.w_max, noise_px=args.noise_px,
                     renderer=args.renderer, visibility_weight=args.visibility_weight,
                     joint_weight=args.joint_weight)
    log = None
    if not args.no_log:
        log = Path(args.log) if args.log else Path("runs") / time.strftime("run-%Y%m%d-%H%M%S.mcap")
        if log.suffix != ".mcap":
            raise InputError(f"--log must name a .mcap file, got {log}")
        log.parent.mkdir(parents=True, exist_ok=True)
    show = not args.json and sys.stderr.isatty()
    if args.db:
        from relaynav.servo.relay_task import run_relay_task

        result = run_relay_task(cfg, args.db, log_path=log, progress=show, k_source=args.k_source)
    else:
        if args.k_source == "db":
            raise InputError("--k-source db needs --db DB_DIR (the database whose self-calibrated K to use)")
        result = run_task(cfg, log_path=log, progress=show)
    if args.json:
        print(json.dumps(result.to_dict(), indent=1))
    else:
        m = result.metrics
        print(f"status: {m.status} ({result.message})")
        fmt = lambda v, f: "n/a" if v is None else format(v, f)  # noqa: E731
        if args.db:
            print(f"relays {result.relays}, hand-overs {result.handovers}; iterations {m.iterations}, "
                  f"sim time {m.sim_time_s:.2f} s ({m.features} features)")
        else:
            print(f"iterations {m.iterations}, sim time {m.sim_time_s:.2f} s, {result.n_features} features "
                  f"({m.features})")
        print(f"final error {fmt(m.final_error_px, '.3f')} px, max tracking error {fmt(m.max_tracking_error_px, '.2f')} px")
        print(f"final pose error {fmt(m.final_position_error_m, '.4f')} m, {fmt(m.final_rotation_error_deg, '.3f')} deg; "
              f"path {m.path_length_m:.3f} m, straight-line deviation {fmt(m.straight_line_deviation, '.3f')}")
        print(f"min border margin {fmt(m.min_border_margin_px, '.1f')} px, min joint margin {fmt(m.min_joint_margin, '.2f')}")
        if log:
            print(f"log: {log}  (relaynav review {log} --plots DIR)")
    return 0 if result.metrics.status == "converged" else 1
