"""DDP on CPU with 2 gloo ranks: every trunk and every head's loss, against one process on the same batch.

One spawn of 2 processes runs every case in sequence (start-up is most of the cost):

1. For each trunk (gpt, mlp) x head (mlp: MSE, gmm: NLL, bet: focal + offset MSE, vqbet: focal + offset
   L1, diffusion: noise MSE), two forward/backward passes through ``DistributedDataParallel`` (the second
   one fails if any registered parameter took no part in the first) on a shard of a fixed global batch
   whose padding is uneven between the shards. Rank 0 saves the averaged gradients; the test compares
   them with one process's gradients on the whole batch to 1e-4 (fp32). A loss normalized per rank
   (by its own count of real entries) or missing the world-size factor differs by far more.
2. The real trainer (``baku.train.loop.train``, its DDP wrapper and sharded batches) for each trunk, a
   few steps, against the same run in one process.
3. A global batch that does not divide by the world size is refused at start-up on every rank.
"""

from __future__ import annotations

import json
import os
import socket
import time
import traceback
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from baku.config import ConfigError, apply_overrides, preset
from baku.models.baku import BakuModel, ModelSpec
from baku.models.heads.diffusion import DiffusionHead
from baku.train.checkpoint import load_weights

pytestmark = pytest.mark.skipif(not dist.is_available(), reason="torch.distributed unavailable")

WORLD, B, A, P = 2, 8, 3, 2
HEADS = ("mlp", "gmm", "bet", "vqbet", "diffusion")
GRAD_CASES = [(t, h) for t in ("gpt", "mlp") for h in HEADS]
TRAIN_CASES = {"gpt": ["model.trunk=gpt", "model.head=mlp"], "mlp": ["model.trunk=mlp", "model.head=gmm"]}


def _fixed_noise(self, x0: torch.Tensor):
    """Noise and time steps as a function of the chunk's values only, so that a sample gets the same
    draw whichever rank (or the single process) it lands on."""
    k = torch.arange(x0.shape[1], dtype=x0.dtype)
    noise = torch.sin(7.0 * x0 + 3.0 * k + 1.0)
    t = ((x0.abs().sum(1) * 1000).long() % self.schedule.train_steps)
    return noise, t


def _grad_model(trunk: str, head: str) -> BakuModel:
    cfg = apply_overrides(preset("tiny"), [f"model.trunk={trunk}", f"model.head={head}", "data.history=2",
                                           "model.diffusion_dropout=0.0", "model.vqbet_vqvae_hidden=16",
                                           "model.vqbet_latent=16", "model.bet_bins=8"])
    stats = {k: {s: [0.0] * n for s in ("min", "mean")} | {s: [1.0] * n for s in ("max", "std")}
             for k, n in (("actions", A), ("proprio", P))}
    torch.manual_seed(0)
    m = BakuModel(cfg, ModelSpec(cameras=["front"], action_dim=A, proprio_dim=P, image_size=32,
                                 instructions=["left", "right"]), stats)
    with torch.no_grad():  # fitted state (k-means centers, VQ codebooks) as a fit would leave it: not all 0
        for name, buf in m.head.named_buffers():
            if name in ("centers", "vq.codebooks"):
                buf.normal_(0, 0.5, generator=torch.Generator().manual_seed(1))
    return m


