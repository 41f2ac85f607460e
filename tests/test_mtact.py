"""MT-ACT baseline (model.arch=mtact): shapes, the CVAE's KL, padding, task conditioning in state mode (the
authors ignore the task there), the two learning rates, a falling loss, checkpoint round trip and exact
resume, temporal ensembling, served by baku serve, parameter count beside the authors', bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from baselines_common import (assert_bf16_run_trains, assert_resume_is_exact, libero_spec, losses, mode_overrides,
                              random_batch, serve_episode, spec_and_stats, tiny_cfg, train_tiny)
from baku.config import ConfigError, apply_overrides, preset
from baku.models.arch import make_model, param_counts
from baku.models.detr_vae import kl_divergence

MODES = ["pixels", "pixels+proprio", "state"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from baku.data.synthetic import make_toy_dataset

    return make_toy_dataset(tmp_path_factory.mktemp("mtactdata") / "toy", episodes_per_task=6, image_size=32)


@pytest.fixture(scope="module")
def run(data, tmp_path_factory):
    return train_tiny("mtact", data, tmp_path_factory.mktemp("mtactruns"), "mtact", 40)


@pytest.mark.parametrize("mode", MODES)
def test_shapes(mode):
    spec, stats = spec_and_stats(mode, image_size=32)
    model = make_model(tiny_cfg("mtact", mode_overrides(mode)), spec, stats)
    b = random_batch(model)
    n_extra = 1 + int(mode != "pixels") + 1  # [z] [proprio | state] [task]
    assert model.detr.extra_pos.shape[1] == n_extra
    out = model.loss(b)
    assert out["loss"].ndim == 0 and float(out["l1"]) > 0 and float(out["kl"]) >= 0
    assert model.predict(b).shape == (3, 4, 3)  # a chunk of q = 4 actions
    if mode != "state":
        tokens, pos = model.image_tokens(b["images"][:, -1])
        assert tokens.shape == (3, 2 * 1 * 1, 32) and pos.shape == (1, 2, 32)  # 32 px -> 1x1 per view, 2 views


def test_kl_is_zero_when_the_posterior_is_the_prior():
    mu, logvar = torch.zeros(4, 8), torch.zeros(4, 8)
    assert torch.equal(kl_divergence(mu, logvar), torch.zeros(4))
    assert (kl_divergence(mu + 0.5, logvar) > 0).all() and (kl_divergence(mu, logvar - 1) > 0).all()
    assert torch.allclose(kl_divergence(torch.full((1, 2), 1.0), torch.zeros(1, 2)), torch.tensor([1.0]))


def test_padded_chunk_steps_do_not_count():
    spec, stats = spec_and_stats("pixels+proprio", image_size=32)
    model = make_model(tiny_cfg("mtact", ["model.mtact_kl_weight=0"]), spec, stats).eval()
    b = random_batch(model)
    b["action_mask"][:, :, 2:] = False
    torch.manual_seed(0)
    base = model.loss(b)["l1"]
    b["actions"][:, :, 2:] = 5.0  # past the episode end: neither the L1 nor the CVAE encoder sees them
    torch.manual_seed(0)
    assert torch.allclose(model.loss(b)["l1"], base)
    b["actions"][:, :, 1] = 5.0  # a real step does count
    torch.manual_seed(0)
    assert not torch.allclose(model.loss(b)["l1"], base)


def test_state_mode_is_task_conditioned():
    """The authors' features mode drops the task embedding; here two instructions give two action chunks."""
    spec, stats = spec_and_stats("state", image_size=32)
    model = make_model(tiny_cfg("mtact", ["data.obs=state"]), spec, stats).eval()
    model.instr_emb.copy_(torch.randn(2, model.instr_emb.shape[1]))
    b = random_batch(model, B=2)
    b["state"] = b["state"][:1].expand(2, -1, -1)  # the same observation under both instructions
    out = model.predict(b)
    assert not torch.allclose(out[0], out[1])


def test_two_learning_rates_as_the_authors():
    from baku.train.loop import make_optimizer

    spec, stats = spec_and_stats("pixels", image_size=32)
    cfg = apply_overrides(preset("mtact-libero"), ["model.hidden_dim=32", "model.n_layer=1", "model.n_head=2",
                                                    "model.mtact_ffn=64"])
    model = make_model(cfg, spec, stats)
    opt = make_optimizer(model.param_groups(), cfg)
    lrs = sorted(g["lr"] for g in opt.param_groups)
    assert lrs == [1e-5, 1e-4]
    back = next(g for g in opt.param_groups if g["lr"] == 1e-4)
    assert sum(p.numel() for p in back["params"]) == sum(p.numel() for p in model.backbone.parameters())
    assert sum(len(g["params"]) for g in opt.param_groups) == len(list(model.parameters()))


