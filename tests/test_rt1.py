"""RT-1 baseline (model.arch=rt1): shapes, bins, a falling loss, the TokenLearner trains (the authors' bug),
checkpoint round trip and exact resume, served by baku serve, parameter count beside the authors', bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from baselines_common import (assert_bf16_run_trains, assert_resume_is_exact, libero_spec, losses, mode_overrides,
                              random_batch, serve_episode, spec_and_stats, tiny_cfg, train_tiny)
from baku.config import ConfigError, apply_overrides, preset
from baku.models.action_bins import ActionBins
from baku.models.arch import make_model, param_counts

MODES = ["pixels", "pixels+proprio", "state"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from baku.data.synthetic import make_toy_dataset

    return make_toy_dataset(tmp_path_factory.mktemp("rt1data") / "toy", episodes_per_task=6, image_size=16)


@pytest.fixture(scope="module")
def run(data, tmp_path_factory):
    return train_tiny("rt1", data, tmp_path_factory.mktemp("rt1runs"), "rt1", 40, ["train.lr=1e-3"])


@pytest.mark.parametrize("mode", MODES)
def test_shapes(mode):
    spec, stats = spec_and_stats(mode)
    model = make_model(tiny_cfg("rt1", mode_overrides(mode)), spec, stats)
    b = random_batch(model)
    n_img = 0 if mode == "state" else 2 * 2  # 2 views x 2 TokenLearner tokens
    assert model.tokens_per_step == n_img + int(mode != "pixels") + 1
    assert model.features(b).shape == (3, 2, 32)  # one feature per history step
    logits = model.head(model.features(b))
    assert logits.shape == (3, 2, 3, 16)  # [B, T, A, bins]
    out = model.loss(b)
    assert out["loss"].ndim == 0 and float(out["loss"].detach()) > 0
    assert model.predict(b).shape == (3, 1, 3)  # one action per step


def test_bins_round_trip_and_constant_dimension():
    bins = ActionBins(3, 256)
    acts = np.stack([np.linspace(-0.7, 0.9, 50), np.linspace(-1, 1, 50), np.full(50, 0.25)], 1)
    bins.fit(acts)
    centres = bins.values().T  # [256, A]
    k = bins.encode(centres)
    assert torch.equal(k[:, 0], torch.arange(256)) and torch.equal(k[:, 1], torch.arange(256))
    assert torch.allclose(bins.decode(k)[:, :2], centres[:, :2], atol=1e-6)
    # the constant dimension: every action in bin 0, decoded to the constant, nothing divides by zero
    assert torch.equal(k[:, 2], torch.zeros(256, dtype=torch.long))
    dec = bins.decode(bins.encode(torch.as_tensor(acts, dtype=torch.float32)))
    assert torch.isfinite(dec).all() and torch.allclose(dec[:, 2], torch.tensor(0.25))
    # argmax decoding of one-hot logits and expected-bin decoding of the same sharp logits agree
    logits = torch.full((4, 3, 256), -50.0)
    logits[torch.arange(4), :, torch.tensor([0, 17, 128, 255])] = 50.0
    assert torch.allclose(bins.expected(logits), bins.decode(logits.argmax(-1)), atol=1e-5)


def test_a_step_changes_the_token_learner():
    """The authors' TokenLearner is in no optimizer; here the trainer's optimizer steps it like the rest."""
    from baku.train.loop import make_optimizer

    spec, stats = spec_and_stats("pixels")
    cfg = tiny_cfg("rt1")
    model = make_model(cfg, spec, stats)
    before = {k: v.clone() for k, v in model.token_learner.state_dict().items()}
    opt = make_optimizer(model.parameters(), cfg)
    model.loss(random_batch(model))["loss"].backward()
    opt.step()
    assert all(not torch.equal(before[k], v) for k, v in model.token_learner.state_dict().items())


def test_loss_falls_and_checkpoint_holds_the_bins(run, data):
    from baku.data.store import EpisodeStore
    from baku.policy import Policy
    from baku.train.checkpoint import load_weights

    ls = losses(run)
    assert ls[40] < 0.75 * ls[5], ls  # cross-entropy of 16 bins starts near ln 16 = 2.8
    w = load_weights(run)
    assert "head.bins.lo" in w and "token_learner.net.0.weight" in w and "image_proj.weight" in w
    # bins fitted on the training actions (min/max-normalized: [-1, 1] exactly at the extremes)
    assert torch.allclose(w["head.bins.lo"], -torch.ones(2), atol=1e-5)
    assert torch.allclose(w["head.bins.hi"], torch.ones(2), atol=1e-5)
    pol = Policy.from_checkpoint(run)
    sd = pol.model.state_dict()
    assert all(torch.equal(sd[k].contiguous(), v) for k, v in w.items())  # the TokenLearner is restored too
    ep = EpisodeStore(data).episode(0)
    obs = {"images": {"front": ep.images["front"][:1]}, "proprio": ep.proprio[:1], "instruction": ep.instruction}
    a = pol.act(obs)
    assert a.shape == (1, 2) and np.isfinite(a).all()


def test_bf16_training(data, tmp_path):
    assert_bf16_run_trains("rt1", data, tmp_path)


def test_resume_is_exact(data, tmp_path):
    assert_resume_is_exact("rt1", data, tmp_path)


def test_served_and_driven_by_the_client(run, data):
    from baku_client import PolicyClient

    server, obs = serve_episode(run, data)
    with server as srv, PolicyClient(srv.url, timeout=30) as c:
        assert c.metadata["chunk"] == 1 and c.metadata["history"] == 2
        for o in obs:
            out = c.infer(o)
            a = out["action"]
            assert a.shape[-1] == 2 and np.isfinite(a).all()


def authors_rt1_count(cams: int, proprio: int, action: int, bins: int = 256) -> int:
    """The authors' RT-1 (agent/rt1.py) at LIBERO sizes, from their layer shapes (reference section 5.1)."""
    lin = lambda i, o, b=True: i * o + (o if b else 0)  # noqa: E731
    encoder = 1_372_736  # FiLM ResNet incl. the spatial softmax + Linear(512, 512) that RT-1 never uses
    token_learner = (2048 * 128 + 2048) + (8 * 256 + 8)  # grouped 1x1 convs 1024 -> 2048 -> 8, 8 groups
    image_proj = lin(128, 512)
    lang = lin(384, 512) + lin(512, 512)
    prop = lin(proprio, 512) + lin(512, 512)
    block = 2 * 1024 + lin(512, 1536) + lin(512, 512) + lin(512, 2048) + lin(2048, 512)
    gpt = lin(512, 512) + 205 * 512 + 8 * block + 1024 + lin(512, 512, False)  # block_size=205 as theirs
    head = 3 * lin(512, 512) + lin(512, action * bins)
    return encoder + token_learner + image_proj + lang + prop + 512 + gpt + head


