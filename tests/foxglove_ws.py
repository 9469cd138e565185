"""A small client of the Foxglove WebSocket protocol, for the tests of
`mcu-bridge foxglove`. Written from the protocol's specification
(foxglove/ws-protocol, docs/spec.md), not from the SDK under test, on the
`websockets` package:

- text frames are JSON with an `op`: from the server `serverInfo`,
  `advertise` / `unadvertise` (channels), `advertiseServices` /
  `unadvertiseServices`, `serviceCallFailure`, `status`; from the client
  `subscribe` / `unsubscribe`;
- text frames from the client with `clientPublish`: `advertise`
  (channels: id, topic, encoding, schemaName) and `unadvertise`
  (channelIds);
- binary frames start with an opcode byte; integers are little-endian:
  server `messageData` 0x01 (u32 subscription id, u64 log time ns,
  payload) and `serviceCallResponse` 0x03 (u32 service id, u32 call id,
  u32 encoding length, encoding, payload); client `messageData` 0x01 (u32
  client channel id, payload) and `serviceCallRequest` 0x02 with the same
  layout as the response.

Also a decoder of `foxglove.FrameTransform` in protobuf (its field numbers
from Foxglove's schema), enough to read a pose.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import itertools
import json
import struct
import time
from dataclasses import dataclass

import websockets

#: Offered in this order; today's foxglove-sdk answers the first only.
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")

OP_MESSAGE_DATA = 0x01  # server -> client
OP_CLIENT_MESSAGE_DATA = 0x01  # client -> server
OP_SERVICE_CALL_REQUEST = 0x02  # client -> server
OP_SERVICE_CALL_RESPONSE = 0x03  # server -> client


@dataclass(frozen=True)
class Channel:
    id: int
    topic: str
    encoding: str
    schema_name: str
    schema: str
    schema_encoding: str | None


@dataclass(frozen=True)
class ServiceInfo:
    id: int
    name: str
    type: str
    request: dict | None
    response: dict | None


@dataclass(frozen=True)
class Message:
    log_time: int
    payload: bytes
    received: float  # time.monotonic() at arrival


class ServiceCallFailed(Exception):
    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class Subscription:
    def __init__(self, sub_id: int, channel: Channel) -> None:
        self.id = sub_id
        self.channel = channel
        self.queue: asyncio.Queue[Message] = asyncio.Queue()

    async def next(self, timeout: float = 5.0) -> Message:
        return await asyncio.wait_for(self.queue.get(), timeout)

    def drain(self) -> None:
        while not self.queue.empty():
            self.queue.get_nowait()


class FoxgloveClient:
    def __init__(self, ws) -> None:
        self.ws = ws
        self.server_info: dict | None = None
        self.channels: dict[int, Channel] = {}
        self.services: dict[int, ServiceInfo] = {}
        self.statuses: list[dict] = []
        self.unknown: list = []  # anything this client does not know (a test may assert it stays empty)
        self._subs: dict[int, Subscription] = {}
        self._calls: dict[int, asyncio.Future] = {}
        self._ids = itertools.count(1)
        self._changed = asyncio.Event()
        self._reader = asyncio.create_task(self._read())

    @classmethod
    async def connect(cls, url: str, timeout: float = 15.0) -> FoxgloveClient:
        """Connect (retrying while nothing listens yet) and wait for serverInfo."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                ws = await websockets.connect(url, subprotocols=list(SUBPROTOCOLS), open_timeout=5, max_size=None)
                break
            except (OSError, websockets.InvalidHandshake, asyncio.TimeoutError):
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.1)
        client = cls(ws)
        try:
            await client.until(lambda: client.server_info is not None, timeout, "serverInfo")
        except BaseException:
            await client.close()
            raise
        return client

    async def close(self) -> None:
        await self.ws.close()
        self._reader.cancel()
        with contextlib.suppress(asyncio.CancelledError, websockets.ConnectionClosed):
            await self._reader

    async def __aenter__(self) -> FoxgloveClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    # --- waiting for the server's state ------------------------------------

    async def until(self, pred, timeout: float = 10.0, what: str = "condition"):
        """Wait for `pred()` to be truthy after any server message; its value."""
        deadline = time.monotonic() + timeout
        while True:
            self._changed.clear()  # before the check: a message after it sets it again
            value = pred()
            if inspect.isawaitable(value):
                raise TypeError("the predicate returned an awaitable: pass a sync predicate")
            if value:
                return value
            left = deadline - time.monotonic()
            if left <= 0 or self._reader.done():
                if self._reader.done() and not self._reader.cancelled() and self._reader.exception():
                    raise self._reader.exception()
                raise AssertionError(f"{what} not met within {timeout} s")
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._changed.wait(), left)

    def channel_by_topic(self, topic: str) -> Channel | None:
        return next((c for c in self.channels.values() if c.topic == topic), None)

    def service_by_name(self, name: str) -> ServiceInfo | None:
        return next((s for s in self.services.values() if s.name == name), None)

    async def channel(self, topic: str, timeout: float = 10.0) -> Channel:
        return await self.until(lambda: self.channel_by_topic(topic), timeout, f"channel {topic!r} advertised")

    async def service(self, name: str, timeout: float = 10.0) -> ServiceInfo:
        return await self.until(lambda: self.service_by_name(name), timeout, f"service {name!r} advertised")

    # --- requests ------------------------------------------------------------

    async def subscribe(self, channel: Channel) -> Subscription:
        sub = Subscription(next(self._ids), channel)
        self._subs[sub.id] = sub
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": sub.id, "channelId": channel.id}]}))
        return sub

    async def unsubscribe(self, sub: Subscription) -> None:
        await self.ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [sub.id]}))
        self._subs.pop(sub.id, None)

    async def advertise(self, topic: str, *, encoding: str = "json", schema_name: str = "") -> int:
        """A client channel (the server must have `clientPublish`); its id."""
        channel_id = next(self._ids)
        channel = {"id": channel_id, "topic": topic, "encoding": encoding, "schemaName": schema_name}
        await self.ws.send(json.dumps({"op": "advertise", "channels": [channel]}))
        return channel_id

    async def publish(self, channel_id: int, payload: bytes | dict) -> None:
        if isinstance(payload, dict):
            payload = json.dumps(payload).encode()
        await self.ws.send(struct.pack("<BI", OP_CLIENT_MESSAGE_DATA, channel_id) + payload)

    async def unadvertise(self, channel_id: int) -> None:
        await self.ws.send(json.dumps({"op": "unadvertise", "channelIds": [channel_id]}))

    def abort(self) -> None:
        """Drop the TCP connection without a closing handshake (a crash, a pulled cable)."""
        self.ws.transport.abort()

    async def call(self, name: str, payload: bytes | dict, *, encoding: str = "json", timeout: float = 10.0) -> bytes:
        """The response payload, or ServiceCallFailed with the server's message."""
        service = await self.service(name)
        if isinstance(payload, dict):
            payload = json.dumps(payload).encode()
        call_id = next(self._ids)
        done = asyncio.get_running_loop().create_future()
        self._calls[call_id] = done
        enc = encoding.encode()
        frame = struct.pack("<BIII", OP_SERVICE_CALL_REQUEST, service.id, call_id, len(enc)) + enc + payload
        await self.ws.send(frame)
        try:
            return await asyncio.wait_for(done, timeout)
        finally:
            self._calls.pop(call_id, None)

    # --- what the server sends -----------------------------------------------

    async def _read(self) -> None:
        async for frame in self.ws:
            if isinstance(frame, str):
                self._on_json(json.loads(frame))
            else:
                self._on_binary(frame)
            self._changed.set()

    def _on_json(self, msg: dict) -> None:
        op = msg.get("op")
        if op == "serverInfo":
            self.server_info = msg
        elif op == "advertise":
            for c in msg["channels"]:
                self.channels[c["id"]] = Channel(
                    c["id"], c["topic"], c["encoding"], c["schemaName"], c["schema"], c.get("schemaEncoding")
                )
        elif op == "unadvertise":
            for cid in msg["channelIds"]:
                self.channels.pop(cid, None)
        elif op == "advertiseServices":
            for s in msg["services"]:
                self.services[s["id"]] = ServiceInfo(s["id"], s["name"], s["type"], s.get("request"), s.get("response"))
        elif op == "unadvertiseServices":
            for sid in msg["serviceIds"]:
                self.services.pop(sid, None)
        elif op == "serviceCallFailure":
            done = self._calls.get(msg["callId"])
            if done is not None and not done.done():
                done.set_exception(ServiceCallFailed(msg["message"]))
        elif op == "status":
            self.statuses.append(msg)
        else:
            self.unknown.append(msg)

    def _on_binary(self, frame: bytes) -> None:
        op = frame[0]
        if op == OP_MESSAGE_DATA:
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            sub = self._subs.get(sub_id)
            if sub is not None:
                sub.queue.put_nowait(Message(log_time, bytes(frame[13:]), time.monotonic()))
        elif op == OP_SERVICE_CALL_RESPONSE:
            _service_id, call_id, enc_len = struct.unpack_from("<III", frame, 1)
            encoding = frame[13 : 13 + enc_len].decode()
            done = self._calls.get(call_id)
            if done is not None and not done.done():
                if encoding != "json":
                    done.set_exception(AssertionError(f"response encoded as {encoding!r}"))
                else:
                    done.set_result(bytes(frame[13 + enc_len :]))
        else:
            self.unknown.append(frame[:16])


