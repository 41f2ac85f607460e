"""Random shifts are a training transform only: a checkpoint trained with ``data.augment=shift`` gets the frames it
is given, unshifted, at evaluation (``Policy.act``, what ``baku eval`` runs) and in the server's batched path
(``BatchedPolicy``, what ``baku serve`` runs), and the shift code is not called there."""

from __future__ import annotations

import numpy as np
import pytest

from baku.config import apply_overrides, preset
from baku.data.synthetic import INSTRUCTIONS, make_toy_dataset

SIZE = 32


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(checkpoint, shift calls made while training) for a tiny run with random shifts of up to 4 pixels."""
    import baku.data.sampler as sampler
    from baku.train.checkpoint import resolve
    from baku.train.loop import train

    root = tmp_path_factory.mktemp("aug-inf")
    data = make_toy_dataset(root / "toy", episodes_per_task=3, image_size=SIZE)
    cfg = apply_overrides(preset("tiny"), [f"data.path={data}", "train.steps=3", "train.batch_size=4",
                                           "data.augment=shift", "data.augment_pad=4", f"train.out_dir={root}",
                                           "train.run_name=r", "train.progress=false", "data.val_fraction=0",
                                           "model.n_layer=1"])
    calls = []
    real = sampler.random_shift
    mp = pytest.MonkeyPatch()
    mp.setattr(sampler, "random_shift", lambda *a, **kw: calls.append(1) or real(*a, **kw))
    try:
        ck = resolve(train(cfg))
    finally:
        mp.undo()
    return ck, len(calls)


def _frames(seed: int) -> np.ndarray:
    """A frame whose every pixel differs from its neighbours, so any shift would show: uint8 [SIZE, SIZE, 3]."""
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)


def _obs(seed: int) -> dict:
    return {"images": {"front": _frames(seed)[None]}, "proprio": np.array([[0.4, 0.6]], np.float32),
            "instruction": [INSTRUCTIONS["left"]]}


def _recording(policy, seen: list):
    forward = policy._forward

    def record(batch):
        seen.append(batch["images"].copy())
        return forward(batch)

    policy._forward = record


def test_training_shifted_but_evaluation_sees_the_frames_as_given(trained, monkeypatch):
    import baku.data.augment as augment
    import baku.data.sampler as sampler
    from baku.policy import Policy

    ck, train_calls = trained
    assert train_calls > 0  # the hook below would see a shift: training did call it
    calls = []
    for mod in (sampler, augment):
        monkeypatch.setattr(mod, "random_shift", lambda *a, **kw: calls.append(1))
        monkeypatch.setattr(mod, "draw_shifts", lambda *a, **kw: calls.append(1))
    policy = Policy.from_checkpoint(ck)
    assert policy.cfg.data.augment == "shift"  # the checkpoint says it was trained with shifts
    seen: list = []
    _recording(policy, seen)
    policy.reset(num_envs=1)
    first = [policy.act(_obs(s)) for s in range(3)]
    for s, images in enumerate(seen):  # [1, T, V, H, W, 3]: the newest step is this call's frame, unshifted
        np.testing.assert_array_equal(images[0, -1, 0], _frames(s))
    policy.reset(num_envs=1)
    again = [policy.act(_obs(s)) for s in range(3)]
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)  # a random shift would make the replay differ
    assert calls == []


def test_server_batches_see_the_frames_as_given(trained, monkeypatch):
    import baku.data.sampler as sampler
    from baku.policy import Policy
    from baku.serve.batcher import BatchedPolicy

    ck, _ = trained
    calls = []
    monkeypatch.setattr(sampler, "random_shift", lambda *a, **kw: calls.append(1))
    policy = Policy.from_checkpoint(ck, allow_new_instructions=False)
    seen: list = []
    _recording(policy, seen)
    bp = BatchedPolicy(policy, max_sessions=2)
    try:
        emb = policy.embed_instructions([INSTRUCTIONS["left"]])[0]
        slot = bp.open()
        obs = {"images": {"front": _frames(7)}, "proprio": np.array([0.4, 0.6], np.float32),
               "instruction": INSTRUCTIONS["left"]}
        bp.submit(slot, obs, embedding=emb).result(60)
    finally:
        bp.shutdown()
    assert seen, "the server's forward pass was not reached"
    np.testing.assert_array_equal(seen[-1][0, -1, 0], _frames(7))
    assert calls == []
