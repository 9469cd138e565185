"""The `ros2` block of the bridge status. Kept free of heavy imports so the
status document (and its schema) does not need the `ros2` extra."""

from __future__ import annotations

import msgspec


class Ros2Status(msgspec.Struct, kw_only=True):
    domain_id: int
    node: str  # fully qualified node name
    #: Samples put on the rmw_zenoh topics, per topic.
    published: dict[str, int]
    #: Samples taken from the subscribed topics, per topic.
    received: dict[str, int]
    #: Samples dropped before becoming a command: no or a malformed rmw_zenoh
    #: attachment, not the topic's type, or a value the protocol refuses.
    invalid: int
    #: Commands the router refused with `read_only`.
    refused_read_only: int
    #: Commands that failed otherwise (not_connected, timeout...).
    commands_failed: int
    #: Frames the ROS side could not publish (logged once per kind; the
    #: native keys are published regardless).
    publish_errors: int = 0
