"""CasADi/IPOPT kinodynamic refinement (planner.refine): solve time for K = 50 and 100 nodes."""
from __future__ import annotations

import numpy as np

from bench.timing import fmt_time, md_table, median_time
from maps import Circle, World
from planner.refine import RefineParams, refine


def _gp_path(K: int, T: float = 20.0):
    """Smooth-step rest-to-rest path (0, 0) -> (3, 0.5), the shape of a GP leader path."""
    t = np.linspace(0.0, T, K)
    s = t / T
    sm, dsm = 3 * s**2 - 2 * s**3, (6 * s - 6 * s**2) / T
    d = np.array([3.0, 0.5])
    return t, sm[:, None] * d, dsm[:, None] * d


def run() -> str:
    world = World(bounds=(-1.0, -1.5, 4.0, 2.0),
                  primitives=(Circle(center=(1.0, 0.45), radius=0.15), Circle(center=(2.2, 0.1), radius=0.12)))
    sdf = world.sdf(0.05)
    prm = RefineParams.for_robot("mixed", robot_radius=0.105, clearance_margin=0.1, max_step_s=None)
    rows = []
    for K in (50, 100):
        t, P, V = _gp_path(K)
        gp_clear = float(sdf.distance(P).min()) - prm.robot_radius
        for label, kw in (("free space, heading along path", dict(theta0=float(np.arctan2(0.5, 3.0)))),
                          ("free space, heading ⟂ path", dict(theta0=np.pi / 2)),
                          ("2 obstacles + SDF, heading ⟂ path", dict(theta0=np.pi / 2, sdf=sdf))):
            r = refine(t, P, V, params=prm, **kw)
            tm = median_time(lambda: refine(t, P, V, params=prm, **kw), repeat=7, warmup=1)
            clear = f"{r.min_clearance_m:.3f} (GP {gp_clear:.3f})" if "sdf" in kw else "—"
            rows.append([K, label, r.status, r.iterations, fmt_time(tm), f"{r.max_tube_deviation_m:.3f}",
                         clear, f"{r.max_dynamics_error_m:.1e}"])
    return ("## Kinodynamic refinement (CasADi + IPOPT)\n\n"
            "Unicycle refinement of a 20 s rest-to-rest GP-like path (3 m), mixed-team limits 0.22 m/s, "
            "1.8 rad/s, tube 0.3 m, clearance margin 0.1 m, RK4 (2 substeps) multiple shooting; time = "
            "NLP construction + IPOPT solve (`refine()` wall time). Clearance = min over dense exact-arc "
            "samples of SDF − body radius, vs the GP path's own. The smooth-step GP peaks at 0.228 m/s > v_max, "
            "so even the aligned case lags ~1 cm behind it.\n\n"
            + md_table(["K", "case", "status", "IPOPT iters", "time", "max tube dev [m]", "min clearance [m]",
                        "dynamics err [m]"], rows))
