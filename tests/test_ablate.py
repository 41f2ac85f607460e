"""``baku ablate``: one run per row with everything else fixed, the paper's numbers beside ours, resumable."""

from __future__ import annotations

import json

import pytest

from baku.ablate import GROUPS, run_group
from baku.config import apply_overrides, preset
from baku.data.synthetic import make_toy_dataset


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return make_toy_dataset(tmp_path_factory.mktemp("abl") / "toy", episodes_per_task=3, image_size=32)


def _base(data):
    return apply_overrides(preset("tiny"), [f"data.path={data}", "train.steps=3", "train.batch_size=4",
                                            "model.n_layer=1", "train.progress=false", "data.val_fraction=0"])


def test_every_row_trains_with_only_its_overrides_and_reruns_reuse_them(toy, tmp_path):
    logs: list[str] = []
    res = run_group("film", _base(toy), tmp_path, None, log=logs.append)
    assert [r["label"] for r in res["rows"]] == [r.label for r in GROUPS["film"]]
    cfgs = [json.loads((tmp_path / f"film-{i}" / "config.json").read_text()) for i in range(2)]
    assert [c["model"]["film"] for c in cfgs] == [False, True]
    # everything else is identical between rows
    for c in cfgs:
        c["model"].pop("film"), c["train"].pop("run_name")
    assert cfgs[0] == cfgs[1]
    md = (tmp_path / "ablation_film.md").read_text()
    assert "without FiLM" in md and "| paper |" in md
    first = (tmp_path / "ablation_film.json").read_text()
    logs.clear()
    run_group("film", _base(toy), tmp_path, None, log=logs.append)  # finished rows are not retrained
    assert sum("reusing" in line for line in logs) == 2, logs
    assert json.loads(first)["rows"][0]["train_s"] == json.loads((tmp_path / "ablation_film.json").read_text())[
        "rows"][0]["train_s"]


def test_paper_column_follows_the_suite(toy, tmp_path):
    base = _base(toy)
    base.suite = "dmc"  # the DMC column of the paper's table (no evaluation: toy data)
    res = run_group("chunking", base, tmp_path, None, log=lambda *a: None)
    assert [r["paper"] for r in res["rows"]] == [0.74, 0.70]
    assert [r["overrides"] for r in res["rows"]] == [["data.chunk=1"], []]
    assert json.loads((tmp_path / "chunking-0" / "config.json").read_text())["data"]["chunk"] == 1
    assert "0.74" in (tmp_path / "ablation_chunking.md").read_text()


def test_unknown_group_is_rejected_with_the_list(capsys):
    from baku.cli import main

    assert main(["ablate", "nosuchgroup", "tiny"]) == 2
    err = capsys.readouterr().err
    assert "nosuchgroup" in err and "action_head" in err


