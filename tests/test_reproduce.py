"""``baku reproduce SUITE``: the plan's steps are baku commands at the paper's settings, complete steps are
skipped, a machine without a GPU needs --yes, an unknown suite or a missing extra is named. Dry runs and a
stand-in for the step runner only: nothing trains here."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import pytest

from baku.cli import build_parser, main
from baku.config import apply_overrides, preset
from baku.reproduce import execute, figures
from baku.reproduce.figures import Machine

XEON = Machine("Intel(R) Xeon(R) Processor", 2)
GPU = Machine("AMD EPYC", 16, gpu="NVIDIA H100 80GB HBM3")


@pytest.fixture
def machine(monkeypatch):
    """The machine the plan sees (default: a CPU with no figure in benchmarks/results)."""
    box = {"m": Machine("a CPU never measured", 4)}
    monkeypatch.setattr(figures, "this_machine", lambda: box["m"])
    monkeypatch.setattr(execute, "missing_extra", lambda suite: "")
    return box


@pytest.fixture
def calls(monkeypatch):
    """Commands the steps would run (each exits 0), instead of running them."""
    ran = []
    monkeypatch.setattr(execute.subprocess, "call", lambda argv: ran.append(argv[3:]) or 0)  # python -m baku ...
    return ran


def _plan(capsys, *args) -> tuple[int, str, list[list[str]]]:
    rc = main(["reproduce", *args])
    out = capsys.readouterr()
    cmds = [shlex.split(line.strip()[2:]) for line in out.out.splitlines() if line.strip().startswith("$ ")]
    return rc, out.out + out.err, cmds


def _parsed(cmd: list[str]):
    assert cmd[0] == "baku"
    args = build_parser().parse_args(cmd[1:])
    assert getattr(args, "func", None), cmd
    return args


def _train_config(cmd: list[str]):
    args = _parsed(cmd)
    return apply_overrides(preset(args.preset), args.overrides)


def test_metaworld_plan_is_baku_commands_at_the_papers_settings(machine, capsys, tmp_path):
    rc, text, cmds = _plan(capsys, "metaworld", "--dry-run", "--out", str(tmp_path))
    assert rc == 0 and [c[1] for c in cmds] == ["collect", "train", "eval"]
    collect, train, ev = (_parsed(c) for c in cmds)
    assert (collect.suite, collect.tasks, collect.demos, collect.image_size, collect.starts) == \
        ("metaworld", "paper", 35, 84, "benchmark")
    cfg = _train_config(cmds[1])
    assert (cfg.train.steps, cfg.train.batch_size, cfg.model.image_size, cfg.data.chunk) == (600_000, 64, 84, 10)
    assert cfg.data.path == str(tmp_path / "data") and not cfg.data.use_proprio
    assert (ev.success, ev.starts, ev.episodes, ev.shard) == ("last", "benchmark", 10, None)
    assert "36 tasks x 35 demonstrations" in text and "0.79" in text


def test_libero_plan_imports_trains_and_evaluates_both_protocols_in_shards(machine, capsys, tmp_path):
    files = tmp_path / "official"
    files.mkdir()
    rc, text, cmds = _plan(capsys, "libero", "--dry-run", "--out", str(tmp_path / "w"), "--data", str(files),
                           "--shards", "3", "--workers", "4")
    assert rc == 0
    parsed = [_parsed(c) for c in cmds]
    assert cmds[0][1:3] == ["import", "libero"] and parsed[0].src == str(files)
    cfg = _train_config(cmds[1])
    assert (cfg.train.steps, cfg.train.batch_size, cfg.model.image_size) == (600_000, 64, 128)
    evals = [a for c, a in zip(cmds, parsed) if c[1] == "eval" and c[2] != "merge"]
    assert sorted((a.episodes, a.shard) for a in evals) == sorted(
        (n, f"{k}/3") for n in (50, 10) for k in range(3))  # the standard protocol and the paper's count
    assert all(a.workers == 4 for a in evals)
    merges = [c for c in cmds if c[1:3] == ["eval", "merge"]]
    assert len(merges) == 2 and all(_parsed(c).parts for c in merges)


def test_libero_without_files_collects_with_the_planners(machine, capsys, tmp_path):
    rc, _, cmds = _plan(capsys, "libero", "--dry-run", "--out", str(tmp_path), "--shards", "1")
    assert rc == 0 and [c[1] for c in cmds] == ["collect", "import", "train", "eval", "eval"]
    c = _parsed(cmds[0])
    assert (c.suite, c.tasks, c.demos, c.image_size) == ("libero", "libero_90", 50, 128)
    assert _parsed(cmds[1]).src == str(tmp_path / "demos")


def test_dmc_plan_trains_experts_collects_trains_and_evaluates(machine, capsys, tmp_path):
    rc, text, cmds = _plan(capsys, "dmc", "--dry-run", "--out", str(tmp_path))
    assert rc == 0 and [c[1] for c in cmds] == ["experts", "collect", "train", "eval"]
    experts, collect = _parsed(cmds[0]), _parsed(cmds[1])
    assert collect.demos == 500 and collect.experts == experts.out == str(tmp_path / "experts")
    cfg = _train_config(cmds[2])
    assert (cfg.train.steps, cfg.train.batch_size, cfg.data.chunk, cfg.data.obs) == (2_000_000, 128, 3, "state")
    assert _parsed(cmds[3]).episodes == 10 and "normalized return" in text


def test_a_step_with_complete_outputs_is_skipped(machine, calls, capsys, tmp_path):
    files, out = tmp_path / "official", tmp_path / "w"
    files.mkdir()
    (out / "data").mkdir(parents=True)
    (out / "data" / "index.json").write_text('{"episodes": []}')  # the import finished
    (out / "eval-paper").mkdir()
    (out / "eval-paper" / "shard-1-of-2.json").write_text("{}")  # one shard of one evaluation finished
    machine["m"] = GPU
    rc, text, cmds = _plan(capsys, "libero", "--out", str(out), "--data", str(files), "--shards", "2")
    assert rc == 0
    assert "[1/8] import (skip: the dataset exists)" in text
    ran = [" ".join(c) for c in calls]
    assert not any(c.startswith("import") for c in ran)
    assert not any("--shard 1/2" in c and "eval-paper" in c for c in ran)
    assert sum(c.startswith("eval ") and "--shard" in c for c in ran) == 3 and ran[0].startswith("train libero")

    # a finished report skips its evaluation (Meta-World: 10 episodes under the last-step rule)
    (tmp_path / "mw" / "eval").mkdir(parents=True)
    (tmp_path / "mw" / "eval" / "results.json").write_text(json.dumps({"episodes_per_task": 10, "step": 600_000,
                                                                      "success_rule": "last"}))
    calls.clear()
    rc, text, _ = _plan(capsys, "metaworld", "--out", str(tmp_path / "mw"))
    assert rc == 0 and "[3/3] eval" in text and "(skip: the report exists)" in text
    assert [c[0] for c in calls] == ["collect", "train"]


@pytest.mark.parametrize("report", [{"success_rule": "any", "step": 600_000}, {"success_rule": "last", "step": 5000}],
                         ids=["another rule", "an earlier checkpoint"])
def test_a_report_of_another_rule_or_checkpoint_is_not_complete(machine, capsys, tmp_path, report):
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "results.json").write_text(json.dumps({"episodes_per_task": 10, **report}))
    _, text, _ = _plan(capsys, "metaworld", "--dry-run", "--out", str(tmp_path))
    assert "skip" not in text


def test_without_a_gpu_it_states_the_cost_and_needs_yes(machine, calls, capsys, tmp_path):
    machine["m"] = XEON  # a CPU the repository has Meta-World figures for
    rc, text, _ = _plan(capsys, "metaworld", "--out", str(tmp_path))
    assert rc == 2 and not calls
    assert "no GPU" in text and "--yes" in text and "benchmarks/results/" in text
    assert "measured on this CPU" in text  # the estimate came from a figure of this machine
    rc, _, _ = _plan(capsys, "metaworld", "--out", str(tmp_path), "--yes")
    assert rc == 0 and [c[0] for c in calls] == ["collect", "train", "eval"]


def test_an_unmeasured_machine_says_unknown_and_a_gpu_gets_the_papers_figure(machine, capsys, tmp_path):
    rc, text, _ = _plan(capsys, "dmc", "--dry-run", "--out", str(tmp_path))
    assert rc == 0 and "unknown on this CPU" in text and "time on this machine unknown" in text
    machine["m"] = GPU
    _, text, _ = _plan(capsys, "dmc", "--dry-run", "--out", str(tmp_path))
    assert "unknown on NVIDIA H100" in text and "~26 h on one NVIDIA RTX A4000" in text


def test_unknown_suite_lists_the_valid_ones(machine, capsys):
    rc, text, _ = _plan(capsys, "xarm", "--dry-run")
    assert rc == 2 and "unknown suite 'xarm'" in text
    assert all(s in text for s in ("metaworld", "libero", "dmc"))


def test_a_missing_extra_names_its_install_command(monkeypatch, capsys, tmp_path):
    import importlib.util

    from baku.install import install_hint

    real = importlib.util.find_spec
    monkeypatch.setattr(figures, "this_machine", lambda: GPU)
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "dm_control" else real(name, *a))
    rc, text, _ = _plan(capsys, "dmc", "--dry-run", "--out", str(tmp_path))
    assert rc == 0 and install_hint("dmc") in text
    rc, text, _ = _plan(capsys, "dmc", "--out", str(tmp_path))
    assert rc == 2 and install_hint("dmc") in text and "dm_control" in text


def test_figures_come_from_named_files_and_machines():
    figs = figures.figures()
    if not figs:
        pytest.skip("no benchmarks/results here (an installed wheel)")
    for f in figs:
        assert f.seconds > 0 and f.cpu and f.cores and (Path(__file__).resolve().parents[1] / f.source).is_file()
    assert {(f.suite, f.stage) for f in figs} >= {("metaworld", "train"), ("dmc", "train")}


def test_a_collection_is_complete_with_every_tasks_demos_or_its_recorded_give_up(tmp_path):
    from baku.reproduce.plan import dataset_complete

    data = tmp_path / "data"
    data.mkdir()
    (data / "index.json").write_text(json.dumps({"episodes": [{"task": "a"}] * 3 + [{"task": "b"}]}))
    info = {"tasks_info": {"a": {}, "b": {}}}
    (data / "meta.json").write_text(json.dumps({"info": info}))
    assert dataset_complete(data, 3) == (False, "every task has 3 demos (1 of 2 now)")
    info["expert"] = {"b": {"attempts": 19, "successes": 1}}  # the collection ran out of attempts on b
    (data / "meta.json").write_text(json.dumps({"info": info}))
    assert dataset_complete(data, 3)[0]
    assert not dataset_complete(tmp_path / "data.partial", 3)[0]
