"""rmw_zenoh interoperability: the keys, type hashes, attachments and liveliness tokens of ``rmw_zenoh_cpp``.

A ROS 2 node running ``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` (Jazzy and later; Humble has a backport) talks
plain Zenoh.  To be seen by ``ros2 topic list`` and to exchange messages with such nodes, tvf reproduces what
rmw_zenoh puts on the wire (docs/ros2.md has the grammar with its sources):

* **data key** ``<domain_id>/<topic without leading/trailing '/'>/<pkg>::msg::dds_::<Type>_/<type hash>``,
  the hash ``RIHS01_<sha256 hex>`` (REP 2011) on Jazzy and later, ``TypeHashNotSupported`` on Humble
  (:func:`topic_key`, :func:`rihs01`);
* **attachment** on every sample: ``int64`` sequence number (from 1), ``int64`` source timestamp [ns, Unix],
  publisher GID (16 bytes) in Zenoh's ``zenoh-ext`` serialisation: two little-endian int64 and a
  LEB128-length-prefixed byte sequence — 33 bytes (:func:`attachment`, :func:`parse_attachment`);
* **liveliness tokens** ``@ros2_lv/<domain>/<zid>/<nid>/<eid>/<NN|MP|MS>/<enclave>/<namespace>/<node>``
  ``[/<topic>/<type>/<hash>/<qos>]`` with ``/`` in names mangled to ``%`` (:func:`liveliness_key`,
  :func:`qos_keyexpr`);
* **transient local**: a publisher with TRANSIENT_LOCAL durability is a zenoh-ext *advanced publisher* with a
  cache of ``depth`` samples and publisher detection (what rmw_zenoh ≥ 0.2.2 declares), so a late
  transient-local subscription gets the last value.

The GID is XXH3-128 of the liveliness key when the optional ``xxhash`` package is installed (as rmw_zenoh
computes it), else the first 16 bytes of its SHA-256 — unique per entity either way, which is all a
subscriber uses it for (``rmw_message_info_t.publisher_gid``).
"""
from __future__ import annotations

import hashlib
import itertools
import json
import struct
import threading
import time
from functools import lru_cache

__all__ = ["DISTROS", "dds_type_name", "type_description", "rihs01", "type_hash", "topic_key", "mangle",
           "qos_keyexpr", "liveliness_key", "entity_gid", "attachment", "parse_attachment", "QoS",
           "QOS_DEFAULT", "QOS_LATCHED", "QOS_SENSOR", "RmwNode", "RmwPublisher", "RmwSubscription"]

DISTROS = ("humble", "jazzy")
ADMIN_SPACE = "@ros2_lv"
NOT_SUPPORTED = "TypeHashNotSupported"

# rosidl type_description_interfaces/msg/FieldType ids
_BASE_IDS = {"int8": 2, "uint8": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7, "int64": 8, "uint64": 9,
             "float32": 10, "float64": 11, "char": 3, "bool": 15, "byte": 16, "octet": 16, "string": 17,
             "wstring": 18}
_NESTED = 1
_ARRAY, _BOUNDED_SEQ, _SEQ = 48, 96, 144