def test_parameter_count_beside_the_authors(monkeypatch):
    import baku.models.rt1 as rt1
    from baku.models.baku import ModelSpec

    for name in ("orthogonal_linears", "init_encoder"):  # counts do not depend on the init; skip the slow QRs
        monkeypatch.setattr(rt1, name, lambda m: None)

    spec = ModelSpec(cameras=["agentview", "eye_in_hand"], action_dim=7, proprio_dim=9, image_size=128,
                     instructions=["x"])
    stats = {k: {"min": [-1.0] * d, "max": [1.0] * d, "mean": [0.0] * d, "std": [1.0] * d}
             for k, d in (("actions", 7), ("proprio", 9))}
    model = make_model(preset("rt1-libero"), spec, stats)
    ours, theirs = param_counts(model)["total"], authors_rt1_count(2, 9, 7)
    assert theirs == 29_990_216  # ~30.0M (reference section 5.1)
    # Ours: without the unused spatial softmax + projection (295,680) and with a position table of the
    # 1 + 6 x 18 = 109 tokens used instead of 205 rows.
    assert ours == theirs - 295_680 - (205 - 109) * 512


def test_bad_input_names_the_option(tmp_path):
    with pytest.raises(ConfigError, match="data.chunk=10"):
        apply_overrides(preset("metaworld"), ["model.arch=rt1"])
    with pytest.raises(ConfigError, match="model.prompt=goal"):
        apply_overrides(preset("rt1-metaworld"), ["model.prompt=goal"])
    with pytest.raises(ConfigError, match="model.head=gmm"):
        apply_overrides(preset("rt1-metaworld"), ["model.head=gmm"])
    with pytest.raises(ConfigError, match="model.arch"):
        apply_overrides(preset("metaworld"), ["model.arch=rt2"])


def test_info_prints_the_architecture_and_its_counts(run, capsys):
    from baku.cli import main as cli

    assert cli(["info", str(run)]) == 0
    out = capsys.readouterr().out
    assert "model.arch rt1" in out and "baseline RT-1" in out
    line = next(s for s in out.splitlines() if s.strip().startswith("parameters:"))
    assert "token_learner" in line and "head" in line and "total" in line


def test_fine_tuning_from_another_architecture_says_so(data, tmp_path):
    from baku.serve.random_checkpoint import random_checkpoint

    src = random_checkpoint(tmp_path / "baku", cameras=["front"], image_size=16, proprio_dim=2, action_dim=2)
    with pytest.raises(ConfigError, match="model.arch=baku in the source checkpoint .*, model.arch=rt1 here"):
        train_tiny("rt1", data, tmp_path, "ft", 2, [f"train.init_from={src}"])
