"""`tvf` command-line entry point.

Each sub-command lives in its own module under :mod:`server.commands` with
``register(subparsers)`` (adds its parser and sets ``func``).  Exit codes:
0 ok, 1 plan/run outcome not successful, 2 usage or input error, 3 transport
error.

One error path for every command: an expected failure is one line on stderr,
``tvf COMMAND: error: <what, and how to fix it>``, with its exit code —

* input errors of every package (``MapError``, ``PlannerError``,
  ``ControllerError``), :class:`server.commands._common.UsageError` (bad flag values, output paths),
  ``ConfigError`` / ``RequestError`` and file errors (missing, permission,
  is a folder, disk full, read-only) → 2;
* ``TransportError`` → 3; any other ``ServerError`` → 1;
* a closed stdout (``tvf maps list | head -1``) ends quietly with 0;
* Ctrl-C → 130; anything else is a bug: one line naming it and exit 1.

No traceback unless ``--debug`` (anywhere on the command line) or
``TVF_DEBUG=1``.  An unknown flag prints the usage of the sub-command it was
given to.  A flag's value that is a list of numbers starting with a minus
sign (``--start -50,1``) is taken as the value, not as an option.
"""
from __future__ import annotations

import argparse
import errno
import importlib
import os
import re
import sys

# preferred order in --help; every module in server/commands/ with register() is a sub-command
COMMANDS = ("plan", "sim", "serve", "track", "request", "router", "demo", "bench", "maps")
HELPERS = ("progress",)
"""Modules of server/commands/ that are shared helpers, not sub-commands (besides the ``_``-prefixed ones)."""

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_TRANSPORT = 0, 1, 2, 3

_FILE_FIX = {
    errno.ENOSPC: "free some space or write elsewhere",
    errno.EDQUOT: "free some space or write elsewhere",
    errno.EACCES: "choose a writable location",
    errno.EPERM: "choose a writable location",
    errno.EROFS: "the file system is read-only; choose another location",
    errno.EISDIR: "give a file name, not a folder",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.ENOENT: "check the path",
    errno.ENAMETOOLONG: "use a shorter path",
}


PREFLIGHT_OUTPUTS = {
    "bench": (("json", "--json", "file"), ("md", "--md", "file"), ("plot", "--plot", "dir")),
    "track": (("log", "--log", "file"),),
    "demo": (("out", "--out", "dir"),),
}
"""Output flags checked here, before the command runs, for commands that do not check them themselves
(``dest``, flag, ``"file"``/``"dir"``); a command that calls
:func:`server.commands._common.check_output_path` itself needs no entry."""


def _preflight(args) -> None:
    from server.commands._common import check_output_path

    for dest, flag, kind in PREFLIGHT_OUTPUTS.get(getattr(args, "command", ""), ()):
        value = getattr(args, dest, None)
        if value is not None:
            check_output_path(value, flag, kind=kind)


def command_modules() -> list[str]:
    """COMMANDS first (help order), then any other module in server/commands/."""
    import pkgutil

    import server.commands as pkg

    found = sorted(m.name for m in pkgutil.iter_modules(pkg.__path__)
                   if not m.name.startswith("_") and m.name not in HELPERS)
    return [c for c in COMMANDS if c in found] + [c for c in found if c not in COMMANDS]


