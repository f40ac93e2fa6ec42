"""GPMP2 planning of one or more agents on a signed distance field: parameters, problem, result, ``plan()``.

``plan(problem) -> PlanResult``: validate (specific :class:`PlannerError`
subclasses before any solving), build the joint factor graph
(:mod:`planner.graph`), optimise (:mod:`planner.solve`), then check the
dense GP-interpolated trajectories against the SDF and each other and report
honestly.  Solver outcomes are statuses, not exceptions; a failed result
still carries its trajectories.

**Candidates** (``initialisation="route"``, the default).  GPMP2 is a local
optimiser, so :func:`plan` tries initialisations in order and returns the
first that optimises to SUCCEEDED (else the one with the best clearance):

1. the straight line, when it is free or crosses only obstacles smaller
   than ``local_obstacle_size`` (GPMP2 finds its own way round those; easy
   problems cost what they always did);
2. for a formation, the formation centre's global route (:mod:`planner.route`,
   scikit-image's minimum-cost path on the SDF lattice at the body radius)
   with the leaders' offsets shrunk where the passage is narrower (the
   formation factor held);
3. every agent's own global route — when one agent has none the result is
   ``NO_PATH`` with where the free space is cut;
4. each agent's own routes, up to ``route_candidates`` homotopy classes,
   staggered in time where they meet (:mod:`planner.stagger`), the
   formation factor released where the initialisation leaves the formation
   (``FormationEdge.weight``).

Route candidates derive the horizon from the route length
(``nominal_speed``) and the support count from ``route_spacing``.  Every
candidate gets interpolated obstacle checks close enough that no obstacle
fits between two of them (:func:`_adaptive_check_inter`), a dense check
against the same conservative SDF with its ``optimism_m`` as margin, and a
time-scaling pass that keeps the densely sampled speed ≤ v_max without
changing the path (``PlanResult.peak_speed_m_s``, ``time_scale``).

Time grid: ``n_support`` support states per agent at ``t_k = k Δt``,
``Δt = total_time / (n_support - 1)``.  ``total_time = None`` picks
``max(longest start→goal distance / nominal_speed, min_total_time)``.

:func:`compare_formation` plans a problem with and without its formation
factors and returns the numbers SPEC §7.2 asks for (figure:
:func:`planner.plots.plot_formation_comparison`).
"""
from __future__ import annotations

import dataclasses
import math
import numbers
import time
from dataclasses import dataclass, field
from functools import partial
from typing import Callable, Mapping

import numpy as np

from maps.outcome import Outcome, PlanStatus
from maps.params import params_from_mapping
from maps.sdf import SignedDistanceField
from maps.validate import positive

from .errors import (GoalInCollisionError, GoalOutsideMapError, InvalidHorizonError, InvalidParameterError,
                     InvalidProblemError, NonFiniteInputError, StartInCollisionError, StartOutsideMapError)
from .graph import FACTOR_MODES, INITIALISATIONS, build_graph, values_to_states
from .solve import OPTIMIZERS, Progress, optimize_built
from .trajectory import Trajectory, team_dense_positions

__all__ = [
    "PlannerParams", "PlanAgent", "FormationEdge", "FormationMember", "PlanProblem", "PlanStatus", "PlanResult", "Planner",
    "plan", "validate", "horizon", "dense_check", "mover_clearance", "FormationMetrics", "FormationComparison",
    "formation_metrics", "compare_formation", "Progress",
]


# --------------------------------------------------------------------------- helpers
_pos = partial(positive, accept="real", wording="terse", error=InvalidParameterError, nonfinite_error=NonFiniteInputError)


