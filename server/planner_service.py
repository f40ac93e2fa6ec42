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
(``REQUEST_TOO_LARGE``), UTF-8 JSON without NaN/Infinity or numbers beyond the
float range (``MALFORMED_JSON``, ``NON_FINITE``), strict schema
(``SCHEMA_VERSION``, ``INVALID_MESSAGE``; file references that cannot name a
file — NUL, lone surrogates, components over 255 bytes — too), scenario name
(``UNKNOWN_SCENARIO``), scenario and map paths only inside the bundled data
folder or a configured ``map_folders`` entry, symlinks resolved, regular files
only, read non-blocking and size-bounded (``MAP_PATH_FORBIDDEN``,
``MAP_NOT_FOUND``; messages name the request's reference, never a server
path), scenario validity and start/goal collisions (``INVALID_SCENARIO``,
``START_GOAL_IN_COLLISION``; a malformed document the scenario parser trips on
is ``INVALID_SCENARIO`` too), ids that would only fail when published
(``INVALID_ID``), and the **cost model** (:meth:`ScenarioResolver.check_limits`,
docs/wire.md "Limits"): counts (cells, obstacles, polygon vertices, agents,
agent pairs, legs, support states) give ``LIMIT_EXCEEDED``, products (cells ×
obstacle terms, states × checks, pairs × states, states × legs) and the peak
memory estimate (:func:`estimate_memory`, ≤ ``limits.max_request_memory_bytes``
= 256 MiB by default) give ``REQUEST_TOO_COSTLY``.

**Time budget.**  ``options.timeout_s`` (else ``limits.default_timeout_s``)
counts from the query's arrival: a request still queued, or still being read,
when it runs out is ``PLAN_TIMED_OUT``; the planner gets ``PlanJob.deadline``
(the real one checks it between the blocks of the SDF build and passes the rest
to the optimiser as its budget).

**Cancellation.**  ``<p>/planners/<id>/cancel`` is a queryable: a
``tvf.cancel/1`` ``{request_id}`` sets the cancel flag of the running requests
with that id (checked between SDF blocks and optimiser iterations: they answer
``PLAN_CANCELLED``) and is remembered for a minute, so one that arrived before
it and is still queued is cancelled when it starts; the reply is a ``tvf.cancel_reply/1``
``{request_id, planner_id, cancelled}``.  :func:`server.client.plan` sends it
when it gives up (timeout, Ctrl-C).

**Caches.**  The late-joiner cache holds at most
``ServiceConfig.published_cache_bytes`` (64 MiB; the team whose newest plan is
oldest is evicted first, all its keys), the SDF memo of
:func:`server.planning.world_sdf` ``ServiceConfig.sdf_cache_bytes`` (128 MiB,
least recently used first).
"""
from __future__ import annotations

import copy
import logging
from collections import OrderedDict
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
from .compose import planner_options
from .config import ServiceConfig
from .keyexpr import Keys, is_valid_id
from .client import _callback, cancel_key
from .schema import (AgentTrajectory, CancelReply, CancelRequest, ErrorReply, PlanReply, PlanRequest, RoleAssignment,
                     TeamLegs, check_trajectory_document, dumps_json, loads_json)

__all__ = ["PlanJob", "PlannerFn", "ScenarioResolver", "RequestCost", "estimate_memory", "PlannerService",
           "straight_line_planner", "gpmp2_planner", "default_planner", "error_reply_for", "JSON", "PLANNER_DEFAULTS"]

log = logging.getLogger("tvf.serve")
JSON = "application/json"
MAX_SCENARIO_FILE_BYTES = 4 << 20  # [B] a scenario file the service reads (inline requests: max_request_bytes)
_CACHE_MAX_KEYS = 4096
_SCENARIO_CACHE = 64
_SCENARIO_CACHE_BYTES = 64 << 20  # parsed scenario files kept (a map's grid and its field dominate)


def _scenario_bytes(sc) -> int:
    g = sc.world.grid
    f = sc.world.__dict__.get("_grid_sdf_cache")
    return 4096 + (0 if g is None else int(g.data.nbytes)) + (0 if f is None else int(f.values.nbytes))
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
    """[s] the request's time budget (counted from reception; see ``deadline``)."""
    cancel: threading.Event
    """Set when the client cancels the request (``tvf.cancel/1``) or the service shuts down; a planner should
    stop and return status CANCELLED."""
    planner_id: str
    plan_id: str
    deadline: float | None = None
    """[``time.monotonic()`` s] when the budget runs out: world building, planning (and refinement) must end by
    then (``server.planning.plan_scenario(deadline=)``)."""
    max_refine_nodes: int | None = None
    """[-] refinement of a plan needing more nodes is skipped (limits.max_refine_nodes)."""
    sdf_cache_bytes: int | None = None
    """[B] the service's SDF memo bound (ServiceConfig.sdf_cache_bytes), applied by :func:`gpmp2_planner`."""
    cost: Any = None
    """:class:`RequestCost` of the request (the cost model's counts; ``cost.max_support`` is the lowered route
    ceiling to pass to the planner, None = unchanged)."""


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


MAX_PATH_BYTES = 1024
"""[B] longest scenario or map reference a request may give (UTF-8)."""
MAX_NAME_BYTES = 255
"""[B] longest path component (the usual file-system limit, NAME_MAX)."""


