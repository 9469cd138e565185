"""Clients of a running bridge.

    from mcu_bridge.client import McuClient

- `mcu_client`: `McuClient` and `McuError`
- `settings`: where a client's prefix, endpoints and timeout come from
- `discovery`: the bridges alive under a prefix (`mcu-bridge list`)
"""

from .mcu_client import McuClient, McuError

__all__ = ["McuClient", "McuError"]
