"""Zenoh planner service benchmarks (loopback only): request overhead and concurrent requests.

* Overhead: ``server.client.plan`` round trip minus the planner's solve time, with the zero-time
  straight-line planner (``tvf serve --planner fake``) in its own process and an in-process router;
  also the raw query round trip (one ``get``, no discovery/fail-over logic) and the service-side time.
* Concurrency: 20 requests at once from 20 threads (one client session) to one planner and to two
  planners; every request must be answered (counts reported), wall time of the burst.

Every session is loopback (tcp/127.0.0.1, scouting off); every started process is ended by its pid.
"""
from __future__ import annotations

import os
from collections import Counter
import statistics
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from bench.timing import fmt_time, md_table

ROOT = Path(__file__).resolve().parents[1]
N_OVERHEAD = 200
N_CONCURRENT = 20
ROUNDS = 5


def _spawn_planner(endpoint: str, planner_id: str, workers: int = 2) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--id", planner_id, "--connect", endpoint,
                          "--planner", "fake", "--workers", str(workers), "--lifetime", "600"],
                         cwd=str(ROOT), env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    ready = threading.Event()
    threading.Thread(target=lambda: (p.stdout.readline(), ready.set()), daemon=True).start()
    if not ready.wait(30):
        _stop(p)
        raise RuntimeError(f"planner {planner_id} did not start")
    return p


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=10)
    if p.stdout:
        p.stdout.close()


def _wait_planners(session, ids, timeout_s=30.0):
    from server.client import list_planners

    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if set(ids) <= set(list_planners(session, timeout_s=0.5)):
            return
        time.sleep(0.05)
    raise RuntimeError(f"planners {ids} not visible")


def _burst(session, n: int) -> tuple[int, int, float, Counter]:
    from collections import Counter

    from server import client

    def one(i):
        try:
            return client.plan({"scenario": "ch5_gp_case1", "request_id": f"b{i}"}, 30, session=session).planner_id
        except Exception as exc:  # counted as lost
            return f"ERR {type(exc).__name__}"
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=n) as ex:
        ids = list(ex.map(one, range(n)))
    wall = time.perf_counter() - t0
    ok = sum(1 for x in ids if not x.startswith("ERR"))
    return ok, n - ok, wall, Counter(ids)


def run() -> str:
    from server import client
    from server.router import Router
    from server.schema import PlanRequest
    from server.transport import TransportConfig, endpoint, free_port, open_session

    ep = endpoint(free_port())
    procs = []
    out = ["## Zenoh planner service (loopback)\n",
           "Router in the benchmark process, planner services as `tvf serve --planner fake` subprocesses "
           "(zero-time straight-line planner), client session in the benchmark process; ch5_gp_case1 "
           "(4 agents, 50 support states each, reply ≈ 17 kB with the trajectory document).\n"]
    with Router((ep,)):
        s = open_session(TransportConfig(mode="client", connect=(ep,)))
        try:
            procs.append(_spawn_planner(ep, "bench_a"))
            _wait_planners(s, ["bench_a"])
            body = PlanRequest.from_dict({"schema": PlanRequest.SCHEMA, "scenario": "ch5_gp_case1"}).to_json()
            for _ in range(10):  # warm-up (scenario cache, imports)
                client.plan("ch5_gp_case1", 10, session=s)
            rt, ovh, svc = [], [], []
            for _ in range(N_OVERHEAD):
                t0 = time.perf_counter()
                rep = client.plan("ch5_gp_case1", 10, session=s)
                dt = time.perf_counter() - t0
                rt.append(dt)
                ovh.append(dt - rep.solve_time_s)
                svc.append(rep.service_time_s - rep.solve_time_s)
            raw = []
            for _ in range(N_OVERHEAD):
                t0 = time.perf_counter()
                replies = list(s.get("tvf/v1/planners/bench_a/plan", payload=body, timeout=10))
                raw.append(time.perf_counter() - t0)
                assert replies and replies[0].ok is not None
            small = PlanRequest.from_dict({"schema": PlanRequest.SCHEMA, "scenario": "ch5_gp_case1",
                                           "options": {"include_trajectory": False, "publish": False}})
            ovh_small = []
            for _ in range(N_OVERHEAD):
                t0 = time.perf_counter()
                rep = client.plan(small, 10, session=s)
                ovh_small.append(time.perf_counter() - t0 - rep.solve_time_s)
            med = statistics.median
            q90 = lambda xs: sorted(xs)[int(0.9 * len(xs))]  # noqa: E731
            goal = "met" if med(ovh) <= 5e-3 else "NOT met"
            out.append(f"### Request overhead ({N_OVERHEAD} sequential requests; goal ≤ 5 ms median: {goal})\n")
            out.append(md_table(["measure", "median", "p90"], [
                ["client.plan round trip − solve time (full reply)", fmt_time(med(ovh)), fmt_time(q90(ovh))],
                ["client.plan round trip − solve time (no trajectory, no publish)", fmt_time(med(ovh_small)),
                 fmt_time(q90(ovh_small))],
                ["raw zenoh get round trip (full reply, incl. service work)", fmt_time(med(raw)), fmt_time(q90(raw))],
                ["service-side time − solve time (parse, scenario, reply, publish)", fmt_time(med(svc)),
                 fmt_time(q90(svc))],
                ["client.plan round trip", fmt_time(med(rt)), fmt_time(q90(rt))],
            ]))
            rows = []
            for n_planners in (1, 2):
                if n_planners == 2:
                    procs.append(_spawn_planner(ep, "bench_b"))
                    _wait_planners(s, ["bench_a", "bench_b"])
                tot_ok = tot_lost = 0
                walls, split = [], Counter()
                for _ in range(ROUNDS):
                    ok, lost, wall, ids = _burst(s, N_CONCURRENT)
                    tot_ok, tot_lost = tot_ok + ok, tot_lost + lost
                    walls.append(wall)
                    split.update(ids)
                rows.append([n_planners, f"{ROUNDS} × {N_CONCURRENT}", tot_ok, tot_lost, fmt_time(med(walls)),
                             ", ".join(f"{k}: {v}" for k, v in sorted(split.items()))])
            out.append(f"\n### {N_CONCURRENT} concurrent requests (2 worker threads per planner)\n")
            out.append(md_table(["planners", "requests", "answered", "lost", "burst wall time (median)",
                                 "answered by"], rows))
        finally:
            for p in procs:
                _stop(p)
            s.close()
    out.append(trackers_section())
    return "\n".join(out)




