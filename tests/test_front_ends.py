"""What the front-end processes (`exporter`, `foxglove`) share through
client/front_end.py and common/listen.py: a listen address that cannot be
is one line with exit 2, a busy port or no reachable bridge one line with
exit 1, never a traceback."""

from __future__ import annotations

import asyncio
import socket

import pytest
from harness import endpoint, free_port
from procs import run_cli


def _one_line(err: str, *words: str) -> bool:
    return len(err.strip().splitlines()) == 1 and "Traceback" not in err and all(w in err for w in words)


@pytest.mark.parametrize("command", ["exporter", "foxglove"])
async def test_a_bad_listen_address_a_busy_port_or_no_zenoh_is_one_line(command):
    nowhere = ["--connect", endpoint(free_port())]
    bads = ("nonsense", "127.0.0.1:65536", "127.0.0.1:", "127.0.0.1:0", ":9464", ":8765")
    # Side by side: each is a process of its own that must refuse at once.
    results = await asyncio.gather(*(run_cli(command, "--listen", bad, *nowhere) for bad in bads))
    for bad, (code, _out, err) in zip(bads, results, strict=True):
        assert code == 2, (bad, err)
        assert _one_line(err, "--listen"), err

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        code, _out, err = await run_cli(command, "--listen", f"127.0.0.1:{port}", *nowhere)
    assert code == 1, err
    assert _one_line(err, "already in use", str(port)), err

    # Nothing to connect to: Zenoh's failure as the other commands say it.
    code, _out, err = await run_cli(command, "--listen", f"127.0.0.1:{free_port()}", *nowhere)
    assert code == 1, err
    assert _one_line(err, "no bridge reachable"), err
