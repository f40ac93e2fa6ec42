"""Wire messages (JSON, versioned) and their JSON Schemas.

Every top-level message carries ``"schema": "tvf.<name>/<version>"``.
Parsing is strict: unknown keys, missing required keys, wrong types, NaN or
infinite numbers and a wrong ``schema`` are errors
(:class:`~server.errors.InvalidMessageError`,
:class:`~server.errors.NonFiniteError`,
:class:`~server.errors.SchemaVersionError`) whose message names the field
(``options.timeout_s``).  The JSON Schema of each message is generated from
the same dataclass definitions (:meth:`Message.json_schema`,
:func:`all_json_schemas`), so the documentation cannot drift from the code.

Messages
--------
=====================  ==========================  ==========================================
class                  ``schema``                  where
=====================  ==========================  ==========================================
PlanRequest            ``tvf.plan_request/1``      query payload on ``…/plan``
PlanReply              ``tvf.plan_reply/1``        reply to a plan query
ErrorReply             ``tvf.error/1``             ``reply_err`` payload: ``{code, name, message}``
CancelRequest          ``tvf.cancel/1``            query payload on ``…/planners/<id>/cancel``
CancelReply            ``tvf.cancel_reply/1``      reply to a cancel query
AgentTrajectory        ``tvf.agent_trajectory/1``  ``…/teams/<team>/trajectory/<agent>``
RoleAssignment         ``tvf.roles/1``             ``…/teams/<team>/roles``
RobotState             ``tvf.robot_state/1``       ``…/robots/<agent>/state``
LidarScan              ``tvf.scan/1``              ``…/robots/<agent>/scan`` (ground trackers, LiDAR rate)
CentreEstimate         ``tvf.centre_estimate/1``   ``…/robots/<agent>/centre`` (decentralised centre, SPEC §5.3)
TeamLegs               ``tvf.legs/1``              ``…/teams/<team>/legs`` (leg schedule of a plan)
FormationState         ``tvf.formation_state/1``   ``…/teams/<team>/formation`` (coordinator's decision)
=====================  ==========================  ==========================================

``PlanReply.trajectory`` is the ``tvf.trajectory/1`` document (the same
content ``tvf plan`` writes to ``traj.json``); it is produced by the
planning layer and checked here for its ``schema`` tag and per-agent
entries (``t, x, y, vx, vy`` [, ``z, vz``, ``role``]).  Each agent's entry
is also published on its own key as an :class:`AgentTrajectory`.
"""
from __future__ import annotations

import dataclasses
import json
import math
import sys
import types
import typing
from dataclasses import MISSING, dataclass, field
from typing import Any, ClassVar, Literal

from .errors import (InvalidMessageError, MalformedJSONError, NonFiniteError, RequestTooLargeError,
                     SchemaVersionError)
from .keyexpr import ID_PATTERN, MAX_ID_LEN

__all__ = [
    "Message", "F", "JsonObject", "loads_json", "dumps_json", "parse", "PLAN_STATUSES", "TRAJECTORY_SCHEMA",
    "PlanOptions", "PlanRequest", "PlanReply", "ErrorReply", "CancelRequest", "CancelReply", "AgentTrajectory", "RoleAssignment", "RobotState",
    "LidarScan", "LegEntry", "TeamLegs", "FormationState", "CentreEstimate", "MESSAGES", "all_json_schemas", "check_trajectory_document",
]

JsonObject = dict[str, Any]
"""Any JSON object (finite numbers only), e.g. an inline scenario document."""
PLAN_STATUSES = ("SUCCEEDED", "NOT_CONVERGED", "IN_COLLISION", "TIMED_OUT", "CANCELLED")
TRAJECTORY_SCHEMA = "tvf.trajectory/1"
_ID = f"^{ID_PATTERN}$"
_MAX_DEPTH = 32


def F(doc: str, default=MISSING, *, factory=MISSING, minimum=None, maximum=None, exclusive_minimum=None,
      pattern: str | None = None, max_length: int | None = None, max_items: int | None = None):
    """A message field with its documentation and JSON-Schema constraints."""
    meta = {"doc": doc, "minimum": minimum, "maximum": maximum, "exclusiveMinimum": exclusive_minimum,
            "pattern": pattern, "maxLength": max_length, "maxItems": max_items}
    meta = {k: v for k, v in meta.items() if v is not None}
    if factory is not MISSING:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


# --------------------------------------------------------------------------- JSON bytes
def _reject_constant(name: str):
    raise NonFiniteError(f"{name} is not allowed; send finite numbers")


def _finite_float(s: str) -> float:
    x = float(s)
    if not math.isfinite(x):
        raise NonFiniteError(f"number {s} overflows to infinity; send finite numbers")
    return x


_INT_FLOAT_MAX = int(sys.float_info.max)
_FLOAT_MAX_DIGITS = len(str(int(sys.float_info.max)))  # 309: longer integer literals cannot be a finite float


def _finite_int(s: str) -> int:
    """An integer literal that also fits a float (every number of a request may be used as one): beyond
    ±1.8e308 it is NON_FINITE, like ``1e999`` (and Python's 4,300-digit conversion limit is never reached)."""
    if len(s.lstrip("-")) > _FLOAT_MAX_DIGITS:
        raise NonFiniteError(f"integer of {len(s.lstrip('-'))} digits is beyond the float range (±1.8e308); "
                             "send finite numbers")
    v = int(s)
    try:
        float(v)
    except OverflowError:
        raise NonFiniteError(f"integer {s[:24]}... is beyond the float range (±1.8e308); send finite numbers") from None
    return v


