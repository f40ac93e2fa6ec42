"""Scenario files: world + team + goals + formations + topology + parameters.

The file format (YAML, ``schema: tvf.scenario/1``) is documented in
``docs/scenarios.md``.  :func:`load_scenario` accepts a bundled name (see
:func:`list_scenarios`) or a path, validates every field, and returns a frozen
:class:`Scenario`.  Every error is a :class:`~maps.errors.ScenarioError` that
names the file, the path to the field (``team[2].start``) and what was
expected; a start or goal inside an obstacle is a
:class:`~maps.errors.CollisionError`.

The loader stays generic about controller/planner parameters (``maps`` may not
import those packages): ``parameters`` sections and their value *types* are
checked here, the names are checked by the consumer when it builds its
parameter dataclass from them (unknown names are errors there too).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np
import yaml

from .errors import CollisionError, MapError, MapFileNotFoundError, ScenarioError
from .geometry import Circle, Polygon, Rectangle, Wall
from .world import World

__all__ = [
    "SCHEMA", "AGENT_TYPES", "TYPE_DEFAULTS", "AgentSpec", "FormationSpec", "Scenario",
    "load_scenario", "parse_scenario", "list_scenarios", "scenario_path", "bundled_dir",
]

SCHEMA = "tvf.scenario/1"
AGENT_TYPES = ("burger", "waffle", "crazyflie")
GROUND_TYPES = ("burger", "waffle")
# SPEC §1: per-type limits and body radius; crazyflie: horizontal speed limit and its rotor-guard radius
TYPE_DEFAULTS = {
    "burger": {"v_max": 0.22, "omega_max": 2.84, "radius": 0.105},
    "waffle": {"v_max": 0.26, "omega_max": 1.82, "radius": 0.22},
    "crazyflie": {"v_max": 1.0, "omega_max": 0.0, "radius": 0.05},
}
PARAMETER_SECTIONS = ("controller", "apf", "planner", "sim", "formation", "lidar", "roles")
REFERENCE_TYPES = {
    "point": {"required": ("point",), "optional": ()},
    "line": {"required": ("start", "velocity"), "optional": ()},
    "circle": {"required": ("center", "radius", "omega"), "optional": ("phase",)},
    "spiral": {"required": ("center", "growth", "omega"), "optional": ("phase", "radius0")},
    "waypoints": {"required": ("points", "speed"), "optional": ("loop",)},
}
_ID_CHARS = set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_")


def _ro(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, kw_only=True)
class AgentSpec:
    """One team member as configured in the scenario."""

    id: str
    """Agent id, ``[A-Za-z0-9_]+`` (maps onto Zenoh keys and ROS namespaces)."""
    type: str
    """``burger`` | ``waffle`` | ``crazyflie``."""
    start: np.ndarray
    """[m, m, rad] start pose (x, y, θ); θ is ignored for a quadrotor's horizontal control."""
    z: float = 0.0
    """[m] start / commanded height (quadrotors; 0 for ground robots)."""
    v_max: float
    """[m/s] speed limit enforced by the plant."""
    omega_max: float
    """[rad/s] turn-rate limit (ground robots)."""
    radius: float
    """[m] body radius for collision checks and ray casting."""
    goals: tuple = ()
    """[m] this agent's own waypoint sequence ((2,) arrays), possibly empty."""
    health: float = 1.0
    """[1] health in [0, 1], used by role assignment."""

    @property
    def is_ground(self) -> bool:
        return self.type in GROUND_TYPES


