"""The few Zenoh helpers the bridge's parts share: the hand-over of a Zenoh
callback to the event loop, the attachment every sample carries, and the
count of the session's links.
"""

from __future__ import annotations

import asyncio

import zenoh

JSON = zenoh.Encoding.APPLICATION_JSON


def on_loop(loop: asyncio.AbstractEventLoop, handler, *args):
    """A Zenoh callback that runs `handler(*args, obj)` on `loop`."""

    def callback(obj) -> None:
        # On a Zenoh thread: hand over and return at once.
        try:
            loop.call_soon_threadsafe(handler, *args, obj)
        except RuntimeError:
            pass  # the loop is closed: we are shutting down

    return callback


#: The attachment of every sample, `ATTACHMENT % (seq, rx_ns)`: host-side
#: metadata rides there so the payload keeps the contract's exact shape, a
#: per-key sequence number and the receive time.
ATTACHMENT = b'{"seq":%d,"rx_ns":%d}'


def attachment(seq: int, rx_ns: int) -> bytes:
    return ATTACHMENT % (seq, rx_ns)


def zenoh_links(session: zenoh.Session | None) -> int:
    """How many routers and peers the session has a link to right now."""
    if session is None:
        return 0
    try:
        return len(list(session.info.routers_zid())) + len(list(session.info.peers_zid()))
    except Exception:
        return 0
