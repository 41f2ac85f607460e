"""The server's limits, driven in-process: non-finite inputs/outputs leave a session untouched, new
instructions are embedded off the request path (bounded queue and LRU), idle sessions are closed or
evicted, connections without a hello are capped, wrong tokens are rate limited, echoes are cut."""

from __future__ import annotations

import contextlib
import threading
import time

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from baku_client import PolicyClient, PolicyError, PolicyUnavailable
from baku_client import protocol as P

CAMS, SIZE, PDIM, ADIM = ["front"], 32, 4, 3
KNOWN = "reach the red cube"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from baku.serve.random_checkpoint import random_checkpoint

    return random_checkpoint(tmp_path_factory.mktemp("limits"), cameras=CAMS, image_size=SIZE, proprio_dim=PDIM,
                             action_dim=ADIM)


def obs(seed: int = 0, instruction: str = KNOWN, proprio=None) -> dict:
    rng = np.random.default_rng(seed)
    return {"images": {c: rng.integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8) for c in CAMS},
            "proprio": rng.normal(size=PDIM).astype(np.float32) if proprio is None else proprio,
            "instruction": instruction}


def fake_embed(texts):
    """Deterministic unit vectors per string (no MiniLM: fast, and the test controls it)."""
    out = []
    for t in texts:
        v = np.random.default_rng(abs(hash(t)) % (1 << 32)).normal(size=384).astype(np.float32)
        out.append(v / np.linalg.norm(v))
    return np.stack(out)


def server(checkpoint, logs=None, **kw):
    from baku.policy import Policy
    from baku.serve.process import ServerThread
    from baku.serve.server import PolicyServer

    kw.setdefault("embed_fn", fake_embed)
    srv = PolicyServer(Policy.from_checkpoint(checkpoint), log=(logs.append if logs is not None else lambda s: None),
                       **kw)
    return srv, ServerThread(srv)