@dataclass(frozen=True, kw_only=True)
class FormationSpec:
    """A formation: desired offsets of each agent from the formation reference."""

    name: str
    offsets: Mapping[str, np.ndarray]
    """[m] agent id -> (dx, dy) offset from the formation centre / reference."""
    min_width: float | None = None
    """[m] minimum passable width M_i (width plus clearance), for formation sets."""

    def offset_array(self, ids) -> np.ndarray:
        """(n, 2) offsets in the order of ``ids``."""
        return np.array([self.offsets[i] for i in ids], dtype=float).reshape(-1, 2)


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """A validated scenario."""

    name: str
    description: str
    source: str
    """Where it was loaded from (path or ``bundled:<name>``)."""
    world: World
    resolution: float
    """[m/cell] grid resolution used for the SDF and grid ray casting."""
    agents: tuple
    """:class:`AgentSpec` in file order."""
    goals: tuple = ()
    """[m] team goal sequence for the formation centre ((2,) arrays)."""
    formation: FormationSpec | None = None
    formation_set: tuple = ()
    """Ordered widest -> narrowest :class:`FormationSpec` with ``min_width`` (continuously variable formation)."""
    topology: Any = "auto"
    """``"auto"`` or a mapping id -> tuple of ids it receives from (a_ij = 1)."""
    pinned: tuple = ()
    """Ids pinned to the virtual leader (b_i = 1); empty with ``auto`` means 'chosen by leader selection'."""
    reference: Mapping | None = None
    """Virtual-leader reference: ``{"type": point|line|circle|spiral|waypoints, ...}``."""
    parameters: Mapping = field(default_factory=lambda: MappingProxyType({}))
    """Section -> {name: value} overrides for controller / apf / planner / sim / formation / lidar / roles."""
    unmapped: tuple = ()
    """Obstacles of :attr:`world` (the world the robots and their LiDARs are in) that the map given to the
    planner does not have (``world.unmapped``): what a team discovers while driving (incremental replanning)."""

    moving: tuple = ()
    """:class:`maps.moving.MovingDisc` obstacles of the world (``world.moving``): never in the planner's map."""

    @property
    def map_world(self) -> World:
        """The world as the planner's map shows it: :attr:`world` without the :attr:`unmapped` obstacles."""
        if not self.unmapped:
            return self.world
        keep = tuple(o for o in self.world.primitives if not any(o is u for u in self.unmapped))
        return World(bounds=self.world.bounds, primitives=keep, grid=self.world.grid)

    @property
    def has_obstacles(self) -> bool:
        """The robots' world has obstacles: static (:func:`maps.world.has_obstacles`) or moving (:attr:`moving`) —
        what decides whether the APF runs by default and whether a clearance is reported."""
        return bool(self.world.has_obstacles or self.moving)

    @property
    def discovers(self) -> bool:
        """The world has obstacles the planner's map lacks (:attr:`unmapped` or :attr:`moving`): the team's LiDAR
        discovers them, so ``tvf sim``, ``tvf demo`` and ``tvf bench e2e`` replan (docs/replanning.md)."""
        return bool(self.unmapped or self.moving)

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(a.id for a in self.agents)

    def agent(self, agent_id: str) -> AgentSpec:
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise ScenarioError(f"unknown agent {agent_id!r}; agents are {', '.join(self.ids)}", source=self.source)

    def section(self, name: str) -> dict:
        """A copy of one parameter section (empty dict when absent)."""
        return dict(self.parameters.get(name, {}))


# ---------------------------------------------------------------- bundled
def bundled_dir() -> Path:
    return Path(str(resources.files("maps") / "data"))


def list_scenarios() -> list[str]:
    """Names of the bundled scenarios."""
    return sorted(p.stem for p in (bundled_dir() / "scenarios").glob("*.yaml"))


def scenario_path(name_or_path: str | Path) -> Path:
    """Resolve a bundled scenario name or a path to a file."""
    s = str(name_or_path)
    p = Path(s)
    if p.suffix in (".yaml", ".yml") or p.exists() or "/" in s:
        if not p.is_file():
            raise MapFileNotFoundError(f"scenario file {s!r} not found")
        return p
    q = bundled_dir() / "scenarios" / f"{s}.yaml"
    if not q.is_file():
        raise MapFileNotFoundError(f"unknown scenario {s!r}: not a file and not a bundled name; bundled: {', '.join(list_scenarios())}")
    return q


