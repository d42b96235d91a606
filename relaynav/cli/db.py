"""``relaynav db info DB_DIR [--check]``: summary and integrity check of an image database."""

from __future__ import annotations

import sys


def register(subparsers) -> None:
    p = subparsers.add_parser("db", help="inspect an image database")
    sub = p.add_subparsers(dest="db_command", metavar="SUBCOMMAND", required=True)
    info = sub.add_parser("info", help="counts, graph components, settings")
    info.add_argument("db_dir", metavar="DB_DIR")
    info.add_argument("--check", action="store_true",
                      help="decode and checksum every blob, check every image file (exit 1 on a problem)")
    info.set_defaults(func=run_info)


def run_info(args) -> int:
    from relaynav.database import check_database, database_info

    if args.check:
        problems = check_database(args.db_dir)
        if problems:
            for msg in problems:
                print(f"problem: {msg}", file=sys.stderr)
            print(f"check: {len(problems)} problem(s) in {args.db_dir}", file=sys.stderr)
            return 1
    for line in database_info(args.db_dir).lines():
        print(line)
    if args.check:
        print("check: ok (every blob decodes with its checksum, every image file present and unchanged)")
    return 0
