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

# preferred order in --help; every module in server/commands/ with register() is a sub-command
COMMANDS = ("plan", "sim", "serve", "track", "request", "router", "demo", "bench", "maps")

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_TRANSPORT = 0, 1, 2, 3


def command_modules() -> list[str]:
    """COMMANDS first (help order), then any other module in server/commands/."""
    import pkgutil

    import server.commands as pkg

    found = sorted(m.name for m in pkgutil.iter_modules(pkg.__path__) if not m.name.startswith("_"))
    return [c for c in COMMANDS if c in found] + [c for c in found if c not in COMMANDS]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tvf", description="Time-varying formation planning for heterogeneous robot teams.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in command_modules():
        importlib.import_module(f"server.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from maps.errors import MapError

    input_errors: tuple = (MapError,)
    for mod, name in (("controllers.errors", "ControllerError"), ("planner.errors", "PlannerError")):
        try:
            input_errors += (getattr(importlib.import_module(mod), name),)
        except (ImportError, AttributeError):  # pragma: no cover - packages are installed together
            pass
    try:
        return int(args.func(args) or 0)
    except input_errors as exc:  # input errors of every package are reported the same way
        print(f"tvf {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
