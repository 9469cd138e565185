"""rmw_zenoh's names for things: data key expressions, liveliness tokens,
QoS strings, entity GIDs. Sans-IO: strings and bytes in, strings and bytes out.

The formats follow ros2/rmw_zenoh (docs/design.md and
rmw_zenoh_cpp/src/detail/liveliness_utils.cpp, qos.cpp); the tests cite the
commits they were read at.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import xxhash

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"

# rmw/types.h enums, as rmw_zenoh writes them (decimal) into the QoS chunk.
RELIABILITY_RELIABLE, RELIABILITY_BEST_EFFORT = 1, 2
DURABILITY_TRANSIENT_LOCAL, DURABILITY_VOLATILE = 1, 2
HISTORY_KEEP_LAST, HISTORY_KEEP_ALL = 1, 2
LIVELINESS_AUTOMATIC = 1
#: RMW_DURATION_INFINITE as (sec, nsec).
DURATION_INFINITE = (9223372036, 854775807)

_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class Qos:
    """The QoS fields of a liveliness token. The defaults are rmw_zenoh's own
    (qos.cpp): fields equal to them are left empty in the token."""

    reliability: int = RELIABILITY_RELIABLE
    durability: int = DURABILITY_VOLATILE
    history: int = HISTORY_KEEP_LAST
    depth: int = 42
    deadline: tuple[int, int] = DURATION_INFINITE
    lifespan: tuple[int, int] = DURATION_INFINITE
    liveliness: int = LIVELINESS_AUTOMATIC
    liveliness_lease_duration: tuple[int, int] = DURATION_INFINITE

    def to_keyexpr(self) -> str:
        """`reliability:durability:history,depth:deadline s,ns:lifespan s,ns:liveliness,lease s,ns`."""
        d = Qos()

        def f(value, default) -> str:
            return "" if value == default else str(value)

        return (
            f"{f(self.reliability, d.reliability)}:{f(self.durability, d.durability)}:"
            f"{f(self.history, d.history)},{f(self.depth, d.depth)}:"
            f"{f(self.deadline[0], d.deadline[0])},{f(self.deadline[1], d.deadline[1])}:"
            f"{f(self.lifespan[0], d.lifespan[0])},{f(self.lifespan[1], d.lifespan[1])}:"
            f"{f(self.liveliness, d.liveliness)},"
            f"{f(self.liveliness_lease_duration[0], d.liveliness_lease_duration[0])},"
            f"{f(self.liveliness_lease_duration[1], d.liveliness_lease_duration[1])}"
        )


#: The upstream agent's QoS for every topic: `rclcpp::SensorDataQoS().reliable()`
#: (keep last 5, reliable, volatile), as rmw_zenoh completes it before the
#: token is made (system defaults -> its own defaults).
AGENT_QOS = Qos(depth=5)


def dds_type_name(type_name: str) -> str:
    """`nav_msgs/msg/Odometry` -> `nav_msgs::msg::dds_::Odometry_`."""
    pkg, kind, name = type_name.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def mangle(name: str) -> str:
    """A name as one key chunk: `/` becomes `%`; rmw_zenoh never leaves a chunk empty."""
    return name.replace("/", "%") or "%"


def normalize_namespace(namespace: str) -> str:
    """`""`, `/`, `robot1`, `/robot1/` -> the ROS form: `/` or `/robot1`.
    ValueError for a name ROS would refuse."""
    parts = [p for p in namespace.strip().split("/") if p != ""]
    for p in parts:
        if not _TOKEN.match(p):
            raise ValueError(f"namespace {namespace!r}: {p!r} is not a ROS name (letters, digits, _; not starting with a digit)")
    return "/" + "/".join(parts)


def check_node_name(name: str) -> str:
    if not _TOKEN.match(name):
        raise ValueError(f"node name {name!r} is not a ROS name (letters, digits, _; not starting with a digit)")
    return name


def fully_qualified(namespace: str, topic: str) -> str:
    """A relative topic under a normalized namespace: (`/robot1`, `agent/odom`) -> `/robot1/agent/odom`."""
    if topic.startswith("/"):
        return topic
    return (namespace.rstrip("/") + "/" + topic) if namespace != "/" else "/" + topic


def data_keyexpr(domain_id: int, topic: str, type_name: str, type_hash: str) -> str:
    """`<domain>/<topic without leading slash>/<pkg>::msg::dds_::<Type>_/<RIHS01_...>`."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(type_name)}/{type_hash}"


@dataclass(frozen=True)
class NodeIdentity:
    """Where a node sits in the ROS graph: one per bridge."""

    domain_id: int
    zid: str  # the Zenoh session id, as Zenoh prints it
    namespace: str = "/"
    name: str = "lgdxrobot2_agent_node"
    enclave: str = "/"
    node_id: int = 0

    def _head(self, entity_id: int, kind: str) -> str:
        return (
            f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{entity_id}/{kind}/"
            f"{mangle(self.enclave)}/{mangle(self.namespace)}/{mangle(self.name)}"
        )

    def node_token(self) -> str:
        return self._head(self.node_id, NODE)

    def entity_token(self, entity_id: int, kind: str, topic: str, type_name: str, type_hash: str, qos: Qos) -> str:
        return (
            self._head(entity_id, kind)
            + f"/{mangle(topic)}/{dds_type_name(type_name)}/{type_hash}/{qos.to_keyexpr()}"
        )


def entity_gid(liveliness_token: str) -> bytes:
    """The 16-byte GID rmw_zenoh derives from an entity's token: XXH3-128 of
    the key, low 64 bits then high 64 bits, each little-endian."""
    return xxhash.xxh3_128_intdigest(liveliness_token.encode()).to_bytes(16, "little")
