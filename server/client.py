"""Plan-request client and late-joiner helpers.

``plan(request, timeout_s)`` sends a ``tvf.plan_request/1`` to one planner
(with a ``request_id`` of its own, ``req_<uuid>``, when the request has none)
and returns its :class:`~server.schema.PlanReply`, or raises:

* :class:`PlanRejected` — the planner answered with ``reply_err``
  (``code``, ``name``, ``message``; for unsuccessful plans ``result`` holds
  the full :class:`PlanReply` with its trajectories);
* :class:`PlanTimeout` — no answer before the deadline;
* :class:`NoPlannerAvailable` — no planner liveliness token was seen.

Zenoh does not load-balance, so the client picks one planner from the
liveliness set ``<p>/alive/planner/*`` (random order) and queries
``<p>/planners/<id>/plan``.  It fails over to the next planner when the
chosen one disappears (its token goes away or the query ends without a
reply), times out (per-attempt budget ``attempt_timeout_s``), or answers
``SERVICE_BUSY`` / ``SHUTTING_DOWN``; other errors are final (another
planner would say the same).  Planners that appear meanwhile are picked up.

Giving up cancels: when an attempt ends without an answer (its budget ran out,
or the whole timeout) and when the wait is interrupted (Ctrl-C in ``tvf
request``: ``KeyboardInterrupt``), the client sends :func:`cancel` for the
request to that planner, so the planner's worker is free again within one SDF
block or optimiser iteration instead of planning for nobody.

:func:`fetch_latest` and :class:`LatestFollower` give a late joiner the
newest value of the team keys (the planner serves them from its cache).
"""
from __future__ import annotations

import random
import threading
import time
from typing import Any, Callable

from .errors import BY_NAME, ServerError
from .keyexpr import DEFAULT_PREFIX, Keys
from .schema import ErrorReply, Message, PlanReply, PlanRequest, dumps_json, loads_json, parse
from .transport import DEFAULT_ENDPOINT, TransportConfig, open_session

__all__ = ["PlanClientError", "PlanRejected", "PlanTimeout", "NoPlannerAvailable", "plan", "list_planners",
           "make_request", "scenario_source", "failure_hint", "fetch_latest", "LatestFollower", "RETRY_ELSEWHERE",
           "cancel", "cancel_key"]

RETRY_ELSEWHERE = ("SERVICE_BUSY", "SHUTTING_DOWN")
JSON = "application/json"


class PlanClientError(ServerError):
    """Base of the errors :func:`plan` raises."""


class PlanRejected(PlanClientError, RuntimeError):
    """The planner replied with an error ``{code, name, message}``."""

    def __init__(self, err: ErrorReply):
        self.error = err
        self.code = err.code
        self.name = err.name
        self.message = err.message
        self.result: PlanReply | None = err.result
        self.planner_id = err.planner_id
        super().__init__(f"{err.name} ({err.code:03d}): {err.message}")


class PlanTimeout(PlanClientError, TimeoutError):
    """No reply before the deadline."""


class NoPlannerAvailable(PlanClientError, LookupError):
    """No planner service is alive (no ``alive/planner/*`` token)."""


def make_request(request, **kw) -> PlanRequest:
    """Accept a :class:`PlanRequest`, a dict (parsed strictly) or a scenario name/path (``kw`` → fields)."""
    if isinstance(request, PlanRequest):
        return request
    if isinstance(request, dict):
        d = dict(request)
        d.setdefault("schema", PlanRequest.SCHEMA)
        return PlanRequest.from_dict(d)
    if isinstance(request, str):
        return PlanRequest.from_dict({"schema": PlanRequest.SCHEMA, "scenario": request, **kw})
    raise TypeError(f"request must be a PlanRequest, dict or scenario name, got {type(request).__name__}")


