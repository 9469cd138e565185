"""What the daemon and its clients share: the one layer both sides import.

- `session`: the Zenoh session configuration (endpoint, scouting, TLS files)
- `config`: every option of `mcu-bridge run`, from defaults, TOML, env, flags
- `requests`: query payloads -> validated commands, and the reply documents
- `status`: the `<prefix>/status` document
- `zenoh_async`: Zenoh's callback API as asyncio
- `zenoh_errors`: Zenoh's errors in the words of a user
- `schemas`: every JSON Schema the project publishes
- `listen`: the HOST:PORT a front end's own server listens on, and its errors

It imports `protocol/` and nothing above it.
"""
