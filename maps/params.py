"""One parser for parameter sections: a mapping -> a frozen keyword-only dataclass.

:func:`params_from_mapping` is what every ``from_mapping`` / ``from_dict`` /
``from_section`` of the packages does (they are thin wrappers around it):

* **unknown keys are errors**, naming the field path and listing the known
  names: ``bundled:ch5_x: parameters.apf.gain_k: unknown APF parameter
  'gain_k'; known: D, a, beam_weight, ...`` (several unknown keys: the
  mapping's path and every unknown name);
* **coercion** as the scenario loader and JSON deliver values: an ``int``
  field (also ``int | None``) takes an integral float (``30.0`` -> ``30``;
  YAML/JSON numbers arrive as floats), a ``tuple`` field takes a list; every
  other value is passed on unchanged — the dataclass's ``__post_init__``
  checks and converts it;
* **nested dataclass fields**: a mapping given for a field whose current value
  (in ``base``) or annotation is a dataclass is parsed recursively, its path
  extended by the field name (``controller.quad.eta``);
* **validation** is the class's own ``__post_init__``; a ``ValueError`` /
  ``TypeError`` it raises gets the field path prefixed: a package's own
  exception (anything but a built-in one) keeps its type (its ``args`` are
  rewritten), a built-in one (``float('abc')``) is re-raised as ``error``
  (``bad <noun> value: ...``).  The field named is the first field
  of the mapping that the message mentions (as a word), else the only key
  of the mapping when it has one, else the mapping's own path.

``where`` is the path of the mapping itself: ``""`` (no prefix: messages as
the class gives them), ``"file.yaml:"`` / ``"file.yaml: "`` (keys follow
after a space) or ``"file.yaml: parameters.sim"`` (keys follow after a dot).
``error`` is the exception class of the consumer's package (its
``ControllerValueError``, ``InvalidParameterError``...; ``maps`` cannot import
those, so they are passed in); ``noun`` names what a key is in the messages
(``"sim parameter"`` gives ``unknown sim parameter 'tmax'``).
"""
from __future__ import annotations

import dataclasses
import re
import types
import typing
from collections.abc import Mapping

from .errors import MapValueError

__all__ = ["ParameterError", "params_from_mapping", "field_path", "known_names"]


class ParameterError(MapValueError):
    """A parameter section does not fit its dataclass (unknown key, bad value); the message names the path."""


def field_path(where: str, key: str) -> str:
    """The path of ``key`` inside the mapping at ``where`` (see the module docstring)."""
    if not where:
        return str(key)
    if where.endswith(":"):
        return f"{where} {key}"
    if where.endswith(": "):
        return f"{where}{key}"
    return f"{where}.{key}"


def _prefix(path: str) -> str:
    path = path.rstrip()
    if not path:
        return ""
    return f"{path} " if path.endswith(":") else f"{path}: "


def known_names(cls) -> tuple[str, ...]:
    """The keys ``cls`` accepts (its ``init`` fields), sorted."""
    return tuple(sorted(f.name for f in dataclasses.fields(cls) if f.init))


def _hints(cls) -> dict:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # an annotation that does not resolve: fall back on the raw strings
        return {f.name: f.type for f in dataclasses.fields(cls)}


def _members(tp) -> tuple:
    """The alternatives of an annotation (``int | None`` -> (int, NoneType)); strings are split on ``|``."""
    if isinstance(tp, str):
        return tuple(t.strip() for t in tp.split("|"))
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return typing.get_args(tp)
    return (tp,)


def _is(member, name: str, typ) -> bool:
    return member is typ or member == name or typing.get_origin(member) is typ


def _coerce(value, tp, path: str, error, base_value):
    members = _members(tp)
    if isinstance(value, Mapping):
        sub = base_value if dataclasses.is_dataclass(base_value) and not isinstance(base_value, type) else None
        target = type(sub) if sub is not None else next(
            (m for m in members if isinstance(m, type) and dataclasses.is_dataclass(m)), None)
        if target is not None:
            return params_from_mapping(target, value, where=path, base=sub, error=error)
        return value
    if isinstance(value, float) and not isinstance(value, bool) and value.is_integer():
        if any(_is(m, "int", int) for m in members) and not any(_is(m, "float", float) for m in members):
            return int(value)
    if isinstance(value, list) and any(_is(m, "tuple", tuple) for m in members):
        return tuple(value)
    return value


def _named_field(message: str, keys) -> str | None:
    best = None
    for k in keys:
        m = re.search(rf"(?<![\w]){re.escape(k)}(?![\w])", message)
        if m and (best is None or m.start() < best[0] or (m.start() == best[0] and len(k) > len(best[1]))):
            best = (m.start(), k)
    return None if best is None else best[1]


def params_from_mapping(cls, mapping, *, where: str = "", base=None, error: type[Exception] = ParameterError,
                        noun: str = "key"):
    """``cls`` (a frozen keyword-only dataclass) from ``base`` updated by ``mapping``.

    ``base``: ``None`` (the class's defaults), an instance of a dataclass
    (``dataclasses.replace`` of it) or a mapping of values applied before
    ``mapping`` (checked the same way).  ``mapping``: ``None`` or a mapping
    name -> value.  Errors: see the module docstring.
    """
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"params_from_mapping needs a dataclass type, got {cls!r}")
    if mapping is None:
        mapping = {}
    if not isinstance(mapping, Mapping):
        raise error(f"{_prefix(where)}expected a mapping name -> value, got {type(mapping).__name__}")
    names = known_names(cls)
    base_obj = base if dataclasses.is_dataclass(base) and not isinstance(base, type) else None
    if base_obj is not None and not isinstance(base_obj, cls):
        raise TypeError(f"base must be a {cls.__name__}, got {type(base_obj).__name__}")
    given = {}
    for part in ((base or {}) if base_obj is None else {}, mapping):
        for k, v in part.items():
            if not isinstance(k, str):
                raise error(f"{_prefix(where)}parameter names must be strings, got {k!r}")
            given[k] = v
    unknown = [k for k in given if k not in names]
    if len(unknown) == 1:
        raise error(f"{_prefix(field_path(where, unknown[0]) if where else '')}unknown {noun} {unknown[0]!r}; known: {', '.join(names)}")
    if unknown:
        raise error(f"{_prefix(where)}unknown {noun}s {', '.join(map(repr, sorted(unknown)))}; "
                    f"known: {', '.join(names)}")
    hints = _hints(cls)
    kw = {k: _coerce(v, hints.get(k, object), field_path(where, k), error,
                     getattr(base_obj, k, None) if base_obj is not None else None)
          for k, v in given.items()}
    try:
        return dataclasses.replace(base_obj, **kw) if base_obj is not None else cls(**kw)
    except (ValueError, TypeError) as exc:
        own = isinstance(exc, error) or type(exc).__module__ != "builtins"  # the class's (package's) own error
        if not where and own:
            raise
        key = _named_field(str(exc), kw)
        if key is None and len(mapping) == 1:  # one value set: it is the one that does not fit
            key = next(iter(mapping))
        pre = _prefix(field_path(where, key) if key else where) if where else ""
        if own:
            exc.args = (pre + str(exc),) + tuple(exc.args[1:])
            raise
        what = "value" if noun == "key" else f"{noun} value"
        raise error(f"{pre}bad {what}: {exc}") from exc