def wait_until(cond, what: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def test_non_finite_input_or_output_is_refused_and_leaves_the_session_untouched(checkpoint):
    srv, th = server(checkpoint)
    with th as url:
        a, b, c = PolicyClient(url, timeout=20), PolicyClient(url, timeout=20), PolicyClient(url, timeout=20)
        o1, o2 = obs(1), obs(2)
        assert a.infer(o1)["step"] == 1
        # 1e30 is finite, but the forward overflows: refused, and the NaN chunk never reaches the ensembler.
        with pytest.raises(PolicyError) as e:
            a.infer(obs(2, proprio=np.full(PDIM, 1e30, np.float32)))
        assert e.value.code == "non_finite_output" and not e.value.fatal
        for bad, words in ((np.full(PDIM, np.nan, np.float32), "NaN"), (np.full(PDIM, 1e300), "float32")):
            reply = a.send_raw(P.pack(P.infer(7, {**P.encode_obs(o2), "proprio": bad})))  # float64 on the wire
            assert reply["code"] == "bad_observation" and words in reply["message"], reply
        got = a.infer(o2)
        b.infer(o1)
        fresh = b.infer(o2)   # a fresh session that saw only the good requests
        alone = c.infer(o2)   # o2 with no history: differs, so the comparison above is not vacuous
        assert got["step"] == 2 and np.isfinite(got["action"]).all()
        assert np.allclose(got["action"], fresh["action"], atol=1e-6)
        assert not np.allclose(got["action"], alone["action"], atol=1e-4)
        for x in (a, b, c):
            x.close()


def test_new_instruction_is_embedded_off_the_request_path(checkpoint):
    started, release, calls = threading.Event(), threading.Event(), []

    def slow_embed(texts):
        calls.extend(texts)
        started.set()
        assert release.wait(60)
        return fake_embed(texts)

    srv, th = server(checkpoint, embed_fn=slow_embed, embed_queue=1)
    with th as url:
        slow = PolicyClient(url, timeout=60)
        box = {}
        t = threading.Thread(target=lambda: box.setdefault("out", slow.infer(obs(1, instruction="stack the cups"))))
        t.start()
        assert started.wait(30)
        robot = PolicyClient(url, timeout=30)
        assert robot.infer(obs(2))["action"].shape == (ADIM,)  # answered while the embedding is in progress
        assert "out" not in box
        other = PolicyClient(url, timeout=30)
        with pytest.raises(PolicyError) as e:  # the worker's queue (1) is full: refused, not queued
            other.infer(obs(3, instruction="open the drawer"))
        assert e.value.code == "busy" and not e.value.fatal
        release.set()
        t.join(60)
        assert box["out"]["action"].shape == (ADIM,)
        assert other.infer(obs(3, instruction="stack the cups"))["step"] == 1  # cached now: no second embedding
        assert calls == ["stack the cups"]
        for x in (slow, robot, other):
            x.close()


def test_instruction_table_is_a_bounded_lru():
    from baku.serve.instructions import InstructionTable
    from baku.serve.protocol import ProtocolError

    table = InstructionTable({KNOWN: np.ones(384, np.float32)}, fake_embed, capacity=3, max_chars=50, max_pending=4)
    try:
        for i in range(10):
            text = table.check(f"  task number {i} ")
            assert table.get(text) is None
            v = table.request(text).result(10)
            assert np.allclose(v, fake_embed([text])[0]) and len(table) <= 3
        assert len(table) == 3 and table.embedded == 10
        assert table.get("task number 0") is None and table.get("task number 9") is not None
        table.get("task number 7")                         # touched: the least recently used is now 8
        table.request(table.check("task number 10")).result(10)
        assert table.get("task number 8") is None and table.get("task number 7") is not None
        assert table.get(KNOWN) is not None                # trained instructions are never evicted
        with pytest.raises(ProtocolError, match="51 characters"):
            table.check("x" * 51)
        with pytest.raises(ProtocolError, match="empty"):
            table.check("   ")
    finally:
        table.close()
    closed = InstructionTable({KNOWN: np.ones(384, np.float32)}, None)
    with pytest.raises(ProtocolError, match="refuses new ones"):
        closed.check("juggle")
    assert closed.check(f" {KNOWN}") == KNOWN


def test_idle_session_is_closed(checkpoint):
    srv, th = server(checkpoint, idle_timeout=0.3)
    with th as url, connect(url) as ws:
        ws.send(P.pack(P.hello(None)))
        assert P.unpack(ws.recv(timeout=20))["type"] == "hello"
        reply = P.unpack(ws.recv(timeout=20))  # nothing sent: the server gives up on this session
        assert reply["type"] == "error" and reply["code"] == "idle_timeout" and reply["fatal"] and reply["id"] is None
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=20)
        wait_until(lambda: not srv.sessions, "the slot to be released")


def test_full_server_lets_a_new_client_evict_the_longest_idle_session(checkpoint):
    logs: list[str] = []
    srv, th = server(checkpoint, logs, max_clients=2, evict_idle_after=0.3)
    with th as url, connect(url) as first:
        first.send(P.pack(P.hello(None)))
        assert P.unpack(first.recv(timeout=20))["type"] == "hello"
        second = PolicyClient(url, timeout=20)
        second.ping()
        time.sleep(0.5)  # both are now idle for longer than evict_idle_after; `first` for longest
        third = PolicyClient(url, timeout=20)
        reply = P.unpack(first.recv(timeout=20))
        assert reply["code"] == "evicted" and reply["fatal"]
        assert second.ping() >= 0 and third.infer(obs(1))["step"] == 1
        assert any("evicted" in line for line in logs)
        srv.evict_idle_after = 0  # no eviction: a full server refuses
        with pytest.raises(PolicyError) as e:
            PolicyClient(url, timeout=20)
        assert e.value.code == "server_full" and e.value.fatal
        second.close(), third.close()


