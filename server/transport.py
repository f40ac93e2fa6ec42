"""Opening Zenoh sessions: loopback defaults, scouting always off.

Every session tvf opens goes through :func:`open_session`:

* ``scouting/multicast/enabled = false`` and ``scouting/gossip/enabled =
  false`` are forced (also over a user-supplied Zenoh config file), so a
  session never discovers or announces anything by itself;
* listen/connect endpoints are always explicit (an empty ``listen`` list
  really means "listen nowhere", overriding Zenoh's peer default
  ``tcp/[::]:0``); the default is ``tcp/127.0.0.1:7447``;
* endpoints must be ``tcp/127.0.0.1:PORT`` (or ``tcp/localhost:PORT``)
  unless ``allow_remote=True`` is given explicitly (production deployments,
  from the service config file) — tests, the demo and benchmarks never set it.

:func:`free_port` finds a free loopback TCP port for tests.
"""
from __future__ import annotations

import json
import re
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from .errors import ConfigError, TransportError

__all__ = ["LOOPBACK", "DEFAULT_PORT", "DEFAULT_ENDPOINT", "MODES", "endpoint", "free_port", "check_endpoint",
           "TransportConfig", "make_zenoh_config", "open_session"]

LOOPBACK = "127.0.0.1"
DEFAULT_PORT = 7447
MODES = ("peer", "client", "router")
_EP_RE = re.compile(r"tcp/(?P<host>\[[0-9A-Fa-f:]+\]|[A-Za-z0-9_.\-]+):(?P<port>[0-9]{1,5})\Z")
_LOOPBACK_HOSTS = {"127.0.0.1", "localhost", "[::1]"}


def endpoint(port: int, host: str = LOOPBACK) -> str:
    """``tcp/<host>:<port>``."""
    return f"tcp/{host}:{int(port)}"


DEFAULT_ENDPOINT = endpoint(DEFAULT_PORT)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0, read, close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def check_endpoint(ep: str, *, allow_remote: bool = False) -> str:
    """Validate ``tcp/HOST:PORT``; without ``allow_remote`` HOST must be loopback."""
    m = _EP_RE.match(ep) if isinstance(ep, str) else None
    if m is None:
        raise ConfigError(f"endpoint must look like 'tcp/127.0.0.1:7447', got {ep!r}")
    port = int(m["port"])
    if not 0 < port < 65536:
        raise ConfigError(f"endpoint port must be 1..65535, got {ep!r}")
    if not allow_remote and m["host"] not in _LOOPBACK_HOSTS:
        raise ConfigError(f"endpoint {ep!r} is not loopback; only tcp/127.0.0.1:PORT is allowed unless "
                          "transport.allow_remote is set to true in the service config")
    return ep


@dataclass(frozen=True, kw_only=True)
class TransportConfig:
    """How to open a session."""

    mode: str = "client"
    """Zenoh mode: ``client`` (everything that connects to a router: planner services, trackers, requests),
    ``peer`` (a session that listens itself, e.g. a single planner without router), ``router`` (``tvf router``).
    With scouting and gossip off, two *peers* behind one router do not reach each other — use clients."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on (``tcp/127.0.0.1:PORT``); empty = listen nowhere."""
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    """Endpoints to connect to (a router or a listening peer)."""
    allow_remote: bool = False
    """Allow endpoints that are not loopback (production only; never in tests or the demo)."""
    zenoh_config_file: str | None = None
    """Optional Zenoh JSON5 config file loaded first; scouting is switched off and endpoints are set over it."""
    extra: Mapping[str, Any] = field(default_factory=dict)
    """Further Zenoh config entries ``"path/to/key": value`` (JSON values), applied last (scouting stays off)."""

    def __post_init__(self):
        if self.mode not in MODES:
            raise ConfigError(f"transport mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "connect", tuple(self.connect))
        for ep in self.listen + self.connect:
            check_endpoint(ep, allow_remote=self.allow_remote)
        if self.mode == "client" and self.listen:
            raise ConfigError("a client session cannot listen; use mode 'peer' (or 'router') to listen on an endpoint")
        if not self.listen and not self.connect:
            raise ConfigError("a session needs at least one listen or connect endpoint")
        for k in self.extra:
            if not isinstance(k, str) or k.startswith("scouting") or k in ("mode", "listen", "connect") or k.endswith("endpoints"):
                raise ConfigError(f"transport.extra may not set {k!r} (mode, endpoints and scouting are managed by tvf)")

    def with_(self, **kw) -> "TransportConfig":
        d = {f: getattr(self, f) for f in self.__dataclass_fields__}
        d.update(kw)
        return TransportConfig(**d)


def make_zenoh_config(tc: TransportConfig):
    """Build a ``zenoh.Config`` from a :class:`TransportConfig` (scouting off, explicit endpoints)."""
    import zenoh

    if tc.zenoh_config_file:
        p = Path(tc.zenoh_config_file)
        if not p.is_file():
            raise ConfigError(f"zenoh config file {p} not found")
        try:
            cfg = zenoh.Config.from_file(str(p))
        except Exception as exc:  # zenoh.ZError
            raise ConfigError(f"cannot read zenoh config {p}: {exc}") from exc
    else:
        cfg = zenoh.Config()
    for k, v in tc.extra.items():
        cfg.insert_json5(k, json.dumps(v))
    cfg.insert_json5("mode", json.dumps(tc.mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    cfg.insert_json5("scouting/delay", "0")  # no scouting happens: do not wait for it on open
    cfg.insert_json5("listen/endpoints", json.dumps(list(tc.listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(tc.connect)))
    # a file may have left these on: force again (cheap, explicit)
    for key in ("scouting/multicast/enabled", "scouting/gossip/enabled"):
        if json.loads(cfg.get_json(key)) is not False:  # pragma: no cover - defensive
            raise ConfigError(f"could not switch {key} off")
    return cfg


def open_session(tc: TransportConfig | None = None, *, retry_s: float = 0.0, **kw):
    """Open a Zenoh session (``open_session(mode="client", connect=[endpoint(port)])``).

    ``retry_s`` > 0 keeps retrying (every 0.1 s, bounded by ``retry_s``) while the router is not up yet.
    Raises :class:`TransportError` when Zenoh refuses (e.g. a client with no reachable router,
    a listen port already taken).
    """
    import zenoh

    if tc is None:
        tc = TransportConfig(**kw)
    elif kw:
        tc = tc.with_(**kw)
    end = time.monotonic() + max(0.0, retry_s)
    while True:
        cfg = make_zenoh_config(tc)
        try:
            return zenoh.open(cfg)
        except Exception as exc:  # zenoh.ZError
            if time.monotonic() + 0.1 < end:
                time.sleep(0.1)
                continue
            where = ", ".join([f"listen {e}" for e in tc.listen] + [f"connect {e}" for e in tc.connect])
            raise TransportError(f"cannot open zenoh {tc.mode} session ({where}): {exc}") from exc
