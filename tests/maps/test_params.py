"""maps.params.params_from_mapping: unknown keys, coercion, nested fields, validation with the field path."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import pytest

from maps.errors import MapError
from maps.params import ParameterError, field_path, known_names, params_from_mapping


class GainError(ValueError):
    """Stands in for a package's error type (ControllerValueError...)."""


class SubGainError(GainError):
    pass


@dataclass(frozen=True, kw_only=True)
class Inner:
    gain_k: float = 1.0
    """[1] a gain."""
    steps: int = 3
    """[-] steps."""

    def __post_init__(self):
        if not float(self.gain_k) > 0:
            raise SubGainError(f"Inner.gain_k must be > 0, got {self.gain_k!r}")
        if not isinstance(self.steps, int) or isinstance(self.steps, bool):
            raise GainError(f"Inner.steps must be an integer, got {self.steps!r}")
        object.__setattr__(self, "gain_k", float(self.gain_k))


@dataclass(frozen=True, kw_only=True)
class Outer:
    dt: float = 0.01
    """[s] step."""
    n: int = 5
    """[-] count."""
    limit: int | None = None
    """[-] optional count."""
    points: tuple = ()
    """[m] points."""
    inner: Inner = field(default_factory=Inner)
    """nested."""
    hidden: int = field(default=0, init=False)

    def __post_init__(self):
        if not isinstance(self.n, int) or isinstance(self.n, bool):
            raise GainError(f"n must be an integer, got {self.n!r}")
        if self.limit is not None and not isinstance(self.limit, int):
            raise GainError(f"limit must be an integer or None, got {self.limit!r}")
        if float(self.dt) <= 0:
            raise GainError(f"Outer.dt must be > 0, got {self.dt}; dt and n are related")
        if not isinstance(self.points, tuple):
            raise GainError("points must be a tuple")
        object.__setattr__(self, "dt", float(self.dt))


@dataclass(frozen=True, kw_only=True)
class Span:
    lo: float = 0.0
    hi: float = 1.0

    def __post_init__(self):
        if self.hi < self.lo:
            raise GainError("the range is empty")


def test_defaults_and_values():
    assert params_from_mapping(Outer, None) == Outer()
    assert params_from_mapping(Outer, {}) == Outer()
    o = params_from_mapping(Outer, {"dt": 0.02, "n": 7})
    assert o.dt == 0.02 and o.n == 7 and o.inner == Inner()


def test_unknown_key_names_file_path_and_known_names():
    with pytest.raises(GainError) as ei:
        params_from_mapping(Outer, {"dtt": 1}, where="ch5_x.yaml: sim", error=GainError)
    msg = str(ei.value)
    assert msg.startswith("ch5_x.yaml: sim.dtt: unknown key 'dtt'; known: ")
    assert msg.endswith("dt, inner, limit, n, points")  # sorted init fields; 'hidden' is not settable
    with pytest.raises(ParameterError, match=r"^unknown sim parameter 'dtt'; known: dt, "):
        params_from_mapping(Outer, {"dtt": 1}, noun="sim parameter")
    with pytest.raises(ParameterError, match=r"^f\.yaml: unknown keys 'a', 'b'; known"):
        params_from_mapping(Outer, {"b": 1, "a": 2}, where="f.yaml:")
    with pytest.raises(ParameterError, match="hidden"):  # init=False fields are not keys
        params_from_mapping(Outer, {"hidden": 1})
    assert issubclass(ParameterError, MapError) and issubclass(ParameterError, ValueError)


def test_field_path_forms():
    assert field_path("", "k") == "k"
    assert field_path("f.yaml:", "k") == "f.yaml: k"
    assert field_path("f.yaml: ", "k") == "f.yaml: k"
    assert field_path("f.yaml: parameters.sim", "k") == "f.yaml: parameters.sim.k"
    assert known_names(Inner) == ("gain_k", "steps")


def test_nested_unknown_key_has_the_nested_path():
    with pytest.raises(GainError, match=r"^ch5_x\.yaml: sim\.inner\.gain: unknown key 'gain'; known: gain_k, steps$"):
        params_from_mapping(Outer, {"inner": {"gain": 2}}, where="ch5_x.yaml: sim", error=GainError)


def test_coercion_like_the_scenario_loader_needs():
    o = params_from_mapping(Outer, {"n": 30.0, "limit": 4.0, "points": [1.0, 2.0], "dt": 1.0})
    assert o.n == 30 and type(o.n) is int and o.limit == 4 and type(o.limit) is int
    assert o.points == (1.0, 2.0) and type(o.dt) is float
    with pytest.raises(GainError, match="n must be an integer, got 2.5"):  # non-integral floats are not rounded
        params_from_mapping(Outer, {"n": 2.5}, error=GainError)
    with pytest.raises(GainError, match="must be an integer, got True"):  # bools are not numbers here
        params_from_mapping(Outer, {"n": True}, error=GainError)
    assert params_from_mapping(Outer, {"limit": None}).limit is None


