"""``relaynav`` entry point: dispatches to one module per sub-command.

Each command module ``relaynav.cli.<name>`` exposes ``register(subparsers)``, which adds
its parser and sets ``func`` (a callable taking the parsed namespace and returning an
exit code). The library's own errors (:class:`relaynav.errors.RelaynavError`) are printed
without a traceback and give exit status 2.

Quiet by default: a command that succeeds prints nothing on standard error (no native
library banners, no OpenCV log lines, no Python warnings); ``--verbose`` shows them.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
import warnings

from relaynav import __version__
from relaynav.errors import RelaynavError

EPILOG = """\
examples:
  relaynav demo                      # the main job on the default scene
  relaynav plan --demo               # the planner alone, on a synthetic scene
  relaynav run --robot free --features ideal --displacement 0.05 0 0 0 0 10 --no-log
  relaynav run --help                # a command's options and examples (each has them)"""

# Order is the order in `relaynav --help`.
COMMANDS = ("demo", "plan", "run", "render", "review", "match", "build_db", "query", "db")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="relaynav",
        description="Bring an eye-in-hand camera to a goal view through relay images:\n"
                    "plan the image trajectories of the optimal camera path and track them with\n"
                    "image-based visual servoing (Mezouar & Chaumette, IJRR 2003).",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"relaynav {__version__}")
    parser.add_argument("--verbose", action="store_true",
                        help="show the libraries' messages on standard error: PyBullet's banner and "
                             "EGL lines, OpenCV's log, Python warnings (hidden by default)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"relaynav.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        with _library_messages(args.verbose):
            return int(args.func(args) or 0)
    except RelaynavError as exc:
        print(f"relaynav {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"relaynav {args.command}: interrupted", file=sys.stderr)
        return 130


@contextlib.contextmanager
def _library_messages(verbose: bool):
    """Show (verbose) or hide the libraries' own messages for the duration of a command."""
    if verbose:
        before = os.environ.get("RELAYNAV_VERBOSE")
        os.environ["RELAYNAV_VERBOSE"] = "1"  # PyBullet's native output: relaynav.sim.native_output
        try:
            yield
        finally:
            if before is None:
                os.environ.pop("RELAYNAV_VERBOSE", None)
            else:
                os.environ["RELAYNAV_VERBOSE"] = before
        return
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")  # read when cv2 is first imported
    cv2 = sys.modules.get("cv2")  # already imported when main is called in-process
    level = None
    if cv2 is not None:
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        if level is not None:
            cv2.utils.logging.setLogLevel(level)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
