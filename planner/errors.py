"""Exceptions of the planner layer.

One base (:class:`PlannerError`) and specific subclasses that also inherit
the matching built-in (all input problems are ``ValueError``), so callers may
catch either.  Solver *outcomes* (not converged, in collision, timed out,
cancelled) are not exceptions: they are :class:`planner.PlanResult` statuses.
"""
from __future__ import annotations

__all__ = [
    "PlannerError",
    "PlannerValueError",
    "InvalidParameterError",
    "InvalidProblemError",
    "NonFiniteInputError",
    "InvalidHorizonError",
    "OutsideMapError",
    "StartOutsideMapError",
    "GoalOutsideMapError",
    "InCollisionError",
    "StartInCollisionError",
    "GoalInCollisionError",
]


class PlannerError(Exception):
    """Base of every error raised by :mod:`planner`."""


class PlannerValueError(PlannerError, ValueError):
    """A planner input (problem, parameter) is malformed or out of range."""


class InvalidParameterError(PlannerValueError):
    """A :class:`planner.PlannerParams` field (or a GP-maths argument) is out of range."""


class InvalidProblemError(PlannerValueError):
    """A :class:`planner.PlanProblem` is inconsistent (no agents, duplicate ids, unknown formation agents, bad shapes)."""


class NonFiniteInputError(PlannerValueError):
    """A start, goal, offset or other number is NaN or infinite."""


class InvalidHorizonError(InvalidParameterError):
    """The planning horizon is unusable: total time or time step zero/negative, or too few support states."""


class OutsideMapError(PlannerValueError):
    """A start or goal lies outside the signed distance field's extent."""


class StartOutsideMapError(OutsideMapError):
    """An agent's start lies outside the map."""


class GoalOutsideMapError(OutsideMapError):
    """An agent's goal lies outside the map."""


class InCollisionError(PlannerValueError):
    """A start or goal puts an agent's body inside an obstacle (negative clearance)."""


class StartInCollisionError(InCollisionError):
    """An agent's start is in collision."""


class GoalInCollisionError(InCollisionError):
    """An agent's goal is in collision."""
