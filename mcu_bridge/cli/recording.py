"""`mcu-bridge record` and `replay`: the key space in an MCAP file.

One MCAP channel per Zenoh key (topic = the key), JSON message encoding,
and as each channel's schema the project's JSON Schema of that payload
(`mcu-bridge schema`; encoding "jsonschema", which Foxglove reads). A
message's log time is the attachment's `rx_ns` (when the bridge read the
frame from the serial port) and its sequence the attachment's `seq`.
Liveliness tokens (`alive`, `connected`) are channels of LivelinessEvent.
Channel metadata records the prefix and the key below it, so `replay
--prefix` can move a recording to another prefix.

Zenoh callbacks only queue a sample; one writer thread owns the file (the
event loop does no file I/O). `schema_for`, `channel_plan` and `Pacer` are
pure.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import queue
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import msgspec

from .. import __version__

LIVELINESS_KEYS = ("alive", "connected")


class LivelinessEvent(msgspec.Struct):
    """A liveliness token appearing ("put") or withdrawn ("delete")."""

    event: Literal["put", "delete"]


def _schemas() -> dict[str, dict]:
    from ..common.schemas import schemas
    from ..protocol import all_schemas

    docs = schemas()
    docs["liveliness"] = all_schemas({"liveliness": LivelinessEvent})["liveliness"]
    return docs


#: key below the prefix -> schema name in common.schemas.schemas()
_SCHEMA_OF = {
    "data": "message.data",
    "serial_number": "message.serial_number",
    "pid": "message.pid",
    "mag_calibration": "message.mag_calibration",
    "status": "status",
    "alive": "liveliness",
    "connected": "liveliness",
}


def split_key(key: str) -> tuple[str, str]:
    """(prefix, key below it) of a bridge key: the suffix is the known key
    the bridge publishes (`a/b/data` -> `a/b`, `data`), or its
    `bridges/<zenoh id>` token."""
    chunks = key.split("/")
    if len(chunks) >= 3 and chunks[-2] == "bridges":
        return "/".join(chunks[:-2]), "/".join(chunks[-2:])
    for suffix in _SCHEMA_OF:
        if key == suffix:
            return "", suffix
        if key.endswith("/" + suffix):
            return key[: -len(suffix) - 1], suffix
    head, _, tail = key.rpartition("/")
    return head, tail


def schema_for(suffix: str) -> str | None:
    """Name of the schema of the payloads under `<prefix>/<suffix>` (None: unknown key)."""
    return _SCHEMA_OF.get(suffix)


@dataclass(frozen=True)
class Item:
    key: str
    kind: str  # "sample" or "liveliness"
    payload: bytes
    log_time: int
    publish_time: int
    seq: int | None


def item_from_sample(sample, *, liveliness: bool) -> Item:
    import zenoh

    now = time.time_ns()
    key = str(sample.key_expr)
    if liveliness:
        event = "put" if sample.kind == zenoh.SampleKind.PUT else "delete"
        return Item(key, "liveliness", msgspec.json.encode(LivelinessEvent(event)), now, now, None)
    rx_ns, seq = now, None
    if sample.attachment is not None:
        with contextlib.suppress(ValueError, UnicodeDecodeError, TypeError):
            att = json.loads(sample.attachment.to_bytes())
            rx_ns = int(att.get("rx_ns", now))
            seq = int(att["seq"]) if "seq" in att else None
    return Item(key, "sample", sample.payload.to_bytes(), rx_ns, now, seq)


class McapSink:
    """Writes Items to an MCAP file: a channel (and its schema) per key as they come."""

    def __init__(self, stream) -> None:
        from mcap.writer import Writer

        self._writer = Writer(stream)
        self._writer.start(profile="", library=f"mcu-bridge {__version__}")
        self._schemas = _schemas()
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._counters: dict[str, int] = {}
        self.messages = 0

    def _channel(self, item: Item) -> int:
        cid = self._channels.get(item.key)
        if cid is not None:
            return cid
        prefix, suffix = split_key(item.key)
        name = schema_for(suffix) if item.kind == "sample" or suffix in LIVELINESS_KEYS else None
        if item.kind == "liveliness":
            name = "liveliness"
        schema_id = 0
        if name is not None:
            schema_id = self._schema_ids.get(name, 0)
            if not schema_id:
                doc = self._schemas[name]
                schema_id = self._writer.register_schema(
                    name=name, encoding="jsonschema", data=json.dumps(doc, sort_keys=True).encode()
                )
                self._schema_ids[name] = schema_id
        cid = self._writer.register_channel(
            topic=item.key,
            message_encoding="json",
            schema_id=schema_id,
            metadata={"prefix": prefix, "key": suffix, "kind": item.kind},
        )
        self._channels[item.key] = cid
        return cid

    def write(self, item: Item) -> None:
        cid = self._channel(item)
        seq = item.seq
        if seq is None or seq == 0:  # status and liveliness carry none: count them here
            seq = self._counters.get(item.key, 0) + 1
            self._counters[item.key] = seq
        self._writer.add_message(
            channel_id=cid, log_time=item.log_time, data=item.payload, publish_time=item.publish_time, sequence=seq & 0xFFFFFFFF
        )
        self.messages += 1

    def finish(self, metadata: dict[str, str]) -> None:
        self._writer.add_metadata("mcu-bridge", metadata)
        self._writer.finish()


def _writer_thread(stream, items: queue.SimpleQueue, result: dict, metadata: dict) -> None:
    with stream as f:
        sink = McapSink(f)
        while True:
            item = items.get()
            if item is None:
                break
            sink.write(item)
        sink.finish(metadata)
        result["messages"] = sink.messages
        result["channels"] = len(sink._channels)


async def record(client, args) -> int:
    """Record `<prefix>/**` (samples and liveliness) until --duration or a signal."""
    import signal

    path = Path(args.file)
    if path.exists() and not args.force:
        print(f"mcu-bridge record: {path} exists (--force overwrites it)", file=sys.stderr)
        return 2
    if not path.parent.is_dir():
        print(f"mcu-bridge record: cannot write {path}: no such directory {path.parent}", file=sys.stderr)
        return 2
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    items: queue.SimpleQueue = queue.SimpleQueue()
    result: dict = {}
    async with client:
        try:
            stream = open(path, "wb")
        except OSError as e:
            print(f"mcu-bridge record: cannot write {path}: {e.strerror or e}", file=sys.stderr)
            return 1
        selector = f"{client.prefix}/**"
        metadata = {"prefix": client.prefix, "version": __version__, "started_ns": str(time.time_ns())}
        writer = threading.Thread(target=_writer_thread, args=(stream, items, result, metadata), name="mcap-writer")
        writer.start()

        # On Zenoh threads: build the Item and queue it, nothing more.
        def on_sample(sample) -> None:
            items.put(item_from_sample(sample, liveliness=False))

        def on_token(sample) -> None:
            items.put(item_from_sample(sample, liveliness=True))

        session = client.session
        subs = [
            session.declare_subscriber(selector, on_sample),
            session.liveliness().declare_subscriber(selector, on_token, history=True),
        ]
        ends = f"for {args.duration:g} s, or until Ctrl-C" if args.duration else "until Ctrl-C"
        print(f"mcu-bridge record: recording {selector} into {path} {ends}", file=sys.stderr)
        try:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stop.wait(), args.duration)
        finally:
            for sub in subs:
                with contextlib.suppress(Exception):
                    sub.undeclare()
            items.put(None)
            await asyncio.to_thread(writer.join)
    print(f"mcu-bridge record: {result.get('messages', 0)} messages on {result.get('channels', 0)} channels in {path}", file=sys.stderr)
    return 0


# --- replay ---------------------------------------------------------------------


class Pacer:
    """Maps recorded log times to wall-clock deadlines at `speed`."""

    def __init__(self, first_log_time: int, start: float, speed: float = 1.0) -> None:
        self.t0 = first_log_time
        self.start = start
        self.speed = speed

    def deadline(self, log_time: int) -> float:
        return self.start + (log_time - self.t0) / 1e9 / self.speed


def retarget(key: str, prefix_meta: str | None, new_prefix: str | None) -> str:
    """The key to publish a recorded key under: `--prefix` replaces the recorded prefix."""
    if not new_prefix:
        return key
    if prefix_meta is not None and key.startswith(prefix_meta + "/"):
        return f"{new_prefix}/{key[len(prefix_meta) + 1:]}"
    _, suffix = split_key(key)
    return f"{new_prefix}/{suffix}"


def _scan(path: Path) -> tuple[int | None, dict[str, bytes], set[str]]:
    """The first log time, the first status of each status topic (served
    to status queries until the replay reaches one), and the prefixes recorded."""
    from mcap.reader import make_reader

    first: int | None = None
    statuses: dict[str, bytes] = {}
    prefixes: set[str] = set()
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if first is None:
                first = message.log_time
            meta = channel.metadata or {}
            prefixes.add(meta.get("prefix") or split_key(channel.topic)[0])
            if meta.get("key") == "status" and channel.topic not in statuses:
                statuses[channel.topic] = message.data
    return first, statuses, prefixes


def _replay_prefix(settings, recorded: set[str]) -> str | None:
    """The prefix to move every key to, None to keep the recorded ones.
    `--prefix` always moves them. A prefix from the environment or a
    config file is the bridge's setting, not a request to merge robots:
    it is kept out when the recording holds several, or when it is a
    pattern (an environment set up for watching `fleet/*`), and replay
    says so."""
    from ..common.config import valid_prefix

    prefix, source = settings.prefix, settings.prefix_from
    if prefix is None or source == "flag":
        return prefix
    if not valid_prefix(prefix):
        why = f"{prefix!r} is a pattern to read, not a prefix to publish under"
    elif len(recorded) > 1:
        why = f"{prefix!r} would merge the {len(recorded)} robots recorded ({', '.join(sorted(recorded))})"
    else:
        return prefix
    print(f"mcu-bridge replay: keeping the recorded prefixes: the {source}'s {why}; --prefix P moves them all",
          file=sys.stderr)
    return None


async def replay(args) -> int:
    """Republish a recording with its timing; answer `<p>/status` with the latest
    recorded status (marked as a replay) and every command with an error
    (there is no robot). Zenoh as `run` would have it from the same sources
    (client/settings.py: `serve`)."""
    import signal

    import zenoh

    from ..common.config import bridge_zenoh_config
    from ..common.requests import RequestError
    from .common import settings_of

    path = Path(args.file)
    if not path.is_file():
        print(f"mcu-bridge replay: no such file: {path}", file=sys.stderr)
        return 2
    try:
        first, first_status, recorded = await asyncio.to_thread(_scan, path)
    except Exception as e:  # not an MCAP file, or a truncated one
        print(f"mcu-bridge replay: {path} is not a readable MCAP file: {e}", file=sys.stderr)
        return 2
    if first is None:
        print(f"mcu-bridge replay: {path} has no messages", file=sys.stderr)
        return 1
    settings = settings_of(args, serve=True)
    new_prefix = _replay_prefix(settings, recorded)  # None: the recorded ones
    session = await asyncio.to_thread(zenoh.open, bridge_zenoh_config(settings.bridge))

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)

    # The file is read on a thread, one message at a time, into a small queue.
    messages: asyncio.Queue = asyncio.Queue(maxsize=1000)

    def read_all() -> None:
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
                if stop.is_set():
                    break
                fut = asyncio.run_coroutine_threadsafe(messages.put((channel, message)), loop)
                fut.result()
        asyncio.run_coroutine_threadsafe(messages.put(None), loop).result()

    publishers: dict[str, zenoh.Publisher] = {}
    tokens: dict[str, object] = {}
    latest_status: dict[str, bytes] = {}
    declared = []
    JSON = zenoh.Encoding.APPLICATION_JSON

    def serve_status(prefix: str):
        def on_query(q) -> None:
            body = latest_status.get(prefix)
            with contextlib.suppress(Exception):
                if body is not None:
                    q.reply(q.key_expr, body, encoding=JSON)
            with contextlib.suppress(Exception):
                getattr(q, "drop", lambda: None)()

        return on_query

    def refuse(q) -> None:
        err = RequestError("not_connected", "this is a replay of a recording (mcu-bridge replay): there is no robot")
        with contextlib.suppress(Exception):
            q.reply_err(err.to_json(), encoding=JSON)
        with contextlib.suppress(Exception):
            getattr(q, "drop", lambda: None)()

    served: set[str] = set()

    def serve(prefix: str) -> None:
        if prefix not in served:
            served.add(prefix)
            declared.append(session.declare_queryable(f"{prefix}/status", serve_status(prefix)))
            declared.append(session.declare_queryable(f"{prefix}/cmd/**", refuse))

    for topic, body in first_status.items():
        key = retarget(topic, split_key(topic)[0], new_prefix)
        prefix = split_key(key)[0]
        latest_status[prefix] = _replayed_status(body, prefix, path)
        serve(prefix)
    reader = asyncio.create_task(asyncio.to_thread(read_all))
    pacer: Pacer | None = None  # started by the first message, not by the reader's start-up
    count = 0
    try:
        while not stop.is_set():
            got = await messages.get()
            if got is None:
                break
            channel, message = got
            meta = channel.metadata or {}
            key = retarget(channel.topic, meta.get("prefix"), new_prefix)
            prefix, suffix = split_key(key)
            serve(prefix)
            if pacer is None:
                pacer = Pacer(first, time.monotonic(), args.speed)
            wait = pacer.deadline(message.log_time) - time.monotonic()
            if wait > 0:
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(stop.wait(), wait)
                if stop.is_set():
                    break
            if meta.get("kind") == "liveliness":
                if suffix.startswith("bridges/"):
                    continue  # names a Zenoh session of the recorded bridge, which a replay is not
                event = json.loads(message.data).get("event")
                if event == "put" and key not in tokens:
                    tokens[key] = session.liveliness().declare_token(key)
                elif event == "delete" and key in tokens:
                    tokens.pop(key).undeclare()
                continue
            if suffix == "status":
                latest_status[prefix] = _replayed_status(message.data, prefix, path)
            pub = publishers.get(key)
            if pub is None:
                pub = publishers[key] = session.declare_publisher(key, encoding=JSON)
            att = b'{"seq":%d,"rx_ns":%d}' % (message.sequence, time.time_ns())
            body = latest_status[prefix] if suffix == "status" else message.data
            pub.put(body, attachment=att)
            count += 1
    finally:
        stop.set()
        # Unblock the reader thread if it waits on a full queue.
        while not messages.empty():
            messages.get_nowait()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(reader, 5)
        for t in tokens.values():
            with contextlib.suppress(Exception):
                t.undeclare()
        for d in declared + list(publishers.values()):
            with contextlib.suppress(Exception):
                d.undeclare()
        await asyncio.to_thread(session.close)
    print(f"mcu-bridge replay: published {count} samples from {path}", file=sys.stderr)
    return 0


def _replayed_status(body: bytes, prefix: str, path: Path) -> bytes:
    """A recorded status as the replay serves it: under the prefix it is
    replayed at, and saying it is a replay (its `state` is the recorded one)."""
    with contextlib.suppress(ValueError, TypeError):
        doc = json.loads(body)
        if isinstance(doc, dict):
            doc["prefix"] = prefix
            doc["replay"] = path.name
            return json.dumps(doc).encode()
    return body


# --- the subcommands ----------------------------------------------------------


def add_parsers(sub) -> None:
    from ..client.settings import positive_number, positive_seconds
    from .common import add_client_arguments

    p = sub.add_parser("record", help="record every key of a robot (or a fleet) into an MCAP file")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--duration", type=positive_seconds, metavar="SECONDS", help="stop after this long (default: Ctrl-C)")
    p.add_argument("--force", action="store_true", help="overwrite an existing file")
    add_client_arguments(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("replay", help="republish an MCAP recording with its original timing")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--speed", type=positive_number, default=1.0, metavar="X", help="time factor (default: 1; 2 is twice as fast)")
    add_client_arguments(
        p,
        serve=True,
        timeout=False,
        prefix_help="publish under this prefix instead of the recorded one(s) (default: $MCU_BRIDGE_PREFIX, the config file's, "
        "or the recorded ones)",
    )
    p.set_defaults(func=cmd_replay)


def cmd_record(args) -> int:
    from .common import client_of, run_client

    return run_client(lambda: record(client_of(args), args))


def cmd_replay(args) -> int:
    from .common import run_client

    return run_client(lambda: replay(args))