def scenario_source(scenario, *, inline: bool | None = None) -> dict:
    """The scenario part of a request for a command-line SCENARIO argument.

    * a bundled scenario name -> ``{"scenario": name}``;
    * a scenario file on this machine -> ``{"inline": document}`` plus ``{"maps": {ref: tvf.grid/1}}`` when
      its ``world.map`` names a map file beside it (:func:`server.mapdata.inline_scenario`): the service never
      opens a path of the client's machine;
    * anything else (a path inside one of the service's map folders) -> ``{"scenario": ref}``.

    ``inline=True`` insists on a local file (``FileNotFoundError`` otherwise), ``inline=False`` sends the
    reference as it is.  Bad files raise the :mod:`maps.errors` exception that names them."""
    from pathlib import Path

    from .keyexpr import is_valid_id

    ref = str(scenario)
    if inline is False:
        return {"scenario": ref}
    if inline is None and is_valid_id(ref):
        from maps.scenario import list_scenarios

        if ref in list_scenarios() or not Path(ref).is_file():
            return {"scenario": ref}
    path = Path(ref).expanduser()
    if not path.is_file():
        if inline:
            from maps.errors import MapFileNotFoundError

            raise MapFileNotFoundError(f"scenario file {path} not found")
        return {"scenario": ref}
    from .mapdata import inline_scenario

    doc, maps = inline_scenario(path)
    out = {"inline": doc}
    if maps:
        out["maps"] = maps
    return out


def failure_hint(scenario, error_name: str) -> str:
    """What to run next after a rejected plan request (``error_name`` the ``tvf.error/1`` name), or ''."""
    if error_name.startswith("PLAN_"):
        return (f"`tvf plan {scenario} --plot plan.png` draws the planned trajectories and where they fail "
                f"(NO_PATH: where the free space is cut; IN_COLLISION: the colliding stretch)")
    if error_name in ("START_GOAL_IN_COLLISION", "INVALID_SCENARIO", "MAP_NOT_FOUND", "INVALID_MAP"):
        return f"`tvf maps show {scenario} --plot map.png` draws the scenario's map, starts and goals"
    if error_name == "MAP_PATH_FORBIDDEN":
        return ("send a scenario file of this machine inline (`tvf request PATH`, the default for a local file), "
                "or add its folder to the planner's map_folders")
    return ""


def cancel_key(prefix: str, planner_id: str) -> str:
    """``<prefix>/planners/<id>/cancel``: the planner's cancel queryable (``tvf.cancel/1`` → ``tvf.cancel_reply/1``)."""
    return f"{prefix}/planners/{planner_id}/cancel"


def list_planners(session, *, prefix: str = DEFAULT_PREFIX, timeout_s: float = 1.0) -> list[str]:
    """Ids of the planners whose liveliness token is currently visible."""
    keys = Keys(prefix)
    out = []
    for rep in session.liveliness().get(keys.alive_planners, timeout=timeout_s):
        if rep.ok is not None:
            pid = keys.planner_id_of(str(rep.ok.key_expr))
            if pid and pid not in out:
                out.append(pid)
    return out


class _Attempt:
    """One query to one planner; finishes on reply, on end-of-query, or when the planner's token disappears."""

    def __init__(self):
        self.done = threading.Event()
        self.wake = threading.Event()
        self.reply = None  # ("ok", bytes) | ("err", bytes)
        self.gone = False
        self.timed_out = False

    def on_reply(self, rep):
        if self.reply is None:
            ok = rep.ok
            if ok is not None:
                self.reply = ("ok", ok.payload.to_bytes())
            else:
                data = rep.err.payload.to_bytes()
                if data == b"Timeout":  # zenoh's own end-of-query marker, not a planner's answer
                    self.timed_out = True
                else:
                    self.reply = ("err", data)
        self.done.set()
        self.wake.set()

    def on_end(self):
        self.done.set()
        self.wake.set()


