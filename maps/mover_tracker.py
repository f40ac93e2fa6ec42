"""Moving obstacles tracked from the team's LiDAR returns: clusters, constant-velocity Kalman tracks, predictions.

Each scan step the returns that neither the static map nor a persistent observed obstacle explains (the caller
filters them: :meth:`MoverTracker.update` takes what is left) are clustered (returns closer than
``cluster_m`` are one object; :func:`scipy.sparse.csgraph.connected_components` on a k-d tree's pairs).  A
cluster is a disc: LiDAR sees the face towards the sensor, so its radius is half the cluster's extent (at least
``min_radius``) and its centre lies ``2r/π`` behind the returns' centroid, away from the sensors (the centroid
of a half circle's arc).  Clusters wider than ``max_extent_m`` are walls or boxes, never movers.

Clusters are associated with the tracks' predictions by a minimum-cost assignment
(:func:`scipy.optimize.linear_sum_assignment`) inside a ``gate_m`` gate; each track is a Kalman filter on
``[x, y, vx, vy]`` with white-acceleration process noise (σ ``accel_sigma``) and centroid noise ``meas_sigma``.
A track is a **mover** once it has ``min_hits`` updates, was seen in all but ``max_miss_fraction`` of the scan
steps since it appeared, its clusters follow its predictions within ``max_innovation_m``, it moves at least ``min_speed``, has moved on from where it was seen ``free_after_s`` ago by
at least half of what its filtered speed makes (steady motion, not returns jumping about on a face) and the map has freed again the cells it was seen on then that its disc has left since (a wall
the robots drive along also seems to move — its visible face slides — but the cells it was seen on stay
occupied).  :meth:`MoverTracker.predictions` gives each mover
as a :class:`maps.moving.PredictedDisc` over ``horizon_s``, its radius grown by ``growth`` m per second ahead
(the prediction's uncertainty).  Units: metres, seconds.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import MapValueError
from .moving import PredictedDisc

__all__ = ["TrackerParams", "Track", "MoverTracker"]


@dataclass(frozen=True, kw_only=True)
class TrackerParams:
    cluster_m: float = 0.2
    """[m] returns closer than this are one object (a few LiDAR cells; larger merges a person with a wall)."""
    gate_m: float = 0.6
    """[m] a cluster farther than this from a track's prediction starts a track of its own."""
    max_extent_m: float = 1.0
    """[m] clusters wider than this are walls or boxes: not tracked."""
    min_returns: int = 5
    """Returns a cluster needs to be tracked (a person 3.5 m off an LDS-01, 1° apart, gives about 8; the one or two
    returns of a face seen edge-on jump along it and would seem to move, and spurious returns seldom bunch up)."""
    max_innovation_m: float = 0.15
    """[m] a mover's cluster centres lie this close to its predictions (RMS of the last ten): a person the filter
    follows is within centimetres; chance clusters a gate associates jump by tenths of a metre."""
    max_miss_fraction: float = 0.25
    """A mover is seen in all but this share of the scan steps since it was first seen (a person the team watches
    is seen in nearly all; chance clusters of spurious returns come and go)."""
    min_radius: float = 0.15
    """[m] smallest disc a cluster stands for (a few returns on a person's side)."""
    min_hits: int = 5
    """Updates before a track can be a mover (at 5 Hz: one second)."""
    min_speed: float = 0.1
    """[m/s] slower tracks are not movers (a person walks at 0.5–1.5 m/s; a revealed box's centroid drifts)."""
    free_after_s: float = 1.0
    """[s] where a mover was seen this long ago, the map must have freed again (see the module docstring)."""
    max_age_s: float = 1.0
    """[s] a track not seen for this long is dropped."""
    accel_sigma: float = 0.5
    """[m/s²] white-acceleration process noise of the constant-velocity model."""
    meas_sigma: float = 0.05
    """[m] noise of a cluster's centre."""
    horizon_s: float = 8.0
    """[s] how far ahead a mover is predicted (beyond it the planner does not avoid it)."""
    growth: float = 0.05
    """[m/s] the predicted disc's radius grows this much per second ahead (velocity uncertainty)."""
    max_tracks: int = 64
    """Tracks kept at most (the oldest unconfirmed ones go first): bounded work under spurious returns."""

    def __post_init__(self):
        for name in ("cluster_m", "gate_m", "max_extent_m", "min_radius", "min_speed", "free_after_s", "max_age_s",
                     "max_miss_fraction", "max_innovation_m",
                     "accel_sigma", "meas_sigma", "horizon_s", "growth"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise MapValueError(f"tracker {name} must be a finite number >= 0, got {v!r}")
        for name in ("min_hits", "max_tracks", "min_returns"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise MapValueError(f"tracker {name} must be an integer >= 1, got {v!r}")


@dataclass
class Track:
    """One tracked object: Kalman state ``x = [x, y, vx, vy]`` at ``t``, covariance ``P``, disc ``radius``."""

    id: int
    x: np.ndarray
    P: np.ndarray
    t: float
    radius: float
    hits: int = 1
    misses: int = 0
    innovations: list = field(default_factory=list)
    """[m] distances of the last updates' cluster centres from the prediction."""
    seen: list = field(default_factory=list)
    """[(t, returns (k, 2))] of the updates (the last ``free_after_s`` + 1 s): where it was seen."""

    @property
    def speed(self) -> float:
        return float(np.hypot(self.x[2], self.x[3]))


class MoverTracker:
    """Tracks of the objects the team sees move (module docstring)."""

    def __init__(self, params: TrackerParams = TrackerParams()):
        if not isinstance(params, TrackerParams):
            raise MapValueError(f"params must be a TrackerParams, got {type(params).__name__}")
        self.params = params
        self.tracks: list[Track] = []
        self._next_id = 0
        self.t: float | None = None

    # ------------------------------------------------------------------ clusters
    def clusters(self, hits, origins) -> list[tuple[np.ndarray, float, np.ndarray]]:
        """``[(centre (2,), radius, returns (k, 2))]`` of the returns ``hits`` (K, 2) seen from ``origins``
        (K, 2) (each return's sensor position), clusters wider than ``max_extent_m`` left out."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components
        from scipy.spatial import cKDTree

        H = np.asarray(hits, dtype=float).reshape(-1, 2)
        O = np.asarray(origins, dtype=float).reshape(-1, 2)
        if len(H) != len(O):
            raise MapValueError(f"{len(H)} returns but {len(O)} sensor origins")
        if not len(H):
            return []
        if not (np.all(np.isfinite(H)) and np.all(np.isfinite(O))):
            raise MapValueError("returns and sensor origins must be finite")
        p = self.params
        pairs = cKDTree(H).query_pairs(p.cluster_m, output_type="ndarray")
        n = len(H)
        adj = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else \
            coo_matrix((n, n))
        k, lab = connected_components(adj, directed=False)
        out = []
        for c in range(k):
            pts = H[lab == c]
            if len(pts) < p.min_returns:
                continue
            ext = float(np.max(np.ptp(pts, axis=0))) if len(pts) > 1 else 0.0
            ext = max(ext, float(np.max(np.linalg.norm(pts - pts.mean(axis=0), axis=1))) * 2.0)
            if ext > p.max_extent_m:
                continue
            r = max(0.5 * ext, p.min_radius)
            cen = pts.mean(axis=0)
            away = cen - O[lab == c].mean(axis=0)
            na = float(np.hypot(*away))
            if na > 1e-9:
                cen = cen + away / na * (2.0 * r / math.pi)
            out.append((cen, r, pts))
        return out

    # ------------------------------------------------------------------ tracking
    def update(self, t: float, hits, origins) -> None:
        """One scan step at ``t`` [s]: the returns ``hits`` (K, 2) no map explains, seen from ``origins`` (K, 2)."""
        t = float(t)
        if not math.isfinite(t):
            raise MapValueError(f"t must be finite, got {t!r}")
        if self.t is not None and t < self.t:
            return  # a late step: the tracks are already past it
        p = self.params
        cl = self.clusters(hits, origins)
        for tr in self.tracks:
            self._predict(tr, t)
        if cl and self.tracks:
            from scipy.optimize import linear_sum_assignment

            C = np.array([[float(np.hypot(*(c[0] - tr.x[:2]))) for c in cl] for tr in self.tracks])
            big = 1e6
            rows, cols = linear_sum_assignment(np.where(C <= p.gate_m, C, big))
            used, hit = set(), set()
            for i, j in zip(rows, cols):
                if C[i, j] > p.gate_m:
                    continue
                self._correct(self.tracks[i], *cl[j], t)
                used.add(j)
                hit.add(i)
            new = [c for j, c in enumerate(cl) if j not in used]
        else:
            new, hit = cl, set()
        for i, tr in enumerate(self.tracks):
            if i not in hit:
                tr.misses += 1
        for cen, r, pts in new:
            P = np.diag([p.meas_sigma ** 2, p.meas_sigma ** 2, 1.0, 1.0])
            self.tracks.append(Track(id=self._next_id, x=np.array([cen[0], cen[1], 0.0, 0.0]), P=P, t=t, radius=r,
                                     seen=[(t, pts)]))
            self._next_id += 1
        self.tracks = [tr for tr in self.tracks if t - tr.seen[-1][0] <= p.max_age_s]
        if len(self.tracks) > p.max_tracks:  # confirmed first, then the most seen
            self.tracks.sort(key=lambda tr: (tr.hits >= p.min_hits, tr.hits), reverse=True)
            del self.tracks[p.max_tracks:]
        self.t = t

    def _predict(self, tr: Track, t: float) -> None:
        dt = t - tr.t
        if dt <= 0:
            return
        q = self.params.accel_sigma ** 2
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        Q = q * np.array([[dt ** 4 / 4, 0, dt ** 3 / 2, 0], [0, dt ** 4 / 4, 0, dt ** 3 / 2],
                          [dt ** 3 / 2, 0, dt ** 2, 0], [0, dt ** 3 / 2, 0, dt ** 2]])
        tr.x = F @ tr.x
        tr.P = F @ tr.P @ F.T + Q
        tr.t = t

    def _correct(self, tr: Track, cen, r, pts, t: float) -> None:
        Hm = np.zeros((2, 4))
        Hm[0, 0] = Hm[1, 1] = 1.0
        S = Hm @ tr.P @ Hm.T + self.params.meas_sigma ** 2 * np.eye(2)
        K = tr.P @ Hm.T @ np.linalg.inv(S)
        nu = np.asarray(cen) - Hm @ tr.x
        tr.innovations = (tr.innovations + [float(np.hypot(*nu))])[-10:]
        tr.x = tr.x + K @ nu
        tr.P = (np.eye(4) - K @ Hm) @ tr.P
        tr.radius = max(tr.radius, r) if tr.hits < self.params.min_hits else 0.8 * tr.radius + 0.2 * max(r, tr.radius)
        tr.hits += 1
        tr.seen.append((t, pts))
        keep = t - self.params.free_after_s - 1.0
        while len(tr.seen) > 1 and tr.seen[1][0] <= keep:
            tr.seen.pop(0)

    # ------------------------------------------------------------------ movers
    def movers(self, freed=None) -> list[Track]:
        """The tracks that are movers (module docstring).  ``freed(points (k, 2)) -> (k,) bool``: whether the map
        has freed the cells at those points again (None: not asked)."""
        p = self.params
        out = []
        for tr in self.tracks:
            if tr.hits < p.min_hits or tr.speed < p.min_speed or tr.misses > p.max_miss_fraction * (tr.hits + tr.misses):
                continue
            if math.sqrt(float(np.mean(np.square(tr.innovations)))) > p.max_innovation_m:
                continue
            old = [(ts, pts) for ts, pts in tr.seen if ts <= tr.t - p.free_after_s]
            if not old:
                continue
            ts, pts = old[0]  # the oldest kept: up to free_after_s + 1 s ago
            now = tr.seen[-1][1].mean(axis=0)
            if float(np.hypot(*(now - pts.mean(axis=0)))) < 0.5 * tr.speed * (tr.seen[-1][0] - ts):
                continue  # the filter's velocity is not what the returns did
            if freed is not None:  # the cells it has left (those of then outside the disc now) must be free again
                left = pts[np.hypot(*(pts - tr.x[:2]).T) > tr.radius + 0.5 * p.cluster_m]
                if not len(left) or float(np.mean(freed(left))) < 0.5:
                    continue
            out.append(tr)
        return out

    def predictions(self, t: float | None = None, *, freed=None, t_offset: float = 0.0) -> tuple[PredictedDisc, ...]:
        """Each mover as a :class:`maps.moving.PredictedDisc` from ``t`` (default the last update) over
        ``horizon_s``; ``t_offset``: subtracted from the times (a plan clock that starts later)."""
        p = self.params
        t = self.t if t is None else float(t)
        if t is None:
            return ()
        out = []
        for tr in self.movers(freed):
            c = tr.x[:2] + tr.x[2:] * (t - tr.t)
            out.append(PredictedDisc(centre=c, velocity=tr.x[2:], radius=tr.radius, t0=t - t_offset,
                                     t_end=t + p.horizon_s - t_offset, growth=p.growth))
        return tuple(out)
