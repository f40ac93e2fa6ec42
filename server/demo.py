"""``tvf demo``: the whole system end to end on loopback, as separate processes.

1. ``tvf router`` on ``tcp/127.0.0.1:<free port>`` and a planner service (``tvf serve``, GPMP2), started
   together (the planner keeps trying to reach the router).
2. **Plan first.**  The demo's own client session sends the planning request (:func:`server.client.plan`,
   ``publish: false``).  A bundled scenario goes by name; a scenario *file* goes inline, with the cells of a
   map file it names beside it (:func:`server.client.scenario_source`: the service never opens a path of
   this machine).  A failed plan ends the demo at once: exit 1, ``summary.json`` with the status, the
   planner's message and a hint (``tvf plan X --plot plan.png`` shows where), no tracker started.
3. One ``tvf track`` per agent, all with the same team clock (``--epoch`` = a Unix time, ``--time-scale``
   ×8 by default).  When every tracker's liveliness token is visible the demo sends the same request again
   with ``publish: true``: the planner publishes the trajectories and roles on the team keys for the
   trackers that are now listening (their time origin is the publication stamp).  Planning twice costs one
   more solve (0.5–3 s for the bundled scenarios) and keeps the publishing, with whatever the planner puts
   in its messages, where it belongs; ``plan_time_s`` is the first solve, ``dispatch_time_s`` the second.
4. It watches the published states until the team holds the **last goal** (every agent within
   ``goal_tolerance_m`` of its final target for ``hold_s`` of team time, after the last leg has begun), the
   budget runs out, a process dies unexpectedly or a signal arrives; a progress line about once a wall
   second.  Faults (:class:`Fault`, tests and ``--fault``) are injected on the way: a tracker killed
   (SIGKILL), paused (SIGSTOP … SIGCONT: its neighbours see it go stale) or the router restarted.
5. It stops every process by pid (trackers first so that they write their logs: SIGTERM, wait, SIGKILL
   after a timeout, wait — no zombies; a paused process is continued first), reads the trackers' run logs
   (for a tracker that left no log, the states the demo received) and writes into ``DIR``: ``summary.json``,
   ``trajectory.json`` (the ``tvf.trajectory/1`` document that was driven), ``paths.png``
   (:mod:`server.demo_plots`), ``logs/`` (every process's output and each tracker's run log).

Goals (``summary.goals``, one per leg of the plan: docs/trajectory.md ``legs``)
    Leg k's target of agent a is where the plan puts it at ``legs[k].t_end``: its own trajectory there when
    it has one (``agents.<a>``), else the centre of the leg's planned agents (of its layer) minus their slot
    offsets plus its own offset (of the formation-set member the leaders' displacement says, turned with the
    leader pair when the formation rotates with a reference).  For a reference the legs end at reference
    waypoints, the last one at the end of the reference; agents with their own goals (no formation) have one
    leg per own goal.  An **intermediate** team goal (passed without stopping) is reached when the formation
    centre ``mean_i(p_i − δ_i)`` (δ the offsets the trackers command when they publish them, else the static
    slot offsets) first comes within ``pass_tolerance_m`` of
    ``legs[k].goal`` (a reference leg: the plan's centre there, ``centre_target``, since the plan leaves the
    reference where obstacles are in the way) after the previous goal — team goals are the centre's
    (docs/scenarios.md), and the shape
    the trackers hold there may differ from the plan's (gap shaping, a formation set); an agent's own
    intermediate goal when every agent has come within ``pass_tolerance_m`` of its target.  The **last**
    goal is reached at the start of the first stretch of ``hold_s`` team seconds in which every agent stays
    within ``goal_tolerance_m`` of its final target, after the last leg's planned start.  ``reached`` is true
    only then, and only for the whole team (an agent lost in a fault makes it false; ``reached_by_survivors``
    says whether the others made it, matched to the final targets by assignment, since the roles of a lost
    agent are reassigned).  Each entry: ``t_reached_s`` (null when not reached), ``planned_t_s``, the
    targets, ``centre_min_distance_m`` / ``arrivals_s`` / ``final_distance_m``.

Summary metrics (``summary.json``; every number that is defined is a number, also for a short run)
    ``collisions`` agent–obstacle contacts (clearance SDF − radius < 0) plus agent–agent contacts (ground
    robots: centres closer than the sum of the radii; quadrotors with each other when closer than that and
    within 0.3 m in height; a quadrotor never with a ground robot, as in the simulator), counted as onsets
    on a common grid of the control step; ``time_s`` team time from the trajectories' start (t0) to the last
    goal; ``plan_time_s`` planner solve time; ``min_clearance_m`` smallest body clearance along the driven
    paths; ``formation_rms_m`` as ``tvf sim`` computes it (:func:`controllers.formation_loop.formation_metrics`):
    the RMS over members and time of ``|p_i − p̄ − δ_i(t)|`` from the first instant every member is within
    0.15 m of its slot until the last goal, with δ_i(t) the offset each tracker's controller used (its log's
    ``off_x, off_y``) or, where it logged none, the shape the trackers commanded (``tvf.formation_state/1``
    offsets: the supervised Chapter 5–6 scenarios, as the simulator measures against its hook's offsets), else
    the planned shape — the slot offsets following each leg's two planned leaders
    (:func:`controllers.formation_loop.leader_shaped_offsets`, the offsets the simulator's planned-leaders hook
    gives its followers; for a formation set, of the member nearest the leaders' planned displacement);
    ``formation_reference`` says which; ``formation_rms_static_m`` the same against the static offsets;
    ``tracker_lag_s`` how late the trackers' states were on the team clock (CPU starvation shows here);
    ``wall_time_s`` the demo's wall time; ``drive_wall_s`` / ``drive_time_s`` the drive on the wall / team clock.
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["DemoConfig", "DemoResult", "Fault", "ManagedProcess", "run_demo", "analyse_run", "plan_legs",
           "gap_time", "METRIC_KEYS"]

DEFAULT_SCENARIO = "ch5_gp_case1"
ROOT = Path(__file__).resolve().parents[1]
FAULT_KINDS = ("kill_tracker", "pause_tracker", "restart_router")
METRIC_KEYS = ("reached", "goals_reached", "goals_total", "collisions", "time_s", "plan_time_s", "min_clearance_m",
               "formation_rms_m")
FORM_TOLERANCE_M = 0.15
"""[m] forming phase: the formation RMS counts from the first instant every member is this close to its slot
(the value ``tvf sim``'s formation metrics use)."""
Z_SEPARATION_M = 0.3
"""[m] quadrotors closer in height than this can collide with each other (the simulator's default)."""


@dataclass(frozen=True, kw_only=True)
class Fault:
    """A fault injected during the drive."""

    kind: str
    """``kill_tracker`` (SIGKILL: the robot's tracker dies), ``pause_tracker`` (SIGSTOP for ``duration_s``, then
    SIGCONT: its states stop, the neighbours see it go stale) or ``restart_router`` (SIGTERM, ``duration_s``
    down, a new router on the same port; every client session reconnects)."""
    at: float | str = "gap"
    """[s, team time after the trajectories' start] when, or ``"gap"``: the narrowest point of the plan (the
    time at which the planned agents are closest to obstacles all together)."""
    agent: str | None = None
    """The tracker of ``kill_tracker`` / ``pause_tracker``."""
    duration_s: float = 1.0
    """[s, wall] pause length / router downtime; 0.2–3 (beyond the trackers' stale limit their neighbours stop)."""

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind must be one of {', '.join(FAULT_KINDS)}, got {self.kind!r}")
        if self.kind != "restart_router" and not self.agent:
            raise ValueError(f"fault {self.kind} needs an agent")
        if isinstance(self.at, str):
            if self.at != "gap":
                raise ValueError(f"fault time must be a number of seconds or 'gap', got {self.at!r}")
        elif not (math.isfinite(self.at) and self.at >= 0):
            raise ValueError(f"fault time must be >= 0 s, got {self.at!r}")
        if not (0 <= self.duration_s <= 30):
            raise ValueError(f"fault duration must be in [0, 30] s, got {self.duration_s!r}")

    @classmethod
    def parse(cls, text: str) -> "Fault":
        """``KIND[:AGENT][@T|@gap][+DURATION]``, e.g. ``kill_tracker:r3@gap``, ``restart_router@20+1.5``."""
        rest, dur = (text.split("+", 1) + [None])[:2]
        rest, at = (rest.split("@", 1) + ["gap"])[:2]
        kind, agent = (rest.split(":", 1) + [None])[:2]
        try:
            at_v: float | str = at if at == "gap" else float(at)
            return cls(kind=kind, agent=agent or None, at=at_v, duration_s=1.0 if dur is None else float(dur))
        except ValueError as exc:
            raise ValueError(f"bad fault {text!r}: {exc} (expected KIND[:AGENT][@T|@gap][+DURATION])") from None


@dataclass(frozen=True, kw_only=True)
class DemoConfig:
    """Settings of one demo run."""

    out: Path = Path("demo_out")
    """Output folder (created)."""
    scenario: str = DEFAULT_SCENARIO
    """Bundled scenario name, or a scenario file of this machine (sent inline, with its map's cells)."""
    time_scale: float = 8.0
    """[1] simulated seconds per wall second for every tracker; 5–10 keeps the demo well under a minute."""
    rate_hz: float = 40.0
    """[Hz, wall] state publication rate of the trackers."""
    stale_wall_s: float = 0.5
    """[s, wall] neighbour staleness limit (passed to the trackers as team time × time_scale)."""
    planner: str = "gpmp2"
    """``gpmp2`` (the real planner) or ``fake`` (straight lines, for tests)."""
    hold_s: float = 2.0
    """[s, team time] how long every agent must stay within goal_tolerance of its final target."""
    goal_tolerance_m: float | None = None
    """[m] final-goal tolerance; None = the scenario's ``sim.goal_tolerance``, else 0.15 m."""
    pass_tolerance_m: float | None = None
    """[m] tolerance at intermediate goals (passed without stopping); None = 2 × goal_tolerance."""
    budget_s: float | None = None
    """[s, wall] driving budget after the plan; None = (planned duration + 40 s) / time_scale + 10 s."""
    plan_timeout_s: float = 60.0
    """[s] planning time budget (options.timeout_s); the request waits this + 30 s."""
    ros2: bool = False
    """Planner publishes nav_msgs/Path, trackers nav_msgs/Odometry (ROS 2 CDR on <agent>/plan, <agent>/odom)."""
    replan: bool | None = None
    """Planner replans from the trackers' scans (tvf serve --replan, trackers --publish-scans); None = when the
    scenario has obstacles its map lacks (world.unmapped or world.moving: ``Scenario.discovers``)."""
    refine: bool = False
    """Ask for refined (unicycle) leader trajectories (the plan request's ``options.refine``); a replanning planner
    publishes its new generations refined too (docs/replanning.md)."""
    start_timeout_s: float = 60.0
    """[s, wall] bound on starting the processes (ready lines, liveliness tokens)."""
    reassign_grace_s: float = 3.0
    """[s, wall] the trackers' ``--reassign-grace``: how long an agent's liveliness must be gone before its role
    is reassigned (E-CARGO).  A router restart cuts every token for its downtime plus ~1.5 s of reconnection."""
    faults: tuple = ()
    """:class:`Fault` s injected during the drive."""
    plot: bool = True
    """Write paths.png."""
    verbose: bool = True
    """Print progress lines."""

    def __post_init__(self):
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "faults", tuple(self.faults))
        if not 0 < float(self.time_scale) <= 50:
            raise ValueError(f"time_scale must be in (0, 50], got {self.time_scale!r}")
        if self.planner not in ("gpmp2", "fake"):
            raise ValueError(f"planner must be gpmp2 or fake, got {self.planner!r}")
        for k in ("goal_tolerance_m", "pass_tolerance_m", "budget_s"):
            v = getattr(self, k)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be a positive number, got {v!r}")
        if not (self.hold_s >= 0 and self.plan_timeout_s > 0 and self.reassign_grace_s >= 0):
            raise ValueError("hold_s and reassign_grace_s must be >= 0 and plan_timeout_s > 0")
        for f in self.faults:
            if not isinstance(f, Fault):
                raise ValueError(f"faults must be Fault objects, got {f!r}")


