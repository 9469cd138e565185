"""A ROS 2 node that is not the project's: zenoh-ros2-sdk, an rmw_zenoh
implementation of its own (data keys, DDS type names, RIHS01 type hashes
computed from .msg text, attachments, QoS strings, liveliness tokens, graph
queries), with the ROS 2 Jazzy message definitions in ros2_msgs/.

The tests speak to the bridge through this, so what they expect of its wire
format never comes from the module under test: this file does not import
mcu_bridge (test_ros2_wire.py checks that it does not).

What the SDK does not do is written here by hand from rmw_zenoh's design
(docs/design.md, liveliness_utils.cpp, attachment_helpers.cpp, at the
commits cited in test_ros2_wire.py):
- an entity's GID is XXH3-128 of its liveliness token, low 64 bits then high
  64, each little-endian; the SDK sends a random UUID and never checks
  another's (`gid_of`);
- an attachment is exactly 33 bytes with a 16-byte GID; the SDK reads any
  length and any GID length (`read_attachment` is strict);
- the SDK lists topics but not nodes (`Peer.nodes`);
- the SDK replaces a config file's connect endpoints by tcp/<ip>:<port>, so a
  TLS identity's endpoints are put back (`Peer`);
- the SDK fetches missing .msg files with git, and its one registry outlives
  the session that loaded them: each Peer gets a fresh registry that reads
  ros2_msgs/ only.
"""

from __future__ import annotations

import contextlib
import os
import struct
import threading
import time
from dataclasses import dataclass
from functools import cache, lru_cache
from pathlib import Path

import xxhash
import zenoh
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from zenoh_ros2_sdk import ROS2Publisher, ROS2Subscriber, ZenohSession, discovery
from zenoh_ros2_sdk import message_registry as sdk_registry
from zenoh_ros2_sdk.attachment import Attachment
from zenoh_ros2_sdk.keyexpr import topic_keyexpr
from zenoh_ros2_sdk.qos import QosProfile
from zenoh_ros2_sdk.utils import (
    compute_type_hash_from_msg,
    demangle_name,
    demangle_name_optional_leading_slash,
    load_dependencies_recursive,
    ros2_to_dds_type,
)

MSG_DIR = Path(__file__).resolve().parent / "ros2_msgs"
ADMIN_SPACE = "@ros2_lv"
ATTACHMENT_SIZE, GID_SIZE = 33, 16


class LocalMessages(sdk_registry.MessageRegistry):
    """The SDK's registry on ros2_msgs/ alone: a type missing there is an
    error, never a git download."""

    def __init__(self) -> None:
        super().__init__(str(MSG_DIR))

    def get_msg_file_path(self, msg_type: str):
        path = MSG_DIR.joinpath(*msg_type.split("/")).with_suffix(".msg")
        return path if path.is_file() else None


def definition(type_name: str) -> str:
    path = LocalMessages().get_msg_file_path(type_name)
    if path is None:
        raise KeyError(f"{type_name}: no .msg file in ros2_msgs/")
    return path.read_text()


@cache
def type_hash(type_name: str) -> str:
    """RIHS01, as the SDK computes it from the .msg text and its dependencies."""
    text = definition(type_name)
    return compute_type_hash_from_msg(type_name, text, load_dependencies_recursive(type_name, text, LocalMessages()))


def key(domain: int, topic: str, type_name: str) -> str:
    """The data key the SDK publishes and subscribes on; `topic` is fully qualified."""
    return topic_keyexpr(domain, topic, ros2_to_dds_type(type_name), type_hash(type_name))


@lru_cache(maxsize=1)
def typestore():
    """rosbags' CDR over the types of ros2_msgs/ (not its bundled Jazzy store)."""
    ts = get_typestore(Stores.EMPTY)
    for path in sorted(MSG_DIR.glob("*/msg/*.msg")):
        ts.register(get_types_from_msg(path.read_text(), f"{path.parent.parent.name}/msg/{path.stem}"))
    return ts


def cdr(type_name: str, message) -> bytes:
    return bytes(typestore().serialize_cdr(message, type_name))


def decode(payload: bytes, type_name: str):
    return typestore().deserialize_cdr(payload, type_name)


def twist(x: float, y: float, rotation: float):
    t = typestore().types
    V = t["geometry_msgs/msg/Vector3"]
    return t["geometry_msgs/msg/Twist"](linear=V(x=x, y=y, z=0.0), angular=V(x=0.0, y=0.0, z=rotation))


def boolean(value: bool):
    return typestore().types["std_msgs/msg/Bool"](data=value)


def attachment(seq: int, gid: bytes) -> bytes:
    return Attachment(sequence_id=seq, timestamp_ns=time.time_ns(), gid=gid).to_bytes()


def read_attachment(data: bytes) -> Attachment:
    """The SDK's reading, held to rmw_zenoh's layout: 33 bytes, a 16-byte GID."""
    if len(data) != ATTACHMENT_SIZE or data[16] != GID_SIZE:
        raise ValueError(f"not an rmw_zenoh attachment: {data.hex()}")
    return Attachment.from_bytes(data)


def gid_of(token: str) -> bytes:
    h = xxhash.xxh3_128_intdigest(token.encode())
    return struct.pack("<QQ", h & (2**64 - 1), h >> 64)


