"""The demo's image-encoder width: the paper's 64 where training runs in bf16, narrower where it runs in fp32."""

from __future__ import annotations

import json

from baku.demo import FP32_ENCODER_WIDTH, DemoConfig, train_config

BF16 = ("bf16", "auto: CPU has avx512_bf16")
FP32 = ("fp32", "auto: CPU has no native bf16")


def test_width_follows_the_training_precision(tmp_path):
    cfg, why = train_config(DemoConfig(), tmp_path / "data", tmp_path, precision=BF16)
    assert cfg.model.encoder_width == 64 and "paper" in why
    cfg, why = train_config(DemoConfig(), tmp_path / "data", tmp_path, precision=FP32)
    assert cfg.model.encoder_width == FP32_ENCODER_WIDTH == 32 and "fp32" in why
    assert cfg.data.path == str(tmp_path / "data")  # the rest of the demo's config is still there


def test_a_given_width_wins_over_the_precision_rule(tmp_path):
    dc = DemoConfig(overrides=("model.encoder_width=16",))
    for prec in (BF16, FP32):
        cfg, why = train_config(dc, tmp_path / "data", tmp_path, precision=prec)
        assert cfg.model.encoder_width == 16 and why == "model.encoder_width given"


def test_a_resumed_run_keeps_the_width_it_was_trained_with(tmp_path):
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "config.json").write_text(json.dumps({"model": {"encoder_width": 48}}))
    cfg, why = train_config(DemoConfig(), tmp_path / "data", tmp_path, precision=BF16)
    assert cfg.model.encoder_width == 48 and "resumed" in why
