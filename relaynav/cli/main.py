"""``relaynav`` entry point: dispatches to one module per sub-command.

Each command module ``relaynav.cli.<name>`` exposes ``register(subparsers)``, which adds
its parser and sets ``func`` (a callable taking the parsed namespace and returning an
exit code). The library's own errors (:class:`relaynav.errors.RelaynavError`) are printed
without a traceback and give exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from relaynav import __version__
from relaynav.errors import RelaynavError

# Order is the order in `relaynav --help`.
COMMANDS = ("demo", "plan", "run", "review", "match", "build_db", "query", "db")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="relaynav",
        description="Bring an eye-in-hand camera to a goal view through relay images "
                    "(Mezouar & Chaumette, IJRR 2003).",
    )
    parser.add_argument("--version", action="version", version=f"relaynav {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"relaynav.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"relaynav.cli.{name}":
                continue  # command not part of this build yet
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        return int(args.func(args) or 0)
    except RelaynavError as exc:
        print(f"relaynav {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"relaynav {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
