"""Clients of a running bridge.

    from mcu_bridge.client import McuClient

- `mcu_client`: `McuClient` and `McuError`
- `settings`: where a client's prefix, endpoints and timeout come from
- `discovery`: the bridges alive under a prefix (`mcu-bridge list`), and
  `FleetWatch`, which keeps a `fleet_snapshot.FleetSnapshot` current
  (the exporter, the dashboard's fleet page)
- `fleet_snapshot`: the latest status and telemetry of every bridge under
  a pattern, and who is up (pure)
"""

from .mcu_client import McuClient, McuError

__all__ = ["McuClient", "McuError"]
