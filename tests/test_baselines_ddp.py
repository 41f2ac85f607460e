"""DDP on CPU with 2 gloo ranks for the baselines: RT-1's and MT-ACT's losses (cross-entropy per bin, L1 + KL),
on shards with uneven padding, give the gradient one process takes on the whole batch."""

from __future__ import annotations

import os
import socket
import traceback
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from baselines_common import random_batch, spec_and_stats, tiny_cfg
from baku.models.arch import make_model

pytestmark = pytest.mark.skipif(not dist.is_available(), reason="torch.distributed unavailable")

WORLD, B = 2, 8
ARCHS = ("rt1", "mtact")


def _fixed_eps(self, mu: torch.Tensor) -> torch.Tensor:
    """The latent's noise as a function of mu only: a sample gets the same draw on any rank."""
    return torch.sin(7.0 * mu.detach() + 1.0)


def _model(arch: str):
    spec, stats = spec_and_stats("pixels+proprio", image_size=32 if arch == "mtact" else 16)
    torch.manual_seed(0)
    return make_model(tiny_cfg(arch, ["data.use_proprio=true"]), spec, stats).train()


def _batch(model) -> dict[str, torch.Tensor]:
    b = random_batch(model, B=B, seed=3)
    b["action_mask"][: B // 2, :, model.chunk // 2:] = False  # the first shard is mostly padding
    if model.history > 1:
        b["action_mask"][: B // 2, 0] = False
    return b


def _grads(model, net, batch) -> dict[str, torch.Tensor]:
    model.zero_grad(set_to_none=True)
    net(batch)["loss"].backward()
    return {k: p.grad.detach().clone() for k, p in model.named_parameters() if p.grad is not None}


def _worker(rank: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(WORLD),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    from baku.models.mtact import MTACTModel

    MTACTModel.draw_eps = _fixed_eps
    dist.init_process_group("gloo", rank=rank, world_size=WORLD)
    try:
        for arch in ARCHS:
            model = _model(arch)
            batch = _batch(model)
            shard = {k: v[rank * B // WORLD:(rank + 1) * B // WORLD] for k, v in batch.items()}
            net = torch.nn.parallel.DistributedDataParallel(model)
            grads = _grads(model, net, shard)
            _grads(model, net, shard)  # a second iteration: DDP raises here if a parameter was unused
            if rank == 0:
                torch.save(grads, Path(out) / f"grads-{arch}.pt")
    except BaseException:
        (Path(out) / f"error-{rank}.txt").write_text(traceback.format_exc())
        raise
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def ddp_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp-baselines")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    try:  # mp.spawn joins and re-raises a worker's failure; each worker also writes its traceback
        mp.spawn(_worker, args=(port, str(out)), nprocs=WORLD, join=True)
    except (mp.ProcessRaisedException, mp.ProcessExitedException):
        raise AssertionError("DDP worker failed:\n" + "\n".join(p.read_text() for p in sorted(out.glob("error-*"))))
    return out


@pytest.mark.parametrize("arch", ARCHS)
def test_two_ranks_take_the_gradient_of_one_process(ddp_run, arch, monkeypatch):
    from baku.models.mtact import MTACTModel

    monkeypatch.setattr(MTACTModel, "draw_eps", _fixed_eps)
    model = _model(arch)
    one = _grads(model, model, _batch(model))
    ddp = torch.load(ddp_run / f"grads-{arch}.pt")
    assert set(one) == set(ddp) == {k for k, p in model.named_parameters()}  # every parameter took part
    total = sum(float(g.norm()) ** 2 for g in one.values()) ** 0.5
    for k in one:
        err = float((ddp[k] - one[k]).norm())
        assert err <= 1e-4 * float(one[k].norm()) + 1e-7 * total, (k, err, float(one[k].norm()), total)
