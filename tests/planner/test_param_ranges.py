"""Every planner parameter has a bounded range: client input can never ask for unbounded memory or time."""
import pytest

from planner import InvalidHorizonError, InvalidParameterError, PlannerParams


@pytest.mark.parametrize("name,value", [
    ("total_time", 1e-300), ("total_time", 1e300), ("epsilon", 1e300), ("max_iterations", 2**63),
    ("check_inter", 100_000), ("n_support", 50_000), ("qc", 1e300), ("route_candidates", 1000),
    ("max_support", 10**9), ("time_budget_s", 1e300), ("lm_lambda_initial", 1e300), ("sigma_obs", 1e-300),
])
def test_out_of_range_parameters_are_refused_with_their_range(name, value):
    with pytest.raises(InvalidParameterError) as ei:
        PlannerParams(**{name: value})
    assert name in str(ei.value) and "must lie in" in str(ei.value)


def test_horizon_parameters_raise_the_horizon_error():
    with pytest.raises(InvalidHorizonError):
        PlannerParams(total_time=1e9)
    with pytest.raises(InvalidHorizonError):
        PlannerParams(n_support=30_000)


def test_every_range_admits_its_default():
    p = PlannerParams()
    for name, (lo, hi) in PlannerParams.RANGES.items():
        v = getattr(p, name)
        assert v is None or lo <= v <= hi, name
