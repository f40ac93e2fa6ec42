"""Closing a tracker is bounded: the run log is written first, and Zenoh gets a bounded time to let go.

A tracker whose session hung in a router exchange after a neighbour was SIGKILLed once outlived the demo's 10 s
SIGTERM grace (tests/server/test_demo_pipeline.py::test_tracker_killed_in_the_gap_ends_in_a_clear_summary); the
record must be on disk whatever Zenoh does, and the process must be able to exit without waiting for it."""
from __future__ import annotations

import json
import threading
from types import SimpleNamespace as NS

from server.tracker.core import Tracker, bounded


def test_bounded_reports_whether_the_call_finished():
    release = threading.Event()
    assert bounded(lambda: None, 1.0) is True
    assert bounded(lambda: 1 / 0, 1.0) is True  # raised in time: finished (errors while closing are not fatal)
    assert bounded(lambda: release.wait(30.0), 0.2) is False  # still running after 0.2 s
    release.set()


def test_close_writes_the_log_before_zenoh_and_reports_a_hang(tmp_path):
    release = threading.Event()
    calls = []
    log = tmp_path / "logs" / "r1.json"

    def hang():
        calls.append("undeclare")
        assert log.exists()  # the record is on disk before any Zenoh call
        release.wait(30.0)

    fake = NS(closed=False, agent="r1", config=NS(log_path=str(log)),
              log_document=lambda: {"schema": "tvf.tracker_log/1", "agent": "r1"}, _undeclare_all=hang)
    try:
        assert Tracker.close(fake, timeout_s=0.3) is False
        assert calls == ["undeclare"] and fake.closed
        assert json.loads(log.read_text())["agent"] == "r1"
        assert Tracker.close(fake, timeout_s=0.3) is True  # closing twice is a no-op
    finally:
        release.set()
