"""`baku demo`'s options reach the stage they name: the image size is collection's and training's."""

from __future__ import annotations

import pytest

from baku.cli import build_parser
from baku.demo import BudgetError, DemoConfig, check_budget, collect_config, train_config


def _parsed(monkeypatch, argv: list[str]) -> DemoConfig:
    seen = {}

    def fake_run_demo(dc):
        seen["dc"] = dc
        raise SystemExit(0)

    monkeypatch.setattr("baku.demo.run_demo", fake_run_demo)
    args = build_parser().parse_args(["demo", *argv])
    with pytest.raises(SystemExit):
        args.func(args)
    return seen["dc"]


def test_image_size_reaches_collection_and_training(monkeypatch, tmp_path):
    dc = _parsed(monkeypatch, ["--image-size", "64", "--demos", "7", "--out", str(tmp_path)])
    assert (dc.image_size, dc.demos) == (64, 7)
    assert collect_config(dc, tmp_path / "data").image_size == 64
    cfg, _ = train_config(dc, tmp_path / "data", tmp_path, precision=("fp32", "test"))
    assert cfg.model.image_size == 64
    default = _parsed(monkeypatch, ["--out", str(tmp_path)])
    assert default.image_size == 84 and collect_config(default, tmp_path).image_size == 84


def test_too_small_image_size_is_refused_naming_the_option():
    with pytest.raises(BudgetError, match="--image-size=8"):
        check_budget(DemoConfig(image_size=8))


def test_render_setting_reaches_collection(monkeypatch, tmp_path):
    dc = _parsed(monkeypatch, ["--render", "fast", "--out", str(tmp_path)])
    assert collect_config(dc, tmp_path / "data").render == "fast"
    default = _parsed(monkeypatch, ["--out", str(tmp_path)])
    assert collect_config(default, tmp_path / "data").render == "lowpoly"


def test_tail_settings_reach_collection(monkeypatch, tmp_path):
    dc = _parsed(monkeypatch, ["--tail", "25", "--after-success", "hold", "--out", str(tmp_path)])
    c = collect_config(dc, tmp_path / "data")
    assert (c.tail, c.after_success) == (25, "hold")
    # Without the options the demo keeps the tail its budget and success were measured with, not the suite's.
    default = collect_config(_parsed(monkeypatch, ["--out", str(tmp_path)]), tmp_path / "data")
    assert (default.tail, default.after_success) == (5, "expert")
