"""Seeded concurrent fuzz of the planner service (issue 13): hostile requests as raw Zenoh gets from several threads
against a router + the stand-in planner and the real (gpmp2) planner on loopback.  Every query must get exactly one
coded answer (a strict tvf.error/1 with a known code other than INTERNAL_ERROR, whose message shows no server path,
or a valid plan reply) and the service must plan a valid request after each batch.  The generators are the ones
``tvf bench fuzz`` runs (server/experiments/fuzz.py)."""
from __future__ import annotations

from pathlib import Path

import pytest

from server.config import Limits
from server.experiments.fuzz import KINDS, TRAVERSAL_FORMS, HostileRequests, check_answer, run_fuzz
from server.planner_service import gpmp2_planner

from conftest import wait_planners  # noqa: E402  (tests/server/conftest.py)

ROOT = Path(__file__).resolve().parents[2]
FORBIDDEN = (str(ROOT), str((ROOT / "maps" / "data").resolve()))


def _report(rep) -> str:
    lines = [f"{rep.bad} bad of {rep.n}; answers {dict(rep.by_label)}"]
    lines += [f"  {k} {key} {p!r}: {lab}: {why}" for k, key, p, lab, why in rep.failures[:15]]
    return "\n".join(lines)


def test_generators_are_seeded_and_cover_every_kind():
    a = [(c.kind, c.key, c.payload) for c in HostileRequests(7).cases(300)]
    b = [(c.kind, c.key, c.payload) for c in HostileRequests(7).cases(300)]
    assert a == b
    assert {k for k, _, _ in a} == set(KINDS)
    assert len(set(TRAVERSAL_FORMS)) == 70


def test_check_answer_refuses_internal_errors_silence_and_double_answers():
    from server.experiments.fuzz import Case

    c = Case("bytes", "tvf/v1/plan", b"x")
    err = b'{"schema":"tvf.error/1","code":299,"name":"INTERNAL_ERROR","message":"boom"}'
    ok = b'{"schema":"tvf.error/1","code":1,"name":"MALFORMED_JSON","message":"bad"}'
    assert check_answer(c, [(False, err, None)], planner_id="p")[1] is not None
    assert check_answer(c, [], planner_id="p")[1] is not None
    assert check_answer(c, [(False, ok, None), (False, ok, None)], planner_id="p")[1] is not None
    assert check_answer(c, [(False, b"Timeout", None)], planner_id="p")[1] is not None
    assert check_answer(c, [(False, ok, None)], planner_id="p") == ("MALFORMED_JSON", None)
    leak = b'{"schema":"tvf.error/1","code":8,"name":"MAP_NOT_FOUND","message":"' + str(ROOT).encode() + b'/x"}'
    assert check_answer(c, [(False, leak, None)], planner_id="p", forbidden=FORBIDDEN)[1] is not None


def test_fuzz_stand_in_planner(make_service, client_session):
    """2,000 hostile requests, 6 threads, batches of 400, against router + stand-in planner."""
    make_service("pfz", limits=Limits(max_timeout_s=10.0, default_timeout_s=5.0), max_pending=32)
    assert wait_planners(client_session, ["pfz"])
    rep = run_fuzz(client_session, planner_id="pfz", n=2000, seed=13, threads=6, batch=400, timeout_s=20.0,
                   plan_timeout_s=5.0, forbidden=FORBIDDEN, oversize_every=40)
    assert rep.bad == 0, _report(rep)
    assert rep.n == 2000 and rep.alive_checks == 5
    assert set(rep.by_kind) == set(KINDS)
    assert "INTERNAL_ERROR" not in rep.by_label
    assert rep.by_label["OK"] > 50  # valid requests and harmless mutations were planned


def test_fuzz_real_planner(make_service, client_session):
    """1,000 hostile requests, 4 threads, against router + the GPMP2 planner (a 3 s budget per request)."""
    make_service("pfr", planner=gpmp2_planner, limits=Limits(max_timeout_s=3.0, default_timeout_s=3.0),
                 max_pending=32)
    assert wait_planners(client_session, ["pfr"])
    rep = run_fuzz(client_session, planner_id="pfr", n=1000, seed=14, threads=4, batch=250, timeout_s=30.0,
                   plan_timeout_s=3.0, forbidden=FORBIDDEN, burst=10, oversize_every=40)
    assert rep.bad == 0, _report(rep)
    assert rep.alive_checks == 4 and "INTERNAL_ERROR" not in rep.by_label
    assert rep.by_label["OK"] > 5


def test_bench_fuzz_small_run():
    """``tvf bench fuzz`` machinery on a short run: a tvf serve subprocess, RSS before/after, the Markdown section."""
    from server.experiments.fuzz import bench

    lines = []
    out = bench(cases=["fake"], n=300, progress=lambda label, f: lines.append((label, f)))
    (row,) = out["rows"]
    assert row["requests"] == 300 and row["bad"] == 0 and row["planner_alive"], row
    assert row["rss_before_mb"] > 0 and row["rss_after_mb"] > 0 and row["requests_per_s"] > 0
    assert out["ok"] and out["markdown"].startswith("## tvf bench fuzz")
    assert lines and lines[-1] == ("fuzz", 1.0)