def test_images_are_scaled_once():
    """Training and inference see the same pixels: the loss's encoder input is the image / 255, ImageNet-
    normalized (the authors divide training images by 255 twice)."""
    spec, stats = spec_and_stats("pixels", image_size=32)
    model = make_model(tiny_cfg("mtact"), spec, stats).eval()
    seen = []
    model.backbone.register_forward_pre_hook(lambda mod, args: seen.append(args[0].detach().clone()))
    b = random_batch(model, B=1)
    model.loss(b)
    model.predict(b)
    img = b["images"][0, -1, 0].permute(2, 0, 1).float() / 255
    want = (img - torch.tensor([0.485, 0.456, 0.406])[:, None, None]) / torch.tensor([0.229, 0.224, 0.225])[:, None, None]
    assert torch.allclose(seen[0][0], want, atol=1e-5) and torch.allclose(seen[1][0], want, atol=1e-5)


def test_loss_falls_and_policy_ensembles(run, data):
    from baku.data.store import EpisodeStore
    from baku.policy import Policy

    ls = losses(run)
    assert ls[40] < 0.6 * ls[5], ls
    pol = Policy.from_checkpoint(run)
    assert pol.chunk == 4 and pol.mode == "exp"
    ep = EpisodeStore(data).episode(0)
    acts = []
    for t in range(3):
        obs = {"images": {"front": ep.images["front"][t:t + 1]}, "proprio": ep.proprio[t:t + 1],
               "instruction": ep.instruction}
        acts.append(pol.act(obs))
        chunk = pol.last_chunk[0]
    # step 2 averages the chunks of steps 0, 1, 2: not the newest chunk's first action alone
    assert acts[-1].shape == (1, 2) and not np.allclose(acts[-1][0], chunk[0])


def test_bf16_training(data, tmp_path):
    assert_bf16_run_trains("mtact", data, tmp_path)


def test_resume_is_exact(data, tmp_path):
    assert_resume_is_exact("mtact", data, tmp_path)


def test_served_and_driven_by_the_client(run, data):
    from baku_client import PolicyClient

    server, obs = serve_episode(run, data)
    with server as srv, PolicyClient(srv.url, timeout=30) as c:
        assert c.metadata["chunk"] == 4
        out = c.infer(obs[0], return_chunk=True)
        assert out["action"].shape == (2,) and np.asarray(out["chunk"]).shape == (4, 2)


def authors_mtact_count(cams_proprio: int, action: int, chunk: int) -> dict[str, int]:
    """The authors' MT-ACT (agent/mtact.py + act/detr) at LIBERO sizes, from their layer shapes."""
    lin = lambda i, o: i * o + o  # noqa: E731
    resnet18_convs = 11_166_912  # torchvision ResNet-18 without fc; FrozenBatchNorm holds buffers, no parameters
    enc_layer = lin(512, 1536) + lin(512, 512) + lin(512, 3200) + lin(3200, 512) + 2 * 1024
    dec_layer = 2 * (lin(512, 1536) + lin(512, 512)) + lin(512, 3200) + lin(3200, 512) + 3 * 1024
    P, A, D = cams_proprio, action, 512
    detr = (4 * enc_layer + dec_layer + 1024  # transformer (+ decoder norm)
            + 4 * enc_layer  # CVAE encoder
            + lin(D, A) + lin(D, 1) + chunk * D  # action head, is_pad head, query embedding
            + 512 * 512 + 512 + lin(P, D)  # input_proj (1x1 conv), input_proj_robot_state
            + D + lin(A, D) + lin(P, D) + lin(D, 64) + lin(32, D) + 3 * D)  # CVAE extras, additional_pos_embed
    lang = lin(384, 512) + lin(512, 512)
    return {"backbone": resnet18_convs, "total": resnet18_convs + detr + lang}


def test_parameter_count_beside_the_authors():
    spec, stats = libero_spec()
    model = make_model(preset("mtact-libero"), spec, stats)
    theirs = authors_mtact_count(9, 7, 10)
    assert 50e6 < theirs["total"] < 53e6  # "about 50M" (reference section 5.2)
    ours = param_counts(model)
    # Ours: GroupNorm's affine parameters in the backbone (9,600; frozen BatchNorm has none) and no is_pad head
    # (513; ACT never trains it).
    assert ours["backbone"] == theirs["backbone"] + 9_600
    assert ours["total"] == theirs["total"] + 9_600 - 513


def test_bad_input_names_the_option():
    spec, stats = spec_and_stats("pixels", image_size=16)
    with pytest.raises(ValueError, match="model.image_size=16: MT-ACT's ResNet-18 downsamples by 32"):
        make_model(tiny_cfg("mtact"), spec, stats)
    with pytest.raises(ConfigError, match="data.history=3"):
        apply_overrides(preset("mtact-metaworld"), ["data.history=3"])
    with pytest.raises(ConfigError, match="model.prompt=intermediate_goal"):
        apply_overrides(preset("mtact-libero"), ["model.prompt=intermediate_goal"])


def test_a_checkpoint_of_another_architecture_says_so(run, tmp_path):
    from baku.config import from_dict
    from baku.errors import CheckpointError
    from baku.train.checkpoint import read_meta
    from baku.train.loop import train

    cfg = from_dict(read_meta(run)["config"])
    cfg = apply_overrides(cfg, ["model.arch=baku", "data.chunk=4"])
    with pytest.raises(CheckpointError, match="model.arch=mtact .MT-ACT. model; it cannot be loaded as model.arch=baku"):
        train(cfg, resume=run)
