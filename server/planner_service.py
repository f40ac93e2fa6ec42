"""The planner service behind ``tvf serve``: Zenoh queryables, worker pool, publishing with late-joiner cache.

Keys (prefix ``tvf/v1`` by default, :mod:`server.keyexpr`):

* queryables ``<p>/plan`` (every planner) and ``<p>/planners/<id>/plan``
  (this one): payload a ``tvf.plan_request/1``; the reply is a
  ``tvf.plan_reply/1`` or, with ``reply_err``, a ``tvf.error/1``
  ``{code, name, message}`` (unsuccessful plans carry their result);
* liveliness token ``<p>/alive/planner/<id>`` while the service runs;
* on success (``options.publish``): one ``tvf.agent_trajectory/1`` per
  planned agent on ``<p>/teams/<team>/trajectory/<agent>`` and a
  ``tvf.roles/1`` on ``<p>/teams/<team>/roles``.  The last value of each
  such key is kept: the service also answers ``get`` on those keys
  (``<p>/teams/*/trajectory/*``, ``<p>/teams/*/roles``) with the newest
  message it published, so a tracker that starts (or restarts) late gets the
  current plan (:func:`server.client.fetch_latest`).  With several planners
  a get may see one reply per planner; the newest ``stamp`` wins.

  Why a queryable and not ``zenoh.ext`` AdvancedPublisher's cache: that API
  is marked unstable in zenoh-python 1.10 and only serves
  AdvancedSubscribers; a plain queryable works with any ``get`` (CLI,
  trackers, other languages, a ROS bridge) and is three lines.

Every query is handed to a worker thread and always finished: one reply or
one ``reply_err``, then ``query.drop()`` — also when the queue is full
(``SERVICE_BUSY``), on shutdown (``SHUTTING_DOWN``) and on internal errors.

The planning function is injected: ``PlannerService(session, config,
planner=fn)`` with ``fn(job: PlanJob) -> dict`` returning ``{status,
trajectory, roles?, iterations, solve_time_s, min_clearance_m, message}``
(``trajectory`` a ``tvf.trajectory/1`` document).  :func:`straight_line_planner`
is a zero-time stand-in for tests and benchmarks; :func:`gpmp2_planner` wires
the real planner (:mod:`server.planning`).

Request checks before planning (each a ``reply_err`` with its code): size
(``REQUEST_TOO_LARGE``), UTF-8 JSON without NaN/Infinity (``MALFORMED_JSON``,
``NON_FINITE``), strict schema (``SCHEMA_VERSION``, ``INVALID_MESSAGE``),
scenario name (``UNKNOWN_SCENARIO``), scenario and map paths only inside the
bundled data folder or a configured ``map_folders`` entry, symlinks resolved
(``MAP_PATH_FORBIDDEN``, ``MAP_NOT_FOUND``), scenario validity and start/goal
collisions (``INVALID_SCENARIO``, ``START_GOAL_IN_COLLISION``), limits on
agents, grid cells and support states (``LIMIT_EXCEEDED``).
"""
from __future__ import annotations

import copy
import logging
import math
import os
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from maps.errors import MapFileNotFoundError

from . import errors as E
from .config import ServiceConfig
from .keyexpr import Keys, is_valid_id
from .client import _callback
from .schema import (AgentTrajectory, ErrorReply, PlanReply, PlanRequest, RoleAssignment, TeamLegs, check_trajectory_document,
                     dumps_json, loads_json)

__all__ = ["PlanJob", "PlannerFn", "ScenarioResolver", "PlannerService", "straight_line_planner", "gpmp2_planner",
           "default_planner", "error_reply_for", "JSON"]

log = logging.getLogger("tvf.serve")
JSON = "application/json"
MAX_SCENARIO_FILE_BYTES = 16 << 20
_CACHE_MAX_KEYS = 4096
_SCENARIO_CACHE = 64
DEFAULT_N_SUPPORT = 50


@dataclass(kw_only=True)
class PlanJob:
    """Everything a planning function gets for one request."""

    request: PlanRequest
    scenario: Any
    """:class:`maps.scenario.Scenario`, validated (collisions checked)."""
    team: str
    planner_params: dict
    """Planner parameter overrides: scenario ``parameters.planner`` merged with ``options.planner``."""
    timeout_s: float
    """[s] time budget for the solve."""
    cancel: threading.Event
    """Set when the service shuts down; a planner should stop and return status CANCELLED."""
    planner_id: str
    plan_id: str


