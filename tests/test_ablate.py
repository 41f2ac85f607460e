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
