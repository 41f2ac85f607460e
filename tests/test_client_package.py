"""The torch-free client package: imports without torch, encodes with the shared protocol, never blocks
forever on a dead or hung server, reconnects, and runs a fixed-rate loop that reports misses without drifting."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.server import serve

from baku_client import FixedRateLoop, PolicyClient, PolicyError, PolicyTimeout, PolicyUnavailable
from baku_client import protocol as P

CLIENT_DIR = Path(__file__).resolve().parents[1] / "clients" / "python"

BLOCK_TORCH = r"""
import sys
class _NoTorch:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "baku"):
            raise ImportError(f"{name} is blocked: the client must not need it")
        return None
sys.meta_path.insert(0, _NoTorch())
"""


def test_client_imports_and_round_trips_without_torch(tmp_path):
    """A fresh interpreter where importing torch (or baku) fails: the client still imports and speaks."""
    code = BLOCK_TORCH + r"""
import numpy as np
import baku_client
from baku_client import PolicyClient, FixedRateLoop, protocol as P
msg = P.pack(P.infer(1, P.encode_obs({"images": {"a": np.zeros((4, 4, 3), np.uint8)},
                                       "proprio": np.arange(3), "instruction": "x"})))
back = P.unpack(msg)
assert back["obs"]["images"]["a"].shape == (4, 4, 3) and back["obs"]["proprio"].dtype == np.float32
loop = FixedRateLoop(200.0)
for k in loop.ticks(max_steps=3):
    pass
