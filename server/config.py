"""Planner service configuration (``tvf serve --config FILE``), YAML or JSON.

Example (every key optional; unknown keys are errors)::

    prefix: tvf/v1                 # key prefix
    id: planner_a                  # planner id ([A-Za-z0-9_]+); default planner_<pid>
    transport:
      mode: client                 # client (via a router) | peer (listens itself) | router
      listen: []                   # e.g. [tcp/127.0.0.1:7450]
      connect: [tcp/127.0.0.1:7447]
      allow_remote: false          # true only for production endpoints that are not loopback
      zenoh_config_file: null      # optional Zenoh JSON5 file loaded first (scouting is still forced off)
    limits:                        # the cost model (docs/wire.md "Limits"): checked before any work
      max_request_bytes: 1048576
      max_grid_cells: 1800000
      max_primitives: 1000
      max_polygon_vertices: 10000
      max_sdf_work: 1000000000
      max_agents: 32
      max_agent_pairs: 496
      max_legs: 100
      max_support_states: 4000
      max_check_points: 100000
      max_pair_states: 25000
      max_total_states: 64000
      max_refine_nodes: 40000
      max_request_memory_bytes: 268435456
      max_timeout_s: 120
      default_timeout_s: 30
    workers: 2                     # planning threads
    max_pending: 64                # queued + running requests before SERVICE_BUSY
    sdf_cache_bytes: 134217728     # signed distance fields kept for equal worlds (least recently used out first)
    published_cache_bytes: 67108864  # last published messages served to late joiners (oldest team out first)
    map_folders: [/srv/tvf/maps]   # folders whose scenario / map files requests may name
    ros2: false                    # also publish nav_msgs/Path on <agent>/plan (server.ros2)
    ros2_namespace: ""

Relative ``map_folders`` and ``zenoh_config_file`` entries are resolved
against the config file's folder.  The bundled ``maps/data`` folder is
always allowed.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from .errors import ConfigError
from .keyexpr import DEFAULT_PREFIX, validate_id, validate_prefix
from .transport import TransportConfig

__all__ = ["Limits", "ServiceConfig", "load_config", "config_from_dict"]


@dataclass(frozen=True, kw_only=True)
class Limits:
    """Request limits, the service's cost model (docs/wire.md): a request above a count gets ``LIMIT_EXCEEDED``
    (``REQUEST_TOO_LARGE`` for the payload), above a product or the memory estimate ``REQUEST_TOO_COSTLY`` —
    checked after parsing, before any world is built or anything is planned.

    Terms: *cells* = samples of the signed distance field (the bounds' lattice at the scenario's resolution, or
    for a map the grid's own lattice over grid and bounds); *obstacle terms* = circles + polygon edges;
    *planned agents* A = the formation's members (or the agents with goals); *S* = support states per agent
    and leg = max(n_support, max_support) with route initialisation (the route may raise n_support up to
    max_support; the service lowers an unset max_support to fit these limits), else n_support.
    """

    max_request_bytes: int = 1 << 20
    """[B] largest request payload accepted; 64 KiB–16 MiB. Inline scenarios with big polygon lists need more."""
    max_grid_cells: int = 1_800_000
    """[cells] largest signed distance field (cells, above); the route search needs ≈ 125 B per cell, so the memory
    bound admits about this many."""
    max_primitives: int = 1000
    """[-] most obstacle primitives (circles, rectangles, polygons, walls) in a world."""
    max_polygon_vertices: int = 10_000
    """[-] most polygon vertices over all polygons of a world (rectangles and walls count 4)."""
    max_sdf_work: int = 1_000_000_000
    """[-] largest cells × obstacle terms of the exact field (≈ 25 ns each on one core: 25 s at the limit)."""
    max_agents: int = 32
    """[agents] largest team in one request."""
    max_agent_pairs: int = 496
    """[pairs] largest A·(A−1)/2 of the planned agents (separation hinges couple every pair)."""
    max_legs: int = 100
    """[legs] most planned legs (team goals, an agent's goals, reference waypoint intervals)."""
    max_support_states: int = 4000
    """[states] largest S × A (per leg); bounds the factor graph size (solve time grows with it)."""
    max_check_points: int = 100_000
    """[-] largest S × A × (check_inter + 1): obstacle checks per optimiser iteration (≈ 600 B each)."""
    max_pair_states: int = 25_000
    """[-] largest pairs × S: separation terms (and the elimination fill-in they cause, ≈ 6 kB each)."""
    max_total_states: int = 64_000
    """[states] largest S × A × legs: the trajectories of the reply and of the published messages."""
    max_refine_nodes: int = 40_000
    """[-] most refinement nodes (ground agents × horizon / control period, ≈ 2.5 kB each); beyond it the
    plan is returned unrefined, with a note."""
    max_request_memory_bytes: int = 256 << 20
    """[B] bound of a request's peak memory by the service's estimate (docs/wire.md): 16 MiB + 8 B/cell +
    max(125 B/cell, 30 kB/state + 600 B/check + 6 kB/pair state, 2.5 kB/refinement node)."""
    max_timeout_s: float = 120.0
    """[s] largest planning time budget a request may ask for."""
    default_timeout_s: float = 30.0
    """[s] planning time budget when the request gives none."""

    def __post_init__(self):
        for f in ("max_request_bytes", "max_grid_cells", "max_primitives", "max_polygon_vertices", "max_sdf_work",
                  "max_agents", "max_agent_pairs", "max_legs", "max_support_states", "max_check_points",
                  "max_pair_states", "max_total_states", "max_refine_nodes", "max_request_memory_bytes"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"limits.{f} must be a positive integer, got {v!r}")
        for f in ("max_timeout_s", "default_timeout_s"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"limits.{f} must be a positive number of seconds, got {v!r}")
        if self.default_timeout_s > self.max_timeout_s:
            raise ConfigError("limits.default_timeout_s must not exceed limits.max_timeout_s")


def _default_id() -> str:
    return f"planner_{os.getpid()}"


@dataclass(frozen=True, kw_only=True)
class ServiceConfig:
    """Everything ``tvf serve`` needs."""

    prefix: str = DEFAULT_PREFIX
    """Key prefix (``tvf/v1``)."""
    id: str = field(default_factory=_default_id)
    """Planner id, ``[A-Za-z0-9_]+``; names ``<prefix>/planners/<id>/plan`` and the liveliness token."""
    transport: TransportConfig = field(default_factory=TransportConfig)
    """Zenoh session settings (loopback by default)."""
    limits: Limits = field(default_factory=Limits)
    """Request limits."""
    workers: int = 2
    """[threads] planning workers; 1–cores. More serve concurrent requests, each slower on a busy CPU."""
    max_pending: int = 64
    """[requests] queued plus running requests before new ones get SERVICE_BUSY."""
    map_folders: tuple[str, ...] = ()
    """Folders (absolute) whose scenario and map files requests may reference; the bundled data is always allowed."""
    sdf_cache_bytes: int = 128 << 20
    """[B] signed distance fields kept for equal worlds across requests (least recently used evicted first; a
    field larger than this is not kept; 0 = none). Process-wide: the last service started sets it."""
    published_cache_bytes: int = 64 << 20
    """[B] last published messages kept for late joiners (``get`` on the team keys); when full, the team whose
    newest plan is oldest is evicted first (all its keys); a plan larger than this is published, not kept."""
    replan: bool = False
    """Keep a live map per team from its trackers' scans and replan its current (one-leg, planar) plan with iSAM2
    when they reveal obstacles the map lacks (server.replan_service; issue 16)."""
    ros2: bool = False
    """Also publish each trajectory as ``nav_msgs/Path`` (ROS 2 CDR) on ``<agent>/plan``."""
    ros2_namespace: str = ""
    """Chunk(s) before ``<agent>/plan`` for the ROS 2 keys."""

    def __post_init__(self):
        try:
            validate_prefix(self.prefix)
            validate_id(self.id, "planner id")
            if self.ros2_namespace:
                validate_prefix(self.ros2_namespace)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or not 1 <= self.workers <= 64:
            raise ConfigError(f"workers must be an integer 1..64, got {self.workers!r}")
        for f in ("sdf_cache_bytes", "published_cache_bytes"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"{f} must be a non-negative number of bytes, got {v!r}")
        if isinstance(self.max_pending, bool) or not isinstance(self.max_pending, int) or self.max_pending < self.workers:
            raise ConfigError(f"max_pending must be an integer >= workers ({self.workers}), got {self.max_pending!r}")
        mf = tuple(str(Path(p).resolve()) for p in self.map_folders)
        for p in mf:
            if not Path(p).is_dir():
                raise ConfigError(f"map folder {p} does not exist or is not a folder")
        object.__setattr__(self, "map_folders", mf)

    def with_(self, **kw) -> "ServiceConfig":
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d.update(kw)
        return ServiceConfig(**d)


def _strict(d: Any, path: str, allowed: tuple[str, ...]) -> dict:
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise ConfigError(f"{path or 'config'}: expected a mapping, got {type(d).__name__}")
    bad = [k for k in d if k not in allowed]
    if bad:
        raise ConfigError(f"{path or 'config'}: unknown key(s) {', '.join(map(str, bad))}; allowed: {', '.join(allowed)}")
    return d


def config_from_dict(doc: dict, *, base_dir: Path | None = None) -> ServiceConfig:
    """Build a :class:`ServiceConfig` from a parsed config document (strict: unknown keys are errors)."""
    top = _strict(doc, "", tuple(f.name for f in fields(ServiceConfig)))
    kw = {k: v for k, v in top.items() if k not in ("transport", "limits", "map_folders")}
    base = base_dir or Path.cwd()
    if "transport" in top:
        t = dict(_strict(top["transport"], "transport", tuple(f.name for f in fields(TransportConfig))))
        if t.get("zenoh_config_file"):
            t["zenoh_config_file"] = str((base / t["zenoh_config_file"]).resolve())
        for k in ("listen", "connect"):
            if k in t and not isinstance(t[k], list):
                raise ConfigError(f"transport.{k}: expected a list of endpoints")
        kw["transport"] = TransportConfig(**t)
    if "limits" in top:
        kw["limits"] = Limits(**_strict(top["limits"], "limits", tuple(f.name for f in fields(Limits))))
    if "map_folders" in top:
        mf = top["map_folders"]
        if not isinstance(mf, list) or not all(isinstance(p, str) for p in mf):
            raise ConfigError("map_folders: expected a list of folder paths")
        kw["map_folders"] = tuple(str((base / p).resolve()) for p in mf)
    try:
        return ServiceConfig(**kw)
    except TypeError as exc:  # pragma: no cover - keys are checked above
        raise ConfigError(str(exc)) from None


def load_config(path: str | Path) -> ServiceConfig:
    """Read a YAML or JSON config file (see the module docstring)."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {p} not found")
    text = p.read_text()
    try:
        doc = json.loads(text) if p.suffix == ".json" else yaml.safe_load(text)
    except (ValueError, yaml.YAMLError) as exc:
        raise ConfigError(f"{p}: cannot parse: {exc}") from exc
    try:
        return config_from_dict(doc or {}, base_dir=p.parent.resolve())
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None