@dataclass
class DemoResult:
    summary: dict
    exit_code: int
    files: dict = field(default_factory=dict)


class _Stopped(Exception):
    """The run was interrupted (signal) or failed early; the summary says why."""


# --------------------------------------------------------------------------- processes
def _pdeath_env() -> dict:
    """Children of the demo end themselves (SIGTERM) if the demo dies without stopping them (SIGKILL):
    ``tvf router|serve|track`` read this and set PR_SET_PDEATHSIG (server.commands._common.exit_with_parent)."""
    return {"TVF_EXIT_WITH_PARENT": str(os.getpid())}


class ManagedProcess:
    """A ``python -m server.cli ...`` child: output to a log file (and a line callback), ended by pid."""

    def __init__(self, name: str, args: list[str], log_dir: Path, *, ready: str | None = None, on_line=None,
                 log_mode: str = "w"):
        self.name = name
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   PYTHONUNBUFFERED="1", **_pdeath_env())
        self.log_path = log_dir / f"{name}.log"
        self._log = open(self.log_path, log_mode)
        self.cmd = [sys.executable, "-m", "server.cli", *args]
        self.proc = subprocess.Popen(self.cmd, cwd=str(ROOT), env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1, stdin=subprocess.DEVNULL)
        self.lines: list[str] = []
        self.ready = threading.Event()
        self.paused = False
        self.expected_exit = False
        self._term_sent = False
        self._pattern = ready
        self._on_line = on_line
        self._reader = threading.Thread(target=self._read, name=f"demo-{name}", daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _read(self):
        try:
            for line in self.proc.stdout:
                self.lines.append(line.rstrip("\n"))
                self._log.write(line)
                self._log.flush()
                if self._pattern is not None and self._pattern in line:
                    self.ready.set()
                if self._on_line is not None:
                    self._on_line(self.name, line.rstrip("\n"))
        except (ValueError, OSError):  # closed while reading
            pass

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                pass
        if sig == signal.SIGSTOP:
            self.paused = True
        elif sig == signal.SIGCONT:
            self.paused = False

    def wait_ready(self, timeout_s: float, stop: threading.Event) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not stop.is_set():
            if self.ready.wait(0.05):
                return True
            if not self.alive():
                return self.ready.is_set()
        return self.ready.is_set()

    def terminate(self) -> None:
        """Ask it to end (SIGCONT first when paused, then one SIGTERM: a second one could arrive while the
        interpreter shuts down, when Python's handlers are gone, and kill it with -15); :meth:`stop` waits."""
        if self.paused:
            self.signal(signal.SIGCONT)
        if not self._term_sent:
            self._term_sent = True
            self.signal(signal.SIGTERM)

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM (after SIGCONT when paused), wait up to ``timeout_s``, then SIGKILL and wait (always reaped)."""
        p = self.proc
        if p.poll() is None:
            self.terminate()
            try:
                p.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)
        else:
            p.wait(timeout=1)
        self._reader.join(timeout=5)
        for f in (p.stdout, self._log):
            try:
                f.close()
            except Exception:
                pass
        return p.returncode


# --------------------------------------------------------------------------- plan document helpers
def _hermite(entry: dict, ts) -> tuple[np.ndarray, np.ndarray]:
    """``(P, V)`` (len(ts), 2) of a trajectory entry at relative times ``ts`` (GP mean, docs/trajectory.md);
    before the first / after the last support time the end positions at rest."""
    t = np.asarray(entry["t"], dtype=float)
    ts = np.atleast_1d(np.asarray(ts, dtype=float))
    P = np.zeros((len(ts), 2))
    V = np.zeros((len(ts), 2))
    if len(t) == 1:
        P[:] = (entry["x"][0], entry["y"][0])
        return P, V
    k = np.clip(np.searchsorted(t, ts, side="right") - 1, 0, len(t) - 2)
    dt = t[k + 1] - t[k]
    s = np.clip((ts - t[k]) / dt, 0.0, 1.0)
    s2, s3 = s * s, s * s * s
    h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
    d00, d10, d01, d11 = 6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s
    for j, (pk, vk) in enumerate((("x", "vx"), ("y", "vy"))):
        p, v = np.asarray(entry[pk], dtype=float), np.asarray(entry[vk], dtype=float)
        P[:, j] = h00 * p[k] + h01 * p[k + 1] + dt * (h10 * v[k] + h11 * v[k + 1])
        V[:, j] = (d00 * p[k] + d01 * p[k + 1]) / dt + d10 * v[k] + d11 * v[k + 1]
    out = (ts <= t[0]) | (ts >= t[-1])
    V[out] = 0.0
    return P, V


def _rot(th: float) -> np.ndarray:
    c, s = math.cos(th), math.sin(th)
    return np.array([[c, -s], [s, c]])


def _layer_of(doc: dict, agent: str, ids) -> list:
    for layer in (doc.get("formation") or {}).get("layers") or ():
        if agent in layer:
            return list(layer)
    return list(ids)


def _offsets(sc, doc: dict) -> dict:
    """agent -> [m] slot offset (the document's, else the scenario formation's, else zero)."""
    offs = (doc.get("formation") or {}).get("offsets") or {}
    if not offs and sc.formation is not None:
        offs = {a: list(o) for a, o in sc.formation.offsets.items()}
    return {a: np.asarray(offs.get(a, (0.0, 0.0)), dtype=float) for a in sc.ids}


def _members(sc, doc: dict) -> list:
    """``[(name, {agent: offset})]`` of the plan's formation set (widest first), or [] without one."""
    out = []
    for m in (doc.get("formation") or {}).get("set") or ():
        offs = m.get("offsets") or {}
        if all(a in offs for a in sc.ids if a in _offsets(sc, doc)):
            out.append((m.get("name"), {a: np.asarray(offs.get(a, (0.0, 0.0)), float) for a in sc.ids}))
    return out


def _member_index(members, a: str, b: str, d, rotation: float = 0.0) -> np.ndarray:
    """Per planned leader displacement ``d = p_a − p_b`` ((T, 2)), the member whose displacement δ_a − δ_b
    (turned by ``rotation`` for a formation that rotates with its reference) is nearest: members with the same
    spacing but another orientation (a square and a line across the travel) are told apart."""
    R = _rot(rotation)
    w = np.array([R @ (o[a] - o[b]) for _, o in members])  # (M, 2)
    d = np.asarray(d, float).reshape(-1, 2)
    return np.argmin(np.hypot(d[:, None, 0] - w[None, :, 0], d[:, None, 1] - w[None, :, 1]), axis=1)


def plan_legs(sc, doc: dict) -> list[dict]:
    """One entry per leg of the plan: ``{index, kind, goal, t_start, t_end, planned, targets {agent: [x, y]}}``
    (module docstring); a document without ``legs`` (the fake planner) gives one leg to the trajectories'
    ends / the last team goal + offsets."""
    ids = list(sc.ids)
    agents = doc.get("agents") or {}
    offs0 = _offsets(sc, doc)
    members = _members(sc, doc)
    rotate = bool((doc.get("formation") or {}).get("rotate_with_reference"))
    legs_in = doc.get("legs")
    if not legs_in:
        t_end = max((e["t"][-1] for e in agents.values()), default=0.0)
        goal = doc.get("goal") or (list(map(float, sc.goals[-1])) if sc.goals else None)
        legs_in = [{"index": 0, "kind": "goal" if goal is not None else "agent_goals", "goal": goal, "t_start": 0.0,
                    "t_end": t_end, "planned": list(agents), "waypoints": {}}]
    out = []
    for leg in legs_in:
        te = leg.get("t_end")
        planned = [a for a in (leg.get("planned") or leg.get("leaders") or []) if a in ids]
        wps = leg.get("waypoints") or {}
        entry = {"index": int(leg.get("index", len(out))), "kind": leg.get("kind", "goal"), "goal": leg.get("goal"),
                 "t_start": leg.get("t_start"), "t_end": te, "planned": planned, "targets": None,
                 "rotation_rad": leg.get("rotation_rad")}
        if te is None:
            out.append(entry)
            continue
        pos = {}
        for a in ids:
            if a in agents:
                pos[a] = _hermite(agents[a], [te])[0][0]
            elif a in wps:
                pos[a] = np.asarray(wps[a], dtype=float)
        tg = {}
        offs = offs0
        for a in ids:
            if a in pos:
                tg[a] = pos[a]
                continue
            layer = _layer_of(doc, a, ids)
            lead = [b for b in planned if b in layer and b in pos] or [b for b in layer if b in pos]
            if members and len(lead) >= 2:  # formation set: the member the leaders' spacing says at the leg's end
                rot = float(leg.get("rotation_rad") or 0.0) if rotate else 0.0
                offs = members[int(_member_index(members, lead[0], lead[1], pos[lead[0]] - pos[lead[1]], rot)[0])][1]
            else:
                offs = offs0
            if not lead:
                ag = sc.agent(a)
                g = leg.get("goal")
                tg[a] = (np.asarray(g, float) + offs0[a]) if g is not None else np.asarray(
                    ag.goals[min(entry["index"], len(ag.goals) - 1)] if ag.goals else ag.start[:2], float)
                continue
            R = np.eye(2)
            if rotate and len(lead) >= 2:
                da = offs[lead[0]] - offs[lead[1]]
                pa = pos[lead[0]] - pos[lead[1]]
                R = _rot(math.atan2(pa[1], pa[0]) - math.atan2(da[1], da[0]))
            c = np.mean([pos[b] - R @ offs[b] for b in lead], axis=0)
            tg[a] = c + R @ offs[a]
        entry["targets"] = {a: [float(v[0]), float(v[1])] for a, v in tg.items()}
        # where the plan puts the formation centre at the leg's end: the team goal, or for a reference leg the
        # planned agents' centre (the plan leaves the reference where obstacles are in the way)
        entry["centre_target"] = leg.get("goal")
        lead = [b for b in planned if b in pos]
        if leg.get("goal") is not None and entry["kind"] == "reference" and lead:
            offs = offs0
            R = np.eye(2)
            if len(lead) >= 2:
                if members:
                    rot = float(leg.get("rotation_rad") or 0.0) if rotate else 0.0
                    offs = members[int(_member_index(members, lead[0], lead[1], pos[lead[0]] - pos[lead[1]], rot)[0])][1]
                if rotate:
                    da, pa = offs[lead[0]] - offs[lead[1]], pos[lead[0]] - pos[lead[1]]
                    R = _rot(math.atan2(pa[1], pa[0]) - math.atan2(da[1], da[0]))
            c = np.mean([pos[b] - R @ offs[b] for b in lead], axis=0)
            entry["centre_target"] = [float(c[0]), float(c[1])]
        out.append(entry)
    return out


def gap_time(sc, doc: dict, n: int = 600) -> float | None:
    """[s, relative] the plan's narrowest point: the time at which the planned agents' largest clearance is
    smallest (all of them near obstacles together, as in a gap); None without trajectories."""
    agents = doc.get("agents") or {}
    if not agents:
        return None
    t_end = max(e["t"][-1] for e in agents.values())
    ts = np.linspace(0.0, t_end, n)
    C = []
    for a, e in agents.items():
        P, _ = _hermite(e, ts)
        C.append(sc.world.distance(P) - sc.agent(a).radius)
    worst = np.max(np.array(C), axis=0)
    k = int(np.argmin(worst[1:-1])) + 1 if n > 2 else 0
    return float(ts[k])


# --------------------------------------------------------------------------- run
def _say(cfg: DemoConfig, msg: str):
    if cfg.verbose:
        print(f"demo: {msg}", flush=True)


def _scenario_ref(name_or_path: str) -> tuple[str, bool]:
    """``(reference for the trackers, bundled?)``: a bundled name as it is, a file as an absolute path (the
    trackers run with another working directory)."""
    from maps.scenario import list_scenarios

    if name_or_path in list_scenarios() and not Path(name_or_path).is_file():
        return name_or_path, True
    return str(Path(name_or_path).expanduser().resolve()), False


def run_demo(cfg: DemoConfig, stop: threading.Event | None = None) -> DemoResult:
    """Run the demo (module docstring); returns the summary and the exit code (0: the whole team reached the
    last goal without a collision).  ``stop`` (e.g. set by a signal handler) ends the run early: every
    process is still stopped and the summary written (``interrupted``)."""
    from maps.scenario import load_scenario
    from server import client
    from server.keyexpr import Keys
    from server.schema import RobotState
    from server.transport import TransportConfig, endpoint, free_port, open_session

    stop = stop if stop is not None else threading.Event()
    t_wall0 = time.time()
    out = cfg.out
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    for old in list(logs.glob("*.json")) + [out / "summary.json", out / "trajectory.json", out / "paths.png"]:
        if old.exists():
            old.unlink()
    sc = load_scenario(cfg.scenario)
    track_ref, bundled = _scenario_ref(cfg.scenario)
    source = client.scenario_source(cfg.scenario) if not bundled else {"scenario": cfg.scenario}
    team = sc.name
    ids = list(sc.ids)
    from .compose import demo_goal_tolerance_m

    tol = demo_goal_tolerance_m(sc, cfg.goal_tolerance_m)  # server.compose: one default (0.15 m)
    pass_tol = float(cfg.pass_tolerance_m if cfg.pass_tolerance_m is not None else 2.0 * tol)
    procs: dict[str, ManagedProcess] = {}
    all_procs: list[ManagedProcess] = []
    session = None
    summary: dict = {"scenario": sc.name, "source": "bundled" if bundled else track_ref, "team": team, "agents": ids,
                     "time_scale": cfg.time_scale, "planner": cfg.planner, "plan_status": None, "reached": False,
                     "goals": [], "goals_reached": 0, "goals_total": 0, "collisions": None, "time_s": None,
                     "goal_tolerance_m": tol, "pass_tolerance_m": pass_tol, "hold_s": cfg.hold_s}
    files: dict = {}
    record: dict[str, list] = {a: [] for a in ids}  # (t, x, y, yaw, mode, role, lag) of every state received
    states: dict[str, RobotState] = {}
    formation_rec: list = []  # (t, publisher, {agent: offset}, plan_id, member name, member, ζ) of formation states
    lock = threading.Lock()
    epoch = t0 = None
    doc = None
    legs: list = []
    events: list = []
    drive_w0 = drive_w1 = None

    def start(name, args, ready, log_mode="w"):
        p = ManagedProcess(name, args, logs, ready=ready, log_mode=log_mode)
        procs[name] = p
        all_procs.append(p)
        return p

    def check_stop():
        if stop.is_set():
            raise _Stopped("interrupted")

    try:
        port = free_port()
        ep = endpoint(port)
        summary["endpoint"] = ep
        life = ["--lifetime", "900"]
        router = start("router", ["router", "--listen", ep, *life], "listening")
        serve = ["serve", "--id", "demo_planner", "--connect", ep, "--planner", cfg.planner, *life]
        if cfg.ros2:
            serve.append("--ros2")
        replan = cfg.replan if cfg.replan is not None else sc.discovers
        summary["replan"] = replan
        summary["refine"] = cfg.refine
        if sc.moving:  # the trackers' simulated LiDARs see them and their clearance counts them (plan clock)
            summary.setdefault("notes", []).append(
                f"{len(sc.moving)} moving obstacle(s) (world.moving) on the plan's clock, in the trackers' simulated "
                "LiDAR and clearance (a robot with its own scans sees the real world instead)")
        if replan:
            serve.append("--replan")
        planner = start("planner", serve, "ready")
        for p in (router, planner):
            if not p.wait_ready(cfg.start_timeout_s, stop):
                check_stop()
                raise RuntimeError(f"{p.name} did not start within {cfg.start_timeout_s:.0f} s: "
                                   f"{' | '.join(p.lines[-5:]) or '(no output)'}")
        _say(cfg, f"router pid {router.pid} on {ep}, planner pid {planner.pid} ready "
                  f"({time.time() - t_wall0:.1f} s)")
        session = open_session(TransportConfig(mode="client", connect=(ep,)))
        keys = Keys()
        # ---- 1. plan (nothing published, no tracker yet)
        base = {**source, "team": team, "options": {"timeout_s": cfg.plan_timeout_s,
                                                     **({"refine": True} if cfg.refine else {})}}
        t_req = time.perf_counter()
        reply = _plan(client, session, {**base, "request_id": "demo_plan",
                                        "options": {**base["options"], "publish": False}},
                      cfg, summary, out, files, stop)
        summary.update(plan_status=reply.status, plan_time_s=reply.solve_time_s,
                       plan_round_trip_s=round(time.perf_counter() - t_req, 3), planner_id=reply.planner_id,
                       planned_min_clearance_m=reply.min_clearance_m, plan_message=reply.message)
        _say(cfg, f"plan {reply.status} by {reply.planner_id} in {reply.solve_time_s:.3f} s: {reply.message}")
        check_stop()
        # ---- 2. trackers
        epoch = time.time()
        stale = cfg.stale_wall_s * cfg.time_scale
        for a in ids:
            args = ["track", "--agent", a, "--scenario", track_ref, "--team", team, "--connect", ep,
                    "--time-scale", f"{cfg.time_scale:g}", "--epoch", repr(epoch), "--rate", f"{cfg.rate_hz:g}",
                    "--stale", f"{stale:g}", "--reassign-grace", f"{cfg.reassign_grace_s:g}",
                    "--log", str((logs / f"{a}.json").resolve()), *life]
            if cfg.ros2:
                args.append("--ros2")
            if replan:
                args.append("--publish-scans")
            start(f"track_{a}", args, "ready")

        def on_state(sample):
            try:
                st = RobotState.from_json(sample.payload.to_bytes())
            except Exception:
                return
            if st.agent not in record:
                return
            lag = (time.time() - epoch) * cfg.time_scale - st.t  # how far behind the team clock it publishes
            with lock:
                states[st.agent] = st
                record[st.agent].append((st.t, st.x, st.y, st.yaw, st.mode, st.role, round(lag, 3)))

        def on_formation(sample):  # the trackers' commanded shape (tvf.formation_state/1), when they publish it
            try:
                m = json.loads(sample.payload.to_bytes())
                item = (float(m["t"]), str(m["agent"]), {a: [float(v[0]), float(v[1])] for a, v in m["offsets"].items()},
                        m.get("plan_id"), m.get("member_name"), m.get("member"), m.get("zeta"))
            except Exception:
                return
            with lock:
                formation_rec.append(item)

        sub = session.declare_subscriber(keys.all_states, client._callback(on_state))
        fsub = (session.declare_subscriber(keys.formation(team), client._callback(on_formation))
                if hasattr(keys, "formation") else None)
        trajs = client.LatestFollower(session, keys.team_trajectories(team))
        deadline = time.monotonic() + cfg.start_timeout_s
        for a in ids:
            p = procs[f"track_{a}"]
            if not p.wait_ready(max(0.0, deadline - time.monotonic()), stop):
                check_stop()
                raise RuntimeError(f"{p.name} did not start within {cfg.start_timeout_s:.0f} s: "
                                   f"{' | '.join(p.lines[-5:]) or '(no output)'}")
        if not _wait_alive(session, keys, ids, deadline, stop):
            check_stop()
            raise RuntimeError("not every tracker's liveliness token became visible")
        _say(cfg, f"trackers {', '.join(a + ' pid ' + str(procs['track_' + a].pid) for a in ids)} ready "
                  f"(time scale x{cfg.time_scale:g}, {time.time() - t_wall0:.1f} s)")
        # ---- 3. the same request again, published for the trackers now listening
        t_req = time.perf_counter()
        reply = _plan(client, session, {**base, "request_id": "demo"}, cfg, summary, out, files, stop)
        summary.update(dispatch_time_s=reply.solve_time_s, dispatch_round_trip_s=round(time.perf_counter() - t_req, 3),
                       plan_id=reply.plan_id, roles=dict(reply.roles), published=reply.published)
        doc = reply.trajectory
        (out / "trajectory.json").write_text(json.dumps(doc, indent=1))
        files["trajectory"] = str(out / "trajectory.json")
        _say(cfg, f"published plan {reply.plan_id}: roles {', '.join(f'{a}={r}' for a, r in reply.roles.items())}")
        n_tr = len(doc.get("agents") or {})
        trajs.wait_for(lambda d: sum(1 for m in d.values() if m.plan_id == reply.plan_id) >= n_tr, 5.0)
        from server.tracker.clock import TeamClock

        clock = TeamClock(epoch=epoch, scale=cfg.time_scale)
        mine = [m for m in trajs.latest.values() if m.plan_id == reply.plan_id]
        t0 = min((m.t0 if m.t0 is not None else clock.team_of_wall(m.stamp)) for m in mine) if mine else clock.now()
        legs = plan_legs(sc, doc)
        summary["goals_total"] = len(legs)
        t_plan_end = max((lg["t_end"] for lg in legs if lg["t_end"] is not None), default=0.0)
        t_last_start = (legs[-1]["t_start"] or 0.0) if legs else 0.0
        final = legs[-1]["targets"] if legs and legs[-1]["targets"] else _fallback_targets(sc)
        budget = cfg.budget_s if cfg.budget_s is not None else (t_plan_end + 40.0) / cfg.time_scale + 10.0
        summary["planned_duration_s"] = t_plan_end
        # faults: absolute team times
        pending = []
        for f in cfg.faults:
            rel = f.at if not isinstance(f.at, str) else (gap_time(sc, doc) or 0.0)
            if f.agent is not None and f.agent not in ids:
                raise ValueError(f"fault {f.kind}: unknown agent {f.agent!r}")
            pending.append((t0 + rel, f))
        pending.sort(key=lambda x: x[0])
        resume: list = []  # (wall time, action)
        lost: list[str] = []
        # ---- 4. drive
        drive_w0 = time.time()
        since = None
        reached_at = None
        next_print = time.monotonic()
        end = time.monotonic() + budget
        progress = _Progress(legs, ids, pass_tol, _offsets(sc, doc),
                             sc.formation is not None or bool((doc.get("formation") or {}).get("offsets")))
        while time.monotonic() < end:
            if stop.wait(0.05):
                raise _Stopped("interrupted")
            now_t = clock.now()
            with lock:
                snap = dict(states)
            progress.update({a: snap[a] for a in ids if a in snap and a not in lost})
            for k in progress.newly_reached():
                _say(cfg, f"goal {k + 1}/{len(legs)} reached by the team at t = {progress.t_goal[k] - t0:.1f} s")
            # faults
            while pending and now_t >= pending[0][0]:
                _, f = pending.pop(0)
                ev = {"fault": f.kind, "agent": f.agent, "t_s": round(now_t - t0, 2), "duration_s": f.duration_s}
                if f.kind == "kill_tracker":
                    p = procs[f"track_{f.agent}"]
                    p.expected_exit = True
                    p.signal(signal.SIGKILL)
                    lost.append(f.agent)
                elif f.kind == "pause_tracker":
                    procs[f"track_{f.agent}"].signal(signal.SIGSTOP)
                    resume.append((time.time() + f.duration_s, ("cont", f.agent)))
                else:
                    r = procs["router"]
                    r.expected_exit = True
                    r.stop()
                    resume.append((time.time() + f.duration_s, ("router", None)))
                events.append(ev)
                _say(cfg, f"fault: {f.kind}{' ' + f.agent if f.agent else ''} at t = {now_t - t0:.1f} s")
            for item in [x for x in resume if time.time() >= x[0]]:
                resume.remove(item)
                what, a = item[1]
                if what == "cont":
                    procs[f"track_{a}"].signal(signal.SIGCONT)
                    _say(cfg, f"fault: {a} continued at t = {clock.now() - t0:.1f} s")
                else:
                    nr = start("router", ["router", "--listen", ep, *life], "listening", log_mode="a")
                    if not nr.wait_ready(20.0, stop):
                        check_stop()
                        raise RuntimeError("the restarted router did not start")
                    _say(cfg, f"fault: router restarted (pid {nr.pid}) at t = {clock.now() - t0:.1f} s")
                for ev in reversed(events):
                    if ev["fault"] == ("pause_tracker" if what == "cont" else "restart_router") and ev.get("agent") == a:
                        ev.setdefault("resumed_t_s", round(clock.now() - t0, 2))
                        break
            dead = [p.name for p in procs.values() if not p.alive() and not p.expected_exit]
            if dead:
                raise RuntimeError(f"process(es) ended early: {', '.join(dead)} "
                                   f"({' | '.join(procs[dead[0]].lines[-3:])})")
            # the last goal: everyone (alive) within tol of its final target for hold_s, in the last leg
            alive = [a for a in ids if a not in lost]
            ok = bool(alive) and all(a in snap for a in alive) and now_t - t0 >= t_last_start - 1e-6 and not resume
            if ok:
                P = np.array([(snap[a].x, snap[a].y) for a in alive])
                ok = _within(P, [final[a] for a in ids], [ids.index(a) for a in alive], tol, matched=bool(lost))
            if ok:
                since = since if since is not None else min(snap[a].t for a in alive)
                # held for hold_s by the states' own clocks (not the team clock: a lagging tracker's log must
                # cover the whole stretch for the analysis), plus half a second of margin
                if min(snap[a].t for a in alive) - since >= cfg.hold_s + 0.5:
                    reached_at = since
                    break
            else:
                since = None
            if time.monotonic() >= next_print:
                next_print += 1.0
                _say(cfg, f"t = {now_t - t0:5.1f} s  goal {min(progress.done + 1, len(legs))}/{len(legs)}  " + "  ".join(
                    f"{a} {snap[a].mode or '?'} ({snap[a].x:.2f}, {snap[a].y:.2f})" if a in snap else f"{a} -"
                    for a in ids))
        drive_w1 = time.time()
        summary["drive_time_s"] = round(clock.now() - t0, 3)
        summary["lost_agents"] = lost
        summary["online_reached_s"] = None if reached_at is None else round(reached_at - t0, 3)
        if reached_at is None:
            _say(cfg, "the team did not hold the last goal within the budget")
        sub.undeclare()
        if fsub is not None:
            fsub.undeclare()
        trajs.close()
    except _Stopped as exc:
        summary["interrupted"] = str(getattr(stop, "reason", None) or exc)
        _say(cfg, f"stopping: {summary['interrupted']}")
    except _PlanFailed:
        pass
    except Exception as exc:
        summary["error"] = f"{type(exc).__name__}: {exc}"
        _say(cfg, f"error: {exc}")
    finally:
        if drive_w0 is not None and drive_w1 is None:
            drive_w1 = time.time()
        if session is not None:
            try:
                session.close()
            except Exception:
                pass
        summary["exit_codes"], summary["pids"] = _stop_all(all_procs)
        summary["faults"] = events
    # ---- analysis
    try:
        with lock:
            rec = {a: list(v) for a, v in record.items()}
            frec = [x for x in formation_rec if summary.get("plan_id") is None or x[3] in (None, summary["plan_id"])]
        if any(rec.values()):  # what the demo received (the fallback for a tracker that left no log)
            (logs / "states_received.json").write_text(json.dumps(
                {"schema": "tvf.demo_states/1", "t0": t0, "epoch": epoch,
                 "fields": ["t", "x", "y", "yaw", "mode", "role", "lag_s"], "states": rec,
                 "formation_fields": ["t", "agent", "offsets", "plan_id", "member_name", "member", "zeta"],
                 "formation": frec},
                separators=(",", ":")))
        if t0 is not None and doc is not None:
            summary["drive_wall_s"] = round((drive_w1 or time.time()) - drive_w0, 3) if drive_w0 else None
            met = analyse_run(sc, logs, ids, doc=doc, legs=legs, record=record, t0=t0, tol=tol, pass_tol=pass_tol,
                              hold_s=cfg.hold_s, lost=summary.get("lost_agents", []), formation_states=frec)
            summary.update(met)
            lags = [x[6] for v in rec.values() for x in v if x[0] >= t0]
            if lags:  # CPU starvation shows here: a tracker whose simulation falls behind the team clock
                q = np.percentile(lags, [50, 95, 100])
                summary["tracker_lag_s"] = {"p50": round(float(q[0]), 3), "p95": round(float(q[1]), 3),
                                            "max": round(float(q[2]), 3)}
                if q[1] > 0.25 * cfg.stale_wall_s * cfg.time_scale:
                    _say(cfg, f"warning: the trackers fell behind the team clock (95 % of states {q[1]:.2f} s late, "
                              f"at most {q[2]:.1f} s): the machine is short of CPU for x{cfg.time_scale:g}; "
                              "a lower --time-scale gives figures closer to tvf sim")
            if cfg.plot:
                from server.demo_plots import plot_demo

                plot_demo(out / "paths.png", sc, logs, ids, doc=doc, legs=legs, record=record, t0=t0,
                          goals=summary.get("goals", []), faults=events, title=_title(summary), formation_states=frec)
                files["plot"] = str(out / "paths.png")
        elif summary.get("plan_status") not in (None, "SUCCEEDED") or "plan_error" in summary:
            # nothing drove: no collision, the robots stand at their starts
            summary.update(_standing_metrics(sc))
    except Exception as exc:
        summary.setdefault("error", f"analysis failed: {type(exc).__name__}: {exc}")
    summary = _finish_summary(summary, t_wall0)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=_json_default))
    files["summary"] = str(out / "summary.json")
    ok = (bool(summary.get("reached")) and summary.get("collisions") == 0 and "error" not in summary
          and "interrupted" not in summary and "plan_error" not in summary)
    return DemoResult(summary=summary, exit_code=0 if ok else 1, files=files)


