"""Temporal ensembling against a slow, obviously-correct reference."""

from __future__ import annotations

import numpy as np

from baku.ensemble import ChunkExecutor, TemporalEnsembler


def slow_reference(chunks_per_step: list[np.ndarray], m: float) -> list[np.ndarray]:
    """chunks_per_step[s]: the [q, A] chunk predicted at step s. Returns the executed action per step."""
    out = []
    q = chunks_per_step[0].shape[0]
    for t in range(len(chunks_per_step)):
        cands = [chunks_per_step[s][t - s] for s in range(max(0, t - q + 1), t + 1)]  # oldest first
        w = np.array([np.exp(-m * i) for i in range(len(cands))])
        out.append(sum(wi * c for wi, c in zip(w / w.sum(), cands)))
    return out


def test_matches_reference_with_exact_zeros_and_resets():
    rng = np.random.default_rng(0)
    n, q, A, T, m = 3, 5, 2, 17, 0.3
    chunks = rng.normal(size=(T, n, q, A))
    chunks[rng.random(chunks.shape) < 0.3] = 0.0  # exact zeros must not drop a chunk
    chunks[4, 1] = 0.0                              # a chunk that is all zeros is still a prediction
    ens = TemporalEnsembler(n, q, A, m)
    got = np.stack([ens.update(chunks[t]) for t in range(T)])  # [T, n, A]
    for e in range(n):
        ref = np.stack(slow_reference([chunks[t, e] for t in range(T)], m))
        np.testing.assert_allclose(got[:, e], ref, rtol=1e-5, atol=1e-6)
    # Reset one env: it starts over, the others keep their history.
    ens.reset([1])
    new = rng.normal(size=(n, q, A))
    a = ens.update(new)
    np.testing.assert_allclose(a[1], new[1, 0], rtol=1e-6)
    assert not np.allclose(a[0], new[0, 0])


def test_subset_update_and_paper_default_weights():
    q, A = 10, 1
    ens = TemporalEnsembler(2, q, A, m=0.01)
    for t in range(q):
        ens.update(np.full((1, q, A), float(t)), env_ids=[0])  # only env 0 steps
    # Step 9 sees chunks 0..9 proposing 0..9, weights exp(-0.01 i) with i=0 the oldest (value 0).
    w = np.exp(-0.01 * np.arange(q))
    ens2 = TemporalEnsembler(1, q, A, m=0.01)
    for t in range(q - 1):
        ens2.update(np.full((1, q, A), float(t)))
    last = ens2.update(np.full((1, q, A), 9.0))
    np.testing.assert_allclose(last[0, 0], (w * np.arange(q)).sum() / w.sum(), rtol=1e-6)
    assert ens.t.tolist() == [q, 0]


def test_open_loop_executor_queries_every_q_steps():
    ex = ChunkExecutor(1, 3, 1)
    acts, queries = [], 0
    for t in range(7):
        need = ex.needs_query()
        chunk = None
        if need[0]:
            queries += 1
            chunk = np.arange(t, t + 3, dtype=np.float32).reshape(1, 3, 1)
        acts.append(float(ex.update(chunk, np.flatnonzero(need))[0, 0]))
    assert queries == 3 and acts == [0, 1, 2, 3, 4, 5, 6]


def test_open_loop_subset_of_envs_advances_only_those():
    ex = ChunkExecutor(2, 2, 1)
    ex.update(np.array([[[1.0], [2.0]], [[5.0], [6.0]]]), [0, 1], [0, 1])
    assert ex.update(None, [], [0]).ravel().tolist() == [2.0]  # env 1 did not step
    assert ex.needs_query().tolist() == [True, False]
    assert ex.update(None, [], [1]).ravel().tolist() == [6.0]