# --------------------------------------------------------------------------- 50 simulated trackers
N_TRACKERS = 50
TRACKERS_PER_PROCESS = 10
TRACKER_RATE_HZ = 20.0
TRACKER_DURATION_S = 10.0


def _tracker_scenario(path: Path, n: int) -> None:
    import yaml

    cols = 10
    team = [{"id": f"b{i:02d}", "type": "burger", "start": [1.0 + 1.5 * (i % cols), 1.0 + 1.5 * (i // cols), 0.0]}
            for i in range(n)]
    doc = {"schema": "tvf.scenario/1", "name": "bench_trackers",
           "world": {"bounds": [0, 0, 1.5 * cols + 1, 1.5 * (n // cols + 1) + 1], "resolution": 0.1, "obstacles": []},
           "team": team}
    path.write_text(yaml.safe_dump(doc))


def run_trackers(n: int = N_TRACKERS, per_process: int = TRACKERS_PER_PROCESS, rate_hz: float = TRACKER_RATE_HZ,
                 duration_s: float = TRACKER_DURATION_S, peer_states: bool = False) -> dict:
    """``n`` full trackers (server.tracker.Tracker: own client session, simulated plant, TSMC + LiDAR APF loop at
    dt = 0.02 s, real time) hosted ``per_process`` per process (``python -m server.tracker.host``, one thread per
    tracker), each publishing exactly ``rate_hz × duration_s`` states; a subscriber in the benchmark process
    (behind the same router) counts them per agent.  Returns counts, rates and latencies."""
    import json
    import tempfile

    from server.keyexpr import Keys
    from server.router import Router
    from server.schema import RobotState
    from server.transport import TransportConfig, endpoint, free_port, open_session

    count = int(round(rate_hz * duration_s))
    keys = Keys()
    got: list = []
    with tempfile.TemporaryDirectory() as tmp:
        scen = Path(tmp) / "bench_trackers.yaml"
        _tracker_scenario(scen, n)
        ep = endpoint(free_port())
        root = Path(__file__).resolve().parents[1]
        env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        with Router((ep,)):
            s = open_session(TransportConfig(mode="client", connect=(ep,)))
            sub = s.declare_subscriber(keys.all_states, lambda smp: got.append((time.time(), smp.payload.to_bytes())))
            procs = []
            try:
                ids = [f"b{i:02d}" for i in range(n)]
                for k in range(0, n, per_process):
                    cmd = [sys.executable, "-m", "server.tracker.host", "--agents", ",".join(ids[k:k + per_process]),
                           "--scenario", str(scen), "--connect", ep, "--rate", f"{rate_hz:g}", "--count", str(count),
                           "--wait-go", "--lifetime", f"{duration_s * 3 + 30:g}"]
                    if peer_states:
                        cmd.append("--peer-states")
                    procs.append(subprocess.Popen(cmd, cwd=str(root), env=env, stdin=subprocess.PIPE,
                                                  stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True))
                for p in procs:  # bounded: a host that does not start fails the benchmark
                    line = _readline_within(p, 60.0)
                    if not line.startswith("ready"):
                        raise RuntimeError(f"tracker host did not start: {line!r}")
                t_go = time.time()
                for p in procs:
                    p.stdin.write("go\n")
                    p.stdin.flush()
                reports = []
                for p in procs:
                    out, _ = p.communicate(timeout=duration_s * 3 + 60)
                    reports.append(json.loads(out.strip().splitlines()[-1]))
                t_done = time.time()
                time.sleep(0.5)  # in flight
            finally:
                for p in procs:
                    if p.poll() is None:
                        p.kill()
                        p.wait(timeout=10)
                sub.undeclare()
                s.close()
    sent = {a: c for r in reports for a, c in r["sent"].items()}
    lag = max(v for r in reports for v in r["max_lag_s"].values())
    late = sum(v for r in reports for v in r.get("late", {}).values())
    per: dict = {}
    lat = []
    dup = 0
    for t_recv, raw in got:
        m = RobotState.from_json(raw)
        per.setdefault(m.agent, []).append((t_recv, m.t))
        lat.append(t_recv - m.stamp)
    rates = []
    dup = len(got) - len({raw for _, raw in got})  # identical payloads (a stamp is unique per publication)
    for a, xs in per.items():
        if len(xs) > 1:
            rates.append((len(xs) - 1) / (xs[-1][0] - xs[0][0]))
    lost = sum(max(0, sent[a] - len(per.get(a, []))) for a in sent)
    lat.sort()
    q = lambda p: lat[min(len(lat) - 1, int(p * len(lat)))] if lat else float("nan")  # noqa: E731
    return {"trackers": n, "processes": len(procs), "per_process": per_process, "count_each": count,
            "sent": sum(sent.values()), "received": len(got), "lost": lost, "duplicates": dup,
            "rate_min": min(rates) if rates else 0.0, "rate_median": statistics.median(rates) if rates else 0.0,
            "latency_p50": q(0.5), "latency_p99": q(0.99), "latency_max": lat[-1] if lat else float("nan"),
            "wall_s": t_done - t_go, "max_lag_s": lag, "late_publications": late, "peer_states": peer_states}


def _readline_within(p, timeout_s: float) -> str:
    box = []
    th = threading.Thread(target=lambda: box.append(p.stdout.readline()), daemon=True)
    th.start()
    th.join(timeout_s)
    return box[0] if box else ""


def trackers_section() -> str:
    """The Markdown section of the 50-tracker benchmark (states only, and with every tracker subscribed to
    every state)."""
    rows = []
    for peer in (False, True):
        r = run_trackers(peer_states=peer)
        ok = "yes" if r["lost"] == 0 and r["duplicates"] == 0 else "NO"
        rows.append([f"{r['trackers']} ({r['processes']} × {r['per_process']})",
                     "every state (full mesh)" if peer else "none (publish only)",
                     f"{r['sent']}", f"{r['received']}", f"{r['lost']}", ok,
                     f"{r['rate_median']:.2f} / {r['rate_min']:.2f}",
                     f"{fmt_time(r['latency_p50'])} / {fmt_time(r['latency_p99'])} / {fmt_time(r['latency_max'])}",
                     f"{r['max_lag_s'] * 1e3:.0f} ms", f"{r['late_publications']}", f"{r['wall_s']:.1f} s"])
    return ("\n### 50 simulated trackers, 20 Hz for 10 s\n\n"
            "Full `server.tracker.Tracker`s (own client session each, simulated unicycle, TSMC + LiDAR APF loop at "
            "dt = 0.02 s in real time, state JSON ≈ 300 B) hosted 10 per process (`python -m server.tracker.host`, "
            "one thread per tracker), all behind one `tvf router`-style router in the benchmark process; each "
            "tracker publishes exactly 200 states (congestion control BLOCK); a subscriber in the benchmark "
            "process counts them per agent.  Latency = receive time − the state's publication stamp.  Lag = the "
            "largest amount a tracker's control loop woke up late (real time: wall = team time).  A publication more "
            "than one period late moves the schedule on (no burst), so the rate drops below 20 Hz when the machine "
            "cannot keep up.\n\n"
            + md_table(["trackers", "each tracker receives", "sent", "received", "lost", "none lost",
                        "rate per tracker Hz (median / min)", "latency p50 / p99 / max", "max loop lag",
                        "publications > 1 period late (skipped ahead)", "wall time for 200 each"], rows))


if __name__ == "__main__":  # pragma: no cover
    print(run())