class _PlanFailed(Exception):
    pass


def _plan(client, session, req: dict, cfg: DemoConfig, summary: dict, out: Path, files: dict, stop=None):
    """One plan request; on failure fill the summary (status, message, hint), write the failed result's
    trajectory document if any, print the explanation and raise :class:`_PlanFailed`.  The request runs in a
    worker thread so that ``stop`` (a signal) ends the wait at once (:class:`_Stopped`)."""
    box: dict = {}

    def work():
        try:
            box["reply"] = client.plan(req, cfg.plan_timeout_s + 30.0, session=session)
        except BaseException as e:  # handed to the caller below
            box["exc"] = e

    th = threading.Thread(target=work, name="demo-plan", daemon=True)
    th.start()
    while th.is_alive():
        th.join(0.1)
        if stop is not None and stop.is_set():
            raise _Stopped("interrupted")
    try:
        if "exc" in box:
            raise box["exc"]
        return box["reply"]
    except client.PlanRejected as exc:
        res = exc.result
        summary.update(plan_status=res.status if res is not None else exc.name, plan_error=exc.name,
                       plan_message=exc.message, plan_time_s=res.solve_time_s if res is not None else None)
        if res is not None and res.trajectory is not None:
            (out / "trajectory.json").write_text(json.dumps(res.trajectory, indent=1))
            files["trajectory"] = str(out / "trajectory.json")
    except (client.PlanTimeout, client.NoPlannerAvailable) as exc:
        summary.update(plan_status="NO_REPLY", plan_error=type(exc).__name__, plan_message=str(exc))
    hint = client.failure_hint(cfg.scenario, summary["plan_error"]) or "see logs/planner.log"
    summary["hint"] = hint
    msg = f"planning failed: {summary['plan_status']} ({summary['plan_error']}): {summary['plan_message']}"
    summary["error"] = msg
    print(f"demo: {msg}", flush=True)
    print(f"demo: hint: {hint}", flush=True)
    raise _PlanFailed(msg)


