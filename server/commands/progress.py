"""Progress of long CLI work (issue 14): a tqdm bar on a terminal, plain lines otherwise — always on stderr.

Every command that can take more than about two seconds reports through this module (parsing a big scenario,
planning, simulating, rendering figures and animations, bench suites), so the output looks the same everywhere:

* on a terminal (``stream.isatty()``): one `tqdm <https://tqdm.github.io>`_ bar per task, redrawn in place;
* otherwise (a pipe, a log file, CI): plain lines ``  LABEL …`` at the start, ``  LABEL: 40% (1.2 s)`` at each
  10 % step (or every :data:`PLAIN_INTERVAL_S` seconds for work of unknown length) and ``  LABEL: done in 3.2 s``.

``TVF_PROGRESS=bar|plain|off`` overrides the terminal detection (``off``: no progress output at all).  stdout is
never touched: it keeps the command's result.

API: :func:`task` (a context manager with ``update_to`` / ``advance`` / ``note``); :class:`busy` (work with no
fraction to show: shown only when it lasts more than ``delay_s``, with the elapsed time and the latest note);
:class:`fraction_callback` (``f(fraction)``, e.g. for :meth:`controllers.simulate.Simulation.run`,
:func:`controllers.plots.animate`); :func:`suite_progress` (``f(label, fraction)``, the bench suites' hook) and
:func:`phase` (one line).
"""
from __future__ import annotations

import math
import os
import sys
import time

PLAIN_INTERVAL_S = 2.0
"""[s] in plain mode, the least time between two lines of a task of unknown length."""

PLAIN_STEP = 0.1
"""[-] in plain mode, a line each time a task with a known total passes another tenth of it …"""

PLAIN_MIN_GAP_S = 1.0
"""[s] … but not sooner than this after the task's previous line (quick work: only the start and done lines)."""

MODES = ("bar", "plain", "off")


def mode(stream=None) -> str:
    """``bar`` on a terminal, ``plain`` otherwise; ``TVF_PROGRESS`` (bar / plain / off) overrides."""
    want = os.environ.get("TVF_PROGRESS", "").strip().lower()
    if want in MODES:
        return want
    stream = stream if stream is not None else sys.stderr
    try:
        return "bar" if stream.isatty() else "plain"
    except (AttributeError, ValueError, OSError):
        return "plain"


def _write(stream, text: str) -> None:
    try:
        stream.write(text)
        stream.flush()
    except (OSError, ValueError, AttributeError):  # a closed, broken or missing stderr never breaks the work
        pass


def phase(msg: str, stream=None) -> None:
    """One line ``  msg`` on stderr saying what the command is busy with (terminal or not; not with ``off``)."""
    stream = stream if stream is not None else sys.stderr
    if mode(stream) != "off":
        _write(stream, f"  {msg}\n")


