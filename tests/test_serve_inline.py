"""BatchedPolicy.run_or_submit: a request that finds the policy idle is computed on the caller's thread,
with the same actions (ensembling state included) as the hand-over to the inference thread; requests
that arrive during such a forward queue and run together after it, each with its own observation."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from baku_client import protocol as P

CAMS, SIZE, PDIM, ADIM = ["front"], 32, 5, 4
INSTR = "reach the red cube"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from baku.serve.random_checkpoint import random_checkpoint

    return random_checkpoint(tmp_path_factory.mktemp("inline"), cameras=CAMS, image_size=SIZE, proprio_dim=PDIM,
                             action_dim=ADIM)


def wire(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {"images": {c: rng.integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8) for c in CAMS},
            "proprio": rng.normal(size=PDIM).astype(np.float32), "instruction": INSTR}


def batched(checkpoint, inline: bool, sessions: int = 4):
    """A BatchedPolicy whose policy records the thread of every forward (names in .threads)."""
    from baku.policy import Policy
    from baku.serve.batcher import BatchedPolicy
    from baku.serve.session import Session

    pol = Policy.from_checkpoint(checkpoint, allow_new_instructions=False)
    threads: list[str] = []
    act = pol.act

    def recording_act(*a, **kw):
        threads.append(threading.current_thread().name)
        return act(*a, **kw)

    pol.act = recording_act
    bp = BatchedPolicy(pol, max_sessions=sessions, inline=inline)
    bp.threads = threads
    sess = [Session(pol.describe(), bp.open()) for _ in range(sessions)]
    emb = pol.embed_instructions([INSTR])[0]
    return bp, sess, emb


def decoded(session, seed: int) -> dict:
    return session.decode(P.unpack(P.pack(P.encode_obs(wire(seed)))))


def test_lone_requests_run_on_the_callers_thread_with_the_hand_overs_actions(checkpoint):
    here, s_here, emb = batched(checkpoint, inline=True)
    there, s_there, _ = batched(checkpoint, inline=False)
    try:
        got: dict = {"inline": [], "hand-over": []}
        for step in range(5):
            f = here.run_or_submit(s_here[0].slot, decoded(s_here[0], step), True, embedding=emb)
            assert f.done()  # computed before run_or_submit returned
            got["inline"].append(f.result())
            got["hand-over"].append(there.run_or_submit(s_there[0].slot, decoded(s_there[0], step), True,
                                                        embedding=emb).result(30))
        assert here.threads == [threading.current_thread().name] * 5
        assert there.threads == ["baku-infer"] * 5
        assert [r[4] for r in got["inline"]] == [True] * 5 and [r[4] for r in got["hand-over"]] == [False] * 5
        for a, b in zip(got["inline"], got["hand-over"]):
            assert np.allclose(a[0], b[0], atol=1e-6) and np.allclose(a[1], b[1], atol=1e-6)
        # ensembling mixes earlier chunks in from step 2 on: the action is no longer the chunk's first row
        last = got["inline"][-1]
        assert not np.allclose(last[0], last[1][0], atol=1e-4)
    finally:
        here.shutdown()
        there.shutdown()


def test_requests_arriving_during_an_inline_forward_are_batched_after_it(checkpoint):
    from baku.policy import Policy

    bp, sess, emb = batched(checkpoint, inline=True)
    try:
        first: dict = {}
        with bp._compute:  # the inline forward below starts and then waits on this lock
            t = threading.Thread(target=lambda: first.update(
                fut=bp.run_or_submit(sess[0].slot, decoded(sess[0], 100), embedding=emb)), name="decoder-0")
            t.start()
            deadline = time.monotonic() + 10
            while not bp._busy and time.monotonic() < deadline:
                time.sleep(0.002)
            assert bp._busy
            later = [bp.run_or_submit(s.slot, decoded(s, 101 + i), embedding=emb) for i, s in enumerate(sess[1:3])]
            assert not any(f.done() for f in later)  # queued behind the busy policy, not computed here
        t.join(30)
        results = [first["fut"].result(30)] + [f.result(30) for f in later]
        assert [r[3] for r in results] == [1, 2, 2] and [r[4] for r in results] == [True, False, False]
        assert bp.threads == ["decoder-0", "baku-infer"]
        # each row is its own robot's: a fresh policy per observation gives the same first actions
        for i, r in enumerate(results):
            alone = Policy.from_checkpoint(checkpoint, allow_new_instructions=False)
            alone.reset(num_envs=1)
            ref = alone.act(decoded(sess[i], 100 + i))[0]
            assert np.allclose(r[0], ref, atol=1e-5), i
        assert not np.allclose(results[1][0], results[2][0], atol=1e-4)
    finally:
        bp.shutdown()


def test_inline_off_hands_every_request_over(checkpoint):
    bp, sess, emb = batched(checkpoint, inline=False)
    try:
        futs = [bp.run_or_submit(s.slot, decoded(s, i), embedding=emb) for i, s in enumerate(sess[:2])]
        assert all(f.result(30)[4] is False for f in futs) and set(bp.threads) == {"baku-infer"}
    finally:
        bp.shutdown()


def test_server_default_hands_every_request_over_on_both_runtimes(checkpoint):
    """PolicyServer's default is the hand-over (inline off) for torch and ONNX Runtime alike; --inline opts in."""
    from baku.policy import Policy
    from baku.serve.server import PolicyServer

    pol = Policy.from_checkpoint(checkpoint, allow_new_instructions=False)
    for runtime in ("torch", "onnx"):
        pol.runtime = runtime  # what an exported policy reports; the old default read only this
        for kwargs, want in (({}, False), ({"inline": True}, True), ({"inline": False}, False)):
            srv = PolicyServer(pol, **kwargs)
            try:
                assert srv.batcher.inline is want, (runtime, kwargs)
            finally:
                srv.close()
