"""Service error codes and the one table that maps exceptions to them.

Codes are stable integers in ranges (DESIGN.md §2):

* ``0xx`` request errors — the request is wrong; fix it and send again;
* ``1xx`` tracker errors — reserved for the tracker clients;
* ``2xx`` planner errors — the request was understood but could not be
  planned (bad problem, unsuccessful outcome) or the service failed.

A service error goes back to the client with ``reply_err`` as a
``tvf.error/1`` message ``{code, name, message}`` (:mod:`server.schema`).
:func:`error_code_for` walks an exception's MRO and looks each class *name*
up in :data:`EXCEPTION_CODES`, so errors of the ``maps`` and ``planner``
layers (and their future subclasses) are mapped without importing those
packages here; anything unmapped is ``INTERNAL_ERROR`` (299).  Numbers and
names never change once released; new ones are appended.
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "ErrorCode", "CODES", "BY_NAME", "BY_CODE", "EXCEPTION_CODES", "STATUS_CODES", "error_code_for", "code",
    "ServerError", "RequestError", "MalformedJSONError", "SchemaVersionError", "InvalidMessageError",
    "NonFiniteError", "RequestTooLargeError", "UnknownScenarioError", "MapPathForbiddenError",
    "LimitExceededError", "RequestTooCostlyError", "InvalidIdError", "ServiceBusyError", "ShuttingDownError",
    "PlanOutcomeError", "PlannerInputError", "PlanInterruptedError", "interruption_check", "ConfigError", "TransportError", "MessageError",
]


@dataclass(frozen=True)
class ErrorCode:
    code: int
    """Stable integer code (0xx request, 1xx tracker, 2xx planner)."""
    name: str
    """Stable UPPER_SNAKE name."""
    summary: str
    """What it means and how to fix it (docs/wire.md)."""


CODES: tuple[ErrorCode, ...] = (
    # ---- 0xx request
    ErrorCode(1, "MALFORMED_JSON", "payload is not UTF-8 JSON (or not a JSON object); send one JSON object"),
    ErrorCode(2, "SCHEMA_VERSION", "'schema' missing or not the version this service speaks (e.g. tvf.plan_request/1)"),
    ErrorCode(3, "INVALID_MESSAGE", "unknown key, missing key or wrong type in the message; the message names the field"),
    ErrorCode(4, "NON_FINITE", "NaN or infinite number in the request; send finite numbers"),
    ErrorCode(5, "REQUEST_TOO_LARGE", "payload larger than limits.max_request_bytes"),
    ErrorCode(6, "UNKNOWN_SCENARIO", "no bundled scenario of that name (and not a path in an allowed folder)"),
    ErrorCode(7, "MAP_PATH_FORBIDDEN", "a scenario or map path outside the bundled and configured map folders"),
    ErrorCode(8, "MAP_NOT_FOUND", "a map or scenario file that should exist (in an allowed folder) does not"),
    ErrorCode(9, "INVALID_SCENARIO", "the scenario document is invalid; the message names the field"),
    ErrorCode(10, "START_GOAL_IN_COLLISION", "a start or goal lies in (or within the body radius of) an obstacle"),
    ErrorCode(11, "LIMIT_EXCEEDED", "too many grid cells, support states or agents (see limits in the service config)"),
    ErrorCode(12, "INVALID_ID", "an id (team, agent, planner, request) does not match [A-Za-z0-9_]+"),
    ErrorCode(13, "INVALID_MAP", "a map file exists but cannot be read as a map"),
    ErrorCode(14, "REQUEST_TOO_COSTLY", "the request's estimated work or peak memory (grid cells × obstacle terms, "
                                        "support states × checks, agent pairs × states, memory model) is above the "
                                        "service's cost limits; make the problem smaller"),
    # ---- 1xx tracker (reserved for the tracker clients)
    ErrorCode(100, "TRACKER_ERROR", "a tracker (controller) failed"),
    ErrorCode(101, "STALE_STATE", "a neighbour's state is older than the stale limit"),
    ErrorCode(102, "NO_TRAJECTORY", "no trajectory has been published for this agent"),
    # ---- 2xx planner
    ErrorCode(200, "PLANNER_ERROR", "the planner rejected the problem"),
    ErrorCode(201, "INVALID_PLANNER_PARAMETER", "a planner parameter is unknown or out of range"),
    ErrorCode(202, "INVALID_PROBLEM", "the planning problem is inconsistent"),
    ErrorCode(203, "PLANNER_NON_FINITE", "the planner met a NaN or infinite input"),
    ErrorCode(204, "INVALID_HORIZON", "planning horizon (total time / support states) is unusable"),
    ErrorCode(205, "START_OUTSIDE_MAP", "a start lies outside the signed distance field"),
    ErrorCode(206, "GOAL_OUTSIDE_MAP", "a goal lies outside the signed distance field"),
    ErrorCode(207, "START_IN_COLLISION", "the planner found a start in collision"),
    ErrorCode(208, "GOAL_IN_COLLISION", "the planner found a goal in collision"),
    ErrorCode(210, "PLAN_NOT_CONVERGED", "the optimiser did not converge; the error carries the result"),
    ErrorCode(211, "PLAN_IN_COLLISION", "the optimised trajectory collides; the error carries the result"),
    ErrorCode(212, "PLAN_TIMED_OUT", "the time budget (options.timeout_s, from reception: parsing, world building and "
                                     "planning) ran out; the error carries the result when planning had begun"),
    ErrorCode(213, "PLAN_CANCELLED", "the plan was cancelled (the client's cancel message, or the service shutting "
                                     "down)"),
    ErrorCode(214, "PLAN_NO_PATH", "no collision-free route exists at an agent's body radius (unreachable goal); "
                                   "the message names the agent and where the free space is cut"),
    ErrorCode(220, "ROLE_ASSIGNMENT_FAILED", "role assignment is infeasible (more roles than qualified agents)"),
    ErrorCode(290, "SERVICE_BUSY", "the planner's queue is full; retry later or use another planner"),
    ErrorCode(291, "SHUTTING_DOWN", "the planner is shutting down; use another planner"),
    ErrorCode(299, "INTERNAL_ERROR", "unexpected failure inside the service (a bug); the message says what"),
)
BY_NAME = {c.name: c for c in CODES}
BY_CODE = {c.code: c for c in CODES}

# The one table: exception class name -> error name.  Looked up along the MRO (most specific first).
EXCEPTION_CODES: dict[str, str] = {
    # server (this module)
    "MalformedJSONError": "MALFORMED_JSON",
    "JSONDecodeError": "MALFORMED_JSON",
    "UnicodeDecodeError": "MALFORMED_JSON",
    "SchemaVersionError": "SCHEMA_VERSION",
    "InvalidMessageError": "INVALID_MESSAGE",
    "NonFiniteError": "NON_FINITE",
    "RequestTooLargeError": "REQUEST_TOO_LARGE",
    "UnknownScenarioError": "UNKNOWN_SCENARIO",
    "MapPathForbiddenError": "MAP_PATH_FORBIDDEN",
    "LimitExceededError": "LIMIT_EXCEEDED",
    "RequestTooCostlyError": "REQUEST_TOO_COSTLY",
    "InvalidIdError": "INVALID_ID",
    "ServiceBusyError": "SERVICE_BUSY",
    "ShuttingDownError": "SHUTTING_DOWN",
    # maps.errors
    "CollisionError": "START_GOAL_IN_COLLISION",
    "ScenarioError": "INVALID_SCENARIO",
    "MapFileNotFoundError": "MAP_NOT_FOUND",
    "MapFormatError": "INVALID_MAP",
    "MapValueError": "INVALID_SCENARIO",
    "MapError": "INVALID_SCENARIO",
    # planner.errors
    "StartInCollisionError": "START_IN_COLLISION",
    "GoalInCollisionError": "GOAL_IN_COLLISION",
    "StartOutsideMapError": "START_OUTSIDE_MAP",
    "GoalOutsideMapError": "GOAL_OUTSIDE_MAP",
    "InvalidHorizonError": "INVALID_HORIZON",
    "InvalidParameterError": "INVALID_PLANNER_PARAMETER",
    "NonFiniteInputError": "PLANNER_NON_FINITE",
    "InvalidProblemError": "INVALID_PROBLEM",
    "InCollisionError": "START_IN_COLLISION",
    "OutsideMapError": "START_OUTSIDE_MAP",
    "RoleAssignmentError": "ROLE_ASSIGNMENT_FAILED",
    "RoleInputError": "ROLE_ASSIGNMENT_FAILED",
    "PlannerError": "PLANNER_ERROR",
    # controllers.errors
    "ControllerError": "TRACKER_ERROR",
    # resource exhaustion the cost model did not foresee: the request was too big, not the service broken
    "MemoryError": "REQUEST_TOO_COSTLY",
}

# Unsuccessful PlanResult status -> error name (the error reply carries the result).
STATUS_CODES: dict[str, str] = {
    "NOT_CONVERGED": "PLAN_NOT_CONVERGED",
    "IN_COLLISION": "PLAN_IN_COLLISION",
    "TIMED_OUT": "PLAN_TIMED_OUT",
    "CANCELLED": "PLAN_CANCELLED",
    "NO_PATH": "PLAN_NO_PATH",
}

assert all(v in BY_NAME for v in EXCEPTION_CODES.values()) and all(v in BY_NAME for v in STATUS_CODES.values())


def code(name: str) -> ErrorCode:
    """The :class:`ErrorCode` of a name (KeyError for an unknown name)."""
    return BY_NAME[name]


def error_code_for(exc: BaseException) -> ErrorCode:
    """Map an exception to its :class:`ErrorCode` through :data:`EXCEPTION_CODES` (MRO order); else INTERNAL_ERROR."""
    explicit = getattr(exc, "error_name", None)
    if isinstance(explicit, str) and explicit in BY_NAME:
        return BY_NAME[explicit]
    for cls in type(exc).__mro__:
        name = EXCEPTION_CODES.get(cls.__name__)
        if name is not None:
            return BY_NAME[name]
    return BY_NAME["INTERNAL_ERROR"]


# --------------------------------------------------------------------------- exceptions
class ServerError(Exception):
    """Base of every error raised by :mod:`server`."""


class ConfigError(ServerError, ValueError):
    """The service configuration (file or flags) is invalid; the message names the field."""


class TransportError(ServerError, ConnectionError):
    """Zenoh session could not be opened or a network operation failed."""


class RequestError(ServerError, ValueError):
    """A request is wrong (0xx codes)."""


class MalformedJSONError(RequestError):
    """Payload is not a UTF-8 JSON object."""


class MessageError(RequestError):
    """A message does not follow its schema; ``path`` names the field."""

    def __init__(self, message: str, *, path: str = ""):
        self.path = path
        super().__init__(f"{path}: {message}" if path else message)


class SchemaVersionError(MessageError):
    """``schema`` missing or not the expected ``tvf.<name>/<version>``."""


class InvalidMessageError(MessageError):
    """Unknown key, missing key or wrong type."""


class NonFiniteError(MessageError):
    """NaN or infinite number."""


class RequestTooLargeError(RequestError):
    """Payload larger than the configured limit."""


class UnknownScenarioError(RequestError):
    """No bundled scenario of that name."""


class MapPathForbiddenError(RequestError):
    """A scenario/map path resolves outside the allowed folders."""


class LimitExceededError(RequestError):
    """Grid cells, support states or agents above the configured limits."""


class RequestTooCostlyError(RequestError):
    """The cost model (grid cells × obstacle terms, states × checks, pairs × states, peak memory) refuses it."""


class InvalidIdError(RequestError):
    """An id does not match ``[A-Za-z0-9_]+``."""


class PlannerInputError(ServerError, ValueError):
    """A planner parameter the planning function cannot use; ``error_name`` INVALID_PLANNER_PARAMETER (default) or
    INVALID_HORIZON, as the real planner's errors are mapped."""

    def __init__(self, message: str, error_name: str = "INVALID_PLANNER_PARAMETER"):
        self.error_name = error_name
        super().__init__(message)


