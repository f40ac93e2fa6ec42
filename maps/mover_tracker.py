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
from .moving import PredictedDisc, predicted_distance

__all__ = ["TrackerParams", "Track", "MoverTracker", "MoverWatch", "scan_returns"]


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
    """Tracks kept at most (the confirmed ones seen most, then the newest): bounded work under spurious returns."""
    max_clusters: int = 128
    """Clusters taken per scan step at most (those of the most returns): bounded work under clutter."""
    max_late_s: float = 0.5
    """[s] a scan step up to this much older than the tracks is taken as of their time (a robot whose scans come
    a little late); older ones are dropped."""

    def __post_init__(self):
        for name in ("cluster_m", "gate_m", "max_extent_m", "min_radius", "min_speed", "free_after_s", "max_age_s",
                     "max_miss_fraction", "max_innovation_m", "max_late_s",
                     "accel_sigma", "meas_sigma", "horizon_s", "growth"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise MapValueError(f"tracker {name} must be a finite number >= 0, got {v!r}")
        for name in ("min_hits", "max_tracks", "min_returns", "max_clusters"):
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
        order = np.argsort(lab, kind="stable")
        bounds = np.searchsorted(lab[order], np.arange(k + 1))
        out = []
        size = np.diff(bounds)
        Hs = H[order]
        box = (np.maximum.reduceat(Hs, bounds[:-1], axis=0) - np.minimum.reduceat(Hs, bounds[:-1], axis=0)).max(axis=1)
        # enough returns, and not wider than a mover even by the bounding box (a lower bound of the extent below)
        big = np.flatnonzero((size >= p.min_returns) & (box <= p.max_extent_m))
        if len(big) > 2 * p.max_clusters:  # bounded work: the largest (twice the cap: a few more are too wide)
            big = big[np.argsort(size[big], kind="stable")[::-1][:2 * p.max_clusters]]
        for c in big:  # one slice per cluster of enough returns
            idx = order[bounds[c]:bounds[c + 1]]
            pts = H[idx]
            ext = float(np.max(np.ptp(pts, axis=0))) if len(pts) > 1 else 0.0
            ext = max(ext, float(np.max(np.linalg.norm(pts - pts.mean(axis=0), axis=1))) * 2.0)
            if ext > p.max_extent_m:
                continue
            r = max(0.5 * ext, p.min_radius)
            # behind the face, away from the sensors: the mean of the beams' unit directions (≈ 1 long when every
            # sensor looks from one side, ≈ 0 when they look from opposite sides and the returns ring the disc)
            u = pts - O[idx]
            away = (u / np.maximum(np.hypot(u[:, 0], u[:, 1]), 1e-9)[:, None]).mean(axis=0)
            out.append((pts.mean(axis=0) + away * (2.0 * r / math.pi), r, pts))
        if len(out) > p.max_clusters:
            out = sorted(out, key=lambda c: len(c[2]), reverse=True)[:p.max_clusters]
        return out

    # ------------------------------------------------------------------ tracking
    def update(self, t: float, hits, origins, *, scans=None) -> None:
        """One scan step at ``t`` [s]: the returns ``hits`` (K, 2) no map explains, seen from ``origins`` (K, 2).

        ``scans``: the step's scans as ``(pose (x, y, yaw), ranges, angle_min, angle_increment, range_min,
        range_max)``; a
        track no cluster matched is a miss only if one of them could have seen it (in range, and the beam towards
        it reached it: not occluded) — scans that come one robot at a time.  None: every track not matched is a
        miss.  A step older than the tracks (up to ``max_late_s``) is matched against the tracks as they were then
        and only counts hits (no correction, no new track, no miss); an older one is dropped."""
        t = float(t)
        if not math.isfinite(t):
            raise MapValueError(f"t must be finite, got {t!r}")
        p = self.params
        late = self.t is not None and t < self.t
        if late and self.t - t > p.max_late_s:
            return  # too late: the tracks are past it
        cl = self.clusters(hits, origins)
        if not late:
            for tr in self.tracks:
                self._predict(tr, t)
        hit, used = set(), set()
        if cl and self.tracks:
            from scipy.optimize import linear_sum_assignment
            from scipy.spatial.distance import cdist

            X = np.array([tr.x[:2] - tr.x[2:] * (tr.t - t) if late else tr.x[:2] for tr in self.tracks])
            C = cdist(X, np.array([c[0] for c in cl]))
            rows, cols = linear_sum_assignment(np.where(C <= p.gate_m, C, 1e6))
            for i, j in zip(rows, cols):
                if C[i, j] > p.gate_m:
                    continue
                if late:
                    self.tracks[i].hits += 1
                else:
                    self._correct(self.tracks[i], *cl[j], t)
                used.add(j)
                hit.add(i)
        if late:
            return
        for i, tr in enumerate(self.tracks):
            if i not in hit and (scans is None or any(_could_see(s, tr) for s in scans)):
                tr.misses += 1
        for j, (cen, r, pts) in enumerate(cl):
            if j in used:
                continue
            P = np.diag([p.meas_sigma ** 2, p.meas_sigma ** 2, 1.0, 1.0])
            self.tracks.append(Track(id=self._next_id, x=np.array([cen[0], cen[1], 0.0, 0.0]), P=P, t=t, radius=r,
                                     seen=[(t, pts)]))
            self._next_id += 1
        self.tracks = [tr for tr in self.tracks if t - tr.seen[-1][0] <= p.max_age_s]
        if len(self.tracks) > p.max_tracks:  # confirmed first (the most seen), then the newest: clutter goes first
            self.tracks.sort(key=lambda tr: (tr.hits >= p.min_hits, tr.hits if tr.hits >= p.min_hits else tr.id),
                             reverse=True)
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
            if not tr.innovations or math.sqrt(float(np.mean(np.square(tr.innovations)))) > p.max_innovation_m:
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


def _could_see(scan, tr: Track) -> bool:
    """Whether ``scan`` = (pose, ranges, angle_min, angle_increment, range_min, range_max) could have seen the
    track: in range, and the beam towards its centre returned no nearer than its near side (not occluded)."""
    pose, ranges, a0, inc, _, rmax = scan
    x, y, yaw = (float(v) for v in pose)
    dx, dy = float(tr.x[0]) - x, float(tr.x[1]) - y
    d = math.hypot(dx, dy)
    r = np.asarray(ranges, dtype=float).reshape(-1)
    if d > rmax or not len(r) or inc == 0:
        return False
    k = int(round(((math.atan2(dy, dx) - yaw - a0) % (2 * math.pi)) / inc))
    if k >= len(r):
        k -= int(round(2 * math.pi / abs(inc)))  # a full turn's beams: the index wraps
        if not 0 <= k < len(r):
            return False  # outside the scan's field of view
    rk = r[k]
    return not (np.isfinite(rk) and rk < d - tr.radius)


def scan_returns(pose, ranges, angle_min: float, angle_increment: float, range_min: float, range_max: float):
    """``(returns (k, 2), origins (k, 2))``: the world points of a planar scan's valid returns (``range_min <
    r < range_max``, finite; beam k at ``yaw + angle_min + k·angle_increment``) and the sensor position of each."""
    x, y, yaw = (float(v) for v in pose)
    r = np.asarray(ranges, dtype=float).reshape(-1)
    ok = np.isfinite(r) & (r > range_min) & (r < range_max)
    a = yaw + angle_min + np.flatnonzero(ok) * angle_increment
    H = np.column_stack([x + r[ok] * np.cos(a), y + r[ok] * np.sin(a)])
    return H, np.broadcast_to(np.array([x, y]), H.shape)


class MoverWatch:
    """A team's movers as its replanner sees them: the tracker fed with the returns the planner's map and the live
    map's persistent cells do not explain, the predictions on the plan's clock, and the trigger.

    ``live``: the team's :class:`maps.live_map.LiveMap`; ``map_sdf``: the planner's map (what it explains);
    ``persist_s`` [s]: what the live map holds that long is an obstacle of the map, not a mover; ``static_m`` [m]:
    returns within this of either are explained; ``trigger_s`` [s] / ``tol_m`` [m]: see :meth:`near`.
    """

    def __init__(self, live, map_sdf, params: TrackerParams = TrackerParams(), *, persist_s: float,
                 static_m: float = 0.1, trigger_s: float = 5.0, tol_m: float = 0.05):
        self.live, self.map_sdf = live, map_sdf
        self.tracker = MoverTracker(params)
        self.persist_s, self.static_m = float(persist_s), float(static_m)
        self.trigger_s, self.tol_m = float(trigger_s), float(tol_m)
        self.predicted: tuple = ()
        """The movers' predictions after the last :meth:`update` (:class:`maps.moving.PredictedDisc`, plan clock)."""
        self.planned_with: tuple = ()
        """The predictions the last replan was given (:meth:`planned`)."""
        self._t_offset = 0.0  # the last update's plan clock offset (:meth:`exclusion`)

    def update(self, t: float, returns, origins, *, t_offset: float = 0.0, scans=None) -> tuple:
        """One scan step at ``t`` [s] (the scans' clock; plan time = ``t - t_offset``): the step's returns (k, 2)
        and their sensor positions (k, 2); ``scans``: the step's scans (:meth:`MoverTracker.update`).  Returns
        :attr:`predicted`."""
        try:
            H = np.asarray(returns, dtype=float).reshape(-1, 2)
            O = np.asarray(origins, dtype=float).reshape(-1, 2)
        except (TypeError, ValueError):
            raise MapValueError("returns and origins must be (k, 2) arrays of metres") from None
        if len(H) != len(O) or not (np.all(np.isfinite(H)) and np.all(np.isfinite(O))):
            raise MapValueError(f"returns and origins must be finite and as many, got {len(H)} and {len(O)}")
        if len(H):
            keep = ((np.asarray(self.map_sdf.distance(H)) > self.static_m)
                    & (self.live.distance_to_persistent(H, self.persist_s) > self.static_m))
            H, O = H[keep], O[keep]
        self.tracker.update(t, H, O, scans=scans)
        self.predicted = self.tracker.predictions(freed=self.freed, t_offset=t_offset)
        self._t_offset = float(t_offset)
        return self.predicted

    def exclusion(self, t: float) -> tuple | None:
        """``(centres (M, 2), radii (M,))`` [m] of the movers of the last :meth:`update` where they are at ``t`` [s]
        (the scans' clock), each disc grown by half ``cluster_m`` (the returns lie on its face, about its radius
        from the estimated centre); None without movers.  For :meth:`maps.live_map.LiveMap.integrate_scan`
        ``exclude=``: a confirmed mover's returns stay out of the live map's occupancy.  The planner avoids the
        mover's predictions in space and time; the cells it stands on now, in the planning field as well, would
        put a leader passing beside it "in collision" with the map (the replan refuses that start) and make its
        wake an obstacle until the beams clear it.  A mover that stops is no mover any more: its returns go into
        the map again (and stay there as what persists).  A scan older than the last update (a robot whose scans come
        late) gets the disc where the mover was then, up to ``max_late_s`` back."""
        if not self.predicted:
            return None
        p = self.tracker.params
        cen, rad = [], []
        for m in self.predicted:
            # a scan up to max_late_s older than the tracks (a robot whose scans come late): where the mover was then
            s = min(max(float(t) - self._t_offset, m.t0 - p.max_late_s), m.t_end) - m.t0
            cen.append(m.centre + m.velocity * s)
            rad.append(m.radius + m.growth * max(s, 0.0) + 0.5 * p.cluster_m)
        return np.array(cen), np.array(rad)

    def scan_step(self, t: float, scans, *, t_offset: float = 0.0) -> tuple:
        """:meth:`update` with the returns of ``scans`` — ``(pose (x, y, yaw), ranges, angle_min, angle_increment,
        range_min, range_max)`` each, LaserScan conventions (:func:`scan_returns`) — taken at ``t``."""
        scans = list(scans)
        got = [scan_returns(*s) for s in scans]
        return self.update(t, np.concatenate([h for h, _ in got]).reshape(-1, 2),
                           np.concatenate([o for _, o in got]).reshape(-1, 2), t_offset=t_offset, scans=scans)

    def freed(self, points) -> np.ndarray:
        """(k,) the live map has seen the cells round ``points`` (k, 2) — each point's cell and its 8 neighbours —
        free since (beams passed through them: log-odds below 0; a static obstacle's cells, where the beams stop,
        never are — and a return on a face may fall in the free cell next to it)."""
        P = np.asarray(points, dtype=float).reshape(-1, 2)
        L = self.live.log_odds
        H, W = L.shape
        c = np.rint((P[:, 0] - self.live.origin[0]) / self.live.resolution).astype(int)
        r = np.rint((P[:, 1] - self.live.origin[1]) / self.live.resolution).astype(int)
        d = np.arange(-1, 2)
        rr = np.clip(r[:, None, None] + d[None, :, None], 0, H - 1)
        cc = np.clip(c[:, None, None] + d[None, None, :], 0, W - 1)
        return np.all(L[rr, cc] < 0.0, axis=(1, 2))

    def near(self, tracks, t_from: float, *, step: float, trigger_m: float) -> bool:
        """A predicted mover comes within ``trigger_m`` (beyond both radii) of one of ``tracks`` — ``(trajectory,
        body radius)`` pairs on the plan's clock, sampled every ``step`` s from ``t_from`` — at the same time,
        within the next ``trigger_s`` (shorter than the tracker's horizon, which a replan avoids the mover over:
        the window slides on with every scan, and the one the plan was made for covers it a few seconds more), and
        closer by ``tol_m`` than the predictions the plan was made with (a replanned trajectory keeps only about
        the hinge's reach from a prediction, so an estimate that moves by centimetres would ask at every scan)."""
        if not self.predicted:
            return False
        t1 = min(max(m.t_end for m in self.predicted), t_from + self.trigger_s)
        for tr, radius in tracks:
            ts = np.arange(max(t_from, float(tr.times[0])), min(t1, float(tr.times[-1])), step)
            if not len(ts):
                continue
            P = np.asarray(tr.sample(ts)[0], dtype=float).reshape(len(ts), -1)[:, :2]
            d = predicted_distance(P, ts, self.predicted)[0] - radius
            near = d < trigger_m
            if near.any() and np.any(d[near] < predicted_distance(P[near], ts[near], self.planned_with)[0]
                                     - radius - self.tol_m):
                return True
        return False

    def planned(self, predictions) -> None:
        """The predictions a replan that succeeded was given (:meth:`near` compares with them; a replan that failed
        leaves the old ones, so the same conflict asks again)."""
        self.planned_with = tuple(predictions)
