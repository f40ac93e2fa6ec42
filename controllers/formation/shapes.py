"""Formation shapes and formation sets (SPEC §5, §6).

A formation is an ``(n, 2)`` array of desired offsets δ_i of agent i from
the formation reference (its centre or the virtual leader), in world-frame
axes (the thesis uses no rotation between the local and the world frame).
The named constructors return offsets *centred* on the centroid; custom
offsets are kept as given (e.g. ``ch6_tri_line`` puts the leader at the
reference, the followers behind it).

Conventions (documented choices):

* The travel frame for a heading ψ: along-track unit ``u = (cos ψ, sin ψ)``,
  lateral unit ``n = (-sin ψ, cos ψ)`` (to the left).  Widths are measured
  along ``n``: the width of a formation is ``ptp(δ·n)`` between agent
  centres, plus ``2·body_radius`` when bodies are included.
* :func:`square` numbers corners counter-clockwise from (+, +);
  :func:`regular_polygon` / :func:`hexagon` from the vertex at ``phase``
  (default 0, i.e. on +x) counter-clockwise; :func:`line` from the front
  (+u) to the back; :func:`grid` row-major from the top-left (row 0 at +y,
  column 0 at -x).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import numpy as np

from maps.validate import finite, positive

from ..errors import ControllerValueError

__all__ = [
    "FormationShape", "FormationSet", "as_offsets", "travel_frame", "rotate_offsets", "scale_offsets",
    "shape_offsets", "formation_width", "formation_length", "line", "triangle", "square",
    "regular_polygon", "hexagon", "grid", "custom", "formation_from_scenario",
]

_DISTINCT_TOL = 1e-9  # [m] two slots closer than this are the same slot (invalid formation)


def _ro(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


_finite = partial(finite, wording="terse", error=ControllerValueError)
_positive = partial(positive, wording="terse", error=ControllerValueError)


def _count(name: str, v, lo: int = 1) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < lo:
        raise ControllerValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)


def as_offsets(offsets, name: str = "offsets", *, distinct: bool = True) -> np.ndarray:
    """Validate and return offsets as a float ``(n, 2)`` array (a copy).

    Raises :class:`ControllerValueError` for a wrong shape, NaN/inf, or (with
    ``distinct``) two agents sharing one slot.
    """
    a = np.array(offsets, dtype=float)
    if a.ndim == 1 and a.shape == (2,):
        a = a.reshape(1, 2)
    if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 1:
        raise ControllerValueError(f"{name} must be an (n, 2) array of [dx, dy] offsets, got shape {np.shape(offsets)}")
    if not np.all(np.isfinite(a)):
        raise ControllerValueError(f"{name} must be finite; found NaN or inf")
    if distinct and len(a) > 1:
        d = np.hypot(*(a[:, None, :] - a[None, :, :]).transpose(2, 0, 1))
        d[np.diag_indices(len(a))] = np.inf
        if d.min() <= _DISTINCT_TOL:
            i, j = np.unravel_index(np.argmin(d), d.shape)
            raise ControllerValueError(f"{name}: agents {i} and {j} share the slot {a[i].tolist()}; give every agent its own offset")
    return a


def travel_frame(heading) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors (along-track u, lateral-left n), each ``(..., 2)``, for heading(s) ψ [rad]."""
    h = np.asarray(heading, dtype=float)
    if not np.all(np.isfinite(h)):
        raise ControllerValueError(f"heading must be finite, got {heading!r}")
    c, s = np.cos(h), np.sin(h)
    return np.stack([c, s], axis=-1), np.stack([-s, c], axis=-1)


def rotate_offsets(offsets, angle: float) -> np.ndarray:
    """Offsets rotated counter-clockwise by ``angle`` [rad] about the reference."""
    a = as_offsets(offsets, distinct=False)
    t = _finite("angle", angle)
    c, s = np.cos(t), np.sin(t)
    return a @ np.array([[c, s], [-s, c]])


def scale_offsets(offsets, scale) -> np.ndarray:
    """Offsets scaled about the reference: ``scale`` is a number or ``(sx, sy)`` in world axes."""
    a = as_offsets(offsets, distinct=False)
    try:
        s = np.broadcast_to(np.asarray(scale, dtype=float), (2,))
    except (TypeError, ValueError):
        raise ControllerValueError(f"scale must be a non-negative number or (sx, sy), got {scale!r}") from None
    if not np.all(np.isfinite(s)) or np.any(s < 0):
        raise ControllerValueError(f"scale must be a non-negative number or (sx, sy), got {scale!r}")
    return a * s


def shape_offsets(offsets, heading: float, scale_lateral: float, scale_longitudinal: float) -> np.ndarray:
    """Scale offsets in the travel frame of ``heading``: lateral components by ``scale_lateral``,
    along-track components by ``scale_longitudinal`` (SPEC §5.2: s_f and s_f**p)."""
    a = as_offsets(offsets, distinct=False)
    sl, sa = _finite("scale_lateral", scale_lateral), _finite("scale_longitudinal", scale_longitudinal)
    if sl < 0 or sa < 0:
        raise ControllerValueError(f"scales must be >= 0, got lateral {sl}, longitudinal {sa}")
    u, n = travel_frame(float(heading))
    return np.outer(a @ u, u) * sa + np.outer(a @ n, n) * sl