class PlanInterruptedError(ServerError, RuntimeError):
    """A request stopped before planning produced a result: ``status`` "TIMED_OUT" (PLAN_TIMED_OUT) or
    "CANCELLED" (PLAN_CANCELLED)."""

    def __init__(self, status: str, message: str):
        self.status = status
        self.error_name = "PLAN_TIMED_OUT" if status == "TIMED_OUT" else "PLAN_CANCELLED"
        super().__init__(message)


def interruption_check(deadline: float | None, cancel, during: str):
    """A ``check`` callable (for :meth:`maps.world.World.sdf` and the like, run between blocks of work) that raises
    :class:`PlanInterruptedError` once ``cancel`` (an Event or anything with ``is_set``, or a callable) is set or
    ``time.monotonic()`` passes ``deadline``; ``during`` says what was being done.  None when there is nothing to
    check."""
    if deadline is None and cancel is None:
        return None
    import time

    is_set = getattr(cancel, "is_set", cancel)

    def check():
        if cancel is not None and is_set():
            raise PlanInterruptedError("CANCELLED", f"cancelled while {during}")
        if deadline is not None and time.monotonic() > deadline:
            raise PlanInterruptedError("TIMED_OUT", f"the time budget ran out while {during}; ask a larger "
                                                    "options.timeout_s, or make the problem smaller")
    return check


class ServiceBusyError(ServerError, RuntimeError):
    """The worker queue is full."""


class ShuttingDownError(ServerError, RuntimeError):
    """The service is stopping."""


class PlanOutcomeError(ServerError, RuntimeError):
    """A plan finished with an unsuccessful status; carries the reply dict (with trajectories) as ``result``."""

    def __init__(self, status: str, message: str, result: dict | None = None):
        self.status = status
        self.result = result
        self.error_name = STATUS_CODES.get(status, "INTERNAL_ERROR")
        super().__init__(message)
