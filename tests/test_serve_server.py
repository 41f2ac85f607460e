"""The policy server in its own process, driven by the real client: round trip, every malformed-message
kind, a fuzz run, token refusal, size limit, and per-connection ensembling state."""

from __future__ import annotations

import threading
import time

import msgpack
import numpy as np
import pytest

from baku_client import PolicyClient, PolicyError
from baku_client import protocol as P

TOKEN = "s3cret-token"
CAMS, SIZE, PDIM, ADIM, CHUNK = ["front", "wrist"], 32, 8, 7, 4
KNOWN = "reach the red cube"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from baku.serve.random_checkpoint import random_checkpoint

    return random_checkpoint(tmp_path_factory.mktemp("serve"), cameras=CAMS, image_size=SIZE, proprio_dim=PDIM,
                             action_dim=ADIM)


@pytest.fixture(scope="module")
def server(checkpoint):
    from baku.serve.process import ServerProcess

    # 64 KiB limit: a valid request is ~7 KiB, so "oversized" is cheap to produce.
    # --inline (opt-in): every test below also runs the lone-request inline path.
    with ServerProcess(checkpoint, "--token", TOKEN, "--no-new-instructions", "--max-message-mb", "0.0625",
                       "--inline") as srv:
        yield srv


def obs(seed: int = 0, instruction: str = KNOWN) -> dict:
    rng = np.random.default_rng(seed)
    return {"images": {c: rng.integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8) for c in CAMS},
            "proprio": rng.normal(size=PDIM).astype(np.float32), "instruction": instruction}


@pytest.fixture()
def client(server):
    with PolicyClient(server.url, token=TOKEN, timeout=10) as c:
        yield c


def test_handshake_returns_policy_metadata(client):
    m = client.metadata
    assert m["cameras"] == CAMS and m["image_size"] == SIZE and m["proprio_dim"] == PDIM
    assert m["action_dim"] == ADIM and m["chunk"] == CHUNK and m["control_hz"] == 10.0
    assert KNOWN in m["instructions"] and m["protocol"] == P.PROTOCOL_VERSION
    assert m["accepts_new_instructions"] is False and "jpeg" in m["image_encodings"]


def test_round_trip_raw_and_jpeg(server):
    raw = PolicyClient(server.url, token=TOKEN, timeout=10)
    out = raw.infer(obs(1), return_chunk=True)
    assert out["action"].shape == (ADIM,) and out["action"].dtype == np.float32
    assert out["chunk"].shape == (CHUNK, ADIM) and np.isfinite(out["chunk"]).all()
    assert np.allclose(out["action"], out["chunk"][0], atol=1e-5)  # first step: nothing to ensemble with
    assert {"decode_ms", "queue_ms", "infer_ms", "server_ms", "batch", "inline"} == set(out["timing"])
    assert "rtt_ms" in out and out["timing"]["inline"] is True  # a lone request on an idle server
    assert out["step"] == 1
    jpg = PolicyClient(server.url, token=TOKEN, timeout=10, jpeg_quality=95)
    flat = obs(1)
    flat["images"] = {c: np.full((SIZE, SIZE, 3), 120, np.uint8) for c in CAMS}  # JPEG-exact content
    a, b = raw, jpg
    a.reset()
    assert np.allclose(a.infer(flat)["action"], b.infer(flat)["action"], atol=1e-4)
    raw.close(), jpg.close()


def _arr(dtype="float32", shape=(PDIM,), data=None):
    d = np.zeros(shape, dtype if dtype in P.DTYPES else "float32")
    return {P.ARRAY_TAG: 1, "dtype": dtype, "shape": list(shape), "data": d.tobytes() if data is None else data}


def _infer(**obs_changes) -> bytes:
    o = P.encode_obs(obs(2))
    for k, v in obs_changes.items():
        if "." in k:
            top, sub = k.split(".")
            if v is None:
                o[top].pop(sub)
            else:
                o[top][sub] = v
        elif v is None:
            o.pop(k)
        else:
            o[k] = v
    return P.pack(P.infer(99, o))


