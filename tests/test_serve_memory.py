"""A flood cannot grow the server's memory: hundreds of connections (most refused), thousands of
distinct instructions (long ones refused, the rest through a 32-entry LRU) while the server
process's resident memory (VmRSS) stays within a bound that unbounded caches would pass.

The server runs in its own process (its RSS is then its own) from a small script, so that a fake
text encoder can be injected: MiniLM would make thousands of embeddings take minutes.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from baku_client import protocol as P

CAMS, SIZE, PDIM, ADIM = ["front"], 32, 4, 3
MAX_CLIENTS, MAX_PENDING, CACHE = 24, 8, 32
LONG = 100_000       # characters per long instruction (refused: over max_instruction_chars)
N_LONG, N_SHORT = 600, 2000
RSS_BOUND_MB = 40    # unbounded caches would hold >= 600 x 100 kB = 60 MB of strings (the old server: twice)

RUNNER = textwrap.dedent('''
    import json, sys, numpy as np
    from baku.policy import Policy
    from baku.serve.process import ServerThread
    from baku.serve.server import PolicyServer

    def fake_embed(texts):
        v = np.random.default_rng(len(texts[0])).normal(size=(len(texts), 384)).astype(np.float32)
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    cfg = json.loads(sys.argv[2])
    srv = PolicyServer(Policy.from_checkpoint(sys.argv[1]), embed_fn=fake_embed, log=lambda s: None, **cfg)
    with ServerThread(srv) as url:
        print(url, flush=True)
        for line in sys.stdin:  # "stats" -> one JSON line; end of input -> exit
            with open("/proc/self/status") as f:
                rss = [int(x.split()[1]) for x in f if x.startswith("VmRSS:")][0]
            print(json.dumps({"rss_kb": rss, "lru": len(srv.instructions), "embedded": srv.instructions.embedded,
                              "sessions": len(srv.sessions), "pending": srv.pending}), flush=True)
''')


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from baku.serve.random_checkpoint import random_checkpoint

    return random_checkpoint(tmp_path_factory.mktemp("memory"), cameras=CAMS, image_size=SIZE, proprio_dim=PDIM,
                             action_dim=ADIM)


def _frame(rid: int, instruction: str, rng) -> bytes:
    o = {"images": {c: rng.integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8) for c in CAMS},
         "proprio": rng.normal(size=PDIM).astype(np.float32), "instruction": instruction}
    return P.pack(P.infer(rid, P.encode_obs(o)))


async def _flood(url: str, stats) -> tuple[dict, dict]:
    from websockets.asyncio.client import connect

    counts: dict[str, int] = {}
    conns, silent = [], []

    async def hello():
        try:
            ws = await connect(url, max_size=None, open_timeout=60, compression=None)
        except Exception:  # noqa: BLE001 - refused at the websocket level counts as refused
            counts["refused"] = counts.get("refused", 0) + 1
            return
        await ws.send(P.pack(P.hello(None)))
        reply = P.unpack(await ws.recv())
        key = reply["type"] if reply["type"] == "hello" else reply["code"]
        counts[key] = counts.get(key, 0) + 1
        (conns if reply["type"] == "hello" else silent).append(ws)

    async def mute():  # connects and never says hello (until the server gives up on it)
        try:
            silent.append(await connect(url, max_size=None, open_timeout=60, compression=None))
        except Exception:  # noqa: BLE001
            counts["refused"] = counts.get("refused", 0) + 1

    gate = asyncio.Semaphore(MAX_PENDING // 2)  # hellos in waves: they meet the session cap, not the pending one

    async def gated_hello():
        async with gate:
            await hello()

    await asyncio.gather(*(gated_hello() for _ in range(200)))
    await asyncio.gather(*(mute() for _ in range(100)))  # these fill the pending places and stay silent

    async def drive(i: int, ws, texts: list[str]):
        rng = np.random.default_rng(i)
        for j, text in enumerate(texts):
            while True:
                await ws.send(_frame(j, text, rng))
                reply = P.unpack(await ws.recv())
                kind = reply["type"] if reply["type"] != "error" else reply["code"]
                counts[kind] = counts.get(kind, 0) + 1
                if kind != "busy":  # the embedding worker's queue was full: retry, as a client would
                    break
                await asyncio.sleep(0.005)

    texts = [f"long {i} " + "x" * LONG for i in range(N_LONG)] + [f"task {i}: " + "y" * 900 for i in range(N_SHORT)]
    per = [texts[k::len(conns)] for k in range(len(conns))]
    await asyncio.gather(*(drive(i, ws, t) for i, (ws, t) in enumerate(zip(conns, per))))
    during = stats()  # (a blocking call to the server process, which this loop does not serve)
    for ws in conns + silent:
        await ws.close()
    return counts, during


def test_flood_of_connections_and_instructions_keeps_memory_bounded(checkpoint, tmp_path):
    script = tmp_path / "runner.py"
    script.write_text(RUNNER)
    cfg = {"max_clients": MAX_CLIENTS, "max_pending": MAX_PENDING, "instruction_cache": CACHE,
           "max_instruction_chars": 1000, "embed_queue": 4, "handshake_timeout": 60, "evict_idle_after": 0}
    proc = subprocess.Popen([sys.executable, str(script), str(checkpoint), json.dumps(cfg)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)

    def stats() -> dict:
        proc.stdin.write("stats\n")
        proc.stdin.flush()
        return json.loads(proc.stdout.readline())

    try:
        url = proc.stdout.readline().strip()
        assert url.startswith("ws://"), url
        # Warm up (first forward, allocator pools) so the baseline is a serving server's memory.
        warm = asyncio.run(_warm(url))
        assert warm == "action"
        before = stats()
        counts, after = asyncio.run(_flood(url, stats))
    finally:
        proc.stdin.close()
        proc.wait(30)
    assert counts["hello"] == MAX_CLIENTS                       # sessions are capped ...
    assert counts.get("server_full", 0) + counts.get("refused", 0) >= 200 - MAX_CLIENTS  # ... the rest refused
    assert counts["bad_observation"] == N_LONG                  # every long instruction refused by length
    assert counts["action"] == N_SHORT                          # every short one answered
    assert after["embedded"] >= N_SHORT and after["lru"] == CACHE  # thousands embedded, 32 kept
    assert after["sessions"] == MAX_CLIENTS and after["pending"] <= MAX_PENDING
    growth_mb = (after["rss_kb"] - before["rss_kb"]) / 1024
    print(f"server RSS {before['rss_kb'] / 1024:.1f} -> {after['rss_kb'] / 1024:.1f} MB; {counts}")
    assert growth_mb < RSS_BOUND_MB, (growth_mb, before, after, counts)


async def _warm(url: str) -> str:
    from websockets.asyncio.client import connect

    async with connect(url, max_size=None) as ws:
        await ws.send(P.pack(P.hello(None)))
        await ws.recv()
        rng = np.random.default_rng(0)
        for j in range(20):
            await ws.send(_frame(j, f"warm-up {j}", rng))
            reply = P.unpack(await ws.recv())
        return reply["type"]