def load_scenario(name_or_path: str | Path, *, check_collisions: bool = True) -> Scenario:
    """Load and validate a bundled scenario (by name) or a scenario file (by path)."""
    path = scenario_path(name_or_path)
    bundled = path.parent == bundled_dir() / "scenarios"
    source = f"bundled:{path.stem}" if bundled else str(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise MapFileNotFoundError(f"cannot read scenario {path}: {exc}") from exc
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ScenarioError(f"not valid YAML: {exc}", source=source) from exc
    return parse_scenario(doc, source=source, base_dir=path.parent, check_collisions=check_collisions)


# ---------------------------------------------------------------- parsing
class _P:
    """Field access with error paths."""

    def __init__(self, source: str):
        self.source = source

    def err(self, path: str, msg: str) -> ScenarioError:
        return ScenarioError(msg, source=self.source, path=path)

    def mapping(self, v, path, required=(), optional=()) -> dict:
        if not isinstance(v, dict):
            raise self.err(path, f"expected a mapping, got {type(v).__name__}")
        unknown = [k for k in v if k not in required and k not in optional]
        if unknown:
            allowed = ", ".join(list(required) + list(optional))
            raise self.err(path, f"unknown key(s) {', '.join(map(str, unknown))}; allowed: {allowed}")
        missing = [k for k in required if k not in v]
        if missing:
            raise self.err(path, f"missing required key(s) {', '.join(missing)}")
        return v

    def number(self, v, path, *, lo=None, hi=None, lo_open=False, integer=False) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.err(path, f"expected a number, got {v!r}")
        x = float(v)
        if not math.isfinite(x):
            raise self.err(path, f"expected a finite number, got {v!r}")
        if integer and x != int(x):
            raise self.err(path, f"expected an integer, got {v!r}")
        if lo is not None and (x < lo or (lo_open and x == lo)):
            raise self.err(path, f"expected a number {'>' if lo_open else '>='} {lo}, got {v!r}")
        if hi is not None and x > hi:
            raise self.err(path, f"expected a number <= {hi}, got {v!r}")
        return x

    def vec(self, v, path, n) -> np.ndarray:
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise self.err(path, f"expected a list of {n} numbers, got {v!r}")
        return _ro([self.number(x, f"{path}[{i}]") for i, x in enumerate(v)])

    def points(self, v, path, *, min_len=1) -> tuple:
        if not isinstance(v, (list, tuple)) or len(v) < min_len:
            raise self.err(path, f"expected a list of at least {min_len} [x, y] points, got {v!r}")
        return tuple(self.vec(p, f"{path}[{i}]", 2) for i, p in enumerate(v))

    def string(self, v, path, choices=None) -> str:
        if not isinstance(v, str):
            raise self.err(path, f"expected a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.err(path, f"expected one of {', '.join(choices)}, got {v!r}")
        return v

    def ident(self, v, path) -> str:
        s = self.string(v, path)
        if not s or not set(s) <= _ID_CHARS:
            raise self.err(path, f"ids must match [A-Za-z0-9_]+, got {s!r}")
        return s


def _parse_moving(p: _P, o, path):
    from .moving import MovingDisc

    p.mapping(o, path, ("radius", "path", "speed"), ("start",))
    r = p.number(o["radius"], f"{path}.radius", lo=0, lo_open=True, hi=5.0)
    pts = p.points(o["path"], f"{path}.path", min_len=2)
    v = p.number(o["speed"], f"{path}.speed", lo=0, lo_open=True, hi=10.0)
    t0 = p.number(o.get("start", 0.0), f"{path}.start", lo=0)
    return MovingDisc(radius=r, path=np.array(pts), speed=v, t_start=t0)


def _parse_obstacle(p: _P, o, path):
    if not isinstance(o, dict) or "type" not in o:
        raise p.err(path, "expected a mapping with a 'type' (circle, rectangle, polygon, wall)")
    kind = p.string(o["type"], f"{path}.type", ("circle", "rectangle", "polygon", "wall"))
    try:
        if kind == "circle":
            p.mapping(o, path, ("type", "center", "radius"))
            return Circle(center=p.vec(o["center"], f"{path}.center", 2), radius=p.number(o["radius"], f"{path}.radius", lo=0, lo_open=True))
        if kind == "rectangle":
            p.mapping(o, path, ("type", "center", "size"), ("angle",))
            return Rectangle(center=p.vec(o["center"], f"{path}.center", 2), size=p.vec(o["size"], f"{path}.size", 2),
                             angle=p.number(o.get("angle", 0.0), f"{path}.angle"))
        if kind == "polygon":
            p.mapping(o, path, ("type", "vertices"))
            return Polygon(vertices=np.array(p.points(o["vertices"], f"{path}.vertices", min_len=3)))
        p.mapping(o, path, ("type", "start", "end"), ("thickness",))
        return Wall(start=p.vec(o["start"], f"{path}.start", 2), end=p.vec(o["end"], f"{path}.end", 2),
                    thickness=p.number(o.get("thickness", 0.1), f"{path}.thickness", lo=0, lo_open=True))
    except ScenarioError:
        raise
    except MapError as exc:  # geometry validation (zero area, etc.)
        raise p.err(path, str(exc)) from exc


def _relative_to_any(path: Path, dirs) -> str:
    """``path`` relative to the first of ``dirs`` that holds it (messages of a service name no server folder)."""
    rp = Path(path).resolve()
    for d in dirs:
        d = Path(d).resolve()
        if rp == d or d in rp.parents:
            return str(rp.relative_to(d))
    return Path(path).name


def _parse_world(p: _P, w, base_dir: Path | None, map_dirs=None):
    p.mapping(w, "world", (), ("bounds", "resolution", "obstacles", "map", "unmapped", "moving"))
    res = p.number(w.get("resolution", 0.05), "world.resolution", lo=0, lo_open=True)
    if res > 1.0:
        raise p.err("world.resolution", f"expected at most 1 m per cell, got {res}")
    grid = None
    if "map" in w:
        from . import mapserver  # map_server YAML + PGM

        ref = p.string(w["map"], "world.map")
        mp = Path(ref)
        if not mp.is_absolute():
            cands = [(base_dir / mp) if base_dir else mp, bundled_dir() / "maps" / mp, bundled_dir() / "maps" / f"{ref}.yaml"]
            mp = next((c for c in cands if c.is_file()), cands[0])
        try:
            if map_dirs is not None:  # a service: the YAML and its image stay inside these folders
                grid = mapserver.read_map(mp, confine=map_dirs, shown=_relative_to_any(mp, map_dirs)).grid
            else:
                grid = mapserver.read_map(mp).grid
        except MapFileNotFoundError as exc:
            if map_dirs is not None:
                raise p.err("world.map", str(exc)) from exc
            # the YAML itself, or the image it names: say which (mapserver's message names the missing file)
            what = f"map file not found: {mp}" if not Path(mp).is_file() else str(exc)
            raise p.err("world.map", what) from exc
    if "obstacles" in w and w["obstacles"] is not None and not isinstance(w["obstacles"], list):
        raise p.err("world.obstacles", f"expected a list of obstacles, got {type(w['obstacles']).__name__}")
    obstacles = tuple(_parse_obstacle(p, o, f"world.obstacles[{i}]") for i, o in enumerate(w.get("obstacles") or []))
    if "unmapped" in w and not isinstance(w["unmapped"], list):
        raise p.err("world.unmapped", "expected a list of obstacles (as world.obstacles)")
    unmapped = tuple(_parse_obstacle(p, o, f"world.unmapped[{i}]") for i, o in enumerate(w.get("unmapped") or []))
    if "moving" in w and not isinstance(w["moving"], list):
        raise p.err("world.moving", "expected a list of moving discs {radius, path, speed, start}")
    moving = tuple(_parse_moving(p, o, f"world.moving[{i}]") for i, o in enumerate(w.get("moving") or []))
    if "bounds" in w:
        b = p.vec(w["bounds"], "world.bounds", 4)
        if b[2] <= b[0] or b[3] <= b[1]:
            raise p.err("world.bounds", f"expected [xmin, ymin, xmax, ymax] with xmax > xmin and ymax > ymin, got {b.tolist()}")
        bounds = tuple(b)
    elif grid is not None:
        bounds = grid.extent
    else:
        raise p.err("world", "needs 'bounds' (or a 'map' file that gives them)")
    return World(bounds=bounds, primitives=obstacles + unmapped, grid=grid), res, unmapped, moving


def _parse_agent(p: _P, a, path) -> AgentSpec:
    p.mapping(a, path, ("id", "type", "start"), ("z", "limits", "radius", "goals", "health"))
    aid = p.ident(a["id"], f"{path}.id")
    typ = p.string(a["type"], f"{path}.type", AGENT_TYPES)
    d = TYPE_DEFAULTS[typ]
    start = a["start"]
    if isinstance(start, (list, tuple)) and len(start) == 2:
        start = list(start) + [0.0]
    start = p.vec(start, f"{path}.start", 3)
    lim = p.mapping(a.get("limits", {}), f"{path}.limits", (), ("v_max", "omega_max"))
    v_max = p.number(lim.get("v_max", d["v_max"]), f"{path}.limits.v_max", lo=0, lo_open=True, hi=5.0)
    om = lim.get("omega_max", d["omega_max"])
    omega_max = p.number(om, f"{path}.limits.omega_max", lo=0, lo_open=typ != "crazyflie", hi=20.0)
    radius = p.number(a.get("radius", d["radius"]), f"{path}.radius", lo=0, lo_open=True, hi=2.0)
    z = p.number(a.get("z", 1.0 if typ == "crazyflie" else 0.0), f"{path}.z", lo=0, hi=10.0)
    goals = p.points(a["goals"], f"{path}.goals") if "goals" in a else ()
    health = p.number(a.get("health", 1.0), f"{path}.health", lo=0, hi=1)
    return AgentSpec(id=aid, type=typ, start=start, z=z, v_max=v_max, omega_max=omega_max, radius=radius,
                     goals=goals, health=health)


def _parse_offsets(p: _P, o, path, ids) -> dict:
    if not isinstance(o, dict):
        raise p.err(path, "expected a mapping agent id -> [dx, dy]")
    unknown = [k for k in o if k not in ids]
    if unknown:
        raise p.err(path, f"unknown agent id(s) {', '.join(map(str, unknown))}; agents are {', '.join(ids)}")
    missing = [i for i in ids if i not in o]
    if missing:
        raise p.err(path, f"missing offsets for agent(s) {', '.join(missing)}")
    return MappingProxyType({k: p.vec(v, f"{path}.{k}", 2) for k, v in o.items()})


def _parse_formations(p: _P, f, ids):
    p.mapping(f, "formation", (), ("name", "offsets", "set", "members"))
    members = ids
    if "members" in f:
        if not isinstance(f["members"], list) or not f["members"]:
            raise p.err("formation.members", "expected a non-empty list of agent ids")
        members = tuple(p.ident(m, f"formation.members[{i}]") for i, m in enumerate(f["members"]))
        bad = [m for m in members if m not in ids]
        if bad:
            raise p.err("formation.members", f"unknown agent id(s) {', '.join(bad)}")
    main = None
    if "offsets" in f:
        main = FormationSpec(name=p.string(f.get("name", "formation"), "formation.name"),
                             offsets=_parse_offsets(p, f["offsets"], "formation.offsets", members))
    fset = []
    if "set" in f:
        if not isinstance(f["set"], list) or len(f["set"]) < 2:
            raise p.err("formation.set", "expected a list of at least two formations, widest first")
        for i, e in enumerate(f["set"]):
            path = f"formation.set[{i}]"
            p.mapping(e, path, ("name", "offsets", "min_width"))
            fset.append(FormationSpec(name=p.string(e["name"], f"{path}.name"),
                                      offsets=_parse_offsets(p, e["offsets"], f"{path}.offsets", members),
                                      min_width=p.number(e["min_width"], f"{path}.min_width", lo=0, lo_open=True)))
        widths = [e.min_width for e in fset]
        if any(b >= a for a, b in zip(widths, widths[1:])):
            raise p.err("formation.set", f"min_width must strictly decrease (widest first), got {widths}")
        if main is None:
            main = fset[0]
    if main is None:
        raise p.err("formation", "needs 'offsets' or a 'set'")
    return main, tuple(fset)


def _parse_topology(p: _P, t, ids):
    if t == "auto" or t is None:
        return "auto"
    if not isinstance(t, dict):
        raise p.err("topology", f"expected 'auto' or a mapping id -> [ids it receives from], got {t!r}")
    out = {}
    for k, v in t.items():
        if k not in ids:
            raise p.err(f"topology.{k}", f"unknown agent id {k!r}; agents are {', '.join(ids)}")
        if not isinstance(v, list):
            raise p.err(f"topology.{k}", "expected a list of agent ids")
        nb = tuple(p.ident(x, f"topology.{k}[{i}]") for i, x in enumerate(v))
        for x in nb:
            if x not in ids:
                raise p.err(f"topology.{k}", f"unknown neighbour {x!r}")
            if x == k:
                raise p.err(f"topology.{k}", "an agent cannot receive from itself")
        out[k] = nb
    return MappingProxyType(out)


def _parse_reference(p: _P, r):
    p.mapping(r, "reference", ("type",), tuple({k for v in REFERENCE_TYPES.values() for k in v["required"] + v["optional"]}))
    typ = p.string(r["type"], "reference.type", tuple(REFERENCE_TYPES))
    spec = REFERENCE_TYPES[typ]
    p.mapping(r, "reference", ("type",) + spec["required"], spec["optional"])
    out = {"type": typ}
    for k in spec["required"] + spec["optional"]:
        if k not in r:
            continue
        v = r[k]
        if k in ("point", "start", "velocity", "center"):
            out[k] = p.vec(v, f"reference.{k}", 2)
        elif k == "points":
            out[k] = p.points(v, "reference.points", min_len=2)
        elif k == "loop":
            if not isinstance(v, bool):
                raise p.err("reference.loop", "expected true or false")
            out[k] = v
        else:
            lo = 0 if k in ("radius", "speed", "radius0") else None
            out[k] = p.number(v, f"reference.{k}", lo=lo, lo_open=k in ("radius", "speed"))
    return MappingProxyType(out)


def _parse_parameters(p: _P, prm):
    p.mapping(prm, "parameters", (), PARAMETER_SECTIONS)
    out = {}
    for sec, vals in prm.items():
        path = f"parameters.{sec}"
        if not isinstance(vals, dict):
            raise p.err(path, "expected a mapping name -> value")
        clean = {}
        for k, v in vals.items():
            if not isinstance(k, str) or not k.isidentifier():
                raise p.err(path, f"parameter names must be identifiers, got {k!r}")
            if isinstance(v, bool) or isinstance(v, str):
                clean[k] = v
            elif isinstance(v, (int, float)):
                clean[k] = p.number(v, f"{path}.{k}")
            elif isinstance(v, list):
                clean[k] = tuple(p.number(x, f"{path}.{k}[{i}]") for i, x in enumerate(v))
            else:
                raise p.err(f"{path}.{k}", f"expected a number, bool, string or list of numbers, got {v!r}")
        out[sec] = MappingProxyType(clean)
    return MappingProxyType(out)


def parse_scenario(doc, *, source: str = "<scenario>", base_dir: Path | None = None,
                   check_collisions: bool = True, map_dirs=None) -> Scenario:
    """Validate a scenario document (already parsed YAML/JSON) and build a :class:`Scenario`.

    ``map_dirs``: folders a ``world.map`` YAML and its image must lie in (a
    service passes its allowed map folders; see :func:`maps.mapserver.read_map`).
    """
    p = _P(source)
    top = p.mapping(doc, "", ("schema", "name", "world", "team"),
                    ("description", "goals", "formation", "topology", "pinned", "reference", "parameters"))
    if top["schema"] != SCHEMA:
        raise p.err("schema", f"expected {SCHEMA!r}, got {top['schema']!r}")
    name = p.ident(top["name"], "name")
    world, res, unmapped, moving = _parse_world(p, top["world"], base_dir, map_dirs)
    team = top["team"]
    if not isinstance(team, list) or not team:
        raise p.err("team", "expected a non-empty list of agents")
    agents = tuple(_parse_agent(p, a, f"team[{i}]") for i, a in enumerate(team))
    ids = tuple(a.id for a in agents)
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise p.err("team", f"duplicate agent id(s) {', '.join(dup)}")
    goals = p.points(top["goals"], "goals") if "goals" in top else ()
    formation, fset = (_parse_formations(p, top["formation"], ids) if "formation" in top else (None, ()))
    topology = _parse_topology(p, top.get("topology", "auto"), ids)
    pinned = ()
    if "pinned" in top:
        if not isinstance(top["pinned"], list):
            raise p.err("pinned", "expected a list of agent ids")
        pinned = tuple(p.ident(x, f"pinned[{i}]") for i, x in enumerate(top["pinned"]))
        bad = [x for x in pinned if x not in ids]
        if bad:
            raise p.err("pinned", f"unknown agent id(s) {', '.join(bad)}")
    reference = _parse_reference(p, top["reference"]) if "reference" in top else None
    params = _parse_parameters(p, top.get("parameters") or {})
    sc = Scenario(name=name, description=str(top.get("description", "")), source=source, world=world, resolution=res,
                  agents=agents, goals=goals, formation=formation, formation_set=fset, topology=topology,
                  pinned=pinned, reference=reference, parameters=params, unmapped=unmapped, moving=moving)
    if check_collisions:
        check_scenario_collisions(sc)
    return sc


def check_scenario_collisions(sc: Scenario) -> None:
    """Raise :class:`CollisionError` for a start or goal inside (or touching) an obstacle or off the map.

    Ground robots need ``distance > radius`` at their start and own goals;
    team goals (formation-centre points) must lie in free space; quadrotors
    are checked too (obstacles are full-height extrusions).
    """
    w = sc.world
    pts, rad, names = [], [], []
    for i, a in enumerate(sc.agents):
        pts.append(a.start[:2]); rad.append(a.radius); names.append(f"team[{i}].start")
        for k, g in enumerate(a.goals):
            pts.append(g); rad.append(a.radius); names.append(f"team[{i}].goals[{k}]")
    for k, g in enumerate(sc.goals):
        pts.append(g); rad.append(0.0); names.append(f"goals[{k}]")
    P = np.array(pts).reshape(-1, 2)
    inb = w.in_bounds(P)
    d = w.distance(P)
    for j in range(len(P)):
        if not inb[j]:
            raise CollisionError(f"point {P[j].tolist()} is outside the map bounds {list(w.bounds)}", source=sc.source, path=names[j])
        if d[j] <= rad[j]:
            what = "inside an obstacle" if d[j] <= 0 else f"within the body radius {rad[j]} m of an obstacle (clearance {d[j]:.3f} m)"
            raise CollisionError(f"point {P[j].tolist()} is {what}; move it into free space", source=sc.source, path=names[j])
