"""maps.validate: the one set of scalar validators (issue 12), with each package's old wording kept."""
import math

import numpy as np
import pytest

from maps.errors import MapError, MapValueError
from maps.validate import check_fields, finite, nonneg, number, positive


class OtherError(ValueError):
    """Stands for a package's own error type (PlannerError / ControllerError subclass)."""


class NonFinite(ValueError):
    pass


def test_positive_returns_float_and_refuses_zero_nan_inf_negative():
    assert positive("a", 3) == 3.0 and type(positive("a", 3)) is float
    assert positive("a", np.float64(0.5)) == 0.5
    for bad in (0, 0.0, -1, math.nan, math.inf, -math.inf):
        with pytest.raises(MapValueError, match="a must be a positive finite number, got"):
            positive("a", bad)
    assert issubclass(MapValueError, ValueError) and issubclass(MapValueError, MapError)


def test_allow_zero_allow_inf_allow_none():
    assert positive("a", 0.0, allow_zero=True) == 0.0
    assert nonneg("a", 0) == 0.0
    with pytest.raises(MapValueError, match=r"^a must be a non-negative finite number, got -1$"):
        nonneg("a", -1)
    assert positive("a", math.inf, allow_inf=True) == math.inf
    with pytest.raises(MapValueError, match=r"^a must be a positive number, got -inf$"):
        positive("a", -math.inf, allow_inf=True)
    with pytest.raises(MapValueError, match=r"^a must be a positive number, got nan$"):
        positive("a", math.nan, allow_inf=True)
    assert positive("a", None, allow_none=True) is None
    with pytest.raises(MapValueError, match="must be a number"):
        positive("a", None)


def test_finite_any_sign():
    assert finite("a", -2.5) == -2.5
    with pytest.raises(MapValueError, match=r"^a must be a finite number, got inf$"):
        finite("a", math.inf)


def test_error_class_and_nonfinite_error():
    with pytest.raises(OtherError):
        positive("a", -1, error=OtherError)
    with pytest.raises(NonFinite, match=r"^a must be finite, got nan$"):
        positive("a", math.nan, error=OtherError, nonfinite_error=NonFinite, wording="terse")
    with pytest.raises(OtherError, match=r"^a must be > 0, got 0$"):
        positive("a", 0, error=OtherError, nonfinite_error=NonFinite, wording="terse")


# (call, exact message) of every copy the module replaced: the text each package printed before
OLD_MESSAGES = [
    # controllers/models._pos, reference._num, sliding_mode._check, tracker._pos: one sentence
    (lambda: positive("v_max", -1, accept="float-raw"), "v_max must be a positive finite number, got -1"),
    (lambda: positive("u_max", math.nan, allow_inf=True, accept="float-raw"), "u_max must be a positive number, got nan"),
    (lambda: number("k", -1, sign="nonneg", accept="float-raw"), "k must be a non-negative finite number, got -1"),
    (lambda: finite("c_A", math.inf, accept="float-raw"), "c_A must be a finite number, got inf"),
    # planner/planner._pos (terse)
    (lambda: positive("sigma", "x", accept="real", wording="terse"), "sigma must be a number, got 'x'"),
    (lambda: positive("sigma", True, accept="real", wording="terse"), "sigma must be a number, got True"),
    (lambda: positive("sigma", 0, allow_zero=True, accept="real", wording="terse") or
     positive("sigma", -1, allow_zero=True, accept="real", wording="terse"), "sigma must be >= 0, got -1"),
    # planner/refine._pos (finite first)
    (lambda: positive("v_max", "x", wording="finite-first"), "v_max must be a number, got 'x'"),
    (lambda: positive("v_max", 0, wording="finite-first"), "v_max must be a finite positive number, got 0"),
    (lambda: positive("w", -1, allow_zero=True, wording="finite-first"), "w must be a finite non-negative number, got -1"),
    # planner/gp._check_dt (unit)
    (lambda: positive("dt", "x", unit=" of seconds"), "dt must be a number of seconds, got 'x'"),
    (lambda: positive("dt", 0, unit=" of seconds"), "dt must be a positive finite number of seconds, got 0"),
    (lambda: positive("dt", -1, allow_zero=True, unit=" of seconds"),
     "dt must be a non-negative finite number of seconds, got -1"),
    # controllers/formation/shapes, maps/live_map (terse, float())
    (lambda: finite("spacing", "x", wording="terse"), "spacing must be a number, got 'x'"),
    (lambda: positive("spacing", math.inf, wording="terse"), "spacing must be finite, got inf"),
    (lambda: positive("spacing", 0, wording="terse"), "spacing must be > 0, got 0"),
    # server/tracker/core._pos (template, builtin numbers only)
    (lambda: positive("rate_hz", "5", accept="builtin", wording="tracker {name} must be a {kind}{finite}number, got {value!r}"),
     "tracker rate_hz must be a positive finite number, got '5'"),
    # maps/grid and maps/sdf resolution
    (lambda: positive("resolution", 0, accept="float-raw", unit=" of metres per cell"),
     "resolution must be a positive finite number of metres per cell, got 0"),
    (lambda: positive("SDF resolution", math.nan, accept="float-raw", unit=" of metres per cell",
                      wording="{name} must be a {kind}number{unit}, got {value!r}"),
     "SDF resolution must be a positive number of metres per cell, got nan"),
]


@pytest.mark.parametrize("call, msg", OLD_MESSAGES)
def test_old_wordings_are_kept_exactly(call, msg):
    with pytest.raises(MapValueError) as e:
        call()
    assert str(e.value) == msg


def test_accept_kinds():
    assert positive("a", "2.5") == 2.5  # float(): numeric strings pass
    assert positive("a", True) == 1.0  # float(True) (the shapes/live_map behaviour)
    with pytest.raises(TypeError):  # float-raw: float()'s own error propagates
        positive("a", None, accept="float-raw")
    with pytest.raises(ValueError, match="could not convert"):
        positive("a", "x", accept="float-raw")
    assert positive("a", np.int64(3), accept="real") == 3.0
    with pytest.raises(MapValueError):  # builtin: numpy ints are not int instances
        positive("a", np.int64(3), accept="builtin")
    assert positive("a", np.float64(3), accept="builtin") == 3.0  # np.float64 subclasses float
    with pytest.raises(ValueError, match="accept must be"):
        positive("a", 1, accept="nope")
    with pytest.raises(ValueError, match="sign must be"):
        number("a", 1, sign="neg")


def test_check_fields_validates_in_place_with_type_prefix():
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class P:
        a: float = 1
        b: float = 0

        def __post_init__(self):
            check_fields(self, positive=("a",), nonneg=("b",), error=OtherError)

    p = P()
    assert type(p.a) is float and p.a == 1.0 and p.b == 0.0
    with pytest.raises(OtherError, match=r"^P\.a must be a positive finite number, got 0$"):
        P(a=0)
    with pytest.raises(OtherError, match=r"^P\.b must be a non-negative finite number, got -1$"):
        P(b=-1)
