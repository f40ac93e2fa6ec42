"""RoleManager.check: an agent that disappears is reassigned after its grace; everyone vanishing at once is this
tracker's own link (or a router restart), not the team, and reassigns nothing."""
from __future__ import annotations

import time
from types import SimpleNamespace as NS

from server.role_manager import RoleManager
from server.schema import RoleAssignment


def _manager(alive_sets):
    events = []
    roles = RoleAssignment(team="t", plan_id="p", planner_id="pa", stamp=1.0, roles={"r1": "L1", "r2": "L2", "r3": "F1",
                                                                                      "r4": "F2"}, leaders=("r1", "r2"))
    tr = NS(agent="r1", current_roles=lambda: roles, scenario=NS(ids=("r1", "r2", "r3", "r4")),
            note_event=lambda kind, **kw: events.append(kind))  # the part of RoleHost that check() uses
    rm = RoleManager(tr, grace_s=0.05)
    seq = iter(alive_sets)
    rm.alive = lambda timeout_s=0.5: next(seq)
    calls = []
    rm.reassign = lambda cur, alive: calls.append(set(alive)) or "reassigned"
    return rm, events, calls


def test_everyone_vanishing_at_once_is_a_link_down_not_a_reassignment():
    everyone = {"r1", "r2", "r3", "r4"}
    rm, events, calls = _manager([everyone, {"r1"}, {"r1"}, {"r1"}, everyone])
    assert rm.check() is None              # all seen
    for _ in range(3):
        time.sleep(0.06)                   # well past the grace
        assert rm.check() is None          # only this tracker is visible: its link is down
    assert calls == [] and events == ["link_down"]  # reported once
    assert rm.check() is None and not rm._link_down  # back: nobody gone


def test_one_agent_gone_past_its_grace_is_reassigned():
    everyone = {"r1", "r2", "r3", "r4"}
    rm, events, calls = _manager([everyone, everyone - {"r3"}, everyone - {"r3"}])
    assert rm.check() is None
    assert rm.check() is None              # gone, but within the grace
    time.sleep(0.06)
    assert rm.check() == "reassigned" and calls == [everyone - {"r3"}]
    assert "link_down" not in events
