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
import sys
import time
from pathlib import Path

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


def run(args) -> int:
    from relaynav.logs.plots import write_review_plots
    from relaynav.logs.reader import read_run_log
    from relaynav.tasks.demo import DEMO_SCENE, default_cache, demo_database, demo_task_config
    from relaynav.tasks.relay import run_relay_task

    t0 = time.time()
    progress = sys.stderr.isatty()  # progress bars on a terminal only
    cache = Path(args.cache) if args.cache else default_cache()
    print(f"[1/3] image database of {args.count} views of {DEMO_SCENE} in {cache} (built once, then reused)")
    db_dir, reused = demo_database(cache, count=args.count, seed=args.seed, progress=progress)
    print(f"      {'reused' if reused else 'built'} {db_dir}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "demo.mcap"
    print("[2/3] relay run on the xArm6 along the optimal path: start and goal views share no feature; "
          "image features found by alignment against their source images")
    cfg = demo_task_config(k_error=args.k_error, seed=args.seed)
    res = run_relay_task(cfg, db_dir, log_path=log, progress=progress)
    m = res.metrics
    print(f"      status {m.status}: {res.message}")
    sources = ("feature sources" if cfg.relay_path == "optimal" else "relays")
    print(f"      {res.relays} relay images as {sources} ({res.handovers} changes); max tracking error "
          f"{m.max_tracking_error_px if m.max_tracking_error_px is None else round(m.max_tracking_error_px, 2)} px, "
          f"final error {m.final_error_px if m.final_error_px is None else round(m.final_error_px, 3)} px")
    if m.final_position_error_m is not None and m.straight_line_deviation is not None:
        print(f"      against the simulator's truth: camera centre within {100 * m.straight_line_deviation:.2f} % "
              f"of the straight line, final pose {1000 * m.final_position_error_m:.3f} mm off")
    print("[3/3] review figures")
    figs = write_review_plots(read_run_log(log), out / "figures")
    print(f"log:     {log}   (open in Foxglove, or `relaynav review {log}`)")
    print(f"figures: {out / 'figures'} ({len(figs)} PNG files)")
    print(f"done in {time.time() - t0:.0f} s")
    if args.json:
        print(json.dumps(res.to_dict(), indent=1))
    return 0 if m.status == "converged" else 1