MALFORMED = {
    "garbage bytes": (b"\xc1\xff\x00garbage", "bad_encoding", "msgpack"),
    "text frame": ("hello there", "bad_encoding", "text frame"),
    "not a map": (msgpack.packb([1, 2, 3]), "bad_request", "map"),
    "missing type": (msgpack.packb({"id": 1}), "bad_request", "'type'"),
    "unknown type": (msgpack.packb({"type": "explode", "id": 1}), "bad_request", "explode"),
    "missing id": (msgpack.packb({"type": "infer", "obs": {}}), "bad_request", "'id'"),
    "missing obs": (msgpack.packb({"type": "infer", "id": 3}), "bad_request", "'obs'"),
    "second hello": (P.pack(P.hello(TOKEN)), "bad_request", "hello"),
    "bad return_chunk": (P.pack({**P.infer(4, P.encode_obs(obs())), "return_chunk": "yes"}), "bad_request",
                         "return_chunk"),
    "unknown array dtype": (_infer(proprio=_arr("object")), "bad_encoding", "dtype"),
    "array bytes mismatch": (_infer(proprio=_arr(data=b"\x00" * 5)), "bad_encoding", "bytes"),
    "bad array shape field": (_infer(proprio={**_arr(), "shape": "eight"}), "bad_encoding", "shape"),
    "missing camera": (_infer(**{"images.wrist": None}), "bad_observation", "images.wrist"),
    "unknown camera": (_infer(**{"images.belly": np.zeros((SIZE, SIZE, 3), np.uint8)}), "bad_observation",
                       "images.belly"),
    "image wrong size": (_infer(**{"images.front": np.zeros((16, 16, 3), np.uint8)}), "bad_observation",
                         "images.front"),
    "image wrong dtype": (_infer(**{"images.front": np.zeros((SIZE, SIZE, 3), np.float32)}), "bad_observation",
                          "uint8"),
    "image not an array": (_infer(**{"images.front": "pixels"}), "bad_observation", "images.front"),
    "corrupt jpeg": (_infer(**{"images.front": {P.JPEG_TAG: 1, "data": b"\xff\xd8notjpeg"}}), "bad_encoding",
                     "JPEG"),
    "jpeg wrong size": (_infer(**{"images.front": P.encode_jpeg(np.zeros((20, 24, 3), np.uint8))}),
                        "bad_observation", "20x24"),
    "missing proprio": (_infer(proprio=None), "bad_observation", "proprio"),
    "proprio wrong dim": (_infer(proprio=np.zeros(3, np.float32)), "bad_observation", "proprio"),
    "proprio NaN": (_infer(proprio=np.full(PDIM, np.nan, np.float32)), "bad_observation", "NaN"),
    "proprio string": (_infer(proprio="up"), "bad_observation", "proprio"),
    "instruction not text": (_infer(instruction=7), "bad_observation", "instruction"),
    "unknown instruction": (_infer(instruction="juggle the cubes"), "bad_observation", "juggle"),
    "unknown obs key": (_infer(propriocepton=[1.0]), "bad_observation", "propriocepton"),
    "batched obs": (_infer(proprio=np.zeros((2, PDIM), np.float32)), "bad_observation", "proprio"),
    "proprio with batch dim": (_infer(proprio=np.zeros((1, PDIM), np.float32)), "bad_observation", "batch"),
    "image with batch dim": (_infer(**{"images.front": np.zeros((1, SIZE, SIZE, 3), np.uint8)}), "bad_observation",
                             "batch"),
    "proprio bools": (_infer(proprio=[True] * PDIM), "bad_observation", "proprio"),
    "dtype spelled <f4": (_infer(proprio=_arr("<f4")), "bad_encoding", "'<f4'"),
    "unknown envelope key": (P.pack({**P.infer(6, P.encode_obs(obs())), "retrun_chunk": True}), "bad_request",
                             "retrun_chunk"),
    "instruction too long": (_infer(instruction="go " * 400), "bad_observation", "1000"),
    "empty instruction": (_infer(instruction="  "), "bad_observation", "empty"),
    "oversized": (P.pack({"type": "ping", "id": 5, "pad": b"\x00" * 100_000}), "too_large", "exceeds"),
}


# The id the error reply must carry: the request's whenever its envelope is readable.
NO_ID = ("garbage bytes", "text frame", "not a map", "missing id", "oversized", "second hello")


@pytest.mark.parametrize("kind", list(MALFORMED))
def test_malformed_message_gets_error_reply_and_server_keeps_serving(client, kind):
    frame, code, words = MALFORMED[kind]
    reply = client.send_raw(frame)
    assert reply["type"] == "error" and reply["code"] == code, reply
    assert words.lower() in reply["message"].lower(), reply["message"]
    assert reply["fatal"] is False
    if kind in NO_ID:
        assert reply["id"] is None
    elif not isinstance(frame, str):
        sent = msgpack.unpackb(frame, strict_map_key=False)
        assert reply["id"] == sent.get("id") and reply["id"] is not None, (reply, kind)
    out = client.infer(obs(3))  # the same connection still works
    assert out["action"].shape == (ADIM,)