def _stop_all(procs: list) -> tuple[dict, dict]:
    """Trackers first (they write their logs), then planner, then router: SIGTERM to each group at once, then
    wait (SIGKILL after 10 s).  Returns ``(exit codes, pids)`` by name (a restarted router: ``router_2``...)."""
    codes, pids = {}, {}
    names = {}
    for p in procs:
        n = p.name
        k = 2
        while n in names:
            n = f"{p.name}_{k}"
            k += 1
        names[n] = p
    groups = ([n for n in names if n.startswith("track_")], [n for n in names if n.startswith("planner")],
              [n for n in names if n.startswith("router")])
    for g in groups:
        for n in g:
            names[n].terminate()
        for n in g:
            codes[n] = names[n].stop()
            pids[n] = names[n].pid
    return codes, pids


def _wait_alive(session, keys, ids, deadline, stop) -> bool:
    want = set(ids)
    while time.monotonic() < deadline and not stop.is_set():
        seen = set()
        for rep in session.liveliness().get(keys.alive_trackers, timeout=0.5):
            if rep.ok is not None:
                a = keys.last_chunk(str(rep.ok.key_expr), keys.alive_trackers)
                if a:
                    seen.add(a)
        if want <= seen:
            return True
        time.sleep(0.05)
    return False


def _fallback_targets(sc) -> dict:
    return {a.id: [float(v) for v in (a.goals[-1] if a.goals else a.start[:2])] for a in sc.agents}