def test_rows_are_evaluated_and_the_table_reports_their_success(tmp_path, monkeypatch):
    """The evaluation branch: each row's checkpoint is run in Meta-World (1 task, 1 episode, 5 steps), its
    success lands in the JSON and Markdown tables, and a re-run reuses the stored results."""
    pytest.importorskip("metaworld")
    import baku.eval.runner as runner
    from baku.suites.collect import CollectConfig, collect

    data = tmp_path / "demos"
    collect(CollectConfig(tasks="drawer-close", demos=2, images=False, out=str(data), tail=2), progress=False)
    base = apply_overrides(preset("tiny"), [f"data.path={data}", "suite=metaworld", "data.obs=state",
                                            "train.steps=2", "train.batch_size=4", "model.n_layer=1",
                                            "train.progress=false", "data.val_fraction=0"])
    calls = []
    real = runner.evaluate_checkpoint

    def counted(path, **kw):
        calls.append((str(path), kw))
        return real(path, **kw)

    monkeypatch.setattr(runner, "evaluate_checkpoint", counted)
    eval_kw = {"episodes": 1, "horizon": 5, "workers": 0, "envs": 1, "videos": 0, "progress": False}
    out = tmp_path / "abl"
    res = run_group("chunking", base, out, eval_kw, log=lambda *a: None)
    assert [c[0] for c in calls] == [str(out / "chunking-0"), str(out / "chunking-1")]
    assert all(c[1]["out"] == out / f"chunking-{i}-eval" for i, c in enumerate(calls))
    for i, row in enumerate(res["rows"]):
        ev = json.loads((out / f"chunking-{i}-eval" / "results.json").read_text())
        assert row["episodes"] == 1 == ev["mean"]["episodes"]
        assert row["success"] == ev["mean"]["rate"] and row["success"] in (0.0, 1.0)
        lo, hi = row["ci95"]
        assert 0.0 <= lo <= row["success"] <= hi <= 1.0 and hi - lo > 0.5  # one episode: a wide interval
        assert row["paper"] == [0.78, 0.79][i]  # the Meta-World column
    md = (out / "ablation_chunking.md").read_text().splitlines()
    for row in res["rows"]:
        line = next(s for s in md if s.startswith(f"| {row['label']} |"))
        cells = [c.strip() for c in line.split("|")[1:-1]]  # variant, success, paper, train time, per hour
        assert cells[1] == f"{row['success']:.2f} [{row['ci95'][0]:.2f}, {row['ci95'][1]:.2f}]"
        assert "—" not in cells[:4]  # success and paper are given (per hour needs a measured training time)
    assert json.loads((out / "ablation_chunking.json").read_text()) == res
    calls.clear()
    again = run_group("chunking", base, out, eval_kw, log=lambda *a: None)  # trained and evaluated: reused
    assert calls == [] and [r["success"] for r in again["rows"]] == [r["success"] for r in res["rows"]]


def test_inference_rows_reuse_one_trained_run_and_pass_their_eval_settings(toy, tmp_path, monkeypatch):
    import baku.eval.runner as runner

    seen = []

    def fake_eval(run_dir, out=None, **kw):  # the toy suite has no simulator: record what each row asks for
        seen.append((str(run_dir), kw.get("ensemble")))
        return {"mean": {"rate": 0.5, "ci95": [0.1, 0.9], "episodes": 2}, "success_rule": "any", "by_rule": {}}

    monkeypatch.setattr(runner, "evaluate_checkpoint", fake_eval)
    logs: list[str] = []
    res = run_group("inference", _base(toy), tmp_path, {"episodes": 2, "success": "any"}, log=logs.append)
    assert (tmp_path / "inference-0").exists() and not (tmp_path / "inference-1").exists()
    assert [r["run"] for r in res["rows"]] == [str(tmp_path / "inference-0")] * 3
    assert [e for _, e in seen] == ["exp", "open_loop", "first"]
    assert sum("trained for an earlier row" in line for line in logs) == 2


def test_lever_rows_train_with_their_overrides(toy, tmp_path):
    res = run_group("augment", _base(toy), tmp_path, None, log=lambda *_: None)
    cfgs = [json.loads((tmp_path / f"augment-{i}" / "config.json").read_text()) for i in range(2)]
    assert [c["data"]["augment"] for c in cfgs] == ["none", "shift"]
    assert "success per train hour" in (tmp_path / "ablation_augment.md").read_text()
    assert len(res["rows"]) == 2


def test_loss_rows_train_the_squared_and_the_absolute_error(toy, tmp_path):
    # one step: the logged loss (a mean over the log window) is that step's, beside its mse (and l1)
    run_group("loss", apply_overrides(_base(toy), ["train.steps=1"]), tmp_path, None, log=lambda *_: None)
    rows = []
    for i, want in enumerate(["mse", "l1"]):
        assert json.loads((tmp_path / f"loss-{i}" / "config.json").read_text())["model"]["mlp_loss"] == want
        log = [json.loads(line) for line in (tmp_path / f"loss-{i}" / "log.jsonl").read_text().splitlines()]
        rows.append([r for r in log if "loss" in r and "mse" in r][-1])
    mse_row, l1_row = rows
    assert "l1" not in mse_row and abs(mse_row["loss"] - mse_row["mse"]) < 1e-6
    assert abs(l1_row["loss"] - l1_row["l1"]) < 1e-6 and abs(l1_row["loss"] - l1_row["mse"]) > 1e-4
