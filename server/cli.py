"""`tvf` command-line entry point.

Each sub-command lives in its own module under :mod:`server.commands` with
``register(subparsers)`` (adds its parser and sets ``func``).  Exit codes:
0 ok, 1 plan/run outcome not successful, 2 usage or input error, 3 transport
error.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# sub-command modules, in the order they appear in --help
COMMANDS = ("maps", "demo")

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_TRANSPORT = 0, 1, 2, 3


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tvf", description="Time-varying formation planning for heterogeneous robot teams.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        importlib.import_module(f"server.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from maps.errors import MapError

    try:
        return int(args.func(args) or 0)
    except MapError as exc:  # input errors of every package are reported the same way
        print(f"tvf {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
