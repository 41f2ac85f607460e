"""Run ``baku serve`` in a child process and wait until it listens (tests, benchmarks, demos).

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

_LISTEN = re.compile(r"listening on ws://([^\s:]+):(\d+)")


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
                    self.port = int(m.group(2))
                    self.url = f"ws://127.0.0.1:{self.port}"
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
