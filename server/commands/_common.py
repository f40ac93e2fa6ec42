"""Shared CLI bits of the Zenoh commands: endpoint flags, signal handling, lifetime."""
from __future__ import annotations

import signal
import threading


def add_endpoint_args(p, *, listen: bool = True, connect: bool = True) -> None:
    if connect:
        p.add_argument("--connect", action="append", metavar="ENDPOINT", default=None,
                       help="endpoint to connect to, tcp/127.0.0.1:PORT (repeatable; default tcp/127.0.0.1:7447)")
    if listen:
        p.add_argument("--listen", action="append", metavar="ENDPOINT", default=None,
                       help="endpoint to listen on, tcp/127.0.0.1:PORT (repeatable)")
    p.add_argument("--prefix", default=None, help="key prefix (default tvf/v1)")


def stop_event_on_signals() -> threading.Event:
    """An event set by SIGINT / SIGTERM (installed only in the main thread); ``ev.reason`` names the signal
    and ``ev.signum`` is its number (None until one arrives)."""
    ev = threading.Event()
    ev.reason = None
    ev.signum = None
    if threading.current_thread() is threading.main_thread():
        def handler(signum, _frame):
            if ev.signum is None:
                ev.signum = signum
                ev.reason = signal.Signals(signum).name
            # set from another thread: the handler runs in the main thread between two bytecodes, possibly while
            # that thread holds the event's own lock inside ev.wait(); ev.set() here then waited for it for good
            # (seen: `tvf track` hung on SIGINT in about 1 of 12 runs, its main thread in the handler's set)
            threading.Thread(target=ev.set, name="tvf-signal", daemon=True).start()

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, handler)
    return ev


def exit_with_parent() -> None:
    """When started by ``tvf demo`` (env ``TVF_EXIT_WITH_PARENT`` = its pid): ask Linux for SIGTERM when the
    parent dies (PR_SET_PDEATHSIG), so that a demo killed with SIGKILL leaves no process behind.  If the
    parent is already gone, end now.  No-op elsewhere."""
    import os

    want = os.environ.get("TVF_EXIT_WITH_PARENT")
    if not want or not want.isdigit():
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):  # not Linux: --lifetime is the safety net
        return
    if os.getppid() != int(want):
        os.kill(os.getpid(), signal.SIGTERM)


def end_process(args, rc: int) -> int:
    """Return ``rc`` from a command; run as a process of its own (the console entry point, or a child of
    ``tvf demo``) end the process at once with it, after flushing stdout / stderr.  The interpreter's own
    shutdown was seen to hang for good once Zenoh objects are finalised after their router died (main thread in a
    futex wait, SIGTERM and --lifetime without effect), and every log is written by the time a command returns.
    Called from Python code (``server.cli.main([...])``, the tests) it returns the code."""
    import os
    import sys

    if os.environ.get("TVF_EXIT_WITH_PARENT") or getattr(args, "_console", False):
        for f in (sys.stdout, sys.stderr):
            try:
                f.flush()
            except Exception:  # noqa: BLE001 - a closed pipe must not keep the process alive
                pass
        os._exit(rc)
    return rc


def close_session_bounded(session, timeout_s: float | None = None) -> bool:
    """Close a Zenoh session within ``timeout_s`` (the tracker's close timeout by default): False when it did
    not return in time (a session stuck in an exchange with a router that is gone)."""
    from server.tracker.link import CLOSE_TIMEOUT_S, bounded

    return bounded(session.close, CLOSE_TIMEOUT_S if timeout_s is None else timeout_s)


def lifetime_arg(p) -> None:
    p.add_argument("--lifetime", type=float, default=None, metavar="S",
                   help="exit by itself after S seconds (safety net for scripted runs)")


def open_until(tc, retry_s: float, stop: threading.Event):
    """Open a Zenoh session, retrying every 0.1 s for up to ``retry_s`` while the router is not up, and giving
    up at once (None) when ``stop`` is set; raises :class:`server.errors.TransportError` after ``retry_s``."""
    import time

    from server.errors import TransportError
    from server.transport import open_session

    end = time.monotonic() + max(0.0, retry_s)
    while True:
        if stop.is_set():
            return None
        try:
            return open_session(tc)
        except TransportError:
            if time.monotonic() + 0.1 >= end:
                raise
            stop.wait(0.1)


def open_session_or_exit(command: str, tc, retry_s: float, stop: threading.Event):
    """The "open the session, else exit 3" start of a Zenoh command: ``(session, None)`` when it is open;
    ``(None, 3)`` after printing ``tvf <command>: error: ...`` on stderr when the router cannot be reached within
    ``retry_s`` (:func:`open_until`); ``(None, 0)`` when ``stop`` was set while connecting."""
    import sys

    from server.errors import TransportError

    try:
        session = open_until(tc, retry_s, stop)
    except TransportError as exc:
        print(f"tvf {command}: error: {exc}", file=sys.stderr)
        return None, 3
    if session is None:  # stopped while connecting
        return None, 0
    return session, None