def plan(request, timeout_s: float = 60.0, *, session=None, planner_id: str | None = None,
         prefix: str = DEFAULT_PREFIX, connect: tuple[str, ...] = (DEFAULT_ENDPOINT,),
         attempt_timeout_s: float | None = None, discovery_timeout_s: float = 2.0,
         max_attempts: int = 6) -> PlanReply:
    """Send one plan request and return the :class:`PlanReply` (see the module docstring for errors).

    ``session``: an open Zenoh session (else a client session to ``connect`` is opened and closed).
    ``planner_id``: ask this planner only (no fail-over).  ``attempt_timeout_s``: per-planner budget
    (default: the whole remaining time with one planner alive, half of it with more).
    """
    import zenoh

    if not (timeout_s > 0):
        raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
    req = make_request(request)
    if req.request_id is None:  # an id of its own, so that a cancel names this request only
        import dataclasses
        import uuid

        req = dataclasses.replace(req, request_id=f"req_{uuid.uuid4().hex}")
    body = dumps_json(req.to_dict())
    own = session is None
    if own:
        session = open_session(TransportConfig(mode="client", connect=tuple(connect)))
    keys = Keys(prefix)
    deadline = time.monotonic() + timeout_s

    try:
        tried: list[str] = []
        last_issue = "no planner answered"
        for _ in range(max_attempts):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            if planner_id is not None:
                alive = [planner_id]
                cands = [planner_id] if not tried else []
            else:
                alive = _discover(session, keys, min(remaining, discovery_timeout_s), deadline)
                fresh = [p for p in alive if p not in tried]
                random.shuffle(fresh)
                cands = fresh or [p for p in alive if p in tried][:1]
                if not alive and not tried:
                    raise NoPlannerAvailable(f"no planner alive under {keys.alive_planners} "
                                             f"(waited {min(timeout_s, discovery_timeout_s):.1f} s); start tvf serve")
            if not cands:
                break
            pid = cands[0]
            tried.append(pid)
            remaining = deadline - time.monotonic()
            if attempt_timeout_s is not None:
                budget = min(remaining, attempt_timeout_s)
            else:
                budget = remaining if (planner_id is not None or len(alive) <= 1) else remaining / 2
            att = _Attempt()
            session.get(keys.planner_plan(pid), _callback(att.on_reply, att.on_end),
                        payload=body, encoding=JSON, timeout=max(budget, 0.001), target=zenoh.QueryTarget.ALL)
            try:
                _wait_attempt(session, keys, pid, att, budget + 0.5)
            except BaseException:  # Ctrl-C (KeyboardInterrupt) or any other way out: stop the plan on the service
                if att.reply is None:
                    cancel(session, pid, req.request_id, prefix=prefix)
                raise
            if att.reply is None and not att.gone:  # given up on this planner: free its worker
                cancel(session, pid, req.request_id, prefix=prefix)
            if att.reply is not None:
                kind, data = att.reply
                if kind == "ok":
                    return PlanReply.from_dict(loads_json(data))
                err = _error_from(data, pid)
                if err.name in RETRY_ELSEWHERE and planner_id is None:
                    last_issue = f"planner {pid} answered {err.name}"
                    time.sleep(min(0.05, max(0.0, deadline - time.monotonic())))
                    continue
                raise PlanRejected(err)
            last_issue = (f"planner {pid} disappeared" if att.gone
                          else f"planner {pid} did not answer within {budget:.1f} s")
            if planner_id is not None and not att.gone and time.monotonic() >= deadline - 1e-3:
                break
        if time.monotonic() >= deadline:
            raise PlanTimeout(f"no plan reply within {timeout_s:.1f} s ({last_issue}; tried {', '.join(tried) or '-'})")
        if planner_id is not None:
            raise NoPlannerAvailable(f"planner {planner_id} is not available ({last_issue})")
        raise NoPlannerAvailable(f"no planner could answer ({last_issue}; tried {', '.join(tried)})")
    finally:
        if own:
            _quiet(session.close)


def cancel(session, planner_id: str, request_id: str, *, prefix: str = DEFAULT_PREFIX,
           timeout_s: float = 0.5) -> int | None:
    """Ask a planner to cancel the request with ``request_id`` (``tvf.cancel/1`` on its cancel key): its world
    building or optimisation stops within one block / iteration and the request is answered PLAN_CANCELLED.
    Returns how many running requests the planner cancelled (0: none running; a request with that id still
    queued is cancelled when it starts), None when no answer came within ``timeout_s``.  Never raises."""
    from .schema import CancelReply, CancelRequest

    try:
        body = CancelRequest(request_id=request_id).to_json()
        for rep in session.get(cancel_key(prefix, planner_id), payload=body, encoding=JSON, timeout=timeout_s):
            if rep.ok is not None:
                return CancelReply.from_json(rep.ok.payload.to_bytes()).cancelled
    except Exception:  # the session closing, a planner that went away: nothing more to do
        return None
    return None


LIVENESS_POLL_S = 0.25
"""[s] while waiting for a reply, how often the chosen planner's liveliness token is re-checked (a liveliness
query, ~0.1 ms on loopback).  Polling rather than a liveliness subscriber: a per-call subscriber costs latency
spikes, and zenoh 1.10.2 can deliver a DELETE under a sibling token's key to a subscriber without history."""


