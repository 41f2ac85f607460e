"""The benchmark's re-creation of the authors' training step builds the reference's network.

``benchmarks/train_throughput.py`` compares baku's training speed with ``benchmarks/authors_step.py``;
that ratio means something only if the re-created step trains the same network as the authors' code:
the reference's parameter counts (8,506,984 Meta-World, 8,782,470 LIBERO), one AdamW per module, and
an update that moves every module's weights.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "authors_step.py"


@pytest.fixture(scope="module")
def authors_step():
    spec = importlib.util.spec_from_file_location("authors_step", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


CASES = {  # config: (pixel keys, image size, action dim, proprio dim, optimizers)
    "metaworld": (["pixels"], 84, 4, 0, 3),
    "libero": (["pixels", "pixels_egocentric"], 128, 7, 9, 4),
}


@pytest.mark.parametrize("config", sorted(CASES))
def test_parameter_count_and_optimizers_are_the_references(authors_step, config):
    cams, size, action, proprio, n_opt = CASES[config]
    torch.manual_seed(0)
    agent = authors_step.AuthorsAgent(cams, size, action, proprio)
    assert authors_step.check_params(agent, config) == authors_step.REFERENCE_PARAMS[config]
    assert len(agent.opts) == n_opt  # encoder, language projector, (proprio projector), actor


def test_one_update_moves_every_module(authors_step):
    cams, size, action, proprio, _ = CASES["metaworld"]
    torch.manual_seed(0)
    agent = authors_step.AuthorsAgent(cams, 32, action, proprio)  # small images: the encoder is size-agnostic
    g = torch.Generator().manual_seed(1)
    batch = {"pixels": torch.randint(0, 256, (2, 1, 3, 32, 32), generator=g).float(),
             "task_emb": torch.randn(2, 384, generator=g),
             "actions": torch.rand(2, 1, 10, action, generator=g, dtype=torch.float64) * 2 - 1}
    before = {name: [p.detach().clone() for p in m.parameters()] for name, m in agent.modules.items()}
    agent.update(batch)
    for name, m in agent.modules.items():
        moved = any(not torch.equal(a, p) for a, p in zip(before[name], m.parameters()))
        assert moved, f"{name}'s weights did not change after one update"
