"""Ground-level validation of scalar parameters, shared by every package (issue 12).

Every package raises its own error type: pass the class with ``error=`` (e.g.
:class:`~maps.errors.MapValueError`, ``planner.errors.InvalidParameterError``,
``controllers.errors.ControllerValueError``; all of them inherit ``ValueError``).
The message wording is chosen with ``wording=`` so that each package keeps the
exact text it printed before the validators were merged:

* ``"sentence"`` (default): one message for every failure,
  ``"{name} must be a positive finite number{unit}, got {value!r}"``; the kind is
  ``positive`` / ``non-negative`` / empty (any sign), ``finite`` is dropped when
  ``allow_inf`` (e.g. ``"u_max must be a positive number, got nan"``).
* ``"finite-first"``: like ``"sentence"`` with the words swapped:
  ``"{name} must be a finite positive number, got ..."``.
* ``"terse"``: one message per failure: ``"{name} must be a number, got ..."``,
  ``"{name} must be finite, got ..."``, ``"{name} must be > 0, got ..."`` /
  ``">= 0"``.
* any other string: a format template for every failure with the fields
  ``{name} {kind} {finite} {unit} {value}`` (``kind`` and ``finite`` carry their
  trailing space, e.g. ``"{name} must be a {kind}number{unit}, got {value!r}"``).

What counts as a number is chosen with ``accept=``:

* ``"float"`` (default): anything :func:`float` converts (numbers, numeric strings,
  0-d / size-1 arrays, ``True``); when :func:`float` fails, ``error`` is raised
  with the "not a number" wording (``"{name} must be a number{unit}, got ..."``
  for ``sentence``/``finite-first``/``terse``).
* ``"float-raw"``: like ``"float"`` but the ``TypeError`` / ``ValueError`` of
  :func:`float` propagates unchanged (the controllers' old behaviour).
* ``"real"``: a :class:`numbers.Real` that is not a ``bool`` (numpy scalars included).
* ``"builtin"``: an ``int`` or ``float`` instance (subclasses such as ``numpy.float64``
  included) that is not a ``bool``.

NaN is always refused; ``±inf`` only with ``allow_inf`` (and ``-inf`` is still
refused by the sign tests).  ``nonfinite_error`` (default ``error``) is the class
raised for NaN / inf (the planner raises ``NonFiniteInputError`` there).
"""
from __future__ import annotations

import math
import numbers

from .errors import MapValueError

__all__ = ["number", "finite", "positive", "nonneg", "check_fields", "WORDINGS", "ACCEPT"]

WORDINGS = ("sentence", "finite-first", "terse")
"""The built-in message wordings (any other string is a template)."""
ACCEPT = ("float", "float-raw", "real", "builtin")
"""The accepted input kinds (see the module docstring)."""


def _messages(wording: str, name: str, kind: str, finite_word: str, unit: str, value):
    """(not a number, not finite, out of range) messages for one failure, built lazily by the caller."""
    if wording == "sentence":
        full = f"{name} must be a {kind}{finite_word}number{unit}, got {value!r}"
        return f"{name} must be a number{unit}, got {value!r}", full, full
    if wording == "finite-first":
        full = f"{name} must be a {finite_word}{kind}number{unit}, got {value!r}"
        return f"{name} must be a number{unit}, got {value!r}", full, full
    if wording == "terse":
        bound = "> 0" if kind == "positive " else ">= 0"
        return (f"{name} must be a number{unit}, got {value!r}", f"{name} must be finite, got {value!r}",
                f"{name} must be {bound}, got {value!r}")
    full = wording.format(name=name, kind=kind, finite=finite_word, unit=unit, value=value)
    return full, full, full


def number(name: str, v, *, sign: str | None = None, allow_zero: bool = False, allow_inf: bool = False,
           allow_none: bool = False, accept: str = "float", error: type[Exception] = MapValueError,
           nonfinite_error: type[Exception] | None = None, wording: str = "sentence", unit: str = ""):
    """``float(v)`` checked: finite (unless ``allow_inf``) and, with ``sign``, of that sign.

    ``sign``: ``None`` (any sign), ``"positive"`` (> 0; ``allow_zero`` makes it ≥ 0) or
    ``"nonneg"`` (≥ 0).  ``allow_none``: ``None`` passes and is returned.  ``unit`` is
    appended to "number" in the messages (e.g. ``" of seconds"``).  Raises ``error``
    (or ``nonfinite_error`` for NaN / inf) with the ``wording`` of the module docstring.
    """
    if v is None and allow_none:
        return None
    if sign == "nonneg":
        sign, allow_zero = "positive", True
    elif sign not in (None, "positive"):
        raise ValueError(f"sign must be None, 'positive' or 'nonneg', got {sign!r}")
    kind = "" if sign is None else ("non-negative " if allow_zero else "positive ")
    finite_word = "" if allow_inf else "finite "

    def fail(i: int, cls):
        return cls(_messages(wording, name, kind, finite_word, unit, v)[i])

    if accept == "float":
        try:
            x = float(v)
        except (TypeError, ValueError):
            raise fail(0, error) from None
    elif accept == "float-raw":
        x = float(v)
    elif accept == "real":
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise fail(0, error)
        x = float(v)
    elif accept == "builtin":
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise fail(0, error)
        x = float(v)
    else:
        raise ValueError(f"accept must be one of {ACCEPT}, got {accept!r}")
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        raise fail(1, nonfinite_error or error)
    if sign is not None and (x < 0 or (x == 0 and not allow_zero)):
        raise fail(2, error)
    return x


def finite(name: str, v, **kw):
    """A finite number of any sign (:func:`number` with ``sign=None``)."""
    return number(name, v, **kw)


def positive(name: str, v, *, allow_zero: bool = False, **kw):
    """A positive finite number (≥ 0 with ``allow_zero``); :func:`number` with ``sign="positive"``."""
    return number(name, v, sign="positive", allow_zero=allow_zero, **kw)


def nonneg(name: str, v, **kw):
    """A non-negative finite number; :func:`number` with ``sign="nonneg"``."""
    return number(name, v, sign="nonneg", **kw)


def check_fields(obj, *, positive: tuple = (), nonneg: tuple = (), finite: tuple = (), **kw) -> None:
    """Validate the named fields of a (frozen) dataclass in place, as floats.

    Each field is checked by :func:`number` under the name ``"{Type}.{field}"`` and
    written back with ``object.__setattr__``; fields are checked in the order
    positive, nonneg, finite.  ``kw`` go to :func:`number` (``error=``, ``accept=``...).
    """
    cls = type(obj).__name__
    for fields, sign in ((positive, "positive"), (nonneg, "nonneg"), (finite, None)):
        for f in fields:
            object.__setattr__(obj, f, number(f"{cls}.{f}", getattr(obj, f), sign=sign, **kw))
