"""Entry point of the `mcu-bridge` script and `python -m mcu_bridge`.

Importing the CLI (Zenoh, msgspec, asyncio) takes a noticeable fraction of
a second; a Ctrl-C in that time must end the program quietly, not with a
traceback, so the import itself happens inside the handler. SIGINT waits
until the imports are done (the CLI's, the parser's, the simulator's): a
KeyboardInterrupt raised while a native module runs Python code at import
(msgspec.inspect, under protocol/) can crash the interpreter instead of
unwinding it, and one raised inside the import machinery is printed as
"Exception ignored" or comes wrapped (Python 3.11's "Error calling
__set_name__" RuntimeError). A wrapped one still ends quietly."""

import signal


def main() -> int:
    try:
        # Held until the parser is built and the arguments resolved (the
        # CLI lifts it just before the command runs; `run` holds it again
        # at once, until its loop's handler is in place).
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            from .cli.main import main as cli_main

            return cli_main()
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # a pending Ctrl-C is raised here
    except KeyboardInterrupt:
        return 130
    except Exception as e:
        if _interrupted(e):
            return 130
        raise


def _interrupted(e: BaseException) -> bool:
    """A KeyboardInterrupt somewhere in what caused `e` (an error raised
    `from None` says its context is not its cause)."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ if e.__cause__ is not None or e.__suppress_context__ else e.__context__
    return False