def test_connections_without_hello_are_capped(checkpoint):
    srv, th = server(checkpoint, max_pending=3, handshake_timeout=60)
    with th as url, contextlib.ExitStack() as stack:
        silent = [stack.enter_context(connect(url)) for _ in range(3)]
        wait_until(lambda: srv.pending == 3, "3 pending connections")
        with connect(url) as extra:
            reply = P.unpack(extra.recv(timeout=20))
        assert reply["code"] == "server_full" and reply["fatal"] and "hello" in reply["message"]
        with pytest.raises(PolicyError):  # a real client too, while the silent ones hold every pending place
            PolicyClient(url, timeout=20)
        for ws in silent:
            ws.close()
        wait_until(lambda: srv.pending == 0, "the silent connections to be dropped")
        assert PolicyClient(url, timeout=20).infer(obs(1))["step"] == 1


def test_wrong_tokens_are_rate_limited_per_address_and_logged(checkpoint):
    logs: list[str] = []
    srv, th = server(checkpoint, logs, token="right", auth_backoff=60)
    with th as url:
        with pytest.raises(PolicyError) as e:
            PolicyClient(url, token="wrong", timeout=20)
        assert e.value.code == "unauthorized"
        for token in ("wrong again", "right"):  # locked: the token is not even compared
            with pytest.raises(PolicyError) as e:
                PolicyClient(url, token=token, timeout=20)
            assert e.value.code == "rate_limited" and e.value.fatal
        assert [line for line in logs if "wrong token" in line] == [
            "wrong token from 127.0.0.1 (failure 1; 0 tries refused while locked; locked for 60.00 s)"]
        srv.auth.succeeded("127.0.0.1")  # (what a correct token does once the lock is over)
        assert PolicyClient(url, token="right", timeout=20).ping() >= 0


def test_auth_limiter_backs_off_and_stays_bounded():
    from baku.serve.guard import AuthLimiter

    now = [0.0]
    lim = AuthLimiter(base=0.5, cap=4.0, max_addresses=3, clock=lambda: now[0])
    assert lim.locked("a") == 0
    locks = [lim.failed("a")[1] for _ in range(5)]
    assert locks == [0.5, 1.0, 2.0, 4.0, 4.0]
    assert lim.locked("a") == 4.0 and lim.locked("a") == 4.0
    assert lim.failed("a") == (6, 4.0, 2)  # the two refused tries are reported with the next failure
    now[0] = 10.0
    assert lim.locked("a") == 0
    for addr in "bcde":
        lim.failed(addr)
    assert len(lim) == 3 and lim.locked("a") == 0  # "a" was forgotten first
    lim.succeeded("e")
    assert len(lim) == 2


def test_offending_values_are_cut_in_replies_and_logs(checkpoint):
    logs: list[str] = []
    srv, th = server(checkpoint, logs, max_message_bytes=8 << 20)
    with th as url:
        c = PolicyClient(url, timeout=30)
        reply = c.send_raw(msgpack.packb({"type": "x" * 5_000_000, "id": 1}), timeout=30)
        assert reply["code"] == "bad_request" and "5000000 chars" in reply["message"]
        assert len(P.pack(reply)) < 1000
        reply = c.send_raw(P.pack(P.infer(2, {**P.encode_obs(obs()), "k" * 3_000_000: 1})), timeout=30)
        assert reply["code"] == "bad_observation" and reply["id"] == 2 and len(reply["message"]) < 700
        c.close()
        with connect(url, max_size=None) as ws:
            ws.send(P.pack({**P.hello(None), "client": "c" * 6_000_000}))
            assert P.unpack(ws.recv(timeout=30))["type"] == "hello"
        wait_until(lambda: any("closed after" in line for line in logs), "the log line")
        assert max(len(line) for line in logs) < 600


