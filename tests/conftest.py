"""Shared fixtures: a toy dataset and a tiny trained checkpoint, built once per test session."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
# policies load on PyTorch unless a test asks for a runtime: the default (auto) exports every new checkpoint
os.environ.setdefault("BAKU_RUNTIME", "torch")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

TINY = ["train.progress=false", "train.log_every=10"]


@pytest.fixture(scope="session")
def toy_dataset(tmp_path_factory):
    from baku.data.synthetic import make_toy_dataset

    return make_toy_dataset(tmp_path_factory.mktemp("data") / "toy", episodes_per_task=12, image_size=32)


@pytest.fixture(scope="session")
def tiny_run(toy_dataset, tmp_path_factory):
    """A run directory trained for a few hundred steps on the toy dataset (follows instructions)."""
    from baku.config import apply_overrides, preset
    from baku.train.loop import train

    out = tmp_path_factory.mktemp("runs")
    cfg = apply_overrides(preset("tiny"), [f"data.path={toy_dataset}", f"train.out_dir={out}",
                                           "train.run_name=tiny", "train.steps=250", *TINY])
    return train(cfg)


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_run):
    from baku.train.checkpoint import resolve

    return resolve(tiny_run)


@pytest.fixture
def import_benchmark():
    """Import a script of benchmarks/ as a module, leaving sys.path exactly as it was: several scripts put their
    own folder first, and a leftover ``benchmarks/`` entry makes ``benchmarks/libero.py`` shadow the LIBERO
    package in every process spawned later (evaluation workers inherit sys.path)."""
    import importlib
    import sys
    from pathlib import Path

    def load(name: str):
        saved = sys.path[:]
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
        try:
            return importlib.import_module(name)
        finally:
            sys.path[:] = saved

    return load
