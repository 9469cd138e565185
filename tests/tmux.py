"""A real terminal for tests: a tmux server on its own socket (so no other
tmux session is touched), one pane running a command; keys are sent and the
screen captured as text. The server is ended by its own socket at exit."""

from __future__ import annotations

import asyncio
import shlex
import subprocess
import uuid

from harness import truth


class Tmux:
    def __init__(self, command: list[str], *, width: int = 100, height: int = 30) -> None:
        self.socket = f"mcub-test-{uuid.uuid4().hex[:10]}"
        self.command = command
        self.width, self.height = width, height

    def _tmux(self, *args: str) -> str:
        out = subprocess.run(["tmux", "-L", self.socket, *args], capture_output=True, text=True, timeout=10)
        if out.returncode != 0:
            raise RuntimeError(f"tmux {args[0]}: {out.stderr.strip()}")
        return out.stdout

    def __enter__(self) -> Tmux:
        cmd = " ".join(shlex.quote(c) for c in self.command)
        self._tmux("-f", "/dev/null", "new-session", "-d", "-s", "t", "-x", str(self.width), "-y", str(self.height), cmd)
        self._tmux("set-option", "-t", "t", "remain-on-exit", "on")
        return self

    def __exit__(self, *exc) -> None:
        try:
            self._tmux("kill-server")
        except (RuntimeError, subprocess.TimeoutExpired):
            pass

    def screen(self) -> str:
        return self._tmux("capture-pane", "-p", "-t", "t")

    def keys(self, *keys: str) -> None:
        self._tmux("send-keys", "-t", "t", *keys)

    def pane_pid(self) -> int:
        return int(self._tmux("display-message", "-p", "-t", "t", "#{pane_pid}").strip())

    def dead(self) -> bool:
        return self._tmux("display-message", "-p", "-t", "t", "#{pane_dead}").strip() == "1"

    async def wait_for(self, predicate, timeout: float = 15.0) -> str:
        """The screen, once predicate(screen) holds; AssertionError with the last screen otherwise."""
        deadline = asyncio.get_running_loop().time() + timeout
        while True:
            text = self.screen()
            if truth(predicate(text)):
                return text
            if asyncio.get_running_loop().time() > deadline:
                raise AssertionError(f"screen never matched; last screen:\n{text}")
            await asyncio.sleep(0.1)
