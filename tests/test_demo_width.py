"""The demo's image encoder and trunk: the paper's where training runs in bf16, narrower / the MLP trunk in fp32."""

from __future__ import annotations

import json

import pytest

from baku.demo import FP32_ENCODER_WIDTH, FP32_TRUNK, DemoConfig, train_config

BF16 = ("bf16", "auto: CPU has avx512_bf16")
FP32 = ("fp32", "auto: CPU has no native bf16")


def test_width_follows_the_training_precision(tmp_path):
    cfg, why = train_config(DemoConfig(), tmp_path / "data", tmp_path, precision=BF16)
    assert cfg.model.encoder_width == 64 and "paper" in why["encoder_width"]
    assert cfg.model.trunk == "gpt" and cfg.model.n_layer == 8 and "paper" in why["trunk"]
    cfg, why = train_config(DemoConfig(), tmp_path / "data", tmp_path, precision=FP32)
    assert cfg.model.encoder_width == FP32_ENCODER_WIDTH == 32 and "fp32" in why["encoder_width"]
    assert cfg.model.trunk == FP32_TRUNK == "mlp" and "fp32" in why["trunk"]
    assert cfg.data.path == str(tmp_path / "data")  # the rest of the demo's config is still there


def test_a_given_width_wins_over_the_precision_rule(tmp_path):
    dc = DemoConfig(overrides=("model.encoder_width=16",))
    for prec in (BF16, FP32):
        cfg, why = train_config(dc, tmp_path / "data", tmp_path, precision=prec)
        assert cfg.model.encoder_width == 16 and why["encoder_width"] == "model.encoder_width given"


@pytest.mark.parametrize("override", ["model.trunk=gpt", "model.n_layer=4", "model.n_head=2"])
def test_a_given_trunk_setting_keeps_the_transformer_in_fp32(tmp_path, override):
    """Asking for a Transformer's depth or heads means a Transformer, not the fp32 MLP trunk."""
    cfg, why = train_config(DemoConfig(overrides=(override,)), tmp_path / "data", tmp_path, precision=FP32)
    assert cfg.model.trunk == "gpt" and why["trunk"] == f"{override.split('=')[0]} given"
    assert cfg.model.encoder_width == FP32_ENCODER_WIDTH  # the width rule is independent of the trunk's


def test_a_baseline_architecture_gets_no_trunk_swap(tmp_path):
    cfg, why = train_config(DemoConfig(overrides=("model.arch=mtact",)), tmp_path / "data", tmp_path, precision=FP32)
    assert cfg.model.arch == "mtact" and cfg.model.trunk == "gpt" and why["trunk"] == "model.arch given"


def test_a_resumed_run_keeps_the_width_it_was_trained_with(tmp_path):
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "config.json").write_text(json.dumps({"model": {"encoder_width": 48, "trunk": "gpt"}}))
    cfg, why = train_config(DemoConfig(), tmp_path / "data", tmp_path, precision=BF16)
    assert cfg.model.encoder_width == 48 and "resumed" in why["encoder_width"]
    # a Transformer run trained before the fp32 trunk rule resumes as a Transformer, not as an MLP
    cfg, why = train_config(DemoConfig(), tmp_path / "data", tmp_path, precision=FP32)
    assert cfg.model.trunk == "gpt" and "resumed" in why["trunk"]
