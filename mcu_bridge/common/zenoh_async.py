"""Zenoh's callback API as asyncio: a get that returns its replies, and a
subscription that is an async iterator. Callbacks run on Zenoh's threads and
only hand their object to the loop."""

from __future__ import annotations

import asyncio
import collections

import zenoh


async def get_replies(
    session: zenoh.Session,
    selector: str,
    *,
    payload: bytes | None = None,
    timeout: float = 5.0,
    liveliness: bool = False,
    every_reply: bool = False,
) -> list[zenoh.Reply]:
    """All replies to one query, once Zenoh says the query is finished
    (with `liveliness`, one reply per live token matching `selector`; with
    `every_reply`, replies with the same key are not merged into one, so two
    answerers are seen as two)."""
    loop = asyncio.get_running_loop()
    replies: list[zenoh.Reply] = []
    done = loop.create_future()

    def on_reply(reply: zenoh.Reply) -> None:
        try:
            loop.call_soon_threadsafe(replies.append, reply)
        except RuntimeError:
            pass

    def on_done() -> None:
        def finish() -> None:
            if not done.done():
                done.set_result(None)

        try:
            loop.call_soon_threadsafe(finish)
        except RuntimeError:
            pass

    kwargs = {"timeout": timeout}
    if payload is not None:
        kwargs["payload"] = payload
    if every_reply:
        kwargs["consolidation"] = zenoh.ConsolidationMode.NONE
    # With a callback handler, get() returns at once; replies arrive on Zenoh threads.
    getter = session.liveliness().get if liveliness else session.get
    getter(selector, zenoh.handlers.Callback(on_reply, on_done), **kwargs)
    # Zenoh ends the query itself at `timeout`; the margin only guards against a lost drop.
    await asyncio.wait_for(done, timeout + 2.0)
    return replies


class Subscription:
    """`async for sample in Subscription(session, key)`. Keeps at most
    `maxlen` samples unread; older ones are dropped first (a slow reader
    sees the newest state, and memory stays bounded)."""

    def __init__(self, session: zenoh.Session, key: str, *, maxlen: int = 1000, liveliness: bool = False) -> None:
        self._loop = asyncio.get_running_loop()
        self._items: collections.deque = collections.deque(maxlen=maxlen)
        self._ready = asyncio.Event()
        self.dropped = 0
        if liveliness:
            self._sub = session.liveliness().declare_subscriber(key, self._on_sample, history=True)
        else:
            self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._loop.call_soon_threadsafe(self._push, sample)
        except RuntimeError:
            pass

    def _push(self, sample) -> None:
        if len(self._items) == self._items.maxlen:
            self.dropped += 1
        self._items.append(sample)
        self._ready.set()

    def __aiter__(self):
        return self

    async def __anext__(self) -> zenoh.Sample:
        while not self._items:
            if self._sub is None:
                raise StopAsyncIteration
            self._ready.clear()
            await self._ready.wait()
        return self._items.popleft()

    async def next(self, timeout: float) -> zenoh.Sample:
        """The next sample, or TimeoutError after `timeout` seconds."""
        return await asyncio.wait_for(self.__anext__(), timeout)

    def close(self) -> None:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:
                pass
            self._sub = None
            self._ready.set()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
