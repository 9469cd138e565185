"""CommandDecoder: host -> MCU byte stream in, command Structs out. Sans-IO.

This is the MCU's side of the command channel, used by the simulator and by
tests that check what reached the wire. Commands have no trailer, so they
are parsed by the length their code implies. Values are returned as they
came off the wire, without validation: a simulator has to see a motor 4
to behave like the firmware does with one.
"""

from __future__ import annotations

import msgspec.inspect as mi

from .commands import COMMAND_TYPES, Command
from .wire import HEADER, HEADER0, HEADER1


def _shape(cls: type[Command]) -> tuple[tuple[str, int], ...]:
    """(field, item count) for each field; count 0 means a scalar."""
    out = []
    for f in mi.type_info(cls).fields:
        out.append((f.name, f.type.min_length if isinstance(f.type, mi.ListType) else 0))
    return tuple(out)


_SPECS = {c.code[0]: (c, 3 + c.layout.size, _shape(c)) for c in COMMAND_TYPES}
MAX_COMMAND_LEN = max(length for _, length, _ in _SPECS.values())


def decode_command_at(buf, offset: int = 0) -> Command:
    """Decode the complete command starting at offset (header included)."""
    cls, _, shape = _SPECS[buf[offset + 2]]
    values = cls.layout.unpack_from(buf, offset + 3)
    kwargs = {}
    i = 0
    for name, count in shape:
        if count:
            kwargs[name] = list(values[i : i + count])
            i += count
        else:
            kwargs[name] = values[i]
            i += 1
    return cls(**kwargs)


class CommandDecoder:
    """Parses the command stream by length; keeps a partial command across
    calls, skips unknown codes and garbage one byte at a time."""

    __slots__ = ("_buf", "commands", "bytes_discarded")

    def __init__(self) -> None:
        self._buf = bytearray()
        #: Commands decoded, by wire code letter.
        self.commands: dict[str, int] = {}
        self.bytes_discarded = 0

    def feed(self, data) -> list[Command]:
        buf = self._buf
        buf += data
        n = len(buf)
        out: list[Command] = []
        p = 0
        while True:
            if not (p + 1 < n and buf[p] == HEADER0 and buf[p + 1] == HEADER1):
                q = buf.find(HEADER, p)
                if q < 0:
                    keep = 1 if n > p and buf[n - 1] == HEADER0 else 0
                    self.bytes_discarded += n - keep - p
                    p = n - keep
                    break
                self.bytes_discarded += q - p
                p = q
            if n - p < 3:
                break
            spec = _SPECS.get(buf[p + 2])
            if spec is None:
                self.bytes_discarded += 1
                p += 1
                continue
            length = spec[1]
            if n - p < length:
                break
            out.append(decode_command_at(buf, p))
            code = chr(buf[p + 2])
            self.commands[code] = self.commands.get(code, 0) + 1
            p += length
        if p:
            del buf[:p]
        return out


#: wMaxPacketSize of the firmware's CDC OUT endpoint (full speed).
USB_PACKET_SIZE = 64
#: APP_RX_DATA_SIZE (usbd_cdc_if.h): the receive buffer every packet lands in.
USB_RX_BUFFER_SIZE = 2048


class UsbPacketParser:
    """The firmware's own parsing (usbd_cdc_if.c `CDC_Receive_FS`): each USB
    packet is looked at from its first byte only. A packet that starts with
    the header runs the one command its code names; anything after that
    command in the same packet is ignored, and a packet that does not start
    with the header is ignored whole. The command is copied out of the
    receive buffer with its full size (`memcpy(&cmd, Buf, sizeof cmd)`), so
    a packet shorter than its command runs with the stale bytes the buffer
    kept from earlier packets.

    `feed(data)` takes one USB transfer (the simulator: one read of the pty,
    read at once even while a flash write holds the firmware, so that writes
    the host made apart stay apart: see PtyPort.set_reading) and splits it
    into 64-byte packets, as the host controller does."""

    __slots__ = ("_rx", "commands", "packets_ignored")

    def __init__(self) -> None:
        self._rx = bytearray(USB_RX_BUFFER_SIZE)
        #: Commands run, by wire code letter.
        self.commands: dict[str, int] = {}
        #: Packets that ran no command.
        self.packets_ignored = 0

    def feed_packet(self, packet) -> Command | None:
        n = len(packet)
        if n == 0:
            return None
        self._rx[:n] = packet
        rx = self._rx
        if n >= 3 and rx[0] == HEADER0 and rx[1] == HEADER1:
            spec = _SPECS.get(rx[2])
            if spec is not None:
                code = chr(rx[2])
                self.commands[code] = self.commands.get(code, 0) + 1
                return decode_command_at(rx, 0)
        self.packets_ignored += 1
        return None

    def feed(self, data) -> list[Command]:
        out = []
        for start in range(0, len(data), USB_PACKET_SIZE):
            cmd = self.feed_packet(data[start : start + USB_PACKET_SIZE])
            if cmd is not None:
                out.append(cmd)
        return out
