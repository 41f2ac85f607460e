"""Exact resume for every head, with validation on, and a run extended to more steps through the CLI.

A resumed run must end with the weights of an uninterrupted run (to 1e-6). That holds only if the
checkpoint stores the RNG state of the step it was written at, so nothing between steps -- validation
(the diffusion head draws noise and timesteps in its loss), the pre-fit stage, DataLoader start-up --
may draw from the training process's generators. Dropout is on in every case so that the trunk
consumes the stream too.
"""

from __future__ import annotations

import contextlib
import json

import numpy as np
import pytest
import torch

from baku.cli import main as cli
from baku.config import apply_overrides, preset
from baku.train.checkpoint import load_weights, read_meta
from baku.train.loop import train

from conftest import TINY

N, M = 6, 4  # train N steps, then extend to N + M
HEAD_OPTS = {
    "mlp": [],
    "gmm": ["model.gmm_modes=3"],
    "bet": ["model.bet_bins=8", "model.bet_kmeans_iters=10"],
    "vqbet": ["model.vqbet_vqvae_steps=30", "model.vqbet_vqvae_batch=256", "model.vqbet_codes=4"],
    "diffusion": ["model.diffusion_train_steps=20", "model.diffusion_inference_steps=2"],
}


def _overrides(data, out, name, steps, head, extra=()):
    # val_every=4 validates at steps 4 and 8 and at the end of every run: the first half of an extended
    # run validates at step N=6, which a straight run does not.
    return [f"data.path={data}", f"train.out_dir={out}", f"train.run_name={name}", f"train.steps={steps}",
            f"model.head={head}", *HEAD_OPTS[head], "model.dropout=0.1", "train.val_every=4",
            "data.val_fraction=0.1", "train.threads=1", *TINY, *extra]


def _assert_same_weights(a_dir, b_dir):
    a, b = load_weights(a_dir), load_weights(b_dir)
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6, msg=k)


def _val_losses(run_dir) -> dict[int, float]:
    return {r["step"]: r["val_loss"] for r in map(json.loads, open(run_dir / "log.jsonl")) if "val_loss" in r}


@pytest.mark.parametrize("head", list(HEAD_OPTS))
def test_extended_run_matches_a_straight_run(head, toy_dataset, tmp_path):
    """train.steps=N, then `baku train --resume RUN train.steps=N+M` == one run of N+M steps."""
    straight = train(apply_overrides(preset("tiny"), _overrides(toy_dataset, tmp_path, "straight", N + M, head)))
    assert cli(["train", "tiny", *_overrides(toy_dataset, tmp_path, "ext", N, head)]) == 0
    ext = tmp_path / "ext"
    assert read_meta(ext)["step"] == N
    assert cli(["train", "--resume", str(ext), f"train.steps={N + M}"]) == 0
    assert read_meta(ext)["step"] == N + M
    assert json.loads((ext / "config.json").read_text())["train"]["steps"] == N + M
    _assert_same_weights(straight, ext)
    # Validation is seeded: the same weights give the same validation loss in both runs.
    vs, ve = _val_losses(straight), _val_losses(ext)
    assert sorted(vs) == [4, 8, 10] and sorted(ve) == [4, 6, 8, 10]
    for step in (4, 8, 10):
        assert vs[step] == ve[step], (step, vs[step], ve[step])


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_paused_diffusion_run_resumes_exactly(precision, toy_dataset, tmp_path):
    """Stop at step N of an N+M run (validation at N), resume: the weights of the straight run, in both
    precisions, with DataLoader worker processes (their iterator draws a seed from torch's generator)."""
    extra = (f"train.precision={precision}", "data.num_workers=1", "train.ema=0.9")
    straight = train(apply_overrides(preset("tiny"), _overrides(toy_dataset, tmp_path, "s", N + M, "diffusion",
                                                                  extra)))
    paused = train(apply_overrides(preset("tiny"), _overrides(toy_dataset, tmp_path, "p", N + M, "diffusion",
                                                                extra)), max_steps=N)
    assert 6 in _val_losses(paused)  # validation ran right before the checkpoint was written
    assert cli(["train", "--resume", str(paused)]) == 0
    _assert_same_weights(straight, paused)


def test_validation_is_reproducible_and_leaves_the_training_stream_alone(toy_dataset):
    """_validate of a diffusion model: the same value twice, and torch / numpy / python generators untouched."""
    import random

    from baku.train import rng
    from baku.train.build import build
    from baku.train.loop import _validate

    cfg = apply_overrides(preset("tiny"), [f"data.path={toy_dataset}", "model.head=diffusion", "data.val_fraction=0.1",
                                           "train.precision=fp32"])
    built = build(cfg, embed_text=False)
    rng.seed_all(1)
    before = (torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate())
    losses = [_validate(built.model, built.val_sampler, cfg, torch.device("cpu"), contextlib.nullcontext)
              for _ in range(2)]
    assert losses[0] == losses[1]
    assert torch.equal(torch.get_rng_state(), before[0])
    assert (np.random.get_state()[1] == before[1]).all() and random.getstate() == before[2]
    assert built.model.training  # back in training mode


def test_rng_capture_restore_round_trip():
    """Every generator the checkpoint saves comes back bit-exact, including numpy's cached Gaussian."""
    import random

    from baku.train import rng

    rng.seed_all(7)
    np.random.randn()  # leaves half a Box-Muller pair cached
    random.gauss(0, 1)
    saved = rng.capture(torch.device("cpu"))
    first = (torch.rand(4), np.random.randn(3), random.random(), random.gauss(0, 1))
    rng.restore(saved, torch.device("cpu"))
    again = (torch.rand(4), np.random.randn(3), random.random(), random.gauss(0, 1))
    assert torch.equal(first[0], again[0]) and (first[1] == again[1]).all() and first[2:] == again[2:]


def test_resume_refuses_what_cannot_resume(toy_dataset, tmp_path, capsys):
    """`baku train --resume RUN k=v`: one-line errors for a preset, a shape- or data-changing key, or fewer
    steps than trained; the run is left as it was."""
    assert cli(["train", "tiny", *_overrides(toy_dataset, tmp_path, "r", 2, "mlp")]) == 0
    run = str(tmp_path / "r")
    cases = [(["tiny"], "drop the preset 'tiny'"),
             (["model.hidden_dim=32"], "model.hidden_dim cannot change on resume (the run was trained with "
                                       "model.hidden_dim=64)"),
             (["data.val_fraction=0.2"], "data.val_fraction cannot change on resume"),
             (["train.seed=3"], "train.seed cannot change on resume"),
             (["train.steps=1"], "train.steps=1 is below the 2 steps")]
    for args, msg in cases:
        capsys.readouterr()
        assert cli(["train", "--resume", run, *args]) == 2, args
        assert msg in capsys.readouterr().err, args
    assert read_meta(run)["step"] == 2
    # What may change: where the data is, how it is loaded, the step budget, logging.
    assert cli(["train", "--resume", run, f"data.path={toy_dataset}", "data.num_workers=0", "train.steps=3",
                "train.log_every=1"]) == 0
    assert read_meta(run)["step"] == 3