def _within(P, targets, rows, tol: float, *, matched: bool) -> bool:
    """Every position within ``tol`` of its target (row ``rows[i]`` of ``targets``); ``matched``: of a distinct
    target chosen by assignment (survivors after a loss take reassigned roles)."""
    T = np.asarray(targets, dtype=float)
    if not matched:
        d = np.hypot(*(P - T[rows]).T)
        return bool(np.all(d <= tol))
    from scipy.optimize import linear_sum_assignment

    D = np.hypot(P[:, None, 0] - T[None, :, 0], P[:, None, 1] - T[None, :, 1])
    r, c = linear_sum_assignment(D)
    return bool(np.all(D[r, c] <= tol))


class _Progress:
    """Online goal progress from the latest states (progress lines only; the summary is computed from the logs
    with the same criteria: intermediate team goals by the formation centre, own goals by each agent)."""

    def __init__(self, legs, ids, pass_tol, offsets, team_goals: bool):
        self.legs = legs
        self.ids = ids
        self.tol = pass_tol
        self.offs = offsets
        self.team = team_goals
        self.done = 0
        self.arrived: set = set()
        self.t_goal: dict[int, float] = {}
        self._told = set()

    def update(self, snap: dict) -> None:
        ids = [a for a in self.ids if a in snap]
        while ids and self.done < len(self.legs) - 1 and self.legs[self.done]["targets"]:
            lg = self.legs[self.done]
            if lg["goal"] is not None and self.team:
                c = np.mean([(snap[a].x - self.offs[a][0], snap[a].y - self.offs[a][1]) for a in ids], axis=0)
                g = lg.get("centre_target") or lg["goal"]
                if math.hypot(c[0] - g[0], c[1] - g[1]) > self.tol:
                    return
            else:
                for a in ids:
                    g = lg["targets"][a]
                    if math.hypot(snap[a].x - g[0], snap[a].y - g[1]) <= self.tol:
                        self.arrived.add(a)
                if not set(ids) <= self.arrived:
                    return
                self.arrived = set()
            self.t_goal[self.done] = min(snap[a].t for a in ids)
            self.done += 1

    def newly_reached(self):
        new = [k for k in sorted(self.t_goal) if k not in self._told]
        self._told.update(new)
        return new


