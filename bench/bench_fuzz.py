"""``tvf bench fuzz`` as a BENCHMARKS.md section: hostile requests against ``tvf serve`` (loopback only).

The stand-in planner gets 100,000 seeded hostile requests, the real (GPMP2) planner 3,000
(:func:`server.experiments.fuzz.bench`); requests per second, answers by code, bad answers (none allowed) and
the planner process's RSS before and after.
"""
from __future__ import annotations


def run() -> str:
    from server.experiments.fuzz import bench

    return bench(seed=0)["markdown"]
