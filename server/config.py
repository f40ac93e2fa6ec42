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
    limits:
      max_request_bytes: 1048576
      max_grid_cells: 4000000
      max_support_states: 4000
      max_agents: 32
      max_timeout_s: 120
      default_timeout_s: 30
    workers: 2                     # planning threads
    max_pending: 64                # queued + running requests before SERVICE_BUSY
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
    """Request limits; a request above any of them gets ``LIMIT_EXCEEDED`` / ``REQUEST_TOO_LARGE``."""

    max_request_bytes: int = 1 << 20
    """[B] largest request payload accepted; 64 KiB–16 MiB. Inline scenarios with big polygon lists need more."""
    max_grid_cells: int = 4_000_000
    """[cells] largest SDF grid (⌈width/res⌉·⌈height/res⌉, or the occupancy grid's cells); bounds memory and SDF time."""
    max_support_states: int = 4000
    """[states] largest n_support × number of agents; bounds the factor graph size (solve time grows with it)."""
    max_agents: int = 32
    """[agents] largest team in one request."""
    max_timeout_s: float = 120.0
    """[s] largest planning time budget a request may ask for."""
    default_timeout_s: float = 30.0
    """[s] planning time budget when the request gives none."""

    def __post_init__(self):
        for f in ("max_request_bytes", "max_grid_cells", "max_support_states", "max_agents"):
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
