"""maps.outcome: one status vocabulary, str-valued so every printed / serialised status keeps its text."""
import csv
import io
import json
from dataclasses import dataclass

import pytest

from maps.outcome import AssignmentStatus, Outcome, PlanStatus, Result, SimStatus, StatusEnum


@pytest.mark.parametrize("enum_cls, values", [
    (PlanStatus, ["SUCCEEDED", "NOT_CONVERGED", "IN_COLLISION", "TIMED_OUT", "CANCELLED", "NO_PATH"]),
    (SimStatus, ["goal", "timeout", "collision", "stuck", "impassable"]),
    (AssignmentStatus, ["FEASIBLE", "INFEASIBLE"]),
])
def test_members_are_their_strings_everywhere(enum_cls, values):
    assert [s.value for s in enum_cls] == values
    for s in enum_cls:
        assert issubclass(enum_cls, StatusEnum) and isinstance(s, str)
        assert s == s.value and str(s) == s.value and f"{s}" == s.value and f"{s:>3}" == format(s.value, ">3")
        assert json.dumps({"status": s}) == json.dumps({"status": s.value})
        buf = io.StringIO()
        csv.writer(buf).writerow([s])
        assert buf.getvalue().strip() == s.value
        assert enum_cls(s.value) is s


def test_outcome_mixin_success_status_and_override():
    @dataclass(frozen=True, kw_only=True)
    class R(Outcome):
        status: PlanStatus
        success_status = PlanStatus.SUCCEEDED

    assert R(status=PlanStatus.SUCCEEDED).succeeded is True
    assert R(status=PlanStatus.TIMED_OUT).succeeded is False
    assert isinstance(R(status=PlanStatus.NO_PATH), Result)

    @dataclass(frozen=True, kw_only=True)
    class Bare(Outcome):
        status: str

    with pytest.raises(NotImplementedError, match="success_status"):
        Bare(status="x").succeeded



def test_every_result_type_says_succeeded_like_its_old_spelling():
    """PlanResult / RefinedTrajectory / Assignment: ``succeeded`` and ``status`` beside the old names."""
    import numpy as np

    from planner import PlanStatus as P
    from planner.refine import SUCCEEDED, RefinedTrajectory
    from planner.roles import Assignment

    assert P is PlanStatus and SUCCEEDED is PlanStatus.SUCCEEDED
    z = np.zeros(3)
    for ok, st in ((True, PlanStatus.SUCCEEDED), (False, PlanStatus.IN_COLLISION)):
        r = RefinedTrajectory(t=np.arange(3.0), x=z, y=z, theta=z, v=z, omega=z, success=ok, status=st)
        assert r.succeeded is ok and r.success is ok and isinstance(r, Outcome) and isinstance(r, Result)
    for feasible in (True, False):
        a = Assignment(T=np.eye(2, dtype=int), objective=0.0, solver="none", integral=True, feasible=feasible,
                       optimal=True, gap=0.0)
        assert a.succeeded is feasible
        assert a.status is (AssignmentStatus.FEASIBLE if feasible else AssignmentStatus.INFEASIBLE)
