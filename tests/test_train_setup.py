"""Training set-up apart from the loop: ``configure_runtime`` returns its choices and leaves the caller's config
as it was given; the run's own config records the resolved precision."""

from __future__ import annotations

import json

import torch

from baku.config import apply_overrides, preset
from baku.train.setup import configure_runtime

from conftest import TINY


def test_configure_runtime_returns_its_choices_without_changing_the_config():
    cfg = apply_overrides(preset("tiny"), ["train.threads=1", "train.fused_kernels=false"])
    before = json.dumps(cfg.__dict__, default=str)
    choices = configure_runtime(cfg, torch.device("cpu"))
    assert choices.threads == 1 and torch.get_num_threads() == 1
    assert choices.precision.precision in ("bf16", "fp32") and choices.precision.fused_kernels == "off"
    assert json.dumps(cfg.__dict__, default=str) == before and cfg.train.precision == "auto"


def test_train_records_the_resolved_precision_in_its_run_not_in_the_callers_config(toy_dataset, tmp_path):
    from baku.train.loop import train

    cfg = apply_overrides(preset("tiny"), [f"data.path={toy_dataset}", f"train.out_dir={tmp_path}", "train.steps=2",
                                           "train.threads=1", "train.fused_kernels=false", *TINY])
    run = train(cfg)
    assert cfg.train.precision == "auto"
    assert json.loads((run / "config.json").read_text())["train"]["precision"] in ("bf16", "fp32")
