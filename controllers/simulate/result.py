"""The outcome of a run: :class:`SimResult` (status, recordings, metrics) and its JSON document
(``tvf.simresult/1``)."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from maps.outcome import Outcome, SimStatus

from ..errors import ControllerValueError
from ..metrics import Metrics

__all__ = ["SimResult", "STATUSES"]

STATUSES = tuple(s.value for s in SimStatus)
"""The end states as strings: goal, timeout, collision, stuck, impassable."""


@dataclass(frozen=True, kw_only=True)
class SimResult(Outcome):
    """Outcome and recording of one run.  Arrays are (T, ...) over the recorded samples."""

    status: SimStatus
    """:class:`~maps.outcome.SimStatus` (equal to its string: ``goal`` | ``timeout`` | ``collision`` | ``stuck`` |
    ``impassable``); a string is converted."""
    message: str
    """Human-readable reason."""
    t_end: float
    """[s] simulated time at the end."""
    steps: int
    """Control steps taken."""
    wall_time_s: float
    """[s] wall-clock time of the run."""
    dt: float
    """[s] control step."""
    ids: tuple
    types: tuple
    controller: dict
    """Controller kind and parameters."""
    reference_at_rest: bool
    """The reference had come to rest by t_end (a moving VL that never stops: False)."""
    times: np.ndarray
    """[s] (T,)."""
    positions: np.ndarray
    """[m] (T, n, 2) body position (2WMR centre, quadrotor x-y)."""
    z: np.ndarray
    """[m] (T, n) height (0 for 2WMRs)."""
    headings: np.ndarray
    """[rad] (T, n) 2WMR heading (0 for quadrotors)."""
    velocities: np.ndarray
    """[m/s] (T, n, 2) horizontal velocity."""
    commands: np.ndarray
    """(T, n, 2) applied commands: quadrotor (u_x, u_y), 2WMR (v [m/s], ω [rad/s]) after saturation."""
    local_errors: np.ndarray
    """[m] (T, n, 2) local position errors e_i (SPEC §2) on the formation point."""
    sliding: np.ndarray
    """(T, n, 2) sliding variables: quadrotor (s_x, s_y), 2WMR SMC (s_x, s_y), 2WMR TSMC (s_α, x_e)."""
    tilt: np.ndarray
    """[rad] (T, n, 2) quadrotor (pitch θ_x, roll θ_y); zeros for 2WMRs."""
    formation_errors: np.ndarray
    """[m] (T, n, 2) formation point minus target (reference + offset)."""
    targets: np.ndarray
    """[m] (T, n, 2) each agent's target."""
    saturated: np.ndarray
    """(T, n) bool: the plant clipped this 2WMR command."""
    metrics: Metrics
    events: tuple = ()
    """(t, kind, ids) collision (and ``impassable``) events."""
    offsets: np.ndarray | None = None
    """[m] (T, n, 2) desired offsets δ_i(t) the loop used (constant without a formation hook)."""
    height_commands: np.ndarray | None = None
    """[m] (T, n) commanded heights (quadrotors; 0 for 2WMRs)."""
    formation: dict | None = None
    """The formation hook's report (``hook.report()`` when it has one): leader events, ζ, W, ..."""

    def __post_init__(self):
        try:
            object.__setattr__(self, "status", SimStatus(self.status))
        except ValueError:
            raise ControllerValueError(f"SimResult.status must be one of {', '.join(STATUSES)}, "
                                       f"got {self.status!r}") from None

    @property
    def succeeded(self) -> bool:
        """The one spelling of success (:mod:`maps.outcome`): the same as :attr:`ok`."""
        return self.ok

    @property
    def ok(self) -> bool:
        """Successful: reached the goal, or ran a never-resting reference to the end converged."""
        return self.status is SimStatus.GOAL or (self.status is SimStatus.TIMEOUT and not self.reference_at_rest
                                                 and self.metrics.converged)

    @property
    def quad_mask(self) -> np.ndarray:
        return np.array([t == "crazyflie" for t in self.types])

    def summary(self) -> str:
        m = self.metrics
        ct = f"{m.convergence_time_s:.1f} s" if m.convergence_time_s is not None else "never"
        rms = f"{m.rms_error_m:.3g} m" if m.rms_error_m is not None else "-"
        tilt = f", peak tilt {m.peak_tilt_deg:.2f}°" if m.peak_tilt_deg is not None else ""
        return (f"{self.status} at t = {self.t_end:.2f} s ({self.steps} steps, {self.wall_time_s:.2f} s wall): "
                f"converged {ct}, RMS {rms}, final error {m.final_error_m:.3g} m{tilt}, "
                f"{m.collisions} collision(s), {m.saturated_commands} saturated command(s)")

    def to_dict(self, *, arrays: bool = False, max_samples: int = 2000) -> dict:
        """JSON-friendly dict; with ``arrays`` the recordings are included, decimated to ≤ max_samples."""
        d = {"schema": "tvf.simresult/1", "status": self.status.value, "ok": self.ok, "message": self.message,
             "t_end": self.t_end, "steps": self.steps, "wall_time_s": self.wall_time_s, "dt": self.dt,
             "ids": list(self.ids), "types": list(self.types), "controller": self.controller,
             "reference_at_rest": self.reference_at_rest, "metrics": self.metrics.to_dict(),
             "events": [{"t": t, "kind": k, "ids": list(i)} for t, k, i in self.events]}
        if self.formation is not None:
            d["formation"] = self.formation
        if arrays:
            step = max(1, int(math.ceil(len(self.times) / max(1, max_samples))))
            for name in ("times", "positions", "z", "headings", "velocities", "commands", "local_errors", "sliding",
                         "tilt", "formation_errors", "targets", "offsets", "height_commands"):
                if getattr(self, name) is None:
                    continue
                a = getattr(self, name)[::step]
                d[name] = np.round(a, 6).tolist()
        return d

    def to_json(self, path=None, *, arrays: bool = False, max_samples: int = 2000) -> str:
        """JSON text of :meth:`to_dict`; written to ``path`` when given."""
        s = json.dumps(self.to_dict(arrays=arrays, max_samples=max_samples), indent=1, allow_nan=False)
        if path is not None:
            with open(path, "w") as fh:
                fh.write(s + "\n")
        return s