def _shown(ref: str) -> str:
    """A reference as messages show it: the request's own text, shortened (never a resolved server path)."""
    return repr(ref if len(ref) <= 120 else ref[:117] + "...")


def _check_ref(ref: str, field_path: str) -> None:
    """A reference that cannot name a file (NUL, lone surrogates, over-long components) is refused before any
    file-system call, as INVALID_MESSAGE naming the field."""
    if "\x00" in ref:
        raise E.InvalidMessageError("a file reference must not contain a NUL character", path=field_path)
    try:
        raw = ref.encode("utf-8")
    except UnicodeEncodeError:
        raise E.InvalidMessageError("a file reference must be valid Unicode (it has a lone surrogate)",
                                    path=field_path) from None
    if len(raw) > MAX_PATH_BYTES:
        raise E.InvalidMessageError(f"a file reference must be at most {MAX_PATH_BYTES} bytes, got {len(raw)}",
                                    path=field_path)
    if any(len(c) > MAX_NAME_BYTES for c in raw.split(b"/")):
        raise E.InvalidMessageError(f"a path component of a file reference must be at most {MAX_NAME_BYTES} bytes",
                                    path=field_path)


# Planner defaults the cost model needs without importing the planner (gtsam); tests compare them with
# planner.PlannerParams.
PLANNER_DEFAULTS = {"n_support": DEFAULT_N_SUPPORT, "max_support": 400, "check_inter": 5, "initialisation": "route",
                    "use_separation": True}


@dataclass(frozen=True)
class RequestCost:
    """What the cost model computed for one request (docs/wire.md "Limits"); ``memory_bytes`` is the estimate."""

    cells: int
    obstacle_terms: int
    agents: int
    planned: int
    pairs: int
    legs: int
    support: int
    """[states] S: support states per planned agent and leg (route initialisation: max(n_support, max_support))."""
    states: int
    checks: int
    pair_states: int
    total_states: int
    memory_bytes: int
    max_support: int | None
    """the max_support the service passes to the planner (an unset one lowered to fit), None = unchanged."""


def _int_param(params: dict, name: str, default: int, path: str) -> int:
    v = params.get(name, default)
    if v is None:
        return default
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v != int(v):
        raise E.InvalidMessageError(f"{name} must be an integer, got {v!r}"[:200], path=path)
    return int(v)


