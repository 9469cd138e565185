"""McuClient: talk to a bridge from Python without knowing the key space.

    async with McuClient(prefix="mcu") as robot:
        await robot.inverse_kinematics(x=0.2, y=0, rotation=0)
        async for data in robot.data():
            print(data.transform)
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from typing import Any

import msgspec
import zenoh

from ..common.requests import ErrorReply
from ..common.session import DEFAULT_ENDPOINT, zenoh_config
from ..common.status import BridgeStatus
from ..common.zenoh_async import Subscription, get_replies
from ..common.zenoh_errors import plain_error
from ..protocol import (
    COMMANDS,
    FRAME_KEY,
    McuData,
    McuMagCalibrationData,
    McuPid,
    McuSerialNumber,
    decode_frame_json,
    parse_command,
)

_REPLY_TYPES = {c.name: c.reply for c in COMMANDS.values() if c.reply is not None}


def _moves(name: str, args: dict) -> bool | None:
    """True for a command that sets a non-zero velocity, False for a stop,
    None for anything that is not a motion command."""
    if name == "inverse_kinematics":
        values = [args.get(k, 0) for k in ("x", "y", "rotation")]
    elif name == "motor":
        values = [args.get("velocity", 0)]
    else:
        return None
    return any(v != 0 for v in values)


class McuError(Exception):
    """An error reply from the bridge (`code` is one of the contract's codes),
    `no_reply` when no bridge answered, or `unreachable` when Zenoh could
    not reach the endpoint at all."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class McuClient:
    def __init__(
        self,
        prefix: str = "mcu",
        *,
        connect: list[str] | None = None,
        mode: str | None = None,
        config_file: str | None = None,
        session: zenoh.Session | None = None,
        timeout: float = 5.0,
        validate: bool = True,
        stop_on_exit: bool = True,
    ) -> None:
        """`connect` defaults to the bridge's default endpoint and `mode` to
        "client"; with a Zenoh `config_file`, what is not given comes from
        the file instead. With `stop_on_exit`, leaving `async with` (or
        `close()`) sends a stop if this client sent a moving command since
        its last stop: a script that ends or crashes in the block does not
        leave the robot driving until the watchdog notices."""
        self.prefix = prefix
        self.timeout = timeout
        self.validate = validate
        self.stop_on_exit = stop_on_exit
        self._moved = False
        self._moves_sent = 0  # moving commands sent: a stop clears _moved only if none was sent meanwhile
        self._session = session
        self._own_session = session is None
        self._parent: McuClient | None = None  # see sharing()
        self._opening = asyncio.Lock()
        explicit = {f"zenoh.{k}" for k, v in (("mode", mode), ("connect", connect)) if v is not None}
        mode = mode or "client"
        if connect is None and not config_file:
            connect = [DEFAULT_ENDPOINT]
        self._conf_args = dict(
            mode=mode,
            connect=connect,
            listen=[] if mode == "client" and not config_file else None,
            config_file=config_file,
            explicit=frozenset(explicit),
        )

    def sharing(self, prefix: str) -> McuClient:
        """A client of the bridge at `prefix` over this client's session
        (one session for many robots: the dashboard's fleet page). Opening
        it opens this one if it is not open yet; closing it leaves the
        session to this one, which must be closed last."""
        other = McuClient(prefix, session=self._session, timeout=self.timeout, validate=self.validate, stop_on_exit=self.stop_on_exit)
        other._parent, other._own_session = self, False
        return other

    async def open(self) -> McuClient:
        # One session however many callers open at once (sharing clients do).
        async with self._opening:
            if self._session is None and self._parent is not None:
                self._session = (await self._parent.open()).session
            elif self._session is None:
                conf = zenoh_config(**self._conf_args)
                try:
                    self._session = await asyncio.to_thread(zenoh.open, conf)
                except zenoh.ZError as e:  # nothing listens at the endpoint, for one
                    raise McuError("unreachable", plain_error(e, connect=self._conf_args["connect"])[1]) from None
        return self

    async def close(self) -> None:
        if self._moved and self.stop_on_exit and self._session is not None:
            try:
                await asyncio.wait_for(self.stop(), min(self.timeout, 2.0) + 0.5)
            except (McuError, asyncio.TimeoutError):
                pass  # the bridge's watchdog stops the robot in any case
        if self._session is not None and self._own_session:
            await asyncio.to_thread(self._session.close)
        self._session = None

    async def __aenter__(self) -> McuClient:
        return await self.open()

    async def __aexit__(self, *exc) -> None:
        await self.close()

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("McuClient is not open (use `async with` or await open())")
        return self._session

    # --- commands ---------------------------------------------------------

    async def call(self, name: str, args: dict[str, Any] | None = None, **kwargs: Any):
        """Send one command. Returns the decoded reply frame for gets, else None.
        Raises McuError (invalid_request locally, before anything is sent,
        when `validate` is on)."""
        args = {**(args or {}), **kwargs}
        if self.validate:
            try:
                parse_command(name, args)
            except ValueError as e:
                raise McuError("invalid_request", str(e)) from None
        payload = msgspec.json.encode(args) if args else None
        moving = _moves(name, args)
        if moving:
            self._moved = True  # before sending: a timed-out command may still have moved it
            self._moves_sent += 1
        moves_before = self._moves_sent
        body = await self._query(f"{self.prefix}/cmd/{name}", payload)
        if moving is False and name == "inverse_kinematics" and self._moves_sent == moves_before:
            # (Only if nothing moving was sent while this stop was on its
            # way: that command may have reached the bridge after it.)
            self._moved = False
        reply_type = _REPLY_TYPES.get(name)
        if reply_type is None:
            return None
        return decode_frame_json(body, reply_type)

    async def _query(self, selector: str, payload: bytes | None) -> bytes:
        started = time.monotonic()
        try:
            replies = await get_replies(self.session, selector, payload=payload, timeout=self.timeout, every_reply=True)
        except zenoh.ZError as e:
            raise McuError("unreachable", plain_error(e)[1]) from None
        if len(replies) > 1 and "*" not in selector:
            # Two bridges serve this prefix: the command reached both robots.
            raise McuError(
                "conflict",
                f"{len(replies)} bridges answered {selector}: more than one robot uses prefix {self.prefix!r} "
                "(see `conflict` in their status)",
            )
        for reply in replies:
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        for reply in replies:
            body = reply.err.payload.to_bytes()
            try:
                err = msgspec.json.decode(body, type=ErrorReply)
            except msgspec.DecodeError:
                raise McuError("internal", body.decode("utf-8", "replace")) from None
            raise McuError(err.error, err.message)
        if time.monotonic() - started < self.timeout * 0.9:
            # Zenoh ended the query early: no queryable matches it at all, or
            # a secure router's policy let none see it.
            raise McuError(
                "no_reply",
                f"no bridge serves {selector} (none with prefix {self.prefix!r} is reachable, or this identity may not send it)",
            )
        raise McuError("no_reply", f"no bridge answered {selector} within {self.timeout:g} s")

    async def software_emergency_stop(self, enabled: bool) -> None:
        await self.call("software_emergency_stop", enabled=enabled)

    async def inverse_kinematics(self, x: float, y: float, rotation: float) -> None:
        await self.call("inverse_kinematics", x=x, y=y, rotation=rotation)

    async def stop(self) -> None:
        """inverse_kinematics 0, 0, 0."""
        await self.inverse_kinematics(0.0, 0.0, 0.0)

    async def motor(self, motor: int, velocity: float) -> None:
        await self.call("motor", motor=motor, velocity=velocity)

    async def set_pid_speed(self, pid_speed: list[float]) -> None:
        await self.call("set_pid_speed", pid_speed=pid_speed)

    async def get_pid(self) -> McuPid:
        return await self.call("get_pid")

    async def set_pid(self, motor: int, level: int, p: float, i: float, d: float) -> None:
        await self.call("set_pid", motor=motor, level=level, p=p, i=i, d=d)

    async def save_pid(self) -> None:
        await self.call("save_pid")

    async def set_motor_maximum_speed(self, speed: list[float]) -> None:
        await self.call("set_motor_maximum_speed", speed=speed)

    async def get_serial_number(self) -> McuSerialNumber:
        return await self.call("get_serial_number")

    async def reset_transform(self) -> None:
        await self.call("reset_transform")

    async def get_mag_calibration(self) -> McuMagCalibrationData:
        return await self.call("get_mag_calibration")

    async def set_mag_calibration(
        self, hard_iron_max: list[float], hard_iron_min: list[float], soft_iron_matrix: list[float]
    ) -> None:
        await self.call(
            "set_mag_calibration",
            hard_iron_max=hard_iron_max,
            hard_iron_min=hard_iron_min,
            soft_iron_matrix=soft_iron_matrix,
        )

    async def status(self) -> BridgeStatus:
        body = await self._query(f"{self.prefix}/status", None)
        return msgspec.json.decode(body, type=BridgeStatus)

    # --- telemetry --------------------------------------------------------

    async def subscribe(self, key: str, type: type | None = None, *, maxlen: int = 1000) -> AsyncIterator:
        """Decoded payloads published under `<prefix>/<key>`."""
        if type in FRAME_KEY:  # telemetry: null (NaN on the wire) becomes NaN again
            decode = lambda b: decode_frame_json(b, type)  # noqa: E731
        else:
            decode = (msgspec.json.Decoder(type) if type is not None else msgspec.json.Decoder()).decode
        with Subscription(self.session, f"{self.prefix}/{key}", maxlen=maxlen) as sub:
            async for sample in sub:
                yield decode(sample.payload.to_bytes())

    def data(self, *, maxlen: int = 1000) -> AsyncIterator[McuData]:
        """Every McuData frame (100 Hz), as Structs."""
        return self.subscribe("data", McuData, maxlen=maxlen)

    async def wait_connected(self, timeout: float = 10.0) -> None:
        """Return once the bridge's serial link is up (`<prefix>/connected`)."""
        with Subscription(self.session, f"{self.prefix}/connected", liveliness=True) as sub:
            async def first_put():
                async for sample in sub:
                    if sample.kind == zenoh.SampleKind.PUT:
                        return

            await asyncio.wait_for(first_put(), timeout)
