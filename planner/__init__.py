"""tvf.planner — GPMP2 on GTSAM for leader trajectories (formation + separation factors).

Imports maps, numpy, gtsam (and, in roles.py / refine.py, qpsolvers / casadi).
Public entry point: :func:`plan` on a :class:`PlanProblem`.
"""
from .errors import (GoalInCollisionError, GoalOutsideMapError, InCollisionError, InvalidHorizonError,
                     InvalidParameterError, InvalidProblemError, NonFiniteInputError, OutsideMapError, PlannerError,
                     PlannerValueError, StartInCollisionError, StartOutsideMapError)
from .planner import (FormationComparison, FormationEdge, FormationMember, FormationMetrics, PlanAgent, Planner, PlannerParams,
                      PlanProblem, PlanResult, PlanStatus, compare_formation, dense_check, formation_metrics, horizon,
                      plan, validate)
from .solve import Progress
from .trajectory import Trajectory

__all__ = [
    "PlannerError", "PlannerValueError", "InvalidParameterError", "InvalidProblemError", "NonFiniteInputError",
    "InvalidHorizonError", "OutsideMapError", "StartOutsideMapError", "GoalOutsideMapError", "InCollisionError",
    "StartInCollisionError", "GoalInCollisionError",
    "PlannerParams", "PlanAgent", "FormationEdge", "FormationMember", "PlanProblem", "PlanResult", "PlanStatus", "Planner", "plan",
    "validate", "horizon", "dense_check", "FormationMetrics", "FormationComparison", "formation_metrics",
    "compare_formation", "Progress", "Trajectory",
]