def dds_type_name(msgtype: str) -> str:
    """``nav_msgs/msg/Path`` → ``nav_msgs::msg::dds_::Path_`` (rmw's DDS-mangled type name)."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


@lru_cache(maxsize=4)
def _store(distro: str):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE if distro == "humble" else Stores.ROS2_JAZZY)


def _field_type(node) -> dict:

    kind, spec = node
    kind = int(kind)
    offset, capacity = 0, 0
    if kind in (3, 4):  # ARRAY (subtype, length) / SEQUENCE (subtype, bound)
        (kind_sub, spec_sub), n = spec
        if kind == 3:
            offset, capacity = _ARRAY, int(n)
        else:
            offset, capacity = (_BOUNDED_SEQ, int(n)) if n else (_SEQ, 0)
        kind, spec = int(kind_sub), spec_sub
    if kind == 2:  # NAME: a nested message
        return {"type_id": _NESTED + offset, "capacity": capacity, "string_capacity": 0, "nested_type_name": spec}
    base, bound = spec
    tid = _BASE_IDS[base]
    if base in ("string", "wstring") and bound:
        tid += 4  # BOUNDED_STRING 21 / BOUNDED_WSTRING 22
    return {"type_id": tid + offset, "capacity": capacity, "string_capacity": int(bound or 0), "nested_type_name": ""}


def _one_description(msgtype: str, store) -> tuple[dict, list[str]]:
    _consts, fields = store.fielddefs[msgtype]
    out, nested = [], []
    for name, node in fields:
        ft = _field_type(node)
        out.append({"name": name, "type": ft})
        if ft["nested_type_name"]:
            nested.append(ft["nested_type_name"])
    if not out:  # rosidl gives an empty structure one dummy member
        out.append({"name": "structure_needs_at_least_one_member",
                    "type": {"type_id": 3, "capacity": 0, "string_capacity": 0, "nested_type_name": ""}})
    return {"type_name": msgtype, "fields": out}, nested


def type_description(msgtype: str, distro: str = "jazzy") -> dict:
    """The hashed part of ``type_description_interfaces/msg/TypeDescription`` of ``msgtype`` (field default
    values, which rosidl leaves out of the hash, are omitted), built from rosbags' message definitions."""
    store = _store(distro)
    main, todo = _one_description(msgtype, store)
    refs: dict[str, dict] = {}
    while todo:
        t = todo.pop()
        if t in refs:
            continue
        refs[t], more = _one_description(t, store)
        todo.extend(more)
    return {"type_description": main, "referenced_type_descriptions": [refs[k] for k in sorted(refs)]}


@lru_cache(maxsize=64)
def rihs01(msgtype: str, distro: str = "jazzy") -> str:
    """``RIHS01_<hex>``: SHA-256 of the type description as compact-ish JSON (REP 2011; rosidl's
    ``calculate_type_hash``: separators ``', '`` / ``': '``, insertion order, ASCII)."""
    text = json.dumps(type_description(msgtype, distro), ensure_ascii=True, allow_nan=False, indent=None,
                      separators=(", ", ": "), sort_keys=False)
    return "RIHS01_" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def type_hash(msgtype: str, distro: str = "jazzy") -> str:
    """The type hash segment of rmw_zenoh's keys: RIHS01 on Jazzy+, ``TypeHashNotSupported`` on Humble."""
    if distro not in DISTROS:
        raise ValueError(f"ROS 2 distro must be one of {', '.join(DISTROS)}, got {distro!r}")
    return NOT_SUPPORTED if distro == "humble" else rihs01(msgtype, distro)


def _strip(name: str) -> str:
    return name.strip("/")


def topic_key(domain: int, topic: str, msgtype: str, distro: str = "jazzy") -> str:
    """rmw_zenoh's data key of ``topic`` (a fully qualified ROS name like ``/r1/odom``)."""
    t = _strip(topic)
    if not t or "//" in t:
        raise ValueError(f"invalid ROS 2 topic name {topic!r}")
    return f"{int(domain)}/{t}/{dds_type_name(msgtype)}/{type_hash(msgtype, distro)}"


def mangle(name: str) -> str:
    """rmw_zenoh's name mangling inside liveliness keys: every ``/`` becomes ``%``."""
    return name.replace("/", "%")


# rmw/types.h enums: reliability RELIABLE 1 / BEST_EFFORT 2; durability TRANSIENT_LOCAL 1 / VOLATILE 2;
# history KEEP_LAST 1 / KEEP_ALL 2.  rmw_qos_profile_default = reliable, volatile, keep last 10.
class QoS(tuple):
    """``(reliability, durability, history, depth)`` with rmw's enum values."""

    def __new__(cls, reliability: int = 1, durability: int = 2, history: int = 1, depth: int = 10):
        return super().__new__(cls, (int(reliability), int(durability), int(history), int(depth)))

    reliability = property(lambda s: s[0])
    durability = property(lambda s: s[1])
    history = property(lambda s: s[2])
    depth = property(lambda s: s[3])
    transient_local = property(lambda s: s[1] == 1)


QOS_DEFAULT = QoS()
QOS_LATCHED = QoS(durability=1, depth=1)  # transient local, keep last 1 (a plan is a latched topic)
QOS_SENSOR = QoS(reliability=2, depth=5)  # rmw_qos_profile_sensor_data


