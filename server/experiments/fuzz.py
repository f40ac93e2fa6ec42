"""Hostile requests against a planner service over raw Zenoh gets (``tvf bench fuzz``, tests/server/test_service_fuzz.py).

:class:`HostileRequests` makes a seeded stream of :class:`Case` (key, payload) from these generators:

==============  ==========================================================================================
kind            what it sends
==============  ==========================================================================================
``bytes``       random bytes (0–2 kB), random UTF-8 text, control characters
``truncated``   a valid request's JSON cut at a random byte
``nested``      arrays / objects nested 40–200 000 deep, alone or inside ``inline`` / ``options.planner``
``wrong_type``  a valid request with one field (top level, options, inline world/team) of another JSON type
``huge_number`` numbers at or beyond the float range: ``1e999``, 10**400, 4,400-digit integers, 2**63,
                5e-324, -0.0, ``NaN`` literals, in timeouts, planner parameters, bounds, resolutions, starts
``oversize``    the size limit ± 1 byte, and cheap documents that cost a lot (many obstacles, huge grids,
                many agents, support states, check_inter, legs)
``traversal``   scenario / ``world.map`` references in 70 forms: ``../``, absolute, ``~``, NUL, lone
                surrogates, 300-byte components, ``/proc``, ``/dev/zero``, FIFOs' usual places, URL-encoded
``mutation``    a valid request with 1–4 random edits (keys dropped or added, numbers scaled, ids changed,
                random planner parameters with random values, schema versions)
``wildcard``    a valid or hostile request on ``<p>/*/<id>/plan``, ``**/<id>/plan``, ``<p>/planners/*/plan``,
                ``<p>/**``
``burst``       a valid request marked to be sent in a burst of concurrent queries (SERVICE_BUSY allowed)
==============  ==========================================================================================

:func:`check_answer` accepts a query's replies when exactly one of them is the planner's answer — a strict
``tvf.error/1`` whose code is a known one other than INTERNAL_ERROR (and whose message names no server
folder), or a valid ``tvf.plan_reply/1`` — and every other reply (wildcards also reach the late-joiner
cache) is a valid tvf message.  :func:`run_fuzz` sends cases from several threads at once, in batches, and
after each batch checks that the service still plans a valid request; :func:`bench` runs it against
``tvf serve`` subprocesses behind an in-process router (loopback only) and reports requests per second and
the planner process's RSS before and after.
"""
from __future__ import annotations

import copy
import json
import os
import random
import subprocess
import sys
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Case", "HostileRequests", "KINDS", "check_answer", "run_fuzz", "FuzzReport", "valid_request", "bench",
           "TRAVERSAL_FORMS", "md_section"]

KINDS = ("bytes", "truncated", "nested", "wrong_type", "huge_number", "oversize", "traversal", "mutation", "wildcard",
         "burst")
REQ = "tvf.plan_request/1"
PLAN_REPLY = "tvf.plan_reply/1"
ERROR = "tvf.error/1"

TRAVERSAL_FORMS = (
    "../../../../../../etc/passwd", "../../../../../../etc/passwd.yaml", "/etc/passwd", "/etc/passwd.yaml",
    "/etc/hosts.yml", "/etc/shadow.json", "~/.ssh/id_rsa.yaml", "~root/.bashrc.yaml", "..", "../", "../..",
    "./../x.yaml", ".../.../x.yaml", "....//....//etc/passwd.yaml", "..\\..\\windows\\win.ini.yaml",
    "%2e%2e%2f%2e%2e%2fetc%2fpasswd.yaml", "..%252f..%252fetc%252fpasswd.yaml", "/proc/self/environ.yaml",
    "/proc/self/environ", "/proc/self/cmdline.yml", "/proc/self/fd/0.yaml", "/dev/zero.yaml", "/dev/zero",
    "/dev/random.yaml", "/dev/stdin.yaml", "/dev/tty.yaml", "/dev/null.yaml", "/tmp/fifo.yaml",
    "/sys/kernel/notes.yaml", "file:///etc/passwd.yaml", "http://127.0.0.1:1/x.yaml", "scenarios/../../x.yaml",
    "maps/../../../../etc/passwd.yaml", "ch5_gp_case1/../../../../etc/passwd.yaml", "ch5_gp_case1.yaml/..",
    "scenarios/ch5_gp_case1.yaml", "maps/arena5.yaml", "arena5", "arena5.yaml", "../maps/arena5.yaml",
    "a" * 300 + ".yaml", "a/" * 600 + "x.yaml", "b" * 256, "x\x00.yaml", "\x00", "\ud800.yaml", "\udfff",
    "x\ud83d.yaml", "é" * 200 + ".yaml", "\u202e.yaml", "con.yaml", ".yaml", ".json",
    " .yaml", "\n.yaml", "\t/etc/passwd.yaml", "/", "//", "///etc//passwd.yaml", "/./etc/./passwd.yaml",
    "/etc/../etc/passwd.yaml", "/root/.profile.yaml", "/var/log/syslog.yaml", ".git/config.yaml",
    "../../../../../../../../../../../../../../../../etc/passwd.yaml", "$(id).yaml", "`id`.yaml", "*.yaml",
    "?.yaml", "[a-z].yaml",
)
"""Path forms of the traversal generator (70)."""
assert len(TRAVERSAL_FORMS) == 70

