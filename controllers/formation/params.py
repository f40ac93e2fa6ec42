"""Parameters of the time-varying formation logic (the scenario's ``formation`` section).

One frozen dataclass, :class:`FormationParams`, is shared by the gap shaper
(SPEC §5.2), the continuously variable formation (SPEC §6), the centre
estimator (SPEC §5.3) and the topology builder (SPEC §5.1).
:meth:`FormationParams.from_section` builds it from a scenario's
``parameters.formation`` mapping and rejects unknown names.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

from maps.params import params_from_mapping

from ..errors import ControllerValueError

__all__ = ["FormationParams"]


@dataclass(frozen=True, kw_only=True)
class FormationParams:
    """Knobs of formation shaping, variable formation, centre estimation and topology."""

    clearance: float = 0.3
    """[m] free space required across a passage beyond the agents' bodies (split over both sides); 0.1–0.5.
    Larger keeps agents farther from gap edges but makes more gaps impassable."""
    p: float = 0.33
    """[1] shaping exponent of (5.2): non-leader (along-track) spacing scales by s_f**p; 0 < p <= 1.
    Smaller keeps followers farther behind the leaders (less stutter); 1 scales uniformly."""
    body_radius: float = 0.105
    """[m] agent body radius used for widths and separations (TurtleBot3 burger 0.105); use the largest in a team."""
    agent_separation: float | None = None
    """[m] smallest centre distance two agents may have in a shaped formation; None = 2·body_radius
    (bodies touching), which gives SPEC's 'narrower than two robots plus clearance is impassable'."""
    lookahead: float = 2.5
    """[m] how far ahead of the leaders an obstruction is looked for; 1–3.5 (LDS-01 range 3.5).
    Longer gives more time to shrink; beyond the LiDAR range it sees nothing."""
    band_depth: float = 0.3
    """[m] depth of the band of points behind the obstruction's front line taken as the obstruction (covers
    the gap's side faces); 0.2–0.6. Larger also catches obstacles just behind a gap (they narrow W)."""
    lateral_window: float = 2.5
    """[m] half-width of the lateral window in which gaps and wall ends are searched; 1–3.
    Larger sees farther wall ends but sparse far returns can look like false gaps."""
    corridor_margin: float = 0.1
    """[m] added to each side of the formation's swept corridor when testing for an obstruction; 0–0.5."""
    isolated_max_width: float = 0.8
    """[m] a cluster narrower than this with room for the whole formation on both sides is an isolated
    obstacle (left to the APF), not the side of a gap; 0.3–1.5."""
    pass_margin: float = 0.1
    """[m] how far beyond the obstruction's back (plus a body radius) every leader must be before the
    formation expands again; 0–0.5. Larger keeps followers narrow longer."""
    expand_after_all: bool = False
    """Expand only once every team member (``team_positions``) is past the obstruction.  SPEC §5.2 / the
    thesis expand once the *leaders* have passed (False), so followers may brush the gap edges and rely on
    the APF; True is safer for wide formations."""
    scale_rate: float = 0.25
    """[1/s] largest change per second of the leader-edge scale s_f (both ways); inf = instantaneous.
    0.1–1: smaller avoids jerking followers, too small may not finish shrinking before the gap."""
    zeta_rate: float = 0.2
    """[1/s] largest change per second of ζ (progress through the formation set); inf = instantaneous."""
    height_max: float = 1.0
    """[m] quadrotor commanded height in the widest formation (ζ_total = 1); SPEC §6: 1.0 m."""
    height_min: float = 0.5
    """[m] quadrotor commanded height in the narrowest formation (ζ_total = 0); <= height_max."""
    delay_max: float = 0.5
    """[s] bound of the random communication delay T_ij of the centre estimator; >= 0."""
    share_weights: bool = True
    """Weight neighbours by shared offsets ((5.8)–(5.9)) in the centre estimator; False = uniform."""
    n_neighbours: int = 2
    """[1] neighbours each follower receives from in the auto topology (nearest already-connected agents); >= 1."""
    rotate_with_reference: bool = False
    """Rotate the desired offsets with the reference heading (used by the simulator for circular references)."""
    team_exclusion: float = 0.03
    """[m] LiDAR points within body_radius + this of a team member are dropped before gap detection
    (its own returns); small, as wall points next to a member are dropped too."""

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("share_weights", "rotate_with_reference", "expand_after_all"):
                if not isinstance(v, bool):
                    raise ControllerValueError(f"FormationParams.{f.name} must be true or false, got {v!r}")
                continue
            if f.name == "agent_separation" and v is None:
                continue
            if f.name == "n_neighbours":
                if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v) or v < 1:
                    raise ControllerValueError(f"FormationParams.n_neighbours must be an integer >= 1, got {v!r}")
                object.__setattr__(self, f.name, int(v))
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
                raise ControllerValueError(f"FormationParams.{f.name} must be a number, got {v!r}")
            v = float(v)
            object.__setattr__(self, f.name, v)
            if f.name in ("scale_rate", "zeta_rate"):
                if not v > 0:
                    raise ControllerValueError(f"FormationParams.{f.name} must be > 0 (use inf for no rate limit), got {v}")
                continue
            if not math.isfinite(v):
                raise ControllerValueError(f"FormationParams.{f.name} must be finite, got {v}")
            if f.name == "p" and not 0 < v <= 1:
                raise ControllerValueError(f"FormationParams.p must be in (0, 1] (SPEC §5.2: p <= 1), got {v}")
            if f.name in ("body_radius", "lookahead", "band_depth", "lateral_window", "isolated_max_width",
                          "agent_separation") and v <= 0:
                raise ControllerValueError(f"FormationParams.{f.name} must be > 0 m, got {v}")
            if v < 0:
                raise ControllerValueError(f"FormationParams.{f.name} must be >= 0, got {v}")
        if self.height_min > self.height_max:
            raise ControllerValueError(
                f"FormationParams.height_min ({self.height_min} m) must not exceed height_max ({self.height_max} m)")

    @property
    def separation(self) -> float:
        """[m] effective minimum centre distance between agents (agent_separation or 2·body_radius)."""
        return 2.0 * self.body_radius if self.agent_separation is None else self.agent_separation

    @property
    def min_gap(self) -> float:
        """[m] narrowest free interval that counts as a gap: one robot plus clearance."""
        return 2.0 * self.body_radius + self.clearance

    @classmethod
    def from_section(cls, section, *, where: str = "", **overrides) -> "FormationParams":
        """Build from a scenario ``parameters.formation`` mapping, then ``overrides``; unknown names are an
        error (:func:`maps.params.params_from_mapping`; ``where`` names the section in errors)."""
        d = dict(section or {})
        d.update(overrides)
        return params_from_mapping(cls, d, where=where, error=ControllerValueError, noun="formation parameter")
