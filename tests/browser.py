"""A real headless Chromium (Debian's `chromium` package, installed by
.ci/run) driven by playwright, and the `mcu-bridge dashboard` process.
Used by the dashboard tests and benchmarks/dashboard.py.

playwright's own browser downloads are never used: the executable is the
system's, and the flags keep it from talking to anything but loopback."""

from __future__ import annotations

import asyncio
import contextlib
import os
import shutil
import sys
import tempfile

from harness import endpoint, free_port
from procs import reap

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


class Browser:
    """`async with Browser() as b: page = await b.page(url)`: a fresh profile
    (user-data-dir) each time, removed afterwards. `outside` collects every
    request the pages made to anything but this machine (it must stay empty)."""

    def __init__(self, viewport: tuple[int, int] = (1500, 1100)) -> None:
        self.viewport = viewport
        self.outside: list[str] = []
        #: Console lines of every page (NiceGUI says here why it reloads a page).
        self.console: list[str] = []
        self._pw = None
        self._ctx = None
        self._dir: str | None = None

    async def __aenter__(self) -> Browser:
        from playwright.async_api import async_playwright

        self._dir = tempfile.mkdtemp(prefix="mcub-chromium-")
        self._pw = await async_playwright().start()
        self._ctx = await self._pw.chromium.launch_persistent_context(
            self._dir,
            executable_path=CHROMIUM,
            args=CHROMIUM_FLAGS,
            headless=True,
            viewport={"width": self.viewport[0], "height": self.viewport[1]},
        )
        self._ctx.on("request", self._on_request)
        self._ctx.on("console", lambda m: self.console.append(m.text))
        return self

    def _on_request(self, request) -> None:
        url = request.url
        if not url.startswith(("http://127.0.0.1", "ws://127.0.0.1", "data:", "blob:", "about:")):
            self.outside.append(url)

    @property
    def context(self):
        return self._ctx

    async def page(self, url: str, timeout: float = 60.0):
        """A new tab on `url`; bounded (playwright's new_page has no timeout
        of its own), so a browser that cannot start a tab fails the test."""
        page = await asyncio.wait_for(self._ctx.new_page(), timeout)
        await page.goto(url)
        return page

    async def __aexit__(self, *exc) -> None:
        with contextlib.suppress(Exception):
            await self._ctx.close()
        with contextlib.suppress(Exception):
            await self._pw.stop()
        if self._dir:
            shutil.rmtree(self._dir, ignore_errors=True)


class Dashboard:
    """`python -m mcu_bridge dashboard` on a free loopback HTTP port, a
    Zenoh client of the bridge at `zport` (or the given argv instead)."""

    def __init__(self, prefix: str, zport: int, *extra: str, argv: list[str] | None = None) -> None:
        self.http_port = free_port()
        self.url = f"http://127.0.0.1:{self.http_port}/"
        self.args = argv or [
            sys.executable, "-m", "mcu_bridge", "dashboard",
            "--prefix", prefix, "--connect", endpoint(zport), "--http", f"127.0.0.1:{self.http_port}",
            *extra,
        ]  # fmt: skip
        self.proc = None
        # A file, not a pipe: nobody reads the log while the test runs, and a
        # full pipe would block the server.
        self.log = tempfile.TemporaryFile()

    async def __aenter__(self) -> Dashboard:
        await self.start()
        await self.wait_http()
        return self

    async def start(self) -> None:
        """The process only (`__aenter__` also waits for its HTTP): so that a
        test can start several at once, each one's exit registered as soon as
        it runs."""
        self.proc = await asyncio.create_subprocess_exec(
            *self.args, stdin=asyncio.subprocess.DEVNULL, stdout=self.log, stderr=self.log, env=dict(os.environ)
        )

    def output(self) -> str:
        self.log.seek(0)
        return self.log.read().decode("utf-8", "replace")

    async def wait_http(self, timeout: float = 30.0) -> None:
        deadline = asyncio.get_running_loop().time() + timeout
        while True:
            if self.proc.returncode is not None:
                raise AssertionError(f"dashboard exited {self.proc.returncode}: {self.output()[-3000:]}")
            try:
                _, w = await asyncio.open_connection("127.0.0.1", self.http_port)
                w.close()
                return
            except OSError:
                assert asyncio.get_running_loop().time() < deadline, "dashboard never listened"
                await asyncio.sleep(0.1)

    async def __aexit__(self, *exc) -> None:
        terminated = False
        if self.proc is not None and self.proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.terminate()
                terminated = True
        try:
            if self.proc is not None:
                code = await reap(self.proc, 15)
                if terminated and exc[0] is None:  # a clean stop is exit 0, as for every command
                    assert code == 0, f"dashboard exited {code} after SIGTERM; its log's tail:\n{self.output()[-3000:]}"
        finally:
            self.log.close()
