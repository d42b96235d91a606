"""``relaynav run``: the two-image positioning task in simulation.

The start camera pose is given relative to the goal camera frame (--displacement: metres,
and the rotation vector theta*u in degrees, as in the paper's tables); the goal pose
defaults to the scene's home view. The run is logged to MCAP (--log, default a
timestamped file under runs/) and ends with a status: converged, features_lost,
joint_limit, diverged, timeout or no_plan (exit code 0 only for converged).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from relaynav.cli.common import K_SOURCE_HELP, parse_size
from relaynav.errors import InputError

DESCRIPTION = """\
Servo a simulated eye-in-hand camera (on the xArm6, or free-flying) from a start view to
a goal view of a scene, and log the run.

The start camera pose is given relative to the goal camera (--displacement: metres, then
a rotation vector theta*u in degrees, as in the paper's tables) or in the world
(--start-pose); the goal pose defaults to the scene's home view. The goal may be an
image instead (--goal-image IMG, e.g. written by relaynav render): "reach the view of
this picture". With --db the camera goes through relay images of an image
database, so start and goal views may share nothing. The run is logged to MCAP (--log,
default a timestamped file under runs/) and ends with a status: converged,
features_lost, joint_limit, diverged, timeout, control_failed or no_plan. Exit status 0 only for
converged, 1 for another status, 2 for bad input."""

EPILOG = """\
examples:
  # a quick run: free camera, ideal (projected) points, 5 cm and 10 deg
  relaynav run --robot free --features ideal --displacement 0.05 0 0 0 0 10 --no-log
  # the default task on the xArm6 with image features and 20 % wrong intrinsics, as JSON
  relaynav run --k-error 0.2 --json --log runs/k20.mcap
  # a classical baseline, slower: at most 0.05 m/s and 15 deg/s
  relaynav run --controller ibvs --v-max 0.05 --w-max-deg 15
  # through relay images of a database (relaynav build-db), its self-calibrated K if any
  relaynav run --db DB_DIR --displacement 0 -0.3 0 0 0 30
  relaynav run --db DB_DIR --displacement 0 -0.3 0 0 0 30 --path relays   # the path through every relay
  # the goal as an image (relaynav render records its pose), the start in the world
  relaynav run --goal-image goal.png --start-pose 0.38 0.02 0.47 127.28 -127.28 0 --robot free
  # watch it in Foxglove while it runs (Open connection: ws://127.0.0.1:8765)
  relaynav run --robot free --features ideal --live --live-wait 30"""

#: The library's default angular speed limit, 0.6 rad/s, in the CLI's unit.
W_MAX_DEG_DEFAULT = math.degrees(0.6)


class _RenamedWMax(argparse.Action):
    """``--w-max`` was in rad/s: refuse it rather than read 0.6 as 0.6 deg/s."""

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(f"{option_string} (rad/s) is now --w-max-deg, in deg/s: e.g. --w-max-deg "
                     f"{math.degrees(float(values)):.1f} for {values} rad/s" if values and _is_number(values) else
                     f"{option_string} (rad/s) is now --w-max-deg, in deg/s")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def register(sub) -> None:
    p = sub.add_parser("run", help="servo a simulated eye-in-hand camera from a start view to a goal view",
                       description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default="poster-wall", help="built-in scene name (poster-wall, relief-blocks) or the path of a scene TOML file")
    p.add_argument("--displacement", type=float, nargs=6, metavar=("TX", "TY", "TZ", "RX", "RY", "RZ"),
                   default=None,
                   help="start pose in the goal camera frame: m and rotation vector in deg "
                        "(default 0.1 0.05 -0.1 0 0 90)")
    p.add_argument("--goal-pose", type=float, nargs=6, metavar=("X", "Y", "Z", "RX", "RY", "RZ"),
                   help="goal camera pose in the world (m, rotation vector deg); default: the scene's home view")
    p.add_argument("--goal-image", metavar="IMG",
                   help="the goal as an image of the goal view (any format OpenCV reads): with --db it is "
                        "localized in the database, without it the goal features come from the image; its "
                        "pose, recorded by relaynav render or stored for a database image, gives the pose "
                        "errors")
    p.add_argument("--start-pose", type=float, nargs=6, metavar=("X", "Y", "Z", "RX", "RY", "RZ"),
                   help="start camera pose in the world (m, rotation vector deg), instead of --displacement")
    p.add_argument("--robot", choices=["xarm6", "free"], default="xarm6",
                   help="xarm6: the camera on the arm's flange (joint limits, inverse kinematics); "
                        "free: a free-flying camera (default xarm6)")
    p.add_argument("--controller", choices=["planned", "potential", "ibvs", "ibvs-current", "pbvs"],
                   default="planned",
                   help="planned (default): image trajectories of the optimal camera path (rotation on the "
                        "geodesic, centre on a straight line); potential: a plan pushed away from the image "
                        "border and the joint limits; ibvs, ibvs-current, pbvs: classical baselines without a plan")
    p.add_argument("--visibility-weight", type=float, default=1.0,
                   help="potential controller: weight of the image-border repulsion (0 turns it off; default 1)")
    p.add_argument("--joint-weight", type=float, default=1.0,
                   help="potential controller: weight of the joint-limit repulsion (0 turns it off; default 1)")
    p.add_argument("--db", metavar="DB_DIR", help="servo through relay images of this image database "
                   "(start and goal may share nothing); without it: the two-image task")
    p.add_argument("--k-source", choices=["auto", "user", "db"], default="auto", help=K_SOURCE_HELP)
    p.add_argument("--path", choices=["optimal", "relays"], default="optimal",
                   help="with --db, the camera's path: 'optimal' (default) = straight from start to goal, the "
                        "relay images serving as feature sources; 'relays' = through every relay image's pose")
    p.add_argument("--calibrate-on-the-way", choices=["off", "auto", "explore"], default="off",
                   help="planned and potential controllers: self-calibrate K from a turn of "
                        "the camera about its centre first, measure the plane's distance by a 4 cm probe along "
                        "the optical axis (the images against the camera poses the robot reports), then plan "
                        "with both and refine K from the path's views (auto: the turn goes back once K is "
                        "determined and confirmed; explore: a whole 16 deg cone); plans of pure rotations or "
                        "translations do not depend on K and keep it; with --db: K from the database's views "
                        "before the run (its stored calibration, else a self-calibration of its pairs, the "
                        "database not written), or where they do not determine it (or with explore) from the "
                        "same turn's views and the database's together, the goal's distance from the probe "
                        "through the relay chain (default off: the given K and distance)")
    p.add_argument("--criterion", choices=["energy", "acceleration"], default="energy",
                   help="the planned path's timing: minimum energy or minimum acceleration (default energy)")
    p.add_argument("--features", choices=["image", "ideal"], default="image",
                   help="image: features of the rendered images, placed on the plane's photometrically refined "
                        "collineation and tracked against the reference warped to each frame; ideal: "
                        "scene points projected exactly, no rendering of features (fast) (default image)")
    p.add_argument("--k-error", type=float, default=0.0, metavar="FRACTION",
                   help="intrinsics given to the planner/controller: fx, fy, cx, cy times 1 +- FRACTION (default 0)")
    p.add_argument("--depth-error", type=float, default=1.0, metavar="FACTOR",
                   help="factor on the plane distance given to the planner/controller (default 1)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the random choices: ideal points, the signs of the --k-error, pixel noise (default 0)")
    p.add_argument("--max-time", type=float, default=40.0, metavar="S", help="timeout in simulated seconds (default 40)")
    p.add_argument("--gain", type=float, default=5.0, help="control gain lambda, 1/s (default 5)")
    p.add_argument("--v-max", type=float, default=0.1, metavar="M_PER_S",
                   help="camera speed limit, m/s (default 0.1)")
    p.add_argument("--w-max-deg", type=float, default=W_MAX_DEG_DEFAULT, metavar="DEG_PER_S",
                   help=f"camera angular speed limit, deg/s (default {W_MAX_DEG_DEFAULT:.1f}, i.e. 0.6 rad/s)")
    p.add_argument("--w-max", nargs="?", action=_RenamedWMax, help=argparse.SUPPRESS)
    p.add_argument("--noise-px", type=float, default=0.0, help="Gaussian pixel noise in ideal mode, px (default 0)")
    p.add_argument("--fault", action="append", default=[], metavar="KIND=VALUE",
                   help="inject a fault (repeat for several): occlusion=F (a body of the scene slides between "
                        "camera and poster and hides about a fraction F of the features for part of the path; "
                        "occlusion=F:stay keeps it there), dropout=P (each frame lost with probability P), "
                        "latency=N (features N control periods late), noise=S (Gaussian image noise, S grey "
                        "levels), light=A (light direction, image gain and gamma drift by a fraction A); "
                        "seeded by --seed; the servo answers them and stops safely with a named status")
    p.add_argument("--renderer", choices=["auto", "egl", "tiny"], default="auto",
                   help="egl: PyBullet's hardware OpenGL renderer; tiny: its software TinyRenderer; "
                        "auto (default): egl when it loads, else tiny")
    p.add_argument("--size", metavar="WxH", help="camera image size, e.g. 320x240 (default: the scene's)")
    p.add_argument("--log", metavar="PATH.mcap", help="MCAP log (default: runs/run-YYYYmmdd-HHMMSS.mcap)")
    p.add_argument("--no-log", action="store_true", help="do not write a log")
    p.add_argument("--json", action="store_true", help="print one JSON object with the metrics")
    p.add_argument("--live", action="store_true",
                   help="serve the run to Foxglove while it runs: a WebSocket server on the log's "
                        "channels (Foxglove: Open connection, Foxglove WebSocket, ws://127.0.0.1:PORT)")
    p.add_argument("--live-port", type=int, default=8765, metavar="PORT",
                   help="port of the --live server (default 8765; 0: any free port, printed on stderr)")
    p.add_argument("--live-host", default="127.0.0.1", metavar="HOST",
                   help="address of the --live server (default 127.0.0.1: this machine only)")
    p.add_argument("--live-wait", type=float, default=0.0, metavar="S",
                   help="with --live: wait up to S seconds for a viewer to subscribe before the servo "
                        "starts (default 0: start at once)")
    p.set_defaults(func=run)


def run(args) -> int:
    from relaynav.tasks import TaskConfig, run_task

    if args.log and args.no_log:
        raise InputError("--log and --no-log exclude each other")
    size = parse_size(args.size) if args.size else (None, None)
    if args.goal_image and args.goal_pose:
        raise InputError("--goal-image and --goal-pose exclude each other: the image is the goal")
    if args.start_pose and args.displacement:
        raise InputError("--start-pose and --displacement exclude each other")
    displacement = tuple(args.displacement) if args.displacement else (0.1, 0.05, -0.1, 0.0, 0.0, 90.0)
    cfg = TaskConfig(scene=args.scene, displacement=displacement, goal_image=args.goal_image,
                     start_pose=tuple(args.start_pose) if args.start_pose else None,
                     goal_pose=tuple(args.goal_pose) if args.goal_pose else None, robot=args.robot,
                     controller=args.controller, criterion=args.criterion, features=args.features,
                     k_error=args.k_error, depth_error=args.depth_error, seed=args.seed, max_time_s=args.max_time,
                     gain=args.gain, v_max=args.v_max, w_max=math.radians(args.w_max_deg), noise_px=args.noise_px,
                     renderer=args.renderer, visibility_weight=args.visibility_weight,
                     joint_weight=args.joint_weight,
                     k_source=args.k_source if args.db else ("user" if args.k_source == "auto" else args.k_source),
                     k_db=args.db, relay_path=args.path, width_px=size[0], height_px=size[1],
                     calibrate_on_the_way=args.calibrate_on_the_way, faults=tuple(args.fault))
    log = None
    if not args.no_log:
        log = Path(args.log) if args.log else Path("runs") / time.strftime("run-%Y%m%d-%H%M%S.mcap")
        if log.suffix != ".mcap":
            raise InputError(f"--log must name a .mcap file, got {log}")
        log.parent.mkdir(parents=True, exist_ok=True)
    show = not args.json and sys.stderr.isatty()
    live = None
    if args.live:
        from relaynav.tasks.episode import LiveView

        if not 0 <= args.live_port <= 65535:
            raise InputError(f"--live-port must be a port number 0-65535, got {args.live_port}")
        if args.live_wait < 0:
            raise InputError(f"--live-wait must be >= 0 seconds, got {args.live_wait}")

        def on_ready(url):
            print(f"live: {url}  (Foxglove: Open connection > Foxglove WebSocket; layout "
                  "docs/foxglove-layout.json)", file=sys.stderr, flush=True)

        live = LiveView(port=args.live_port, host=args.live_host, wait_s=args.live_wait,
                        on_ready=on_ready)
    elif args.live_port != 8765 or args.live_wait or args.live_host != "127.0.0.1":
        raise InputError("--live-port, --live-host and --live-wait need --live")
    if args.db:
        from relaynav.tasks.relay import run_relay_task

        result = run_relay_task(cfg, args.db, log_path=log, progress=show, live=live)
    else:
        result = run_task(cfg, log_path=log, progress=show, live=live)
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
        tracking = (f"{fmt(m.max_tracking_error_px, '.2f')} px" if args.controller in ("planned", "potential")
                    else "n/a (no plan: the reference is the goal)")
        print(f"final error {fmt(m.final_error_px, '.3f')} px, max tracking error {tracking}")
        print(f"final pose error {fmt(m.final_position_error_m, '.4f')} m, {fmt(m.final_rotation_error_deg, '.3f')} deg; "
              f"path {m.path_length_m:.3f} m, straight-line deviation {fmt(m.straight_line_deviation, '.3f')}")
        print(f"min border margin {fmt(m.min_border_margin_px, '.1f')} px, min joint margin {fmt(m.min_joint_margin, '.2f')}")
        if getattr(result, "calibration", None):  # --calibrate-on-the-way
            from relaynav.tasks.self_calibrating import format_calibration

            print(format_calibration(result.calibration))
        if log:
            print(f"log: {log}  (relaynav review {log} --plots DIR)")
    return 0 if result.metrics.status == "converged" else 1
