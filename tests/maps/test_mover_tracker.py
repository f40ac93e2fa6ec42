"""maps.mover_tracker: clusters of LiDAR returns, Kalman tracks, which tracks are movers, their predictions;
maps.moving.PredictedDisc and predicted_distance."""
from __future__ import annotations

import math

import numpy as np
import pytest

from maps.errors import MapValueError
from maps.mover_tracker import MoverTracker, TrackerParams
from maps.moving import PredictedDisc, predicted_distance, with_discs


def _face(centre, radius, sensor, n=9):
    """``n`` returns on the half of a disc's rim that faces ``sensor`` (what a LiDAR sees)."""
    c, s = np.asarray(centre, float), np.asarray(sensor, float)
    toward = math.atan2(*(s - c)[::-1])
    a = toward + np.linspace(-0.45 * math.pi, 0.45 * math.pi, n)
    return c + radius * np.column_stack([np.cos(a), np.sin(a)])


def _walk(tracker, *, v=(0.0, 0.25), start=(5.8, 0.5), sensor=(3.0, 2.0), steps=15, dt=0.2, radius=0.25,
          freed=None):
    for i in range(steps):
        t = i * dt
        c = np.asarray(start) + np.asarray(v) * t
        H = _face(c, radius, sensor)
        tracker.update(t, H, np.broadcast_to(sensor, H.shape))
    return t


def test_predicted_disc_distance_and_window():
    """Centre c0 + v (t - t0), radius r + growth (t - t0), nothing outside [t0, t_end]; the gradient points away
    from the disc (unit).  Exact arithmetic: 1e-12."""
    d = PredictedDisc(centre=[1.0, 0.0], velocity=[0.0, 1.0], radius=0.5, t0=2.0, t_end=4.0, growth=0.1)
    P = np.array([[3.0, 1.0], [3.0, 1.0], [1.0, 5.0]])
    dist, g = predicted_distance(P, [3.0, 1.0, 5.0], [d])
    assert dist[0] == pytest.approx(2.0 - 0.6, abs=1e-12)
    np.testing.assert_allclose(g[0], [1.0, 0.0], atol=1e-12)
    assert math.isinf(dist[1]) and math.isinf(dist[2])  # before t0, after t_end
    s = d.shifted(2.0)
    assert (s.t0, s.t_end) == (0.0, 2.0)
    dd, gg = with_discs(np.array([1.0, 1.0, 0.3]), np.zeros((3, 2)), P, [3.0, 1.0, 5.0], [d])
    np.testing.assert_allclose(dd, [1.0, 1.0, 0.3])  # the field's 1.0 < 1.4: the field wins
    for bad in (dict(radius=0.0), dict(t_end=1.0), dict(growth=-1.0), dict(centre=[np.nan, 0.0])):
        kw = dict(centre=[0, 0], velocity=[0, 0], radius=0.3, t0=2.0, t_end=3.0) | bad
        with pytest.raises(MapValueError):
            PredictedDisc(**kw)


def test_a_walking_disc_becomes_a_mover_with_its_velocity():
    """A 0.25 m disc walking at 0.25 m/s, seen from one side at 5 Hz: after ~2.5 s one mover whose filtered
    velocity is within 0.05 m/s of the truth and whose centre is within 0.1 m (the face's centroid, pushed back by
    2r/π: a few cm of bias), predicted ahead at constant velocity."""
    tr = MoverTracker()
    t = _walk(tr, freed=None)
    movers = tr.movers()
    assert len(movers) == 1
    m = movers[0]
    np.testing.assert_allclose(m.x[2:], [0.0, 0.25], atol=0.05)
    truth = np.array([5.8, 0.5]) + np.array([0.0, 0.25]) * t
    assert np.hypot(*(m.x[:2] - truth)) < 0.1
    (p,) = tr.predictions(t)
    assert p.t0 == t and p.t_end == pytest.approx(t + tr.params.horizon_s)
    c, r = p.at([t + 4.0])
    assert np.hypot(*(c[0] - (truth + [0.0, 1.0]))) < 0.25  # 4 s ahead: velocity error × 4 s
    assert r[0] == pytest.approx(m.radius + 4.0 * tr.params.growth)
    # the cells it has left must be free again: a map that still holds them makes it no mover (a wall's face)
    assert tr.movers(freed=lambda pts: np.zeros(len(pts), bool)) == []
    assert len(tr.movers(freed=lambda pts: np.ones(len(pts), bool))) == 1


