"""``relaynav review``: summary, metrics and plots of a run log; repair of a truncated log."""

from __future__ import annotations

import argparse
import json

from relaynav.errors import InputError

DESCRIPTION = """\
Summarize a relaynav run log (MCAP): topics, message counts, duration, configuration,
final status, and the run metrics recomputed from the log alone. --plots draws the
figures (image trajectories, errors, velocities, the camera path). A truncated log (a
killed run) is read up to its last complete chunk; --repair rewrites it as a normal
indexed file. --export-frames writes the camera frames as image files, each with the
camera pose of its step. Every log relaynav wrote is read, the older JSON-only ones too."""

EPILOG = """\
examples:
  relaynav review runs/run-20250101-120000.mcap
  relaynav review run.mcap --json
  relaynav review run.mcap --plots figures/
  relaynav review run.mcap --export-frames frames/
  relaynav review --repair killed.mcap repaired.mcap"""


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "review",
        help="summarize a run log (MCAP), recompute its metrics, plot it, repair it",
        description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("log", nargs="?", metavar="LOG.mcap", help="run log to review")
    parser.add_argument("--json", action="store_true",
                        help="print the summary as one JSON object (with a 'metrics' key)")
    parser.add_argument("--plots", metavar="DIR",
                        help="write PNG figures (layout of the paper's figures 6-9, 19-21)")
    parser.add_argument("--export-frames", metavar="DIR",
                        help="write the camera frames as DIR/frame-NNNNNN.jpg (as logged), each with its "
                             "pose in frame-NNNNNN.jpg.pose.json, and an index DIR/frames.csv")
    parser.add_argument("--repair", nargs=2, metavar=("IN", "OUT"),
                        help="rewrite the recoverable records of IN into a normal indexed "
                             "MCAP file OUT (then review OUT unless LOG is given)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from relaynav.logs.plots import write_review_plots
    from relaynav.logs.reader import repair_log
    from relaynav.logs.review import format_review, review_log, review_to_dict

    if args.log is None and args.repair is None:
        raise InputError("give a log to review (LOG.mcap) or --repair IN OUT")
    repaired = None
    if args.repair is not None:
        repaired = repair_log(*args.repair)
        if not args.json:
            print(repaired.message)
    target = args.log if args.log is not None else (repaired.out_path if repaired else None)
    review = review_log(target)
    plots = []
    if args.plots:
        plots = write_review_plots(review.log, args.plots)
    exported = None
    if args.export_frames:
        from relaynav.logs.export import export_frames

        exported = export_frames(target, args.export_frames)
    if args.json:
        doc = review_to_dict(review)
        if plots:
            doc["plots"] = [str(p) for p in plots]
        if exported is not None:
            doc["exported_frames"] = {"dir": str(exported.out_dir), "count": len(exported.frames),
                                      "index": str(exported.index_csv)}
        if repaired is not None:
            doc["repair"] = {"out_path": str(repaired.out_path), "messages": repaired.messages,
                             "was_complete": repaired.was_complete,
                             "message": repaired.message}
        print(json.dumps(doc, indent=2, default=str))
    else:
        print(format_review(review))
        for p in plots:
            print(f"  plot        {p}")
        if exported is not None:
            print(f"  frames      {exported.message}")
    return 0
