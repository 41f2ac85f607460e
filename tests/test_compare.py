"""``baku compare``: the three methods train with the same steps / batch / seed (plus each baseline's own
settings), are evaluated on the same seeds, the tables hold the paper's Table 1 numbers, per-task rows,
intervals, steps, training time and parameters; a re-run resumes instead of retraining."""

from __future__ import annotations

import json

import pytest

from baselines_common import RUN, TINY
from baku.cli import main as cli
from baku.config import ARCH_OVERRIDES, apply_overrides, preset

OWN = {a: TINY[a][len(ARCH_OVERRIDES[a]):] for a in ("rt1", "mtact")}  # the tiny widths beyond the authors' settings
TINY_SETS = [f"--set={arch}:{kv}" for arch, kvs in OWN.items() for kv in kvs]
BAKU_TINY = ["model.n_layer=1", "model.hidden_dim=32", "model.repr_dim=32", "model.head_hidden=32"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from baku.data.synthetic import make_toy_dataset

    return make_toy_dataset(tmp_path_factory.mktemp("cmpdata") / "toy", episodes_per_task=3, image_size=32)  # MT-ACT takes >= 32 px


def test_three_methods_same_budget_tables_and_resume(data, tmp_path, capsys):
    out = tmp_path / "cmp"
    args = ["compare", "tiny", f"data.path={data}", "train.steps=4", *RUN, *BAKU_TINY, *TINY_SETS,
            "--out", str(out), "--no-eval"]
    assert cli(args) == 0
    res = json.loads((out / "compare.json").read_text())
    assert [m["method"] for m in res["methods"]] == ["BAKU", "RT-1", "MT-ACT"]
    assert [m["arch"] for m in res["methods"]] == ["baku", "rt1", "mtact"]
    assert all(m["steps"] == 4 for m in res["methods"]) and res["batch_size"] == 8
    from baku.train.checkpoint import read_meta

    cfgs = [read_meta(m["run"])["config"] for m in res["methods"]]
    assert [c["model"]["arch"] for c in cfgs] == ["baku", "rt1", "mtact"]
    assert {c["train"]["steps"] for c in cfgs} == {4} and {c["train"]["seed"] for c in cfgs} == {0}
    assert [c["data"]["chunk"] for c in cfgs] == [4, 1, 4]  # RT-1: no chunking; MT-ACT: the suite's chunk
    assert len({m["params"] for m in res["methods"]}) == 3 and all(m["params"] > 0 for m in res["methods"])
    md = (out / "compare.md").read_text()
    assert "| RT-1 | not evaluated |" in md and "M | 4 | " in md
    # a re-run reuses the finished runs: no training (the checkpoints are not rewritten)
    from pathlib import Path

    stamp = lambda: {m["run"]: (Path(m["run"]) / "checkpoints" / "latest").stat().st_mtime_ns  # noqa: E731
                     for m in res["methods"]}
    before = stamp()
    capsys.readouterr()
    assert cli(args) == 0
    assert capsys.readouterr().out.count("already trained to step 4; reusing it") == 3
    assert stamp() == before


def test_evaluated_rows_have_the_paper_column_per_task_rows_and_intervals(tmp_path):
    """Meta-World, state observations: 1 task, 1 episode of 5 steps per method (same seeds for every method)."""
    pytest.importorskip("metaworld")
    from baku.compare import run_compare
    from baku.suites.collect import CollectConfig, collect

    demos = tmp_path / "demos"
    collect(CollectConfig(tasks="drawer-close", demos=2, images=False, out=str(demos), tail=2), progress=False)
    base = apply_overrides(preset("tiny"), [f"data.path={demos}", "suite=metaworld", "data.obs=state",
                                            "train.steps=2", *RUN, *BAKU_TINY])
    eval_kw = {"episodes": 1, "horizon": 5, "workers": 0, "envs": 1, "videos": 0, "progress": False}
    res = run_compare(base, tmp_path / "cmp", eval_kw, OWN, log=lambda *a: None)
    assert [m["paper"] for m in res["methods"]] == [0.79, 0.65, 0.13]  # Table 1, Meta-World
    seeds = set()
    for m in res["methods"]:
        assert list(m["tasks"]) == ["drawer-close-v3"] and m["episodes"] == 1
        lo, hi = m["ci95"]
        assert 0 <= lo <= m["success"] <= hi <= 1
        ev = json.loads((tmp_path / "cmp" / f"{m['run'].rsplit('/', 1)[1]}-eval" / "results.json").read_text())
        seeds.add(ev["seeds"])
    assert len(seeds) == 1  # the same evaluation seeds for every method
    md = (tmp_path / "cmp" / "compare.md").read_text()
    assert "Meta-World" in md and "| drawer-close-v3 |" in md and "| MT-ACT |" in md


def test_a_baseline_preset_as_the_base_is_refused(tmp_path):
    from baku.compare import run_compare
    from baku.config import ConfigError

    with pytest.raises(ConfigError, match="model.arch=rt1: baku compare starts from BAKU's settings"):
        run_compare(preset("rt1-metaworld"), tmp_path, None)


def test_set_names_its_format():
    from baku.cli import UserError
    from baku.commands.compare import parse_sets

    assert parse_sets(["rt1:train.lr=1e-3", "rt1:data.history=2"]) == {"rt1": ["train.lr=1e-3", "data.history=2"]}
    with pytest.raises(UserError, match="ARCH:section.key=value"):
        parse_sets(["rt2:train.lr=1"])


def test_markdown_names_the_success_rule_and_gives_both_rules():
    from baku.compare import markdown

    def method(name, last, any_):
        return {"method": name, "paper": 0.5, "params": 1e6, "steps": 10, "train_s": 5.0, "success": last,
                "ci95": [last - 0.1, last + 0.1], "metric": "success", "success_rule": "last",
                "by_rule": {"any": {"rate": any_, "ci95": [any_ - 0.1, any_ + 0.1]},
                            "last": {"rate": last, "ci95": [last - 0.1, last + 0.1]}}, "overrides": []}

    r = {"suite": "metaworld", "dataset": "d", "steps": 10, "batch_size": 4, "seed": 0, "paper_column": "Meta-World",
         "methods": [method("BAKU", 0.6, 0.78), method("RT-1", 0.3, 0.41)]}
    md = markdown(r)
    assert "Success rule `last`" in md and "rule `any` (95% CI)" in md
    assert "| BAKU | 0.60 [0.50, 0.70] | 0.78 [0.68, 0.88] |" in md
    assert "| RT-1 | 0.30 [0.20, 0.40] | 0.41 [0.31, 0.51] |" in md