def test_still_objects_wide_clusters_and_jumping_returns_are_no_movers():
    """A disc standing still, a 2 m wall face, and returns that jump about at random are tracked or dropped but
    never movers."""
    still = MoverTracker()
    _walk(still, v=(0.0, 0.0))
    assert still.tracks and still.movers() == []
    wall = MoverTracker()
    for i in range(15):
        H = np.column_stack([np.full(40, 6.0), np.linspace(1.0, 3.0, 40) + 0.05 * i])  # a sliding 2 m face
        wall.update(0.2 * i, H, np.broadcast_to([3.0, 2.0], H.shape))
    assert wall.tracks == []  # wider than max_extent_m: never tracked
    rng = np.random.default_rng(0)
    noise = MoverTracker()
    for i in range(40):
        c = rng.uniform([3.0, 1.0], [5.0, 3.0], size=(8, 2))
        H = (c[:, None, :] + rng.normal(0, 0.05, size=(8, 6, 2))).reshape(-1, 2)
        noise.update(0.2 * i, H, np.broadcast_to([2.0, 2.0], H.shape))
    assert noise.movers() == []


def test_tracker_input_is_checked():
    tr = MoverTracker()
    with pytest.raises(MapValueError, match="origins"):
        tr.update(0.0, np.zeros((3, 2)), np.zeros((2, 2)))
    with pytest.raises(MapValueError, match="finite"):
        tr.update(0.0, np.full((3, 2), np.nan), np.zeros((3, 2)))
    with pytest.raises(MapValueError, match="gate_m"):
        TrackerParams(gate_m=-1.0)
    with pytest.raises(MapValueError, match="min_hits"):
        TrackerParams(min_hits=0)
    tr.update(1.0, np.zeros((0, 2)), np.zeros((0, 2)))
    tr.update(0.4, _face([1, 1], 0.25, [0, 0]), np.zeros((9, 2)))  # later than max_late_s (0.5 s): ignored
    assert tr.t == 1.0 and tr.tracks == []
    tr.update(0.7, _face([1, 1], 0.25, [0, 0]), np.zeros((9, 2)))  # a little late: matched only (no new track)
    assert tr.t == 1.0 and tr.tracks == []


