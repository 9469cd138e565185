"""The Prometheus collector: every scrape turns the fleet snapshot into
metric families, one `prefix` label per bridge.

The payloads are decoded here, at scrape time, with the project's Structs
(`BridgeStatus`, `McuData`): the 100 Hz telemetry is never decoded per
frame, and a scrape never waits on Zenoh. Names follow Prometheus'
conventions: the `mcu_bridge_` namespace, `_total` counters, base units.
"""

from __future__ import annotations

import logging

import msgspec
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    InfoMetricFamily,
)
from prometheus_client.registry import Collector

from ..client.fleet_snapshot import FleetSnapshot, RobotView
from ..common.status import BridgeStatus
from ..protocol import McuData, decode_frame_json

log = logging.getLogger("mcu_bridge.exporter")

NS = "mcu_bridge"

#: Plain status numbers: (field of BridgeStatus, metric name, counter?, HELP).
STATUS_NUMBERS: tuple[tuple[str, str, bool, str], ...] = (
    ("data_rate_hz", "data_rate_hertz", False, "McuData frames per second over the last 2 s."),
    ("last_frame_age_s", "last_frame_age_seconds", False, "Seconds since the last frame from the MCU (absent before the first)."),
    ("uptime_s", "uptime_seconds", False, "Seconds since the bridge started."),
    ("reconnects", "reconnects", True, "Times the serial link to the MCU was opened again after a loss."),
    ("watchdog_stops", "watchdog_stops", True, "Stops the bridge sent because motion commands stopped arriving."),
    ("bytes_discarded", "bytes_discarded", True, "Serial bytes dropped while looking for a frame boundary."),
    ("resyncs", "resyncs", True, "Times the frame decoder lost and found the frame boundary again."),
    ("invalid_requests", "invalid_requests", True, "Command requests refused as invalid."),
    ("frames_published", "frames_published", True, "Frames the bridge published on Zenoh."),
    ("publishes_dropped", "publishes_dropped", True, "Frames not published because Zenoh puts were stuck."),
)

#: The McuData flag behind each `stop` label value.
STOPS = (
    ("software", "software_emergency_stop_enabled"),
    ("hardware", "hardware_emergency_stop_enabled"),
    ("battery_low", "battery_low_emergency_stop_enabled"),
)

_status_decoder = msgspec.json.Decoder(BridgeStatus)


class _Families:
    """The metric families of one scrape, filled bridge by bridge."""

    def __init__(self) -> None:
        P = ["prefix"]
        self.up = GaugeMetricFamily(
            f"{NS}_up",
            "1 while the bridge's <prefix>/alive token is live and its status arrives; "
            "0 after it went away (kept for --forget seconds).",
            labels=P,
        )
        self.connected = GaugeMetricFamily(f"{NS}_connected", "1 while the bridge's serial link to the MCU is up.", labels=P)
        self.stalled = GaugeMetricFamily(f"{NS}_stalled", "1 while the MCU is connected but sends no frames.", labels=P)
        self.info = InfoMetricFamily(NS, "The bridge and its MCU: versions and serial number.", labels=P)
        self.frames = CounterMetricFamily(
            f"{NS}_frames", "Frames decoded from the MCU, by type byte (D telemetry, S serial number, P PID, G calibration).",
            labels=P + ["type"],
        )
        self.numbers = {
            field: (CounterMetricFamily if counter else GaugeMetricFamily)(f"{NS}_{name}", help_, labels=P)
            for field, name, counter, help_ in STATUS_NUMBERS
        }
        self.commands_ok = CounterMetricFamily(f"{NS}_commands_ok", "Commands the bridge carried out, by command.", labels=P + ["command"])
        self.commands_failed = CounterMetricFamily(
            f"{NS}_commands_failed", "Commands that failed (refused, not connected, timed out), by command.", labels=P + ["command"]
        )
        self.volts = GaugeMetricFamily(f"{NS}_battery_volts", "Battery voltage from the latest McuData frame.", labels=P + ["battery"])
        self.amperes = GaugeMetricFamily(f"{NS}_battery_amperes", "Battery current from the latest McuData frame.", labels=P + ["battery"])
        self.stops = GaugeMetricFamily(
            f"{NS}_emergency_stop", "1 while this emergency stop is engaged, from the latest McuData frame.", labels=P + ["stop"]
        )

    def all(self):
        yield from (self.up, self.connected, self.stalled, self.info, self.frames)
        yield from self.numbers.values()
        yield from (self.commands_ok, self.commands_failed, self.volts, self.amperes, self.stops)

    def add_status(self, prefix: str, s: BridgeStatus) -> None:
        self.connected.add_metric([prefix], 1.0 if s.state == "connected" else 0.0)
        self.stalled.add_metric([prefix], 1.0 if s.stalled else 0.0)
        self.info.add_metric(
            [prefix],
            {
                "version": s.version,
                "firmware_revision": s.firmware_revision or "",
                "serial_number": s.serial_number or "",
                "device": s.device or "",
                "replay": s.replay or "",
            },
        )
        for kind, n in sorted(s.frames.items()):
            self.frames.add_metric([prefix, kind], n)
        for field, family in self.numbers.items():
            value = getattr(s, field)
            if value is not None:
                family.add_metric([prefix], value)
        for name, n in sorted(s.commands_ok.items()):
            self.commands_ok.add_metric([prefix, name], n)
        for name, n in sorted(s.commands_failed.items()):
            self.commands_failed.add_metric([prefix, name], n)

    def add_data(self, prefix: str, d: McuData) -> None:
        for label, power in (("1", d.battery1), ("2", d.battery2)):
            self.volts.add_metric([prefix, label], power.voltage)
            self.amperes.add_metric([prefix, label], power.current)
        for label, field in STOPS:
            self.stops.add_metric([prefix, label], 1.0 if getattr(d, field) else 0.0)


class FleetCollector(Collector):
    """Reads the snapshot; decodes what a scrape shows. A payload that does
    not decode (another version's schema, say) is logged once per bridge
    and left out; the bridge's `up` still shows."""

    def __init__(self, snapshot: FleetSnapshot) -> None:
        self._snapshot = snapshot
        self._warned: set[tuple[str, str]] = set()

    def describe(self):
        return []  # nothing to decode at registration

    def collect(self):
        families = _Families()
        for view in self._snapshot.views():
            self._add(families, view)
        yield from families.all()

    def _add(self, f: _Families, view: RobotView) -> None:
        f.up.add_metric([view.prefix], 1.0 if view.up else 0.0)
        if view.status is not None:
            status = self._decode(view.prefix, "status", lambda: _status_decoder.decode(view.status.to_bytes()))
            if status is not None:
                f.add_status(view.prefix, status)
        if view.data is not None:
            data = self._decode(view.prefix, "data", lambda: decode_frame_json(view.data.to_bytes(), McuData))
            if data is not None:
                f.add_data(view.prefix, data)

    def _decode(self, prefix: str, key: str, decode):
        try:
            return decode()
        except (msgspec.DecodeError, msgspec.ValidationError, ValueError) as e:
            if (prefix, key) not in self._warned:
                self._warned.add((prefix, key))
                log.warning("%s/%s does not decode, left out of the metrics: %s", prefix, key, e)
            return None
