"""Small worlds and problems built in code for the GPMP2 planner tests (not a test module)."""
from __future__ import annotations

import numpy as np

from maps import Circle, Rectangle, World
from planner import PlanAgent, PlannerParams, PlanProblem


def open_world(res: float = 0.1) -> World:
    return World(bounds=(0, 0, 10, 6))


def blob_world() -> World:
    """One disc in the middle of a 10 x 6 m map."""
    return World(bounds=(0, 0, 10, 6), primitives=(Circle(center=[5.0, 3.1], radius=0.6),))


def gap_world(gap: float = 1.2) -> World:
    """A wall at x = 4 with a gap of ``gap`` metres around y = 3, like ch5_gp_case1."""
    h = (6.0 - gap) / 2
    return World(bounds=(0, 0, 10, 6), primitives=(
        Rectangle(center=[4.0, h / 2], size=[0.4, h]),
        Rectangle(center=[4.0, 6.0 - h / 2], size=[0.4, h])))


def two_leaders(sdf, params=None, *, formation=True, spacing=1.0, y=3.0, v_max=None, **kw) -> PlanProblem:
    ag = (PlanAgent(id="L1", start=[1.0, y + spacing / 2], goal=[9.0, y + spacing / 2], v_max=v_max),
          PlanAgent(id="L2", start=[1.0, y - spacing / 2], goal=[9.0, y - spacing / 2], v_max=v_max))
    form = {("L1", "L2"): [0.0, spacing]} if formation else {}
    return PlanProblem(sdf=sdf, agents=ag, formation=form, params=params or PlannerParams(**kw))


def fd_jacobian(f, x, h=1e-6):
    """Central finite-difference Jacobian of a vector function."""
    x = np.asarray(x, dtype=float)
    f0 = np.asarray(f(x)).reshape(-1)
    J = np.zeros((f0.size, x.size))
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = h
        J[:, i] = (np.asarray(f(x + d)).reshape(-1) - np.asarray(f(x - d)).reshape(-1)) / (2 * h)
    return J


def scenario_leaders_problem(name: str, *, v_max=None, **overrides) -> PlanProblem:
    """The two front agents of a bundled ch5_gp scenario as planned leaders (r1, r2: offsets facing +x)."""
    import dataclasses

    from maps.scenario import load_scenario

    sc = load_scenario(name)
    off = sc.formation.offsets
    goal = np.asarray(sc.goals[0], dtype=float)
    spec = {a.id: a for a in sc.agents}
    ag = tuple(PlanAgent(id=i, start=spec[i].start[:2], goal=goal + off[i], radius=spec[i].radius,
                         v_max=spec[i].v_max if v_max else None) for i in ("r1", "r2"))
    params = dataclasses.replace(PlannerParams.from_dict(sc.section("planner")), **overrides)
    return PlanProblem(sdf=sc.world.sdf(sc.resolution), agents=ag, formation={("r1", "r2"): off["r1"] - off["r2"]},
                       params=params)