def test_fuzz_thousands_of_random_messages(server):
    rng = np.random.default_rng(0)
    c = PolicyClient(server.url, token=TOKEN, timeout=10)
    valid = _infer()
    atoms = [None, True, 0, -1, 2 ** 40, 1.5, float("nan"), "", "infer", "images", b"\x00" * 4, [], {}]

    def rand_obj(depth=0):
        r = rng.integers(0, 4 if depth < 3 else 1)
        if r == 0:
            return atoms[rng.integers(len(atoms))]
        if r == 1:
            return [rand_obj(depth + 1) for _ in range(rng.integers(0, 4))]
        keys = ["type", "id", "obs", "images", "proprio", "instruction", "front", P.ARRAY_TAG, P.JPEG_TAG, "dtype",
                "shape", "data"]
        return {keys[rng.integers(len(keys))]: rand_obj(depth + 1) for _ in range(rng.integers(0, 4))}

    kinds = {"action": 0, "error": 0, "pong": 0, "reset": 0}
    for i in range(3000):
        r = i % 3
        if r == 0:
            frame = rng.bytes(int(rng.integers(1, 64)))
        elif r == 1:
            obj = rand_obj()
            if isinstance(obj, dict) and rng.random() < 0.5:
                obj["type"] = ["infer", "reset", "ping", "hello"][rng.integers(4)]
                obj["id"] = int(i)
            frame = msgpack.packb(obj, use_bin_type=True)
        else:  # a valid request with a few corrupted bytes
            b = bytearray(valid)
            # Mostly in the envelope and array headers (the first bytes), so most stay invalid and cheap.
            for j in rng.integers(0, min(len(b), 400), int(rng.integers(1, 4))):
                b[j] = int(rng.integers(0, 256))
            frame = bytes(b)
        reply = c.send_raw(frame)
        kinds[reply["type"]] += 1
    assert server.alive()
    assert kinds["error"] > 1500 and kinds["action"] > 0 and sum(kinds.values()) == 3000
    assert c.infer(obs(4))["action"].shape == (ADIM,)
    assert "internal error" not in server.stderr()  # every bad input was caught as the client's error


def test_accepted_lenient_inputs(client):
    """What the protocol accepts besides float32 arrays (docs/deploy.md): proprio as a list of numbers or
    an int/float64 array (converted to float32), an ignored timestamp, an instruction with spaces around."""
    o = P.encode_obs(obs(7))
    ref = client.send_raw(P.pack(P.infer(1, o)))
    client.reset()
    for proprio in (o["proprio"].tolist(), o["proprio"].astype(np.float64)):
        alt = client.send_raw(P.pack(P.infer(2, {**o, "proprio": proprio, "timestamp": 12.5,
                                                 "instruction": f"  {KNOWN} "})))
        client.reset()
        assert alt["type"] == "action" and np.allclose(alt["action"], ref["action"], atol=1e-6)
    ints = client.send_raw(P.pack(P.infer(3, {**o, "proprio": np.arange(PDIM, dtype=np.int64)})))
    assert ints["type"] == "action" and ints["step"] == 1


def test_token_refused(server):
    for token in (None, "wrong"):
        with pytest.raises(PolicyError) as e:
            PolicyClient(server.url, token=token, timeout=10)
        # The second wrong try comes within the first one's lock-out (tests/test_serve_limits.py).
        assert e.value.code in ("unauthorized", "rate_limited") and e.value.fatal
    deadline = time.monotonic() + 30
    while True:  # the lock-out is short; the right token then gets in
        try:
            assert PolicyClient(server.url, token=TOKEN, timeout=10).ping() >= 0
            break
        except PolicyError as e:
            assert e.code == "rate_limited" and time.monotonic() < deadline


def test_ensembling_state_isolated_between_concurrent_clients(server):
    """Four robots step in lock-step (so their requests are micro-batched together); each one's actions
    must equal what it gets alone, i.e. its ensembling state is its own."""
    observations = [obs(10), obs(11, instruction="reach the blue cube"), obs(12), obs(13)]
    barrier = threading.Barrier(len(observations))
    got: dict = {}
    batches: list[int] = []

    def run(i, together):
        with PolicyClient(server.url, token=TOKEN, timeout=20) as c:
            c.reset()
            seq = []
            for _ in range(6):
                if together:
                    barrier.wait(20)
                out = c.infer(observations[i])
                seq.append(out["action"])
                batches.append(out["timing"]["batch"])
            got[(i, together)] = np.stack(seq)

    threads = [threading.Thread(target=run, args=(i, True)) for i in range(len(observations))]
    [t.start() for t in threads]
    [t.join(60) for t in threads]
    assert max(batches) >= 2, batches  # the requests really shared forward passes
    for i in range(len(observations)):
        run(i, False)  # alone, sequentially
        assert np.allclose(got[(i, True)], got[(i, False)], atol=1e-5), i
    # Ensembling makes the sequence change over steps even for a constant observation: the test is not vacuous.
    ref_a, ref_b = got[(0, False)], got[(1, False)]
    assert not np.allclose(ref_a[0], ref_a[3], atol=1e-4)
    assert not np.allclose(ref_a[3], ref_b[3], atol=1e-4)


