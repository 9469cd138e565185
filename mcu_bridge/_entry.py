"""Entry point of the `mcu-bridge` script and `python -m mcu_bridge`.

Importing the CLI (Zenoh, msgspec, asyncio) takes a noticeable fraction of
a second; a Ctrl-C in that time must end the program quietly, not with a
traceback, so the import itself happens inside the handler."""


def main() -> int:
    try:
        from .cli.main import main as cli_main

        return cli_main()
    except KeyboardInterrupt:
        return 130