class Task:
    """One piece of long work.  ``total`` in ``unit`` (None: unknown length, a counter).  Use as a context
    manager, or call :meth:`close`."""

    def __init__(self, label: str, total: float | None = None, *, unit: str = "it", stream=None,
                 mode_: str | None = None, plain_step: float | None = PLAIN_STEP, t0: float | None = None):
        self.label, self.total, self.unit, self.plain_step = label, total, unit, plain_step
        self.stream = stream if stream is not None else sys.stderr
        self.mode = mode_ or mode(self.stream)
        self.n = 0.0
        self.t0 = time.perf_counter() if t0 is None else t0
        self._note = ""
        self._closed = False
        self._bar = None
        self._step = 0
        self._last_line = self.t0
        if self.mode == "bar":
            from tqdm import tqdm

            fmt = None
            if total is not None and unit == "%":  # a fraction: no n/total, just the bar
                fmt = "{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}{postfix}"
            elif total is None and unit == "s":  # busy: only the time spent
                fmt = "{desc} … {elapsed}{postfix}"
            self._bar = tqdm(total=total, desc=label, unit=unit, file=self.stream, leave=True,
                             dynamic_ncols=True, mininterval=0.2, bar_format=fmt)
            if t0 is not None:  # tqdm counts from its creation; a busy() task started earlier
                self._bar.start_t = self._bar.last_print_t = self._bar._time() - (time.perf_counter() - t0)
        elif self.mode == "plain":
            _write(self.stream, f"  {label} …\n")

    # ------------------------------------------------------------------ updates
    def note(self, text: str) -> None:
        """A short status beside the bar (e.g. ``leg 2/3, error 12.5``); in plain mode shown on the next line."""
        self._note = str(text)
        if self._bar is not None:
            self._bar.set_postfix_str(self._note, refresh=False)

    def advance(self, k: float = 1, note: str | None = None) -> None:
        self.update_to(self.n + k, note)

    def update_to(self, n: float, note: str | None = None) -> None:
        """Set the amount done (clipped to ``[0, total]``)."""
        if self._closed:
            return
        if note is not None:
            self.note(note)
        n = float(n)
        if not math.isfinite(n):
            return
        if self.total is not None:
            n = min(max(n, 0.0), float(self.total))
        if self._bar is not None:
            if n != self.n:
                d = n - self.n
                self._bar.update(int(d) if d.is_integer() and self.unit != "%" else d)
        elif self.mode == "plain":
            self._plain(n)
        self.n = n

    def _plain(self, n: float) -> None:
        now = time.perf_counter()
        extra = f", {self._note}" if self._note else ""
        if self.total:
            if self.plain_step is None:
                return
            step = int(n / self.total / self.plain_step + 1e-9)
            if step > self._step and n < self.total and now - self._last_line >= PLAIN_MIN_GAP_S:
                self._step, self._last_line = step, now
                _write(self.stream, f"  {self.label}: {100 * step * self.plain_step:.0f}% "
                                    f"({now - self.t0:.1f} s{extra})\n")
        elif now - self._last_line >= PLAIN_INTERVAL_S:
            self._last_line = now
            _write(self.stream, f"  {self.label}: {self._count(n)} ({now - self.t0:.1f} s{extra})\n")

    def refresh(self) -> None:
        """Redraw the bar (its elapsed time) without progress; for work with no progress hook."""
        if self._bar is not None and not self._closed:
            try:
                self._bar.refresh()
            except (OSError, ValueError):
                pass

    def _count(self, n: float) -> str:
        return f"{n:g} {self.unit}" if self.unit != "%" else f"{100 * n / (self.total or 1):.0f}%"

    def close(self, note: str | None = None) -> None:
        """End the task (idempotent): the bar stays as the last state, plain mode prints ``done in X s``."""
        if self._closed:
            return
        self._closed = True
        if note is not None:
            self.note(note)
        if self._bar is not None:
            try:
                self._bar.close()
            except (OSError, ValueError):
                pass
        elif self.mode == "plain":
            extra = f", {self._note}" if self._note else ""
            count = f"{self._count(self.n)}, " if self.total is None and self.n else ""
            _write(self.stream, f"  {self.label}: done in {time.perf_counter() - self.t0:.1f} s ({count}"
                                f"{extra.lstrip(', ')})\n".replace(" ()", ""))

    def __enter__(self) -> Task:
        return self

    def __exit__(self, typ, exc, tb) -> bool:
        if exc is None:
            self.close()
        else:  # leave the bar where it stopped, no "done" line
            self._closed = True
            if self._bar is not None:
                try:
                    self._bar.close()
                except (OSError, ValueError):
                    pass
        return False


def task(label: str, total: float | None = None, *, unit: str = "it", stream=None,
         plain_step: float | None = PLAIN_STEP) -> Task:
    """A :class:`Task`: ``with task("simulating x", 1.0, unit="%") as t: t.update_to(0.5)``; ``plain_step``
    None: in plain mode only the start and the done line."""
    return Task(label, total, unit=unit, stream=stream, plain_step=plain_step)