def qos_keyexpr(qos: QoS = QOS_DEFAULT) -> str:
    """The QoS part of a liveliness key: ``rel:dur:hist,depth:dl_s,dl_ns:ls_s,ls_ns:liv,lease_s,lease_ns``
    with every value equal to rmw_qos_profile_default left empty (deadline, lifespan and liveliness are
    always the defaults here) — the default profile is ``::,:,:,:,,``."""
    d = QOS_DEFAULT

    def f(v, dv):
        return "" if v == dv else str(v)

    return (f"{f(qos.reliability, d.reliability)}:{f(qos.durability, d.durability)}:"
            f"{f(qos.history, d.history)},{f(qos.depth, d.depth)}:,:,:,,")


def liveliness_key(domain: int, zid: str, nid: int, eid: int, kind: str, *, node: str, namespace: str = "/",
                   enclave: str = "/", topic: str | None = None, msgtype: str | None = None,
                   distro: str = "jazzy", qos: QoS = QOS_DEFAULT) -> str:
    """``@ros2_lv/<domain>/<zid>/<nid>/<eid>/<kind>/<enclave>/<ns>/<node>[/<topic>/<type>/<hash>/<qos>]``;
    kind ``NN`` node, ``MP`` publisher, ``MS`` subscription (``SS`` / ``SC`` services, unused here)."""
    if kind not in ("NN", "MP", "MS", "SS", "SC"):
        raise ValueError(f"unknown rmw_zenoh entity kind {kind!r}")
    parts = [ADMIN_SPACE, str(int(domain)), str(zid), str(int(nid)), str(int(eid)), kind, mangle(enclave or "/"),
             mangle(namespace or "/"), mangle(node)]
    if kind != "NN":
        if topic is None or msgtype is None:
            raise ValueError("a publisher / subscription token needs its topic and type")
        parts += [mangle("/" + _strip(topic)), dds_type_name(msgtype), type_hash(msgtype, distro), qos_keyexpr(qos)]
    return "/".join(parts)


def entity_gid(liveliness: str) -> bytes:
    """16-byte GID of an entity from its liveliness key (module docstring)."""
    data = liveliness.encode("utf-8")
    try:
        import xxhash  # optional: rmw_zenoh's exact GID (low64, high64 little-endian)

        return xxhash.xxh3_128(data).intdigest().to_bytes(16, "little")
    except ImportError:
        return hashlib.sha256(data).digest()[:16]