assert loop.stats.steps == 3
assert not any(m.split(".")[0] in ("torch", "baku") for m in sys.modules), sorted(sys.modules)
print("ok")
"""
    env = {**os.environ, "PYTHONPATH": str(CLIENT_DIR)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_client_sources_never_import_torch_or_baku():
    for f in (CLIENT_DIR / "baku_client").glob("*.py"):
        text = f.read_text()
        for bad in ("import torch", "from torch", "import baku.", "from baku.", "import baku\n", "import pickle",
                    "cloudpickle"):
            assert bad not in text, f"{f.name} contains {bad!r}"


def test_protocol_array_round_trip_and_validation():
    for dt in ("uint8", "float32", "float64", "int64", "bool"):
        a = (np.arange(24) % 2).astype(dt).reshape(2, 3, 4)
        b = P.unpack(P.pack({"x": a}))["x"]
        assert b.dtype == a.dtype and b.shape == a.shape and (a == b).all() and b.flags.writeable
    with pytest.raises(P.ProtocolError, match="dtype"):
        P.encode_array(np.array(["a"], dtype=object))
    with pytest.raises(P.ProtocolError, match="bytes"):
        P.decode_array({"dtype": "float32", "shape": [3], "data": b"\x00" * 8})
    with pytest.raises(P.ProtocolError, match="too_large|exceeds"):
        P.unpack(b"\x80" * 100, max_bytes=10)
    img = np.random.default_rng(0).integers(0, 255, (16, 20, 3), dtype=np.uint8)
    j = P.unpack(P.pack({"im": P.encode_jpeg(img, 95)}))["im"]
    assert isinstance(j, P.JpegImage) and j.decode((16, 20)).shape == (16, 20, 3)
    with pytest.raises(P.ProtocolError, match="16x20"):
        j.decode((32, 32))


class FakeServer:
    """A websocket server in a thread: answers the hello, then replies to infers after `delay` s (or never)."""

    def __init__(self, delay: float | None):
        self.delay, self.connections = delay, 0
        self.srv = serve(self.handler, "127.0.0.1", 0)
        self.url = f"ws://127.0.0.1:{self.srv.socket.getsockname()[1]}"
        threading.Thread(target=self.srv.serve_forever, daemon=True).start()

    def handler(self, ws):
        self.connections += 1
        P.unpack(ws.recv())
        ws.send(P.pack({"type": "hello", "version": 1, "session": f"s{self.connections}", "metadata": {"x": 1}}))
        for raw in ws:
            msg = P.unpack(raw)
            if self.delay is None:
                continue  # hung server: never answers
            time.sleep(self.delay)
            ws.send(P.pack({"type": "action", "id": msg["id"], "action": np.zeros(2, np.float32), "step": 1,
                            "timing": {}}))

    def close(self):
        self.srv.shutdown()


def test_hung_server_times_out_then_reconnects():
    fake = FakeServer(delay=None)
    try:
        c = PolicyClient(fake.url, timeout=0.3)
        assert c.metadata == {"x": 1}
        with pytest.raises(PolicyTimeout):  # the hung server never answers: the deadline ends the call
            c.infer({"proprio": np.zeros(2)})
        assert not c.connected
        fake.delay = 0.0
        out = c.infer({"proprio": np.zeros(2)})  # reconnects by itself, on a new session
        assert out["session"] == "s2" and c.reconnects == 1 and out["action"].shape == (2,)
    finally:
        fake.close()


def test_error_sent_before_a_close_is_reported_not_lost():
    """A server that refuses at once (full, idle, evicted) sends its error and closes: the client says why."""
    def refuse(ws):
        ws.send(P.pack(P.error("server_full", "16 connections are already waiting for their hello")))
        ws.close(1000, "server_full")  # as baku serve does: the close reason repeats the code

    srv = serve(refuse, "127.0.0.1", 0)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        with pytest.raises(PolicyError) as e:
            PolicyClient(f"ws://127.0.0.1:{srv.socket.getsockname()[1]}", timeout=5)
        # The message itself when it was still buffered (websockets >= 14), else the close reason's code.
        assert e.value.code == "server_full" and e.value.fatal
    finally:
        srv.shutdown()


def test_tls_options_are_checked():
    with pytest.raises(ValueError, match="wss://"):
        PolicyClient("ws://127.0.0.1:1", ca_file="ca.pem", connect_now=False)
    with pytest.raises(ValueError, match="ws://host:port"):
        PolicyClient("http://127.0.0.1:1", connect_now=False)


def test_late_reply_is_never_taken_for_the_next_one():
    fake = FakeServer(delay=0.25)
    try:
        c = PolicyClient(fake.url, timeout=1.0)
        assert c.infer({"proprio": np.zeros(2)})["id"] == 1
        assert c.infer({"proprio": np.zeros(2)})["id"] == 2
    finally:
        fake.close()


def test_dead_server_fails_fast():
    fake = FakeServer(delay=0.0)
    url = fake.url
    fake.close()
    with pytest.raises(PolicyUnavailable):
        PolicyClient(url, timeout=0.5, connect_timeout=0.5)


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t

    def sleep(self, s):
        self.t += s


def test_fixed_rate_loop_skips_missed_slots_without_drift():
    clock = FakeClock()
    loop = FixedRateLoop(10.0, clock=clock, sleep=clock.sleep)
    starts = []
    for k in loop.ticks(max_steps=6):
        starts.append(clock.t)
        clock.t += 0.25 if k == 2 else 0.01  # step 2 overruns by 2.5 periods
    # Slots 0,1,2 at 0.0/0.1/0.2; step 2 ends at 0.45, so slots 3 and 4 are skipped; the grid is kept.
    assert np.allclose(starts, [0.0, 0.1, 0.2, 0.5, 0.6, 0.7])
    assert loop.stats.overruns == 1 and loop.stats.missed == 2
    assert max(loop.stats.jitter_ms) < 1e-6


def test_fixed_rate_loop_real_clock():
    loop = FixedRateLoop(50.0)
    stats = loop.run(lambda k: time.sleep(0.002), max_steps=10)
    s = stats.summary()
    # Load can only make the loop slower, never faster than its grid: no lower bound on the rate here.
    assert s["steps"] == 10 and 0 < s["achieved_hz"] <= 50.0 * 1.01 and s["latency_p50_ms"] >= 2.0
    assert "missed slots" in stats.line()
