"""The exporter process: the Zenoh subscribers that keep the fleet snapshot
current (`client.discovery.FleetWatch`), prometheus_client's HTTP server
for `/metrics`, and the life of the process (SIGTERM or Ctrl-C ends it
with exit 0; a failure to start is one plain line and exit 1, or 2 for a
listen address that cannot be).

Zenoh's callbacks run on Zenoh's threads and only store the latest
payload; scrapes run on the HTTP server's threads and only read it. The
event loop just waits for the signal.
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import logging
import socket
import sys

from prometheus_client import CollectorRegistry, ProcessCollector, start_http_server

from ..client.discovery import FleetWatch
from ..client.fleet_snapshot import FleetSnapshot
from ..client.front_end import open_client, run_process, stop_on_signals
from ..common.listen import ListenError, show_address
from ..common.zenoh_errors import RUNTIME, USAGE
from .metrics import FleetCollector

log = logging.getLogger("mcu_bridge.exporter")


def listen(host: str, port: int, registry: CollectorRegistry):
    """prometheus_client's threaded HTTP server on exactly `host`. Raises
    ListenError with the line to print."""
    where = show_address(host, port)
    try:
        httpd, _thread = start_http_server(port, addr=host, registry=registry)
    except socket.gaierror:
        raise ListenError(USAGE, f"cannot listen on {where}: no such host") from None
    except OSError as e:
        if e.errno == errno.EADDRINUSE:
            raise ListenError(RUNTIME, f"port {port} already in use ({where}): is another exporter running? (--listen another port)") from None
        if e.errno == errno.EADDRNOTAVAIL:
            raise ListenError(USAGE, f"cannot listen on {where}: no such address on this machine") from None
        raise ListenError(RUNTIME, f"cannot listen on {where}: {e.strerror or e}") from None
    return httpd


def _close_http(httpd) -> None:
    httpd.shutdown()  # returns once serve_forever has ended
    httpd.server_close()


async def serve(args: argparse.Namespace, host: str, port: int) -> int:
    stop = stop_on_signals()

    snapshot = FleetSnapshot(forget=args.forget)
    registry = CollectorRegistry(auto_describe=False)
    registry.register(FleetCollector(snapshot))
    ProcessCollector(registry=registry)  # the exporter's own process_* metrics
    try:
        httpd = await asyncio.to_thread(listen, host, port, registry)  # a host name may need DNS
    except ListenError as e:
        print(f"mcu-bridge: {e.line}", file=sys.stderr)
        return e.code
    try:
        client = await open_client(args, stop_on_exit=False)  # it never sends a command
        if client is None:
            return 1
        try:
            watch = FleetWatch(client.session, args.prefix, snapshot)
            print(
                f"mcu-bridge exporter for {args.prefix!r} on http://{show_address(host, port)}/metrics", file=sys.stderr, flush=True
            )
            await stop.wait()
            await asyncio.to_thread(watch.close)
        finally:
            await client.close()
    finally:
        await asyncio.to_thread(_close_http, httpd)
    return 0


def run_exporter(args: argparse.Namespace, host: str, port: int) -> int:
    return run_process(serve, args, host, port)