# --------------------------------------------------------------------------- output paths, progress, files written
# The one CLI error path (issue 14): a command checks every output path with check_output_path() *before* it starts
# working; anything that still goes wrong (disk full, a folder removed meanwhile, a broken pipe) reaches the handler
# in server.cli.main, which prints one line on stderr and returns the README's exit code (no traceback unless
# --debug).  Commands list what they wrote with report_written().

MAX_SCENARIO_BYTES = 4 * 1024 * 1024
"""[bytes] largest scenario YAML a command parses (PyYAML needs ~1 s per 2.5 MB); bigger files are refused."""

FIGURE_SUFFIXES = (".png", ".pdf", ".svg", ".svgz", ".jpg", ".jpeg", ".eps", ".ps", ".tif", ".tiff", ".webp")


class UsageError(ValueError):
    """A bad command line value (exit 2); the message names the flag and what it expects."""


class OutputPathError(UsageError):
    """An output path cannot be written (exit 2); the message names the flag, the path and the fix."""


def _make_folder(folder: Path, what: str, prefix: str) -> None:
    """``mkdir -p``; a failure is one OutputPathError line starting with ``prefix``."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputPathError(f"{prefix}: {exc.strerror or exc}; choose a writable location") from None


def check_output_path(path, what: str, *, kind: str = "file", suffixes: tuple = ()):
    """Check (and prepare) an output path before any work: returns it as a :class:`~pathlib.Path`.

    ``what`` names it in messages (e.g. ``"--out"``).  ``kind="file"``: the path must not be a folder, its
    folder is created when missing (every command does the same) and must be writable, an existing file must
    be writable; ``suffixes``: allowed file name endings (e.g. ``(".gif",)``).  ``kind="dir"``: the folder is
    created when missing and must be writable.  Raises :class:`OutputPathError`.  A device such as
    ``/dev/full`` passes; a full disk is reported when the write fails (by the handler in :mod:`server.cli`).
    """
    import os
    from pathlib import Path

    p = Path(path)
    if str(path) == "":
        raise OutputPathError(f"{what}: empty path; give a file name")
    if kind == "dir":
        if p.exists() and not p.is_dir():
            raise OutputPathError(f"{what} {p}: exists and is not a folder; give a folder name")
        _make_folder(p, what, f"{what} {p}: cannot create the folder")
        _probe(p / f".tvf-write-test-{os.getpid()}", what, p, folder=True)
        return p
    if p.is_dir() or str(path).endswith(os.sep):
        example = p / ("out" + (suffixes[0] if suffixes else ""))
        raise OutputPathError(f"{what} {p}: is a folder; give a file name, e.g. {example}")
    if suffixes and p.suffix.lower() not in suffixes:
        raise OutputPathError(f"{what} {p}: expected a file name ending in {', '.join(suffixes)}")
    parent = p.parent
    if parent.exists() and not parent.is_dir():
        raise OutputPathError(f"{what} {p}: {parent} is a file, not a folder; choose another location")
    _make_folder(parent, what, f"{what} {p}: cannot create the folder {parent}")
    if p.exists():
        try:  # append mode: changes nothing, but fails for a file we may not write
            with open(p, "ab"):
                pass
        except OSError as exc:
            raise OutputPathError(f"{what} {p}: cannot write the file: {exc.strerror or exc}; "
                                  "choose another file") from None
    else:
        _probe(p, what, p, folder=False)
    return p


def _probe(probe, what: str, shown, *, folder: bool) -> None:
    """Create and remove ``probe`` (permission bits are not enough: root, read-only mounts, /sys)."""
    import os

    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        where = "folder" if folder else f"folder {os.path.dirname(os.path.abspath(probe))}"
        raise OutputPathError(f"{what} {shown}: cannot write in the {where}: {exc.strerror or exc}; "
                              "choose a writable location") from None


def check_scenario_size(name_or_path) -> None:
    """Refuse a scenario *file* over :data:`MAX_SCENARIO_BYTES` before it is parsed (MapValueError, exit 2)."""
    import os

    from maps.errors import MapValueError

    try:
        size = os.stat(name_or_path).st_size
    except (OSError, ValueError, TypeError):
        return  # a bundled name, or missing: the loader says which
    if size > MAX_SCENARIO_BYTES:
        raise MapValueError(f"scenario {name_or_path}: file is {size / 2**20:.1f} MiB, over the "
                            f"{MAX_SCENARIO_BYTES // 2**20} MiB limit for scenario files; a scenario refers to its "
                            "map (world.map) instead of embedding it")


def load_scenario_arg(name_or_path):
    """:func:`maps.scenario.load_scenario` with the size check first and progress on stderr while the scenario
    and its map are parsed, when that takes more than a second (:class:`server.commands.progress.busy`)."""
    import os

    from maps.scenario import load_scenario

    from maps.errors import MapFileNotFoundError, MapFormatError

    from .progress import busy

    if os.path.isdir(str(name_or_path)):
        raise MapFileNotFoundError(f"scenario {name_or_path}: is a folder; give a scenario YAML file or a bundled name")
    check_scenario_size(name_or_path)
    try:
        size = os.stat(name_or_path).st_size
    except (OSError, ValueError, TypeError):
        size = None
    what = f"{name_or_path} ({size / 2**20:.1f} MiB)" if size is not None and size > 2**20 else f"{name_or_path}"
    try:
        with busy(f"parsing {what}", delay_s=0.0 if size is not None and size > 256 * 1024 else 1.0):
            return load_scenario(name_or_path)
    except RecursionError:
        raise MapFormatError(f"scenario {name_or_path}: the YAML is nested too deeply to be a scenario") from None
    except UnicodeDecodeError as exc:
        raise MapFormatError(f"scenario {name_or_path}: not a UTF-8 text file (byte {exc.start}: "
                             f"{exc.object[exc.start:exc.start + 1]!r}); is this a scenario YAML?") from None


def status(msg: str, stream=None) -> None:
    """One progress line on stderr (:func:`server.commands.progress.phase`)."""
    from .progress import phase

    phase(msg, stream)


def check_start_pose(sc, agent_id: str, start, flag: str = "--start") -> None:
    """Refuse a start pose (x, y[, yaw]) outside the scenario's map, or — for a ground robot — where its body
    overlaps an obstacle (the tracker would count a collision from its first step): ``ConfigError`` (exit 2)
    naming the pose, what is wrong and a free pose to use.  None: nothing to check."""
    import math

    import numpy as np

    from server.errors import ConfigError

    if start is None:
        return
    pose = tuple(start)
    shown = f"{flag} {','.join(f'{v:g}' for v in (pose if len(pose) != 3 or pose[2] else pose[:2]))}"
    if len(pose) not in (2, 3) or not all(math.isfinite(v) for v in pose):
        raise ConfigError(f"{shown}: expects X,Y[,YAW] finite numbers (metres, radians)")
    a = sc.agent(agent_id)
    hint = f"; give a free pose, e.g. the scenario start {a.start[0]:g},{a.start[1]:g}"
    x, y = float(pose[0]), float(pose[1])
    x0, y0, x1, y1 = sc.world.bounds
    if not bool(sc.world.in_bounds(np.array([[x, y]]))[0]):
        raise ConfigError(f"{shown}: ({x:g}, {y:g}) is outside the map of {sc.name} (x in [{x0:g}, {x1:g}] m, "
                          f"y in [{y0:g}, {y1:g}] m){hint}")
    if not a.is_ground:
        return  # a quadrotor flies over the map's obstacles
    d = float(sc.world.distance(np.array([[x, y]]))[0])
    if d < a.radius:
        where = (f"inside an obstacle ({-d:.2f} m deep)" if d < 0 else
                 f"{d:.2f} m from an obstacle, closer than its radius {a.radius:g} m")
        raise ConfigError(f"{shown}: {agent_id} at ({x:g}, {y:g}) would be {where} in the map of {sc.name}{hint}")


def report_written(paths, stream=None) -> None:
    """List the files a command wrote (one ``wrote PATH`` line each) on stderr, beside the progress lines:
    stdout keeps the command's result (its summary stays the last line there)."""
    import sys

    stream = stream or sys.stderr
    for p in paths:
        try:
            print(f"wrote {p}", file=stream)
        except (OSError, ValueError):
            pass


class writing:
    """``with writing(path, "--out"):`` — an OSError while writing becomes an :class:`OutputPathError` naming
    the flag and the path (e.g. ``/dev/full``: no space left on device)."""

    _FIX = {28: "free some space or write elsewhere", 122: "free some space or write elsewhere",
            13: "choose a writable location", 1: "choose a writable location",
            30: "the file system is read-only; choose another location"}

    def __init__(self, path, what: str):
        self.path, self.what = path, what

    def __enter__(self):
        return self.path

    def __exit__(self, typ, exc, tb):
        if exc is not None and isinstance(exc, OSError) and not isinstance(exc, BrokenPipeError):
            fix = self._FIX.get(exc.errno, "choose another location")
            raise OutputPathError(f"{self.what} {self.path}: cannot write: {exc.strerror or exc}; {fix}") from None
        return False