def _title(s: dict) -> str:
    r = "reached" if s.get("reached") else "NOT reached"
    t = f" in {s['time_s']:.1f} s" if s.get("time_s") is not None else ""
    parts = [f"{s['scenario']}: {r}{t}", f"goals {s.get('goals_reached', 0)}/{s.get('goals_total', 0)}",
             f"collisions {s.get('collisions')}"]
    if s.get("min_clearance_m") is not None:
        parts.append(f"min clearance {s['min_clearance_m']:.3f} m")
    if s.get("formation_rms_m") is not None:
        parts.append(f"formation RMS {s['formation_rms_m']:.3f} m")
    return ", ".join(parts)


def _finish_summary(summary: dict, t_wall0: float) -> dict:
    summary["wall_time_s"] = round(time.time() - t_wall0, 3)
    for k in METRIC_KEYS + ("min_separation_m", "formation_rms_static_m", "lost_agents"):
        summary.setdefault(k, [] if k == "lost_agents" else None)
    return summary


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _standing_metrics(sc) -> dict:
    """Metrics of a run in which nothing moved (failed plan): no collision, the start clearances."""
    P = np.array([a.start[:2] for a in sc.agents], dtype=float)
    clear = sc.world.distance(P) - np.array([a.radius for a in sc.agents])
    return {"collisions": 0, "collisions_obstacle": 0, "collisions_agent": 0,
            "min_clearance_m": round(float(clear.min()), 4), "goals_reached": 0, "drive": "not started"}


# --------------------------------------------------------------------------- analysis
def load_logs(log_dir: Path, ids) -> dict:
    out = {}
    for a in ids:
        p = Path(log_dir) / f"{a}.json"
        if p.is_file():
            try:
                out[a] = json.loads(p.read_text())
            except (OSError, ValueError):
                pass
    return out


def driven_tracks(sc, log_dir: Path, ids, record: dict, t0: float | None = None) -> dict:
    """agent -> ``{"t", "x", "y", "clearance", "source"}`` (numpy arrays, team time): the tracker's run log (every
    control step) when it wrote one, else the states the demo received (clearance from the exact geometry)."""
    logs = load_logs(log_dir, ids)
    out = {}
    for a in ids:
        lg = logs.get(a)
        if lg is not None and lg["samples"]["t"]:
            s = lg["samples"]
            off = None
            if "off_x" in s and "off_y" in s and len(s["off_x"]) == len(s["t"]):  # the tracker's own offset δ_i(t)
                off = np.array([[np.nan if u is None else u, np.nan if v is None else v]
                                for u, v in zip(s["off_x"], s["off_y"])], float)
            out[a] = {"t": np.asarray(s["t"], float), "x": np.asarray(s["x"], float), "y": np.asarray(s["y"], float),
                      "clearance": np.asarray(s["clearance"], float) if "clearance" in s else None,
                      "source": "log", "dt": float(lg["dt"]), "log": lg, "off": off}
        elif record.get(a):
            r = sorted(record[a], key=lambda x: x[0])
            t = np.array([x[0] for x in r], float)
            keep = np.concatenate(([True], np.diff(t) > 0))
            P = np.array([(x[1], x[2]) for x in r], float)[keep]
            out[a] = {"t": t[keep], "x": P[:, 0], "y": P[:, 1], "clearance": None, "source": "states",
                      "dt": None, "log": None, "off": None}
        else:
            continue
        tr = out[a]
        if tr["clearance"] is None or len(tr["clearance"]) != len(tr["t"]):
            P = np.stack((tr["x"], tr["y"]), axis=1)
            tr["clearance"] = sc.world.distance(P) - sc.agent(a).radius
            if sc.moving and sc.agent(a).type != "crazyflie":  # moving obstacles on the plan's clock (t0 on)
                from maps.moving import discs_at

                t0 = float(t0 or 0.0)
                for i, t in enumerate(tr["t"]):
                    c, r = discs_at(sc.moving, float(t) - t0)
                    tr["clearance"][i] = min(tr["clearance"][i],
                                             float(np.min(np.hypot(*(c - P[i]).T) - r)) - sc.agent(a).radius)
    return out