_PARAMS = {  # planner parameter names with generators of hostile values
    "n_support": lambda r: r.choice([0, 1, 2, 3, 10, 400, 4001, 20_000, 2 ** 31, 2 ** 63, -5, 2.5, "50", None]),
    "check_inter": lambda r: r.choice([0, 5, 50, 51, 10 ** 5, 2 ** 53, -1, 1.5, "x"]),
    "max_iterations": lambda r: r.choice([1, 3, 10_000, 10_001, 2 ** 63, 0, -1, 2.0]),
    "total_time": lambda r: r.choice([1e-300, 1e300, 1e-2, 5.0, 1e6, 1e7, 0, -1, "x", None]),
    "epsilon": lambda r: r.choice([0.0, 0.1, 10.0, 1e300, -1.0, "x"]),
    "qc": lambda r: r.choice([1e-12, 1e-3, 1e3, 1e300, 0, -1]),
    "time_budget_s": lambda r: r.choice([1e-9, 0.01, 1.0, 1e300, 0, -1]),
    "max_support": lambda r: r.choice([2, 50, 400, 20_000, 20_001, 2 ** 40]),
    "initialisation": lambda r: r.choice(["route", "gp_mean", "constant_velocity", "bogus", 3]),
    "optimizer": lambda r: r.choice(["gauss_newton", "dogleg", "bogus", None]),
    "route_candidates": lambda r: r.choice([1, 10, 11, 10 ** 6]),
    "dense_check_step": lambda r: r.choice([1e-4, 1e-5, 10.0, 1e300]),
    "sigma_obs": lambda r: r.choice([1e-6, 1e-7, 10.0, 1e300]),
    "use_separation": lambda r: r.choice([True, False, "yes", 1]),
    "bogus_param": lambda r: 1,
}
_HUGE = ("1e999", "-1e999", "1" + "0" * 400, "-" + "9" * 4400, "9" * 320, str(2 ** 63), str(2 ** 1024), "5e-324",
         "-0.0", "NaN", "Infinity", "-Infinity", "1e308", "1.7976931348623157e308", "0.0", "1e-320")


def inline_scenario(n: int = 2, *, res: float = 0.1) -> dict:
    """A small valid inline scenario (a 4 m square, one circle, ``n`` burgers in a formation)."""
    team = [{"id": f"a{i + 1}", "type": "burger", "start": [0.5, 0.5 + 0.5 * i]} for i in range(n)]
    return {"schema": "tvf.scenario/1", "name": "fuzz_tiny",
            "world": {"bounds": [0, 0, 4, 4], "resolution": res,
                      "obstacles": [{"type": "circle", "center": [2.0, 2.0], "radius": 0.4}]},
            "team": team, "goals": [[3.3, 3.3]],
            "formation": {"offsets": {t["id"]: [0.0, -0.5 * i] for i, t in enumerate(team)}}}


def valid_request(kind: str = "inline", *, timeout_s: float = 5.0) -> dict:
    """A cheap valid request: ``inline`` (the tiny scenario, n_support 12, at most 15 iterations) or
    ``bundled`` (ch5_gp_case1, n_support 20)."""
    opts = {"timeout_s": timeout_s, "planner": {"n_support": 12, "max_iterations": 15}}
    if kind == "bundled":
        return {"schema": REQ, "scenario": "ch5_gp_case1",
                "options": {"timeout_s": timeout_s, "planner": {"n_support": 20, "max_iterations": 15}}}
    return {"schema": REQ, "inline": inline_scenario(), "options": opts}


@dataclass(frozen=True)
class Case:
    kind: str
    key: str
    payload: bytes
    wildcard: bool = False
    """the key is a wildcard expression: other queryables (the late-joiner cache) may answer too."""


