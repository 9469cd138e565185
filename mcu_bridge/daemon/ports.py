"""What to tell the user when the serial port cannot be opened.

Small, self-contained helpers the serial link and `mcu-bridge run` call:
a hint when no robot is attached, a clear error for a path that is not a
serial device, and the process that holds a port another bridge (or a
terminal program) has open.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path


def no_mcu_message() -> str:
    return "no LGDXRobot2 found (USB id 0483:5740 or 1209:7689); try --simulate or --port PATH"


def not_a_serial_device(path: str) -> str | None:
    """Why `path` cannot be the MCU's port, or None if it may be (or does
    not exist yet: a missing path is waited for, as after an unplug)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    except OSError as e:
        return None if e.errno in (errno.EACCES, errno.EPERM) else f"--port {path}: {e.strerror}"
    if stat.S_ISDIR(st.st_mode):
        return f"--port {path} is a directory, not a serial device"
    if not stat.S_ISCHR(st.st_mode):
        kind = "a regular file" if stat.S_ISREG(st.st_mode) else "not a character device"
        return f"--port {path} is {kind}, not a serial device (a tty such as /dev/ttyACM0)"
    try:
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError:
        return None  # busy or not permitted: the link reports that, with the holder
    try:
        if not os.isatty(fd):
            return f"--port {path} is a character device but not a tty, not a serial device"
    finally:
        os.close(fd)
    return None


def holders(path: str) -> list[tuple[int, str]]:
    """(PID, name) of the processes that have `path` open (those we may look at)."""
    try:
        target = os.path.realpath(path)
    except OSError:
        return []
    me = os.getpid()
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == me:
            continue
        try:
            for fd in (proc / "fd").iterdir():
                try:
                    if os.readlink(fd) == target:
                        name = (proc / "comm").read_text().strip()
                        found.append((int(proc.name), name))
                        break
                except OSError:
                    continue
        except OSError:
            continue
    return sorted(found)


def describe_open_error(port: str, exc: BaseException) -> str:
    """The message for a failed open, with who holds the port where that can be found."""
    code = getattr(exc, "errno", None)
    # pyserial's message repeats the errno and the path ("[Errno 2] could not
    # open port P: [Errno 2] No such file or directory: 'P'"): the path and
    # the OS's words, once each, say it all.
    msg = f"{port}: {os.strerror(code)}" if isinstance(code, int) and code > 0 else str(exc)
    busy = "exclusively lock" in str(exc) or code in (errno.EBUSY, errno.EAGAIN)
    if busy and port != "auto":
        held = holders(port)
        if held:
            who = ", ".join(f"PID {pid} ({name})" for pid, name in held)
            return f"{port} is held by {who}"
        return f"{port} is in use by another process"
    if "Permission denied" in msg or code == errno.EACCES:
        return f"{msg} (is this user in the dialout group?)"
    return msg