# --- protobuf, enough for foxglove.FrameTransform ----------------------------


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return value, i


def _fields(buf: bytes) -> dict[int, object]:
    """Field number -> value (the last one of each), for wire types 0, 1, 2, 5."""
    out: dict[int, object] = {}
    i = 0
    while i < len(buf):
        tag, i = _varint(buf, i)
        number, wire = tag >> 3, tag & 7
        if wire == 0:
            out[number], i = _varint(buf, i)
        elif wire == 1:
            out[number] = struct.unpack_from("<d", buf, i)[0]
            i += 8
        elif wire == 2:
            n, i = _varint(buf, i)
            out[number] = bytes(buf[i : i + n])
            i += n
        elif wire == 5:
            out[number] = struct.unpack_from("<f", buf, i)[0]
            i += 4
        else:
            raise ValueError(f"wire type {wire} of field {number}")
    return out


def decode_frame_transform(payload: bytes) -> dict:
    """foxglove.FrameTransform: 1 timestamp {1 seconds, 2 nanos}, 2 parent_frame_id,
    3 child_frame_id, 4 translation {1 x, 2 y, 3 z}, 5 rotation {1 x, 2 y, 3 z, 4 w}
    (absent fields are the proto3 defaults)."""
    f = _fields(payload)
    stamp = _fields(f.get(1, b""))
    trans = _fields(f.get(4, b""))
    rot = _fields(f.get(5, b""))
    return {
        "timestamp_ns": stamp.get(1, 0) * 1_000_000_000 + stamp.get(2, 0),
        "parent_frame_id": f.get(2, b"").decode(),
        "child_frame_id": f.get(3, b"").decode(),
        "translation": tuple(trans.get(k, 0.0) for k in (1, 2, 3)),
        "rotation": tuple(rot.get(k, 0.0) for k in (1, 2, 3, 4)),
    }