def _vec(name: str, v, n: int | None = None) -> np.ndarray:
    try:
        a = np.array(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidProblemError(f"{name} must be a sequence of numbers, got {v!r}") from None
    if n is not None and a.shape != (n,):
        raise InvalidProblemError(f"{name} must have {n} entries, got {a.shape[0]} ({v!r})")
    if not np.all(np.isfinite(a)):
        raise NonFiniteInputError(f"{name} must be finite (found NaN or inf): {v!r}")
    a.setflags(write=False)
    return a


# --------------------------------------------------------------------------- parameters
@dataclass(frozen=True, kw_only=True)
class PlannerParams:
    """GPMP2 parameters (in the spirit of GPMP2's parameter guide).  Units in brackets."""

    qc: float = 1e-3
    """[m²/s³] GP power spectral density Qc (isotropic, Qc·I); 1e-4–1e-1 for ground robots at ~0.2 m/s.
    Larger lets the trajectory accelerate/turn more freely (obstacle and formation terms dominate; at
    ≥ 0.1 paths get kinks and speed bursts), smaller keeps it closer to the rest-to-rest straight line."""
    sigma_obs: float = 0.02
    """[m] obstacle hinge noise σ_obs; 0.005–0.1. Smaller pushes harder out of the ε band
    (more obstacle-averse, stiffer problem); larger tolerates penetration of the band."""
    epsilon: float = 0.2
    """[m] obstacle hinge safety distance ε (cost starts when body clearance < ε); 0.05–0.5.
    Larger keeps paths farther from obstacles but closes narrow gaps."""
    check_inter: int = 5
    """[-] GP-interpolated obstacle checks per interval (besides the support state); 0–20.
    More catches thin obstacles between support states at linear extra cost."""
    n_support: int = 50
    """[-] support states per agent including start and goal (N+1); 10–400. More resolves
    sharper manoeuvres; cost per iteration grows linearly."""
    total_time: float | None = None
    """[s] planning horizon; None = max(longest straight-line distance / nominal_speed, min_total_time)."""
    nominal_speed: float = 0.15
    """[m/s] speed used to derive total_time when it is None; below the robots' v_max."""
    min_total_time: float = 1.0
    """[s] lower bound for the derived total_time."""
    sigma_start: float = 1e-3
    """[m] start position prior σ (tight: the start is fixed)."""
    sigma_start_velocity: float | None = 1e-3
    """[m/s] start velocity prior σ (towards the agent's start_velocity, default 0); None = free."""
    sigma_goal: float = 1e-3
    """[m] goal position prior σ (tight)."""
    sigma_goal_velocity: float | None = 1e-3
    """[m/s] goal velocity prior σ (towards goal_velocity, default 0 = arrive at rest); None = free."""
    use_formation: bool = True
    """[-] add the formation factors of the problem (False = plan leaders independently of each other)."""
    sigma_formation: float = 0.1
    """[m] formation displacement noise σ_f (isotropic); 0.02–1. Smaller holds the shape more rigidly,
    larger lets obstacles squeeze it; keep it several times σ_obs so obstacles win in a gap."""
    use_separation: bool = True
    """[-] add inter-agent separation hinges between every pair of planned agents."""
    separation_radius: float | None = None
    """[m] radius r in the separation hinge ‖p_a − p_b‖ − 2r; None = use r_a + r_b (each agent's radius)."""
    separation_epsilon: float = 0.1
    """[m] separation safety margin ε_sep (cost starts when the bodies are closer than this); 0–0.5."""
    sigma_separation: float = 0.02
    """[m] separation hinge noise σ_sep."""
    velocity_limit: bool = True
    """[-] soft speed limits ‖v_k‖ ≤ v_max at support states for agents that have a v_max (rest-to-rest
    timing peaks at 1.5× the mean speed, so a tight total_time otherwise exceeds the robots' limits)."""
    sigma_velocity: float = 0.005
    """[m/s] speed-limit hinge noise."""
    initialisation: str = "route"
    """[-] "route" (default): the straight line first when it is free, else global route candidates
    (planner.route) timed by the GP prior, each optimised, the best feasible one wins; NO_PATH when an
    agent has no route at its body radius. "gp_mean": only the straight line from start to goal timed by the GP prior mean between the end states
    (rest-to-rest with the default velocity priors; the obstacle-free optimum); "constant_velocity":
    GPMP2's straight line at constant velocity (conflicts with zero end-velocity priors)."""
    optimizer: str = "levenberg_marquardt"
    """[-] "levenberg_marquardt" (robust default), "gauss_newton" (fastest when well initialised) or "dogleg"."""
    max_iterations: int = 100
    """[-] iteration limit; reaching it gives NOT_CONVERGED."""
    relative_tolerance: float = 1e-3
    """[-] stop when the relative error decrease of an iteration is below this (1e-3: later iterations
    move support states by millimetres)."""
    absolute_tolerance: float = 1e-6
    """[-] stop when the absolute error decrease of an iteration is below this."""
    lm_lambda_initial: float = 1e-3
    """[-] initial Levenberg–Marquardt damping λ."""
    lm_diagonal_damping: bool = True
    """[-] LM damps with the Hessian diagonal (Marquardt scaling) instead of the identity: fewer iterations here."""
    time_budget_s: float | None = None
    """[s] wall-time budget for the optimiser (checked between iterations); None = unlimited."""
    factor_mode: str = "batched"
    """[-] "batched" (fast, default), "interval" or "naive" (slow baseline); same cost, see planner.graph."""
    slice_intervals: int | None = None
    """[-] intervals per agent group factor (batched mode); None = 4 (8 beyond 100 intervals). Fewer, larger
    factors mean fewer Python callbacks but denser Jacobian blocks (see planner.graph)."""
    route_candidates: int = 3
    """[-] global route candidates in distinct homotopy classes optimised when the straight line is blocked
    (initialisation "route"); the best feasible one wins. More finds better detours at linear extra cost."""
    local_obstacle_size: float = 2.0
    """[m] the straight line is tried first when it crosses only obstacles whose extent (bounding-box
    diagonal, inflated by the body) is at most this — GPMP2 finds its own way round those; 0 = only when
    the straight line is free."""
    route_spacing: float = 0.15
    """[m] support-state spacing along a route: n_support = max(n_support, route length / this + 1)."""
    max_support: int = 400
    """[-] upper bound of the support states a route may ask for (long routes get coarser spacing)."""
    route_margin: float = 0.0
    """[m] clearance beyond the body radius that the route search demands (0: any passage the body fits)."""
    time_scaling: bool = True
    """[-] after optimising, stretch time uniformly so the densely sampled speed stays ≤ v_max (same path)."""
    collision_margin: float = 0.0
    """[m] the dense check reports IN_COLLISION when any body clearance is below this."""
    dense_check_step: float | None = None
    """[m] maximal travel between dense-check samples; None = half the SDF resolution."""
    mover_check_s: float | None = None
    """[s] the dense check holds a trajectory to the margin against the problem's predicted movers only over this
    long from its start; None = over their whole prediction.  The incremental replanner uses
    :data:`planner.replan.MOVER_CHECK_S` (a far prediction is too uncertain to refuse a replan on)."""

    def __post_init__(self):
        for name in ("qc", "sigma_obs", "nominal_speed", "min_total_time", "sigma_start", "sigma_goal",
                     "sigma_formation", "sigma_separation", "sigma_velocity"):
            object.__setattr__(self, name, _pos(name, getattr(self, name)))
        for name in ("epsilon", "separation_epsilon", "collision_margin"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(float(v)):
                raise InvalidParameterError(f"{name} must be a finite number of metres, got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.epsilon < 0 or self.separation_epsilon < 0:
            raise InvalidParameterError("epsilon and separation_epsilon must be >= 0 m")
        for name in ("sigma_start_velocity", "sigma_goal_velocity", "separation_radius", "dense_check_step",
                     "mover_check_s"):
            object.__setattr__(self, name, _pos(name, getattr(self, name), allow_none=True))
        tt = self.total_time
        if tt is not None:
            if isinstance(tt, bool) or not isinstance(tt, numbers.Real) or math.isnan(float(tt)):
                raise InvalidHorizonError(f"total_time must be a positive number of seconds or None, got {tt!r}")
            if not float(tt) > 0 or math.isinf(float(tt)):
                raise InvalidHorizonError(f"total_time must be a positive finite number of seconds, got {tt!r}")
            object.__setattr__(self, "total_time", float(tt))
        if self.slice_intervals is not None and (isinstance(self.slice_intervals, bool) or
                                                 not isinstance(self.slice_intervals, numbers.Integral) or
                                                 self.slice_intervals < 1):
            raise InvalidParameterError(f"slice_intervals must be a positive integer or None, got {self.slice_intervals!r}")
        for name, lo in (("n_support", 2), ("check_inter", 0), ("max_iterations", 1), ("route_candidates", 1),
                         ("max_support", 2)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                raise InvalidParameterError(f"{name} must be an integer, got {v!r}")
            if v < lo:
                exc = InvalidHorizonError if name == "n_support" else InvalidParameterError
                raise exc(f"{name} must be >= {lo}, got {v}" + (" (start and goal are support states)" if name == "n_support" else ""))
        if self.n_support > 100_000:
            raise InvalidHorizonError(f"n_support {self.n_support} is unreasonably large (max 100000)")
        for name in ("relative_tolerance", "absolute_tolerance"):
            object.__setattr__(self, name, _pos(name, getattr(self, name), allow_zero=True))
        if self.time_budget_s is not None:
            object.__setattr__(self, "time_budget_s", _pos("time_budget_s", self.time_budget_s))
        if self.optimizer not in OPTIMIZERS:
            raise InvalidParameterError(f"optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        if self.factor_mode not in FACTOR_MODES:
            raise InvalidParameterError(f"factor_mode must be one of {FACTOR_MODES}, got {self.factor_mode!r}")
        if self.initialisation not in INITIALISATIONS:
            raise InvalidParameterError(f"initialisation must be one of {INITIALISATIONS}, got {self.initialisation!r}")
        object.__setattr__(self, "lm_lambda_initial", _pos("lm_lambda_initial", self.lm_lambda_initial))
        object.__setattr__(self, "route_spacing", _pos("route_spacing", self.route_spacing))
        object.__setattr__(self, "route_margin", _pos("route_margin", self.route_margin, allow_zero=True))
        object.__setattr__(self, "local_obstacle_size", _pos("local_obstacle_size", self.local_obstacle_size, allow_zero=True))
        for name in ("use_formation", "use_separation", "velocity_limit", "lm_diagonal_damping", "time_scaling"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidParameterError(f"{name} must be true or false, got {getattr(self, name)!r}")
        self._check_ranges()

    #: [unit-free bounds] every numeric parameter's accepted range (inclusive); beyond it a request is refused
    #: with InvalidParameterError (a service must never allocate or iterate without bound on client input).
    RANGES = {
        "qc": (1e-9, 1e3), "sigma_obs": (1e-6, 10.0), "epsilon": (0.0, 10.0), "check_inter": (0, 50),
        "n_support": (2, 20_000), "total_time": (1e-2, 1e6), "nominal_speed": (1e-3, 100.0),
        "min_total_time": (1e-3, 1e6), "sigma_start": (1e-9, 1e3), "sigma_start_velocity": (1e-9, 1e3),
        "sigma_goal": (1e-9, 1e3), "sigma_goal_velocity": (1e-9, 1e3), "sigma_formation": (1e-6, 1e3),
        "separation_radius": (1e-4, 100.0), "separation_epsilon": (0.0, 10.0), "sigma_separation": (1e-6, 1e3),
        "sigma_velocity": (1e-6, 1e3), "max_iterations": (1, 10_000), "relative_tolerance": (0.0, 1.0),
        "absolute_tolerance": (0.0, 1e6), "lm_lambda_initial": (1e-12, 1e12), "time_budget_s": (1e-9, 1e6),
        "slice_intervals": (1, 1000), "local_obstacle_size": (0.0, 1e4), "route_candidates": (1, 10),
        "route_spacing": (1e-2, 1e3), "max_support": (2, 20_000), "route_margin": (0.0, 10.0),
        "collision_margin": (-1.0, 10.0), "dense_check_step": (1e-4, 10.0), "mover_check_s": (1e-3, 1e4),
    }

    def _check_ranges(self):
        for name, (lo, hi) in self.RANGES.items():
            v = getattr(self, name)
            if v is not None and not (lo <= v <= hi):
                exc = InvalidHorizonError if name in ("n_support", "total_time") else InvalidParameterError
                raise exc(f"{name} = {v!r} is out of range: it must lie in [{lo:g}, {hi:g}]")

    @classmethod
    def from_dict(cls, d: Mapping, *, where: str = "", base: "PlannerParams | None" = None) -> "PlannerParams":
        """Build from a mapping (e.g. a scenario's ``parameters.planner`` section); unknown keys are errors.

        :func:`maps.params.params_from_mapping` (integral floats from YAML/JSON become ints; ``where``
        names the mapping in errors; ``base`` an instance the mapping updates, default the defaults).
        """
        return params_from_mapping(cls, d, where=where, base=base, error=InvalidParameterError,
                                   noun="planner parameter")


# --------------------------------------------------------------------------- problem
@dataclass(frozen=True, kw_only=True)
class PlanAgent:
    """One planned agent (a leader role): start, goal and body."""

    id: str
    """Identifier (unique in the problem)."""
    start: np.ndarray
    """[m] start position (dim,) — dim 2 (planar) or 3 (x, y, z)."""
    goal: np.ndarray
    """[m] goal position (dim,)."""
    radius: float = 0.105
    """[m] body radius (one disc at the centre unless ``spheres`` is given; used by the separation hinge)."""
    spheres: tuple | None = None
    """Optional body spheres ((S, 2) world-frame offsets [m], (S,) radii [m]) replacing the single disc."""
    start_velocity: np.ndarray | None = None
    """[m/s] start velocity (dim,); None = at rest."""
    goal_velocity: np.ndarray | None = None
    """[m/s] goal velocity (dim,); None = at rest."""
    v_max: float | None = None
    """[m/s] speed limit used when PlannerParams.velocity_limit is on."""

    def __post_init__(self):
        if not isinstance(self.id, str) or not self.id:
            raise InvalidProblemError(f"agent id must be a non-empty string, got {self.id!r}")
        s = _vec(f"agent {self.id!r} start", self.start)
        if s.shape[0] not in (2, 3):
            raise InvalidProblemError(f"agent {self.id!r} start must be (x, y) or (x, y, z), got {s.shape[0]} numbers")
        dim = s.shape[0]
        object.__setattr__(self, "start", s)
        object.__setattr__(self, "goal", _vec(f"agent {self.id!r} goal", self.goal, dim))
        for name in ("start_velocity", "goal_velocity"):
            v = getattr(self, name)
            object.__setattr__(self, name, _vec(f"agent {self.id!r} {name}", np.zeros(dim) if v is None else v, dim))
        object.__setattr__(self, "radius", _pos(f"agent {self.id!r} radius", self.radius))
        object.__setattr__(self, "v_max", _pos(f"agent {self.id!r} v_max", self.v_max, allow_none=True))
        if self.spheres is not None:
            try:
                off, rad = self.spheres
            except (TypeError, ValueError):
                raise InvalidProblemError(f"agent {self.id!r} spheres must be (offsets (S,2), radii (S,))") from None
            off = np.array(off, dtype=float).reshape(-1, 2)
            rad = np.array(rad, dtype=float).reshape(-1)
            if len(off) != len(rad) or len(rad) == 0:
                raise InvalidProblemError(f"agent {self.id!r}: {len(off)} sphere offsets but {len(rad)} radii")
            if not (np.all(np.isfinite(off)) and np.all(np.isfinite(rad))):
                raise NonFiniteInputError(f"agent {self.id!r} sphere offsets/radii must be finite")
            if np.any(rad <= 0):
                raise InvalidProblemError(f"agent {self.id!r} sphere radii must be > 0")
            off.setflags(write=False)
            rad.setflags(write=False)
            object.__setattr__(self, "spheres", (off, rad))

    @property
    def dim(self) -> int:
        return self.start.shape[0]

    @property
    def sphere_offsets(self) -> np.ndarray:
        return np.zeros((1, 2)) if self.spheres is None else self.spheres[0]

    @property
    def sphere_radii(self) -> np.ndarray:
        return np.array([self.radius]) if self.spheres is None else self.spheres[1]


@dataclass(frozen=True, kw_only=True)
class FormationEdge:
    """Desired displacement ``δ_ab = p_a − p_b`` between two planned agents (world frame)."""

    a: str
    b: str
    delta: np.ndarray
    """[m] desired displacement of a from b: (dim,), or (n_support, dim) for one per support state."""
    weight: np.ndarray | None = None
    """[-] optional (n_support,) factor weights in [0, 1] (σ_f / w per support state; 0 = released there).
    The planner sets them where a route's free width is below the formation's (see planner.planner)."""

    def __post_init__(self):
        if self.a == self.b:
            raise InvalidProblemError(f"formation edge needs two different agents, got {self.a!r} twice")
        if self.weight is not None:
            w = np.array(self.weight, dtype=float).reshape(-1)
            if not np.all(np.isfinite(w)) or np.any(w < 0) or np.any(w > 1):
                raise InvalidProblemError(f"formation weights {self.a}-{self.b} must lie in [0, 1]")
            w.setflags(write=False)
            object.__setattr__(self, "weight", w)
        name = f"formation delta {self.a}-{self.b}"
        d = np.asarray(self.delta, dtype=float) if not isinstance(self.delta, np.ndarray) else self.delta
        if d.ndim == 2:  # one displacement per support state (time-varying formation)
            if not np.all(np.isfinite(d)):
                raise NonFiniteInputError(f"{name} must be finite (found NaN or inf)")
            d = np.array(d, dtype=float)
            d.setflags(write=False)
            object.__setattr__(self, "delta", d)
            return
        object.__setattr__(self, "delta", _vec(name, self.delta))

    @property
    def varying(self) -> bool:
        """True when ``delta`` holds one displacement per support state ((n_support, dim))."""
        return self.delta.ndim == 2


@dataclass(frozen=True, kw_only=True)
class FormationMember:
    """One member F_i of a formation set (SPEC §6): its leader displacements and its minimum passable width."""

    name: str
    """Formation name (e.g. "square", "line")."""
    min_width: float
    """[m] M_i: the narrowest free width this member can pass (its width plus clearance)."""
    edges: tuple
    """:class:`FormationEdge` per leader pair — the same (a, b) pairs as the problem's ``formation``."""

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise InvalidProblemError(f"formation member name must be a non-empty string, got {self.name!r}")
        object.__setattr__(self, "min_width", _pos(f"formation member {self.name!r} min_width", self.min_width))
        edges = tuple(self.edges)
        for e in edges:
            if not isinstance(e, FormationEdge):
                raise InvalidProblemError(f"formation member {self.name!r} edges must be FormationEdge, got {type(e).__name__}")
        object.__setattr__(self, "edges", edges)


MAX_MOVERS = 64
"""Moving obstacles one problem may carry (:attr:`PlanProblem.movers`)."""


def checked_movers(movers) -> tuple:
    """``movers`` as a tuple of at most :data:`MAX_MOVERS` :class:`maps.moving.PredictedDisc`; else
    :class:`InvalidProblemError` naming what is wrong."""
    from maps.moving import PredictedDisc

    movers = tuple(movers)
    if len(movers) > MAX_MOVERS:
        raise InvalidProblemError(f"{len(movers)} movers, more than {MAX_MOVERS}")
    for m in movers:
        if not isinstance(m, PredictedDisc):
            raise InvalidProblemError(f"movers must be maps.moving.PredictedDisc, got {type(m).__name__}")
    return movers


@dataclass(frozen=True, kw_only=True)
class PlanProblem:
    """Everything :func:`plan` needs: the SDF, the planned agents, optional formation and parameters."""

    sdf: SignedDistanceField
    """Signed distance field of the map (maps.SignedDistanceField); its extent is the map."""
    agents: tuple
    """Planned agents (:class:`PlanAgent`), all with the same dim."""
    formation: tuple = ()
    """Formation edges (:class:`FormationEdge`), or a mapping {(a, b): δ_ab}."""
    params: PlannerParams = field(default_factory=PlannerParams)
    """Planner parameters."""
    initial: Mapping | None = None
    """Optional warm start {agent id: (n_support, 2·dim) states}; default the straight line."""
    formation_set: tuple = ()
    """Optional formation set (:class:`FormationMember`, widest first, ``min_width`` strictly decreasing, each
    with the same edge pairs as ``formation``): the planner then lets δ_ab(t) change along the route — the
    widest member in open space, narrower ones where the route's free width is below M_i (SPEC §6)."""
    movers: tuple = ()
    """Optional moving obstacles predicted over the plan (:class:`maps.moving.PredictedDisc`, on the plan's clock:
    t = 0 at the start states, at most :data:`MAX_MOVERS`): space-time hinges, every check point against the discs
    at its own time.  Needs the ``"batched"`` factor mode; a plan with movers is not re-timed (a slower plan would
    meet them at other times)."""

    def __post_init__(self):
        if not isinstance(self.sdf, SignedDistanceField):
            raise InvalidProblemError(f"sdf must be a maps.SignedDistanceField, got {type(self.sdf).__name__}")
        agents = tuple(self.agents)
        if not agents:
            raise InvalidProblemError("a plan problem needs at least one agent")
        for a in agents:
            if not isinstance(a, PlanAgent):
                raise InvalidProblemError(f"agents must be PlanAgent instances, got {type(a).__name__}")
        ids = [a.id for a in agents]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise InvalidProblemError(f"duplicate agent ids {dup}")
        dims = {a.dim for a in agents}
        if len(dims) > 1:
            raise InvalidProblemError(f"all agents of one problem must share the position dimension, got {sorted(dims)}")
        object.__setattr__(self, "agents", agents)
        form = self.formation
        if isinstance(form, Mapping):
            form = tuple(FormationEdge(a=a, b=b, delta=d) for (a, b), d in form.items())
        form = tuple(form)
        dim = agents[0].dim
        for e in form:
            if not isinstance(e, FormationEdge):
                raise InvalidProblemError(f"formation entries must be FormationEdge, got {type(e).__name__}")
            missing = [x for x in (e.a, e.b) if x not in ids]
            if missing:
                raise InvalidProblemError(f"formation edge {e.a}-{e.b} names unknown agent(s) {missing}; agents are {ids}")
            if e.delta.shape[-1] != dim:
                raise InvalidProblemError(f"formation delta {e.a}-{e.b} must have {dim} entries, got {e.delta.shape[-1]}")
        object.__setattr__(self, "formation", form)
        fset = tuple(self.formation_set)
        if fset:
            if len(fset) < 2:
                raise InvalidProblemError("a formation set needs at least two members (widest first)")
            pairs = sorted((e.a, e.b) for e in form)
            for m in fset:
                if not isinstance(m, FormationMember):
                    raise InvalidProblemError(f"formation_set entries must be FormationMember, got {type(m).__name__}")
                if sorted((e.a, e.b) for e in m.edges) != pairs:
                    raise InvalidProblemError(f"formation member {m.name!r} must have the edges {pairs} of the problem's formation")
                for e in m.edges:
                    if e.delta.shape[0] != dim:
                        raise InvalidProblemError(f"formation member {m.name!r} delta {e.a}-{e.b} must have {dim} entries")
            widths = [m.min_width for m in fset]
            if any(b >= a for a, b in zip(widths, widths[1:])):
                raise InvalidProblemError(f"formation set min_width must strictly decrease (widest first), got {widths}")
        object.__setattr__(self, "formation_set", fset)
        object.__setattr__(self, "movers", checked_movers(self.movers))
        if not isinstance(self.params, PlannerParams):
            raise InvalidProblemError("params must be a PlannerParams")
        if self.initial is not None:
            init = {}
            for k, v in dict(self.initial).items():
                if k not in ids:
                    raise InvalidProblemError(f"initial trajectory for unknown agent {k!r}")
                a = np.array(v, dtype=float)
                if a.shape != (self.params.n_support, 2 * dim):
                    raise InvalidProblemError(f"initial states of {k!r} must be ({self.params.n_support}, {2 * dim}), got {a.shape}")
                if not np.all(np.isfinite(a)):
                    raise NonFiniteInputError(f"initial states of {k!r} contain NaN or inf")
                init[k] = a
            object.__setattr__(self, "initial", init)

    @property
    def dim(self) -> int:
        return self.agents[0].dim


def horizon(problem: PlanProblem) -> tuple[float, float]:
    """``(total_time, dt)`` [s] of the problem's time grid."""
    p = problem.params
    if p.total_time is not None:
        T = p.total_time
    else:
        dist = max(float(np.linalg.norm(a.goal - a.start)) for a in problem.agents)
        T = max(dist / p.nominal_speed, p.min_total_time)
    dt = T / (p.n_support - 1)
    if not dt > 0:  # pragma: no cover - guarded by the params' validation
        raise InvalidHorizonError(f"time step must be > 0 s, got {dt}")
    return T, dt


def _clearance(sdf, agent: PlanAgent, xy: np.ndarray) -> np.ndarray:
    """(M,) minimal body clearance of ``agent`` at positions xy (M, 2)."""
    return _body_clearance(agent, len(xy), sdf.distance(_sphere_centres(agent, xy)))


def _sphere_centres(agent: PlanAgent, xy: np.ndarray) -> np.ndarray:
    """(M·S, 2) the centres of ``agent``'s body spheres at positions xy (M, 2), position-major."""
    return (xy[:, None, :] + agent.sphere_offsets[None]).reshape(-1, 2)


def _body_clearance(agent: PlanAgent, m: int, d: np.ndarray) -> np.ndarray:
    """(m,) minimal body clearance from the field's distances ``d`` (m·S,) at :func:`_sphere_centres`."""
    return (d.reshape(m, -1) - agent.sphere_radii[None]).min(axis=1)


def _team_clearance(sdf, agents, xys) -> list:
    """[m] each agent's smallest body clearance over its positions ``xys[i]`` (M_i, 2) (:func:`_clearance`'s, the
    field looked up once for the whole team)."""
    cs = [_sphere_centres(a, xy) for a, xy in zip(agents, xys)]
    d = sdf.distance(np.concatenate(cs)) if len(cs) > 1 else sdf.distance(cs[0])
    out, i = [], 0
    for a, xy, c in zip(agents, xys, cs):
        out.append(float(_body_clearance(a, len(xy), d[i:i + len(c)]).min()))
        i += len(c)
    return out


def dense_samples(problem: PlanProblem, trajectories: Mapping[str, Trajectory], step: float) -> dict:
    """{agent id: (times, positions)}: every interval sampled so that no agent moves more than ``step`` [m]."""
    trajs = [trajectories[a.id] for a in problem.agents]
    team = _team_states(trajs)
    if team is not None:  # the team's trajectories share their uniform support times (a plan's do): one pass
        return team_samples(problem.agents, *team, step)
    seg = max(float(np.max(np.linalg.norm(np.diff(t.positions, axis=0), axis=1), initial=0.0)) for t in trajs)
    vmax = max(float(np.max(np.linalg.norm(t.velocities, axis=1), initial=0.0)) for t in trajs)
    dtm = max(float(np.max(np.diff(t.times))) for t in trajs)
    per = _dense_per(seg, vmax, dtm, step)
    return {a.id: t.dense_positions(per) for a, t in zip(problem.agents, trajs)}


def team_samples(agents, times: np.ndarray, X: np.ndarray, dt: float, step: float) -> dict:
    """:func:`dense_samples` of the team ``agents`` whose states ``X`` (A, N1, D) share the uniform support
    ``times`` (spacing ``dt``): one interpolation for all."""
    dim = X.shape[2] // 2
    seg = float(np.max(np.linalg.norm(np.diff(X[..., :dim], axis=1), axis=2), initial=0.0))
    vmax = float(np.max(np.linalg.norm(X[..., dim:], axis=2), initial=0.0))
    t, P = team_dense_positions(times, X, _dense_per(seg, vmax, dt, step))
    return {a.id: (t, P[i]) for i, a in enumerate(agents)}


def _dense_per(seg: float, vmax: float, dt: float, step: float) -> int:
    """Samples per interval so that no agent moves more than ``step`` between two: the cubic between two states
    travels at most ~ max(chord ``seg``, 1.5·|v|·dt) (Hermite bound, generous); at most 400."""
    travel = max(seg, 1.5 * vmax * dt)
    return int(min(max(math.ceil(travel / step), 1), 400))


def _team_states(trajs) -> tuple | None:
    """``(times, states (A, N1, D), dt)`` when every trajectory of ``trajs`` has the same uniform support times and
    state size, else None."""
    t0 = trajs[0].times
    u = trajs[0]._uniform_dt()
    if u is None or any(t.times is not t0 and (t.times.shape != t0.shape or not np.array_equal(t.times, t0))
                        or t.states.shape != trajs[0].states.shape for t in trajs[1:]):
        return None
    return t0, np.stack([t.states for t in trajs]), float(trajs[0]._dts.max())


def _mover_min(movers, agent: PlanAgent, xy: np.ndarray, times: np.ndarray, margin: float,
               horizon_s: float | None = None) -> float:
    """[m] the smallest clearance from the predicted ``movers`` along the samples (those within ``horizon_s`` of the
    start; None: all), counted from the start: a trajectory that starts inside a prediction closer than ``margin``
    (the person next to the robot now: the APF's business) is held to not getting deeper than that, not to the
    margin it cannot have."""
    if horizon_s is not None:
        times = np.asarray(times, dtype=float)
        near = times <= times[0] + float(horizon_s)
        xy, times = xy[near], times[near]
    mc = _mover_clearance(movers, agent, xy, times)
    return float(mc.min()) + max(0.0, margin - float(mc[0]))


def mover_clearance(problem: PlanProblem, trajectories: Mapping[str, Trajectory], movers,
                    step: float | None = None) -> dict:
    """{agent id: [m] smallest body clearance from the predicted ``movers`` along dense samples} (as
    :func:`dense_check` counts it; inf where none comes near)."""
    step = step if step is not None else 0.5 * problem.sdf.resolution
    margin = problem.params.collision_margin + float(getattr(problem.sdf, "optimism_m", 0.0))
    samples = dense_samples(problem, trajectories, step)
    return {a.id: _mover_min(tuple(movers), a, samples[a.id][1][:, :2], samples[a.id][0], margin,
                             problem.params.mover_check_s) if movers else math.inf for a in problem.agents}


def _mover_clearance(movers, agent: PlanAgent, xy: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(M,) minimal body clearance of ``agent`` at positions xy (M, 2) at ``times`` (M,) from the predicted
    ``movers`` (inf where none is)."""
    from maps.moving import predicted_distance

    c = xy[:, None, :] + agent.sphere_offsets[None]
    t = np.broadcast_to(np.asarray(times, dtype=float)[:, None], c.shape[:2])
    d = predicted_distance(c.reshape(-1, 2), t.reshape(-1), movers)[0].reshape(len(xy), -1) - agent.sphere_radii[None]
    return d.min(axis=1)


def validate(problem: PlanProblem) -> None:
    """Raise the specific :class:`PlannerError` for a start/goal outside the map or in collision."""
    sdf = problem.sdf
    x0, y0, x1, y1 = sdf.extent
    for a in problem.agents:
        for what, p, out_err, col_err in (("start", a.start, StartOutsideMapError, StartInCollisionError),
                                          ("goal", a.goal, GoalOutsideMapError, GoalInCollisionError)):
            if not sdf.contains(p[:2])[0]:
                raise out_err(f"agent {a.id!r} {what} ({p[0]:.3f}, {p[1]:.3f}) is outside the map "
                              f"x ∈ [{x0:.3f}, {x1:.3f}], y ∈ [{y0:.3f}, {y1:.3f}]; move it inside")
            cl = float(_clearance(sdf, a, p[None, :2])[0])
            if cl < 0:
                raise col_err(f"agent {a.id!r} {what} ({p[0]:.3f}, {p[1]:.3f}) is in collision: body clearance "
                              f"{cl:.3f} m < 0 (radius {a.radius} m); move it at least {-cl:.3f} m away from the obstacle")


# --------------------------------------------------------------------------- result
@dataclass(frozen=True, kw_only=True)
class PlanResult(Outcome):
    """Outcome of :func:`plan` (a failed result still carries its trajectories); ``succeeded``: status SUCCEEDED."""

    status: PlanStatus
    trajectories: dict
    """{agent id: Trajectory} in the problem's agent order."""
    iterations: int
    """[-] optimiser iterations done."""
    initial_error: float
    """[-] factor-graph error of the initialisation."""
    final_error: float
    """[-] factor-graph error of the returned trajectories."""
    solve_time_s: float
    """[s] wall time of graph building + optimisation + dense check."""
    min_clearance_m: float
    """[m] smallest body clearance to obstacles along the dense interpolated trajectories."""
    message: str = ""
    min_separation_m: float = math.inf
    """[m] smallest ‖p_a − p_b‖ − (r_a + r_b) over agent pairs along the dense trajectories (inf for one agent)."""
    clearance_by_agent: dict = field(default_factory=dict)
    """{agent id: min clearance [m]}."""
    errors: tuple = ()
    """[-] graph error after each iteration."""
    total_time_s: float = 0.0
    """[s] planning horizon of the trajectories."""
    factor_counts: dict = field(default_factory=dict)
    peak_speed_m_s: float = 0.0
    """[m/s] largest speed of any agent along the densely sampled (GP-interpolated) trajectories."""
    peak_speed_by_agent: dict = field(default_factory=dict)
    """{agent id: dense peak speed [m/s]}."""
    time_scale: float = 1.0
    """[-] factor by which time was stretched after optimisation to respect v_max densely (1 = none)."""
    initialisation: str = ""
    """Which candidate produced the result ("straight line", "route 2", ...)."""
    n_support: int = 0
    """[-] support states per agent of the returned trajectories."""
    candidates: tuple = ()
    """(initialisation, status, solve time [s]) of every candidate tried, in order."""

    @property
    def succeeded(self) -> bool:
        return self.status is PlanStatus.SUCCEEDED


def dense_check(problem: PlanProblem, trajectories: Mapping[str, Trajectory], step: float | None = None):
    """Minimal obstacle clearance per agent and minimal pairwise separation along dense samples.

    Samples every interval so that no agent moves more than ``step`` [m]
    (default half the SDF resolution) between samples.  Returns
    ``(clearance_by_agent, min_separation, times)``.  The problem's ``movers`` count as obstacles where and when
    they are (the trajectories' times on the movers' clock): :func:`mover_clearance`.
    """
    step = step if step is not None else 0.5 * problem.sdf.resolution
    return check_samples(problem.sdf, problem.agents, problem.movers, problem.params,
                         dense_samples(problem, trajectories, step))


def check_samples(sdf, agents, movers, params, samples: dict):
    """:func:`dense_check`'s answer ``(clearance_by_agent, min_separation, times)`` for the dense ``samples``
    ({agent id: (times, positions)}) of ``agents`` on ``sdf`` with the predicted ``movers`` (``params``: the
    collision margin and mover horizon)."""
    pos = {}
    clear = {}
    margin = params.collision_margin + float(getattr(sdf, "optimism_m", 0.0))
    mins = _team_clearance(sdf, agents, [samples[a.id][1][:, :2] for a in agents])
    for a, c in zip(agents, mins):
        times, p = samples[a.id]
        pos[a.id] = p
        clear[a.id] = c
        if movers:
            clear[a.id] = min(clear[a.id], _mover_min(movers, a, p[:, :2], times, margin, params.mover_check_s))
    sep = math.inf
    for i in range(len(agents)):
        for j in range(i + 1, len(agents)):
            d = np.linalg.norm(pos[agents[i].id] - pos[agents[j].id], axis=1) - (agents[i].radius + agents[j].radius)
            sep = min(sep, float(d.min()))
    return clear, sep, times


def _dense_speed(trajectories, per: int = 8) -> dict:
    """{agent id: peak speed [m/s]} over ``per`` samples per interval (GP-interpolated velocities)."""
    out = {}
    for aid, t in trajectories.items():
        times = t.dense_times(per)
        v = t.sample(times)[1]
        out[aid] = float(np.max(np.linalg.norm(v, axis=1), initial=0.0))
    return out


def _time_scale(problem: PlanProblem, trajectories: dict, peak: dict) -> tuple[dict, float, dict]:
    """Stretch time uniformly so every agent's dense peak speed ≤ 0.995 v_max (the path is unchanged).

    Scaling support times by c and velocities by 1/c leaves the cubic
    Hermite curve of every interval unchanged (its shape depends on
    ``Δt·v``), so the geometry — and with it clearance and separation — is
    exactly that of the optimised path; speeds and accelerations drop by
    c and c².  All agents share c so the team stays synchronised.
    """
    c = 1.0
    for a in problem.agents:
        if a.v_max is not None and peak.get(a.id, 0.0) > 0.995 * a.v_max:
            c = max(c, peak[a.id] / (0.995 * a.v_max))
    if c <= 1.0:
        return trajectories, 1.0, peak
    out = {}
    for aid, t in trajectories.items():
        X = np.array(t.states)
        X[:, t.dim:] /= c
        out[aid] = Trajectory(agent_id=aid, times=(t.times - t.times[0]) * c + t.times[0], states=X, role=t.role)
    return out, c, {k: v / c for k, v in peak.items()}


def _adaptive_check_inter(problem: PlanProblem, X0: np.ndarray, base: int) -> int:
    """Interpolated checks per interval so that consecutive obstacle checks are ≤ r_min − optimism apart.

    Two collision-free discs of radius r whose centres are ≤ 2r apart cover
    the segment between them, so no obstacle can hide between checks; the
    spacing is halved for the curvature of the interpolant and reduced by
    the SDF's optimism bound.  Travel per interval is the largest chord of
    the initial trajectory times 1.5 (the rest-to-rest peak-to-mean ratio).
    """
    r_min = min(float(np.min(a.sphere_radii)) for a in problem.agents)
    opt = float(getattr(problem.sdf, "optimism_m", 0.0))
    spacing = max(r_min - opt, 0.25 * r_min, 0.5 * problem.sdf.resolution)
    chord = float(np.max(np.linalg.norm(np.diff(X0[:, :, :2], axis=1), axis=-1), initial=0.0))
    need = int(math.ceil(1.5 * chord / spacing)) - 1
    return int(min(max(base, need), 40))


def _release_weights(problem: PlanProblem, X0: np.ndarray, staggered: bool) -> tuple:
    """Formation edges with weights that release the factor where the formation cannot be kept.

    * Staggered initialisation (planner.stagger: agents pass a passage one
      after the other): ``w = exp(−(‖d_k − δ_k‖ / s)²)``, ``d_k`` the initial
      displacement, ``s = 0.25 ‖δ‖ + 0.1 m`` — 1 where the initial
      trajectories keep the formation, ~0 where they are in single file (a
      factor there would pull them back abreast into the walls).
    * Otherwise, by the free width: the pair fits abreast where the SDF at
      the midpoint of their initial positions is at least ``‖δ‖/2 + r``;
      ``w = clip((sdf(mid) − r) / (‖δ‖/2 + 0.1 m), 0, 1)`` releases the factor
      only in passages narrower than the pair (SPEC §7.2: the formation is
      held in open space and may yield where obstacles demand).
    """
    ids = {a.id: i for i, a in enumerate(problem.agents)}
    rad = {a.id: float(np.max(a.sphere_radii)) for a in problem.agents}
    out = []
    for e in problem.formation:
        pa, pb = X0[ids[e.a], :, :problem.dim], X0[ids[e.b], :, :problem.dim]
        delta = np.broadcast_to(e.delta, pa.shape)
        size = np.linalg.norm(delta, axis=1)
        if staggered:
            w = np.exp(-(np.linalg.norm(pa - pb - delta, axis=1) / (0.25 * size + 0.1)) ** 2)
        else:
            mid = 0.5 * (pa + pb)[:, :2]
            r = max(rad[e.a], rad[e.b])
            w = np.clip((problem.sdf.distance(mid) - r) / (0.5 * size + 0.1), 0.0, 1.0)
        out.append(dataclasses.replace(e, weight=w))
    return tuple(out)


def _solve(problem: PlanProblem, params: PlannerParams, T: float, X0: np.ndarray | None, uf: bool, cancel, progress,
           label: str, release_formation: bool = False, staggered: bool = False) -> PlanResult:
    """Build, optimise and check one candidate initialisation (``X0`` None = the params' own initialisation)."""
    t0 = time.perf_counter()
    if X0 is None:
        from .graph import initial_states
        X0 = initial_states(problem, params, T)
    if problem.formation_set and uf:
        from .formation_schedule import schedule_deltas
        times = np.linspace(0.0, T, params.n_support)
        deltas, _ = schedule_deltas(problem.sdf, times, X0[:, :, :2], problem.formation_set)
        edges = tuple(FormationEdge(a=e.a, b=e.b, delta=deltas[(e.a, e.b)]) for e in problem.formation)
        problem = dataclasses.replace(problem, formation=edges)
    if release_formation and problem.formation and uf:
        problem = dataclasses.replace(problem, formation=_release_weights(problem, X0, staggered))
    params = dataclasses.replace(params, check_inter=_adaptive_check_inter(problem, X0, params.check_inter))
    built = build_graph(problem, params, total_time=T, init_states=X0, use_formation=uf, cull_pairs=True)
    out = optimize_built(built, optimizer=params.optimizer, max_iterations=params.max_iterations,
                   relative_tolerance=params.relative_tolerance, absolute_tolerance=params.absolute_tolerance,
                   time_budget_s=params.time_budget_s, cancel=cancel, progress=progress,
                   lm_lambda_initial=params.lm_lambda_initial, lm_diagonal_damping=params.lm_diagonal_damping)
    X = values_to_states(out.values, built.layout)
    times = built.layout.times
    trajs = {a.id: Trajectory(agent_id=a.id, times=times, states=X[i]) for i, a in enumerate(problem.agents)}
    peak = _dense_speed(trajs)
    scale = 1.0
    if params.time_scaling and not problem.movers:
        trajs, scale, peak = _time_scale(problem, trajs, peak)
    clear, sep, _ = dense_check(problem, trajs, params.dense_check_step)
    min_clear = min(clear.values())
    margin = params.collision_margin + float(getattr(problem.sdf, "optimism_m", 0.0))
    collide = min_clear < margin or sep < 0
    if out.stop == "cancelled":
        status, msg = PlanStatus.CANCELLED, f"cancelled after {out.iterations} iterations"
    elif out.stop == "timed_out":
        status, msg = PlanStatus.TIMED_OUT, f"time budget {params.time_budget_s} s used up after {out.iterations} iterations"
    elif collide:
        worst = min(clear, key=clear.get)
        status = PlanStatus.IN_COLLISION
        msg = (f"dense check: agent {worst!r} clearance {clear[worst]:.3f} m (needs ≥ {margin:.3f} m)"
               if min_clear < margin else f"dense check: agents come {-sep:.3f} m too close to each other")
    elif not out.converged:
        why = "Gauss–Newton step increased the error" if out.stop == "diverged" else f"no convergence within {params.max_iterations} iterations"
        status, msg = PlanStatus.NOT_CONVERGED, why
    else:
        status, msg = PlanStatus.SUCCEEDED, f"converged in {out.iterations} iterations"
    msg = f"{label}: {msg}"
    if scale > 1.0:
        msg += f"; time stretched ×{scale:.3f} to keep the dense speed ≤ v_max"
    counts = dict(built.counts)
    counts["check_inter"] = params.check_inter
    return PlanResult(status=status, trajectories=trajs, iterations=out.iterations, initial_error=out.initial_error,
                      final_error=out.final_error, solve_time_s=time.perf_counter() - t0, min_clearance_m=min_clear,
                      message=msg, min_separation_m=sep, clearance_by_agent=clear, errors=out.errors,
                      total_time_s=T * scale, factor_counts=counts, peak_speed_m_s=max(peak.values()),
                      peak_speed_by_agent=peak, time_scale=scale, initialisation=label,
                      n_support=params.n_support)


def _formation_centre_init(problem: PlanProblem, p: PlannerParams, rp):
    """(X0, T, n) along the formation centre's first route, or None when the centre has no route.

    Centre = mean of the starts → mean of the goals; each leader keeps its
    offset from the centre (start offsets blended into goal offsets along
    the route), scaled by ``s_k = clip((sdf(c_k) − r) / max‖o‖, s_min, 1)``
    where the passage is narrower than the formation (``s_min`` keeps the
    leaders a separation distance apart), the scale taking the minimum over
    a window of the formation's size along the route so the shape has
    shrunk before the narrow part.
    """
    from .route import NoRoute, iter_routes, time_route

    A = problem.agents
    starts = np.array([a.start[:2] for a in A])
    goals = np.array([a.goal[:2] for a in A])
    c0, c1 = starts.mean(axis=0), goals.mean(axis=0)
    r = max(float(np.max(a.sphere_radii)) for a in A)
    try:
        route = next(iter_routes(problem.sdf, c0, c1, r, rp, agent="formation centre"))
    except (NoRoute, StopIteration):
        return None
    L = route.length
    Tk = p.total_time if p.total_time is not None else max(L / p.nominal_speed, p.min_total_time)
    n = int(min(max(p.n_support, math.ceil(L / p.route_spacing) + 1), max(p.max_support, p.n_support)))
    C = time_route(route.points, n, Tk)
    tau = np.linspace(0.0, 1.0, n)
    f = (3 * tau**2 - 2 * tau**3)[:, None, None]
    O = (1 - f) * (starts - c0)[None] + f * (goals - c1)[None]              # (n, A, 2)
    size = np.linalg.norm(O, axis=-1).max(axis=1)                            # (n,)
    ia, ib = np.triu_indices(len(A), 1)
    pair = np.linalg.norm(O[:, ia] - O[:, ib], axis=-1).min(axis=1)          # (n,)
    min_sep = 2 * r + p.separation_epsilon
    s_min = np.clip(min_sep / np.maximum(pair, 1e-9), 0.0, 1.0)
    scale = np.clip((problem.sdf.distance(C[:, :2]) - r) / np.maximum(size, 1e-9), s_min, 1.0)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C[:, :2], axis=0), axis=1))])
    ext = float(size.max()) + r
    lo = np.searchsorted(arc, arc - ext, side="left")
    hi = np.searchsorted(arc, arc + ext, side="right")
    scale = np.array([scale[a:b].min() for a, b in zip(lo, np.maximum(hi, lo + 1))])
    P = C[:, None, :2] + scale[:, None, None] * O                           # (n, A, 2)
    t = np.linspace(0.0, Tk, n)
    V = np.gradient(P, t, axis=0)
    V[0] = V[-1] = 0.0
    X0 = np.concatenate([P, V], axis=-1).transpose(1, 0, 2)                  # (A, n, 4)
    if problem.dim == 3:
        sig, dsig = f[:, 0, 0], (6 * tau - 6 * tau**2) / Tk
        X0 = np.stack([np.column_stack([X0[i, :, 0:2], a.start[2] + sig * (a.goal[2] - a.start[2]), X0[i, :, 2:4],
                                        dsig * (a.goal[2] - a.start[2])]) for i, a in enumerate(A)])
    return X0, Tk, n


def _path_length(result: PlanResult) -> float:
    return float(sum(np.linalg.norm(np.diff(t.dense_positions(4)[1], axis=0), axis=1).sum()
                     for t in result.trajectories.values()))


def _straight_is_local(problem: PlanProblem, small: float) -> bool:
    """True when every agent's straight line is free or crosses only *small* obstacles.

    An obstacle is what the straight line crosses of a connected blocked
    region of the SDF lattice at the agent's radius (plus the SDF's
    optimism); it is small when its bounding box diagonal is ≤ ``small``.
    GPMP2 pushes a straight line round small obstacles by itself (and keeps
    the thesis' behaviour there, e.g. leaders passing a block on either
    side); a long obstacle (a wall, a maze) needs a global route.
    """
    sdf = problem.sdf
    paths = []
    for a in problem.agents:
        seg = np.asarray(a.goal[:2] - a.start[:2])
        n = max(2, int(math.ceil(np.linalg.norm(seg) / (0.5 * sdf.resolution))) + 1)
        paths.append((a.start[:2] + np.linspace(0.0, 1.0, n)[:, None] * seg, float(np.max(a.sphere_radii))))
    return crosses_only_small(sdf, paths, small)


def crosses_only_small(sdf, paths, small: float) -> bool:
    """True when every path — ``(points (n, 2), body radius)``, sampled at ≤ half the SDF resolution — is free or
    crosses only obstacles whose connected blocked region (at the radius plus the SDF's optimism) has a bounding
    box diagonal ≤ ``small`` [m] (the rule of :func:`_straight_is_local`; the incremental replanner asks it of
    the old plan's remaining path)."""
    from scipy import ndimage

    opt = float(getattr(sdf, "optimism_m", 0.0))
    res = float(sdf.resolution)
    rows, cols = sdf.values.shape
    pad = int(math.ceil(small / res)) + 2
    paths = [(np.asarray(pts, dtype=float)[:, :2], float(radius)) for pts, radius in paths]
    d_all = sdf.distance(np.concatenate([pts for pts, _ in paths])) if paths else None   # one lookup for all
    i0 = 0
    for pts, radius in paths:
        r = radius + opt
        hit = d_all[i0:i0 + len(pts)] < r
        i0 += len(pts)
        if not hit.any():
            continue
        if small <= 0:
            return False
        u = np.rint((pts[hit] - sdf.origin) / res).astype(int)
        np.minimum(np.maximum(u, 0), (cols - 1, rows - 1), out=u)  # the lattice's (col, row) range
        # the blocked regions are labelled in a window reaching ``small`` (+2 cells) beyond the hit cells only: a
        # region that leaves the window spans more than ``small`` from its hit cell (its box in the window already
        # says so), one that does not is whole in it — the same answer as labelling the whole lattice
        r0, c0 = max(int(u[:, 1].min()) - pad, 0), max(int(u[:, 0].min()) - pad, 0)
        r1, c1 = min(int(u[:, 1].max()) + pad + 1, rows), min(int(u[:, 0].max()) + pad + 1, cols)
        lab, _ = ndimage.label(sdf.values[r0:r1, c0:c1] < r, structure=np.ones((3, 3), bool))
        boxes = ndimage.find_objects(lab)
        for k in np.unique(lab[u[:, 1] - r0, u[:, 0] - c0]):
            if k == 0:
                continue
            rs, cs = boxes[k - 1]
            if math.hypot(rs.stop - rs.start, cs.stop - cs.start) * res > small:
                return False
    return True


def plan(problem: PlanProblem, *, cancel=None, progress: Callable[[Progress], object] | None = None,
         use_formation: bool | None = None) -> PlanResult:
    """Plan all agents of ``problem`` jointly; see the module doc.

    ``cancel``: None, a ``threading.Event`` or a callable returning True to
    stop (checked between iterations).  ``progress``: called with a
    :class:`planner.solve.Progress` after every iteration.
    ``use_formation`` overrides ``params.use_formation``.
    """
    t0 = time.perf_counter()
    validate(problem)
    p = problem.params
    uf = p.use_formation if use_formation is None else bool(use_formation)
    T, _ = horizon(problem)

    def done(r: PlanResult, tried: list) -> PlanResult:
        return dataclasses.replace(r, solve_time_s=time.perf_counter() - t0, candidates=tuple(tried))

    if p.initialisation != "route" or problem.initial:
        r = _solve(problem, p, T, None, uf, cancel, progress, "warm start" if problem.initial else p.initialisation)
        return done(r, [(r.initialisation, str(r.status), r.solve_time_s)])
    tried = []
    best = None
    # 1. the straight line, when it is free or blocked only by small obstacles: easy problems cost what they
    #    always did
    if _straight_is_local(problem, p.local_obstacle_size):
        r = _solve(problem, p, T, None, uf, cancel, progress, "straight line")
        tried.append((r.initialisation, str(r.status), r.solve_time_s))
        if r.succeeded or r.status in (PlanStatus.CANCELLED, PlanStatus.TIMED_OUT):
            return done(r, tried)
        best = r
    # global routes, tried in order of search cost; the first feasible candidate wins (later routes are
    # costlier homotopy classes)
    from .route import NoRoute, RouteParams, iter_routes, time_route

    rp = RouteParams(n_routes=p.route_candidates, margin=p.route_margin)
    # 2. a formation: the formation centre's route with the leaders' offsets, shrunk where the passage is
    #     narrower (the thesis' shaping through gaps, SPEC §5.2), formation factor held softly
    if len(problem.agents) > 1 and problem.formation and uf:
        init = _formation_centre_init(problem, p, rp)
        if init is not None:
            X0, Tk, n = init
            r = _solve(problem, dataclasses.replace(p, n_support=n), Tk, X0, uf, cancel, progress, "formation route")
            tried.append((r.initialisation, str(r.status), r.solve_time_s))
            if r.succeeded or r.status in (PlanStatus.CANCELLED, PlanStatus.TIMED_OUT):
                return done(r, tried)
            if best is None or r.min_clearance_m > best.min_clearance_m:
                best = r
    # 3. every agent's own route (NO_PATH when one agent has none; searched only now, as a formation plan
    #    that succeeded proves the routes exist)
    gens, last = {}, {}
    for a in problem.agents:
        gens[a.id] = iter_routes(problem.sdf, a.start, a.goal, float(np.max(a.sphere_radii)), rp, agent=a.id)
        try:
            last[a.id] = next(gens[a.id])
        except NoRoute as exc:
            base = best if best is not None else _solve(
                problem, dataclasses.replace(p, max_iterations=1), T, None, uf, cancel, None, "straight line")
            return done(dataclasses.replace(base, status=PlanStatus.NO_PATH, message=str(exc)), tried)
    # 4. each agent's own routes (staggered where they meet)
    for k in range(p.route_candidates):
        if k:
            fresh = False
            for a in problem.agents:
                nxt = next(gens[a.id], None)
                if nxt is not None:
                    last[a.id], fresh = nxt, True
            if not fresh:
                break  # every agent's distinct routes are used up
        picks = [last[a.id] for a in problem.agents]
        L = max(r.length for r in picks)
        delays = np.zeros(len(picks))
        if len(picks) > 1 and p.use_separation:   # who goes first where routes meet (planner.stagger)
            from .stagger import stagger_routes
            delays, durations = stagger_routes([r.points for r in picks], [float(np.max(a.sphere_radii)) for a in
                                                                             problem.agents],
                                               p.nominal_speed, p.separation_epsilon, min_duration=p.min_total_time)
            T_need = float(np.max(delays + durations))
        else:
            T_need = max(L / p.nominal_speed, p.min_total_time)
        Tk = p.total_time if p.total_time is not None else T_need
        if p.total_time is not None and np.any(delays > 0):
            delays, durations = delays * (Tk / T_need), durations * (Tk / T_need)
        n = int(min(max(p.n_support, math.ceil(L / p.route_spacing) + 1 + math.ceil(np.max(delays) * p.nominal_speed /
                                                                                     p.route_spacing)),
                    max(p.max_support, p.n_support)))
        pk = dataclasses.replace(p, n_support=n)
        if np.any(delays > 0):
            from .stagger import states_along
            ts = np.linspace(0.0, Tk, n)
            X0 = np.stack([states_along(r.points, ts, d, u) for r, d, u in zip(picks, delays, durations)])
        else:
            X0 = np.stack([time_route(r.points, n, Tk, a.start_velocity, a.goal_velocity)
                           for r, a in zip(picks, problem.agents)])
        if problem.dim == 3:  # routes are planar: z moves rest-to-rest between the end heights
            s = np.linspace(0.0, 1.0, n)
            sig = 3 * s**2 - 2 * s**3
            dsig = (6 * s - 6 * s**2) / Tk
            X0 = np.stack([np.column_stack([X0[i, :, 0:2], a.start[2] + sig * (a.goal[2] - a.start[2]), X0[i, :, 2:4],
                                            dsig * (a.goal[2] - a.start[2])]) for i, a in enumerate(problem.agents)])
        r = _solve(problem, pk, Tk, X0, uf, cancel, progress, f"route {k + 1}" + (" (staggered)" if np.any(delays > 0) else ""),
                   release_formation=True, staggered=bool(np.any(delays > 0)))
        tried.append((r.initialisation, str(r.status), r.solve_time_s))
        if r.succeeded or r.status in (PlanStatus.CANCELLED, PlanStatus.TIMED_OUT):
            return done(r, tried)
        if best is None or r.min_clearance_m > best.min_clearance_m:
            best = r
    return done(best, tried)


class Planner:
    """Convenience holder of default parameters and callbacks: ``Planner(params).plan(problem)``."""

    def __init__(self, params: PlannerParams | None = None, *, cancel=None, progress=None):
        self.params = params
        self.cancel = cancel
        self.progress = progress

    def plan(self, problem: PlanProblem, **kw) -> PlanResult:
        if self.params is not None:
            problem = dataclasses.replace(problem, params=self.params)
        kw.setdefault("cancel", self.cancel)
        kw.setdefault("progress", self.progress)
        return plan(problem, **kw)


# --------------------------------------------------------------------------- formation comparison
@dataclass(frozen=True, kw_only=True)
class FormationMetrics:
    rms_displacement_error_m: float
    """[m] RMS over dense time samples and formation edges of ‖(p_a − p_b) − δ_ab‖."""
    max_displacement_error_m: float
    """[m] the maximum of the same."""
    min_leader_spacing_m: float
    """[m] smallest centre distance between any two planned agents."""
    min_clearance_m: float
    """[m] smallest body clearance to obstacles."""


@dataclass(frozen=True, kw_only=True)
class FormationComparison:
    with_formation: PlanResult
    without_formation: PlanResult
    metrics_with: FormationMetrics
    metrics_without: FormationMetrics

    def table(self) -> list[list]:
        """Rows [label, rms, max, min spacing, clearance, status] for reports."""
        rows = []
        for label, m, r in (("with formation", self.metrics_with, self.with_formation),
                            ("without formation", self.metrics_without, self.without_formation)):
            rows.append([label, f"{m.rms_displacement_error_m:.3f}", f"{m.max_displacement_error_m:.3f}",
                         f"{m.min_leader_spacing_m:.3f}", f"{m.min_clearance_m:.3f}", str(r.status)])
        return rows


def formation_metrics(problem: PlanProblem, result: PlanResult, samples_per_interval: int = 10) -> FormationMetrics:
    """Formation numbers of SPEC §7.2 for one result (edges taken from ``problem.formation``)."""
    trajs = result.trajectories
    pos = {k: tr.dense_positions(samples_per_interval)[1] for k, tr in trajs.items()}
    def dense_delta(e, n_dense):
        if not e.varying:
            return e.delta
        k = np.linspace(0.0, len(e.delta) - 1, n_dense)
        return np.column_stack([np.interp(k, np.arange(len(e.delta)), e.delta[:, j]) for j in range(e.delta.shape[1])])

    errs = [np.linalg.norm(pos[e.a] - pos[e.b] - dense_delta(e, len(pos[e.a])), axis=1) for e in problem.formation]
    allerr = np.concatenate(errs) if errs else np.zeros(1)
    ids = list(trajs)
    spacing = math.inf
    for i in range(len(ids)):
        for j in range(i + 1, len(ids)):
            spacing = min(spacing, float(np.linalg.norm(pos[ids[i]] - pos[ids[j]], axis=1).min()))
    return FormationMetrics(rms_displacement_error_m=float(np.sqrt(np.mean(allerr**2))),
                            max_displacement_error_m=float(allerr.max()), min_leader_spacing_m=spacing,
                            min_clearance_m=result.min_clearance_m)


def compare_formation(problem: PlanProblem, **plan_kw) -> FormationComparison:
    """Plan ``problem`` with and without its formation factors (everything else identical)."""
    if not problem.formation:
        raise InvalidProblemError("compare_formation needs a problem with formation edges")
    rw = plan(problem, use_formation=True, **plan_kw)
    ro = plan(problem, use_formation=False, **plan_kw)
    return FormationComparison(with_formation=rw, without_formation=ro,
                               metrics_with=formation_metrics(problem, rw), metrics_without=formation_metrics(problem, ro))
