"""Shared by tests/test_rt1.py, tests/test_mtact.py and tests/test_compare.py: tiny baseline settings, data specs
without a dataset, and the trainer runs they check."""

from __future__ import annotations

import numpy as np
import torch

from baku.config import ARCH_OVERRIDES, apply_overrides, preset
from baku.models.baku import ModelSpec

# Tiny widths: the real ones only in the parameter-count tests (built, never trained).
TINY = {
    "rt1": ARCH_OVERRIDES["rt1"] + ["data.history=2", "model.hidden_dim=32", "model.repr_dim=32", "model.n_layer=1",
                                    "model.n_head=2", "model.rt1_bins=16", "model.rt1_tokens=2", "model.dropout=0"],
    "mtact": ARCH_OVERRIDES["mtact"] + ["data.chunk=4", "model.hidden_dim=32", "model.n_layer=1", "model.n_head=2",
                                        "model.mtact_ffn=64", "model.mtact_latent=4", "model.dropout=0",
                                        "train.lr=1e-3", "model.mtact_backbone_lr=1e-3"],
}
RUN = ["train.progress=false", "train.log_every=5", "train.batch_size=8", "data.val_fraction=0",
       "train.precision=fp32", "train.threads=1", "train.fused_kernels=false"]


def tiny_cfg(arch: str, extra: list[str] = ()):
    return apply_overrides(preset("tiny"), TINY[arch] + list(extra))


def spec_and_stats(mode: str, action_dim: int = 3, const_dim: bool = False, image_size: int = 16):
    """A data spec (pixels: 2 cameras of 16 px, MT-ACT takes >= 32; pixels+proprio; state) and its statistics."""
    cams = ["front", "wrist"] if mode != "state" else []
    spec = ModelSpec(cameras=cams, action_dim=action_dim, proprio_dim=4 if mode == "pixels+proprio" else 0,
                     state_dim=5 if mode == "state" else 0, image_size=image_size if cams else 0,
                     instructions=["push left", "push right"])
    lo = -np.ones(action_dim)
    hi = np.ones(action_dim)
    if const_dim:
        lo[-1] = hi[-1] = 0.3
    stats = {"actions": {"min": lo.tolist(), "max": hi.tolist(), "mean": [0.0] * action_dim,
                         "std": [1.0] * action_dim}}
    for key, dim in (("proprio", spec.proprio_dim), ("state", spec.state_dim)):
        if dim:
            stats[key] = {"min": [-1.0] * dim, "max": [1.0] * dim, "mean": [0.0] * dim, "std": [1.0] * dim}
    return spec, stats


def mode_overrides(mode: str) -> list[str]:
    return ["data.obs=state"] if mode == "state" else ["data.use_proprio=true"]


def random_batch(model, B: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    """A training batch for ``model``'s inputs: [B, T, ...] per step, actions [B, T, q, A]."""
    g = torch.Generator().manual_seed(seed)
    s, T, q = model.spec, model.history, model.chunk
    b = {"instruction": torch.tensor([i % 2 for i in range(B)]),
         "actions": torch.rand(B, T, q, s.action_dim, generator=g) * 2 - 1,
         "action_mask": torch.ones(B, T, q, dtype=torch.bool)}
    if model.cameras:
        b["images"] = torch.randint(0, 255, (B, T, len(model.cameras), s.image_size, s.image_size, 3),
                                    generator=g, dtype=torch.uint8)
    if model.use_proprio:
        b["proprio"] = torch.randn(B, T, s.proprio_dim, generator=g)
    if model.use_state:
        b["state"] = torch.randn(B, T, s.state_dim, generator=g)
    return b


def train_tiny(arch: str, data: str, out, name: str, steps: int, extra: list[str] = (), max_steps=None):
    from baku.train.loop import train

    cfg = tiny_cfg(arch, [f"data.path={data}", f"train.out_dir={out}", f"train.run_name={name}",
                          f"train.steps={steps}", *RUN, *extra])
    return train(cfg, max_steps=max_steps)


def losses(run) -> dict[int, float]:
    import json

    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    return {r["step"]: r["loss"] for r in rows if "loss" in r}


def assert_resume_is_exact(arch: str, data, tmp_path, steps: int = 6) -> None:
    """Stop a run half way, resume it from its checkpoint: the weights of the straight run, bit for bit."""
    from baku.config import from_dict
    from baku.train.checkpoint import read_meta
    from baku.train.loop import train

    straight = train_tiny(arch, data, tmp_path, "s", steps)
    paused = train_tiny(arch, data, tmp_path, "p", steps, max_steps=steps // 2)
    train(from_dict(read_meta(paused)["config"]), resume=paused)
    assert_same_weights(straight, paused)


def assert_bf16_run_trains(arch: str, data, tmp_path) -> None:
    """The trainer's bf16 autocast with the fused encoder kernels (the default on this CPU): finite losses, and
    the checkpoint acts."""
    import math

    from baku.policy import Policy

    run = train_tiny(arch, data, tmp_path, "bf16", 3, ["train.precision=bf16", "train.fused_kernels=true",
                                                       "train.log_every=1"])
    assert all(math.isfinite(v) for v in losses(run).values()) and len(losses(run)) == 3
    pol = Policy.from_checkpoint(run)
    _, obs = serve_episode(run, data)
    obs = {"images": {"front": obs[0]["images"]["front"][None]}, "proprio": obs[0]["proprio"][None],
           "instruction": obs[0]["instruction"]}
    assert np.isfinite(pol.act(obs)).all()


def serve_episode(run, data):
    """(ServerProcess serving ``run``, the first episode of ``data``): with-block and observations for a client."""
    from baku.data.store import EpisodeStore
    from baku.serve.process import ServerProcess

    ep = EpisodeStore(data).episode(0)
    obs = [{"images": {"front": ep.images["front"][t]}, "proprio": ep.proprio[t], "instruction": ep.instruction}
           for t in range(3)]
    return ServerProcess(run), obs


def libero_spec():
    """LIBERO's data spec (2 cameras of 128 px, proprio 9, action 7) and statistics, for parameter counts."""
    from baku.models.baku import ModelSpec

    spec = ModelSpec(cameras=["agentview", "eye_in_hand"], action_dim=7, proprio_dim=9, image_size=128,
                     instructions=["x"])
    stats = {k: {"min": [-1.0] * d, "max": [1.0] * d, "mean": [0.0] * d, "std": [1.0] * d}
             for k, d in (("actions", 7), ("proprio", 9))}
    return spec, stats


def assert_same_weights(a, b) -> None:
    from baku.train.checkpoint import load_weights

    wa, wb = load_weights(a), load_weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
