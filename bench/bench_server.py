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
    return "\n".join(out)




if __name__ == "__main__":  # pragma: no cover
    print(run())