def test_error_reply_carries_the_id_when_the_envelope_is_readable(checkpoint):
    srv, th = server(checkpoint)
    with th as url:
        c = PolicyClient(url, timeout=20)
        corrupt = {P.ARRAY_TAG: 1, "dtype": "<f4", "shape": [PDIM], "data": b"\x00" * 16}
        reply = c.send_raw(P.pack(P.infer(41, {**P.encode_obs(obs()), "proprio": corrupt})))
        assert reply["code"] == "bad_encoding" and reply["id"] == 41 and "'<f4'" in reply["message"]
        reply = c.send_raw(msgpack.packb([1, 2, 3]))  # not a map: no id to give
        assert reply["code"] == "bad_request" and reply["id"] is None
        reply = c.send_raw(P.pack({**P.infer(42, P.encode_obs(obs())), "retrun_chunk": True}))
        assert reply["code"] == "bad_request" and reply["id"] == 42 and "retrun_chunk" in reply["message"]
        with pytest.raises(PolicyUnavailable):
            c.send_raw(b"\x00" * (4 * srv.max_message_bytes))  # over the hard frame limit: connection closed
        c.close()


def test_server_embeddings_are_minilm_and_not_kept_by_the_text_encoder():
    """The server's default encoder is MiniLM (the same vectors training uses) without the encoder's
    own unbounded per-string cache: the server's LRU is the only place a client's string is kept."""
    from baku.models import text
    from baku.serve.instructions import embed_uncached

    v = embed_uncached(["put the mug on the shelf"])
    assert v.shape == (1, text.TEXT_DIM) and np.isclose(np.linalg.norm(v), 1.0, atol=1e-5)
    assert "put the mug on the shelf" not in text._cache
    assert np.allclose(text.embed(["put the mug on the shelf"]), v, atol=1e-6)  # cached path: same vector


@pytest.mark.parametrize("mode", ["exp", "open_loop"])
def test_batched_non_finite_row_fails_alone(checkpoint, mode):
    """Two robots in one forward, one with proprio 1e30: only that one fails, and its slot is as before
    (ensembling and open-loop chunk execution alike); the other robot's action is the one it gets alone."""
    from baku.policy import Policy
    from baku.serve.batcher import BatchedPolicy
    from baku.serve.protocol import ProtocolError
    from baku.serve.session import Session

    pol = Policy.from_checkpoint(checkpoint, ensemble=mode)
    bp = BatchedPolicy(pol, max_sessions=3)
    try:
        slots = [bp.open() for _ in range(3)]
        sess = [Session(pol.describe(), s) for s in slots]
        dec = lambda s, o: s.decode(P.unpack(P.pack(P.encode_obs(o))))  # noqa: E731
        good, bad = obs(5), obs(6, proprio=np.full(PDIM, 1e30, np.float32))
        # Ensembling: one step first, so there is state to spoil. Open loop: the bad request must be a re-plan
        # (mid-chunk its input is not used at all), i.e. the first of an episode.
        warm = [obs(4)] if mode == "exp" else []
        first = [bp.submit(s.slot, dec(s, o)).result(30)[0] for s in sess[:2] for o in warm]
        with bp._compute:  # hold the worker so that both requests queue and run as one batch
            futs = [bp.submit(sess[0].slot, dec(sess[0], good)), bp.submit(sess[1].slot, dec(sess[1], bad))]
        ok = futs[0].result(30)[0]
        with pytest.raises(ProtocolError) as e:
            futs[1].result(30)
        assert e.value.code == "non_finite_output" and np.isfinite(first).all() and np.isfinite(ok).all()
        after = bp.submit(sess[1].slot, dec(sess[1], good)).result(30)[0]  # the bad slot, as if untouched
        for o in warm:
            bp.submit(sess[2].slot, dec(sess[2], o)).result(30)
        fresh = bp.submit(sess[2].slot, dec(sess[2], good)).result(30)[0]  # a slot that saw only good ones
        assert np.allclose(after, fresh, atol=1e-6) and np.allclose(ok, fresh, atol=1e-6)
    finally:
        bp.shutdown()
