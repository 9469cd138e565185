"""systemd's notify protocol (sd_notify(3)), in the few lines it needs.

Under `Type=notify` systemd hands the service a datagram socket in
`NOTIFY_SOCKET` and, with `WatchdogSec=`, a period in `WATCHDOG_USEC`. The
daemon says `READY=1` once it serves, `STATUS=...` lines a person reads in
`systemctl status`, `STOPPING=1` when it shuts down, and `WATCHDOG=1` at
half the period from its event loop, so a loop that hangs (the motion
watchdog lives on it) stops the pings and systemd kills and restarts the
daemon, whose connect stop then halts the robot.

Without `NOTIFY_SOCKET` every call here does nothing.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
from collections.abc import Callable, Mapping

log = logging.getLogger(__name__)

#: Seconds each EXTEND_TIMEOUT_USEC message buys while the start goes on
#: (the loop sends one at least every second).
EXTEND_START = 5.0


class Notifier:
    """One datagram per message to systemd's socket; never raises."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        path = env.get("NOTIFY_SOCKET") or None
        # A leading '@' names a socket in the abstract namespace.
        self._address = "\0" + path[1:] if path and path.startswith("@") else path
        self._sock: socket.socket | None = None
        self.watchdog_period = _watchdog_period(env)
        self._last_status: str | None = None

    @property
    def enabled(self) -> bool:
        return self._address is not None

    def send(self, *fields: str) -> None:
        if self._address is None:
            return
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)  # a datagram to a local socket; never waits on the loop
            self._sock.sendto("\n".join(fields).encode(), self._address)
        except OSError as e:  # systemd gone or the socket full: the service runs on regardless
            log.debug("sd_notify %s: %s", fields, e)

    def status(self, text: str) -> None:
        """A STATUS= line, sent only when it changed."""
        if text != self._last_status:
            self._last_status = text
            self.send(f"STATUS={text}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _watchdog_period(env: Mapping[str, str]) -> float | None:
    """Seconds between WATCHDOG=1 pings (half of WATCHDOG_USEC), or None when
    systemd asked for none, or asked another process (WATCHDOG_PID)."""
    usec = env.get("WATCHDOG_USEC")
    pid = env.get("WATCHDOG_PID")
    if not usec or (pid and pid.strip() != str(os.getpid())):
        return None
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 2e6 if value > 0 else None


async def keep_alive(notifier: Notifier, describe: Callable[[], str], *, starting: Callable[[], bool] = lambda: False) -> None:
    """Until cancelled: WATCHDOG=1 every half period (when systemd set one)
    and a STATUS= line whenever `describe()` changes. It runs on the event
    loop on purpose: pings stop when the loop stops. While `starting()`
    (a client-mode bridge waits for its router as long as it takes), it
    extends systemd's start timeout a few seconds at a time: a start that
    makes progress is never killed, a loop that hangs in it is."""
    period = notifier.watchdog_period
    step = min(period, 1.0) if period else 1.0  # STATUS= lines at least once a second
    loop = asyncio.get_running_loop()
    next_ping = loop.time()
    while True:
        notifier.status(describe())
        if starting():
            notifier.send(f"EXTEND_TIMEOUT_USEC={int(EXTEND_START * 1e6)}")
        now = loop.time()
        if period and now >= next_ping:
            notifier.send("WATCHDOG=1")
            next_ping = now + period
        wait = min(step, next_ping - loop.time()) if period else step
        await asyncio.sleep(max(0.0, wait))