def test_nested_mapping_is_parsed_recursively():
    o = params_from_mapping(Outer, {"inner": {"gain_k": 2, "steps": 4.0}})
    assert o.inner == Inner(gain_k=2.0, steps=4) and type(o.inner.steps) is int
    given = Inner(gain_k=5.0)
    assert params_from_mapping(Outer, {"inner": given}).inner is given  # an instance passes as it is


def test_validation_error_keeps_its_type_and_gets_the_field_path():
    with pytest.raises(SubGainError) as ei:
        params_from_mapping(Outer, {"inner": {"gain_k": -1}}, where="s.yaml: parameters.x", error=GainError)
    assert str(ei.value) == "s.yaml: parameters.x.inner.gain_k: Inner.gain_k must be > 0, got -1"
    # the first field the message mentions among those given (dt before n), else the mapping's path
    with pytest.raises(GainError, match=r"^s\.yaml: x\.dt: Outer\.dt must be > 0"):
        params_from_mapping(Outer, {"n": 3, "dt": -1}, where="s.yaml: x", error=GainError)
    with pytest.raises(GainError, match=r"^s\.yaml: x\.hi: the range is empty$"):  # the only key given
        params_from_mapping(Span, {"hi": -1.0}, where="s.yaml: x", error=GainError)
    with pytest.raises(GainError, match=r"^s\.yaml: x: the range is empty$"):
        params_from_mapping(Span, {"lo": 2.0, "hi": 1.0}, where="s.yaml: x", error=GainError)
    # without where: the class's own message, unchanged
    with pytest.raises(GainError, match=r"^Outer\.dt must be > 0"):
        params_from_mapping(Outer, {"dt": -1}, error=GainError)


def test_foreign_errors_become_the_callers_type():
    with pytest.raises(GainError, match=r"^f: x\.inner\.gain_k: bad value: could not convert"):
        params_from_mapping(Outer, {"inner": {"gain_k": "abc"}}, where="f: x", error=GainError)
    with pytest.raises(GainError, match=r"^bad APF parameter value: could not convert"):
        params_from_mapping(Inner, {"gain_k": "abc"}, error=GainError, noun="APF parameter")


def test_base_instance_and_base_mapping():
    b = Outer(dt=0.5, n=2)
    o = params_from_mapping(Outer, {"n": 9}, base=b)
    assert (o.dt, o.n) == (0.5, 9)
    assert params_from_mapping(Outer, {"n": 9}, base={"dt": 0.25, "n": 1}) == Outer(dt=0.25, n=9)
    assert params_from_mapping(Outer, {"inner": {"steps": 8}}, base=Outer(inner=Inner(gain_k=3.0))).inner == \
        Inner(gain_k=3.0, steps=8)  # a nested mapping updates the base's nested value
    with pytest.raises(ParameterError, match="unknown key 'zz'"):
        params_from_mapping(Outer, {}, base={"zz": 1})
    with pytest.raises(TypeError):
        params_from_mapping(Outer, {}, base=Inner())


def test_bad_mappings():
    with pytest.raises(GainError, match=r"^f: sim: expected a mapping name -> value, got list"):
        params_from_mapping(Outer, [1, 2], where="f: sim", error=GainError)
    with pytest.raises(ParameterError, match="names must be strings"):
        params_from_mapping(Outer, {1: 2})
    with pytest.raises(TypeError):
        params_from_mapping(dict, {})


def test_infinite_values_reach_the_class_unchanged():
    @dataclass(frozen=True, kw_only=True)
    class Rate:
        rate: float = 1.0

    assert math.isinf(params_from_mapping(Rate, {"rate": math.inf}).rate)


class OtherError(ValueError):
    """A package error that is not a subclass of the caller's ``error`` (NonFiniteInputError beside InvalidParameterError)."""


@dataclass(frozen=True, kw_only=True)
class Finite:
    x: float = 0.0

    def __post_init__(self):
        if not math.isfinite(self.x):
            raise OtherError(f"x must be finite, got {self.x!r}")


def test_a_package_error_of_another_type_keeps_its_type():
    with pytest.raises(OtherError, match=r"^x must be finite, got nan$"):
        params_from_mapping(Finite, {"x": math.nan}, error=GainError)
    with pytest.raises(OtherError, match=r"^f: p\.x: x must be finite"):
        params_from_mapping(Finite, {"x": math.nan}, where="f: p", error=GainError)