def analyse_run(sc, log_dir: Path, ids, *, doc: dict, legs: list, record: dict, t0: float, tol: float,
                pass_tol: float, hold_s: float, lost=(), formation_states=()) -> dict:
    """Metrics of the module docstring from the trackers' run logs (or the received states)."""
    tracks = driven_tracks(sc, log_dir, ids, record, t0)
    res: dict = {"logs_missing": [a for a in ids if a not in tracks or tracks[a]["source"] != "log"],
                 "track_sources": {a: tracks[a]["source"] for a in tracks}}
    if not tracks:
        return res
    agents = [a for a in ids if a in tracks]
    dts = [tracks[a]["dt"] for a in agents if tracks[a]["dt"]]
    dt = min(dts) if dts else 0.02
    t_lo = max(t0, min(tracks[a]["t"][0] for a in agents))
    survivors = [a for a in agents if a not in lost] or agents
    t_hi = min(tracks[a]["t"][-1] for a in survivors)
    grid = np.arange(t_lo, t_hi + 1e-9, dt) if t_hi > t_lo else np.array([t_lo])
    pos, valid = {}, {}
    for a in agents:
        tr = tracks[a]
        pos[a] = np.stack((np.interp(grid, tr["t"], tr["x"]), np.interp(grid, tr["t"], tr["y"])), axis=1)
        valid[a] = (grid >= tr["t"][0] - 1e-9) & (grid <= tr["t"][-1] + 1e-9)
    # ---- collisions and clearance (from t0: before it the robots stand at their starts)
    coll_obst = 0
    min_clear = math.inf
    for a in agents:
        tr = tracks[a]
        sel = tr["t"] >= t0 - 1e-9
        c = tr["clearance"][sel]
        if c.size:
            min_clear = min(min_clear, float(c.min()))
            hit = c < 0
            coll_obst += int(hit[0]) + int(np.count_nonzero(hit[1:] & ~hit[:-1]))
    coll_agent = 0
    min_sep = math.inf
    quad = {a: sc.agent(a).type == "crazyflie" for a in agents}
    for i, a in enumerate(agents):
        for b in agents[i + 1:]:
            if quad[a] != quad[b]:
                continue  # a quadrotor flies above the ground robots
            if quad[a] and abs(sc.agent(a).z - sc.agent(b).z) >= Z_SEPARATION_M:
                continue
            m = valid[a] & valid[b]
            if not m.any():
                continue
            sep = np.hypot(*(pos[a][m] - pos[b][m]).T) - sc.agent(a).radius - sc.agent(b).radius
            min_sep = min(min_sep, float(sep.min()))
            hit = sep < 0
            coll_agent += int(hit[0]) + int(np.count_nonzero(hit[1:] & ~hit[:-1]))
    if not sc.has_obstacles:
        min_clear = math.inf  # open space: no obstacle, no clearance (tvf sim reports none either)
    res.update(collisions=coll_obst + coll_agent, collisions_obstacle=coll_obst, collisions_agent=coll_agent,
               min_clearance_m=None if not math.isfinite(min_clear) else round(min_clear, 4),
               min_separation_m=None if not math.isfinite(min_sep) else round(min_sep, 4))
    # ---- goals: intermediate ones by the formation centre (team goals are for the centre, docs/scenarios.md),
    # agents' own goals by each agent; the last one by every agent on its final target (below)
    goals = []
    offs = _offsets(sc, doc)
    team_goals = sc.formation is not None or bool((doc.get("formation") or {}).get("offsets"))
    W = np.stack([valid[a] for a in agents], axis=1).astype(float)  # (T, n)
    Dc = commanded_shape(sc, formation_states, grid)  # the shape the trackers command, when they publish it
    Q = np.stack([pos[a] - (Dc[:, list(sc.ids).index(a)] if Dc is not None else offs[a]) for a in agents], axis=1)
    cnt = W.sum(axis=1)
    C = (Q * W[..., None]).sum(axis=1) / np.maximum(cnt, 1.0)[:, None]
    k_prev = int(np.searchsorted(grid, t0 - 1e-9))
    for k, lg in enumerate(legs[:-1]):
        entry = None
        if lg["targets"] is None:
            goals.append(_goal_entry(lg, None, {}))
            continue
        if lg["goal"] is not None and team_goals:
            ct = np.asarray(lg.get("centre_target") or lg["goal"], float)
            d = np.where(cnt[k_prev:] > 0, np.hypot(*(C[k_prev:] - ct).T), np.inf)
            hit = np.flatnonzero(d <= pass_tol)
            t_k = None
            if hit.size:
                k_prev += int(hit[0])
                t_k = float(grid[k_prev]) - t0
            entry = _goal_entry(lg, t_k, {})
            entry["centre_min_distance_m"] = round(float(d.min()), 4) if d.size and np.isfinite(d.min()) else None
        else:
            arr = {}
            for a in agents:
                g = np.asarray(lg["targets"][a], float)
                d = np.where(valid[a][k_prev:], np.hypot(*(pos[a][k_prev:] - g).T), np.inf)
                hit = np.flatnonzero(d <= pass_tol)
                if hit.size:
                    arr[a] = k_prev + int(hit[0])
            ok = all(a in arr for a in ids)
            if ok:
                k_prev = max(arr.values())
            entry = _goal_entry(lg, float(grid[k_prev]) - t0 if ok else None,
                                {a: round(float(grid[i]) - t0, 2) for a, i in arr.items()})
        goals.append(entry)
    t_last = None
    t_last_surv = None
    if legs and legs[-1]["targets"]:
        fin = legs[-1]["targets"]
        t_from = t0 + (legs[-1]["t_start"] or 0.0)
        t_last = _hold_start(grid, pos, valid, ids, fin, tol, hold_s, t_from, matched=False)
        if lost:
            t_last_surv = _hold_start(grid, pos, valid, survivors, fin, tol, hold_s, t_from, matched=True)
        final_d = {a: round(float(np.hypot(*(pos[a][valid[a]][-1] - np.asarray(fin[a])))), 4)
                   for a in agents if valid[a].any()}
        goals.append(_goal_entry(legs[-1], None if t_last is None else t_last - t0, {}, final=final_d))
    res["goals"] = goals
    res["goals_total"] = len(goals)
    res["goals_reached"] = sum(1 for g in goals if g["t_reached_s"] is not None)
    res["reached"] = t_last is not None and not lost
    res["time_s"] = None if t_last is None else round(t_last - t0, 3)
    if lost:
        res["reached_by_survivors"] = t_last_surv is not None
        res["survivors_time_s"] = None if t_last_surv is None else round(t_last_surv - t0, 3)
    # ---- formation RMS (as tvf sim): planned shape, from the forming instant to the last goal
    t_end = t_last if t_last is not None else (t_last_surv if t_last_surv is not None else grid[-1])
    logged = np.full((len(grid), len(ids), 2), np.nan)  # the offsets the trackers logged (off_x, off_y), ZOH
    for j, a in enumerate(ids):
        tr = tracks.get(a)
        if tr is not None and tr.get("off") is not None:
            k = np.clip(np.searchsorted(tr["t"], grid, side="right") - 1, 0, len(tr["t"]) - 1)
            logged[:, j] = np.where(valid[a][:, None], tr["off"][k], np.nan)
    res.update(formation_error(sc, doc, legs, grid, pos, valid, t0=t0, t_end=t_end, commanded=formation_states,
                               logged=logged))
    res["final_positions"] = {a: [round(float(v), 4) for v in pos[a][valid[a]][-1]] for a in agents if valid[a].any()}
    res["tracker_stats"] = {a: tracks[a]["log"]["stats"] for a in agents if tracks[a]["log"] is not None}
    return res


def _goal_entry(leg, t_rel, arrivals, *, final=None) -> dict:
    e = {"index": leg["index"], "kind": leg["kind"], "goal": leg["goal"], "centre_target": leg.get("centre_target"),
         "planned_t_s": None if leg["t_end"] is None else round(float(leg["t_end"]), 2),
         "t_reached_s": None if t_rel is None else round(float(t_rel), 2), "targets": leg["targets"]}
    if arrivals:
        e["arrivals_s"] = arrivals
    if final is not None:
        e["final_distance_m"] = final
    return e


