"""The commands as Foxglove services: `<robot>/cmd/<name>` for every
command of every robot served, with the command's JSON Schema as the
request schema and the bridge's reply as the response.

A call is an ordinary Zenoh query through the robot's `McuClient`, run on
the event loop: the bridge validates it and applies its read-only mode and
its watchdog, as for `mcu-bridge call`. Its JSON reply is the response; an
error reply fails the call with the bridge's code and message. The SDK
calls a handler on a thread of its own, which waits for the loop's answer.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging

import msgspec
from foxglove import MessageSchema, Service, ServiceRequest, ServiceSchema
from foxglove.websocket import WebSocketServer

from ..client import McuClient, McuError
from ..common.requests import OkReply, RequestError, request_arguments
from ..protocol import COMMANDS
from .catalog import Catalog, reply_schema_name, request_schema_name

log = logging.getLogger("mcu_bridge.foxglove")

_encoder = msgspec.json.Encoder()  # the bridge's own encoder: its reply, byte for byte
OK_JSON = _encoder.encode(OkReply())
#: Seconds a handler waits beyond the query's own timeout before it gives up.
SLACK = 2.0


async def call(client: McuClient, name: str, encoding: str, payload: bytes) -> bytes:
    """One command from a Foxglove request: the bridge's JSON reply, or McuError."""
    if encoding != "json":
        raise McuError("invalid_request", f"requests are JSON, not {encoding!r}")
    try:
        # The bridge's own reading of a payload (the same errors for a bad one);
        # McuClient needs the arguments as an object.
        args = request_arguments(payload or None, None)
    except RequestError as e:
        raise McuError(e.code, e.message) from None
    reply = await client.call(name, args)
    return OK_JSON if reply is None else _encoder.encode(reply)


class CommandServices:
    """The services of the robots seen so far, each with its own client on
    the shared Zenoh session. Runs on the loop, except `_handle`."""

    def __init__(self, server: WebSocketServer, catalog: Catalog, session, *, timeout: float) -> None:
        self._server = server
        self._catalog = catalog
        self._session = session
        self._timeout = timeout
        self._loop = asyncio.get_running_loop()
        self._clients: dict[str, McuClient] = {}

    def add_robot(self, robot: str) -> None:
        if robot in self._clients:
            return
        client = McuClient(
            robot,
            session=self._session,
            timeout=self._timeout,
            validate=False,  # the bridge is the judge; its error is the call's
            stop_on_exit=True,  # a robot driven from Foxglove is stopped when this server ends
        )
        self._clients[robot] = client
        self._server.add_services([self._service(robot, name, client) for name in COMMANDS])
        log.info("services of %s: %s/cmd/*", robot, robot)

    def client(self, robot: str) -> McuClient | None:
        """The client of a robot served here (teleop drives through it too)."""
        return self._clients.get(robot)

    def _service(self, robot: str, name: str, client: McuClient) -> Service:
        request, reply = request_schema_name(name), reply_schema_name(name)
        schema = ServiceSchema(
            request,
            request=MessageSchema(encoding="json", schema=self._catalog.schema(request)),
            response=MessageSchema(encoding="json", schema=self._catalog.schema(reply)),
        )
        return Service(f"{robot}/cmd/{name}", schema=schema, handler=lambda req: self._handle(client, name, req))

    def _handle(self, client: McuClient, name: str, req: ServiceRequest) -> bytes:
        """On an SDK thread. What it raises, the SDK sends as the call's failure."""
        try:
            future = asyncio.run_coroutine_threadsafe(call(client, name, req.encoding, req.payload), self._loop)
        except RuntimeError:  # the loop has closed
            raise McuError("shutting_down", "the foxglove server is stopping") from None
        try:
            return future.result(self._timeout + SLACK)
        except concurrent.futures.TimeoutError:
            future.cancel()
            raise McuError("timeout", f"no reply to {client.prefix}/cmd/{name} within {self._timeout + SLACK:g} s") from None
        except concurrent.futures.CancelledError:
            raise McuError("shutting_down", "the foxglove server is stopping") from None

    async def close(self) -> None:
        """Stop each robot this server drove (McuClient's stop on exit)."""
        clients, self._clients = list(self._clients.values()), {}
        await asyncio.gather(*(c.close() for c in clients))