def test_mover_watch_filters_returns_and_triggers_once_per_prediction():
    """MoverWatch: returns on the planner's map are explained (no track); a walking disc's returns become a
    prediction on the plan clock (t_offset); a straight trajectory it will cross within trigger_s triggers, the
    same predictions once planned do not (tol_m), nor a crossing beyond trigger_s."""
    from maps import Rectangle, World
    from maps.live_map import LiveMap
    from maps.mover_tracker import MoverWatch
    from planner.trajectory import Trajectory

    world = World(bounds=(0, 0, 10, 6), primitives=(Rectangle(center=[8.0, 1.0], size=[0.6, 0.6]),))
    live = LiveMap.from_world(world, 0.05)
    w = MoverWatch(live, world.sdf(0.05), persist_s=3.0, trigger_s=5.0)
    wall = _face([8.0, 1.0], 0.3, [6.0, 1.0])  # on the map's box
    for i in range(15):
        w.update(0.2 * i, wall, np.broadcast_to([6.0, 1.0], wall.shape))
    assert w.tracker.tracks == [] and w.predicted == ()
    w = MoverWatch(live, world.sdf(0.05), persist_s=3.0, trigger_s=5.0)
    w.freed = lambda pts: np.ones(len(pts), bool)  # the live map here never saw the cells cleared
    for i in range(15):
        t = 0.2 * i
        H = _face(np.array([5.0, 0.5]) + [0.0, 0.25 * t], 0.25, [3.0, 2.0])
        w.update(100.0 + t, H, np.broadcast_to([3.0, 2.0], H.shape), t_offset=100.0)  # team time = plan + 100
    (p,) = w.predicted
    assert p.t0 == pytest.approx(2.8)
    # the disc reaches y = 2 at t ≈ 6.5 s (plan clock): a leader along y = 2 passing x = 5 then
    ts = np.linspace(0.0, 20.0, 41)
    x = 5.0 + (ts - 6.5) * 0.3
    tr = Trajectory(agent_id="a", times=ts, states=np.column_stack([x, np.full_like(ts, 2.0), np.full_like(ts, 0.3),
                                                                      np.zeros_like(ts)]))
    assert w.near([(tr, 0.1)], 2.8, step=0.1, trigger_m=0.1)
    # where the disc is at t = 9 s: inside the tracker's 8 s horizon, beyond the 5 s trigger window
    c9 = p.at([9.0])[0][0]
    late = Trajectory(agent_id="a", times=ts, states=np.column_stack([c9[0] + (ts - 9.0) * 1.0,
                                                                      np.full_like(ts, c9[1]), np.ones_like(ts),
                                                                      np.zeros_like(ts)]))
    assert not w.near([(late, 0.1)], 2.8, step=0.1, trigger_m=0.1)
    w.trigger_s = 8.0
    assert w.near([(late, 0.1)], 2.8, step=0.1, trigger_m=0.1)
    w.trigger_s = 5.0
    w.planned(w.predicted)
    assert not w.near([(tr, 0.1)], 2.8, step=0.1, trigger_m=0.1)


def test_a_track_is_missed_only_by_a_scan_that_could_see_it():
    """Scans one robot at a time: robot A sees the walking disc; robot B's scans have no return on it.  B 15 m
    away (beyond its 3.5 m range) or with a wall between (its beam towards the disc returns short) does not miss
    it, and the disc is a mover; B 2 m away with a clear view (no return that way) misses it every other step,
    and it never is one (max_miss_fraction).  Without scans every step that does not match is a miss."""
    inc = 2 * math.pi / 360

    def run(b_pose, b_range):
        tr = MoverTracker()
        for i in range(30):
            t = 0.1 * i
            if i % 2 == 0:
                H = _face(np.array([5.8, 0.5]) + [0.0, 0.25 * t], 0.25, [3.0, 2.0])
                tr.update(t, H, np.broadcast_to([3.0, 2.0], H.shape),
                          scans=[((3.0, 2.0, 0.0), np.full(360, np.inf), 0.0, inc, 0.12, 3.5)])
            else:
                scans = None if b_pose is None else [(b_pose, np.full(360, b_range), 0.0, inc, 0.12, 3.5)]
                tr.update(t, np.zeros((0, 2)), np.zeros((0, 2)), scans=scans)
        return tr

    far = run((-10.0, -10.0, 0.0), np.inf)
    assert len(far.movers()) == 1 and far.tracks[0].misses == 0
    walled = run((5.8, 3.5, 0.0), 0.5)  # every beam of B returns at 0.5 m: the disc (≥ 2 m away) is hidden
    assert len(walled.movers()) == 1 and walled.tracks[0].misses == 0
    clear = run((5.8, 3.5, 0.0), np.inf)
    assert clear.movers() == [] and clear.tracks[0].misses >= 10
    assert run(None, None).movers() == []