def _wait_attempt(session, keys: Keys, pid: str, att: "_Attempt", wait_s: float) -> None:
    """Wait for the attempt to finish; every LIVENESS_POLL_S (or at once on a DELETE hint) check that the planner's
    token is still there and give up on the attempt when it is not (the planner died or left)."""
    end = time.monotonic() + wait_s
    while not att.done.is_set():
        left = end - time.monotonic()
        if left <= 0:
            return
        att.wake.wait(min(LIVENESS_POLL_S, left))
        att.wake.clear()
        if att.done.is_set():
            return
        if pid not in list_planners(session, prefix=keys.prefix, timeout_s=min(0.5, max(0.05, left))):
            if not att.done.is_set():
                att.gone = True
            return


def _discover(session, keys: Keys, wait_s: float, deadline: float) -> list[str]:
    """Alive planner ids; polls (bounded by ``wait_s``) until one appears."""
    end = min(deadline, time.monotonic() + max(wait_s, 0.0))
    while True:
        ids = list_planners(session, prefix=keys.prefix, timeout_s=max(0.05, min(1.0, end - time.monotonic())))
        if ids or time.monotonic() >= end:
            return ids
        time.sleep(0.05)


def _error_from(data: bytes, pid: str) -> ErrorReply:
    try:
        return ErrorReply.from_dict(loads_json(data))
    except Exception as exc:  # a non-tvf replier: report what came back
        c = BY_NAME["INTERNAL_ERROR"]
        return ErrorReply(code=c.code, name=c.name, message=f"planner {pid} sent an unreadable error ({exc}): "
                                                              f"{data[:200]!r}")


def _callback(fn, drop=None):
    """A direct zenoh callback (runs on the zenoh thread: ~2 ms less latency than the default indirect one).
    Our callbacks only parse, set fields and events, or hand work to a pool."""
    import zenoh

    try:
        return zenoh.handlers.Callback(fn, drop, indirect=False)
    except TypeError:  # pragma: no cover - older zenoh without the flag
        return zenoh.handlers.Callback(fn, drop)


def _quiet(fn):
    try:
        fn()
    except Exception:
        pass


# --------------------------------------------------------------------------- late joiners
def _stamp_of(m: Message) -> tuple:
    return (getattr(m, "stamp", 0.0), getattr(m, "generation", 0))


def fetch_latest(session, key_expr: str, *, timeout_s: float = 1.0) -> dict[str, Message]:
    """``key -> newest message`` for every key matching ``key_expr`` (e.g. ``tvf/v1/teams/T/trajectory/*``),
    asked from the planners' caches; with several planners answering, the newest ``stamp`` wins."""
    import zenoh

    out: dict[str, Message] = {}
    for rep in session.get(key_expr, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE):
        s = rep.ok
        if s is None:
            continue
        try:
            m = parse(s.payload.to_bytes())
        except Exception:
            continue
        k = str(s.key_expr)
        if k not in out or _stamp_of(m) > _stamp_of(out[k]):
            out[k] = m
    return out


class LatestFollower:
    """Follow keys with last-value semantics: subscribe, then fetch the cached values; ``callback(key, msg)``
    is called only for messages newer (``stamp``) than the last one seen on that key.  ``latest`` holds them."""

    def __init__(self, session, key_expr: str, callback: Callable[[str, Message], Any] | None = None, *,
                 fetch_timeout_s: float = 1.0):
        import zenoh

        self.latest: dict[str, Message] = {}
        self._cb = callback
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key_expr, _callback(self._on_sample))
        for k, m in fetch_latest(session, key_expr, timeout_s=fetch_timeout_s).items():
            self._offer(k, m)

    def _on_sample(self, s):
        try:
            m = parse(s.payload.to_bytes())
        except Exception:
            return
        self._offer(str(s.key_expr), m)

    def _offer(self, key: str, m: Message):
        with self._lock:
            old = self.latest.get(key)
            if old is not None and _stamp_of(m) <= _stamp_of(old):
                return
            self.latest[key] = m
        if self._cb is not None:
            self._cb(key, m)

    def wait_for(self, pred: Callable[[dict], bool], timeout_s: float) -> bool:
        """Poll ``pred(latest)`` until true or ``timeout_s`` passes (bounded)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self._lock:
                snap = dict(self.latest)
            if pred(snap):
                return True
            time.sleep(0.01)
        return False

    def close(self):
        _quiet(self._sub.undeclare)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
