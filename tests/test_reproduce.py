"""``baku reproduce SUITE``: the plan's steps are baku commands at the paper's settings, for BAKU, RT-1 and
MT-ACT on the same data and seeds; complete steps are skipped; DMC trains experts only for the tasks baku
ships none for; the final table sits beside the paper's figures; a machine without a GPU needs --yes, an
unknown suite or a missing extra is named. Dry runs and a stand-in for the step runner only: nothing
trains here."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import pytest

from baku.cli import build_parser, main
from baku.config import ARCH_OVERRIDES, apply_overrides, preset
from baku.experts import expert_files
from baku.reproduce import execute, figures
from baku.reproduce.figures import Machine

XEON = Machine("Intel(R) Xeon(R) Processor", 2)
GPU = Machine("AMD EPYC", 16, gpu="NVIDIA H100 80GB HBM3")


@pytest.fixture
def machine(monkeypatch):
    """The machine the plan sees (default: a CPU with no figure in benchmarks/results)."""
    box = {"m": Machine("a CPU never measured", 4), "shipped": []}
    monkeypatch.setattr(figures, "this_machine", lambda: box["m"])
    monkeypatch.setattr(execute, "missing_extra", lambda suite: "")
    monkeypatch.setattr(expert_files, "shipped_tasks", lambda: list(box["shipped"]))  # DMC: none unless a test ships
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
    rc, text, cmds = _plan(capsys, "metaworld", "--dry-run", "--out", str(tmp_path), "--methods", "baku")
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
                           "--shards", "3", "--workers", "4", "--methods", "baku")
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
    rc, _, cmds = _plan(capsys, "libero", "--dry-run", "--out", str(tmp_path), "--shards", "1", "--methods", "baku")
    assert rc == 0 and [c[1] for c in cmds] == ["collect", "import", "train", "eval", "eval"]
    c = _parsed(cmds[0])
    assert (c.suite, c.tasks, c.demos, c.image_size) == ("libero", "libero_90", 50, 128)
    assert _parsed(cmds[1]).src == str(tmp_path / "demos")


def test_dmc_plan_trains_experts_collects_trains_and_evaluates(machine, capsys, tmp_path):
    rc, text, cmds = _plan(capsys, "dmc", "--dry-run", "--out", str(tmp_path), "--methods", "baku")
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
    rc, text, cmds = _plan(capsys, "libero", "--out", str(out), "--data", str(files), "--shards", "2",
                           "--methods", "baku")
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
    rc, text, _ = _plan(capsys, "metaworld", "--out", str(tmp_path / "mw"), "--methods", "baku")
    assert rc == 0 and "[3/3] eval" in text and "(skip: the report exists)" in text
    assert [c[0] for c in calls] == ["collect", "train"]


@pytest.mark.parametrize("report", [{"success_rule": "any", "step": 600_000}, {"success_rule": "last", "step": 5000}],
                         ids=["another rule", "an earlier checkpoint"])
def test_a_report_of_another_rule_or_checkpoint_is_not_complete(machine, capsys, tmp_path, report):
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "results.json").write_text(json.dumps({"episodes_per_task": 10, **report}))
    _, text, _ = _plan(capsys, "metaworld", "--dry-run", "--out", str(tmp_path), "--methods", "baku")
    assert "skip" not in text


def test_without_a_gpu_it_states_the_cost_and_needs_yes(machine, calls, capsys, tmp_path):
    machine["m"] = XEON  # a CPU the repository has Meta-World figures for
    rc, text, _ = _plan(capsys, "metaworld", "--out", str(tmp_path))
    assert rc == 2 and not calls
    assert "no GPU" in text and "--yes" in text and "benchmarks/results/" in text
    assert "measured on this CPU" in text  # the estimate came from a figure of this machine
    rc, _, _ = _plan(capsys, "metaworld", "--out", str(tmp_path), "--yes")
    assert rc == 0 and [c[0] for c in calls] == ["collect"] + ["train", "eval"] * 3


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
    assert dataset_complete(data, 3, ["a"])[0]  # one collection of several into the dataset: its tasks only
    info["expert"] = {"b": {"attempts": 19, "successes": 1}}  # the collection ran out of attempts on b
    (data / "meta.json").write_text(json.dumps({"info": info}))
    assert dataset_complete(data, 3)[0]
    assert not dataset_complete(tmp_path / "data.partial", 3)[0]


# --- the methods of Table 1 -----------------------------------------------------------------------------

PAPER_SETTINGS = {  # what each baseline's preset sets beyond the suite's (docs/baselines.md)
    "rt1": lambda c: (c.model.arch, c.data.chunk, c.data.history, c.model.hidden_dim) == ("rt1", 1, 6, 512),
    "mtact": lambda c: (c.model.arch, c.data.history, c.model.hidden_dim, c.model.n_layer, c.model.n_head,
                        c.train.lr) == ("mtact", 1, 512, 4, 8, 1e-5),
}


@pytest.mark.parametrize("suite", ["metaworld", "libero", "dmc"])
def test_every_method_trains_at_its_presets_settings_on_the_same_data_and_is_evaluated_alike(machine, capsys,
                                                                                             tmp_path, suite):
    rc, text, cmds = _plan(capsys, suite, "--dry-run", "--out", str(tmp_path), "--shards", "1")
    assert rc == 0 and "BAKU" in text and "RT-1" in text and "MT-ACT" in text
    trains = [c for c in cmds if c[1] == "train"]
    cfgs = {_train_config(c).model.arch: _train_config(c) for c in trains}
    assert [c[2] for c in trains] == [suite, f"rt1-{suite}", f"mtact-{suite}"]  # Table 1's order
    base = cfgs["baku"]
    assert base.model == preset(suite).model  # BAKU at the suite's own settings
    for arch, ok in PAPER_SETTINGS.items():
        cfg = cfgs[arch]
        assert ok(cfg), arch
        assert cfg.model == apply_overrides(preset(suite), ARCH_OVERRIDES[arch]).model
        assert (cfg.data.path, cfg.train.steps, cfg.train.batch_size, cfg.train.seed, cfg.data.obs) == \
            (base.data.path, base.train.steps, base.train.batch_size, base.train.seed, base.data.obs)
        assert cfg.train.run_name == arch and cfg.train.out_dir == base.train.out_dir
    evals = [c for c in cmds if c[1] == "eval"]
    assert len(evals) == 3 * (2 if suite == "libero" else 1)
    by_run: dict[str, list[list[str]]] = {}
    for c in evals:
        a = _parsed(c)
        assert a.episodes in (10, 50)
        by_run.setdefault(c[2], []).append(c)
    runs = sorted(by_run)
    assert runs == sorted(str(tmp_path / "runs" / m) for m in ("baku", "rt1", "mtact"))

    def flags(c):  # everything but the run and the report folder: the same evaluation (and its seeds)
        return [x for x in c[3:] if not x.startswith(str(tmp_path))]

    ref = [flags(c) for c in by_run[str(tmp_path / "runs" / "baku")]]
    assert all([flags(c) for c in cs] == ref for cs in by_run.values())
    outs = [c[c.index("--out") + 1] for c in evals]
    assert len(set(outs)) == len(outs)  # each method's reports in folders of their own


def test_methods_option_picks_and_orders_the_methods(machine, capsys, tmp_path):
    _, _, cmds = _plan(capsys, "metaworld", "--dry-run", "--out", str(tmp_path), "--methods", "mtact,baku")
    assert [c[2] for c in cmds if c[1] == "train"] == ["metaworld", "mtact-metaworld"]
    rc, text, _ = _plan(capsys, "metaworld", "--dry-run", "--methods", "baku,octo")
    assert rc == 2 and "--methods 'baku,octo'" in text and "baku, rt1, mtact" in text
    assert build_parser().parse_args(["reproduce", "dmc"]).methods == "baku,rt1,mtact"  # the default: all three


def test_a_baselines_trained_run_and_report_skip_its_steps_only(machine, calls, capsys, monkeypatch, tmp_path):
    from baku.train import checkpoint

    out = tmp_path / "mw"
    (out / "data").mkdir(parents=True)
    (out / "data" / "index.json").write_text(json.dumps({"episodes": [{"task": "reach-v3"}] * 35}))
    (out / "data" / "meta.json").write_text(json.dumps({"info": {"tasks_info": {"reach-v3": {}}}}))
    for m in ("rt1", "mtact"):
        (out / "runs" / m).mkdir(parents=True)
        (out / "runs" / m / "config.json").write_text("{}")
    steps = {"rt1": 600_000, "mtact": 1000}  # RT-1 finished, MT-ACT stopped early
    monkeypatch.setattr(checkpoint, "trained_steps", lambda run: steps.get(Path(run).name, 0))
    (out / "eval-rt1").mkdir()
    (out / "eval-rt1" / "results.json").write_text(json.dumps({"episodes_per_task": 10, "step": 600_000,
                                                               "success_rule": "last", "mean": {"rate": 0.5}}))
    (out / "eval-mtact").mkdir()  # a report of MT-ACT's early checkpoint: not the reproduction's
    (out / "eval-mtact" / "results.json").write_text(json.dumps({"episodes_per_task": 10, "step": 1000,
                                                                 "success_rule": "last", "mean": {"rate": 0.1}}))
    machine["m"] = GPU
    rc, text, cmds = _plan(capsys, "metaworld", "--out", str(out), "--tasks", "reach-v3")
    assert rc == 0
    assert "[4/7] train RT-1 (skip: trained to 600,000 steps)" in text
    assert "[5/7] eval RT-1, the paper's last-step rule and Meta-World's any-step rule (skip: the report " \
        "exists)" in text
    assert "train MT-ACT (to run)" in text and "(at 1,000 now)" in text
    ran = [" ".join(c) for c in calls]
    assert ran[0].startswith("train metaworld") and ran[1].startswith(f"eval {out / 'runs' / 'baku'}")
    assert ran[2] == f"train --resume {out / 'runs' / 'mtact'}"  # the stopped run continues
    assert ran[3].startswith(f"eval {out / 'runs' / 'mtact'}") and len(ran) == 4


# --- DMC: the experts baku ships ------------------------------------------------------------------------

def _dmc_plan(capsys, tmp_path, *extra):
    rc, text, cmds = _plan(capsys, "dmc", "--dry-run", "--out", str(tmp_path), "--methods", "baku", *extra)
    assert rc == 0
    return text, [c for c in cmds if c[1] in ("experts", "collect")]


def test_dmc_collects_from_the_shipped_experts_when_every_task_ships(machine, capsys, tmp_path):
    from baku.suites import get_suite

    machine["shipped"] = get_suite("dmc").resolve_tasks("paper") + ["some_other_task"]
    text, cmds = _dmc_plan(capsys, tmp_path)
    assert [c[1] for c in cmds] == ["collect"]  # no expert trained
    a = _parsed(cmds[0])
    assert (a.experts, a.tasks, a.demos, a.out) == ("shipped", "paper", 500, str(tmp_path / "data"))
    assert "the RL experts baku ships" in text


def test_dmc_trains_only_the_experts_baku_does_not_ship_and_collects_both_into_one_dataset(machine, capsys,
                                                                                           tmp_path):
    from baku.suites import get_suite

    tasks = get_suite("dmc").resolve_tasks("paper")
    machine["shipped"] = tasks[:3]
    text, cmds = _dmc_plan(capsys, tmp_path)
    assert [c[1] for c in cmds] == ["collect", "experts", "collect"]
    shipped, experts, trained = (_parsed(c) for c in cmds)
    assert shipped.experts == "shipped" and shipped.tasks.split(",") == tasks[:3]
    assert experts.tasks.split(",") == tasks[3:] and experts.out == trained.experts == str(tmp_path / "experts")
    assert trained.tasks.split(",") == tasks[3:]
    assert shipped.out == trained.out == str(tmp_path / "data") and shipped.demos == trained.demos == 500
    assert "3 that baku ships" in text and "6 trained here" in text and "two collections, one dataset" in text

    # shipped_tasks() is read when the plan is made: a task that ships later is no longer trained
    machine["shipped"] = tasks[:5]
    _, cmds = _dmc_plan(capsys, tmp_path)
    assert _parsed(cmds[1]).tasks.split(",") == tasks[5:]


def test_dmc_collections_are_complete_each_for_its_own_tasks(machine, capsys, tmp_path):
    machine["shipped"] = ["cheetah_run"]
    data = tmp_path / "data"
    data.mkdir()
    (data / "index.json").write_text(json.dumps({"episodes": [{"task": "cheetah_run"}] * 500}))
    (data / "meta.json").write_text(json.dumps({"info": {"tasks_info": {"cheetah_run": {}}}}))
    text, _ = _dmc_plan(capsys, tmp_path, "--tasks", "cheetah_run,walker_walk")
    assert "[1/5] collect, the tasks baku ships experts for (skip: 1 tasks collected)" in text
    assert "[2/5] experts (to run)" in text and "[3/5] collect, the tasks of the experts trained here" in text
    (tmp_path / "experts" / "walker_walk").mkdir(parents=True)
    (tmp_path / "experts" / "walker_walk" / "expert.json").write_text("{}")
    text, _ = _dmc_plan(capsys, tmp_path, "--tasks", "cheetah_run,walker_walk")
    assert "[2/5] experts (skip: 1 experts trained)" in text and "[3/5] collect, the tasks of the experts " \
        "trained here, into the same dataset (to run)" in text


def test_dmc_with_no_expert_shipped_trains_them_all(machine, capsys, tmp_path):
    text, cmds = _dmc_plan(capsys, tmp_path)
    assert [c[1] for c in cmds] == ["experts", "collect"]
    assert _parsed(cmds[0]).tasks == _parsed(cmds[1]).tasks == "paper"
    assert _parsed(cmds[1]).experts == str(tmp_path / "experts") and "baku ships none" in text


# --- the final table --------------------------------------------------------------------------------------

def _report(path: Path, rate: float, **extra) -> None:
    path.mkdir(parents=True, exist_ok=True)
    (path / "results.json").write_text(json.dumps({"mean": {"rate": rate, "ci95": [rate - 0.1, rate + 0.1]},
                                                   **extra}))


def test_the_table_puts_each_methods_reports_beside_the_papers_figures(machine, calls, capsys, tmp_path):
    last = {"success_rule": "last", "by_rule": {"any": {"rate": 0.9, "ci95": [0.8, 0.95]}, "last": {}}}
    _report(tmp_path / "eval", 0.7, **last)
    _report(tmp_path / "eval-mtact", 0.4, **last)
    rc, text, _ = _plan(capsys, "metaworld", "--dry-run", "--out", str(tmp_path))
    assert rc == 0
    rows = {line.split(" | ")[0].strip("| "): line for line in text.splitlines() if line.startswith("| ")}
    assert "rule `last` (the paper's)" in rows["method"] and "rule `any`, same episodes" in rows["method"]
    assert "Table 1, Meta-World" in rows["method"]
    assert rows["BAKU"] == "| BAKU | 0.70 [0.60, 0.80] | 0.90 [0.80, 0.95] | 0.79 |"
    assert rows["MT-ACT"].endswith("| 0.13 |") and "0.40 [0.30, 0.50]" in rows["MT-ACT"]
    assert f"not yet (`{tmp_path / 'eval-rt1' / 'results.json'}`)" in rows["RT-1"] and rows["RT-1"].endswith("0.65 |")

    # after a run the table is printed and written; LIBERO-10's paper figures have no RT-1
    machine["m"] = GPU
    files = tmp_path / "official"
    files.mkdir()
    out = tmp_path / "l10"
    for m, folder in (("baku", "eval-paper"), ("rt1", "eval-paper-rt1")):
        _report(out / folder, 0.5)
    rc, text, _ = _plan(capsys, "libero", "--out", str(out), "--data", str(files), "--tasks", "libero_10",
                        "--shards", "1")
    assert rc == 0 and (out / "table.md").is_file()
    table = (out / "table.md").read_text()
    assert "LIBERO-10" in table and "| BAKU | not yet" in table and table.splitlines()[-2].endswith("| — |")
    assert "| MT-ACT |" in table and table.strip().endswith("0.68 |") and f"table: {out / 'table.md'}" in text


def test_a_task_set_the_paper_does_not_report_has_no_paper_figures(machine, capsys, tmp_path):
    _report(tmp_path / "eval", 0.5, metric="normalized_return")
    _, text, _ = _plan(capsys, "dmc", "--dry-run", "--out", str(tmp_path), "--tasks", "cheetah_run")
    assert "no figure for the task set 'cheetah_run'" in text and "paper (no figure for this task set)" in text
    assert "normalized return" in text