def formation_width(offsets, heading, body_radius: float = 0.0) -> np.ndarray | float:
    """[m] width of the formation perpendicular to the direction of travel ``heading`` [rad]:
    ``ptp(δ·n) + 2·body_radius``.  ``heading`` may be an array (returns one width per heading)."""
    a = as_offsets(offsets, distinct=False)
    r = _finite("body_radius", body_radius)
    _, n = travel_frame(heading)
    lat = np.asarray(n) @ a.T  # (..., n_agents)
    w = lat.max(axis=-1) - lat.min(axis=-1) + 2.0 * r
    return float(w) if np.ndim(w) == 0 else w


def formation_length(offsets, heading, body_radius: float = 0.0) -> np.ndarray | float:
    """[m] extent of the formation along the direction of travel (plus ``2·body_radius``)."""
    a = as_offsets(offsets, distinct=False)
    r = _finite("body_radius", body_radius)
    u, _ = travel_frame(heading)
    lon = np.asarray(u) @ a.T
    w = lon.max(axis=-1) - lon.min(axis=-1) + 2.0 * r
    return float(w) if np.ndim(w) == 0 else w


@dataclass(frozen=True, kw_only=True)
class FormationShape:
    """A named formation: desired offsets of each agent from the formation reference."""

    offsets: np.ndarray
    """[m] (n, 2) desired offsets δ_i (world-frame axes) from the formation centre / reference; distinct slots."""
    name: str = "custom"
    """Free-form name (``square``, ``line``, ...)."""

    def __post_init__(self):
        object.__setattr__(self, "offsets", _ro(as_offsets(self.offsets)))
        if not isinstance(self.name, str):
            raise ControllerValueError(f"FormationShape.name must be a string, got {self.name!r}")

    @property
    def n(self) -> int:
        return len(self.offsets)

    @property
    def centroid(self) -> np.ndarray:
        """[m] mean of the offsets (0 for the named constructors)."""
        return self.offsets.mean(axis=0)

    def centred(self) -> "FormationShape":
        """The same shape with its centroid moved to the reference."""
        return FormationShape(offsets=self.offsets - self.centroid, name=self.name)

    def scaled(self, scale) -> "FormationShape":
        """Scaled about the reference (number or (sx, sy))."""
        return FormationShape(offsets=scale_offsets(self.offsets, scale), name=self.name)

    def rotated(self, angle: float) -> "FormationShape":
        """Rotated counter-clockwise by ``angle`` [rad] about the reference."""
        return FormationShape(offsets=rotate_offsets(self.offsets, angle), name=self.name)

    def shaped(self, heading: float, scale_lateral: float, scale_longitudinal: float) -> "FormationShape":
        """Anisotropically scaled in the travel frame (see :func:`shape_offsets`)."""
        return FormationShape(offsets=shape_offsets(self.offsets, heading, scale_lateral, scale_longitudinal), name=self.name)

    def width(self, heading, body_radius: float = 0.0):
        """[m] width perpendicular to ``heading`` (see :func:`formation_width`)."""
        return formation_width(self.offsets, heading, body_radius)

    def length(self, heading, body_radius: float = 0.0):
        """[m] extent along ``heading`` (see :func:`formation_length`)."""
        return formation_length(self.offsets, heading, body_radius)

    def min_width(self, heading: float, *, body_radius: float, clearance: float) -> float:
        """[m] minimum passable width M = width (bodies included) + clearance, for travel along ``heading``."""
        return float(self.width(heading, body_radius)) + _finite("clearance", clearance)


# ----------------------------------------------------------------- constructors
def line(n: int, spacing: float, heading: float = 0.0) -> FormationShape:
    """``n`` agents in a column along ``heading`` [rad], ``spacing`` [m] apart, front first, centred."""
    n = _count("n", n)
    d = _positive("spacing", spacing)
    u, _ = travel_frame(_finite("heading", heading))
    t = (0.5 * (n - 1) - np.arange(n)) * d
    return FormationShape(offsets=np.outer(t, u), name="line")


def regular_polygon(n: int, circumradius: float, phase: float = 0.0) -> FormationShape:
    """``n`` >= 3 agents on the vertices of a regular polygon, vertex k at angle ``phase + 2πk/n``."""
    n = _count("n", n, 3)
    r = _positive("circumradius", circumradius)
    ang = _finite("phase", phase) + 2.0 * np.pi * np.arange(n) / n
    return FormationShape(offsets=r * np.column_stack([np.cos(ang), np.sin(ang)]), name=f"polygon{n}")


def triangle(side: float, heading: float = 0.0) -> FormationShape:
    """Equilateral triangle of side ``side`` [m], one vertex pointing along ``heading`` (agent 0), centred."""
    s = _positive("side", side)
    sh = regular_polygon(3, s / np.sqrt(3.0), _finite("heading", heading))
    return FormationShape(offsets=sh.offsets, name="triangle")