def test_a_late_scan_counts_as_seen_without_moving_the_track():
    """A scan 0.3 s older than the tracks (a robot whose scans come late) is matched against where the track was
    then: a hit, no correction (its position would be 0.3 s old), no new track."""
    tr = MoverTracker()
    _walk(tr, steps=10)  # t = 0 … 1.8 s
    (t0,) = tr.tracks
    x, hits = t0.x.copy(), t0.hits
    t_late = 1.5
    H = _face(np.array([5.8, 0.5]) + [0.0, 0.25 * t_late], 0.25, [3.0, 2.0])
    tr.update(t_late, H, np.broadcast_to([3.0, 2.0], H.shape))
    assert len(tr.tracks) == 1 and tr.tracks[0].hits == hits + 1
    np.testing.assert_array_equal(tr.tracks[0].x, x)
    assert tr.t == pytest.approx(1.8)


def test_clusters_and_tracks_are_bounded_and_a_new_object_gets_a_track():
    """Clutter: at most max_clusters clusters a step (the largest), at most max_tracks tracks, and a new object
    still gets a track when the cap is full (unconfirmed clutter goes first, oldest first)."""
    rng = np.random.default_rng(2)
    c = rng.uniform(0, 30, size=(300, 2))
    H = (c[:, None, :] + rng.normal(0, 0.03, size=(300, 6, 2))).reshape(-1, 2)
    tr = MoverTracker(TrackerParams(max_clusters=50, max_tracks=20))
    assert len(tr.clusters(H, np.zeros_like(H))) == 50
    tr.update(0.0, H, np.zeros_like(H))
    assert len(tr.tracks) == 20
    new = _face([40.0, 40.0], 0.25, [38.0, 40.0])
    tr.update(0.2, np.vstack([H[:60], new]), np.zeros((60 + len(new), 2)))
    assert any(np.hypot(*(t.x[:2] - [40.0, 40.0])) < 0.3 for t in tr.tracks)


def test_a_disc_seen_from_both_sides_is_not_pushed_off_centre():
    """Returns all round a disc (two robots on opposite sides): the centre is the returns' centroid (within 3 cm),
    not pushed 2r/π away from the sensors' mean; seen from one side it is pushed back onto the centre."""
    c = np.array([5.0, 2.0])
    a, b = _face(c, 0.25, [3.0, 2.0]), _face(c, 0.25, [7.0, 2.0])
    H = np.vstack([a, b])
    O = np.vstack([np.broadcast_to([3.0, 2.0], a.shape), np.broadcast_to([7.0, 2.0], b.shape)])
    (cen, r, _), = MoverTracker(TrackerParams(cluster_m=0.3)).clusters(H, O)
    assert np.hypot(*(cen - c)) < 0.03
    (cen1, _, _), = MoverTracker().clusters(a, np.broadcast_to([3.0, 2.0], a.shape))
    assert np.hypot(*(cen1 - c)) < 0.06 and cen1[0] > a[:, 0].mean()


def _person_walk(exclude: bool, steps: int = 40, end=(6.0, 5.4)):
    """A LiDAR at (4.5, 3) watching a disc (r 0.25 m) walk from (6, 0.6) towards ``end`` at 0.5 m/s (and stay there)
    in an empty room, each scan integrated into a LiveMap (with the watch's exclusion, or not) and fed to a
    MoverWatch: (live, watch, disc)."""
    from maps import World
    from maps.live_map import LiveMap
    from maps.mover_tracker import MoverWatch
    from maps.moving import MovingDisc, discs_at
    from maps.raycast import LidarSpec, RayCaster, scan

    world = World(bounds=(0, 0, 10, 6), primitives=())
    live = LiveMap.from_world(world, 0.05)
    w = MoverWatch(live, world.sdf(0.05), persist_s=3.0)
    person = MovingDisc(radius=0.25, path=np.array([[6.0, 0.6], list(end)]), speed=0.5)
    caster, spec, pose = RayCaster(world), LidarSpec(), np.array([4.5, 3.0, 0.0])
    for i in range(steps):
        t = 0.2 * i
        r = scan(pose, caster, spec, discs_at([person], t))
        ex = w.exclusion(t) if exclude else None
        live.integrate_scan(pose, r, 0.0, spec.angle_increment, spec.range_min, spec.range_max, t, exclude=ex)
        w.scan_step(t, [(pose, r, 0.0, spec.angle_increment, spec.range_min, spec.range_max)])
    return live, w, person