def attachment(seq: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's sample attachment: ``int64 seq, int64 timestamp, [u8; 16] gid`` (zenoh-ext serialisation)."""
    if len(gid) != 16:
        raise ValueError(f"a publisher GID has 16 bytes, got {len(gid)}")
    return struct.pack("<qq", int(seq), int(source_timestamp_ns)) + b"\x10" + bytes(gid)


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """``(sequence_number, source_timestamp_ns, gid)``; ValueError when it is not rmw_zenoh's format."""
    data = bytes(data)
    if len(data) != 33 or data[16] != 16:
        raise ValueError(f"not an rmw_zenoh attachment ({len(data)} bytes)")
    seq, ts = struct.unpack_from("<qq", data)
    return seq, ts, data[17:]


class RmwPublisher:
    """A ROS 2 publisher as rmw_zenoh declares it: data key, liveliness token, attachment on every put."""

    def __init__(self, node: "RmwNode", topic: str, msgtype: str, qos: QoS, eid: int):
        import zenoh

        s = node.session
        self.node, self.topic, self.msgtype, self.qos = node, "/" + _strip(topic), msgtype, qos
        self.key = topic_key(node.domain, topic, msgtype, node.distro)
        self.token_key = node.entity_key(eid, "MP", topic, msgtype, qos)
        self.gid = entity_gid(self.token_key)
        self._seq = itertools.count(1)
        self._lock = threading.Lock()
        rel = zenoh.Reliability.RELIABLE if qos.reliability == 1 else zenoh.Reliability.BEST_EFFORT
        if qos.transient_local:  # rmw_zenoh >= 0.2.2: advanced publisher with a cache of `depth` samples
            import zenoh.ext as zx

            # rmw_zenoh asks for miss detection on RELIABLE ones; tvf always does: it also makes the publisher
            # sequence samples itself (else it needs Zenoh timestamping, which tvf sessions leave off)
            miss = zx.MissDetectionConfig(sporadic_heartbeat=0.5)
            self._pub = zx.declare_advanced_publisher(s, self.key, encoding="application/cdr", reliability=rel,
                                                      cache=zx.CacheConfig(max_samples=max(1, qos.depth)),
                                                      sample_miss_detection=miss, publisher_detection=True)
        else:
            self._pub = s.declare_publisher(self.key, encoding="application/cdr", reliability=rel)
        self._token = s.liveliness().declare_token(self.token_key)
        self.published = 0

    def put(self, cdr: bytes) -> None:
        with self._lock:
            att = attachment(next(self._seq), time.time_ns(), self.gid)
            self._pub.put(bytes(cdr), attachment=att)
            self.published += 1

    def undeclare(self) -> None:
        for e in (self._token, self._pub):
            try:
                e.undeclare()
            except Exception:
                pass


class RmwSubscription:
    """A ROS 2 subscription as rmw_zenoh declares it; ``callback(cdr_bytes, attachment_or_None)``."""

    def __init__(self, node: "RmwNode", topic: str, msgtype: str, qos: QoS, eid: int, callback):
        s = node.session
        self.key = topic_key(node.domain, topic, msgtype, node.distro)
        self.token_key = node.entity_key(eid, "MS", topic, msgtype, qos)
        self.received = 0
        self.without_attachment = 0

        def on(sample):
            try:
                att = sample.attachment
                meta = parse_attachment(att.to_bytes()) if att is not None else None
            except ValueError:
                meta = None
            if meta is None:
                self.without_attachment += 1  # rmw_zenoh itself drops such samples; tvf takes them but counts
            self.received += 1
            try:
                callback(sample.payload.to_bytes(), meta)
            except Exception:  # a bad message must not kill the Zenoh callback thread
                pass

        if qos.transient_local:
            import zenoh.ext as zx

            self._sub = zx.declare_advanced_subscriber(s, self.key, on, history=zx.HistoryConfig(
                detect_late_publishers=True, max_samples=max(1, qos.depth)), subscriber_detection=True)
        else:
            self._sub = s.declare_subscriber(self.key, on)
        self._token = s.liveliness().declare_token(self.token_key)

    def undeclare(self) -> None:
        for e in (self._token, self._sub):
            try:
                e.undeclare()
            except Exception:
                pass


class RmwNode:
    """A ROS 2 node on an open Zenoh session, rmw_zenoh style (node token + its publishers / subscriptions).

    ``nid`` / entity ids come from one counter per session, as rmw_zenoh's context hands them out."""

    _counters: dict[str, itertools.count] = {}
    _counters_lock = threading.Lock()

    def __init__(self, session, name: str, *, namespace: str = "/", domain: int = 0, distro: str = "jazzy",
                 enclave: str = "/"):
        if distro not in DISTROS:
            raise ValueError(f"ROS 2 distro must be one of {', '.join(DISTROS)}, got {distro!r}")
        if not 0 <= int(domain) <= 232:
            raise ValueError(f"ROS 2 domain id must be in 0..232, got {domain!r}")
        self.session, self.name, self.domain, self.distro, self.enclave = session, name, int(domain), distro, enclave
        self.namespace = "/" + _strip(namespace) if _strip(namespace) else "/"
        self.zid = str(session.info.zid())
        with RmwNode._counters_lock:
            self._ids = RmwNode._counters.setdefault(self.zid, itertools.count(0))
        self.nid = next(self._ids)
        self.token_key = liveliness_key(self.domain, self.zid, self.nid, self.nid, "NN", node=name,
                                        namespace=self.namespace, enclave=enclave)
        self._token = session.liveliness().declare_token(self.token_key)
        self._entities: list = []

    def entity_key(self, eid, kind, topic, msgtype, qos) -> str:
        return liveliness_key(self.domain, self.zid, self.nid, eid, kind, node=self.name, namespace=self.namespace,
                              enclave=self.enclave, topic=topic, msgtype=msgtype, distro=self.distro, qos=qos)

    def publisher(self, topic: str, msgtype: str, qos: QoS = QOS_DEFAULT) -> RmwPublisher:
        p = RmwPublisher(self, topic, msgtype, qos, next(self._ids))
        self._entities.append(p)
        return p

    def subscription(self, topic: str, msgtype: str, callback, qos: QoS = QOS_DEFAULT) -> RmwSubscription:
        sub = RmwSubscription(self, topic, msgtype, qos, next(self._ids), callback)
        self._entities.append(sub)
        return sub

    def close(self) -> None:
        for e in self._entities:
            e.undeclare()
        self._entities.clear()
        try:
            self._token.undeclare()
        except Exception:
            pass
