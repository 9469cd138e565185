"""The bridge's ROS graph: which entities it declares, in which order, with
which data keys and liveliness tokens. Sans-IO; the adapter declares what
this plans."""

from __future__ import annotations

from dataclasses import dataclass

from . import messages as m
from .names import (
    AGENT_QOS,
    NODE,
    PUBLISHER,
    SUBSCRIPTION,
    NodeIdentity,
    Qos,
    data_keyexpr,
    fully_qualified,
    normalize_namespace,
)

#: tf2_ros' DynamicBroadcasterQoS: keep last 100, reliable, volatile.
TF_QOS = Qos(depth=100)


@dataclass(frozen=True)
class Entity:
    kind: str  # NODE, PUBLISHER or SUBSCRIPTION
    entity_id: int
    token: str  # the liveliness key
    topic: str | None = None  # fully qualified; None for the node
    type_name: str | None = None
    key: str | None = None  # the data key


def identity(opts, zid: str) -> NodeIdentity:
    return NodeIdentity(
        domain_id=opts.domain_id, zid=zid, namespace=normalize_namespace(opts.namespace), name=opts.node_name
    )


def entity_plan(opts, zid: str, *, imu: bool) -> list[Entity]:
    """The node, its publishers, its subscriptions, then (with `imu`, i.e.
    once a 2026-02 frame was seen) the IMU and magnetometer publishers.
    Entity ids count from 1 as rmw_zenoh's context does (the node is 0)."""
    ident = identity(opts, zid)
    plan = [Entity(NODE, ident.node_id, ident.node_token())]
    wanted: list[tuple[str, m.Topic, Qos]] = [
        (PUBLISHER, m.ODOM, AGENT_QOS),
        (PUBLISHER, m.JOINT_STATES, AGENT_QOS),
        (PUBLISHER, m.SYSTEM, AGENT_QOS),
    ]
    if opts.publish_tf:
        wanted.append((PUBLISHER, m.TF, TF_QOS))
    wanted += [
        (SUBSCRIPTION, m.CMD_VEL_STAMPED if opts.cmd_vel_stamped else m.CMD_VEL, AGENT_QOS),
        (SUBSCRIPTION, m.ESTOP, AGENT_QOS),
    ]
    if imu:
        wanted += [(PUBLISHER, m.IMU, AGENT_QOS), (PUBLISHER, m.MAG, AGENT_QOS)]
    for eid, (kind, topic, qos) in enumerate(wanted, start=1):
        fq = fully_qualified(ident.namespace, topic.name)
        h = m.type_hash(topic.type_name)
        plan.append(
            Entity(
                kind,
                eid,
                ident.entity_token(eid, kind, fq, topic.type_name, h, qos),
                fq,
                topic.type_name,
                data_keyexpr(ident.domain_id, fq, topic.type_name, h),
            )
        )
    return plan
