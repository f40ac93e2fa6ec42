"""One results vocabulary (issue 12): status enums and a ``succeeded`` property on every result type.

* :class:`StatusEnum` — the base of every status enum: ``str``-valued, so a status
  compares equal to its string (``PlanStatus.SUCCEEDED == "SUCCEEDED"``), prints as
  its value (``str`` / f-strings / CSV) and serialises as its value in JSON: the CLI
  and file outputs of before keep their exact text.
* :class:`PlanStatus` — planner and refinement outcomes (``planner.PlanStatus`` is
  this class); :class:`SimStatus` — the simulator's end states (lower case, as
  printed today); :class:`AssignmentStatus` — a role assignment.
* :class:`Outcome` — mixin of the result types: ``succeeded`` (bool), defined by
  each result from its ``status`` (and, for the simulator, its convergence), the
  one spelling of success.  The older spellings (``SimResult.ok``,
  ``RefinedTrajectory.success``, ``Assignment.feasible``) stay as they were.
* :class:`Result` — the protocol a consumer may type against: ``status`` and ``succeeded``.
"""
from __future__ import annotations

import enum
from typing import Protocol, runtime_checkable

__all__ = ["StatusEnum", "PlanStatus", "SimStatus", "AssignmentStatus", "Outcome", "Result"]


class StatusEnum(str, enum.Enum):
    """Base of the status enums: members are their string values (``str(s) == s.value``)."""

    def __str__(self) -> str:
        return self.value


class PlanStatus(StatusEnum):
    """Outcome of planning (:func:`planner.plan`) and of refinement (:func:`planner.refine.refine`)."""

    SUCCEEDED = "SUCCEEDED"
    NOT_CONVERGED = "NOT_CONVERGED"
    IN_COLLISION = "IN_COLLISION"
    TIMED_OUT = "TIMED_OUT"
    CANCELLED = "CANCELLED"
    NO_PATH = "NO_PATH"
    """No collision-free route exists at some agent's body radius (the route search proved it)."""


class SimStatus(StatusEnum):
    """End state of a simulation run (``SimResult.status``)."""

    GOAL = "goal"
    """The team reached the goal (held within tolerance)."""
    TIMEOUT = "timeout"
    """The time limit came first."""
    COLLISION = "collision"
    """A collision ended the run."""
    STUCK = "stuck"
    """No progress towards the targets within the stuck window."""
    IMPASSABLE = "impassable"
    """A formation hook reported the way ahead impassable (narrower than the formation can become)."""


class AssignmentStatus(StatusEnum):
    """Outcome of a role assignment (``Assignment.status``)."""

    FEASIBLE = "FEASIBLE"
    """T meets every constraint (Σ_i T = L, Σ_j T ≤ 1, no forbidden pair)."""
    INFEASIBLE = "INFEASIBLE"
    """T violates a constraint."""


class Outcome:
    """Mixin of every result type: ``succeeded`` — the one spelling of success.

    A result class defines ``status`` (a field or property, a :class:`StatusEnum`) and
    overrides :attr:`succeeded` when success is not simply "the status is the success
    member" (:attr:`success_status`).
    """

    __slots__ = ()
    success_status = None
    """The status member that means success (override per class, or override :attr:`succeeded`)."""

    @property
    def succeeded(self) -> bool:
        """True when the outcome is a success."""
        if self.success_status is None:
            raise NotImplementedError(f"{type(self).__name__} must set success_status or override succeeded")
        return self.status == self.success_status


@runtime_checkable
class Result(Protocol):
    """What every result offers: a ``status`` and ``succeeded``."""

    @property
    def status(self) -> StatusEnum: ...

    @property
    def succeeded(self) -> bool: ...