def test_reset_starts_a_new_episode(client):
    o = obs(20)
    first = [client.infer(o)["action"] for _ in range(3)]
    client.reset()
    again = client.infer(o)
    assert again["step"] == 1 and np.allclose(again["action"], first[0], atol=1e-5)


def test_batcher_one_bad_request_does_not_fail_its_batch(checkpoint):
    """In-process: requests queued together run as one batch; a bad one is answered alone with its error."""
    from baku.policy import Policy
    from baku.serve.batcher import BatchedPolicy
    from baku.serve.protocol import ProtocolError
    from baku.serve.session import Session

    pol = Policy.from_checkpoint(checkpoint, allow_new_instructions=False)
    bp = BatchedPolicy(pol, max_sessions=4)
    try:
        slots = [bp.open() for _ in range(4)]
        assert bp.open() is None  # full
        sess = [Session(pol.describe(), s) for s in slots]
        reqs = [s.decode(P.unpack(P.pack(P.encode_obs(obs(30 + i))))) for i, s in enumerate(sess)]
        with bp._compute:  # hold the worker: it takes the first request, then blocks on the lock ...
            futs = [bp.submit(sess[0].slot, reqs[0], True)]
            deadline = time.monotonic() + 10
            while bp._queue and time.monotonic() < deadline:
                time.sleep(0.005)
            # ... so these three queue up together and form one batch, however the threads are scheduled.
            futs += [bp.submit(s.slot, r, True) for s, r in zip(sess[1:], reqs[1:])]
        alone = [f.result(30) for f in futs]
        assert [r[3] for r in alone] == [1, 3, 3, 3]
        bad = sess[2].decode(P.unpack(P.pack(P.encode_obs(obs(40, instruction="fly away")))))
        with bp._compute:
            futs = [bp.submit(s.slot, bad if i == 2 else s.decode(P.unpack(P.pack(P.encode_obs(obs(30 + i))))))
                    for i, s in enumerate(sess)]
        for i, f in enumerate(futs):
            if i == 2:
                with pytest.raises(ProtocolError, match="fly away"):
                    f.result(30)
            else:
                assert f.result(30)[0].shape == (ADIM,)
        assert alone[0][1].shape == (CHUNK, ADIM)
    finally:
        bp.shutdown()


def test_frame_over_the_hard_limit_closes_only_that_connection(server, client):
    other = PolicyClient(server.url, token=TOKEN, timeout=10)
    from baku_client import PolicyUnavailable

    with pytest.raises(PolicyUnavailable):  # 4x the limit is never buffered: the websocket layer closes it
        client.send_raw(b"\x00" * (5 * 65536))
    assert other.infer(obs(5))["action"].shape == (ADIM,)  # everyone else is unaffected
    assert client.infer(obs(5))["action"].shape == (ADIM,)  # and the client reconnects by itself
    other.close()


@pytest.fixture()
def small_server(checkpoint):
    """An in-process server (thread) with 2 slots and a 0.5 s handshake timeout."""
    from baku.policy import Policy
    from baku.serve.process import ServerThread
    from baku.serve.server import PolicyServer

    srv = PolicyServer(Policy.from_checkpoint(checkpoint), max_clients=2, handshake_timeout=0.5, log=lambda s: None,
                       evict_idle_after=0)
    with ServerThread(srv) as url:
        yield srv, url


def test_server_full_and_silent_clients_are_refused(small_server):
    from websockets.sync.client import connect

    srv, url = small_server
    a, b = PolicyClient(url), PolicyClient(url)
    with pytest.raises(PolicyError) as e:
        PolicyClient(url)
    assert e.value.code == "server_full" and e.value.fatal
    b.close()
    deadline = time.monotonic() + 20
    while len(srv.sessions) > 1:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    c = PolicyClient(url)  # the slot was given back
    assert c.infer(obs(6))["action"].shape == (ADIM,) and a.ping() >= 0
    a.close(), c.close()
    with connect(url) as ws:  # connects but never says hello
        reply = P.unpack(ws.recv(timeout=5))
    assert reply["code"] == "not_ready" and reply["fatal"]
