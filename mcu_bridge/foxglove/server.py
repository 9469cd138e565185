"""The foxglove process: the Foxglove SDK's WebSocket server, the Zenoh
subscriptions that feed its channels, the command services, and the life
of the process (SIGTERM or Ctrl-C ends it with exit 0; a failure to start
is one plain line and exit 1, or 2 for a listen address that cannot be).

Zenoh's callbacks only hand each sample to the SDK (topics.py) and each new
robot to the loop; the SDK's own threads serve the sockets. The event loop
runs the service calls and the teleop commands, and waits for the signal.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import errno
import functools
import logging
import re
import sys

import foxglove
import zenoh
from foxglove.websocket import Capability, WebSocketServer

from ..client.front_end import open_client, run_process, stop_on_signals
from ..common.listen import ListenError, show_address
from ..common.zenoh_errors import RUNTIME, USAGE
from .catalog import KEY_SCHEMAS, Catalog
from .services import CommandServices
from .teleop import Teleop
from .topics import Topics, log_time

log = logging.getLogger("mcu_bridge.foxglove")


def is_pattern(prefix: str) -> bool:
    return "*" in prefix  # `*`, `**` and `$*` alike


class ZenohFeed:
    """The subscriptions under the key pattern: every sample to `topics`,
    every robot not seen before (by a sample or its `<p>/alive` token) to
    `on_robot`, which must be quick and thread-safe."""

    def __init__(self, session: zenoh.Session, pattern: str, topics: Topics, on_robot) -> None:
        self._topics = topics
        self._on_robot = on_robot
        self._robots: set[str] = set()
        self._subs = [
            session.declare_subscriber(f"{pattern}/{key}", functools.partial(self._on_sample, key)) for key in KEY_SCHEMAS
        ]
        # history: the tokens of bridges that were up before we started.
        self._subs.append(session.liveliness().declare_subscriber(f"{pattern}/alive", self._on_token, history=True))

    def _on_sample(self, key: str, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        robot = str(sample.key_expr)[: -len(key) - 1]
        if robot not in self._robots:
            self._seen(robot)
        att = sample.attachment
        self._topics.publish(robot, key, sample.payload.to_bytes(), log_time(att.to_bytes() if att is not None else None))

    def _on_token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._seen(str(sample.key_expr)[: -len("/alive")])

    def _seen(self, robot: str) -> None:
        self._robots.add(robot)
        self._on_robot(robot)

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        self._subs.clear()


def listen(host: str, port: int, prefix: str, context: foxglove.Context, teleop: Teleop) -> WebSocketServer:
    """The SDK's server on exactly `host`. Raises ListenError with the line to print."""
    where = show_address(host, port)
    try:
        return foxglove.start_server(
            name=f"mcu-bridge {prefix}",
            host=host,
            port=port,
            capabilities=[Capability.Services, Capability.ClientPublish],
            supported_encodings=["json"],
            server_listener=teleop,
            context=context,
        )
    except RuntimeError as e:  # the SDK's FoxgloveError: a message, no errno attribute
        text = str(e)
        found = re.search(r"os error (\d+)", text)
        code = int(found.group(1)) if found else None
        if code == errno.EADDRINUSE:
            raise ListenError(RUNTIME, f"port {port} already in use ({where}): is another foxglove server running? (--listen another port)") from None
        if code == errno.EADDRNOTAVAIL:
            raise ListenError(USAGE, f"cannot listen on {where}: no such address on this machine") from None
        if "lookup address" in text:
            raise ListenError(USAGE, f"cannot listen on {where}: no such host") from None
        reason = text.split("Failed to bind port: ", 1)[-1]
        raise ListenError(RUNTIME, f"cannot listen on {where}: {reason}") from None


async def serve(args: argparse.Namespace, host: str, port: int) -> int:
    stop = stop_on_signals()
    loop = asyncio.get_running_loop()

    context = foxglove.Context()
    teleop = Teleop(loop)  # the server's listener: it exists before the robots' clients do
    try:
        server = await asyncio.to_thread(listen, host, port, args.prefix, context, teleop)  # a host name may need DNS
    except ListenError as e:
        print(f"mcu-bridge: {e.line}", file=sys.stderr)
        return e.code
    try:
        client = await open_client(args, stop_on_exit=False)  # the session's owner; each robot's services have their own client
        if client is None:
            return 1
        try:
            catalog = Catalog()
            services = CommandServices(server, catalog, client.session, timeout=args.timeout)
            if not is_pattern(args.prefix):
                services.add_robot(args.prefix)  # the robot named: its services before it is up
            teleop.attach(services.client)

            def on_robot(robot: str) -> None:  # on a Zenoh thread
                with contextlib.suppress(RuntimeError):  # the loop has closed
                    loop.call_soon_threadsafe(services.add_robot, robot)

            topics = Topics(context, catalog, namespaced_frames=is_pattern(args.prefix))
            feed = ZenohFeed(client.session, args.prefix, topics, on_robot)
            print(f"mcu-bridge foxglove for {args.prefix!r} on ws://{show_address(host, port)}", file=sys.stderr, flush=True)
            try:
                await stop.wait()
            finally:
                # No client can call or drive from here on; a teleop client
                # the server drops is stopped like one that left.
                await asyncio.to_thread(server.stop)
                await asyncio.to_thread(feed.close)
                await teleop.close()
                await services.close()  # and each robot driven from here gets its stop
        finally:
            await client.close()
    finally:
        await asyncio.to_thread(server.stop)  # again, on the early returns: a no-op when stopped
    return 0


def run_server(args: argparse.Namespace, host: str, port: int) -> int:
    # The SDK logs each client's connect and disconnect at INFO; its warnings stay.
    logging.getLogger("foxglove").setLevel(logging.WARNING)
    return run_process(serve, args, host, port)
