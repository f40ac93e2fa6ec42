"""``tvf demo``: the whole system end to end on loopback, as separate processes.

1. ``tvf router`` on ``tcp/127.0.0.1:<free port>``; a planner service (``tvf serve``, GPMP2) and one
   ``tvf track`` per agent of the scenario, all client sessions of that router, all started with the same
   team clock (``--epoch`` = a Unix time, ``--time-scale`` ×8 by default).
2. The demo's own client session waits for the planner and every tracker's liveliness token, then sends
   the planning request (:func:`server.client.plan`).  The planner publishes the leaders' trajectories and
   the roles; the trackers drive: leaders along their trajectories, followers on their formation slots.
3. It watches the published states until every agent holds its final slot (the team goal plus its slot
   offset, within the scenario's ``sim.goal_tolerance``, for ``hold_s`` of team time) or the budget runs out,
   printing a progress line about once a wall second.
4. It stops every process by pid (SIGTERM, wait, SIGKILL after a timeout, wait — no zombies), reads the
   trackers' run logs and writes into ``DIR``: ``summary.json``, ``trajectory.json`` (the plan reply's
   ``tvf.trajectory/1`` document), ``paths.png`` (planned vs driven paths), ``logs/`` (every process's
   output and each tracker's run log).

Summary metrics (``summary.json``)
    ``reached`` every agent held its final slot; ``collisions`` agent–obstacle contacts (body inside an
    obstacle: SDF − radius < 0) plus agent–agent contacts (centres closer than the sum of the radii), counted
    as onsets on every control step of the trackers' logs (agent pairs on a common grid of the control step,
    positions linearly interpolated); ``time_s`` team time from the trajectory's start (t0) until reached;
    ``plan_time_s`` planner solve time; ``min_clearance_m`` smallest body clearance to obstacles along the
    driven paths; ``formation_rms_m`` RMS over agents and the control grid between t0 and reached of
    ``‖(p_i − δ_i(t)) − mean_j (p_j − δ_j(t))‖``, δ_i(t) the time-varying slot offsets followers use
    (:class:`server.tracker.formation.ShapeTransform` on the planned leader spacing);
    ``formation_rms_static_m`` the same with the static offsets (how much the planned shape changes);
    ``wall_time_s`` the demo's wall time.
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

__all__ = ["DemoConfig", "DemoResult", "ManagedProcess", "run_demo", "analyse_logs"]

DEFAULT_SCENARIO = "ch5_gp_case1"
ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True, kw_only=True)
class DemoConfig:
    """Settings of one demo run."""

    out: Path = Path("demo_out")
    """Output folder (created)."""
    scenario: str = DEFAULT_SCENARIO
    """Bundled scenario name (or a path: it is passed to the planner as the request's scenario)."""
    time_scale: float = 8.0
    """[1] simulated seconds per wall second for every tracker; 5–10 keeps the demo well under a minute."""
    rate_hz: float = 40.0
    """[Hz, wall] state publication rate of the trackers."""
    stale_wall_s: float = 0.5
    """[s, wall] neighbour staleness limit (passed to the trackers as team time × time_scale)."""
    planner: str = "gpmp2"
    """``gpmp2`` (the real planner) or ``fake`` (straight lines, for tests)."""
    hold_s: float = 2.0
    """[s, team time] how long every agent must stay on its final slot to count as reached."""
    budget_s: float | None = None
    """[s, wall] driving budget after the plan; None = (planned duration + 40 s) / time_scale + 10 s."""
    ros2: bool = False
    """Planner publishes nav_msgs/Path, trackers nav_msgs/Odometry (ROS 2 CDR on <agent>/plan, <agent>/odom)."""
    start_timeout_s: float = 60.0
    """[s, wall] bound on starting the processes (ready lines, liveliness tokens)."""
    plot: bool = True
    """Write paths.png."""
    verbose: bool = True
    """Print progress lines."""

    def __post_init__(self):
        object.__setattr__(self, "out", Path(self.out))
        if not 0 < float(self.time_scale) <= 50:
            raise ValueError(f"time_scale must be in (0, 50], got {self.time_scale!r}")
        if self.planner not in ("gpmp2", "fake"):
            raise ValueError(f"planner must be gpmp2 or fake, got {self.planner!r}")


@dataclass
class DemoResult:
    summary: dict
    exit_code: int
    files: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- processes
class ManagedProcess:
    """A ``python -m server.cli ...`` child: output to a log file (and a line callback), ended by pid."""

    def __init__(self, name: str, args: list[str], log_dir: Path, *, ready: str | None = None, on_line=None):
        self.name = name
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   PYTHONUNBUFFERED="1")
        self.log_path = log_dir / f"{name}.log"
        self._log = open(self.log_path, "w")
        self.cmd = [sys.executable, "-m", "server.cli", *args]
        self.proc = subprocess.Popen(self.cmd, cwd=str(ROOT), env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.lines: list[str] = []
        self.ready = threading.Event()
        self._pattern = ready
        self._on_line = on_line
        self._reader = threading.Thread(target=self._read, name=f"demo-{name}", daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            self._log.write(line)
            self._log.flush()
            if self._pattern is not None and self._pattern in line:
                self.ready.set()
            if self._on_line is not None:
                self._on_line(self.name, line.rstrip("\n"))

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM, wait up to ``timeout_s``, then SIGKILL and wait (always reaped)."""
        p = self.proc
        if p.poll() is None:
            try:
                p.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                p.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)
        else:
            p.wait(timeout=1)
        self._reader.join(timeout=5)
        try:
            p.stdout.close()
        except Exception:
            pass
        try:
            self._log.close()
        except Exception:
            pass
        return p.returncode


# --------------------------------------------------------------------------- run
def _say(cfg: DemoConfig, msg: str):
    if cfg.verbose:
        print(f"demo: {msg}", flush=True)


def run_demo(cfg: DemoConfig) -> DemoResult:
    """Run the demo (module docstring); returns the summary and the exit code (0 reached without collision)."""
    from maps.scenario import load_scenario
    from server import client
    from server.schema import RobotState
    from server.transport import TransportConfig, endpoint, free_port, open_session

    t_wall0 = time.time()
    out = cfg.out
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    for old in logs.glob("*.json"):
        old.unlink()
    sc = load_scenario(cfg.scenario)
    team = sc.name
    ids = list(sc.ids)
    procs: list[ManagedProcess] = []
    session = None
    summary: dict = {"scenario": sc.name, "team": team, "agents": ids, "time_scale": cfg.time_scale,
                     "reached": False, "collisions": None}
    files = {}
    states: dict[str, RobotState] = {}
    epoch = t0 = reached_at = None
    try:
        port = free_port()
        ep = endpoint(port)
        life = ["--lifetime", "600"]
        router = ManagedProcess("router", ["router", "--listen", ep, *life], logs, ready="listening")
        procs.append(router)
        if not router.ready.wait(cfg.start_timeout_s):
            raise RuntimeError(f"tvf router did not start: {' | '.join(router.lines[-5:])}")
        _say(cfg, f"router pid {router.pid} on {ep}")
        epoch = time.time()
        stale = cfg.stale_wall_s * cfg.time_scale
        serve = ["serve", "--id", "demo_planner", "--connect", ep, "--planner", cfg.planner, *life]
        if cfg.ros2:
            serve.append("--ros2")
        planner = ManagedProcess("planner", serve, logs, ready="ready")
        procs.append(planner)
        trackers = {}
        for a in ids:
            args = ["track", "--agent", a, "--scenario", cfg.scenario, "--team", team, "--connect", ep,
                    "--time-scale", f"{cfg.time_scale:g}", "--epoch", repr(epoch), "--rate", f"{cfg.rate_hz:g}",
                    "--stale", f"{stale:g}", "--log", str(logs / f"{a}.json"), *life]
            if cfg.ros2:
                args.append("--ros2")
            trackers[a] = ManagedProcess(f"track_{a}", args, logs, ready="ready")
            procs.append(trackers[a])
        session = open_session(TransportConfig(mode="client", connect=(ep,)))
        from server.client import LatestFollower, _callback
        from server.keyexpr import Keys

        keys = Keys()

        def on_state(sample):
            try:
                st = RobotState.from_json(sample.payload.to_bytes())
            except Exception:
                return
            states[st.agent] = st

        sub = session.declare_subscriber(keys.all_states, _callback(on_state))
        trajs = LatestFollower(session, keys.team_trajectories(team))
        deadline = time.monotonic() + cfg.start_timeout_s
        for p in [planner, *trackers.values()]:
            if not p.ready.wait(max(0.0, deadline - time.monotonic())):
                raise RuntimeError(f"{p.name} did not start within {cfg.start_timeout_s:.0f} s: "
                                   f"{' | '.join(p.lines[-5:]) or '(no output)'}")
        if not _wait_alive(session, keys, ids, deadline):
            raise RuntimeError("not every tracker's liveliness token became visible")
        _say(cfg, f"planner pid {planner.pid}, trackers {', '.join(f'{a} pid {p.pid}' for a, p in trackers.items())} "
                  f"ready (time scale x{cfg.time_scale:g}, started in {time.time() - t_wall0:.1f} s)")
        # ---- plan
        t_req = time.perf_counter()
        try:
            reply = client.plan({"scenario": cfg.scenario, "team": team, "request_id": "demo"}, 90.0, session=session)
        except client.PlanRejected as exc:
            summary.update(plan_status=exc.name, message=str(exc))
            raise RuntimeError(f"planning failed: {exc}") from None
        rt = time.perf_counter() - t_req
        summary.update(plan_status=reply.status, plan_time_s=reply.solve_time_s, plan_round_trip_s=rt,
                       plan_id=reply.plan_id, roles=dict(reply.roles), planner_id=reply.planner_id,
                       planned_min_clearance_m=reply.min_clearance_m)
        doc = reply.trajectory
        (out / "trajectory.json").write_text(json.dumps(doc, indent=1))
        files["trajectory"] = str(out / "trajectory.json")
        _say(cfg, f"plan {reply.status} by {reply.planner_id} in {reply.solve_time_s:.3f} s "
                  f"(round trip {rt:.2f} s), roles {', '.join(f'{a}={r}' for a, r in reply.roles.items())}")
        trajs.wait_for(lambda d: len(d) >= len(doc["agents"]), 5.0)
        from server.tracker import PlanTrack, TeamClock

        clock = TeamClock(epoch=epoch, scale=cfg.time_scale)
        tracks = {m.role: PlanTrack.of(m, clock) for m in trajs.latest.values() if m.plan_id == reply.plan_id}
        t0 = min((tk.t0 for tk in tracks.values()), default=clock.now())
        t_end = max((tk.t_end for tk in tracks.values()), default=t0)
        targets = _final_targets(sc, reply.roles, doc)
        tol = float(sc.section("sim").get("goal_tolerance", 0.15))
        budget = cfg.budget_s if cfg.budget_s is not None else (t_end - t0 + 40.0) / cfg.time_scale + 10.0
        # ---- drive
        reached_at = None
        since = None
        next_print = time.monotonic()
        end = time.monotonic() + budget
        while time.monotonic() < end:
            time.sleep(0.05)
            now_t = clock.now()
            ok = all(a in states and math.hypot(states[a].x - targets[a][0], states[a].y - targets[a][1]) <= tol
                     for a in ids)
            if ok and now_t >= t_end - 1e-6:
                since = since if since is not None else min(states[a].t for a in ids)
                if now_t - since >= cfg.hold_s:
                    reached_at = since
                    break
            else:
                since = None
            dead = [p.name for p in procs if not p.alive()]
            if dead:
                _say(cfg, f"process(es) ended early: {', '.join(dead)}")
                break
            if time.monotonic() >= next_print:
                next_print += 1.0
                _say(cfg, f"t = {now_t - t0:5.1f} s  " + "  ".join(
                    f"{a} {states[a].mode or '?'} ({states[a].x:.2f}, {states[a].y:.2f})" if a in states else f"{a} -"
                    for a in ids))
        summary["reached"] = reached_at is not None
        summary["time_s"] = None if reached_at is None else reached_at - t0
        summary["planned_duration_s"] = t_end - t0
        summary["goal_tolerance_m"] = tol
        summary["final_positions"] = {a: [round(states[a].x, 4), round(states[a].y, 4)] for a in ids if a in states}
        summary["targets"] = {a: [round(float(v), 4) for v in targets[a]] for a in ids}
        if reached_at is not None:
            _say(cfg, f"every agent holds its final slot (within {tol:g} m) at t = {reached_at - t0:.1f} s")
        else:
            _say(cfg, "the team did not reach its final slots within the budget")
        sub.undeclare()
        trajs.close()
    except Exception as exc:
        summary["error"] = f"{type(exc).__name__}: {exc}"
        _say(cfg, f"error: {exc}")
    finally:
        if session is not None:
            try:
                session.close()
            except Exception:
                pass
        codes = {}
        for p in reversed(procs):  # trackers first (they write their logs), then planner, router
            codes[p.name] = p.stop()
        summary["exit_codes"] = codes
        summary["pids"] = {p.name: p.pid for p in procs}
    # ---- analysis
    try:
        if "plan_id" in summary and t0 is not None:
            met = analyse_logs(sc, logs, ids, roles=summary.get("roles", {}),
                               doc=json.loads((out / "trajectory.json").read_text()),
                               epoch=epoch, scale=cfg.time_scale, window=(t0, reached_at if reached_at is not None else None))
            summary.update(met)
            if cfg.plot:
                from server.plots_demo import plot_demo_paths

                plot_demo_paths(out / "paths.png", sc, logs, ids, doc=json.loads((out / "trajectory.json").read_text()),
                                epoch=epoch, scale=cfg.time_scale, title=_title(summary))
                files["plot"] = str(out / "paths.png")
    except Exception as exc:
        summary.setdefault("error", f"analysis failed: {type(exc).__name__}: {exc}")
    summary = _finish_summary(summary, t_wall0)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    files["summary"] = str(out / "summary.json")
    ok = bool(summary.get("reached")) and summary.get("collisions") == 0 and "error" not in summary
    return DemoResult(summary=summary, exit_code=0 if ok else 1, files=files)


def _title(s: dict) -> str:
    r = "reached" if s.get("reached") else "NOT reached"
    t = f" in {s['time_s']:.1f} s" if s.get("time_s") is not None else ""
    mc = s.get("min_clearance_m")
    return (f"{s['scenario']}: {r}{t}, collisions {s.get('collisions')}, "
            f"min clearance {mc:.3f} m, formation RMS {s.get('formation_rms_m', float('nan')):.3f} m"
            if mc is not None else f"{s['scenario']}: {r}")


def _finish_summary(summary: dict, t_wall0: float) -> dict:
    summary["wall_time_s"] = round(time.time() - t_wall0, 3)
    for k in ("reached", "collisions", "time_s", "plan_time_s", "min_clearance_m", "formation_rms_m"):
        summary.setdefault(k, None)
    return summary


def _wait_alive(session, keys, ids, deadline) -> bool:
    want = set(ids)
    while time.monotonic() < deadline:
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


def _final_targets(sc, roles: dict, doc: dict) -> dict:
    """agent -> [m] final slot: a planned agent its trajectory's end, the others team goal + their slot offset."""
    out = {}
    goal = doc.get("goal") or (list(sc.goals[0]) if sc.goals else None)
    offs = (doc.get("formation") or {}).get("offsets") or {}
    for a in sc.ids:
        e = doc["agents"].get(a)
        if e is not None:
            out[a] = (e["x"][-1], e["y"][-1])
        elif goal is not None and a in offs:
            out[a] = (goal[0] + offs[a][0], goal[1] + offs[a][1])
        else:
            ag = sc.agent(a)
            out[a] = tuple(ag.goals[-1]) if ag.goals else tuple(ag.start[:2])
    return out


# --------------------------------------------------------------------------- analysis
def load_logs(log_dir: Path, ids) -> dict:
    out = {}
    for a in ids:
        p = Path(log_dir) / f"{a}.json"
        if p.is_file():
            out[a] = json.loads(p.read_text())
    return out


def analyse_logs(sc, log_dir: Path, ids, *, roles: dict, doc: dict, epoch: float, scale: float,
                 window: tuple) -> dict:
    """Metrics of the module docstring from the trackers' run logs."""
    from server.schema import AgentTrajectory
    from server.tracker import PlanTrack, ShapeTransform, TeamClock, role_slots
    from server.tracker.formation import is_leader_role, role_number, travel_direction

    logs = load_logs(log_dir, ids)
    missing = [a for a in ids if a not in logs]
    res: dict = {"logs_missing": missing}
    if not logs:
        return res
    coll_obst = 0
    min_clear = math.inf
    for a, lg in logs.items():
        c = np.array(lg["samples"]["clearance"], dtype=float)
        if c.size:
            min_clear = min(min_clear, float(c.min()))
            hit = c < 0
            coll_obst += int(hit[0]) + int(np.count_nonzero(hit[1:] & ~hit[:-1]))
    dt = min(lg["dt"] for lg in logs.values())
    t_lo = max(lg["samples"]["t"][0] for lg in logs.values() if lg["samples"]["t"])
    t_hi = min(lg["samples"]["t"][-1] for lg in logs.values() if lg["samples"]["t"])
    grid = np.arange(t_lo, t_hi, dt) if t_hi > t_lo else np.zeros(0)
    pos = {}
    for a, lg in logs.items():
        s = lg["samples"]
        t = np.asarray(s["t"], dtype=float)
        pos[a] = np.stack((np.interp(grid, t, s["x"]), np.interp(grid, t, s["y"])), axis=1)
    agents = [a for a in ids if a in pos]
    coll_agent = 0
    min_sep = math.inf
    for i, a in enumerate(agents):
        for b in agents[i + 1:]:
            if not grid.size:
                continue
            ra, rb = logs[a]["radius"], logs[b]["radius"]
            sep = np.hypot(*(pos[a] - pos[b]).T) - ra - rb
            min_sep = min(min_sep, float(sep.min()))
            hit = sep < 0
            coll_agent += int(hit[0]) + int(np.count_nonzero(hit[1:] & ~hit[:-1]))
    res.update(collisions=coll_obst + coll_agent, collisions_obstacle=coll_obst, collisions_agent=coll_agent,
               min_clearance_m=None if not math.isfinite(min_clear) else min_clear,
               min_separation_m=None if not math.isfinite(min_sep) else min_sep)
    # formation error on the time-varying and on the static offsets
    slots = role_slots(sc)
    offs = {s: (float(o[0]), float(o[1])) for s, o in sc.formation.offsets.items()} if sc.formation is not None else {}
    clock = TeamClock(epoch=epoch, scale=scale)
    tracks = {}
    for a, e in doc.get("agents", {}).items():
        stamp = None
        for ev in logs.get(a, {}).get("events", []):
            if ev.get("event") == "trajectory" and ev.get("of") == a:
                stamp = ev.get("t0")
        if stamp is None:
            continue
        m = AgentTrajectory.from_entry(e, team="t", agent=a, plan_id="p", planner_id="p", stamp=0.0, t0=stamp)
        tracks[e.get("role")] = PlanTrack.of(m, clock)
    members = [a for a in agents if roles.get(a) in slots]
    t0, t1 = window
    if members and grid.size and t0 is not None:
        sel = (grid >= t0) & (grid <= (t1 if t1 is not None else grid[-1]))
        lead = sorted((r for r in tracks if is_leader_role(r) and r in slots), key=role_number)
        shape = None
        if len(lead) >= 2:
            shape = ShapeTransform(tracks[lead[0]], tracks[lead[1]], offs[slots[lead[0]]], offs[slots[lead[1]]],
                                   forward=travel_direction(sc))
        for name, use in (("formation_rms_m", shape), ("formation_rms_static_m", None)):
            errs = []
            for k in np.flatnonzero(sel):
                t = grid[k]
                q = []
                for a in members:
                    o = offs[slots[roles[a]]]
                    if use is not None:
                        o = use.offset(o, t)
                    q.append(pos[a][k] - np.asarray(o))
                q = np.array(q)
                errs.append(np.sum((q - q.mean(axis=0)) ** 2, axis=1))
            res[name] = float(np.sqrt(np.mean(np.concatenate(errs)))) if errs else None
    res["tracker_stats"] = {a: lg["stats"] for a, lg in logs.items()}
    return res
