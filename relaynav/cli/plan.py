"""``relaynav plan``: the optimal two-view plan from two point files and K.

Point files (one per image, rows in matching order):

- CSV: two columns ``u,v`` in pixels (OpenCV convention: centre of the top-left pixel
  at (0, 0)); an optional header line; ``#`` comments.
- JSON: ``[[u, v], ...]`` or ``{"points": [[u, v], ...]}``.

K: ``--K fx,fy,cx,cy`` or ``--K FILE`` (JSON: a 3x3 list, or ``{"fx":..,"fy":..,"cx":..,"cy":..}``).
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np

from relaynav.cli.common import parse_intrinsics
from relaynav.errors import InputError


def read_points(path: str | Path) -> np.ndarray:
    """(n, 2) pixel coordinates from a CSV or JSON point file (see module doc)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"point file {path} does not exist")
    text = path.read_text()
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
            if isinstance(data, dict):
                data = data.get("points")
            x = np.asarray(data, dtype=float)
        else:
            rows = []
            for row in csv.reader(line for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")):
                try:
                    rows.append([float(v) for v in row[:2]])
                except ValueError:
                    if rows:  # a header is allowed only on the first line
                        raise
            x = np.asarray(rows, dtype=float)
    except (ValueError, TypeError, json.JSONDecodeError) as exc:
        raise InputError(f"point file {path}: cannot read pixel coordinates ({exc})") from None
    if x.ndim != 2 or x.shape[1] != 2:
        raise InputError(f"point file {path}: expected rows of two numbers u, v; got an array of shape {x.shape}")
    return x


DESCRIPTION = """\
Plan the image trajectories of the optimal camera path between two views, from the
matched points of the two images and the intrinsics: the camera's rotation follows the
geodesic and its centre a straight line, and the points' pixel trajectories are what the
camera sees along that path. Prints a summary (motion, decomposition, duration);
--out writes the trajectories, --plot draws them.

Point files, one per image, rows in matching order (at least 4 points):
  CSV   two columns u,v in pixels (OpenCV convention: the centre of the top-left pixel
        is (0, 0)); an optional header line; lines starting with # are comments
  JSON  [[u, v], ...] or {"points": [[u, v], ...]}
K: --K fx,fy,cx,cy, or --K FILE with a JSON 3x3 list or {"fx":..,"fy":..,"cx":..,"cy":..}."""

EPILOG = """\
examples:
  relaynav plan --demo                   # a synthetic scene, plots in relaynav-demo/
  relaynav plan --start a.csv --goal b.csv --K 800,800,320,240
  relaynav plan --start a.json --goal b.json --K K.json --d-goal 0.6 \\
      --criterion acceleration --out traj.csv --plot plan.png"""


def register(sub) -> None:
    import argparse

    p = sub.add_parser("plan", help="plan the image trajectories of the optimal camera path between two views",
                       description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--start", help="point file of the start image (CSV or JSON)")
    p.add_argument("--goal", help="point file of the goal image (CSV or JSON), rows matching --start")
    p.add_argument("--K", help="intrinsics: 'fx,fy,cx,cy' or a JSON file")
    p.add_argument("--d-goal", type=float, default=1.0, help="estimated distance from the goal camera to the points' reference plane, m (default 1); "
                        "it scales the translation and depths")
    p.add_argument("--criterion", choices=["energy", "acceleration"], default="energy",
                   help="timing along the path: minimum energy or minimum acceleration (default energy)")
    p.add_argument("--motion", choices=["auto", "general", "rotation", "translation"], default="auto",
                   help="the kind of camera motion between the views: detected from the points (auto, "
                        "default), or imposed: general, pure rotation, pure translation")
    p.add_argument("--normal-prior", type=float, nargs=3, metavar=("NX", "NY", "NZ"),
                   help="plane normal in the goal camera frame, to break the planar ambiguity")
    p.add_argument("--steps", type=int, default=51, help="number of time samples written (default 51)")
    p.add_argument("--out", help="write the trajectories to this .csv or .json file (default: print a summary)")
    p.add_argument("--plot", metavar="PNG", help="write a PNG of the trajectories and the camera path")
    p.add_argument("--image-size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"),
                   help="image size for the plot's border (default 640 480)")
    p.add_argument("--demo", action="store_true",
                   help="run on a built-in synthetic scene and write plots to --out-dir")
    p.add_argument("--out-dir", default="relaynav-demo", help="where --demo writes its files (default relaynav-demo)")
    p.set_defaults(func=run)


def write_trajectories(plan, path: Path, steps: int) -> None:
    t = np.linspace(0.0, 1.0, steps)
    x, z, v = plan.points(t), plan.depths(t), plan.velocities(t)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".json":
        json.dump({"t": t.tolist(), "points_px": x.tolist(), "velocities_px": v.tolist(),
                   "depths": z.tolist(), "diagnostics": plan.diagnostics.to_dict()}, path.open("w"), indent=1)
    else:
        with path.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t", "point", "u_px", "v_px", "du_dt_px", "dv_dt_px", "depth"])
            for k in range(steps):
                for i in range(x.shape[1]):
                    w.writerow([f"{t[k]:.6g}", i, f"{x[k, i, 0]:.6f}", f"{x[k, i, 1]:.6f}",
                                f"{v[k, i, 0]:.6f}", f"{v[k, i, 1]:.6f}", f"{z[k, i]:.6f}"])


def print_summary(plan, out=None) -> None:
    out = out or sys.stdout
    d = plan.diagnostics
    print(f"points: {d.n_points} ({d.n_plane_inliers} on the reference plane, "
          f"homography RMS {d.homography_rms_px:.2e} px)", file=out)
    print(f"motion: {d.motion} (detected: {d.motion_detected}); rotation {d.theta0_deg:.1f} deg, "
          f"translation {d.translation_scaled * plan.d_goal:.3f} m", file=out)
    print(f"decomposition: {d.decomposition_rule} - {d.decomposition_message}", file=out)
    print(f"criterion: {plan.criterion}; duration at 0.1 m/s, 30 deg/s: {plan.duration(0.1, np.radians(30.0)):.1f} s",
          file=out)


def run(args) -> int:
    from relaynav.planning import plan_two_view

    if args.demo:
        return run_demo(Path(args.out_dir), args.criterion)
    missing = [n for n in ("start", "goal", "K") if getattr(args, n) is None]
    if missing:
        raise InputError("missing " + ", ".join("--" + m for m in missing) + " (or use --demo)")
    if args.steps < 2:
        raise InputError(f"--steps must be at least 2, got {args.steps}")
    plan = plan_two_view(read_points(args.start), read_points(args.goal), parse_intrinsics(args.K), d_goal=args.d_goal,
                         criterion=args.criterion, normal_prior=args.normal_prior, motion=args.motion)
    print_summary(plan)
    if args.out:
        write_trajectories(plan, Path(args.out), args.steps)
        print(f"trajectories written to {args.out}")
    if args.plot:
        from relaynav.planning.plot import plot_plan

        plot_plan(plan, args.plot, *args.image_size)
        print(f"plot written to {args.plot}")
    return 0


def run_demo(out_dir: Path, criterion: str) -> int:
    """The method in one command: a synthetic scene, 150 deg + 0.35 m, true and 50 %-wrong K."""
    from relaynav.geometry.synthetic import make_scene, perturb_intrinsics
    from relaynav.planning import plan_two_view
    from relaynav.planning.plot import plot_plan

    scene = make_scene(7, rotation_deg=150, translation_m=0.35, n_plane=25, n_off=8)
    plan = plan_two_view(scene.x_start_px, scene.x_goal_px, scene.K, d_goal=scene.d_goal_m, criterion=criterion)
    print("Synthetic scene: a tilted plane 1 m away, 25 points on it and 8 off it; "
          "the start camera is rotated 150 deg and moved 0.35 m.")
    print_summary(plan)
    out_dir.mkdir(parents=True, exist_ok=True)
    f1 = plot_plan(plan, out_dir / "plan_true_K.png", scene.width_px, scene.height_px,
                   title="Planned image trajectories (true K)")
    K_bad = perturb_intrinsics(scene.K, 0.5, seed=1)
    plan_bad = plan_two_view(scene.x_start_px, scene.x_goal_px, K_bad, d_goal=scene.d_goal_m,
                             criterion=criterion, on_behind="drop")
    f2 = plot_plan(plan_bad, out_dir / "plan_K_off_50pct.png", scene.width_px, scene.height_px,
                   title="Planned image trajectories (K off by 50 %)")
    write_trajectories(plan, out_dir / "plan_true_K.csv", 51)
    print(f"wrote {f1}, {f2} and {out_dir / 'plan_true_K.csv'}")
    return 0
