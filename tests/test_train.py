"""Training end to end on the toy task: instruction following, checkpoint round trip, exact resume (DDP: test_ddp)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from baku.config import apply_overrides, preset
from baku.data.synthetic import INSTRUCTIONS, render_block
from baku.policy import ObservationError, Policy
from baku.train.checkpoint import load_weights
from baku.train.loop import train

from conftest import TINY


def _obs(x: float, instr):
    n = len(instr)
    return {"images": {"front": render_block(np.full(n, x), 32)},
            "proprio": np.tile(np.array([[x, 1 - x]], np.float32), (n, 1)), "instruction": instr}


def test_policy_follows_the_instruction(tiny_checkpoint, tiny_run):
    """Same observation, opposite instructions -> opposite first action component."""
    log = [json.loads(line) for line in open(tiny_run / "log.jsonl")]
    assert log[-1]["loss"] < 0.5 * log[0]["loss"]  # the loss falls
    pol = Policy.from_checkpoint(tiny_checkpoint)
    for x in (0.4, 0.5, 0.6):
        chunk = pol.predict_chunk(_obs(x, [INSTRUCTIONS["left"], INSTRUCTIONS["right"]]))
        left, right = chunk[0, 0, 0], chunk[1, 0, 0]
        assert left < -0.25 and right > 0.25, (x, left, right)


def test_checkpoint_round_trip_same_actions(tiny_checkpoint):
    a, b = Policy.from_checkpoint(tiny_checkpoint), Policy.from_checkpoint(tiny_checkpoint)
    obs = _obs(0.45, [INSTRUCTIONS["left"]] * 3)
    a.reset(num_envs=3)
    b.reset(num_envs=3)
    for _ in range(5):
        np.testing.assert_array_equal(a.act(obs), b.act(obs))
    weights = load_weights(tiny_checkpoint)
    assert all(torch.equal(weights[k], v) for k, v in a.model.state_dict().items())


def test_policy_rejects_bad_observations(tiny_checkpoint):
    pol = Policy.from_checkpoint(tiny_checkpoint, allow_new_instructions=False)
    good = _obs(0.5, [INSTRUCTIONS["left"]])
    with pytest.raises(ObservationError, match="images.front"):
        pol.act({**good, "images": {}})
    with pytest.raises(ObservationError, match="32x32"):
        pol.act({**good, "images": {"front": np.zeros((1, 16, 16, 3), np.uint8)}})
    with pytest.raises(ObservationError, match="proprio"):
        pol.act({**good, "proprio": np.zeros((1, 5), np.float32)})
    with pytest.raises(ObservationError, match="not one this policy was trained on"):
        pol.act({**good, "instruction": ["dance"]})


def _cfg(data, out, name, steps, extra=()):
    return apply_overrides(preset("tiny"), [f"data.path={data}", f"train.out_dir={out}", f"train.run_name={name}",
                                           f"train.steps={steps}", "model.dropout=0.1", "train.save_every=1000",
                                           *TINY, *extra])


def test_resume_continuity(toy_dataset, tmp_path):
    """N steps in one go == N/2, stop, resume N/2 (weights, optimizer, RNG, data stream).

    One compute thread: with the default (every core, adaptive) the thread governor may change the team size
    mid-run when another process is busy (CI runs two test workers), and a different team sums a
    convolution's gradient in a different order (1 vs 2 threads: 1.7e-4 apart after 16 steps)."""
    extra = ("train.ema=0.9", "train.schedule=cosine", "train.warmup_steps=3", "train.grad_clip=1.0",
             "train.val_every=4", "train.threads=1")  # every head, validation, extension: tests/test_resume.py
    straight = train(_cfg(toy_dataset, tmp_path, "straight", 16, extra))
    half = train(_cfg(toy_dataset, tmp_path, "half", 16, extra), max_steps=8)
    assert (half / "checkpoints" / "latest").read_text() == "step_00000008"
    from baku.config import from_dict

    resumed = train(from_dict(json.loads((half / "config.json").read_text())), resume=half)
    a, b = load_weights(straight), load_weights(resumed)
    assert (half / "checkpoints" / "latest").read_text() == "step_00000016"
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    steps = [json.loads(line)["step"] for line in open(resumed / "log.jsonl")]
    assert steps == [4, 8, 10, 12, 16]  # logs continue in the same file (log_every=10, val_every=4)


def test_bad_dataset_is_refused_before_training(toy_dataset, tmp_path):
    import shutil

    from baku.data import DatasetError

    bad = tmp_path / "bad"
    shutil.copytree(toy_dataset, bad)
    actions = bad / "episodes" / "000003" / "actions.npy"
    a = np.load(actions)
    a[2, 0] = np.nan
    np.save(actions, a)
    before = sorted(p.name for p in bad.rglob("*"))
    with pytest.raises(DatasetError, match="episode 3.*'actions' contains NaN"):
        train(_cfg(bad, tmp_path, "bad", 5))
    assert sorted(p.name for p in bad.rglob("*")) == before and not (tmp_path / "bad" / "checkpoints").exists()
    np.save(actions, np.zeros((len(a), 5), np.float32))
    with pytest.raises(DatasetError, match="episode 3.*action dimension"):
        train(_cfg(bad, tmp_path, "bad2", 5))


def test_worker_processes_give_the_same_batches_as_the_thread(toy_dataset, tmp_path):
    """data.num_workers=2 (DataLoader processes, uint8 images) trains exactly like the prefetch thread."""
    a = train(_cfg(toy_dataset, tmp_path, "thread", 4, ("model.dropout=0.0", "train.threads=1")))
    b = train(_cfg(toy_dataset, tmp_path, "workers", 4, ("model.dropout=0.0", "train.threads=1",
                                                          "data.num_workers=2")))
    wa, wb = load_weights(a), load_weights(b)
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=1e-5, atol=1e-6, msg=k)


def test_ensembling_modes_through_the_policy(tiny_checkpoint):
    obs = _obs(0.5, [INSTRUCTIONS["right"]])
    first = Policy.from_checkpoint(tiny_checkpoint, ensemble="open_loop")
    chunk = first.predict_chunk(obs)[0]
    first.reset(num_envs=1)
    got = np.stack([first.act(_obs(0.5 + 0.01 * t, [INSTRUCTIONS["right"]]))[0] for t in range(first.chunk)])
    np.testing.assert_allclose(got, chunk, rtol=1e-5)  # the first chunk, executed open-loop
    one = Policy.from_checkpoint(tiny_checkpoint, ensemble="first")
    one.reset(num_envs=1)
    np.testing.assert_allclose(one.act(obs)[0], chunk[0], rtol=1e-5)
    exp = Policy.from_checkpoint(tiny_checkpoint)  # exp: the first step has one candidate chunk
    exp.reset(num_envs=1)
    np.testing.assert_allclose(exp.act(obs)[0], chunk[0], rtol=1e-5)
