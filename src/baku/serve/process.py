"""Run ``baku serve`` in a child process (or a PolicyServer in a thread) until it listens (tests, benchmarks).

    with ServerProcess(checkpoint, "--token", "s3cret") as srv:
        client = PolicyClient(srv.url, token="s3cret")

The server picks a free port (``--port 0``) and announces it on stdout; stderr (session log)
is kept in a file so a failing start can say why.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import threading
import time

_LISTEN = re.compile(r"listening on (wss?)://([^\s:]+):(\d+)")


class ServerProcess:
    """checkpoint: anything ``baku serve`` accepts; extra: more CLI arguments; threads: torch threads."""

    def __init__(self, checkpoint, *extra: str, threads: int = 1, start_timeout: float = 90.0, env: dict | None = None):
        self.args = [sys.executable, "-m", "baku", "serve", str(checkpoint), "--port", "0", "--threads", str(threads),
                     *extra]
        self.start_timeout = start_timeout
        self.env = {**os.environ, "OMP_NUM_THREADS": str(threads), **(env or {})}
        self.proc: subprocess.Popen | None = None
        self.url = ""
        self.port = 0
        self.stdout_lines: list[str] = []
        self._err = tempfile.NamedTemporaryFile("w+", prefix="baku-serve-", suffix=".log", delete=False)

    def start(self) -> "ServerProcess":
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=self._err, text=True, env=self.env)
        found = threading.Event()

        def read():
            for line in self.proc.stdout:
                self.stdout_lines.append(line.rstrip())
                m = _LISTEN.search(line)
                if m and not found.is_set():
                    self.port = int(m.group(3))
                    # TLS: "localhost", the name a test certificate is made for; plain: the loopback address.
                    self.url = f"wss://localhost:{self.port}" if m.group(1) == "wss" else f"ws://127.0.0.1:{self.port}"
                    found.set()

        threading.Thread(target=read, daemon=True).start()
        deadline = time.monotonic() + self.start_timeout
        while not found.wait(0.05):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"baku serve did not start ({' '.join(self.args)}):\n{self.stderr()[-3000:]}")
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stderr(self) -> str:
        self._err.flush()
        with open(self._err.name) as f:
            return f.read()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)

    def __enter__(self) -> "ServerProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
        try:
            os.unlink(self._err.name)
        except OSError:
            pass


class ServerThread:
    """A ``PolicyServer`` serving from a thread of this process (tests that need to reach inside it).

        with ServerThread(PolicyServer(policy, ...)) as url:   # ws://127.0.0.1:PORT
            ...
    """

    def __init__(self, server, host: str = "127.0.0.1", start_timeout: float = 30.0):
        self.server, self.host, self.start_timeout = server, host, start_timeout
        self._loop = self._stop = self._thread = None
        self.url = ""

    def __enter__(self) -> str:
        import asyncio

        ready = threading.Event()

        def run():
            async def main():
                self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
                await self.server.serve(self.host, 0, ready=lambda port: ready.set(), stop=self._stop)

            asyncio.run(main())

        self._thread = threading.Thread(target=run, name="baku-serve-test", daemon=True)
        self._thread.start()
        if not ready.wait(self.start_timeout):
            raise RuntimeError("the in-process server did not start")
        scheme = "wss" if self.server.ssl_context is not None else "ws"
        host = "localhost" if scheme == "wss" else self.host
        self.url = f"{scheme}://{host}:{self.server.port}"
        return self.url

    def call(self, fn, *args):
        """Run fn(*args) on the server's event loop and return its result (to inspect state safely)."""
        import asyncio

        async def wrap():
            return fn(*args)

        return asyncio.run_coroutine_threadsafe(wrap(), self._loop).result(10)

    def __exit__(self, *exc) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(10)
        self.server.close()
