"""The daemon, `mcu-bridge run`: it owns the serial port and puts the MCU on
Zenoh.

- `serial_link`, `ports`: the port, its reconnects and its error wording
- `router`: validated commands -> the one path to the wire, the watchdog
- `reply_sender`: query replies sent off the event loop
- `bridge`: composes them with Zenoh and owns the start and shutdown order

It imports `protocol/` and `common/`; `ros2/` and `sim/` only when asked for.
"""