def square(side: float) -> FormationShape:
    """Axis-aligned square of side ``side`` [m]: corners (+,+), (-,+), (-,-), (+,-), centred."""
    s = _positive("side", side)
    h = 0.5 * s
    return FormationShape(offsets=np.array([[h, h], [-h, h], [-h, -h], [h, -h]]), name="square")


def hexagon(circumradius: float, phase: float = 0.0) -> FormationShape:
    """Regular hexagon of circumradius ``circumradius`` [m] (vertex 0 at ``phase``, default on +x)."""
    sh = regular_polygon(6, circumradius, phase)
    return FormationShape(offsets=sh.offsets, name="hexagon")


def grid(rows: int, cols: int, spacing: float, spacing_y: float | None = None) -> FormationShape:
    """``rows`` × ``cols`` grid, ``spacing`` [m] between columns (and rows unless ``spacing_y``), centred;
    row-major from the top-left."""
    rows, cols = _count("rows", rows), _count("cols", cols)
    dx = _positive("spacing", spacing)
    dy = dx if spacing_y is None else _positive("spacing_y", spacing_y)
    r, c = np.divmod(np.arange(rows * cols), cols)
    off = np.column_stack([(c - 0.5 * (cols - 1)) * dx, (0.5 * (rows - 1) - r) * dy])
    return FormationShape(offsets=off, name=f"grid{rows}x{cols}")


def custom(offsets, name: str = "custom", *, centre: bool = False) -> FormationShape:
    """A shape from explicit offsets; ``centre=True`` moves the centroid to the reference."""
    sh = FormationShape(offsets=offsets, name=name)
    return sh.centred() if centre else sh


# ----------------------------------------------------------------- formation sets
@dataclass(frozen=True, kw_only=True)
class FormationSet:
    """Formations F_1 … F_n ordered widest → narrowest with minimum passable widths M_i (SPEC §6)."""

    shapes: tuple
    """:class:`FormationShape` F_1 … F_n (n >= 2), same number of agents, widest first."""
    min_widths: np.ndarray
    """[m] (n,) minimum passable width M_i of each formation (its width plus clearance); strictly decreasing."""

    def __post_init__(self):
        shapes = tuple(self.shapes)
        if len(shapes) < 2:
            raise ControllerValueError("a FormationSet needs at least two formations (widest first)")
        for k, s in enumerate(shapes):
            if not isinstance(s, FormationShape):
                raise ControllerValueError(f"FormationSet.shapes[{k}] must be a FormationShape, got {type(s).__name__}")
        ns = {s.n for s in shapes}
        if len(ns) != 1:
            raise ControllerValueError(f"all formations of a set need the same number of agents, got {[s.n for s in shapes]}")
        m = np.array(self.min_widths, dtype=float).reshape(-1)
        if m.shape != (len(shapes),):
            raise ControllerValueError(f"min_widths needs one value per formation ({len(shapes)}), got {m.shape[0]}")
        if not np.all(np.isfinite(m)) or np.any(m <= 0):
            raise ControllerValueError(f"min_widths must be finite and > 0 m, got {m.tolist()}")
        if np.any(np.diff(m) >= 0):
            raise ControllerValueError(f"min_widths must strictly decrease (widest formation first), got {m.tolist()}")
        object.__setattr__(self, "shapes", shapes)
        object.__setattr__(self, "min_widths", _ro(m))

    @property
    def n_formations(self) -> int:
        return len(self.shapes)

    @property
    def n_agents(self) -> int:
        return self.shapes[0].n

    @property
    def stack(self) -> np.ndarray:
        """[m] (n_formations, n_agents, 2) offsets of every formation."""
        return np.stack([s.offsets for s in self.shapes])

    @classmethod
    def from_shapes(cls, shapes, *, heading: float = 0.0, body_radius: float, clearance: float) -> "FormationSet":
        """Compute M_i = width_i (bodies included, perpendicular to ``heading``) + clearance."""
        shapes = tuple(shapes)
        m = [s.min_width(heading, body_radius=body_radius, clearance=clearance) for s in shapes]
        return cls(shapes=shapes, min_widths=m)


def formation_from_scenario(scenario) -> tuple[tuple, FormationShape | None, FormationSet | None]:
    """``(member_ids, shape, set)`` from a :class:`maps.scenario.Scenario`'s formation entries.

    ``member_ids`` orders the rows of every offset array (the formation's
    members, default the whole team); ``shape`` is the formation (``None``
    without one); ``set`` is the ordered formation set (``None`` when the
    scenario has none).
    """
    spec = scenario.formation
    if spec is None:
        return (), None, None
    ids = tuple(i for i in scenario.ids if i in spec.offsets)
    shape = FormationShape(offsets=spec.offset_array(ids), name=spec.name)
    fset = None
    if scenario.formation_set:
        fset = FormationSet(shapes=tuple(FormationShape(offsets=f.offset_array(ids), name=f.name) for f in scenario.formation_set),
                            min_widths=[f.min_width for f in scenario.formation_set])
    return ids, shape, fset