def _hold_start(grid, pos, valid, agents, targets, tol, hold_s, t_from, *, matched) -> float | None:
    """Start of the first stretch of ``hold_s`` in which every agent of ``agents`` is within ``tol`` of its
    target (or of distinct targets by assignment), at or after ``t_from``; None if there is none."""
    if not agents:
        return None
    m = (grid >= t_from - 1e-9) & np.all([valid[a] for a in agents], axis=0)
    if matched:
        from scipy.optimize import linear_sum_assignment

        T = np.array([targets[a] for a in targets], float)
        ok = np.zeros(len(grid), bool)
        step = max(1, len(grid) // 4000)
        for k in np.flatnonzero(m)[::step]:
            P = np.array([pos[a][k] for a in agents])
            D = np.hypot(P[:, None, 0] - T[None, :, 0], P[:, None, 1] - T[None, :, 1])
            r, c = linear_sum_assignment(D)
            ok[k:k + step] = np.all(D[r, c] <= tol)
        ok &= m
    else:
        ok = m.copy()
        for a in agents:
            ok &= np.hypot(*(pos[a] - np.asarray(targets[a])).T) <= tol
    if not ok.any():
        return None
    # runs of True; the first whose length covers hold_s (or that lasts to the end of the record)
    idx = np.flatnonzero(np.diff(np.concatenate(([0], ok.astype(np.int8), [0]))))
    for s, e in zip(idx[::2], idx[1::2]):
        if grid[e - 1] - grid[s] >= hold_s - 1e-9:
            return float(grid[s])
    return None


def planned_shape(sc, doc: dict, legs: list, ts_rel) -> np.ndarray:
    """(T, n, 2) desired offsets δ_i(t) of the team (scenario order) at relative times ``ts_rel``: per leg, the
    slot offsets following the leg's two planned leaders of each layer
    (:func:`controllers.formation_loop.leader_shaped_offsets`), static offsets where a layer has fewer."""
    from controllers.formation_loop import leader_shaped_offsets

    ids = list(sc.ids)
    offs = _offsets(sc, doc)
    members = _members(sc, doc)
    rotate = bool((doc.get("formation") or {}).get("rotate_with_reference"))
    O = np.array([offs[a] for a in ids])
    ts_rel = np.asarray(ts_rel, float)
    D = np.broadcast_to(O, (len(ts_rel), len(ids), 2)).copy()
    agents = doc.get("agents") or {}
    layers = (doc.get("formation") or {}).get("layers") or [ids]
    for li, lg in enumerate(legs):
        lo = lg["t_start"] if lg["t_start"] is not None else 0.0
        hi = lg["t_end"]
        if hi is None:
            continue
        last = li == len(legs) - 1
        sel = (ts_rel >= lo - 1e-9) & ((ts_rel <= hi + 1e-9) if not last else np.ones(len(ts_rel), bool))
        if li == 0:
            sel |= ts_rel < lo
        if not sel.any():
            continue
        for layer in layers:
            lead = [a for a in lg["planned"] if a in layer and a in agents]
            if len(lead) < 2:
                continue
            a, b = lead[0], lead[1]
            if np.hypot(*(offs[a] - offs[b])) < 1e-9:
                continue
            tt = ts_rel[sel]
            PA, VA = _hermite(agents[a], tt)
            PB, VB = _hermite(agents[b], tt)
            g = lg["goal"]
            fwd = None
            if g is not None:
                d = np.asarray(g, float) - 0.5 * (PA[0] + PB[0])
                fwd = d / max(float(np.hypot(*d)), 1e-9) if np.hypot(*d) > 1e-6 else None
            dt = float(np.median(np.diff(tt))) if len(tt) > 1 else 0.02
            rows = [ids.index(x) for x in layer if x in ids]
            if members:  # formation set: the member nearest the planned spacing at each instant, leader-shaped
                rot = float(lg.get("rotation_rad") or 0.0) if rotate else 0.0
                pick = _member_index(members, a, b, PA - PB, rot)
                Dl = np.empty((len(tt), len(ids), 2))
                for m, (_, mo) in enumerate(members):
                    if not (pick == m).any():
                        continue
                    Om = np.array([mo[x] for x in ids])
                    if np.hypot(*(Om[ids.index(a)] - Om[ids.index(b)])) < 1e-9:
                        Dm = np.broadcast_to(Om, Dl.shape)
                    else:
                        Dm = leader_shaped_offsets(Om, ids.index(a), ids.index(b), PA, PB, VA, VB, dt, forward=fwd)
                    Dl[pick == m] = Dm[pick == m]
            else:
                Dl = leader_shaped_offsets(O, ids.index(a), ids.index(b), PA, PB, VA, VB, dt, forward=fwd)
            idx = np.flatnonzero(sel)
            for r in rows:
                D[idx, r] = Dl[:, r]
    return D


def commanded_shape(sc, states, ts) -> np.ndarray | None:
    """(T, n, 2) offsets the trackers commanded (``tvf.formation_state/1`` ``offsets``, the latest message at or
    before each team time of ``ts``, zero-order hold; the first one before it), or None without messages."""
    ids = list(sc.ids)
    st = sorted((x for x in states or () if x[2]), key=lambda x: x[0])
    if not st:
        return None
    T = np.array([x[0] for x in st])
    O = np.zeros((len(st), len(ids), 2))
    last = {}
    for k, x in enumerate(st):
        last.update(x[2])
        for j, a in enumerate(ids):
            O[k, j] = last.get(a, (0.0, 0.0))
    idx = np.clip(np.searchsorted(T, np.asarray(ts, float), side="right") - 1, 0, len(st) - 1)
    return O[idx]


def formation_error(sc, doc, legs, grid, pos, valid, *, t0: float, t_end: float, commanded=(), logged=None) -> dict:
    """``formation_rms_m`` / ``formation_rms_static_m`` / ``formed_at_s`` (module docstring).  At each instant the
    members with a sample count (a tracker that died leaves the formation at its last sample).  The shape is the
    one the trackers commanded when they publish it (``tvf.formation_state/1``: the supervised Chapter 5–6
    scenarios, like the simulator's hook offsets), else the planned shape (:func:`planned_shape`);
    ``formation_reference`` says which."""
    ids = list(sc.ids)
    members = [a for a in (list(sc.formation.offsets) if sc.formation is not None else ids) if a in pos]
    out = {"formation_rms_m": None, "formation_rms_static_m": None, "formed_at_s": None}
    if not members:
        return out
    M = np.stack([valid[a] for a in members], axis=1)
    sel = (grid >= t0 - 1e-9) & (grid <= t_end + 1e-9) & M.any(axis=1)
    if not sel.any():
        return out
    ts = grid[sel]
    M = M[sel]
    P = np.stack([pos[a][sel] for a in members], axis=1)  # (T, m, 2)
    rows = [ids.index(a) for a in members]
    layers = (doc.get("formation") or {}).get("layers") or [ids]
    groups = [[j for j, a in enumerate(members) if a in layer] for layer in layers]
    groups = [g for g in groups if g]
    Dc = commanded_shape(sc, commanded, ts)
    out["formation_reference"] = "commanded" if Dc is not None else "planned"
    Dfull = (Dc if Dc is not None else planned_shape(sc, doc, legs, ts - t0))[:, rows]
    if logged is not None:  # where every member logged the offset its controller used: that one
        L = logged[sel][:, rows]
        ok = np.all(np.isfinite(L) | ~M[..., None], axis=(1, 2)) & np.any(np.isfinite(L[..., 0]), axis=1)
        if ok.any():
            Dfull = Dfull.copy()
            Dfull[ok] = np.where(np.isfinite(L[ok]), L[ok], Dfull[ok])
            out["formation_reference"] = "tracker offsets" if ok.all() else f"tracker offsets ({ok.mean():.0%}), " \
                                                                             f"{out['formation_reference']}"
    offs = _offsets(sc, doc)
    Dstat = np.broadcast_to(np.array([offs[a] for a in members]), P.shape)
    for name, D in (("formation_rms_m", Dfull), ("formation_rms_static_m", Dstat)):
        E = np.full(P.shape[:2], np.nan)
        for g in groups:
            X = P[:, g] - D[:, g]
            w = M[:, g].astype(float)[..., None]
            n = np.maximum(w.sum(axis=1, keepdims=True), 1.0)
            c = (X * w).sum(axis=1, keepdims=True) / n
            e = np.hypot(*(X - c).transpose(2, 0, 1))
            E[:, g] = np.where(M[:, g], e, np.nan)
        worst = np.nanmax(np.where(np.isnan(E), -np.inf, E), axis=1)
        below = np.flatnonzero(worst < FORM_TOLERANCE_M)
        start = below[0] if below.size else 0
        vals = E[start:][~np.isnan(E[start:])]
        out[name] = round(float(np.sqrt(np.mean(vals ** 2))), 4) if vals.size else None
        if name == "formation_rms_m":
            out["formed_at_s"] = None if not below.size else round(float(ts[start] - t0), 2)
    return out
