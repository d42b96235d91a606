"""``relaynav db info DB_DIR [--check] [--json]``: summary and integrity check of an image database;
``relaynav db calibrate DB_DIR``: estimate the camera's K from the database (planar
self-calibration) and store it for ``relaynav run --db`` and ``relaynav query``."""

from __future__ import annotations

import argparse
import sys

DESCRIPTION = """\
Inspect an image database (made by relaynav build-db): its summary and an integrity
check (db info), or the self-calibration of its camera (db calibrate)."""

EPILOG = """\
examples:
  relaynav db info DB_DIR
  relaynav db info DB_DIR --check
  relaynav db calibrate DB_DIR"""

INFO_DESCRIPTION = """\
Summary of an image database: its state (complete, or unfinished and how to resume it),
numbers of images, verified pairs and graph edges, the graph's connected components, the
cameras, the self-calibrated K with its standard deviation (after db calibrate) and the
build settings. --json prints all of it as one JSON object. With --check, also decode
and checksum every stored blob and check every image file (exit status 1 and a line per
problem on standard error if any; with --json, the problems are in the object too)."""

INFO_EPILOG = """\
examples:
  relaynav db info DB_DIR
  relaynav db info DB_DIR --check
  relaynav db info DB_DIR --json"""

CALIBRATE_DESCRIPTION = """\
Estimate the camera's intrinsics K from the database alone: planar self-calibration
from the verified collineations between views of the scene's plane, around a few
reference views, averaged. The estimate is stored in the database, where relaynav run
--db and relaynav query use it (--k-source)."""

CALIBRATE_EPILOG = """\
examples:
  relaynav db calibrate DB_DIR
  relaynav db calibrate DB_DIR --references 8 --max-hops 3 --json"""


def register(subparsers) -> None:
    p = subparsers.add_parser("db", help="inspect an image database", description=DESCRIPTION, epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="db_command", metavar="SUBCOMMAND", required=True)
    info = sub.add_parser("info", help="counts, graph components, settings", description=INFO_DESCRIPTION,
                          epilog=INFO_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    info.add_argument("db_dir", metavar="DB_DIR", help="the image database directory")
    info.add_argument("--check", action="store_true",
                      help="decode and checksum every blob, check every image file (exit 1 on a problem)")
    info.add_argument("--json", action="store_true",
                      help="print the summary as JSON: state, counts, cameras, calibrated K, settings")
    info.set_defaults(func=run_info)
    cal = sub.add_parser("calibrate", help="estimate K from the verified collineations and store it",
                         description=CALIBRATE_DESCRIPTION, epilog=CALIBRATE_EPILOG,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    cal.add_argument("db_dir", metavar="DB_DIR", help="the image database directory")
    cal.add_argument("--references", type=int, default=5,
                     help="reference views, each calibrated with its neighbourhood, then averaged (default 5)")
    cal.add_argument("--max-hops", type=int, default=2,
                     help="views within this many verified pairs of a reference are used (default 2)")
    cal.add_argument("--json", action="store_true", help="print the result as JSON")
    cal.set_defaults(func=run_calibrate)


def run_calibrate(args) -> int:
    import json

    from relaynav.database.calibrate import calibrate_database

    cal = calibrate_database(args.db_dir, n_references=args.references, max_hops=args.max_hops)
    if args.json:
        print(json.dumps(cal.to_dict(), indent=1))
        return 0
    K, s = cal.K, cal.std_px
    print(f"K estimated from {cal.n_views} views ({cal.message.split(';')[0]}), stored in {args.db_dir}:")
    print(f"  fx {K[0, 0]:.2f} +- {s[0]:.2f} px   fy {K[1, 1]:.2f} +- {s[1]:.2f} px")
    print(f"  cx {K[0, 2]:.2f} +- {s[2]:.2f} px   cy {K[1, 2]:.2f} +- {s[3]:.2f} px")
    Kn = cal.K_nominal
    print(f"  (the database's stored K: fx {Kn[0, 0]:.2f}, fy {Kn[1, 1]:.2f}, cx {Kn[0, 2]:.2f}, cy {Kn[1, 2]:.2f})")
    return 0


def run_info(args) -> int:
    import json

    from relaynav.database import check_database, database_info
    from relaynav.errors import DatabaseError

    problems = check_database(args.db_dir) if args.check else []
    for msg in problems:
        print(f"problem: {msg}", file=sys.stderr)
    if problems:
        print(f"check: {len(problems)} problem(s) in {args.db_dir}", file=sys.stderr)
        if not args.json:
            return 1
    try:
        info = database_info(args.db_dir)
    except DatabaseError:
        if not problems:
            raise
        print(json.dumps({"db_dir": str(args.db_dir), "problems": problems}, indent=1))  # too damaged to sum up
        return 1
    if args.json:
        doc = info.to_dict()
        if args.check:
            doc["problems"] = problems
        print(json.dumps(doc, indent=1))
        return 1 if problems else 0
    for line in info.lines():
        print(line)
    if args.check:
        print("check: ok (every blob decodes with its checksum, every image file present and unchanged)")
    return 0