PlannerFn = Callable[[PlanJob], dict]


# --------------------------------------------------------------------------- scenario resolution
def _inside(p: Path, roots) -> bool:
    return any(p == r or p.is_relative_to(r) for r in roots)


def _intersects(a: str, b: str) -> bool:
    """Whether two key expressions intersect (Zenoh's own rule)."""
    import zenoh

    try:
        return bool(zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b)))
    except Exception:  # pragma: no cover - an invalid key cannot have reached a queryable
        return False


class ScenarioResolver:
    """Turns a :class:`PlanRequest` into a validated scenario, with path-traversal protection and limits."""

    def __init__(self, config: ServiceConfig):
        from maps.scenario import bundled_dir

        self.config = config
        self.bundled = Path(bundled_dir()).resolve()
        self.roots = (self.bundled,) + tuple(Path(p).resolve() for p in config.map_folders)
        self._cache: dict[tuple, Any] = {}
        self._lock = threading.Lock()

    # ---- paths
    def _allowed_file(self, ref: str, bases, what: str) -> Path:
        if "\x00" in ref:
            raise E.MapPathForbiddenError(f"{what} {ref!r} contains a NUL byte")
        p = Path(ref).expanduser() if not ref.startswith("~") else Path(ref)
        cands = [p] if p.is_absolute() else [b / p for b in bases]
        forbidden = []
        for c in cands:
            r = c.resolve()
            if not _inside(r, self.roots):
                forbidden.append(str(r))
                continue
            if r.is_file():
                return r
        if forbidden:  # nothing inside the allowed folders, and the reference reaches outside them
            raise E.MapPathForbiddenError(
                f"{what} {ref!r} resolves outside the allowed map folders ({', '.join(map(str, self.roots))}); "
                "name a bundled map/scenario or add the folder to map_folders in the service config")
        raise MapFileNotFoundError(f"{what} {ref!r} not found in {', '.join(map(str, self.roots))}")

    def _sanitize_map(self, doc: dict, base_dir: Path | None) -> dict:
        world = doc.get("world")
        if not isinstance(world, dict) or "map" not in world:
            return doc
        ref = world["map"]
        if not isinstance(ref, str):
            return doc  # the scenario parser reports the type error
        bases = ([base_dir] if base_dir else []) + [self.bundled / "maps"] + [Path(p) for p in self.config.map_folders]
        try:
            path = self._allowed_file(ref, bases, "map")
        except MapFileNotFoundError:
            if not ref.endswith((".yaml", ".yml")):
                path = self._allowed_file(ref + ".yaml", bases, "map")
            else:
                raise
        doc = dict(doc)
        doc["world"] = {**world, "map": str(path)}
        return doc

    def _inline_grid(self, doc: dict, maps):
        """The occupancy grid an inline scenario's ``world.map`` names in the request's ``maps`` (server.mapdata,
        ``tvf.grid/1``), with ``world.map`` taken out of ``doc`` (and the bounds set from the grid when the
        document has none); None when the request carries no map data."""
        if not maps:
            return None
        from .mapdata import decode_grid

        world = doc.get("world") if isinstance(doc, dict) else None
        ref = world.get("map") if isinstance(world, dict) else None
        unused = sorted(k for k in maps if k != ref)
        if unused:
            raise E.InvalidMessageError(f"map data for {', '.join(map(repr, unused))}, which the inline scenario's "
                                        f"world.map ({ref!r}) does not name", path="maps")
        grid = decode_grid(maps[ref], max_cells=self.config.limits.max_grid_cells, path=f"maps.{ref}")
        w = {k: v for k, v in world.items() if k != "map"}
        w.setdefault("bounds", [float(v) for v in grid.extent])
        doc["world"] = w
        return grid

    def _scenario_file(self, ref: str) -> Path:
        bases = [Path(p) for p in self.config.map_folders]
        if is_valid_id(ref):  # a name: bundled first, then <folder>/<name>.yaml
            if (self.bundled / "scenarios" / f"{ref}.yaml").is_file():
                return self.bundled / "scenarios" / f"{ref}.yaml"
            for b in bases:
                for c in (b / f"{ref}.yaml", b / "scenarios" / f"{ref}.yaml"):
                    if c.resolve().is_file() and _inside(c.resolve(), self.roots):
                        return c.resolve()
            from maps.scenario import list_scenarios

            raise E.UnknownScenarioError(f"unknown scenario {ref!r}; bundled: {', '.join(list_scenarios())}")
        if not ref.endswith((".yaml", ".yml", ".json")):
            raise E.UnknownScenarioError(f"scenario {ref!r} is neither a bundled name ([A-Za-z0-9_]+) nor a "
                                         ".yaml/.yml/.json file")
        return self._allowed_file(ref, bases or [self.bundled / "scenarios"], "scenario")

    # ---- resolve
    def resolve(self, req: PlanRequest):
        import yaml
        from maps.scenario import parse_scenario

        if req.inline is not None:
            doc = copy.deepcopy(req.inline)
            grid = self._inline_grid(doc, req.maps)
            name = doc.get("name") if isinstance(doc.get("name"), str) else "inline"
            if grid is None:
                doc = self._sanitize_map(doc, None)
                sc = parse_scenario(doc, source=f"inline:{name}"[:200], base_dir=None, map_dirs=self.roots)
            else:  # the map's cells came with the request: no file is opened
                from dataclasses import replace

                from maps.scenario import check_scenario_collisions
                from maps.world import World

                sc = parse_scenario(doc, source=f"inline:{name}"[:200], base_dir=None, check_collisions=False, map_dirs=self.roots)
                sc = replace(sc, world=World(bounds=sc.world.bounds, primitives=sc.world.primitives, grid=grid))
                check_scenario_collisions(sc)
        else:
            path = self._scenario_file(req.scenario)
            st = path.stat()
            ck = (str(path), st.st_mtime_ns, st.st_size)
            with self._lock:
                sc = self._cache.get(ck)
            if sc is not None:
                self.check_limits(sc, req)
                return sc
            size = st.st_size
            if size > MAX_SCENARIO_FILE_BYTES:
                raise E.LimitExceededError(f"scenario file {path} has {size} bytes (limit {MAX_SCENARIO_FILE_BYTES})")
            bundled = path.parent == self.bundled / "scenarios"
            source = f"bundled:{path.stem}" if bundled else str(path)
            try:
                doc = yaml.load(path.read_text(), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
            except yaml.YAMLError as exc:
                from maps.errors import ScenarioError

                raise ScenarioError(f"not valid YAML: {exc}", source=source) from exc
            if isinstance(doc, dict):
                doc = self._sanitize_map(doc, path.parent)
            sc = parse_scenario(doc, source=source, base_dir=path.parent, map_dirs=self.roots)
            with self._lock:  # Scenario is frozen: safe to share between requests
                self._cache[ck] = sc
                while len(self._cache) > _SCENARIO_CACHE:
                    self._cache.pop(next(iter(self._cache)))
        self.check_limits(sc, req)
        return sc

    def check_limits(self, sc, req: PlanRequest) -> None:
        lim = self.config.limits
        n = len(sc.agents)
        if n > lim.max_agents:
            raise E.LimitExceededError(f"{n} agents exceed limits.max_agents = {lim.max_agents}")
        x0, y0, x1, y1 = sc.world.bounds
        cells = math.ceil((x1 - x0) / sc.resolution) * math.ceil((y1 - y0) / sc.resolution)
        if sc.world.grid is not None:
            cells = max(cells, int(sc.world.grid.shape[0]) * int(sc.world.grid.shape[1]))
        if cells > lim.max_grid_cells:
            raise E.LimitExceededError(f"the map needs {cells} grid cells at resolution {sc.resolution} m, above "
                                       f"limits.max_grid_cells = {lim.max_grid_cells}; use a coarser resolution")
        ns = req.options.planner.get("n_support", sc.section("planner").get("n_support", DEFAULT_N_SUPPORT))
        if isinstance(ns, bool) or not isinstance(ns, (int, float)) or not math.isfinite(ns) or ns < 2 or ns != int(ns):
            raise E.InvalidMessageError(f"n_support must be an integer >= 2, got {ns!r}", path="options.planner.n_support")
        total = int(ns) * n
        if total > lim.max_support_states:
            raise E.LimitExceededError(f"{int(ns)} support states x {n} agents = {total} exceed "
                                       f"limits.max_support_states = {lim.max_support_states}")


# --------------------------------------------------------------------------- planners
def straight_line_planner(job: PlanJob) -> dict:
    """Zero-time stand-in (tests, benchmarks, ``tvf serve --planner fake``): each agent moves on a straight line
    at constant velocity from its start to its own last goal, else to the last team goal plus its formation
    offset, else stays; ``n_support`` support states over ``total_time`` (default 10 s).  Always SUCCEEDED."""
    t_start = time.perf_counter()
    sc = job.scenario
    n = int(job.planner_params.get("n_support", DEFAULT_N_SUPPORT))
    T = float(job.planner_params.get("total_time") or 10.0)
    agents, roles = {}, {}
    for i, a in enumerate(sc.agents):
        p0 = [float(a.start[0]), float(a.start[1])]
        if a.goals:
            g = a.goals[-1]
        elif sc.goals:
            off = sc.formation.offsets.get(a.id, (0.0, 0.0)) if sc.formation is not None else (0.0, 0.0)
            g = (sc.goals[-1][0] + off[0], sc.goals[-1][1] + off[1])
        else:
            g = p0
        g = [float(g[0]), float(g[1])]
        ts = [T * k / (n - 1) for k in range(n)]
        v = [(g[0] - p0[0]) / T, (g[1] - p0[1]) / T]
        roles[a.id] = f"L{i + 1}"
        agents[a.id] = {"t": ts, "x": [p0[0] + v[0] * t for t in ts], "y": [p0[1] + v[1] * t for t in ts],
                        "vx": [v[0]] * n, "vy": [v[1]] * n, "role": roles[a.id]}
    doc = {"schema": "tvf.trajectory/1", "scenario": sc.name, "planner": "straight_line", "agents": agents}
    return {"status": "SUCCEEDED", "trajectory": doc, "roles": roles, "iterations": 0,
            "solve_time_s": time.perf_counter() - t_start, "min_clearance_m": None,
            "message": "straight-line stand-in planner" + ("; refine ignored (no refinement in the stand-in)"
                                                           if job.request.options.refine else "")}


def gpmp2_planner(job: PlanJob) -> dict:
    """The real planner: :func:`server.planning.plan_scenario` (leader selection, E-CARGO roles, GPMP2 with the
    formation factor) with the request's planner overrides, the time budget ``min(time_budget_s, timeout_s)``
    and the service's cancel event."""
    from .planning import plan_scenario  # imported lazily: pulls in gtsam

    over = dict(job.request.options.planner)
    budget = over.get("time_budget_s")
    over["time_budget_s"] = job.timeout_s if not isinstance(budget, (int, float)) else min(float(budget), job.timeout_s)
    out = plan_scenario(job.scenario, overrides=over, cancel=job.cancel, refine=job.request.options.refine)
    r, doc = out.result, out.document
    return {"status": getattr(r.status, "name", str(r.status)), "trajectory": doc, "roles": dict(doc.get("roles") or {}),
            "leaders": list(doc.get("leaders") or ()), "iterations": int(r.iterations),
            "solve_time_s": float(r.solve_time_s), "min_clearance_m": r.min_clearance_m,
            "message": r.message + _refine_note(doc.get("refined"), job.request.options.refine)}


def _refine_note(refined, asked: bool) -> str:
    """Reply-message suffix naming the refined agents and those whose GP trajectory is published instead."""
    if not asked:
        return ""
    refined = refined or {}
    ok = [a for a, r in refined.items() if r.get("status") == "SUCCEEDED"]
    bad = [f"{a} ({r.get('status')})" for a, r in refined.items() if r.get("status") != "SUCCEEDED"]
    note = f"; refined (published with theta, omega): {', '.join(ok) or 'none'}"
    return note + (f"; not refined, GP trajectory published: {', '.join(bad)}" if bad else "")


def default_planner(name: str = "gpmp2") -> PlannerFn:
    if name == "fake":
        return straight_line_planner
    if name == "gpmp2":
        return gpmp2_planner
    raise E.ConfigError(f"unknown planner {name!r}; use gpmp2 or fake")


def error_reply_for(exc: BaseException, *, request_id=None, planner_id=None, result=None) -> ErrorReply:
    ec = E.error_code_for(exc)
    msg = str(exc) or type(exc).__name__
    if ec.name == "INTERNAL_ERROR":
        msg = f"{type(exc).__name__}: {msg}"
    return ErrorReply(code=ec.code, name=ec.name, message=msg[:16000],
                      request_id=request_id if is_valid_id(request_id) else None,
                      planner_id=planner_id, result=result)


# --------------------------------------------------------------------------- the service
@dataclass
class _Outcome:
    ok: bool
    payload: bytes
    publish: list = field(default_factory=list)  # [(key, bytes)]
    reply: PlanReply | None = None
    error: ErrorReply | None = None


class PlannerService:
    """Planner service on an open Zenoh session (the caller owns the session).

    ``start()`` declares the queryables, the cache queryables and the
    liveliness token; ``close()`` stops accepting, cancels running plans,
    finishes every outstanding query and undeclares everything.  Usable as a
    context manager.  :meth:`process` runs one request payload without Zenoh
    (tests).
    """

    def __init__(self, session, config: ServiceConfig | None = None, *, planner: PlannerFn | None = None):
        self.session = session
        self.config = config or ServiceConfig()
        self.keys = Keys(self.config.prefix, self.config.ros2_namespace)
        self.planner = planner or default_planner()
        self.resolver = ScenarioResolver(self.config)
        self.id = self.config.id
        self._pool = ThreadPoolExecutor(max_workers=self.config.workers, thread_name_prefix=f"tvf-plan-{self.id}")
        self._lock = threading.Lock()
        self._pending = 0
        self._queued: dict[int, Any] = {}
        self._futures = set()
        self._closing = False
        self._cancel = threading.Event()
        self._cache: dict[str, tuple[float, bytes]] = {}
        self._entities = []
        self._token = None
        self._seq = 0
        self.stats = {"received": 0, "replied": 0, "errors": 0, "busy": 0, "published": 0}

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> "PlannerService":
        import zenoh

        s = self.session
        own = self.keys.planner_plan(self.id)
        self._entities.append(s.declare_queryable(self.keys.plan, _callback(self._on_shared_query)))
        self._entities.append(s.declare_queryable(own, _callback(self._on_query)))
        for key in (self.keys.all_trajectories, self.keys.all_roles, self.keys.all_legs):
            self._entities.append(s.declare_queryable(key, _callback(self._on_cache_query)))
        self._ros2_pub = None
        if self.config.ros2:
            from .ros2 import service_publisher

            self._ros2_pub = service_publisher(s, self.config)
        self._token = s.liveliness().declare_token(self.keys.alive_planner(self.id))
        log.info("planner %s serving %s and %s", self.id, self.keys.plan, self.keys.planner_plan(self.id))
        return self

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop: token and queryables undeclared, running plans cancelled, every query finished."""
        with self._lock:
            if self._closing:
                return
            self._closing = True
        if self._token is not None:
            _quiet(self._token.undeclare)
        for q in self._entities[:2]:
            _quiet(q.undeclare)
        self._cancel.set()
        self._pool.shutdown(wait=False, cancel_futures=True)
        deadline = time.monotonic() + timeout_s
        for f in list(self._futures):
            try:
                f.result(timeout=max(0.0, deadline - time.monotonic()))
            except Exception:  # cancelled or failed: the query is finished below
                pass
        with self._lock:
            left = list(self._queued.items())
            self._queued.clear()
        for _, query in left:
            self._finish_err(query, E.ShuttingDownError(f"planner {self.id} is shutting down; use another planner"))
        for q in self._entities[2:]:
            _quiet(q.undeclare)
        self._entities.clear()
        if getattr(self, "_ros2_pub", None) is not None:
            _quiet(self._ros2_pub.close)

    # ---------------------------------------------------------------- zenoh callbacks
    def _on_shared_query(self, query) -> None:
        """A query on ``<p>/plan``; one that also matches this planner's own key (``<p>/**``, ``<p>/*/…``) reaches
        the own queryable too, which answers it: one plan per query.  The shared one then just finishes."""
        if _intersects(str(query.key_expr), self.keys.planner_plan(self.id)):
            _quiet(query.drop)
            return
        self._on_query(query)

    def _on_query(self, query) -> None:
        with self._lock:
            self.stats["received"] += 1
            closing = self._closing
            busy = self._pending >= self.config.max_pending
            if not closing and not busy:
                self._pending += 1
                qid = id(query)
                self._queued[qid] = query
        if closing:
            self._finish_err(query, E.ShuttingDownError(f"planner {self.id} is shutting down; use another planner"))
            return
        if busy:
            with self._lock:
                self.stats["busy"] += 1
            self._finish_err(query, E.ServiceBusyError(
                f"planner {self.id} has {self.config.max_pending} requests pending; retry or use another planner"))
            return
        try:
            fut = self._pool.submit(self._work, qid, time.perf_counter())
        except RuntimeError:  # pool shut down between the check and the submit
            with self._lock:
                self._queued.pop(qid, None)
                self._pending -= 1
            self._finish_err(query, E.ShuttingDownError(f"planner {self.id} is shutting down"))
            return
        with self._lock:
            self._futures.add(fut)
        fut.add_done_callback(self._futures.discard)

    def _work(self, qid: int, t_recv: float) -> None:
        with self._lock:
            query = self._queued.pop(qid, None)
        if query is None:
            return  # finished by close()
        try:
            try:
                payload = query.payload
                data = b"" if payload is None else payload.to_bytes()
                reply_key = self._reply_key(query)
            except Exception as exc:  # pragma: no cover - zenoh failure reading the query
                self._finish_err(query, exc)
                return
            out = self.process(data, t_recv=t_recv)
            try:
                for key, body in out.publish:  # tvf keys carry JSON; ROS 2 bridge keys carry CDR
                    enc = JSON if key.startswith(self.keys.prefix + "/") else "application/cdr"
                    self.session.put(key, body, encoding=enc)
                if out.ok:
                    query.reply(reply_key, out.payload, encoding=JSON)
                else:
                    query.reply_err(out.payload, encoding=JSON)
            except Exception as exc:  # pragma: no cover
                log.warning("reply failed: %s", exc)
            with self._lock:
                self.stats["replied" if out.ok else "errors"] += 1
        finally:
            _quiet(query.drop)
            with self._lock:
                self._pending -= 1

    def _reply_key(self, query) -> str:
        """A concrete key of this planner that the query's key expression matches (Zenoh refuses a reply key
        outside the query's expression): the planner's own key when it matches (wildcards included), else the
        shared ``<p>/plan``."""
        k = str(query.key_expr)
        own = self.keys.planner_plan(self.id)
        return own if _intersects(k, own) else self.keys.plan

    def _finish_err(self, query, exc: BaseException) -> None:
        try:
            query.reply_err(error_reply_for(exc, planner_id=self.id).to_json(), encoding=JSON)
        except Exception as e:  # pragma: no cover
            log.warning("reply_err failed: %s", e)
        finally:
            _quiet(query.drop)

    def _on_cache_query(self, query) -> None:
        try:
            import zenoh

            want = zenoh.KeyExpr(str(query.key_expr))
            with self._lock:
                items = [(k, v) for k, v in self._cache.items() if want.intersects(zenoh.KeyExpr(k))]
            for key, (_, body) in items:
                query.reply(key, body, encoding=JSON)
        except Exception as exc:  # pragma: no cover
            log.warning("cache query failed: %s", exc)
        finally:
            _quiet(query.drop)

    # ---------------------------------------------------------------- core (no zenoh)
    def _next_plan_id(self) -> str:
        with self._lock:
            self._seq += 1
            n = self._seq
        return f"{self.id[:40]}_{n}_{uuid.uuid4().hex[:8]}"

    def process(self, data: bytes, *, t_recv: float | None = None) -> _Outcome:
        """Handle one request payload: parse, resolve, plan, build the reply and the messages to publish."""
        t_recv = time.perf_counter() if t_recv is None else t_recv
        request_id = None
        try:
            doc = loads_json(data, max_bytes=self.config.limits.max_request_bytes)
            if isinstance(doc, dict) and is_valid_id(doc.get("request_id")):
                request_id = doc["request_id"]
            if not isinstance(doc, dict):
                raise E.MalformedJSONError(f"payload must be a JSON object, got {type(doc).__name__}")
            req = PlanRequest.from_dict(doc)
            return self._plan(req, t_recv)
        except Exception as exc:  # every failure becomes an error reply
            result = None
            if isinstance(exc, E.PlanOutcomeError) and exc.result is not None:
                result = exc.result
            if E.error_code_for(exc).name == "INTERNAL_ERROR":
                log.exception("internal error while planning")
            err = error_reply_for(exc, request_id=request_id, planner_id=self.id, result=result)
            return _Outcome(False, err.to_json(), error=err)

    def _plan(self, req: PlanRequest, t_recv: float) -> _Outcome:
        lim = self.config.limits
        timeout = req.options.timeout_s if req.options.timeout_s is not None else lim.default_timeout_s
        if timeout > lim.max_timeout_s:
            raise E.LimitExceededError(f"options.timeout_s = {timeout} exceeds limits.max_timeout_s = {lim.max_timeout_s}")
        sc = self.resolver.resolve(req)
        team = req.team or (sc.name if is_valid_id(sc.name) else "team")
        params = {**sc.section("planner"), **req.options.planner}
        plan_id = self._next_plan_id()
        request_id = req.request_id or plan_id
        job = PlanJob(request=req, scenario=sc, team=team, planner_params=params, timeout_s=float(timeout),
                      cancel=self._cancel, planner_id=self.id, plan_id=plan_id)
        res = self.planner(job)
        try:
            return self._finish_plan(req, sc, job, res, t_recv)
        except E.MessageError as exc:  # the planner's output does not follow the schema: our bug, not the client's
            raise RuntimeError(f"planner returned an invalid result: {exc}") from exc

    def _finish_plan(self, req: PlanRequest, sc, job: PlanJob, res: dict, t_recv: float) -> _Outcome:
        team, plan_id, request_id = job.team, job.plan_id, req.request_id or job.plan_id
        status = res.get("status", "SUCCEEDED")
        status = getattr(status, "name", status)
        traj = res.get("trajectory")
        entries = check_trajectory_document(traj) if traj is not None else {}
        roles = dict(res.get("roles") or {a: e["role"] for a, e in entries.items() if e.get("role")})
        ok = status == "SUCCEEDED"
        publish = []
        stamp = time.time()
        if ok and req.options.publish and entries:
            refined = (traj.get("refined") or {}) if req.options.refine else {}
            for agent, e in entries.items():
                r = refined.get(agent)
                if isinstance(r, dict) and r.get("status") == "SUCCEEDED":  # the refined unicycle trajectory
                    e = AgentTrajectory.refined_entry(r, role=e.get("role"))
                msg = AgentTrajectory.from_entry(e, team=team, agent=agent, plan_id=plan_id, planner_id=self.id,
                                                 stamp=stamp, t0=req.options.t0)
                publish.append((self.keys.trajectory(team, agent), msg.to_json()))
                if getattr(self, "_ros2_pub", None) is not None:  # nav_msgs/Path (server.ros2, either mode)
                    self._ros2_pub.publish_trajectory(msg)
            leaders = list(res.get("leaders") or sorted(entries, key=lambda a: (roles.get(a, "~"), a)))
            ra = RoleAssignment(team=team, plan_id=plan_id, planner_id=self.id, stamp=stamp, roles=roles,
                                leaders=tuple(a for a in leaders if a in roles),
                                formation=sc.formation.name if sc.formation is not None else None)
            publish.append((self.keys.roles(team), ra.to_json()))
            legs = TeamLegs.from_document(traj, team=team, plan_id=plan_id, planner_id=self.id, stamp=stamp,
                                          t0=req.options.t0)
            if legs is not None:  # which agents lead in which leg (trackers switch leaders per leg)
                publish.append((self.keys.legs(team), legs.to_json()))
            with self._lock:
                for key, body in publish:
                    if key.startswith(self.keys.prefix + "/"):
                        self._cache.pop(key, None)
                        self._cache[key] = (stamp, body)
                while len(self._cache) > _CACHE_MAX_KEYS:
                    self._cache.pop(next(iter(self._cache)))
                self.stats["published"] += len(publish)
        mc = res.get("min_clearance_m")
        reply = PlanReply(request_id=request_id, planner_id=self.id, plan_id=plan_id, team=team, scenario=sc.name[:256],
                          status=status, agents=tuple(sc.ids), iterations=int(res.get("iterations", 0)),
                          solve_time_s=max(0.0, float(res.get("solve_time_s", 0.0))),
                          service_time_s=max(0.0, time.perf_counter() - t_recv),
                          min_clearance_m=None if mc is None or not math.isfinite(mc) else float(mc),
                          message=str(res.get("message", "")), published=bool(publish), roles=roles,
                          trajectory=traj if (req.options.include_trajectory or not ok) else None)
        if not ok:
            raise E.PlanOutcomeError(status, f"plan {status}: {reply.message}".rstrip(": "), result=reply)
        return _Outcome(True, reply.to_json(), publish=publish, reply=reply)

    def latest(self, key: str) -> bytes | None:
        """The cached last value published on ``key`` (None when none)."""
        with self._lock:
            v = self._cache.get(key)
        return None if v is None else v[1]


def _quiet(fn):
    try:
        fn()
    except Exception:
        pass


def pid_planner_id() -> str:
    return f"planner_{os.getpid()}"
