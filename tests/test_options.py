"""Every head x trunk x history x prompt builds, takes a training step, saves, loads and acts with ensembling.

Small sizes; the model is stepped directly (the trainer itself is covered in test_train.py).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from baku.config import apply_overrides, model_size_overrides, preset, to_dict
from baku.data import EpisodeStore
from baku.models.baku import BakuModel, param_counts
from baku.models.heads import HEADS
from baku.policy import Policy
from baku.train.build import build
from baku.train.checkpoint import save_checkpoint

SMALL = ["model.n_layer=1", "model.hidden_dim=32", "model.repr_dim=32", "model.head_hidden=32", "train.batch_size=4",
         "model.n_head=2"]
HEAD_OPTS = {"bet": ["model.bet_bins=4", "model.bet_kmeans_iters=3"],
             "vqbet": ["model.vqbet_vqvae_steps=2", "model.vqbet_vqvae_batch=64", "model.vqbet_latent=16",
                       "model.vqbet_vqvae_hidden=16"],
             "diffusion": ["model.diffusion_inference_steps=2"], "gmm": ["model.gmm_modes=2"]}
MATRIX = list(itertools.product(sorted(HEADS), ["gpt", "mlp"], [1, 3], ["text", "goal", "intermediate_goal"]))


def _opts(head):
    return HEAD_OPTS.get(head, [])


@pytest.mark.parametrize("head,trunk,history,prompt", MATRIX)
def test_option_matrix(toy_dataset, tmp_path, head, trunk, history, prompt):
    cfg = apply_overrides(preset("tiny"), [f"data.path={toy_dataset}", f"model.head={head}", f"model.trunk={trunk}",
                                           f"data.history={history}", f"model.prompt={prompt}", *SMALL, *_opts(head)])
    built = build(cfg)
    model = built.model
    # [lang] + one goal token per camera for goal prompts (the reference's order), FiLM'd by the instruction
    assert model.n_prompt == 1 + (prompt != "text") and model.use_lang
    if model.head.needs_fit():
        from baku.train.loop import _fit_chunks

        chunks, masks = _fit_chunks(built, model, max_windows=256)
        model.head.fit(chunks, masks, log=lambda *a, **k: None)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    b = {k: torch.from_numpy(v) for k, v in built.train_sampler.batch(0, 4).as_dict().items()}
    if prompt != "text":
        assert b["goal_images"].shape == (4, 1, 32, 32, 3) and b["goal_images"].dtype == torch.uint8
    loss = model.loss(b)["loss"]
    assert torch.isfinite(loss)
    loss.backward()
    opt.step()
    ck = save_checkpoint(tmp_path, 1, model.state_dict(), built.meta, opt)
    pol = Policy.from_checkpoint(ck)
    store = EpisodeStore(toy_dataset)
    ep = store.episode(0)
    pol.reset(num_envs=2)
    if prompt != "text":
        from baku.goals import GoalProvider

        gp = GoalProvider.from_policy(pol)
        for i in range(2):
            gp.reset(i, store.episodes[0]["task"])
    for t in range(4):
        obs = {"images": {"front": np.repeat(ep.images["front"][t:t + 1], 2, 0)},
               "proprio": np.repeat(ep.proprio[t:t + 1], 2, 0), "instruction": ep.instruction}
        if prompt != "text":
            obs["goal_images"] = {"front": np.stack([gp.goal(i, t)[0] for i in range(2)])}
        a = pol.act(obs)
        assert a.shape == (2, 2) and np.isfinite(a).all()
    if prompt == "goal":
        with pytest.raises(ValueError, match="goal_images"):
            pol.act({k: v for k, v in obs.items() if k != "goal_images"})


def test_goal_windows(toy_dataset):
    """goal = last frame of another demo of the same task; intermediate = frame t+k of the same demo."""
    store = EpisodeStore(toy_dataset)
    for prompt in ("goal", "intermediate_goal"):
        cfg = apply_overrides(preset("tiny"), [f"data.path={toy_dataset}", f"model.prompt={prompt}", "data.goal_k=5",
                                               "data.goal_jitter=0"])
        s = build(cfg, embed_text=False).train_sampler
        eps, anchors = s.draw(3, 16)
        goal_eps = s.draw_goal_episodes(eps, np.random.default_rng(0))
        g = s.goal_frames(eps, anchors, goal_eps)
        for b, (e, t) in enumerate(zip(eps, anchors)):
            if prompt == "goal":
                src = goal_eps[b]
                assert src != e and store.episodes[src]["task"] == store.episodes[e]["task"]
                want = store.read(src, "images.front")[-1]
            else:
                want = store.read(e, "images.front")[min(t + 5, store.episodes[e]["length"] - 1)]
            np.testing.assert_array_equal(g[b, 0], want)


def test_intermediate_goal_jitter_as_the_reference(toy_dataset):
    """Training goals are frame t + k + d, d uniform in [-J, J) (the reference's randint(-30, 30)), clipped to
    the episode; the same step always gets the same goals; J = 30 by default, 9 for xArm."""
    assert preset("metaworld").data.goal_jitter == 30 == preset("libero").data.goal_jitter
    assert preset("xarm").data.goal_jitter == 9
    store = EpisodeStore(toy_dataset)
    opts = [f"data.path={toy_dataset}", "model.prompt=intermediate_goal", "data.goal_k=5"]
    s = build(apply_overrides(preset("tiny"), [*opts, "data.goal_jitter=3"]), embed_text=False).train_sampler
    fixed = build(apply_overrides(preset("tiny"), [*opts, "data.goal_jitter=0"]), embed_text=False).train_sampler
    assert sorted(set(s.draw_goal_jitter(1000, np.random.default_rng(0)).tolist())) == [-3, -2, -1, 0, 1, 2]
    differ = 0
    for step in range(4):
        eps, anchors = s.draw(step, 16)
        got, exact = s.batch(step, 16).goal_images, fixed.batch(step, 16).goal_images
        np.testing.assert_array_equal(got, s.batch(step, 16).goal_images)  # a pure function of the step
        for b, (e, t) in enumerate(zip(eps, anchors)):
            frames = store.read(e, "images.front")
            rows = range(min(t + 2, len(frames) - 1), min(t + 7, len(frames) - 1) + 1)  # k - 3 ... k + 2
            assert any(np.array_equal(got[b, 0], frames[r]) for r in rows)
            np.testing.assert_array_equal(exact[b, 0], frames[min(t + 5, len(frames) - 1)])
            differ += not np.array_equal(got[b, 0], exact[b, 0])
    assert differ > 8  # the jitter is applied in training batches


@pytest.mark.parametrize("opts", [["model.tokens=concat"], ["model.film=false"], ["model.separate_encoders=true"]])
def test_observation_options_train(toy_dataset, opts):
    cfg = apply_overrides(preset("tiny"), [f"data.path={toy_dataset}", *SMALL, *opts])
    built = build(cfg, embed_text=False)
    b = {k: torch.from_numpy(v) for k, v in built.train_sampler.batch(0, 4).as_dict().items()}
    out = built.model.loss(b)
    out["loss"].backward()
    if "model.tokens=concat" in opts:
        assert built.model.tokens_per_step == 2  # [obs, ACT]


@pytest.mark.parametrize("history_loss", ["last", "all"])
def test_history_loss_last_ignores_the_earlier_steps_targets(toy_dataset, history_loss):
    """With history 3, ``last`` trains only the last action token: moving the earlier steps' targets leaves
    the loss (and every gradient) unchanged, while ``all`` changes; the last step's targets always count."""
    cfg = apply_overrides(preset("tiny"), [f"data.path={toy_dataset}", *SMALL, "data.history=3",
                                           f"model.history_loss={history_loss}"])
    built = build(cfg, embed_text=False)
    model = built.model.eval()  # deterministic: the same batch gives the same loss
    b = {k: torch.from_numpy(v) for k, v in built.train_sampler.batch(0, 16).as_dict().items()}
    assert b["action_mask"][:, :-1].any()  # some earlier steps are real, so `all` has targets there

    def loss_and_grad(actions):
        model.zero_grad()
        out = model.loss(dict(b, actions=actions))["loss"]
        out.backward()
        return out.detach(), model.action_token.grad.clone()

    base, g0 = loss_and_grad(b["actions"])
    earlier, last = b["actions"].clone(), b["actions"].clone()
    earlier[:, :-1] += 0.5
    last[:, -1] += 0.5
    l_earlier, g_earlier = loss_and_grad(earlier)
    l_last, _ = loss_and_grad(last)
    assert not torch.allclose(l_last, base)
    if history_loss == "last":
        assert torch.equal(l_earlier, base) and torch.equal(g_earlier, g0)
    else:
        assert not torch.allclose(l_earlier, base) and not torch.allclose(g_earlier, g0)


def test_goal_prompt_without_language_uses_goal_images_alone(toy_dataset):
    """model.language=false (the reference's use_language=false): no text token, no FiLM, goal views only."""
    cfg = apply_overrides(preset("tiny"), [f"data.path={toy_dataset}", *SMALL, "model.prompt=intermediate_goal",
                                           "model.language=false"])
    model = build(cfg, embed_text=False).model
    assert model.n_prompt == 1 and model.lang_proj is None and model.encoders[0].film is None


def test_model_size_presets_build_the_paper_rows():
    """Widths 128/256/512/1024 (trunk and head) for the paper's 4.4M/10M/31M/114M rows, LIBERO config."""
    from baku.models.baku import ModelSpec

    stats = {"actions": {k: [0.0] * 7 for k in ("min", "mean", "max", "std")},
             "proprio": {k: [0.0] * 9 for k in ("min", "mean", "max", "std")}}
    got = {}
    for name in ("4.4M", "10M", "31M"):
        cfg = apply_overrides(preset("libero"), ["model.block_size=65", *model_size_overrides(name)])
        m = BakuModel(cfg, ModelSpec(cameras=["a", "b"], action_dim=7, proprio_dim=9), stats)
        got[name] = param_counts(m)["total"]
    assert got["10M"] == 8_782_470
    assert 3.5e6 < got["4.4M"] < 4.2e6 and 27e6 < got["31M"] < 30e6
    assert to_dict(cfg)["model"]["hidden_dim"] == 512
