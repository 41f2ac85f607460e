"""The demo's summary.md says what ran: every setting comes from the run's resolved config and results."""

from __future__ import annotations

import json

from baku.config import apply_overrides, preset, to_dict
from baku.demo_report import summary_md


def _summary(tmp_path, overrides: list[str], image_size: int, render: str, **extra) -> str:
    cfg = apply_overrides(preset("metaworld"), overrides)
    (tmp_path / "config.json").write_text(json.dumps(to_dict(cfg)))
    (tmp_path / "results.md").write_text("| task | rate |\n")
    s = {"mean_ci95": [0.5, 0.9], "timings_s": {"train": 60.0}, "success_rule": "any", "by_rule": {},
         "mean_success": 0.7, "tasks": ["reach-v3"], "demos_per_task": 7, "train_steps": 123, "batch_size": 16,
         "wall_s": 120.0, "files": {"config": str(tmp_path / "config.json"), "markdown": str(tmp_path / "results.md")},
         **extra}
    results = {"episodes_per_task": 10, "suite": "metaworld", "image_size": image_size, "render": render}
    return summary_md(s, results)


def test_fp32_run_with_another_head_and_size_says_so(tmp_path):
    text = _summary(tmp_path, ["train.precision=fp32", "model.head=gmm", "model.image_size=64"], 64, "default")
    assert "fp32" in text and "bf16" not in text
    assert "64x64 pixels, default render setting" in text and "84x84" not in text
    assert "gmm head" in text and "the paper's architecture" not in text
    assert "123 steps at batch 16" in text and "7 per task" in text


def test_paper_config_in_bf16(tmp_path):
    text = _summary(tmp_path, ["train.precision=bf16"], 84, "fast")
    assert "bf16" in text and "fp32" not in text
    assert "84x84 pixels, fast render setting" in text and "(the paper's architecture)" in text
    assert text.startswith("# baku demo: BAKU on Meta-World from pixels")


def test_narrower_image_encoder_is_named_and_not_called_the_papers(tmp_path):
    text = _summary(tmp_path, ["train.precision=fp32", "model.encoder_width=32"], 84, "fast")
    assert "image encoder width 32 (the paper: 64)" in text and "the paper's architecture" not in text
    assert "image encoder width" not in _summary(tmp_path, ["train.precision=fp32"], 84, "fast")


def test_l1_loss_and_mlp_trunk_are_named_and_not_called_the_papers(tmp_path):
    text = _summary(tmp_path, ["train.precision=bf16", "model.mlp_loss=l1"], 84, "fast")
    assert "gpt trunk 8x256, mlp head (L1 loss), chunk 10" in text and "the paper's architecture" not in text
    text = _summary(tmp_path, ["train.precision=bf16", "model.trunk=mlp"], 84, "fast")
    assert "mlp trunk 256 wide (the paper: an 8-layer Transformer), mlp head, chunk 10" in text and "8x256" not in text
    assert "the paper's architecture" not in text and "L1" not in text


def test_state_run_is_not_called_pixels(tmp_path):
    text = _summary(tmp_path, ["data.obs=state", "train.precision=fp32"], 0, "fast")
    assert "state observations" in text and "pixels" not in text.split("\n")[0]


def test_start_protocol_and_shared_starts_are_reported(tmp_path):
    from baku.demo_report import starts_line

    line = starts_line({"starts": "benchmark", "seen_starts": {"seen": 37, "episodes": 100, "success_seen": 30,
                                                                "success_unseen": 41, "per_task": {}}})
    assert "`benchmark`" in line and "37 of 100 evaluation episodes" in line
    assert "30 of them succeeded, and 41 of the other 63" in line
    line = starts_line({"starts": "random", "seen_starts": None})
    assert "`random`" in line and "no evaluation episode starts where a demonstration did" in line
    assert "`random`" in starts_line({})  # a summary written before protocols were recorded


def test_machine_and_training_speed_are_reported(tmp_path):
    from baku.demo_report import machine_line

    line = machine_line({"machine": "AMD EPYC, AVX2, no native bf16; 2 CPUs", "torch_threads": 2,
                          "train_samples_per_s": 86.7})
    assert line == "- machine: AMD EPYC, AVX2, no native bf16; 2 CPUs, 2 torch threads; training ran at 87 samples/s"
    assert "samples/s" not in machine_line({"machine": "x; 2 CPUs", "torch_threads": 1, "train_samples_per_s": None})
    assert "- machine: not recorded" in _summary(tmp_path, ["train.precision=fp32"], 84, "fast")


def test_demonstration_tail_is_reported_as_collected():
    from baku.demo_report import tail_text

    assert tail_text({"tail": 25, "after_success": "hold"}) == (
        ", each ending with 25 steps of the hand held still after the expert's first success")
    assert tail_text({"tail": 7, "after_success": "expert"}) == (
        ", each ending 7 steps of the expert's own actions after its first success")
    assert tail_text({}) == ""  # a summary written before the tail was kept says nothing rather than guess


def test_summary_names_the_tail(tmp_path):
    text = _summary(tmp_path, ["train.precision=fp32"], 84, "lowpoly", tail=25, after_success="hold")
    line = next(x for x in text.splitlines() if x.startswith("- demonstrations:"))
    assert "7 per task" in line and "25 steps of the hand held still" in line and "expert's own" not in line
