"""CommandServer: Zenoh queries -> commands -> replies.

A query on `<prefix>/cmd/<name>` is parsed and validated (`parse_request`),
handed to the command router, and answered once the router is done: a
reply, or a reply_err with the contract's error body. One queryable on
`<prefix>/cmd/**` takes every command query, and answers unknown names and
wildcards, which must never fire a command. `<prefix>/status` answers with
the status document.

Queries arrive on Zenoh threads and are only handed to the loop. Replies
leave from threads of their own (SendThreads), and so does every query's
end (`_finish`, which sends the querier its final message): both wait while
the querier's link is congested, so neither ever happens on the loop, and
a congested querier never stalls it. What is in flight is bounded: beyond
MAX_QUERIES_IN_FLIGHT a query is answered `busy` at once instead of
becoming one more task, and beyond MAX_PENDING_REPLIES it is not answered
at all.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
from collections.abc import Callable

import msgspec
import zenoh

from ..common.requests import OkReply, RequestError, parse_request
from ..common.status import BridgeStatus
from ..protocol import COMMANDS, Command
from .send_threads import SendThreads
from .zenoh_glue import JSON, on_loop

# The bridge's parts log as the bridge: its log lines read as they always have.
log = logging.getLogger(__name__)

OK_JSON = msgspec.json.encode(OkReply())
#: Commands being executed at once; beyond this a query is answered `busy`
#: at once instead of becoming one more task (a flood must stay bounded).
#: (Replies count until sent, and the count drops on the loop a moment after
#: a reply left, so a client with N queries outstanding can look like 2N.)
MAX_QUERIES_IN_FLIGHT = 512
#: Replies waiting for the reply threads before new queries get none at all.
MAX_PENDING_REPLIES = 4 * MAX_QUERIES_IN_FLIGHT


def _finish(query) -> None:
    """Finalize a query now (it would be, when garbage-collected): the
    querier learns at once that no more replies are coming."""
    drop = getattr(query, "drop", None)  # Query.drop is not in every zenoh 1.x
    if drop is not None:
        drop()


def _send_reply(query: zenoh.Query, payload: bytes, key: str | None = None) -> None:
    try:
        query.reply(key or query.key_expr, payload, encoding=JSON)
    except Exception as e:  # the querier may be gone; nothing to keep
        log.debug("reply failed: %s", e)
    finally:
        _finish(query)


def _send_reply_err(query: zenoh.Query, body: bytes) -> None:
    try:
        query.reply_err(body, encoding=JSON)
    except Exception as e:
        log.debug("reply_err failed: %s", e)
    finally:
        _finish(query)


class CommandServer:
    def __init__(self, prefix: str, *, status: Callable[[], BridgeStatus]) -> None:
        self.prefix = prefix
        self._status = status
        #: The CommandRouter, given by `serve`.
        self.router = None
        self.invalid_requests = 0
        self.queries_busy = 0
        self.replies_dropped = 0
        self._queries: set[asyncio.Future] = set()
        self._declared: list = []
        self._cmd_prefix = f"{prefix}/cmd/"
        self._loop: asyncio.AbstractEventLoop | None = None
        self._encoder = msgspec.json.Encoder()
        # Replies leave from threads: a reply blocks while the querier's link is congested.
        self._replies = SendThreads()

    def serve(self, session: zenoh.Session, router) -> None:
        """Declare the command and status queryables: from now on queries
        are answered, through `router`."""
        self.router = router
        self._loop = loop = asyncio.get_running_loop()
        # One queryable for every command, the catch-all included: a query
        # then costs one Zenoh callback and one hand-off to the loop. (With a
        # queryable per command beside `cmd/**`, every command came twice,
        # and the catch-all's copy went through the loop only to be dropped.)
        self._declared.append(session.declare_queryable(f"{self.prefix}/cmd/**", self._on_command_query))
        self._declared.append(session.declare_queryable(f"{self.prefix}/status", on_loop(loop, self._on_status_query)))

    def _on_command_query(self, query: zenoh.Query) -> None:
        """On a Zenoh thread: sort the query by its key, parse a command's
        request (a pure function of the query: the Struct, or the error to
        answer), and hand it to the loop in one call. Nothing else: no state
        of the bridge, and no query's end, which can wait on a congested
        querier. Parsing here, where the query already is, leaves the loop
        less to do after its wake-up."""
        key = str(query.key_expr)
        name = key[len(self._cmd_prefix) :] if key.startswith(self._cmd_prefix) else None
        if name in COMMANDS:  # exact: a command's name has no wildcard
            try:
                payload = query.payload
                payload = payload.to_bytes() if payload is not None else None
                # A payload wins over the selector's parameters (parse_request).
                params = None if payload or query.parameters.is_empty() else dict(query.parameters)
                arg = parse_request(name, payload, params)
            except RequestError as err:
                arg = err
            except Exception as e:  # a bug: answered, and logged on the loop
                arg = RequestError("internal", f"{name}: {type(e).__name__}: {e}")
            handler = self._on_command
        else:
            handler, arg = self._on_other, key
        try:
            self._loop.call_soon_threadsafe(handler, arg, query)
        except RuntimeError:
            pass  # the loop is closed: we are shutting down

    def _on_other(self, key: str, query: zenoh.Query) -> None:
        """Not a command's own key: an unknown command, or a wildcard, which
        must never fire a command."""
        wildcard = any(c in key for c in "*$")
        if wildcard and "cmd" not in key.split("/"):
            # Aimed elsewhere and only crossing cmd/** (`**/status` from
            # `mcu-bridge list`): no client's mistake, nothing to count.
            self._replies.submit(_finish, query)
            return
        if wildcard:
            err = RequestError("invalid_request", f"wildcard selector {key!r}: name exactly one command")
        else:
            tail = key[len(self._cmd_prefix) :] if key.startswith(self._cmd_prefix) else key
            err = RequestError("invalid_request", f"unknown command {tail!r} (known: {', '.join(COMMANDS)})")
        self.invalid_requests += 1
        self._reply_err(query, err)

    def _on_command(self, cmd: Command | RequestError, query: zenoh.Query) -> None:
        """On the loop: a parsed command (or its request's error), executed
        and answered within the bounds."""
        if isinstance(cmd, RequestError):
            if cmd.code == "invalid_request":
                self.invalid_requests += 1
            else:
                log.error("parsing a request failed: %s", cmd.message)
            self._reply_err(query, cmd)
            return
        name = cmd.name
        pending = self._replies.pending
        if pending >= MAX_PENDING_REPLIES:
            self._drop(query)
            return
        if len(self._queries) + pending >= MAX_QUERIES_IN_FLIGHT:
            self.queries_busy += 1
            self._reply_err(query, RequestError("busy", f"{name}: {MAX_QUERIES_IN_FLIGHT} commands already in flight; retry later"))
            return
        try:
            # Most commands are written right here (the writer idle): no task
            # and no extra loop iteration before the bytes leave, and the
            # reply is on its way before the router's follow-ups.
            fut = self.router.start(cmd, written=functools.partial(self._reply, query, OK_JSON))
        except RequestError as err:
            self._reply_err(query, err)
            return
        except Exception as e:
            log.exception("%s failed", name)
            self._reply_err(query, RequestError("internal", f"{name}: {type(e).__name__}: {e}"))
            return
        if fut is not None:
            self._queries.add(fut)
            fut.add_done_callback(functools.partial(self._query_done, query, cmd))

    def _query_done(self, query: zenoh.Query, cmd, fut: asyncio.Future) -> None:
        self._queries.discard(fut)
        if fut.cancelled():  # the shutdown cancels what is still in flight
            self._reply_err(query, RequestError("shutting_down", f"{cmd.name}: the bridge is shutting down"))
            return
        err = fut.exception()
        if err is None:
            result = fut.result()
            self._reply(query, OK_JSON if result is None else self._encoder.encode(result))
        elif isinstance(err, RequestError):
            self._reply_err(query, err)
        else:
            log.error("%s failed", cmd.name, exc_info=err)
            self._reply_err(query, RequestError("internal", f"{cmd.name}: {type(err).__name__}: {err}"))

    def _reply(self, query: zenoh.Query, payload: bytes) -> None:
        self._submit_reply(_send_reply, query, payload)

    def _reply_err(self, query: zenoh.Query, err: RequestError) -> None:
        if self._replies.pending >= MAX_PENDING_REPLIES:
            self._drop(query)  # an error's body queued behind a congested querier is as much as any reply's
            return
        self._submit_reply(_send_reply_err, query, err.to_json())

    def _submit_reply(self, fn, query, body: bytes) -> None:
        # Off the loop: a congested querier must not stall the serial side.
        # Counted until sent, so replies stuck behind one count as in flight.
        self._replies.submit(fn, query, body)

    def _drop(self, query: zenoh.Query) -> None:
        """Replies are stuck behind congested queriers: answering this query
        would only queue more. It gets none, and its querier times out. Its
        end still waits like a reply, so it goes the replies' way too; the
        queue grows by one small item per such query, for as long as the
        congestion lasts (Zenoh closes a link that stays blocked)."""
        self.replies_dropped += 1
        self._replies.submit(_finish, query)

    def _on_status_query(self, query: zenoh.Query) -> None:
        if self._replies.pending >= MAX_PENDING_REPLIES:
            self._drop(query)
            return
        # On its own key, not a fleet query's `*/status`: the reply says which
        # robot it is, and an access-control policy can allow it by prefix.
        key = f"{self.prefix}/status"
        self._submit_reply(lambda q, body: _send_reply(q, body, key), query, self._encoder.encode(self._status()))

    # --- shutdown (in the bridge's order) ---------------------------------

    def undeclare(self) -> None:
        """No query arrives any more."""
        for q in self._declared:
            with contextlib.suppress(Exception):
                q.undeclare()
        self._declared.clear()

    async def cancel_in_flight(self, timeout: float) -> None:
        """Cancel the commands still in flight: each is answered `shutting_down`."""
        for task in list(self._queries):
            task.cancel()
        if self._queries:
            await asyncio.wait(self._queries, timeout=timeout)

    async def close_replies(self, timeout: float) -> None:
        """Send what is queued, then reply in the caller (off the loop,
        bounded: a reply stuck on a congested querier must not hold the
        shutdown; Zenoh closes that link in the end anyway)."""
        self._replies.close()
        if not await asyncio.to_thread(self._replies.join, timeout):
            log.warning("a reply is still stuck on a congested querier; closing the session anyway")