def test_a_confirmed_movers_returns_stay_out_of_the_live_map():
    """MoverWatch.exclusion: no disc before a mover is confirmed; after, the disc where the mover is at the scan's
    time (centre within 0.1 m of the true one: the tracker's estimate; radius ≥ the true one), and with it
    passed to integrate_scan the cells round the person stay free, while without it they are occupied.  The
    mover is still tracked (its returns still reach the tracker) and the cells it left are free either way."""
    live, w, person = _person_walk(True, steps=3)
    assert w.exclusion(0.4) is None  # three scans: no mover yet
    live, w, person = _person_walk(True)
    t = 0.2 * 39
    ex = w.exclusion(t)
    assert ex is not None and len(ex[0]) == 1
    assert np.hypot(*(ex[0][0] - person.position(t))) < 0.1
    assert ex[1][0] >= 0.25
    def near(lv, when):
        return int(lv.occupied()[np.hypot(*(_cells(lv) - person.position(when)[:, None, None])) < 0.4].sum())

    assert near(live, t) == 0
    assert len(w.predicted) == 1
    mapped, w2, _ = _person_walk(False)
    assert near(mapped, t) > 0
    assert len(w2.predicted) == 1
    assert near(live, 1.0) == 0 and near(mapped, 1.0) == 0  # where it walked 7 s ago: cleared by the beams


def _cells(live):
    """(2, H, W) world coordinates of the live map's cell centres."""
    H, W = live.shape
    c, r = np.meshgrid(np.arange(W), np.arange(H))
    return np.stack([live.origin[0] + c * live.resolution, live.origin[1] + r * live.resolution])


def test_a_mover_that_stops_is_mapped_again():
    """A person who walks 2 m and then stands still stops being a mover (its filtered speed falls below
    min_speed): no exclusion any more, and its returns make occupied cells where it stands (after 6 s standing;
    the replan trigger then sees what persists)."""
    live, w, person = _person_walk(True, steps=50, end=(6.0, 2.6))  # arrives at t = 4 s, scans until 9.8 s
    t = 0.2 * 49
    assert w.exclusion(t) is None and w.predicted == ()
    occ = live.occupied()[np.hypot(*(_cells(live) - person.position(t)[:, None, None])) < 0.4]
    assert int(occ.sum()) > 0


def test_a_late_scan_is_excluded_where_the_mover_was_then():
    """exclusion(t) of a scan older than the last update puts the disc where the mover was at t (constant velocity
    back from the prediction, up to max_late_s), not where it is now; later than that, not further back."""
    live, w, person = _person_walk(True)
    (p,) = w.predicted
    t_last = p.t0  # plan clock = scan clock here
    for back in (0.0, 0.2, 0.4):
        c, r = w.exclusion(t_last - back)
        np.testing.assert_allclose(c[0], p.centre - p.velocity * back, atol=1e-12)
        assert np.hypot(*(c[0] - person.position(t_last - back))) < 0.1  # where the person was (tracker estimate)
        assert r[0] == pytest.approx(p.radius + 0.5 * w.tracker.params.cluster_m)
    late = w.tracker.params.max_late_s
    np.testing.assert_allclose(w.exclusion(t_last - 5.0)[0][0], p.centre - p.velocity * late, atol=1e-12)
    c, r = w.exclusion(t_last + 1.0)  # ahead: the prediction, its radius grown
    np.testing.assert_allclose(c[0], p.centre + p.velocity, atol=1e-12)
    assert r[0] == pytest.approx(p.radius + p.growth + 0.5 * w.tracker.params.cluster_m)