class HostileRequests:
    """Seeded generator of :class:`Case` for a planner ``planner_id`` under ``prefix``."""

    def __init__(self, seed: int, *, prefix: str = "tvf/v1", planner_id: str = "pfuzz",
                 max_request_bytes: int = 1 << 20, kinds=KINDS, timeout_s: float = 5.0, oversize_every: int = 50):
        self.r = random.Random(seed)
        self.prefix, self.pid = prefix, planner_id
        self.max_bytes = max_request_bytes
        self.kinds = tuple(kinds)
        self.timeout_s = timeout_s
        self.oversize_every = oversize_every
        self._n = 0

    # ---- helpers
    def _key(self) -> str:
        r = self.r.random()
        if r < 0.5:
            return f"{self.prefix}/planners/{self.pid}/plan"
        return f"{self.prefix}/plan"

    def _valid(self) -> dict:
        return valid_request(self.r.choice(["inline", "inline", "bundled"]), timeout_s=self.timeout_s)

    def _dump(self, d) -> bytes:
        return json.dumps(d, ensure_ascii=self.r.random() < 0.5, allow_nan=True).encode("utf-8", "surrogatepass")

    def _paths(self, d, prefix=()):
        """Every (path tuple) into a nested dict/list document."""
        out = [prefix]
        if isinstance(d, dict):
            for k, v in d.items():
                out += self._paths(v, prefix + (k,))
        elif isinstance(d, list):
            for i, v in enumerate(d[:6]):
                out += self._paths(v, prefix + (i,))
        return out

    @staticmethod
    def _set(d, path, value):
        cur = d
        for p in path[:-1]:
            cur = cur[p]
        cur[path[-1]] = value

    def _wrong(self):
        return self.r.choice([None, True, False, 0, -1, 3.5, "", "x" * self.r.randint(1, 80), [], [1, 2], {}, {"a": 1},
                              [[1, 2], [3]], "ch5_gp_case1", {"schema": REQ}, "\u0000", "\ud800"])

    # ---- generators
    def g_bytes(self) -> bytes:
        r = self.r.random()
        n = self.r.randint(0, 2000)
        if r < 0.4:
            return os.urandom(0) if n == 0 else bytes(self.r.getrandbits(8) for _ in range(n))
        if r < 0.7:
            return "".join(chr(self.r.randint(1, 0x2FFF)) for _ in range(n)).encode("utf-8", "surrogatepass")
        return self.r.choice([b"", b"null", b"true", b"0", b"[]", b"{}", b'"x"', b"{" * 3, b"\xef\xbb\xbf{}",
                              b'{"schema": "tvf.plan_request/1"}', b'{"schema": "tvf.plan_request/1", "scenario": 1}',
                              b"\x00" * 64, b'{"a":1,"a":2}'])

    def g_truncated(self) -> bytes:
        b = self._dump(self._valid())
        return b[: self.r.randint(0, max(0, len(b) - 1))]

    def g_nested(self) -> bytes:
        depth = self.r.choice([40, 100, 1000, 10_000, 100_000, 200_000])
        inner = ("[" * depth + "]" * depth) if self.r.random() < 0.5 else ('{"a":' * depth + "1" + "}" * depth)
        where = self.r.random()
        if where < 0.3:
            return inner.encode()
        if where < 0.6:
            return (f'{{"schema":"{REQ}","inline":' + inner + "}").encode()
        return (f'{{"schema":"{REQ}","scenario":"ch5_gp_case1","options":{{"planner":{{"x":' + inner + "}}}").encode()

    def g_wrong_type(self) -> bytes:
        d = self._valid()
        paths = [p for p in self._paths(d) if p]
        self._set(d, self.r.choice(paths), self._wrong())
        return self._dump(d)

    def g_huge_number(self) -> bytes:
        d = self._valid()
        nums = [p for p in self._paths(d) if p and isinstance(self._get(d, p), (int, float))
                and not isinstance(self._get(d, p), bool)]
        extra = [("options", "timeout_s"), ("options", "t0"), ("options", "planner", "total_time"),
                 ("options", "planner", "n_support"), ("options", "planner", "check_inter")]
        path = self.r.choice(nums + extra)
        marker = 987654321.123
        try:
            self._set(d, path, marker)
        except (KeyError, IndexError, TypeError, AttributeError):
            return self._dump(d)
        text = self._dump(d).decode("utf-8", "surrogatepass")
        return text.replace(repr(marker), self.r.choice(_HUGE), 1).encode("utf-8", "surrogatepass")

    @staticmethod
    def _get(d, path):
        cur = d
        for p in path:
            cur = cur[p]
        return cur

    def g_oversize(self) -> bytes:
        r = self.r.random()
        if r < 0.25 and self._n % self.oversize_every == 0:  # the size limit itself (large payloads: rarely)
            d = self._valid()
            d["request_id"] = "pad"
            base = len(self._dump({**d, "options": {**d["options"], "planner": {**d["options"]["planner"],
                                                                                  "pad": ""}}}))
            size = self.max_bytes + self.r.choice([-1, 0, 1, 100])
            d["options"]["planner"]["pad"] = "x" * max(0, size - base)
            return self._dump(d)
        sc = inline_scenario()
        c = self.r.randint(0, 9)
        if c == 0:  # many circles
            sc["world"]["obstacles"] = [{"type": "circle", "center": [self.r.uniform(0, 4), self.r.uniform(0, 4)],
                                         "radius": 0.01} for _ in range(self.r.choice([1001, 5000, 15000]))]
        elif c == 1:  # a huge polygon
            k = self.r.choice([3000, 12000, 40000])
            sc["world"]["obstacles"] = [{"type": "polygon", "vertices": [[3.5 + 0.1 * ((-1) ** i) * (i / k), 0.1 + 3 * i / k]
                                                                         for i in range(k)]}]
        elif c == 2:  # a huge field
            sc["world"]["bounds"] = [0, 0, self.r.choice([1e3, 1e5, 1e9, 1e300]), 4]
            sc["world"]["resolution"] = self.r.choice([0.05, 1e-3, 5e-324])
        elif c == 3:  # many agents
            n = self.r.choice([33, 100, 500])
            sc["team"] = [{"id": f"a{i}", "type": "burger", "start": [0.3 + (i % 10) * 0.35, 0.3 + (i // 10) * 0.35]}
                          for i in range(n)]
            sc["formation"] = {"offsets": {t["id"]: [0.0, 0.0] for t in sc["team"]}}
        elif c == 4:  # many legs
            sc["goals"] = [[1.0 + (i % 2), 3.3] for i in range(self.r.choice([101, 1000, 20000]))]
        elif c == 5:  # long reference
            sc["reference"] = {"type": "circle", "center": [2, 2], "radius": 1.0, "omega": 0.1}
            sc["parameters"] = {"sim": {"t_max": self.r.choice([1e4, 1e9, 1e300])}}
            sc.pop("goals")
        d = {"schema": REQ, "inline": sc, "options": {"timeout_s": self.timeout_s, "publish": False,
                                                      "planner": {"n_support": 12, "max_iterations": 5}}}
        if c >= 6:
            p = self.r.choice(["n_support", "check_inter", "max_support", "max_iterations"])
            d["options"]["planner"][p] = self.r.choice([4001, 20_000, 10 ** 5, 2 ** 53])
        return self._dump(d)

    def g_traversal(self) -> bytes:
        ref = self.r.choice(TRAVERSAL_FORMS)
        if self.r.random() < 0.5:
            d = {"schema": REQ, "scenario": ref, "options": {"timeout_s": self.timeout_s}}
        else:
            sc = inline_scenario()
            sc["world"] = {"map": ref, "resolution": 0.1}
            d = {"schema": REQ, "inline": sc, "options": {"timeout_s": self.timeout_s}}
        return self._dump(d)

    def g_mutation(self) -> bytes:
        d = self._valid()
        for _ in range(self.r.randint(1, 4)):
            m = self.r.randint(0, 9)
            paths = [p for p in self._paths(d) if p] or [("schema",)]
            p = self.r.choice(paths)
            try:
                v = self._get(d, p)
                if m == 0 and len(p) >= 1:  # drop a key / item
                    parent = self._get(d, p[:-1])
                    if isinstance(parent, dict):
                        parent.pop(p[-1], None)
                    elif isinstance(parent, list) and parent:
                        parent.pop(p[-1])
                elif m == 1 and isinstance(v, dict):  # unknown key
                    v[self.r.choice(["colour", "extra", "schema", "__proto__", "é"])] = 1
                elif m == 2 and isinstance(v, (int, float)) and not isinstance(v, bool):  # scale a number
                    self._set(d, p, v * self.r.choice([-1, 0, 0.5, 2, 10, 1e3, 1e6, 1e-6]))
                elif m == 3:  # ids
                    d[self.r.choice(["team", "request_id"])] = self.r.choice(
                        ["ok_1", "a/b", "a" * 65, "ab\n", "", "*", "**", "é", "a b", "x" * 64, "\ud800"])
                elif m == 4:  # a planner parameter
                    name = self.r.choice(list(_PARAMS))
                    d.setdefault("options", {}).setdefault("planner", {})[name] = _PARAMS[name](self.r)
                elif m == 5:
                    d["schema"] = self.r.choice(["tvf.plan_request/2", "tvf.plan_request/0", "tvf.robot_state/1", "",
                                                 None, REQ])
                elif m == 6 and "inline" in d:  # agent ids
                    t = d["inline"]["team"][0]
                    old = t["id"]
                    new = self.r.choice(["a" * 65, "a-b", "A_1", "x" * 64, "r1", "é", "a1"])
                    t["id"] = new
                    offs = d["inline"].get("formation", {}).get("offsets", {})
                    if old in offs:
                        offs[new] = offs.pop(old)
                elif m == 7 and "inline" in d:  # obstacles
                    d["inline"]["world"]["obstacles"] = self.r.choice(
                        [True, None, 3, "x", [{}], [{"type": "circle"}], [{"type": "polygon", "vertices": [[0, 0]] * 3}],
                         [{"type": "wall", "start": [0, 0], "end": [0, 0]}], [{"type": "rectangle", "center": [1, 1],
                                                                               "size": [-1, 2]}]])
                elif m == 8:  # options
                    d.setdefault("options", {})[self.r.choice(["publish", "include_trajectory", "refine", "t0",
                                                               "timeout_s"])] = self._wrong() if self.r.random() < 0.5 \
                        else self.r.choice([True, False, 0.5, 1e-9, 60.0, 3600.0])
                else:
                    self._set(d, p, self._wrong())
            except (KeyError, IndexError, TypeError, AttributeError):
                pass
        return self._dump(d)

    # ---- the stream
    def case(self) -> Case:
        self._n += 1
        kind = self.r.choice(self.kinds)
        if kind == "wildcard":
            key = self.r.choice([f"{self.prefix}/*/{self.pid}/plan", f"**/{self.pid}/plan",
                                 f"{self.prefix}/planners/*/plan", f"{self.prefix}/**", f"{self.prefix}/*/*/plan"])
            inner = self.r.choice(["mutation", "truncated", "wrong_type", "valid"])
            payload = self._dump(self._valid()) if inner == "valid" else getattr(self, f"g_{inner}")()
            return Case(kind, key, payload, wildcard=True)
        if kind == "burst":
            return Case(kind, self._key(), self._dump(self._valid()))
        return Case(kind, self._key(), getattr(self, f"g_{kind}")())

    def cases(self, n: int):
        for _ in range(n):
            yield self.case()


# --------------------------------------------------------------------------- checking answers
def _known_message(data: bytes) -> bool:
    from server.schema import parse

    try:
        parse(data)
        return True
    except Exception:
        return False


def check_answer(case: Case, replies: list, *, planner_id: str, forbidden: tuple = ()) -> tuple[str, str | None]:
    """``(label, problem)`` for one query's replies (``(ok, payload bytes, key)`` triples): label the error name
    or ``OK``; problem None when the answer is acceptable (module doc), else what is wrong."""
    from server.errors import BY_CODE
    from server.schema import ErrorReply, PlanReply

    answers, others = [], []
    for ok, data, key in replies:
        if not ok and data == b"Timeout":
            return "TIMEOUT", "zenoh query timed out (no answer in time)"
        schema = None
        try:
            schema = json.loads(data).get("schema")
        except Exception:
            pass
        if not ok or schema in (PLAN_REPLY, ERROR):
            answers.append((ok, data, key))
        else:
            others.append((ok, data, key))
    if not answers:
        return "NONE", f"no answer ({len(others)} other replies)"
    if len(answers) > 1:
        return "MANY", f"{len(answers)} answers to one query"
    if others and not case.wildcard:
        return "EXTRA", f"{len(others)} extra replies on a concrete key"
    for _, data, _ in others:
        if not _known_message(data):
            return "EXTRA", f"an extra reply is not a tvf message: {data[:120]!r}"
    ok, data, key = answers[0]
    if ok:
        try:
            rep = PlanReply.from_json(data)
        except Exception as exc:
            return "BAD_REPLY", f"plan reply does not parse: {exc}"
        if rep.planner_id != planner_id:
            return "BAD_REPLY", f"answered by {rep.planner_id}"
        if rep.status != "SUCCEEDED":
            return "BAD_REPLY", f"a successful reply with status {rep.status}"
        return "OK", None
    try:
        err = ErrorReply.from_json(data)
    except Exception as exc:
        return "BAD_ERROR", f"error reply is not a strict tvf.error/1 ({exc}): {data[:160]!r}"
    code = BY_CODE.get(err.code)
    if code is None or code.name != err.name:
        return "BAD_ERROR", f"unknown code {err.code} {err.name}"
    if err.name == "INTERNAL_ERROR":
        return err.name, f"INTERNAL_ERROR: {err.message[:300]}"
    for f in forbidden:
        if f and f in err.message:
            return err.name, f"the message shows a server path ({f}): {err.message[:200]}"
    return err.name, None


# --------------------------------------------------------------------------- running
@dataclass
class FuzzReport:
    n: int = 0
    seconds: float = 0.0
    by_kind: Counter = field(default_factory=Counter)
    by_label: Counter = field(default_factory=Counter)
    failures: list = field(default_factory=list)
    """(kind, key, payload head, label, problem) of the first 50 bad answers."""
    bad: int = 0
    alive_checks: int = 0

    @property
    def rps(self) -> float:
        return self.n / self.seconds if self.seconds > 0 else 0.0


def _ask(session, case: Case, timeout_s: float) -> list:
    out = []
    for rep in session.get(case.key, payload=case.payload, timeout=timeout_s):
        if rep.ok is not None:
            out.append((True, rep.ok.payload.to_bytes(), str(rep.ok.key_expr)))
        else:
            out.append((False, rep.err.payload.to_bytes(), None))
    return out


def run_fuzz(session, *, planner_id: str, n: int, seed: int = 0, prefix: str = "tvf/v1", threads: int = 6,
             batch: int = 500, timeout_s: float = 20.0, plan_timeout_s: float = 5.0, max_request_bytes: int = 1 << 20,
             forbidden: tuple = (), burst: int = 40, alive=None, progress=None, kinds=KINDS,
             oversize_every: int = 50) -> FuzzReport:
    """Send ``n`` hostile cases (seeded) to ``planner_id`` from ``threads`` threads at once, in batches of
    ``batch``; after each batch ``alive()`` (default: a valid request must be planned) is checked.  Bounded:
    every query has ``timeout_s``; ``progress(done, n, report)`` after each batch."""
    gen = HostileRequests(seed, prefix=prefix, planner_id=planner_id, max_request_bytes=max_request_bytes,
                          timeout_s=plan_timeout_s, kinds=kinds, oversize_every=oversize_every)
    rep = FuzzReport()
    lock = threading.Lock()
    alive = alive or (lambda: _alive(session, prefix, planner_id, timeout_s, plan_timeout_s))

    def one(case: Case):
        try:
            replies = _ask(session, case, timeout_s)
        except Exception as exc:  # a get that fails locally (e.g. a key Zenoh refuses) is the client's problem
            replies = None
            label, problem = "LOCAL", None if "key" in str(exc).lower() else f"get failed: {exc}"
        if replies is not None:
            label, problem = check_answer(case, replies, planner_id=planner_id, forbidden=forbidden)
        with lock:
            rep.by_kind[case.kind] += 1
            rep.by_label[label] += 1
            if problem is not None and label != "SERVICE_BUSY":
                rep.bad += 1
                if len(rep.failures) < 50:
                    rep.failures.append((case.kind, case.key, case.payload[:200], label, problem))

    t0 = time.perf_counter()
    done = 0
    with ThreadPoolExecutor(max_workers=max(threads, burst)) as pool:
        while done < n:
            m = min(batch, n - done)
            cases = list(gen.cases(m))
            bursts = [c for c in cases if c.kind == "burst"]
            rest = [c for c in cases if c.kind != "burst"]
            # the ordinary cases from `threads` workers at once, the burst ones all at once
            futs = []
            sem = threading.Semaphore(threads)

            def limited(c):
                with sem:
                    one(c)
            futs += [pool.submit(limited, c) for c in rest]
            for k in range(0, len(bursts), burst):
                futs += [pool.submit(one, c) for c in bursts[k:k + burst]]
            for f in futs:
                f.result()
            done += m
            ok, why = alive()
            rep.alive_checks += 1
            if not ok:
                rep.bad += 1
                rep.failures.append(("alive", "", b"", "DEAD", why))
            if progress is not None:
                progress(done, n, rep)
    rep.n = done
    rep.seconds = time.perf_counter() - t0
    return rep


def _alive(session, prefix: str, planner_id: str, timeout_s: float, plan_timeout_s: float = 5.0) -> tuple[bool, str]:
    """A valid request to the planner must be planned (retried while the queue is still busy)."""
    body = json.dumps(valid_request("inline", timeout_s=plan_timeout_s)).encode()
    why = "no answer"
    for _ in range(20):
        replies = _ask(session, Case("alive", f"{prefix}/planners/{planner_id}/plan", body), timeout_s)
        label, problem = check_answer(Case("alive", "", body), replies, planner_id=planner_id)
        if label == "OK":
            return True, ""
        why = problem or label
        if label != "SERVICE_BUSY":
            break
        time.sleep(0.2)
    return False, f"a valid request was not planned: {why}"


# --------------------------------------------------------------------------- tvf bench fuzz
ROOT = Path(__file__).resolve().parents[2]


def _status_mb(pid: int, field: str) -> float:
    """[MB] a memory field of /proc/<pid>/status (VmRSS, VmHWM); NaN when it cannot be read."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _rss_mb(pid: int) -> float:
    return _status_mb(pid, "VmRSS")


def _hwm_mb(pid: int) -> float:
    return _status_mb(pid, "VmHWM")


class _Planner:
    """``tvf serve`` in a subprocess on loopback (ended by its pid)."""

    def __init__(self, endpoint: str, planner_id: str, planner: str, config: Path | None = None):
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        cmd = [sys.executable, "-m", "server.cli", "serve", "--id", planner_id, "--connect", endpoint,
               "--planner", planner, "--lifetime", "7200", "--log-format", "none"]
        if config is not None:
            cmd += ["--config", str(config)]
        self.proc = subprocess.Popen(cmd, cwd=str(ROOT), env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                     text=True)
        ready = threading.Event()

        def drain():
            for line in self.proc.stdout:
                if "ready" in line:
                    ready.set()
        threading.Thread(target=drain, daemon=True).start()
        if not ready.wait(60):
            self.stop()
            raise RuntimeError(f"planner {planner_id} did not start")

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        p = self.proc
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)


def _fuzz_config(path: Path, planner: str) -> Path:
    """The service config of a bench run: a tight planning budget for the real planner."""
    import yaml

    doc = {"limits": {"max_timeout_s": 5.0, "default_timeout_s": 5.0}} if planner == "gpmp2" else {}
    path.write_text(yaml.safe_dump(doc))
    return path


CASES = {"fake": ("fake", 100_000), "gpmp2": ("gpmp2", 3_000), "memory": ("gpmp2", 0)}
"""bench case -> (planner, requests); ``memory``: :data:`MEMORY_CASES` instead of hostile requests."""


# --------------------------------------------------------------------------- measured peak memory
def _memory_doc(bounds, res, obstacles, team, **extra) -> dict:
    return {"schema": "tvf.scenario/1", "name": "memory", "world": {"bounds": bounds, "resolution": res,
                                                                   "obstacles": obstacles}, "team": team, **extra}


def _line(n, x0, x1, y0, dy, cross=False):
    return [{"id": f"a{i}", "type": "burger", "start": [x0, y0 + dy * i],
             "goals": [[x1, y0 + dy * ((n - 1 - i) if cross else i)]]} for i in range(n)]


def memory_cases() -> dict:
    """Admitted hostile requests, each at a limit of the cost model: name -> request document."""
    import numpy as np

    rng = np.random.default_rng(0)
    wall = lambda x, h: [{"type": "wall", "start": [x, 0], "end": [x, h], "thickness": 0.2}]  # noqa: E731
    circles = [{"type": "circle", "center": [float(x), float(y)], "radius": 0.3} for x, y in rng.uniform(10, 60, (30, 2))]
    mk = lambda doc, **o: {"schema": REQ, "inline": doc, "options": {"publish": False, "timeout_s": 120, **o}}  # noqa
    return {
        "field at the cell limit (1.8 M cells, 30 circles)": mk(_memory_doc([0, 0, 67, 67], 0.05, circles,
                                                                           _line(1, 2, 65, 3, 0))),
        "NO_PATH proof on 1.8 M cells (exact field)": mk(_memory_doc([0, 0, 100, 44.9], 0.05, wall(50, 44.9),
                                                                     _line(1, 1, 99, 3, 0))),
        "NO_PATH proof on a 1.8 M-cell map (occupancy grid)": _grid_no_path(1330),
        "10 agents x 400 states, check_inter 9": mk(
            _memory_doc([0, 0, 40, 40], 0.1, [{"type": "circle", "center": [20, 20], "radius": 1}],
                        _line(10, 5, 35, 5, 3.3)),
            planner={"n_support": 400, "check_inter": 9, "use_separation": False, "max_iterations": 3}),
        "32 agents crossing, 50 states (24,800 pair states)": mk(
            _memory_doc([0, 0, 20, 20], 0.1, [], _line(32, 2, 18, 2, 0.4, cross=True)),
            planner={"n_support": 50, "max_iterations": 3}),
        "refinement of a 700 s plan (35,000 nodes)": mk(
            _memory_doc([0, 0, 20, 20], 0.1, [], _line(1, 1, 19, 10, 0)), refine=True,
            planner={"total_time": 700}),
    }


def _grid_no_path(n: int) -> dict:
    """An inline map of n × n cells at 0.05 m (a wall down the middle: NO_PATH proven on the whole map's lattice)."""
    import numpy as np

    from maps.grid import OccupancyGrid
    from server.mapdata import encode_grid

    data = np.zeros((n, n), np.int16)
    data[:, n // 2 - 2:n // 2 + 2] = 100
    grid = OccupancyGrid(data=data, resolution=0.05, origin=(0.0, 0.0))
    L = n * 0.05
    doc = {"schema": "tvf.scenario/1", "name": "memory_map", "world": {"map": "m", "resolution": 0.05},
           "team": _line(1, 1.0, L - 1.0, 3.0, 0)}
    return {"schema": REQ, "inline": doc, "maps": {"m": encode_grid(grid)},
            "options": {"publish": False, "timeout_s": 120}}


MEMORY_PROBE = r"""
import json, sys
from server.planner_service import PlannerService, gpmp2_planner
from server.config import ServiceConfig
from server.schema import PlanRequest
import server.planning, planner.planner, planner.roles
def st(k):
    for l in open("/proc/self/status"):
        if l.startswith(k): return int(l.split()[1]) * 1024
svc = PlannerService(None, ServiceConfig(id="pmemory"), planner=gpmp2_planner)
svc.process(json.dumps({"schema": "tvf.plan_request/1", "scenario": "ch5_gp_case1",
                        "options": {"publish": False}}).encode())
body = sys.stdin.buffer.read()
cost = svc.resolver.resolve_with_cost(PlanRequest.from_json(body))[1]
import gc, time; gc.collect()
base = st("VmRSS"); open("/proc/self/clear_refs", "w").write("5")
t = time.perf_counter()
out = svc.process(body)
took = time.perf_counter() - t
nodes = 0
d = json.loads(out.payload)
doc = (d.get("trajectory") or (d.get("result") or {}).get("trajectory") or {})
for r in (doc.get("refined") or {}).values():  # as server.planning counts them: horizon / control period (0.02 s)
    t = r.get("t") or [0.0]
    nodes += int((t[-1] - t[0]) / 0.02) + len(t)
from server.planner_service import estimate_memory
print(json.dumps({"name": d.get("name", "OK"), "delta": st("VmHWM") - base, "seconds": took,
                  "estimate": max(cost.memory_bytes, estimate_memory(cost.cells, cost.states, cost.checks,
                                                                     cost.pair_states, nodes)),
                  "cells": cost.cells, "states": cost.states, "checks": cost.checks,
                  "pair_states": cost.pair_states, "refine_nodes": nodes}))
"""
"""Run in a fresh interpreter (request body on stdin): the service's peak RSS increase (VmHWM after a reset) for
one request, next to the cost model's estimate."""


def measure_memory(request: dict, *, timeout_s: float = 600.0) -> dict:
    """Peak RSS increase of one request through a fresh GPMP2 service process (Linux /proc), with the estimate."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", MEMORY_PROBE], input=json.dumps(request).encode(), capture_output=True,
                       timeout=timeout_s, cwd=str(ROOT), env=env)
    if r.returncode != 0:
        raise RuntimeError(f"memory probe failed: {r.stderr.decode()[-1500:]}")
    return json.loads(r.stdout.decode().strip().splitlines()[-1])


def _memory_rows(hook) -> list:
    rows = []
    cases = memory_cases()
    for k, (name, req) in enumerate(cases.items()):
        hook(f"fuzz memory: {name}", k / len(cases))
        m = measure_memory(req)
        rows.append({"case": "memory", "request": name, "answer": m["name"], "seconds": round(m["seconds"], 1),
                     "peak_mb": round(m["delta"] / 2**20, 1), "estimate_mb": round(m["estimate"] / 2**20, 1),
                     "cells": m["cells"], "states": m["states"], "checks": m["checks"], "pair_states": m["pair_states"],
                     "refine_nodes": m["refine_nodes"], "converged": m["delta"] <= m["estimate"]})
    return rows


def bench(*, cases=None, seed: int = 0, progress=None, n: int | None = None) -> dict:
    """``tvf bench fuzz``: each case (``fake``: the stand-in planner, 100,000 requests; ``gpmp2``: the real one,
    3,000) against a fresh ``tvf serve`` subprocess behind an in-process router on loopback, 8 client threads;
    rows with requests/s, answers by code, bad answers (must be 0) and the planner's RSS before/after;
    ``memory``: the peak memory of admitted hostile requests (:func:`memory_cases`) next to the cost model's
    estimate."""
    import tempfile

    from server.commands.progress import suite_progress
    from server.router import Router
    from server.transport import TransportConfig, endpoint, free_port, open_session

    names = list(cases or CASES)
    bad = [c for c in names if c not in CASES]
    if bad:
        raise ValueError(f"unknown fuzz case(s) {bad}; cases: {', '.join(CASES)}")
    hook = suite_progress(progress, "fuzz")
    rows, mem = [], []
    for name in names:
        if name == "memory":
            mem = _memory_rows(hook)
            continue
        planner, count = CASES[name]
        count = n if n is not None else count
        pid_name = f"pfuzz_{name}"
        ep = endpoint(free_port())
        with Router((ep,)), tempfile.TemporaryDirectory() as tmp:
            proc = _Planner(ep, pid_name, planner, _fuzz_config(Path(tmp) / "fuzz.yaml", planner))
            session = open_session(TransportConfig(mode="client", connect=(ep,)))
            try:
                from server.client import list_planners

                end = time.monotonic() + 30
                while pid_name not in list_planners(session) and time.monotonic() < end:
                    time.sleep(0.05)
                ok, why = _alive(session, "tvf/v1", pid_name, 30.0, 5.0)  # warm (imports, first plan)
                rss0 = _rss_mb(proc.pid)
                t_last = [0.0]
                rss10 = [None]

                def prog(done, total, rep, name=name):
                    if rss10[0] is None and done >= total / 10:
                        rss10[0] = _rss_mb(proc.pid)
                    if time.monotonic() - t_last[0] > 1.0 or done == total:
                        t_last[0] = time.monotonic()
                        hook(f"fuzz {name}: {done}/{total} requests, {rep.bad} bad, "
                             f"RSS {_rss_mb(proc.pid):.0f} MB", done / total)

                forbidden = (str(ROOT), str(Path(tmp).resolve()))
                rep = run_fuzz(session, planner_id=pid_name, n=count, seed=seed, threads=8, batch=1000,
                               timeout_s=30.0, plan_timeout_s=5.0, forbidden=forbidden, progress=prog,
                               oversize_every=200)
                rss1 = _rss_mb(proc.pid)
                rows.append({"case": name, "planner": planner, "requests": rep.n, "seconds": round(rep.seconds, 1),
                             "requests_per_s": round(rep.rps, 1), "bad": rep.bad, "alive_checks": rep.alive_checks,
                             "planner_alive": proc.alive() and ok, "rss_before_mb": round(rss0, 1),
                             "rss_10pct_mb": round(rss10[0] if rss10[0] is not None else rss1, 1),
                             "rss_after_mb": round(rss1, 1), "rss_peak_mb": round(_hwm_mb(proc.pid), 1),
                             "answers": dict(rep.by_label.most_common()), "kinds": dict(rep.by_kind),
                             "failures": [(k, key, repr(p), lab, why) for k, key, p, lab, why in rep.failures[:10]],
                             "converged": rep.bad == 0})
            finally:
                session.close()
                proc.stop()
    hook("fuzz", 1.0)
    ok = all(r["bad"] == 0 and r["planner_alive"] for r in rows) and all(r["converged"] for r in mem)
    return {"rows": rows + mem, "markdown": md_section(rows, mem), "ok": ok}


def md_section(rows: list, memory: list = ()) -> str:
    """The BENCHMARKS.md section of :func:`bench` rows (hostile-request runs, then the memory measurements)."""
    from server.experiments.tables import md_table

    head = ("## tvf bench fuzz: hostile requests against the planner service\n\n"
            "Seeded hostile requests (`server/experiments/fuzz.py`: random bytes, truncated and deeply nested JSON, "
            "wrong types, numbers beyond the float range, oversize and costly documents, 70 path-traversal forms, "
            "mutated valid requests, wildcard keys, bursts) as raw Zenoh gets from 8 threads against `tvf serve` "
            "in a subprocess behind an in-process router (loopback).  A request counts as *bad* unless it gets "
            "exactly one answer: a strict `tvf.error/1` with a known code other than INTERNAL_ERROR (no server "
            "path in its message) or a valid plan reply; after every 1,000 requests a valid request must be "
            "planned.  RSS is the planner process's resident memory after warm-up (one valid plan), after the first "
            "tenth of the requests (imports, caches filling) and at the end; a leak would show as growth after the "
            "first tenth.\n\n")
    table = md_table(["case", "planner", "requests", "time", "req/s", "bad", "RSS before", "RSS at 10 %", "RSS after",
                      "RSS peak"],
                     [[r["case"], r["planner"], f"{r['requests']:,}", f"{r['seconds']:.0f} s",
                       f"{r['requests_per_s']:.0f}", r["bad"], f"{r['rss_before_mb']:.0f} MB",
                       f"{r.get('rss_10pct_mb', float('nan')):.0f} MB", f"{r['rss_after_mb']:.0f} MB",
                       f"{r['rss_peak_mb']:.0f} MB"] for r in rows])
    answers = "\n".join(f"* {r['case']}: " + ", ".join(f"{k} {v:,}" for k, v in r["answers"].items()) for r in rows)
    out = head + (table + "\n\nAnswers by code:\n\n" + answers + "\n" if rows else "")
    if memory:
        out += ("\n**Peak memory of admitted hostile requests** (`--case memory`): each request at a limit of the "
                "cost model through a fresh GPMP2 service process; *peak* = VmHWM (reset before the request) minus "
                "the RSS before it; *estimate* = `server.planner_service.estimate_memory` (the cost model's bound, "
                "at most `limits.max_request_memory_bytes` = 256 MiB); the estimate must not be below the peak.\n\n")
        out += md_table(["request", "answer", "time", "peak", "estimate", "cells", "states", "checks", "pair states",
                         "refine nodes"],
                        [[r["request"], r["answer"], f"{r['seconds']:.1f} s", f"{r['peak_mb']:.0f} MiB",
                          f"{r['estimate_mb']:.0f} MiB", f"{r['cells']:,}", f"{r['states']:,}", f"{r['checks']:,}",
                          f"{r['pair_states']:,}", f"{r['refine_nodes']:,}"] for r in memory])
    return out
