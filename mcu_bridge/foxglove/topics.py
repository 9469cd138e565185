"""The Foxglove channels: one per Zenoh key a bridge publishes under, opened
the first time a sample arrives there, plus each robot's `<robot>/tf`.

`publish` runs on Zenoh's threads. It passes the JSON payload through as it
came (the 100 Hz telemetry is never decoded for its own channel) and hands
it to the SDK, whose own threads write it to each subscribed client. The
log time is the bridge's receive time, `rx_ns` from the sample's
attachment.
"""

from __future__ import annotations

import threading

import foxglove
import msgspec

from .catalog import KEY_SCHEMAS, Catalog
from .odometry import Odometry


class _Attachment(msgspec.Struct):
    """What a bridge attaches to each sample: `{"seq": .., "rx_ns": ..}`."""

    seq: int = 0
    rx_ns: int | None = None


_attachment = msgspec.json.Decoder(_Attachment)


def log_time(attachment: bytes | None) -> int | None:
    """The attachment's `rx_ns`; None (the SDK then uses its own clock) without one."""
    if not attachment:
        return None
    try:
        rx_ns = _attachment.decode(attachment).rx_ns
    except msgspec.DecodeError:
        return None
    return rx_ns if rx_ns is not None and rx_ns >= 0 else None


class Topics:
    def __init__(self, context: foxglove.Context, catalog: Catalog, *, namespaced_frames: bool) -> None:
        self._context = context
        self._catalog = catalog
        self._namespaced = namespaced_frames
        self._lock = threading.Lock()  # held only while a channel is opened
        self._channels: dict[str, foxglove.Channel] = {}
        self._odometry: dict[str, Odometry] = {}

    def publish(self, robot: str, key: str, payload: bytes, log_time: int | None) -> None:
        topic = f"{robot}/{key}"
        channel = self._channels.get(topic) or self._open(robot, key, topic)
        channel.log(payload, log_time=log_time)
        if key == "data":
            self._odometry[robot].log(payload, log_time)

    def _open(self, robot: str, key: str, topic: str) -> foxglove.Channel:
        with self._lock:  # two Zenoh threads may bring a new key at once
            channel = self._channels.get(topic)
            if channel is None:
                if key == "data":  # its transform channel exists before the data channel is visible
                    self._odometry[robot] = Odometry(robot, self._context, namespaced=self._namespaced)
                channel = foxglove.Channel(
                    topic,
                    schema=self._catalog.schema(KEY_SCHEMAS[key]),
                    message_encoding="json",
                    context=self._context,
                )
                self._channels[topic] = channel
            return channel
