"""Training windows: padding masks at both episode ends, balance modes, determinism, splits."""

from __future__ import annotations

import numpy as np

from baku.data import DatasetWriter, Episode, EpisodeStore
from baku.data.sampler import WindowSampler, split_episodes


def _store(tmp_path, lengths=(6, 9), tasks=("a", "b")):
    with DatasetWriter(tmp_path / "d") as w:
        for i, (L, t) in enumerate(zip(lengths, tasks)):
            act = np.stack([np.arange(L), np.full(L, i)], -1).astype(np.float32)  # action = [step, episode]
            w.add(Episode(actions=act, instruction=f"do {t}", task=t,
                          images={"c": np.repeat(np.arange(L, dtype=np.uint8)[:, None, None, None], 4, 1)
                                  .repeat(4, 2).repeat(3, 3)},
                          proprio=np.arange(L, dtype=np.float32)[:, None]))
    return EpisodeStore(tmp_path / "d")


def test_window_contents_and_masks_at_both_ends(tmp_path):
    s = _store(tmp_path)
    smp = WindowSampler(s, history=3, chunk=4)
    b = smp.fetch(np.array([0, 0, 1]), np.array([0, 5, 4]))
    # Start of episode: history steps before 0 are padding and repeat frame 0.
    assert b.obs_mask[0].tolist() == [False, False, True]
    assert b.images[0, :, 0, 0, 0, 0].tolist() == [0, 0, 0]
    assert not b.action_mask[0, :2].any()
    assert b.actions[0, 2, :, 0].tolist() == [0, 1, 2, 3] and b.action_mask[0, 2].all()
    # End of episode 0 (length 6), anchor 5: chunk of the last step has one real action.
    assert b.obs_mask[1].all()
    assert b.action_mask[1, 2].tolist() == [True, False, False, False]
    assert b.action_mask[1, 0].tolist() == [True, True, True, False]
    assert b.actions[1, 2, :, 0].tolist() == [5, 5, 5, 5]  # padded targets repeat the last action, masked out
    assert b.proprio[1, :, 0].tolist() == [3, 4, 5]
    # Episode 1 middle: full windows.
    assert b.obs_mask[2].all() and b.action_mask[2].all()
    assert b.actions[2, 0, :, 1].tolist() == [1, 1, 1, 1]
    assert b.instruction.tolist() == [0, 0, 1]


def test_deterministic_and_sharded(tmp_path):
    s = _store(tmp_path)
    smp = WindowSampler(s, history=1, chunk=2, seed=3)
    a, b = smp.batch(7, 8), smp.batch(7, 8)
    np.testing.assert_array_equal(a.actions, b.actions)
    r0, r1 = smp.batch(7, 8, rank=0, world=2), smp.batch(7, 8, rank=1, world=2)
    np.testing.assert_array_equal(np.concatenate([r0.actions, r1.actions]), a.actions)
    assert not np.array_equal(smp.batch(8, 8).actions, a.actions)


def test_task_vs_frame_balance(tmp_path):
    s = _store(tmp_path, lengths=(4, 60), tasks=("short", "long"))
    eps_task, _ = WindowSampler(s, balance="task").draw(0, 4000)
    eps_frame, _ = WindowSampler(s, balance="frame").draw(0, 4000)
    assert abs((eps_task == 0).mean() - 0.5) < 0.05  # tasks equally likely
    assert abs((eps_frame == 0).mean() - 4 / 64) < 0.02  # proportional to frames


def test_split_by_episode_keeps_every_task(tmp_path):
    s = _store(tmp_path, lengths=(5,) * 10, tasks=("a",) * 5 + ("b",) * 5)
    tr, va = split_episodes(s, 0.2, seed=0)
    assert not set(tr) & set(va) and sorted(tr + va) == list(range(10))
    assert len(va) == 2 and {s.episodes[i]["task"] for i in tr} == {"a", "b"}