class busy:
    """``with busy("parsing big.yaml") as b:`` — work without a fraction to show (YAML parsing, planning to an
    unknown number of iterations, a CasADi solve, one figure).  Shows nothing when the work ends within
    ``delay_s``; after that, on a terminal a line with the elapsed time and the latest ``b.note(text)`` redrawn
    every 0.5 s, otherwise a start line, a line with the note every :data:`PLAIN_INTERVAL_S` seconds while it
    changes, and a ``done in X s`` line."""

    def __init__(self, label: str, *, delay_s: float = 1.0, stream=None):
        import threading

        self.label, self.delay_s, self.stream = label, delay_s, stream
        self._done = threading.Event()
        self._lock = threading.Lock()
        self._task = None
        self._thread = None
        self._t0 = time.perf_counter()
        self._text = ""
        self._shown = ""

    def note(self, text: str) -> None:
        """The latest status (e.g. ``leg 2/3, iteration 14, error 3.2``); cheap, call it as often as you like."""
        self._text = str(text)

    def _new_task(self) -> Task:
        t = Task(self.label, None, unit="s", stream=self.stream, plain_step=None, t0=self._t0)
        self._shown = self._text
        if self._text:
            t.note(self._text)
        return t

    def _watch(self) -> None:
        if self.delay_s > 0 and self._done.wait(self.delay_s):
            return
        with self._lock:
            if self._done.is_set():
                return
            if self._task is None:
                self._task = self._new_task()
        last = time.perf_counter()
        while not self._done.wait(0.5):
            with self._lock:
                t = self._task
                if t is None:
                    return
                if t.mode == "bar":
                    if self._text != self._shown:
                        self._shown = self._text
                        t.note(self._text)
                    t.refresh()
                elif time.perf_counter() - last >= PLAIN_INTERVAL_S and self._text != self._shown:
                    last = time.perf_counter()
                    self._shown = self._text
                    _write(t.stream, f"  {self.label}: {last - self._t0:.1f} s, {self._text}\n")

    def __enter__(self) -> busy:
        import threading

        if mode(self.stream if self.stream is not None else sys.stderr) == "off":
            return self
        self._t0 = time.perf_counter()
        if self.delay_s <= 0:
            self._task = self._new_task()
        self._thread = threading.Thread(target=self._watch, name="tvf-progress", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, typ, exc, tb) -> bool:
        with self._lock:
            self._done.set()
            t, self._task = self._task, None
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if t is not None:
            if exc is None:
                t.close(self._text if self._text != self._shown or t.mode == "bar" else None)
            else:
                t.__exit__(typ, exc, tb)
        return False


class fraction_callback:
    """``f(fraction)`` drawing one task over ``[0, 1]``; ``close()`` (or a fraction of 1) ends it.

    For hooks that report a fraction of the work done (``Simulation.run(progress=...)``,
    ``plots.animate(progress=...)``, ``plots.plot_all(progress=...)``)."""

    def __init__(self, label: str, *, stream=None):
        self.task = Task(label, 1.0, unit="%", stream=stream)

    def __call__(self, fraction: float) -> None:
        self.task.update_to(fraction)
        if fraction >= 1.0:
            self.task.close()

    def close(self) -> None:
        self.task.close()

    def fail(self) -> None:
        """End without a ``done`` line (the work raised)."""
        self.task.__exit__(RuntimeError, RuntimeError(), None)

    def __enter__(self) -> fraction_callback:
        return self

    def __exit__(self, typ, exc, tb) -> bool:
        if exc is None:
            self.close()
        else:
            self.fail()
        return False


class suite_callback:
    """``f(label, fraction)`` — the bench suites' hook (server/experiments): ``label`` names the case being run,
    ``fraction`` is the whole suite's.  One bar over the suite on a terminal (the label beside it); otherwise a
    line ``  SUITE: 35% LABEL (12.3 s)`` when the case changes (at most one per :data:`PLAIN_INTERVAL_S`) and a
    ``done`` line at a fraction of 1 or :meth:`close`."""

    def __init__(self, suite: str, *, stream=None):
        self.suite = suite
        self.task = Task(suite, 1.0, unit="%", stream=stream, plain_step=None)
        self._label = None
        self._last = -math.inf

    def __call__(self, label: str, fraction: float) -> None:
        t = self.task
        if t._closed:
            return
        try:
            fraction = float(fraction)
        except (TypeError, ValueError):
            return
        if label != self._label:
            self._label = label
            t.note(str(label))
            now = time.perf_counter()
            if t.mode == "plain" and now - self._last >= PLAIN_INTERVAL_S and fraction < 1.0:
                self._last = now
                _write(t.stream, f"  {self.suite}: {100 * max(fraction, 0.0):.0f}% {label} ({now - t.t0:.1f} s)\n")
        t.update_to(fraction)
        if fraction >= 1.0:
            self.close()

    def close(self) -> None:
        self.task.note("")
        self.task.close()


def suite_progress(progress, suite: str, *, stream=None):
    """The hook a bench suite reports through: the caller's ``progress(label, fraction)`` when given, else a
    :class:`suite_callback` (``tvf bench`` passes a hook only on a terminal; plain lines otherwise).  A suite
    calls it with ``fraction`` 1.0 at its end."""
    if progress is not None:
        return progress
    return suite_callback(suite, stream=stream)