@dataclass(frozen=True)
class Token:
    """A liveliness token cut into rmw_zenoh's chunks (names demangled)."""

    key: str
    domain: int
    zid: str
    node_id: int
    entity_id: int
    kind: str
    enclave: str
    namespace: str
    node: str
    topic: str | None = None
    dds_type: str | None = None
    type_hash: str | None = None
    qos: QosProfile | None = None

    @classmethod
    def parse(cls, key: str) -> Token:
        p = key.split("/")
        assert p[0] == ADMIN_SPACE and len(p) in (9, 13), key
        head = {
            "key": key, "domain": int(p[1]), "zid": p[2], "node_id": int(p[3]), "entity_id": int(p[4]), "kind": p[5],
            "enclave": demangle_name_optional_leading_slash(p[6]),
            "namespace": demangle_name_optional_leading_slash(p[7]),
            "node": demangle_name_optional_leading_slash(p[8]),
        }
        if len(p) == 9:
            return cls(**head)
        return cls(**head, topic=demangle_name(p[9]), dds_type=p[10], type_hash=p[11], qos=QosProfile.decode(p[12]))


class Received(ROS2Subscriber):
    """An SDK subscription that keeps, with each message it decoded, the
    sample's attachment and its arrival time (monotonic)."""

    def __init__(self, *args, **kwargs) -> None:
        self.items: list[tuple[object, bytes | None, float]] = []
        self._lock = threading.Lock()
        self._attachment: bytes | None = None
        super().__init__(*args, callback=self._keep, **kwargs)

    def _listener(self, sample) -> None:  # on a Zenoh thread
        with self._lock:
            att = sample.attachment
            self._attachment = None if att is None else att.to_bytes()
            super()._listener(sample)

    def _keep(self, msg) -> None:
        self.items.append((msg, self._attachment, time.monotonic()))

    def snapshot(self) -> list[tuple[object, bytes | None, float]]:
        with self._lock:
            return list(self.items)


class Peer:
    """One SDK session (the SDK allows one per process) on `connect`: a
    `tcp/127.0.0.1:PORT` endpoint (peer mode, rmw_zenoh's default) or a Zenoh
    config file such as a fleet identity's. Blocking: open and close it off
    the event loop.

    Its graph cache is rmw_zenoh's (a liveliness subscriber with history on
    the domain): the SDK's own graph queries are one-off liveliness gets,
    and on this Zenoh (1.10) one now and then comes back without a peer's
    tokens, so `topics` and `topic_info` are read until they are complete."""

    def __init__(self, connect: str, domain: int) -> None:
        self.domain = domain
        env = {"ZENOH_CONFIG_OVERRIDE": "scouting/multicast/enabled=false"}
        if connect.endswith(".json5"):
            endpoints = zenoh.Config.from_file(connect).get_json("connect/endpoints")
            env["ZENOH_SESSION_CONFIG_URI"] = connect
            env["ZENOH_CONFIG_OVERRIDE"] += f";connect/endpoints={endpoints}"
            ip, port = "127.0.0.1", 0  # unused: the override wins
        else:
            scheme, _, address = connect.partition("/")
            assert scheme == "tcp", connect
            ip, _, port = address.rpartition(":")
            env["ZENOH_CONFIG_OVERRIDE"] += ';listen/endpoints=["tcp/127.0.0.1:0"]'
        assert ZenohSession._instance is None, "an SDK session is open already"
        sdk_registry._registry = LocalMessages()
        with _environment(env):
            self.sdk = ZenohSession.get_instance(ip, int(port))
        self.session: zenoh.Session = self.sdk.session
        self.zid = self.sdk.session_id
        self._entities: list = []
        self._graph: dict[str, Token] = {}
        self._graph_lock = threading.Lock()
        self._graph_sub = self.session.liveliness().declare_subscriber(
            f"{ADMIN_SPACE}/{domain}/**", self._on_token, history=True
        )

    def _on_token(self, sample: zenoh.Sample) -> None:  # on a Zenoh thread
        k = str(sample.key_expr)
        with self._graph_lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._graph.pop(k, None)
            else:
                self._graph[k] = Token.parse(k)

    @property
    def types(self):
        """The message classes the SDK registered from ros2_msgs/."""
        return self.sdk.store.types

    def subscribe(self, topic: str, type_name: str, node: str = "sdk_listener") -> Received:
        sub = Received(topic, type_name, node_name=node, domain_id=self.domain)
        self._entities.append(sub)
        return sub

    def publisher(self, topic: str, type_name: str, node: str = "sdk_teleop", namespace: str = "/") -> ROS2Publisher:
        pub = ROS2Publisher(topic, type_name, node_name=node, namespace=namespace, domain_id=self.domain)
        self._entities.append(pub)
        return pub

    def graph(self, zid: str | None = None) -> list[Token]:
        """The live tokens of the domain (of one session with `zid`)."""
        with self._graph_lock:
            return [t for t in self._graph.values() if zid is None or t.zid == zid]

    def nodes(self) -> set[tuple[str, str]]:
        """`ros2 node list` as (namespace, name), our own nodes left out."""
        return {(t.namespace, t.node) for t in self.graph() if t.kind == "NN" and t.zid != self.zid}

    def topics(self) -> dict[str, list[str]]:
        """`ros2 topic list -t`, as the SDK derives it from the graph."""
        return dict(discovery.get_topic_names_and_types(domain_id=self.domain, timeout=2.0))

    def topic_info(self, topic: str):
        """`ros2 topic info -v`, as the SDK derives it from the graph."""
        return discovery.get_topic_info(topic, domain_id=self.domain, timeout=2.0, verbose=True)

    def close(self) -> None:
        for e in self._entities:
            with contextlib.suppress(Exception):
                e.close()
        with contextlib.suppress(Exception):
            self._graph_sub.undeclare()
        self.sdk.close()


@contextlib.contextmanager
def _environment(values: dict[str, str]):
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
