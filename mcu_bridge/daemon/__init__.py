"""The daemon, `mcu-bridge run`: it owns the serial port and puts the MCU on
Zenoh.

- `serial_link`, `ports`: the port, its reconnects and its error wording
- `router`: validated commands -> the one path to the wire, the watchdog
- `send_threads`: replies and blocking puts sent off the event loop
- `publisher`: decoded frames -> Zenoh samples, reply frames -> the router
- `command_server`: Zenoh queries -> commands -> replies, bounded in flight
- `prefix_guard`: one bridge per prefix (the alive check, the start race)
- `status_reporter`: the status document, its loop, stall and link watching
- `zenoh_glue`: the small Zenoh helpers those share
- `notify`: systemd's notify protocol (READY, STATUS, WATCHDOG, STOPPING)
- `bridge`: composes them and owns the start and shutdown order

It imports `protocol/` and `common/`; `ros2/` and `sim/` only when asked for.
"""
