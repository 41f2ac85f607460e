"""Each head inside the full BakuModel: trains through the trainer (pre-fit stage included),
checkpoints, reloads and acts through Policy with temporal ensembling; the pre-fit cache is
reused by a second run and by a resume."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from baku.config import apply_overrides, preset
from baku.data.synthetic import INSTRUCTIONS, render_block
from baku.policy import Policy
from baku.train.checkpoint import load_weights
from baku.train.loop import train

from conftest import TINY

HEADS = ["gmm", "bet", "vqbet", "diffusion"]


def tiny_cfg(data, out, name, head, history=1, steps=3):
    cfg = apply_overrides(preset("tiny"), [f"data.path={data}", f"train.out_dir={out}", f"train.run_name={name}",
                                           f"model.head={head}", f"data.history={history}", f"train.steps={steps}",
                                           "train.save_every=1000", "train.threads=1", *TINY])
    # Not a ModelConfig field yet (read with getattr); does not change any tensor shape, so the
    # checkpoint (which stores only ModelConfig fields) still rebuilds the same model.
    cfg.model.vqbet_vqvae_steps = 60
    return cfg


def _obs(x: float, n: int):
    return {"images": {"front": render_block(np.full(n, x), 32)},
            "proprio": np.tile(np.array([[x, 1 - x]], np.float32), (n, 1)),
            "instruction": [INSTRUCTIONS["left"]] * n}


@pytest.mark.parametrize("history", [1, 3])
@pytest.mark.parametrize("head", HEADS)
def test_head_trains_saves_loads_and_acts(head, history, toy_dataset, tmp_path):
    run = train(tiny_cfg(toy_dataset, tmp_path, f"{head}-h{history}", head, history))
    pol = Policy.from_checkpoint(run)  # strict: every head tensor (centers, VQ-VAE) is in the checkpoint
    assert pol.mode == "exp" and type(pol.model.head).name == head
    weights = load_weights(run)
    assert all(torch.equal(weights[k], v) for k, v in pol.model.state_dict().items())
    if hasattr(pol.model.head, "is_fitted"):
        assert pol.model.head.is_fitted()
    pol.reset(num_envs=2)
    for t in range(6):
        act = pol.act(_obs(0.4 + 0.01 * t, 2))
        assert act.shape == (2, 2) and act.dtype == np.float32 and np.isfinite(act).all()


def test_prefit_cache_reused_by_second_run_and_resume(toy_dataset, tmp_path, capsys):
    # VQ-BeT: the reference re-pretrains its VQ-VAE inside every launch (k-means is covered in test_heads_prefit).
    head = "vqbet"
    train(tiny_cfg(toy_dataset, tmp_path, "first", head, steps=2))
    out = capsys.readouterr().out
    assert f"prefit {head}: fitted" in out
    assert len(list((tmp_path / ".cache" / "prefit").glob(f"{head}-*.safetensors"))) == 1
    train(tiny_cfg(toy_dataset, tmp_path, "second", head, steps=2))
    assert f"prefit {head}: restored" in capsys.readouterr().out
    run = train(tiny_cfg(toy_dataset, tmp_path, "first", head, steps=4), resume=tmp_path / "first")
    out = capsys.readouterr().out
    assert f"prefit {head}: restored" in out and "fitted in" not in out
    a = Policy.from_checkpoint(run).model.head.fit_state()
    b = Policy.from_checkpoint(tmp_path / "second").model.head.fit_state()
    assert all(torch.equal(a[k], b[k]) for k in a)  # the same fitted stage in both runs
