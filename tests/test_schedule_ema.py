"""The learning-rate schedule at chosen steps, and EMA weights being what a checkpoint serves."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file

from baku.config import apply_overrides, preset
from baku.data.synthetic import make_toy_dataset
from baku.train.loop import _lr_lambda


def test_warmup_then_cosine_at_chosen_steps():
    f = _lr_lambda(apply_overrides(preset("tiny"), ["train.steps=110", "train.warmup_steps=10",
                                                    "train.schedule=cosine"]))
    assert [round(f(s), 6) for s in (0, 4, 9)] == [0.1, 0.5, 1.0]  # linear warm-up to the peak
    assert f(10) == pytest.approx(1.0) and f(60) == pytest.approx(0.5) and f(110) == pytest.approx(0.0, abs=1e-12)
    const = _lr_lambda(apply_overrides(preset("tiny"), ["train.steps=50", "train.warmup_steps=5"]))
    assert const(2) == pytest.approx(0.6) and const(5) == 1.0 and const(49) == 1.0


def test_ema_weights_are_what_the_checkpoint_and_policy_carry(tmp_path):
    from baku.policy import Policy
    from baku.train.checkpoint import resolve
    from baku.train.loop import train

    data = make_toy_dataset(tmp_path / "toy", episodes_per_task=3, image_size=32)
    cfg = apply_overrides(preset("tiny"), [f"data.path={data}", "train.steps=6", "train.batch_size=4",
                                           "train.ema=0.5", f"train.out_dir={tmp_path}", "train.run_name=r",
                                           "train.progress=false", "data.val_fraction=0", "model.n_layer=1",
                                           "train.lr=1e-2"])
    ck = resolve(train(cfg))
    served = load_file(str(ck / "model.safetensors"))
    raw = {k[4:]: v for k, v in load_file(str(ck / "train_state.safetensors")).items() if k.startswith("raw.")}
    moved = [k for k in raw if raw[k].is_floating_point() and not torch.equal(raw[k], served[k].to(raw[k].dtype))]
    assert moved, "with EMA the served weights must differ from the raw trained weights"
    policy = Policy.from_checkpoint(ck)
    assert policy.cfg.train.ema == 0.5  # the checkpoint says it carries EMA weights
    sd = policy.model.state_dict()
    k = moved[0]
    torch.testing.assert_close(sd[k].float(), served[k].float())
    assert not torch.equal(sd[k].float(), raw[k].float())
