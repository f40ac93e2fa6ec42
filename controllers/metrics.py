"""Run metrics computed from recorded arrays.

* **convergence time**: the first recorded time from which the team's
  formation error (max over agents of ``|p_i - target_i|``) stays below a
  tolerance until the end of the run (None when it never settles);
* **RMS error after convergence**: ``sqrt(mean_t mean_i |p_i - target_i|²)``
  over ``t ≥`` the convergence time (or any given start time);
* **peak |roll|, |pitch|** of the quadrotors, flagged when above the linear
  model's validity limit (10°);
* saturated 2WMR commands (steps where the plant clipped v or ω), collision
  events, minimum obstacle clearance and agent–agent separation, path length
  per agent.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = ["Metrics", "convergence_time", "rms_after", "team_error", "path_lengths"]


def team_error(formation_errors: np.ndarray) -> np.ndarray:
    """(T,) max over agents of the formation error norm, from (T, n, 2)."""
    return np.sqrt((formation_errors ** 2).sum(axis=-1)).max(axis=-1)


def convergence_time(times: np.ndarray, err: np.ndarray, tol: float) -> float | None:
    """First time from which ``err`` stays below ``tol`` to the end; None if the last sample is not below."""
    times = np.asarray(times)
    err = np.asarray(err)
    if len(err) == 0 or not err[-1] < tol:
        return None
    above = np.flatnonzero(~(err < tol))
    return float(times[0] if len(above) == 0 else times[above[-1] + 1])


def rms_after(times: np.ndarray, formation_errors: np.ndarray, t0: float | None) -> float | None:
    """RMS of the per-agent error norms over ``t ≥ t0`` (None when t0 is None or no samples)."""
    if t0 is None:
        return None
    sel = np.asarray(times) >= t0
    if not sel.any():
        return None
    e2 = (formation_errors[sel] ** 2).sum(axis=-1)
    return float(np.sqrt(e2.mean()))


def path_lengths(positions: np.ndarray) -> np.ndarray:
    """(n,) travelled horizontal distance per agent from (T, n, 2)."""
    if len(positions) < 2:
        return np.zeros(positions.shape[1])
    d = np.diff(positions, axis=0)
    return np.sqrt((d ** 2).sum(axis=-1)).sum(axis=0)


def _f(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else float(x)


@dataclass(frozen=True, kw_only=True)
class Metrics:
    """Summary numbers of one run (JSON-friendly: None for 'not applicable / never')."""

    converged: bool
    """Team formation error below the tolerance at the end and from convergence_time_s on."""
    convergence_tolerance_m: float
    """[m] tolerance used for convergence."""
    convergence_time_s: float | None
    """[s] first time from which the team error stays below the tolerance."""
    rms_error_m: float | None
    """[m] RMS formation error after convergence."""
    final_error_m: float
    """[m] team formation error at the end."""
    max_error_m: float
    """[m] largest team formation error over the run."""
    peak_roll_deg: float | None
    """[deg] peak |roll| over the quadrotors (None without quadrotors)."""
    peak_pitch_deg: float | None
    """[deg] peak |pitch| over the quadrotors."""
    peak_tilt_deg: float | None
    """[deg] max(peak roll, peak pitch)."""
    tilt_exceeded: bool
    """Peak tilt above the linear model's validity limit."""
    saturated_commands: int
    """Number of (step, agent) 2WMR commands the plant had to clip."""
    collisions: int
    """Collision events (agent–obstacle and agent–agent onsets)."""
    min_clearance_m: float | None
    """[m] smallest obstacle distance minus body radius (None without obstacles)."""
    min_separation_m: float | None
    """[m] smallest gap between bodies of agents that can collide (None with < 2 such agents)."""
    path_length_m: dict = field(default_factory=dict)
    """[m] id -> travelled horizontal distance."""

    def to_dict(self) -> dict:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, float):
                d[k] = _f(v)
        d["path_length_m"] = {k: round(float(v), 6) for k, v in self.path_length_m.items()}
        return d