def _global_batch(history: int, chunk: int) -> dict[str, torch.Tensor]:
    """B windows; the first shard's are mostly padding, the second's are whole (uneven real counts)."""
    g = torch.Generator().manual_seed(2)
    mask = torch.ones(B, history, chunk, dtype=torch.bool)
    mask[: B // 2, 0] = False  # a padded history step: whole rows without a real chunk step (focal weights)
    mask[: B // 2, 1, chunk // 2:] = False  # past the episode end
    mask[0, 1, 1:] = False
    return {"images": torch.randint(0, 255, (B, history, 1, 32, 32, 3), dtype=torch.uint8, generator=g),
            "proprio": torch.randn(B, history, P, generator=g), "instruction": torch.arange(B) % 2,
            "actions": torch.rand(B, history, chunk, A, generator=g) * 2 - 1, "action_mask": mask}


def _grads(model: torch.nn.Module, net, batch) -> dict[str, torch.Tensor]:
    model.zero_grad(set_to_none=True)
    net(batch)["loss"].backward()
    return {k: p.grad.detach().clone() for k, p in model.named_parameters() if p.grad is not None}


def _train_cfg(data, out, name, opts):
    return apply_overrides(preset("tiny"), [f"data.path={data}", f"train.out_dir={out}", f"train.run_name={name}",
                                            "train.steps=4", "train.batch_size=16", "model.dropout=0.0",
                                            "train.precision=fp32", "train.progress=false", "train.threads=1",
                                            "train.save_every=1000", "train.log_every=10", *opts])


def _worker(rank: int, port: int, out: str, data: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(WORLD),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    DiffusionHead.draw_noise = _fixed_noise
    dist.init_process_group("gloo", rank=rank, world_size=WORLD)
    out_dir = Path(out)
    try:
        for trunk, head in GRAD_CASES:
            model = _grad_model(trunk, head).train()
            batch = _global_batch(model.history, model.chunk)
            shard = {k: v[rank * B // WORLD:(rank + 1) * B // WORLD] for k, v in batch.items()}
            net = torch.nn.parallel.DistributedDataParallel(model)
            grads = _grads(model, net, shard)
            _grads(model, net, shard)  # a second iteration: DDP raises here if a parameter was unused
            if rank == 0:
                torch.save(grads, out_dir / f"grads-{trunk}-{head}.pt")
        from baku.train.loop import train

        for trunk, opts in TRAIN_CASES.items():
            train(_train_cfg(data, out_dir, f"ddp-{trunk}", opts))
        try:
            train(_train_cfg(data, out_dir, "odd", ["train.batch_size=15"]))
            refused = ""
        except ConfigError as e:
            refused = str(e)
        (out_dir / f"refused-{rank}.txt").write_text(refused)
    except BaseException:
        (out_dir / f"error-{rank}.txt").write_text(traceback.format_exc())
        raise
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ddp_run(toy_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp")
    ctx = mp.start_processes(_worker, args=(_free_port(), str(out), str(toy_dataset)), nprocs=WORLD, join=False,
                             start_method="spawn")
    deadline = time.monotonic() + 600
    try:
        while not ctx.join(timeout=5):
            if time.monotonic() > deadline:
                raise TimeoutError("the 2-rank DDP run did not finish in 600 s")
    except (mp.ProcessRaisedException, mp.ProcessExitedException):
        errors = "\n".join(p.read_text() for p in sorted(out.glob("error-*.txt")))
        raise AssertionError(f"DDP worker failed:\n{errors}") from None
    finally:
        for p in ctx.processes:
            if p.is_alive():
                p.terminate()
    return out


@pytest.mark.parametrize("trunk,head", GRAD_CASES)
def test_two_ranks_take_the_gradient_of_one_process(ddp_run, trunk, head, monkeypatch):
    monkeypatch.setattr(DiffusionHead, "draw_noise", _fixed_noise)
    model = _grad_model(trunk, head).train()
    one = _grads(model, model, _global_batch(model.history, model.chunk))
    ddp = torch.load(ddp_run / f"grads-{trunk}-{head}.pt")
    trainable = {k for k, p in model.named_parameters() if p.requires_grad}
    assert set(one) == set(ddp) == trainable  # every parameter took part, in both
    total = sum(float(g.norm()) ** 2 for g in one.values()) ** 0.5
    for k in one:  # relative 1e-4 per tensor; the floor is for gradients that are 0 but for rounding
        err = float((ddp[k] - one[k]).norm())
        assert err <= 1e-4 * float(one[k].norm()) + 1e-7 * total, (k, err, float(one[k].norm()), total)


@pytest.mark.parametrize("trunk", list(TRAIN_CASES))
def test_trainer_under_ddp_matches_one_process(ddp_run, toy_dataset, trunk):
    """The trainer's own DDP path (sharded batches, DDP wrapper, global loss normalization), 4 AdamW steps."""
    from baku.train.build import build
    from baku.train.loop import train

    opts = TRAIN_CASES[trunk]
    one = load_weights(train(_train_cfg(toy_dataset, ddp_run, f"one-{trunk}", opts)))
    two = load_weights(ddp_run / f"ddp-{trunk}")
    torch.manual_seed(0)  # the trainer's initialization
    init = build(_train_cfg(toy_dataset, ddp_run, "init", opts), embed_text=False).model.state_dict()
    num = den = 0.0
    for k in one:
        if one[k].dtype.is_floating_point and "instr_emb" not in k and "normalizer" not in k:
            d_two, d_one = two[k] - init[k], one[k] - init[k]
            num += float(((d_two - d_one) ** 2).sum())
            den += float((d_one ** 2).sum())
    # Same samples, same normalization: only the order of float sums differs (AdamW's first steps
    # amplify it for gradients near zero).
    assert den > 0 and (num / den) ** 0.5 < 1e-3, (num / den) ** 0.5


def test_batch_that_does_not_divide_by_the_world_is_refused(ddp_run):
    for rank in range(WORLD):
        msg = (ddp_run / f"refused-{rank}.txt").read_text()
        assert "train.batch_size=15" in msg and "world size 2" in msg, msg