def loads_json(data: bytes | bytearray | memoryview | str, *, max_bytes: int | None = None) -> Any:
    """Decode UTF-8 JSON strictly: size limit, no NaN/Infinity literals, no overflowing numbers (floats or
    integers beyond the float range: ``NonFiniteError``)."""
    if isinstance(data, str):
        raw = data.encode("utf-8")
    else:
        raw = bytes(data)
    if max_bytes is not None and len(raw) > max_bytes:
        raise RequestTooLargeError(f"payload of {len(raw)} bytes exceeds the limit of {max_bytes} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MalformedJSONError(f"payload is not UTF-8: {exc}") from None
    try:
        return json.loads(text, parse_constant=_reject_constant, parse_float=_finite_float, parse_int=_finite_int)
    except json.JSONDecodeError as exc:
        raise MalformedJSONError(f"payload is not valid JSON: {exc}") from None
    except RecursionError:
        raise MalformedJSONError("payload nests too deeply") from None
    except NonFiniteError:
        raise
    except (ValueError, OverflowError) as exc:  # e.g. a number literal the decoder cannot convert
        raise MalformedJSONError(f"payload is not valid JSON: {exc}") from None


def dumps_json(obj: Any) -> bytes:
    """Compact UTF-8 JSON (NaN/inf refused)."""
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")
    except ValueError as exc:
        raise NonFiniteError(f"cannot encode a NaN or infinite number: {exc}") from None


# --------------------------------------------------------------------------- conversion
def _bad(path: str, msg: str) -> InvalidMessageError:
    return InvalidMessageError(msg, path=path or "<message>")


def _numbers_ok(v) -> bool:
    """Fast path: a list of finite ints/floats (no bools)."""
    for x in v:
        t = type(x)
        if t is not float and t is not int:
            return False
    try:
        return math.isfinite(math.fsum(v))
    except (OverflowError, ValueError):
        return False


def _check_json(v, path: str, depth: int = 0):
    if depth > _MAX_DEPTH:
        raise _bad(path, f"nests deeper than {_MAX_DEPTH} levels")
    if v is None or isinstance(v, (bool, str)):
        return v
    if isinstance(v, int):
        if not -_INT_FLOAT_MAX <= v <= _INT_FLOAT_MAX:
            raise NonFiniteError(f"integer of {v.bit_length()} bits is beyond the float range (±1.8e308)", path=path)
        return v
    if isinstance(v, float):
        if not math.isfinite(v):
            raise NonFiniteError(f"expected a finite number, got {v!r}", path=path)
        return v
    if isinstance(v, list):
        if _numbers_ok(v):
            return v
        return [_check_json(x, f"{path}[{i}]", depth + 1) for i, x in enumerate(v)]
    if isinstance(v, dict):
        out = {}
        for k, x in v.items():
            if not isinstance(k, str):
                raise _bad(path, f"object keys must be strings, got {k!r}")
            out[k] = _check_json(x, f"{path}.{k}" if path else k, depth + 1)
        return out
    raise _bad(path, f"not a JSON value: {type(v).__name__}")


def _constraints(v, path: str, meta: dict):
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        if "minimum" in meta and v < meta["minimum"]:
            raise _bad(path, f"must be >= {meta['minimum']}, got {v!r}")
        if "exclusiveMinimum" in meta and v <= meta["exclusiveMinimum"]:
            raise _bad(path, f"must be > {meta['exclusiveMinimum']}, got {v!r}")
        if "maximum" in meta and v > meta["maximum"]:
            raise _bad(path, f"must be <= {meta['maximum']}, got {v!r}")
    if isinstance(v, str):
        if "maxLength" in meta and len(v) > meta["maxLength"]:
            raise _bad(path, f"must be at most {meta['maxLength']} characters, got {len(v)}")
        if "pattern" in meta:
            import re

            if not re.fullmatch(meta["pattern"], v):  # full match: "$" alone lets "ab\n" through
                raise _bad(path, f"must match {meta['pattern']}, got {v!r}")
    if isinstance(v, (tuple, list)) and "maxItems" in meta and len(v) > meta["maxItems"]:
        raise _bad(path, f"must have at most {meta['maxItems']} items, got {len(v)}")


def _args(tp):
    return typing.get_args(tp)


def _is_optional(tp) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in _args(tp)


def _convert(tp, v, path: str, meta: dict):
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        opts = [a for a in _args(tp) if a is not type(None)]
        if v is None and type(None) in _args(tp):
            return None
        if len(opts) == 1:
            return _convert(opts[0], v, path, meta)
        raise TypeError(f"unsupported union {tp}")  # pragma: no cover - not used by the messages
    if tp is Any:
        return _check_json(v, path)
    if origin is Literal:
        if v not in _args(tp) or isinstance(v, bool):
            raise _bad(path, f"expected one of {', '.join(map(repr, _args(tp)))}, got {v!r}")
        return v
    if tp is bool:
        if not isinstance(v, bool):
            raise _bad(path, f"expected true or false, got {v!r}")
        return v
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise _bad(path, f"expected an integer, got {v!r}")
        _constraints(v, path, meta)
        return v
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise _bad(path, f"expected a number, got {v!r}")
        try:
            x = float(v)
        except OverflowError:  # an int beyond the float range (a dict built in code; loads_json refuses them)
            x = math.inf
        if not math.isfinite(x):
            raise NonFiniteError("expected a finite number, got " + (f"an integer of {v.bit_length()} bits"
                                                                     if isinstance(v, int) else repr(v)), path=path)
        _constraints(x, path, meta)
        return x
    if tp is str:
        if not isinstance(v, str):
            raise _bad(path, f"expected a string, got {v!r}")
        _constraints(v, path, meta)
        return v
    if origin is tuple:
        if not isinstance(v, (list, tuple)):
            raise _bad(path, f"expected a list, got {type(v).__name__}")
        _constraints(v, path, meta)
        (inner, _ell) = _args(tp)
        if inner is float and _numbers_ok(v):
            return tuple(map(float, v))
        return tuple(_convert(inner, x, f"{path}[{i}]", {}) for i, x in enumerate(v))
    if origin is dict:
        if not isinstance(v, dict):
            raise _bad(path, f"expected an object, got {type(v).__name__}")
        kt, vt = _args(tp)
        out = {}
        for k, x in v.items():
            if not isinstance(k, str):
                raise _bad(path, f"object keys must be strings, got {k!r}")
            if "pattern" in meta:
                _constraints(k, f"{path}.{k}", {"pattern": meta["pattern"]})
            out[k] = _convert(vt, x, f"{path}.{k}", {})
        return out
    if isinstance(tp, type) and issubclass(tp, Message):
        return tp.from_dict(v, path=path)
    raise TypeError(f"unsupported field type {tp}")  # pragma: no cover


def _to_json(v):
    if isinstance(v, Message):
        return v.to_dict()
    if isinstance(v, tuple):
        if all(type(x) in (float, int, str) for x in v):
            return list(v)
        return [_to_json(x) for x in v]
    if isinstance(v, dict):
        return {k: _to_json(x) for k, x in v.items()}
    return v


def _schema_of(tp, meta: dict, defs: dict) -> dict:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        opts = [a for a in _args(tp) if a is not type(None)]
        inner = _schema_of(opts[0], meta, defs)
        return {"anyOf": [inner, {"type": "null"}]}
    s: dict = {}
    if tp is Any:
        s = {}
    elif origin is Literal:
        s = {"enum": list(_args(tp))}
    elif tp is bool:
        s = {"type": "boolean"}
    elif tp is int:
        s = {"type": "integer"}
    elif tp is float:
        s = {"type": "number"}
    elif tp is str:
        s = {"type": "string"}
    elif origin is tuple:
        s = {"type": "array", "items": _schema_of(_args(tp)[0], {}, defs)}
    elif origin is dict:
        s = {"type": "object", "additionalProperties": _schema_of(_args(tp)[1], {}, defs)}
        if "pattern" in meta:
            s["propertyNames"] = {"pattern": meta["pattern"]}
    elif isinstance(tp, type) and issubclass(tp, Message):
        defs.setdefault(tp.__name__, None)
        if defs[tp.__name__] is None:
            defs[tp.__name__] = tp._object_schema(defs)
        return {"$ref": f"#/$defs/{tp.__name__}"}
    for k in ("minimum", "maximum", "exclusiveMinimum", "pattern", "maxLength", "maxItems"):
        if k in meta and not (k == "pattern" and origin is dict):
            s[k] = meta[k]
    return s


# --------------------------------------------------------------------------- base
@dataclass(frozen=True, kw_only=True)
class Message:
    """Base of the wire messages: strict ``from_dict`` / ``to_dict`` and a generated JSON Schema."""

    SCHEMA: ClassVar[str | None] = None

    def __post_init__(self):
        self._check()

    def _check(self):
        """Cross-field validation (raise :class:`InvalidMessageError`)."""

    @classmethod
    def _hints(cls) -> dict:
        cache = cls.__dict__.get("_hints_cache")
        if cache is None:
            cache = typing.get_type_hints(cls)
            type.__setattr__(cls, "_hints_cache", cache)
        return cache

    @classmethod
    def from_dict(cls, d, *, path: str = ""):
        """Parse a decoded JSON object strictly."""
        if not isinstance(d, dict):
            raise _bad(path, f"expected a JSON object ({cls.__name__}), got {type(d).__name__}")
        hints = cls._hints()
        flds = {f.name: f for f in dataclasses.fields(cls)}
        if cls.SCHEMA is not None:
            got = d.get("schema", MISSING)
            if got is MISSING:
                raise SchemaVersionError(f"missing 'schema'; expected {cls.SCHEMA!r}", path=path or "schema")
            if got != cls.SCHEMA:
                base = cls.SCHEMA.rsplit("/", 1)[0]
                hint = (f"this service speaks {cls.SCHEMA!r}" if isinstance(got, str) and got.startswith(base + "/")
                        else f"expected {cls.SCHEMA!r}")
                raise SchemaVersionError(f"schema {got!r} is not supported; {hint}",
                                         path=f"{path}.schema" if path else "schema")
        unknown = [k for k in d if k not in flds and not (k == "schema" and cls.SCHEMA is not None)]
        if unknown:
            raise _bad(path, f"unknown key(s) {', '.join(map(repr, unknown))}; allowed: {', '.join(flds)}")
        kw = {}
        for name, f in flds.items():
            sub = f"{path}.{name}" if path else name
            if name not in d:
                if f.default is MISSING and f.default_factory is MISSING:
                    raise _bad(sub, "missing required key")
                continue
            v = d[name]
            if v is None and not _is_optional(hints[name]):
                raise _bad(sub, "must not be null")
            kw[name] = _convert(hints[name], v, sub, dict(f.metadata))
        try:
            return cls(**kw)
        except InvalidMessageError as exc:
            if path and not exc.path.startswith(path):
                raise type(exc)(str(exc.args[0]).split(": ", 1)[-1], path=f"{path}.{exc.path}") from None
            raise

    def to_dict(self) -> dict:
        """Plain JSON-able dict; optional fields that are None are left out."""
        out = {"schema": self.SCHEMA} if self.SCHEMA is not None else {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is None:
                continue
            out[f.name] = _to_json(v)
        return out

    def to_json(self) -> bytes:
        return dumps_json(self.to_dict())

    @classmethod
    def from_json(cls, data, *, max_bytes: int | None = None):
        """Decode bytes and parse strictly (see :func:`loads_json`)."""
        return cls.from_dict(loads_json(data, max_bytes=max_bytes))

    @classmethod
    def _object_schema(cls, defs: dict) -> dict:
        hints = cls._hints()
        props, required = {}, []
        if cls.SCHEMA is not None:
            props["schema"] = {"const": cls.SCHEMA, "description": "message type and version"}
            required.append("schema")
        for f in dataclasses.fields(cls):
            s = _schema_of(hints[f.name], dict(f.metadata), defs)
            if "doc" in f.metadata:
                s = {**s, "description": f.metadata["doc"]}
            if f.default is not MISSING and f.default is not None:
                s["default"] = _to_json(f.default)
            props[f.name] = s
            if f.default is MISSING and f.default_factory is MISSING:
                required.append(f.name)
        doc = (cls.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ")
        return {"type": "object", "title": cls.__name__, "description": doc, "properties": props,
                "required": required, "additionalProperties": False}

    @classmethod
    def json_schema(cls) -> dict:
        """JSON Schema (draft 2020-12) of this message, generated from the dataclass fields."""
        defs: dict = {}
        s = cls._object_schema(defs)
        head = {"$schema": "https://json-schema.org/draft/2020-12/schema"}
        if cls.SCHEMA is not None:
            head["$id"] = cls.SCHEMA
        out = {**head, **s}
        if defs:
            out["$defs"] = defs
        return out


def _ids(doc: str, **kw):
    return F(doc, pattern=_ID, max_length=MAX_ID_LEN, **kw)


# --------------------------------------------------------------------------- messages
@dataclass(frozen=True, kw_only=True)
class PlanOptions(Message):
    """Options of a plan request."""

    timeout_s: float | None = F("[s] planning time budget; null = the service's default_timeout_s; at most max_timeout_s",
                                None, exclusive_minimum=0)
    publish: bool = F("publish the trajectories and roles on the team's keys when the plan succeeds", True)
    include_trajectory: bool = F("include the trajectory document in the reply (false: summary only)", True)
    planner: dict[str, Any] = F("planner parameter overrides (PlannerParams names, e.g. n_support); merged over "
                                "the scenario's parameters.planner; names are checked by the planner",
                                factory=dict, pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")
    t0: float | None = F("[s] time origin of the trajectory on the team clock (copied to AgentTrajectory.t0); "
                         "null = trackers start it on receipt", None)
    refine: bool = F("refine every ground agent's GP trajectory into a unicycle trajectory (x, y, θ, v, ω)(t) from "
                     "its start heading (CasADi, SPEC §7.4): the document gets a 'refined' section and each "
                     "successfully refined agent's AgentTrajectory carries theta and omega (docs/trajectory.md)",
                     False)


@dataclass(frozen=True, kw_only=True)
class PlanRequest(Message):
    """A planning request: a bundled scenario name (or a scenario path in an allowed folder) or an inline scenario."""

    SCHEMA: ClassVar[str] = "tvf.plan_request/1"
    request_id: str | None = _ids("client-chosen id echoed in the reply; null = the service makes one", default=None)
    scenario: str | None = F("bundled scenario name (e.g. ch5_gp_case1) or a scenario file path inside an allowed "
                             "map folder", None, max_length=4096)
    inline: JsonObject | None = F("inline scenario document (schema tvf.scenario/1, see docs/scenarios.md); a "
                                  "world.map reference must name a bundled map or a file in an allowed folder, or "
                                  "a key of 'maps'", None)
    maps: dict[str, JsonObject] | None = F("only with 'inline': map data for its world.map reference, sent by the "
                                           "client instead of a path of its machine: reference -> tvf.grid/1 "
                                           "object {schema, resolution, origin, width, height, encoding, data} "
                                           "(docs/wire.md)", None, max_items=8)
    team: str | None = _ids("team id used for the publish keys; null = the scenario's name", default=None)
    options: PlanOptions = F("plan options", factory=PlanOptions)

    def _check(self):
        if (self.scenario is None) == (self.inline is None):
            raise _bad("scenario", "give exactly one of 'scenario' (a name or path) and 'inline' (a document)")
        if self.maps is not None and self.inline is None:
            raise _bad("maps", "map data goes with an 'inline' scenario (its world.map reference)")


@dataclass(frozen=True, kw_only=True)
class PlanReply(Message):
    """The outcome of a plan request (also carried, for unsuccessful statuses, inside an ErrorReply's ``result``)."""

    SCHEMA: ClassVar[str] = "tvf.plan_reply/1"
    request_id: str = _ids("the request's id (or the one the service made)")
    planner_id: str = _ids("id of the planner service that answered")
    plan_id: str = _ids("unique id of this plan (also on the published AgentTrajectory / RoleAssignment)")
    team: str = _ids("team id used for the publish keys")
    scenario: str = F("scenario name", max_length=256)
    status: Literal["SUCCEEDED", "NOT_CONVERGED", "IN_COLLISION", "TIMED_OUT", "CANCELLED", "NO_PATH"] = F("solver outcome")
    agents: tuple[str, ...] = F("agent ids of the team, in scenario order", factory=tuple)
    iterations: int = F("[-] optimiser iterations", 0, minimum=0)
    solve_time_s: float = F("[s] time spent in the planner", 0.0, minimum=0)
    service_time_s: float = F("[s] time from receiving the query to sending the reply, solve time included", 0.0,
                              minimum=0)
    min_clearance_m: float | None = F("[m] smallest body clearance to obstacles along the dense trajectory", None)
    message: str = F("human-readable summary", "")
    published: bool = F("whether trajectories and roles were published on the team's keys", False)
    roles: dict[str, str] = F("agent id -> role (e.g. L1, L2, F1)", factory=dict, pattern=_ID)
    trajectory: JsonObject | None = F("the tvf.trajectory/1 document (same content as traj.json); null when "
                                      "options.include_trajectory is false", None)

    def _check(self):
        if self.trajectory is not None:
            check_trajectory_document(self.trajectory, path="trajectory")


@dataclass(frozen=True, kw_only=True)
class ErrorReply(Message):
    """Error payload sent with ``reply_err``: a stable code and name (docs/wire.md) and a message that says how to fix it."""

    SCHEMA: ClassVar[str] = "tvf.error/1"
    code: int = F("stable error code: 0xx request, 1xx tracker, 2xx planner", minimum=0, maximum=999)
    name: str = F("stable error name, e.g. UNKNOWN_SCENARIO", pattern=r"^[A-Z][A-Z0-9_]*$", max_length=64)
    message: str = F("what is wrong and how to fix it", max_length=16384)
    request_id: str | None = _ids("the request's id when it could be read", default=None)
    planner_id: str | None = _ids("id of the planner service that answered", default=None)
    result: PlanReply | None = F("for unsuccessful plans (2xx PLAN_*): the full result, trajectories included", None)


@dataclass(frozen=True, kw_only=True)
class CancelRequest(Message):
    """Cancel a plan request (query payload on ``…/planners/<id>/cancel``): the queued or running request with
    this ``request_id`` stops within one block of world building or one optimiser iteration (PLAN_CANCELLED)."""

    SCHEMA: ClassVar[str] = "tvf.cancel/1"
    request_id: str = _ids("the plan request's request_id (clients make it unique: server.client uses req_<uuid>)")


@dataclass(frozen=True, kw_only=True)
class CancelReply(Message):
    """Answer to a :class:`CancelRequest`."""

    SCHEMA: ClassVar[str] = "tvf.cancel_reply/1"
    request_id: str = _ids("the request_id the cancel named")
    planner_id: str = _ids("planner service that answered")
    cancelled: int = F("[-] running requests with that id now cancelled (0: none; one with that id that arrived "
                       "before the cancel and still waits in the queue is cancelled when it starts)", 0, minimum=0)


@dataclass(frozen=True, kw_only=True)
class AgentTrajectory(Message):
    """One agent's planned trajectory: support times and states ``[p; v]`` (GP-interpolate between them), or with
    ``theta, omega`` a refined unicycle trajectory (exact arcs of the held controls between them)."""

    SCHEMA: ClassVar[str] = "tvf.agent_trajectory/1"
    team: str = _ids("team id")
    agent: str = _ids("agent id")
    plan_id: str = _ids("plan this trajectory belongs to")
    planner_id: str = _ids("planner service that made it")
    stamp: float = F("[s] wall-clock (Unix) time of publication; the newest stamp wins (within a plan the higher "
                     "generation wins: a replanned generation keeps its plan's stamp, and so its time origin)",
                     minimum=0)
    role: str | None = _ids("role the agent plays (e.g. L1)", default=None)
    t0: float | None = F("[s] time origin on the team clock; null = start on receipt", None)
    generation: int = F("[-] replan generation of the plan (0: as planned); a higher one replaces a lower one of "
                        "the same plan (ties: the higher planner_id)", 0, minimum=0)
    switch_t: float | None = F("[s] trajectory time from which this generation differs from the previous one (it "
                               "equals it before); null for generation 0", None)
    t: tuple[float, ...] = F("[s] support times, strictly increasing, at least 2")
    x: tuple[float, ...] = F("[m] x positions at the support times")
    y: tuple[float, ...] = F("[m] y positions")
    z: tuple[float, ...] | None = F("[m] z positions (3-D trajectories only)", None)
    vx: tuple[float, ...] = F("[m/s] x velocities")
    vy: tuple[float, ...] = F("[m/s] y velocities")
    vz: tuple[float, ...] | None = F("[m/s] z velocities (3-D trajectories only)", None)
    theta: tuple[float, ...] | None = F("[rad] heading at the support times (refined unicycle trajectories only: "
                                        "then v_k = vx_k cos θ_k + vy_k sin θ_k and omega_k hold on [t_k, t_k+1) "
                                        "and the pose follows their exact arc, no GP interpolation)", None)
    omega: tuple[float, ...] | None = F("[rad/s] turn rate held on [t_k, t_k+1) (with theta)", None)

    def _check(self):
        n = len(self.t)
        if n < 2:
            raise _bad("t", f"needs at least two support times, got {n}")
        for k in ("x", "y", "vx", "vy", "z", "vz", "theta", "omega"):
            v = getattr(self, k)
            if v is not None and len(v) != n:
                raise _bad(k, f"has {len(v)} entries, expected {n} (one per support time)")
        if (self.z is None) != (self.vz is None):
            raise _bad("z", "z and vz go together")
        if (self.theta is None) != (self.omega is None):
            raise _bad("theta", "theta and omega go together (a refined unicycle trajectory)")
        if self.theta is not None and self.z is not None:
            raise _bad("theta", "theta/omega describe a ground (2-D) unicycle trajectory; drop z and vz")
        if any(b <= a for a, b in zip(self.t, self.t[1:])):
            raise _bad("t", "support times must be strictly increasing")

    @classmethod
    def from_entry(cls, entry: dict, *, team: str, agent: str, plan_id: str, planner_id: str, stamp: float,
                   t0: float | None = None) -> "AgentTrajectory":
        """Build from one agent's entry of a tvf.trajectory/1 document (``planner.Trajectory.to_dict`` form), or
        from :meth:`refined_entry` of its ``refined`` entry (with ``theta, omega``)."""
        kw = {k: entry[k] for k in ("t", "x", "y", "vx", "vy", "z", "vz", "theta", "omega") if k in entry}
        d = {"schema": cls.SCHEMA, "team": team, "agent": agent, "plan_id": plan_id, "planner_id": planner_id,
             "stamp": stamp, **kw}
        if entry.get("role") is not None:
            d["role"] = entry["role"]
        if t0 is not None:
            d["t0"] = t0
        return cls.from_dict(d)

    def entry(self) -> dict:
        """The ``planner.Trajectory.to_dict`` form (``t, x, y, [z], vx, vy, [vz], [role]``)."""
        d = {"t": list(self.t), "x": list(self.x), "y": list(self.y)}
        if self.z is not None:
            d["z"] = list(self.z)
        d["vx"], d["vy"] = list(self.vx), list(self.vy)
        if self.vz is not None:
            d["vz"] = list(self.vz)
        if self.theta is not None:
            d["theta"], d["omega"] = list(self.theta), list(self.omega)
        if self.role is not None:
            d["role"] = self.role
        return d

    @staticmethod
    def refined_entry(refined: dict, role: str | None = None) -> dict:
        """A document's ``refined.<id>`` entry (``t, x, y, theta, v, omega``) as an agent entry for
        :meth:`from_entry`: ``t, x, y``, ``vx, vy = v (cos θ, sin θ)``, ``theta, omega`` [, ``role``]."""
        th, v = refined["theta"], refined["v"]
        if not isinstance(th, list) or not isinstance(v, list) or len(th) != len(v):
            raise _bad("refined", "theta and v must be lists of the same length")
        d = {"t": refined["t"], "x": refined["x"], "y": refined["y"],
             "vx": [s * math.cos(a) for s, a in zip(v, th)], "vy": [s * math.sin(a) for s, a in zip(v, th)],
             "theta": th, "omega": refined["omega"]}
        if role is not None:
            d["role"] = role
        return d

    def to_planner_trajectory(self):
        """A :class:`planner.Trajectory` (``sample(t)`` for the controllers' Reference protocol); a refined
        trajectory (``theta``) is a :class:`controllers.reference.UnicycleReference` instead (exact arcs, with
        ``sample_heading``)."""
        if self.theta is not None:
            from controllers.reference import UnicycleReference

            v = [a * math.cos(th) + b * math.sin(th) for a, b, th in zip(self.vx, self.vy, self.theta)]
            return UnicycleReference(t=self.t, x=self.x, y=self.y, theta=self.theta, v=v, omega=self.omega)
        from planner.trajectory import Trajectory

        return Trajectory.from_dict(self.agent, self.entry())


@dataclass(frozen=True, kw_only=True)
class RoleAssignment(Message):
    """Which agent plays which role (E-CARGO GRA result), published per team; the newest stamp wins."""

    SCHEMA: ClassVar[str] = "tvf.roles/1"
    team: str = _ids("team id")
    plan_id: str = _ids("plan the roles belong to")
    planner_id: str = _ids("planner service (or role engine) that assigned them")
    stamp: float = F("[s] wall-clock (Unix) time of publication", minimum=0)
    generation: int = F("[-] increases with every reassignment of the same plan (agent failed or left)", 0, minimum=0)
    roles: dict[str, str] = F("agent id -> role (e.g. L1, L2, F1)", pattern=_ID)
    leaders: tuple[str, ...] = F("agents that follow a planned trajectory (leaders), in role order", factory=tuple)
    formation: str | None = F("formation name", None, max_length=256)

    def _check(self):
        for a in self.leaders:
            if a not in self.roles:
                raise _bad("leaders", f"leader {a!r} has no role in 'roles'")


@dataclass(frozen=True, kw_only=True)
class RobotState(Message):
    """A robot's state as a tracker publishes it (world frame)."""

    SCHEMA: ClassVar[str] = "tvf.robot_state/1"
    agent: str = _ids("agent id")
    team: str | None = _ids("team id", default=None)
    t: float = F("[s] time on the team clock (simulated time in the simulator)")
    stamp: float = F("[s] wall-clock (Unix) time of publication", minimum=0)
    x: float = F("[m] position x")
    y: float = F("[m] position y")
    z: float = F("[m] position z (height; 0 for ground robots)", 0.0)
    yaw: float = F("[rad] heading θ")
    vx: float = F("[m/s] velocity x (world frame)", 0.0)
    vy: float = F("[m/s] velocity y (world frame)", 0.0)
    vz: float = F("[m/s] velocity z", 0.0)
    yaw_rate: float = F("[rad/s] turn rate ω", 0.0)
    role: str | None = _ids("role the agent currently plays", default=None)
    mode: str | None = F("tracker mode, e.g. tracking, holding, stopped", None, max_length=64)


# --------------------------------------------------------------------------- team formation (trackers, SPEC §5–§6)
_GAP_STATES = ("clear", "shaping", "expanding", "impassable")


@dataclass(frozen=True, kw_only=True)
class LidarScan(Message):
    """One LiDAR scan of a ground robot and the pose it was taken at (world frame), published at the LiDAR rate."""

    SCHEMA: ClassVar[str] = "tvf.scan/1"
    agent: str = _ids("agent id of the scanning robot")
    team: str | None = _ids("team id", default=None)
    t: float = F("[s] team-clock time at which the scan was taken")
    stamp: float = F("[s] wall-clock (Unix) time of publication", minimum=0)
    x: float = F("[m] sensor position x at the scan (world frame)")
    y: float = F("[m] sensor position y at the scan")
    yaw: float = F("[rad] robot heading at the scan")
    angle_min: float = F("[rad] angle of beam 0 relative to the heading: beam k points at yaw + angle_min + "
                         "k·angle_increment (world frame, counter-clockwise)", 0.0)
    angle_increment: float = F("[rad] angle between consecutive beams", exclusive_minimum=0)
    range_min: float = F("[m] shorter returns are not reported (null)", 0.0, minimum=0)
    range_max: float = F("[m] farther targets are not reported (null)", exclusive_minimum=0)
    ranges: tuple[float | None, ...] = F("[m] one range per beam, null = no return within [range_min, range_max] "
                                         "(returns off the teammates' bodies, where the tracker placed them, are left out)",
                                         max_items=4096)

    def _check(self):
        if not self.ranges:
            raise _bad("ranges", "needs at least one beam")
        if len(self.ranges) > 4096:
            raise _bad("ranges", f"must have at most 4096 items, got {len(self.ranges)}")
        if self.range_max <= self.range_min:
            raise _bad("range_max", f"must exceed range_min ({self.range_min}), got {self.range_max}")
        if len(self.ranges) * self.angle_increment > 2 * math.pi + 1e-6:
            raise _bad("angle_increment", f"{len(self.ranges)} beams × {self.angle_increment} rad exceed a full turn")
        if any(r is not None and r < 0 for r in self.ranges):
            raise _bad("ranges", "ranges must be >= 0 (null for no return)")

    @classmethod
    def from_dict(cls, d, *, path: str = ""):
        """Strict parse; ``ranges`` (hundreds of numbers or nulls) is checked in one pass instead of per item."""
        r = d.get("ranges") if isinstance(d, dict) else None
        if isinstance(r, list) and r and all(x is None or type(x) is float or type(x) is int for x in r):
            vals = [x for x in r if x is not None]
            if not vals or _numbers_ok(vals):
                m = super().from_dict({**d, "ranges": [0.0]}, path=path)
                return dataclasses.replace(m, ranges=tuple(None if x is None else float(x) for x in r))
        return super().from_dict(d, path=path)

    @classmethod
    def of(cls, *, agent: str, t: float, stamp: float, pose, ranges, spec, team: str | None = None,
           decimals: int = 4) -> "LidarScan":
        """From a ``maps.raycast`` scan: ``pose`` (x, y, yaw), ``ranges`` (n_beams,) with ``inf`` for no return,
        ``spec`` a :class:`maps.raycast.LidarSpec`; ranges rounded to ``decimals`` (0.1 mm)."""
        rr = tuple(None if not math.isfinite(r) else round(float(r), decimals) for r in list(ranges))
        x, y, yaw = (float(v) for v in pose)
        return cls(agent=agent, team=team, t=float(t), stamp=float(stamp), x=x, y=y, yaw=yaw,
                   angle_increment=float(spec.angle_increment), range_min=float(spec.range_min),
                   range_max=float(spec.range_max), ranges=rr)

    def points(self):
        """(K, 2) numpy array of the returns in the world frame (beam order kept)."""
        import numpy as np

        r = np.array([np.inf if v is None else v for v in self.ranges], dtype=float)
        k = np.flatnonzero(np.isfinite(r))
        ang = self.yaw + self.angle_min + k * self.angle_increment
        return np.column_stack([self.x + r[k] * np.cos(ang), self.y + r[k] * np.sin(ang)])


@dataclass(frozen=True, kw_only=True)
class LegEntry(Message):
    """One leg of a planned sequence (docs/trajectory.md, ``legs[k]``): who leads it and when it runs."""

    index: int = F("[-] k, 0-based, in planning order", minimum=0)
    kind: str = F("goal | reference | point | agent_goals", "goal", max_length=32)
    t_start: float | None = F("[s] start of the leg on the trajectories' clock (relative to t0); null = not planned", None)
    t_end: float | None = F("[s] end of the leg on the trajectories' clock; null = not planned", None)
    leaders: tuple[str, ...] = F("agents planned in this leg (plan's agent ids), role order", factory=tuple)
    roles: dict[str, str] = F("agent id -> role in this leg (L1.. planned, F1.. following)", factory=dict, pattern=_ID)
    goal: tuple[float, ...] | None = F("[m] formation-centre target at the leg's end (x, y); null for agent goals", None)

    def _check(self):
        if self.goal is not None and len(self.goal) != 2:
            raise _bad("goal", f"expected [x, y], got {len(self.goal)} numbers")
        if self.t_start is not None and self.t_end is not None and self.t_end < self.t_start:
            raise _bad("t_end", f"must not be before t_start ({self.t_start}), got {self.t_end}")
        for a in self.leaders:
            if a not in self.roles:
                raise _bad("leaders", f"leader {a!r} has no role in 'roles'")


@dataclass(frozen=True, kw_only=True)
class TeamLegs(Message):
    """The leg schedule of a team's plan (which agents lead when), published with the trajectories; newest stamp wins."""

    SCHEMA: ClassVar[str] = "tvf.legs/1"
    team: str = _ids("team id")
    plan_id: str = _ids("plan the legs belong to (the AgentTrajectory / RoleAssignment plan_id)")
    planner_id: str = _ids("planner service that made the plan")
    stamp: float = F("[s] wall-clock (Unix) time of publication (the same as the plan's trajectories)", minimum=0)
    t0: float | None = F("[s] time origin on the team clock (as AgentTrajectory.t0); null = the stamp on the team clock",
                         None)
    legs: tuple[LegEntry, ...] = F("the legs in order (docs/trajectory.md legs[k])", max_items=10000)
    generation: int = F("[-] replan generation of the plan the schedule belongs to (0: as planned; a replan that moves "
                        "later legs republishes the schedule with its trajectories' generation)", 0, minimum=0)

    def _check(self):
        if not self.legs:
            raise _bad("legs", "needs at least one leg")
        last = -math.inf
        for k, leg in enumerate(self.legs):
            if leg.index != k:
                raise _bad(f"legs[{k}].index", f"legs must be in order 0..n-1, got index {leg.index} at position {k}")
            if leg.t_start is not None:
                if leg.t_start < last - 1e-9:
                    raise _bad(f"legs[{k}].t_start", "legs must not start before the previous one")
                last = leg.t_start

    @classmethod
    def from_document(cls, doc: dict, *, team: str, plan_id: str, planner_id: str, stamp: float,
                      t0: float | None = None) -> "TeamLegs | None":
        """The schedule of a ``tvf.trajectory/1`` document's ``legs`` (None when it has none: a one-leg plan of an
        older planner; trackers then use the roles message alone)."""
        legs = doc.get("legs") if isinstance(doc, dict) else None
        if not legs:
            return None
        out = []
        for k, lg in enumerate(legs):
            g = lg.get("goal")
            out.append(LegEntry(index=k, kind=str(lg.get("kind") or "goal")[:32],
                                t_start=None if lg.get("t_start") is None else float(lg["t_start"]),
                                t_end=None if lg.get("t_end") is None else float(lg["t_end"]),
                                leaders=tuple(lg.get("leaders") or ()), roles=dict(lg.get("roles") or {}),
                                goal=None if g is None else tuple(float(v) for v in g)))
        return cls(team=team, plan_id=plan_id, planner_id=planner_id, stamp=float(stamp), t0=t0, legs=tuple(out))

    def leg_at(self, tau: float) -> int:
        """Index of the leg running at ``tau`` [s] on the trajectories' clock: the last planned leg with
        ``t_start <= tau`` (leg 0 before the start, the last planned leg after the end)."""
        k = 0
        for leg in self.legs:
            if leg.t_start is None:
                break
            if leg.t_start <= tau + 1e-9:
                k = leg.index
            else:
                break
        return k


@dataclass(frozen=True, kw_only=True)
class FormationState(Message):
    """The formation decision of one tracker's supervisor replica (leaders, offsets, shaping, ζ), at the scan rate."""

    SCHEMA: ClassVar[str] = "tvf.formation_state/1"
    team: str = _ids("team id")
    agent: str = _ids("agent whose tracker made the decision (the coordinator: lowest id publishing)")
    plan_id: str | None = _ids("plan the decision belongs to", default=None)
    stamp: float = F("[s] wall-clock (Unix) time of publication", minimum=0)
    t: float = F("[s] team-clock time of the supervisor step")
    seq: int = F("[-] supervisor step counter of the publisher", 0, minimum=0)
    leg: int | None = F("[-] active leg of the plan's schedule (tvf.legs/1); null = no schedule", None, minimum=0)
    leg_start: float | None = F("[s] team time at which the active leg began: its planned pieces play from here "
                                "(t0 + t_start, later when the team reached the previous goal late)", None)
    goal_index: int = F("[-] index of the current team goal (= number of goals when all are reached)", 0, minimum=0)
    goal: tuple[float, ...] | None = F("[m] current goal of the formation centre (x, y); null = none", None)
    leaders: tuple[str, ...] = F("agents that lead now (track their planned piece)", factory=tuple)
    offsets: dict[str, tuple[float, ...]] = F("[m] agent -> desired offset (dx, dy) from the formation centre now "
                                               "(shaped / blended / rotated; 0 for agents tracking the centre)",
                                               factory=dict, pattern=_ID)
    neighbours: dict[str, tuple[str, ...]] = F("agent -> agents it receives from (followers; a_ij = 1)", factory=dict,
                                               pattern=_ID)
    centre: tuple[float, ...] = F("[m] formation centre used for the decision (x, y)")
    heading: float = F("[rad] direction of travel used for the decision")
    shape_heading: float | None = F("[rad] travel heading the shaped offsets refer to (frozen at the gap's detection "
                                    "while shaping); null = heading", None)
    state: Literal["clear", "shaping", "expanding", "impassable"] = F("gap shaper state (SPEC §5.2)", "clear")
    W: float | None = F("[m] width of the passage the path uses; null = nothing constrains the formation", None)
    scale: float = F("[1] s_f, scale of the leader–leader edge (1 = nominal)", 1.0)
    zeta: float | None = F("[1] ζ of the current blend segment (formation sets, SPEC §6); null without a set", None)
    zeta_total: float | None = F("[1] 1 in the widest formation, 0 in the narrowest; null without a set", None)
    member: int | None = F("[-] blend segment: offsets = ζ·F_member + (1-ζ)·F_member+1; null without a set", None,
                           minimum=0)
    member_name: str | None = F("name of the formation F_member", None, max_length=256)
    height: float | None = F("[m] commanded quadrotor height (function of ζ); null = the agents' own", None)
    impassable: bool = F("the passage ahead is too narrow for this formation (set): re-plan", False)
    done: bool = F("all team goals reached", False)

    def _check(self):
        if len(self.centre) != 2:
            raise _bad("centre", f"expected [x, y], got {len(self.centre)} numbers")
        if self.goal is not None and len(self.goal) != 2:
            raise _bad("goal", f"expected [x, y], got {len(self.goal)} numbers")
        for a, o in self.offsets.items():
            if len(o) != 2:
                raise _bad(f"offsets.{a}", f"expected [dx, dy], got {len(o)} numbers")
        for a in self.leaders:
            if a not in self.offsets:
                raise _bad("leaders", f"leader {a!r} has no entry in 'offsets'")


@dataclass(frozen=True, kw_only=True)
class CentreEstimate(Message):
    """A tracker's own estimate of the formation centre and the leader choice it holds (SPEC §5.3, decentralised)."""

    SCHEMA: ClassVar[str] = "tvf.centre_estimate/1"
    agent: str = _ids("agent id")
    team: str | None = _ids("team id", default=None)
    t: float = F("[s] team-clock time of the estimate")
    stamp: float = F("[s] wall-clock (Unix) time of publication", minimum=0)
    estimate: tuple[float, ...] = F("[m] the agent's estimate x̃_ci of the formation centre (x, y), (5.6)")
    round: int = F("[-] consensus round: the goal / leg index the leader choice is for", 0, minimum=0)
    origin: str | None = _ids("agent whose leader choice this agent holds (itself until it adopts a better one)",
                              default=None)
    choice: tuple[str, ...] = F("the held leader choice (slot ids of the scenario's formation)", factory=tuple)
    confidence: float | None = F("[1] C = exp(-D) of the held choice; greater is better", None, minimum=0)

    def _check(self):
        if len(self.estimate) != 2:
            raise _bad("estimate", f"expected [x, y], got {len(self.estimate)} numbers")


MESSAGES: tuple[type[Message], ...] = (PlanRequest, PlanReply, ErrorReply, CancelRequest, CancelReply, AgentTrajectory, RoleAssignment, RobotState,
                                       LidarScan, TeamLegs, FormationState, CentreEstimate)
_BY_SCHEMA = {m.SCHEMA: m for m in MESSAGES}


def parse(data, *, max_bytes: int | None = None) -> Message:
    """Decode any top-level message by its ``schema`` tag."""
    d = loads_json(data, max_bytes=max_bytes)
    if not isinstance(d, dict):
        raise MalformedJSONError("payload must be a JSON object")
    cls = _BY_SCHEMA.get(d.get("schema"))
    if cls is None:
        raise SchemaVersionError(f"unknown schema {d.get('schema')!r}; known: {', '.join(_BY_SCHEMA)}", path="schema")
    return cls.from_dict(d)


def all_json_schemas() -> dict[str, dict]:
    """``schema tag -> JSON Schema`` for every top-level message."""
    return {m.SCHEMA: m.json_schema() for m in MESSAGES}


_ENTRY_KEYS = ("t", "x", "y", "z", "vx", "vy", "vz", "role")


def check_trajectory_document(doc: dict, *, path: str = "trajectory") -> dict:
    """Check a ``tvf.trajectory/1`` document: its schema tag and, under ``agents``, each agent entry
    (``t, x, y, vx, vy`` equal-length finite lists, optional ``z, vz, role``).  Other top-level keys
    belong to the planning layer and are only checked to be finite JSON.  Returns ``{agent: entry}``."""
    _check_json(doc, path)
    if doc.get("schema") != TRAJECTORY_SCHEMA:
        raise SchemaVersionError(f"expected schema {TRAJECTORY_SCHEMA!r}, got {doc.get('schema')!r}",
                                 path=f"{path}.schema")
    agents = doc.get("agents")
    if not isinstance(agents, dict) or not agents:
        raise _bad(f"{path}.agents", "expected a non-empty object agent id -> trajectory entry")
    for aid, e in agents.items():
        p = f"{path}.agents.{aid}"
        import re

        if not re.fullmatch(ID_PATTERN, aid):
            raise _bad(p, f"agent ids must match {ID_PATTERN}")
        if not isinstance(e, dict):
            raise _bad(p, "expected an object")
        unknown = [k for k in e if k not in _ENTRY_KEYS]
        if unknown:
            raise _bad(p, f"unknown key(s) {', '.join(unknown)}; allowed: {', '.join(_ENTRY_KEYS)}")
        for k in ("t", "x", "y", "vx", "vy"):
            if k not in e:
                raise _bad(f"{p}.{k}", "missing required key")
    return agents


if __name__ == "__main__":  # pragma: no cover - `python -m server.schema` prints every JSON Schema
    print(json.dumps(all_json_schemas(), indent=2))