def estimate_memory(cells: int, states: int, checks: int, pair_states: int, refine_nodes: int = 0) -> int:
    """[B] the service's estimate of a request's peak memory (measured on hostile requests, BENCHMARKS.md):
    16 MiB + 8 B per field cell (the field) + the largest of the route search / distance transform (125 B per
    cell; 117-123 B measured), the optimisation (30 kB per support state, 600 B per obstacle check, 6 kB per
    pair state) and the refinement (2.5 kB per node); they run one after the other."""
    return int((16 << 20) + 8 * cells + max(125 * cells, 30_000 * states + 600 * checks + 6_000 * pair_states,
                                              2_500 * refine_nodes))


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
    def _allowed_file(self, ref: str, bases, what: str, field_path: str) -> Path:
        _check_ref(ref, field_path)
        p = Path(ref)
        cands = [p] if p.is_absolute() else [b / p for b in bases]
        forbidden = False
        for c in cands:
            try:
                r = c.resolve()
                if not _inside(r, self.roots):
                    forbidden = True
                    continue
                if r.is_file():
                    return r
            except (OSError, RuntimeError, ValueError):  # ENAMETOOLONG, ELOOP, ...: cannot name a file here
                continue
        if forbidden:  # nothing inside the allowed folders, and the reference reaches outside them
            raise E.MapPathForbiddenError(
                f"{what} {_shown(ref)} resolves outside the allowed map folders; name a bundled map/scenario, a file "
                "in one of the service's map_folders, or send the scenario inline")
        raise MapFileNotFoundError(f"{what} {_shown(ref)} not found in the bundled data or the service's map folders")

    def _sanitize_map(self, doc: dict, base_dir: Path | None) -> dict:
        world = doc.get("world")
        if not isinstance(world, dict) or "map" not in world:
            return doc
        ref = world["map"]
        if not isinstance(ref, str):
            return doc  # the scenario parser reports the type error
        fp = "inline.world.map" if base_dir is None else "world.map"
        bases = ([base_dir] if base_dir else []) + [self.bundled / "maps"] + [Path(p) for p in self.config.map_folders]
        try:
            path = self._allowed_file(ref, bases, "map", fp)
        except MapFileNotFoundError:
            if not ref.endswith((".yaml", ".yml")):
                path = self._allowed_file(ref + ".yaml", bases, "map", fp)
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
        _check_ref(ref, "scenario")
        bases = [Path(p) for p in self.config.map_folders]
        if is_valid_id(ref):  # a name: bundled first, then <folder>/<name>.yaml
            try:
                if (self.bundled / "scenarios" / f"{ref}.yaml").is_file():
                    return self.bundled / "scenarios" / f"{ref}.yaml"
                for b in bases:
                    for c in (b / f"{ref}.yaml", b / "scenarios" / f"{ref}.yaml"):
                        if c.resolve().is_file() and _inside(c.resolve(), self.roots):
                            return c.resolve()
            except (OSError, RuntimeError, ValueError):
                pass
            from maps.scenario import list_scenarios

            raise E.UnknownScenarioError(f"unknown scenario {ref!r}; bundled: {', '.join(list_scenarios())}")
        if not ref.endswith((".yaml", ".yml", ".json")):
            raise E.UnknownScenarioError(f"scenario {_shown(ref)} is neither a bundled name ([A-Za-z0-9_]+) nor a "
                                         ".yaml/.yml/.json file")
        return self._allowed_file(ref, bases or [self.bundled / "scenarios"], "scenario", "scenario")

    def _label(self, path: Path, ref: str) -> str:
        """A scenario file's name in messages: ``bundled:<name>`` or the request's reference."""
        return f"bundled:{path.stem}" if path.parent == self.bundled / "scenarios" else ref[:200]

    def _parse(self, doc, *, source: str, base_dir, **kw):
        """:func:`maps.scenario.parse_scenario`, and any exception it lets escape on a malformed document (a
        ``TypeError`` for ``"obstacles": true``, …) reported as the scenario error it is (INVALID_SCENARIO)."""
        from maps.errors import MapError, ScenarioError
        from maps.scenario import parse_scenario

        try:
            return parse_scenario(doc, source=source, base_dir=base_dir, map_dirs=self.roots, **kw)
        except (MapError, E.ServerError):
            raise
        except (TypeError, ValueError, KeyError, IndexError, AttributeError, OverflowError, ZeroDivisionError,
                RecursionError) as exc:
            log.warning("scenario parser let %s escape on a malformed document (%s)", type(exc).__name__, source,
                        exc_info=True)
            raise ScenarioError(f"malformed scenario document ({type(exc).__name__}: {str(exc)[:200]}); check the "
                                "types against docs/scenarios.md", source=source) from None

    # ---- resolve
    def resolve(self, req: PlanRequest):
        """The validated scenario of a request (limits checked)."""
        return self.resolve_with_cost(req)[0]

    def resolve_with_cost(self, req: PlanRequest, *, check=None):
        """``(scenario, RequestCost)``: the validated scenario and what the cost model computed for it.
        ``check``: run between the blocks of a map's field, built here for the collision check (it may raise to
        abort: the request's deadline, its cancel flag)."""
        import yaml

        from maps.scenario import check_scenario_collisions

        if req.inline is not None:
            doc = copy.deepcopy(req.inline)
            grid = self._inline_grid(doc, req.maps)
            name = doc.get("name") if isinstance(doc.get("name"), str) else "inline"
            if grid is None:
                doc = self._sanitize_map(doc, None)
                sc = self._parse(doc, source=f"inline:{name}"[:200], base_dir=None, check_collisions=False)
            else:  # the map's cells came with the request: no file is opened
                from dataclasses import replace

                from maps.world import World

                sc = self._parse(doc, source=f"inline:{name}"[:200], base_dir=None, check_collisions=False)
                sc = replace(sc, world=World(bounds=sc.world.bounds, primitives=sc.world.primitives, grid=grid))
            cost = self.check_limits(sc, req)  # before the collision check touches a grid's field
            sc.world.prepare(check)
            check_scenario_collisions(sc)
            return sc, cost
        else:
            from maps.mapserver import read_bounded

            path = self._scenario_file(req.scenario)
            source = self._label(path, req.scenario)
            try:
                st = path.stat()
            except OSError:
                raise MapFileNotFoundError(f"scenario {_shown(req.scenario)} cannot be read") from None
            ck = (str(path), st.st_mtime_ns, st.st_size)
            with self._lock:
                sc = self._cache.get(ck)
            if sc is not None:
                return sc, self.check_limits(sc, req)
            if st.st_size > MAX_SCENARIO_FILE_BYTES:
                raise E.LimitExceededError(f"scenario {_shown(req.scenario)} has {st.st_size} bytes (limit "
                                           f"{MAX_SCENARIO_FILE_BYTES})")
            raw = read_bounded(path, MAX_SCENARIO_FILE_BYTES, "scenario", confine=self.roots, shown=source)
            try:
                doc = yaml.load(raw.decode("utf-8"), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
            except (yaml.YAMLError, UnicodeDecodeError, ValueError, RecursionError) as exc:
                from maps.errors import ScenarioError

                raise ScenarioError(f"not valid YAML: {str(exc)[:300]}", source=source) from None
            if isinstance(doc, dict):
                doc = self._sanitize_map(doc, path.parent)
            sc = self._parse(doc, source=source, base_dir=path.parent, check_collisions=False)
            self.check_limits(sc, req)
            sc.world.prepare(check)
            check_scenario_collisions(sc)
            with self._lock:  # Scenario is frozen: safe to share between requests
                self._cache[ck] = sc
                while len(self._cache) > _SCENARIO_CACHE or sum(map(_scenario_bytes, self._cache.values())) > \
                        _SCENARIO_CACHE_BYTES:
                    self._cache.pop(next(iter(self._cache)))
        return sc, self.check_limits(sc, req)

    def check_limits(self, sc, req: PlanRequest) -> RequestCost:
        """The cost model (docs/wire.md "Limits"), before any work: counts against their limits
        (LIMIT_EXCEEDED), products and the memory estimate against theirs (REQUEST_TOO_COSTLY); ids that would
        only fail when published (INVALID_ID).  Returns the :class:`RequestCost`."""
        from maps.errors import ScenarioError

        lim = self.config.limits
        n = len(sc.agents)
        if n > lim.max_agents:
            raise E.LimitExceededError(f"{n} agents exceed limits.max_agents = {lim.max_agents}")
        for a in sc.agents:
            if not is_valid_id(a.id):
                raise E.InvalidIdError(f"agent id {a.id[:80]!r} must match [A-Za-z0-9_]+ with at most 64 characters "
                                       "(it names the agent's Zenoh keys)")
        if sc.formation is not None and len(sc.formation.name) > 256:
            raise ScenarioError("formation name must be at most 256 characters", source=sc.source[:200],
                                path="formation.name")
        # ---- the world
        prims = sc.world.primitives
        if len(prims) > lim.max_primitives:
            raise E.LimitExceededError(f"{len(prims)} obstacles exceed limits.max_primitives = {lim.max_primitives}")
        verts = sum(len(p.vertices) for p in sc.world.polygons)
        if verts > lim.max_polygon_vertices:
            raise E.LimitExceededError(f"{verts} polygon vertices exceed limits.max_polygon_vertices = "
                                       f"{lim.max_polygon_vertices}")
        cells = sc.world.sdf_cells(sc.resolution)
        if cells > lim.max_grid_cells:
            what = (f"at the map's resolution {sc.world.grid.resolution} m over the map and the bounds"
                    if sc.world.grid is not None else f"at resolution {sc.resolution} m")
            raise E.LimitExceededError(f"the map needs {cells:.4g} grid cells {what}, above limits.max_grid_cells = "
                                       f"{lim.max_grid_cells}; use a coarser resolution or smaller bounds")
        terms = sc.world.primitive_cost
        if cells * terms > lim.max_sdf_work:
            raise E.RequestTooCostlyError(
                f"the signed distance field needs {cells} cells x {terms} obstacle terms (circles + polygon edges) = "
                f"{cells * terms:.3g}, above limits.max_sdf_work = {lim.max_sdf_work:.3g}; use fewer obstacles or a "
                "coarser resolution")
        # ---- the problem
        params = planner_options(sc, req.options.planner)
        ns = _int_param(params, "n_support", DEFAULT_N_SUPPORT, "options.planner.n_support")
        if ns < 2:
            raise E.InvalidMessageError(f"n_support must be an integer >= 2, got {ns!r}", path="options.planner.n_support")
        ci = max(0, _int_param(params, "check_inter", PLANNER_DEFAULTS["check_inter"], "options.planner.check_inter"))
        route = params.get("initialisation", PLANNER_DEFAULTS["initialisation"]) == "route"
        sep = params.get("use_separation", True) is not False
        if sc.formation is not None:
            planned = len(sc.formation.offsets)
        else:
            planned = sum(1 for a in sc.agents if len(a.goals))
        planned = max(planned, 1)
        pairs = planned * (planned - 1) // 2 if sep else 0
        if pairs > lim.max_agent_pairs:
            raise E.LimitExceededError(f"{planned} planned agents make {pairs} pairs, above limits.max_agent_pairs = "
                                       f"{lim.max_agent_pairs}")
        legs = self._legs(sc)
        if legs > lim.max_legs:
            raise E.LimitExceededError(f"the plan would have {legs} legs, above limits.max_legs = {lim.max_legs}")
        ms_explicit = "max_support" in params
        ms = _int_param(params, "max_support", PLANNER_DEFAULTS["max_support"], "options.planner.max_support")
        ms_pass = None
        if route and not ms_explicit:  # lower the route's support-state ceiling to what the limits allow
            fit = min(lim.max_support_states // planned, lim.max_check_points // (planned * (ci + 1)),
                      lim.max_pair_states // pairs if pairs else ms, lim.max_total_states // (planned * legs))
            fit = max(2, fit, ns)  # never below n_support (the route only ever adds states)
            if fit < ms:
                ms = ms_pass = fit
        S = max(ns, ms) if route else ns
        states = S * planned
        checks = states * (ci + 1)
        pair_states = pairs * S
        total = states * legs
        if states > lim.max_support_states:
            raise E.LimitExceededError(f"{S} support states x {planned} planned agents = {states} exceed "
                                       f"limits.max_support_states = {lim.max_support_states}" +
                                       (" (route initialisation: max(n_support, max_support))" if route else ""))
        for value, limit, name, what in (
                (checks, lim.max_check_points, "max_check_points", f"{states} support states x (check_inter {ci} + 1)"),
                (pair_states, lim.max_pair_states, "max_pair_states", f"{pairs} agent pairs x {S} support states"),
                (total, lim.max_total_states, "max_total_states", f"{states} support states x {legs} legs")):
            if value > limit:
                raise E.RequestTooCostlyError(f"{what} = {value}, above limits.{name} = {limit}; plan fewer agents or "
                                              "support states")
        mem = estimate_memory(cells, states, checks, pair_states)
        if mem > lim.max_request_memory_bytes:
            raise E.RequestTooCostlyError(
                f"the request would need about {mem / 2**20:.0f} MiB (cells {cells}, support states {states}, checks "
                f"{checks}, pair states {pair_states}), above limits.max_request_memory_bytes = "
                f"{lim.max_request_memory_bytes / 2**20:.0f} MiB; use a coarser map or fewer support states")
        return RequestCost(cells=cells, obstacle_terms=terms, agents=n, planned=planned, pairs=pairs, legs=legs,
                           support=S, states=states, checks=checks, pair_states=pair_states, total_states=total,
                           memory_bytes=mem, max_support=ms_pass)

    @staticmethod
    def _legs(sc) -> int:
        """Upper bound of the legs :func:`server.planning.build_problem` makes (its module doc)."""
        if sc.formation is None:
            return max([len(a.goals) for a in sc.agents] + [1])
        if sc.reference is None:
            return max(len(sc.goals), 1)
        t_max = sc.section("sim").get("t_max", 100.0)
        if isinstance(t_max, bool) or not isinstance(t_max, (int, float)) or not math.isfinite(t_max):
            t_max = 100.0
        T = min(max(float(t_max), 0.0), 1e12)
        n = T / 10.0 + 2  # REFERENCE_STEP_S = 10 s
        ref = sc.reference
        if ref.get("type") == "waypoints":
            import numpy as np

            try:
                pts = np.asarray(ref.get("points"), dtype=float).reshape(-1, 2)
                speed = float(ref.get("speed"))
                if ref.get("loop"):
                    per = float(np.hypot(*np.diff(np.vstack([pts, pts[:1]]), axis=0).T).sum())
                    n += len(pts) * (T * speed / per + 1) if per > 0 and speed > 0 else math.inf
                else:
                    n += len(pts)
            except (TypeError, ValueError, OverflowError, ZeroDivisionError):
                n = math.inf
        return int(min(n, 1e15))


# --------------------------------------------------------------------------- planners
STAND_IN_RANGES = {"n_support": (2, 20_000), "total_time": (1e-2, 1e6)}
"""The real planner's ranges (``PlannerParams.RANGES``, compared by a test) of the two parameters the stand-in uses."""


def _stand_in_params(params: dict) -> tuple[int, float]:
    """(n_support, total_time) for the stand-in, checked as the real planner checks them (INVALID_HORIZON)."""
    (n_lo, n_hi), (t_lo, t_hi) = STAND_IN_RANGES["n_support"], STAND_IN_RANGES["total_time"]
    n = params.get("n_support", DEFAULT_N_SUPPORT)
    if isinstance(n, bool) or not isinstance(n, (int, float)) or not math.isfinite(n) or n != int(n) or \
            not n_lo <= n <= n_hi:
        raise E.PlannerInputError(f"n_support must be an integer in [{n_lo}, {n_hi}], got {n!r}"[:200],
                                  "INVALID_HORIZON")
    T = params.get("total_time")
    if T is None:
        T = 10.0
    if isinstance(T, bool) or not isinstance(T, (int, float)) or not math.isfinite(T) or not t_lo <= T <= t_hi:
        raise E.PlannerInputError(f"total_time must be a number of seconds in [{t_lo:g}, {t_hi:g}] or null, got "
                                  f"{T!r}"[:200], "INVALID_HORIZON")
    return int(n), float(T)


def straight_line_planner(job: PlanJob) -> dict:
    """Zero-time stand-in (tests, benchmarks, ``tvf serve --planner fake``): each agent moves on a straight line
    at constant velocity from its start to its own last goal, else to the last team goal plus its formation
    offset, else stays; ``n_support`` support states over ``total_time`` (default 10 s).  Always SUCCEEDED
    (CANCELLED when the request was cancelled before it ran); a bad ``n_support`` / ``total_time`` is
    INVALID_HORIZON as with the real planner."""
    t_start = time.perf_counter()
    n, T = _stand_in_params(job.planner_params)
    if job.cancel.is_set():
        return {"status": "CANCELLED", "trajectory": None, "iterations": 0, "solve_time_s": 0.0,
                "min_clearance_m": None, "message": "cancelled before planning"}
    sc = job.scenario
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
    from .planning import plan_scenario, set_sdf_cache_bytes  # imported lazily: pulls in gtsam

    if job.sdf_cache_bytes is not None:
        set_sdf_cache_bytes(job.sdf_cache_bytes)

    over = dict(job.request.options.planner)
    budget = over.get("time_budget_s")
    over["time_budget_s"] = job.timeout_s if not isinstance(budget, (int, float)) else min(float(budget), job.timeout_s)
    cost = job.cost
    if cost is not None and cost.max_support is not None:  # the cost model lowered the route's ceiling
        over["max_support"] = cost.max_support
    from server.compose import compose  # the request's scenario and options composed once (server.compose)

    refine = job.request.options.refine
    configs = compose(job.scenario, options=over, parts=("planner", "refine") if refine else ("planner",))
    out = plan_scenario(job.scenario, overrides=over, cancel=job.cancel, refine=refine, deadline=job.deadline,
                        max_refine_nodes=job.max_refine_nodes, configs=configs)
    r, doc = out.result, out.document
    return {"_outcome": out,  # in process only (the replanner's problem and result); never serialised
            "status": getattr(r.status, "name", str(r.status)), "trajectory": doc, "roles": dict(doc.get("roles") or {}),
            "leaders": list(doc.get("leaders") or ()), "iterations": int(r.iterations),
            "solve_time_s": float(r.solve_time_s), "min_clearance_m": r.min_clearance_m,
            "message": r.message + _refine_note(doc.get("refined"), job.request.options.refine)}


def _trackers_supervise(sc) -> bool:
    """The trackers run a supervised formation for ``sc`` (their ``auto`` formation, server.tracker.team.formation_kind):
    a formation with a set or team goals and ``topology: auto``, and neither a planner section nor obstacles the map
    lacks (:func:`server.compose.plans_leaders`)."""
    from controllers.formation_loop import wants_formation_hook

    from .compose import plans_leaders

    return sc.formation is not None and wants_formation_hook(sc) and not plans_leaders(sc)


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

    def __init__(self, session, config: ServiceConfig | None = None, *, planner: PlannerFn | None = None,
                 on_request: Callable[[dict], Any] | None = None):
        """``on_request(record)``: called once per request with its log record (:meth:`process` and the queue's
        SERVICE_BUSY / SHUTTING_DOWN answers): ``request_id``, ``plan_id``, ``source`` (``scenario:<ref>`` or
        ``inline:<name>``), ``status``, ``code``, ``name``, ``solve_ms``, ``service_ms``, ``reply_bytes``;
        ``tvf serve --log-format`` prints it."""
        self.session = session
        self.on_request = on_request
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
        self._cache: dict[str, tuple[float, bytes]] = {}  # key -> (stamp, body), per team in _teams
        self._teams: "OrderedDict[str, set]" = OrderedDict()  # team -> its cached keys, least recently published first
        self._cache_bytes = 0
        self._replanners: dict = {}  # team -> server.replan_service.TeamReplanner (config.replan)
        self._jobs: dict[int, tuple[str | None, threading.Event]] = {}  # running requests: (request_id, cancel)
        self._cancelled: "OrderedDict[str, float]" = OrderedDict()  # request_id -> time of its cancel message
        self._entities = []
        self._token = None
        self._seq = 0
        self.stats = {"received": 0, "replied": 0, "errors": 0, "busy": 0, "published": 0, "cancelled": 0,
                      "cache_evicted": 0}

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> "PlannerService":
        import zenoh

        s = self.session
        own = self.keys.planner_plan(self.id)
        self._entities.append(s.declare_queryable(self.keys.plan, _callback(self._on_shared_query)))
        self._entities.append(s.declare_queryable(own, _callback(self._on_query)))
        for key in (self.keys.all_trajectories, self.keys.all_roles, self.keys.all_legs):
            self._entities.append(s.declare_queryable(key, _callback(self._on_cache_query)))
        self._entities.append(s.declare_queryable(cancel_key(self.keys.prefix, self.id), _callback(self._on_cancel_query)))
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
        with self._lock:
            reps, self._replanners = list(self._replanners.values()), {}
        for rp in reps:
            _quiet(rp.close)
        self._cancel.set()
        with self._lock:
            for _, ev in self._jobs.values():
                ev.set()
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
            fut = self._pool.submit(self._work, qid, time.perf_counter(), time.monotonic())
        except RuntimeError:  # pool shut down between the check and the submit
            with self._lock:
                self._queued.pop(qid, None)
                self._pending -= 1
            self._finish_err(query, E.ShuttingDownError(f"planner {self.id} is shutting down"))
            return
        with self._lock:
            self._futures.add(fut)
        fut.add_done_callback(self._futures.discard)

    def _work(self, qid: int, t_recv: float, t_mono: float | None = None) -> None:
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
            out = self.process(data, t_recv=t_recv, t_mono=t_mono)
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
        body = b""
        try:
            body = error_reply_for(exc, planner_id=self.id).to_json()
            query.reply_err(body, encoding=JSON)
        except Exception as e:  # pragma: no cover
            log.warning("reply_err failed: %s", e)
        finally:
            _quiet(query.drop)
        ec = E.error_code_for(exc)
        self._log_request(request_id=None, plan_id=None, source=None, status=ec.name, code=ec.code, name=ec.name,
                          solve_s=0.0, service_s=0.0, reply_bytes=len(body))

    def _log_request(self, **rec) -> None:
        if self.on_request is None:
            return
        rec = {"planner_id": self.id, **rec}
        rec["solve_ms"] = round(1000.0 * rec.pop("solve_s"), 3)
        rec["service_ms"] = round(1000.0 * rec.pop("service_s"), 3)
        try:
            self.on_request(rec)
        except Exception as exc:  # a log sink must never fail a request
            log.warning("request log failed: %s", exc)

    # ---------------------------------------------------------------- cancellation
    CANCEL_TTL_S = 60.0
    """[s] a cancel naming a request that is not running (yet) is remembered this long (at most 1024 ids)."""

    def cancel(self, request_id: str) -> int:
        """Cancel the running requests with this id (their plans stop within one block of world building or
        one optimiser iteration: PLAN_CANCELLED) and remember it for :data:`CANCEL_TTL_S`, so a request with that
        id that arrived before the cancel and is still in the queue is cancelled when it starts (one sent again
        later is not).  Returns how many running requests were cancelled."""
        now = time.monotonic()
        with self._lock:
            self._cancelled.pop(request_id, None)
            self._cancelled[request_id] = now
            while len(self._cancelled) > 1024 or (self._cancelled and next(iter(self._cancelled.values())) <
                                                  now - self.CANCEL_TTL_S):
                self._cancelled.popitem(last=False)
            hit = [ev for rid, ev in self._jobs.values() if rid == request_id]
            for ev in hit:
                ev.set()
            self.stats["cancelled"] += len(hit)
        return len(hit)

    def _was_cancelled(self, request_id: str | None, arrived: float) -> bool:
        """Whether a cancel for ``request_id`` came after the request arrived (``arrived``: ``monotonic``) — a
        request sent again later with the same id is not affected."""
        if request_id is None:
            return False
        with self._lock:
            t = self._cancelled.get(request_id)
        return t is not None and t >= arrived and t >= time.monotonic() - self.CANCEL_TTL_S

    def _on_cancel_query(self, query) -> None:
        """``<p>/planners/<id>/cancel`` with a ``tvf.cancel/1``: answered with a ``tvf.cancel_reply/1``.  A query
        that only reaches this key through a wildcard (``<p>/**``) and carries something else is not answered
        (it is a plan request or a cache get meant for other queryables)."""
        own = cancel_key(self.keys.prefix, self.id)
        exact = str(query.key_expr) == own
        try:
            payload = query.payload
            data = b"" if payload is None else payload.to_bytes()
            try:
                req = CancelRequest.from_json(data, max_bytes=4096)
            except Exception as exc:
                if exact:
                    query.reply_err(error_reply_for(exc, planner_id=self.id).to_json(), encoding=JSON)
                return
            n = self.cancel(req.request_id)
            log.info("cancel %s: %d running request(s) stopped", req.request_id, n)
            query.reply(own, CancelReply(request_id=req.request_id, planner_id=self.id, cancelled=n).to_json(),
                        encoding=JSON)
        except Exception as exc:  # pragma: no cover
            log.warning("cancel query failed: %s", exc)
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

    def process(self, data: bytes, *, t_recv: float | None = None, t_mono: float | None = None) -> _Outcome:
        """Handle one request payload: parse, resolve, plan, build the reply and the messages to publish.
        ``t_recv`` (``perf_counter``) and ``t_mono`` (``monotonic``): when the query arrived; the request's time
        budget counts from ``t_mono``."""
        t_recv = time.perf_counter() if t_recv is None else t_recv
        t_mono = time.monotonic() if t_mono is None else t_mono
        request_id, source, ctx = None, None, {}
        try:
            try:
                doc = loads_json(data, max_bytes=self.config.limits.max_request_bytes)
                if isinstance(doc, dict) and is_valid_id(doc.get("request_id")):
                    request_id = doc["request_id"]
                if not isinstance(doc, dict):
                    raise E.MalformedJSONError(f"payload must be a JSON object, got {type(doc).__name__}")
                req = PlanRequest.from_dict(doc)
                source = (f"scenario:{req.scenario}" if req.scenario is not None else
                          f"inline:{req.inline.get('name') if isinstance(req.inline.get('name'), str) else ''}")[:200]
                out = self._plan(req, t_recv, t_mono, ctx)
            except RecursionError:  # a structure nested too deeply for some parser on the way
                raise E.MalformedJSONError("the request nests too deeply") from None
        except Exception as exc:  # every failure becomes an error reply
            result = None
            if isinstance(exc, E.PlanOutcomeError) and exc.result is not None:
                result = exc.result
            ec = E.error_code_for(exc)
            if ec.name == "INTERNAL_ERROR":
                log.exception("internal error while planning")
            err = error_reply_for(exc, request_id=request_id, planner_id=self.id, result=result)
            out = _Outcome(False, err.to_json(), error=err)
            rep = result
            self._log_request(request_id=request_id, plan_id=rep.plan_id if rep is not None else ctx.get("plan_id"),
                              source=source, status=rep.status if rep is not None else ec.name, code=ec.code,
                              name=ec.name, solve_s=rep.solve_time_s if rep is not None else 0.0,
                              service_s=time.perf_counter() - t_recv, reply_bytes=len(out.payload))
            return out
        rep = out.reply
        self._log_request(request_id=rep.request_id, plan_id=rep.plan_id, source=source, status=rep.status, code=0,
                          name="OK", solve_s=rep.solve_time_s, service_s=time.perf_counter() - t_recv,
                          reply_bytes=len(out.payload))
        return out

    def _plan(self, req: PlanRequest, t_recv: float, t_mono: float | None = None, ctx: dict | None = None) -> _Outcome:
        lim = self.config.limits
        t_mono = time.monotonic() if t_mono is None else t_mono
        timeout = req.options.timeout_s if req.options.timeout_s is not None else lim.default_timeout_s
        if timeout > lim.max_timeout_s:
            raise E.LimitExceededError(f"options.timeout_s = {timeout} exceeds limits.max_timeout_s = {lim.max_timeout_s}")
        deadline = t_mono + float(timeout)
        if self._was_cancelled(req.request_id, t_mono):
            raise E.PlanInterruptedError("CANCELLED", f"request {req.request_id} was cancelled before it started")
        if time.monotonic() > deadline:
            raise E.PlanInterruptedError("TIMED_OUT", f"the time budget of {timeout:g} s ran out while the request was "
                                                      "queued; retry, or use another planner")
        ev = threading.Event()
        key = id(ev)
        with self._lock:
            self._jobs[key] = (req.request_id, ev)
            if self._closing:
                ev.set()

        check = E.interruption_check(deadline, ev, "building the map's field")  # between its blocks
        try:
            sc, cost = self.resolver.resolve_with_cost(req, check=check)
            if time.monotonic() > deadline:
                raise E.PlanInterruptedError("TIMED_OUT", f"the time budget of {timeout:g} s ran out while reading the "
                                                          "scenario")
            team = req.team or (sc.name if is_valid_id(sc.name) else "team")
            params = dict(planner_options(sc, req.options.planner))
            plan_id = self._next_plan_id()
            if ctx is not None:
                ctx["plan_id"] = plan_id
            if self._was_cancelled(req.request_id, t_mono):  # a cancel that came in while it was resolved
                ev.set()
            job = PlanJob(request=req, scenario=sc, team=team, planner_params=params, timeout_s=float(timeout),
                          cancel=ev, planner_id=self.id, plan_id=plan_id, deadline=deadline, cost=cost,
                          max_refine_nodes=lim.max_refine_nodes, sdf_cache_bytes=self.config.sdf_cache_bytes)
            res = self.planner(job)  # PlanInterruptedError when stopped while building the world
        finally:
            with self._lock:
                self._jobs.pop(key, None)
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
        sent = {}
        if ok and req.options.publish and entries:
            refined = (traj.get("refined") or {}) if req.options.refine else {}
            for agent, e in entries.items():
                r = refined.get(agent)
                if isinstance(r, dict) and r.get("status") == "SUCCEEDED":  # the refined unicycle trajectory
                    e = AgentTrajectory.refined_entry(r, role=e.get("role"))
                msg = AgentTrajectory.from_entry(e, team=team, agent=agent, plan_id=plan_id, planner_id=self.id,
                                                 stamp=stamp, t0=req.options.t0)
                sent[agent] = msg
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
            self._remember(team, stamp, [(k, b) for k, b in publish if k.startswith(self.keys.prefix + "/")])
            with self._lock:
                self.stats["published"] += len(publish)
            if self.config.replan:
                self._track_replanning(team, plan_id, sc, res.get("_outcome"), sent, legs)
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

    def _track_replanning(self, team: str, plan_id: str, sc, outcome, sent: dict, legs=None) -> None:
        """Replace the team's replanner by one for this plan (server.replan_service), when the plan is one a
        :class:`planner.sequence_replan.SequenceReplanner` takes (every leg planar and of one group; refined
        trajectories are replanned on the GP plan they were refined from, server.refined_splice): else the team
        has none and the reason is logged.  ``legs``: the plan's published leg schedule (republished with moved
        legs)."""
        from planner.errors import PlannerError

        with self._lock:
            old = self._replanners.pop(team, None)
        if old is not None:
            old.close()
        why = None
        if outcome is None or self.session is None or outcome.sequence is None:
            why = "no planner outcome in process"
        elif len(outcome.sequence.legs) > 1 and _trackers_supervise(sc):
            why = ("a goal sequence of a supervised formation: its trackers begin each leg on their own clock (once "
                   "the team reached the goal), which the replanner's plan clock does not follow")
        if why is None:
            from .replan_service import TeamReplanner

            planned = set(outcome.result.trajectories)  # every agent planned in some leg (derived in the others)
            try:
                rp = TeamReplanner(self.session, self.keys, team=team, plan_id=plan_id, planner_id=self.id,
                                   scenario=outcome.setup.scenario, outcome=outcome,
                                   messages={a: m for a, m in sent.items() if a in planned}, legs=legs,
                                   publish=lambda items, team=team: self._publish_replan(team, items))
            except PlannerError as exc:
                why = str(exc)
            else:
                with self._lock:
                    self._replanners[team] = rp
                log.info("team %s: replanning plan %s from the trackers' scans", team, plan_id)
                return
        log.info("team %s: plan %s is not replanned (%s)", team, plan_id, why)

    def _publish_replan(self, team: str, items: list) -> None:
        for key, body in items:
            try:
                self.session.put(key, body, encoding=JSON)
            except Exception as exc:  # pragma: no cover
                log.warning("replan publish failed: %s", exc)
        self._remember(team, time.time(), items)
        with self._lock:
            self.stats["published"] += len(items)
            self.stats["replans"] = self.stats.get("replans", 0) + 1

    def replanner(self, team: str):
        """The team's :class:`server.replan_service.TeamReplanner` (None: not replanned)."""
        with self._lock:
            return self._replanners.get(team)

    def _remember(self, team: str, stamp: float, items: list) -> None:
        """Keep the newest body of each published key for late joiners, bounded by
        ``config.published_cache_bytes`` (and 4096 keys): the team whose newest plan is oldest goes first, all its
        keys at once; a plan larger than the whole budget is published but not kept."""
        budget = self.config.published_cache_bytes
        with self._lock:
            keys = self._teams.pop(team, set())
            self._teams[team] = keys  # now the most recently published team
            for key, body in items:
                old = self._cache.pop(key, None)
                if old is not None:
                    self._cache_bytes -= len(old[1]) + len(key)
                self._cache[key] = (stamp, body)
                self._cache_bytes += len(body) + len(key)
                keys.add(key)
            while self._teams and (self._cache_bytes > budget or len(self._cache) > _CACHE_MAX_KEYS):
                old_team, old_keys = self._teams.popitem(last=False)
                for k in old_keys:
                    v = self._cache.pop(k, None)
                    if v is not None:
                        self._cache_bytes -= len(v[1]) + len(k)
                self.stats["cache_evicted"] += 1
                if old_team == team:
                    log.warning("plan of team %s (%d keys) is larger than published_cache_bytes = %d: published, "
                                "not kept for late joiners", team, len(items), budget)

    @property
    def cache_bytes(self) -> int:
        """[B] bodies (and keys) the late-joiner cache holds now."""
        with self._lock:
            return self._cache_bytes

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