def _tag_parsers(parser: argparse.ArgumentParser) -> None:
    """Record on every (nested) sub-parser which parser it is, so usage errors print the right usage."""
    for act in parser._actions:
        if isinstance(act, argparse._SubParsersAction):
            for p in act.choices.values():
                p.set_defaults(_parser=p)
                _tag_parsers(p)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tvf", description="Time-varying formation planning for heterogeneous robot teams.")
    parser.add_argument("--debug", action="store_true", help="show the Python traceback of an error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in command_modules():
        importlib.import_module(f"server.commands.{name}").register(sub)
    _tag_parsers(parser)
    return parser


def _input_errors() -> tuple:
    from maps.errors import MapError

    from server.commands._common import UsageError

    errs: tuple = (MapError, UsageError)
    for mod, name in (("controllers.errors", "ControllerError"), ("planner.errors", "PlannerError"),
                      ("server.errors", "ConfigError"), ("server.errors", "RequestError")):
        try:
            errs += (getattr(importlib.import_module(mod), name),)
        except (ImportError, AttributeError):  # pragma: no cover - packages are installed together
            pass
    return errs


def _message(exc: BaseException) -> str:
    """The text of an input error; a scenario error caused by a map file error shows the map's own message
    (e.g. the missing *image*, not "map file not found: <the YAML that exists>")."""
    from maps.errors import MapError, ScenarioError

    cause = exc.__cause__
    if isinstance(exc, ScenarioError) and isinstance(cause, MapError) and not isinstance(cause, ScenarioError):
        return f"{exc.source}: {exc.path}: {cause}" if exc.path else f"{exc.source}: {cause}"
    return str(exc)


def describe_error(exc: BaseException) -> tuple[str, int] | None:
    """(one-line message, exit code) for an expected failure; None for anything else (a bug)."""
    try:
        from server.errors import ServerError, TransportError
    except ImportError:  # pragma: no cover
        ServerError = TransportError = ()  # noqa: N806
    if TransportError and isinstance(exc, TransportError):
        return f"{exc}; is the router running (tvf router) and the endpoint right?", EXIT_TRANSPORT
    if isinstance(exc, _input_errors()):
        return _message(exc), EXIT_USAGE
    if ServerError and isinstance(exc, ServerError):
        return str(exc), EXIT_FAILED
    if isinstance(exc, MemoryError):
        return "out of memory; try a smaller input (fewer agents, a coarser map or a shorter run)", EXIT_USAGE
    if isinstance(exc, RecursionError):
        return "input is nested too deeply to process", EXIT_USAGE
    if isinstance(exc, OSError) and exc.errno in _FILE_FIX:
        what = exc.filename if exc.filename is not None else "a file"
        return f"cannot access {what}: {exc.strerror or exc}; {_FILE_FIX[exc.errno]}", EXIT_USAGE
    return None


def _quiet_stdout() -> None:
    """After a broken pipe: point stdout at /dev/null so the interpreter's final flush does not fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass


def _one_line_warnings(command: str) -> None:
    """Show warnings (e.g. :class:`maps.mapserver.MapWarning`) as ``tvf COMMAND: warning: ...``, once each."""
    import warnings

    seen = set()

    def show(message, category, filename, lineno, file=None, line=None):
        text = " ".join(str(message).split())
        if text in seen:
            return
        seen.add(text)
        try:
            print(f"tvf {command}: warning: {text}", file=file or sys.stderr)
        except (OSError, ValueError):
            pass

    warnings.showwarning = show


_NUMBER = r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?"
_NEGATIVE_LIST = re.compile(rf"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?(,\s*{_NUMBER})+$")
"""A comma-separated list of numbers that starts with a minus sign (``-50,1``, ``-1.5,2,-0.3``)."""


def join_negative_values(argv: list[str]) -> list[str]:
    """``--start -50,1`` → ``--start=-50,1``: argparse takes a value that starts with '-' for an option (it
    only knows plain negative numbers such as ``-1``); a comma-separated list of numbers is never one."""
    out: list[str] = []
    for a in argv:
        if out and _NEGATIVE_LIST.match(a) and out[-1].startswith("--") and "=" not in out[-1] and out[-1] != "--":
            out[-1] = f"{out[-1]}={a}"
        else:
            out.append(a)
    return out


def main(argv: list[str] | None = None) -> int:
    console = argv is None  # the process's own command line (not a call from Python code, e.g. a test)
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv or os.environ.get("TVF_DEBUG", "") not in ("", "0")
    argv = join_negative_values([a for a in argv if a != "--debug"])
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        getattr(args, "_parser", parser).error(f"unrecognized arguments: {' '.join(extra)}")
    command = getattr(args, "command", "") or ""
    args._console = console
    if not debug:
        _one_line_warnings(command)
    try:
        _preflight(args)
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"tvf {command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (| head): not an error of ours
        _quiet_stdout()
        return EXIT_OK
    except SystemExit:
        raise
    except BaseException as exc:  # noqa: BLE001 - the one place that turns exceptions into exit codes
        if debug:
            import traceback

            traceback.print_exc()
        known = describe_error(exc)
        if known is not None:
            msg, code = known
        else:
            msg = (f"internal error: {type(exc).__name__}: {exc} (a bug; run again with --debug for the traceback "
                   "and report it)")
            code = EXIT_FAILED
        try:
            print(f"tvf {command}: error: {' '.join(msg.split())}", file=sys.stderr)
        except (OSError, ValueError):
            pass
        return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
