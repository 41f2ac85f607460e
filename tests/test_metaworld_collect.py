"""Scripted-expert collection into a dataset store (real Meta-World, small images), resume, metadata."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("metaworld")

from baku.data.store import EpisodeStore  # noqa: E402
from baku.suites.base import DEMO_SEEDS  # noqa: E402
from baku.suites.collect import CollectConfig, collect  # noqa: E402

TASKS = "drawer-close,button-press-topdown"


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("mw") / "demos"
    summary = collect(CollectConfig(tasks=TASKS, demos=2, image_size=32, out=str(out), tail=2), progress=False)
    return out, summary


def test_collect_writes_a_valid_store(small_dataset):
    out, summary = small_dataset
    ds = EpisodeStore(out)
    assert len(ds) == 4 and summary["episodes"] == 4
    assert ds.cameras == ["pixels"]
    assert ds.keys["images.pixels"] == {"dtype": "uint8", "shape": [32, 32, 3]}
    assert ds.keys["actions"]["shape"] == [4] and ds.keys["proprio"]["shape"] == [4]
    assert ds.keys["state"]["shape"] == [39]
    assert ds.tasks == ["drawer-close-v3", "button-press-topdown-v3"]
    assert ds.instructions == ["close the drawer", "press the button from the top"]
    info = ds.info
    assert info["suite"] == "metaworld" and info["render"] == "fast" and info["image_size"] == 32
    assert info["tasks_info"]["drawer-close-v3"]["camera"] == "corner"
    assert set(info["expert"]) == {"drawer-close-v3", "button-press-topdown-v3"}
    assert all(0 < e["success_rate"] <= 1 for e in info["expert"].values())
    ep = ds.episode(0)
    assert ep.images["pixels"].dtype == np.uint8 and ep.images["pixels"].std() > 5  # not a blank frame
    assert np.abs(ep.actions).max() <= 1.0
    # Episodes end a couple of steps after the first success.
    assert ep.meta["success_step"] + 1 < len(ep.actions) <= ep.meta["success_step"] + 3
    assert ds.stats is not None and "actions" in ds.stats


def test_collect_resumes_without_repeating_seeds(small_dataset):
    out, _ = small_dataset
    summary = collect(CollectConfig(tasks=TASKS, demos=3, image_size=32, out=str(out), tail=2), progress=False)
    ds = EpisodeStore(out)
    assert len(ds) == 6 and summary["frames"] > 0
    for task in ds.tasks:
        seeds = [e["meta"]["seed"] for e in ds.episodes if e["task"] == task]
        assert len(seeds) == 3 and len(set(seeds)) == 3
        assert all(s in DEMO_SEEDS for s in seeds)


def test_collect_refuses_other_settings(small_dataset):
    from baku.suites.base import SuiteError

    out, _ = small_dataset
    with pytest.raises(SuiteError, match="render"):
        collect(CollectConfig(tasks=TASKS, demos=3, image_size=32, out=str(out), tail=2, render="default"),
                progress=False)


def test_collect_resumes_an_interrupted_partial(tmp_path):
    """A .partial dataset (killed run) continues where it stopped."""
    from baku.data.store import DatasetWriter

    out = tmp_path / "d"
    cfg = CollectConfig(tasks="reach", demos=1, image_size=16, out=str(out), tail=0)
    collect(cfg, progress=False)
    # Simulate an interruption: move the finished dataset back to .partial.
    out.rename(out.with_name("d.partial"))
    (out.with_name("d.partial") / "stats.json").unlink()
    assert len(DatasetWriter(out)) == 1
    collect(CollectConfig(tasks="reach", demos=2, image_size=16, out=str(out), tail=0), progress=False)
    ds = EpisodeStore(out)
    assert [e["meta"]["seed"] for e in ds.episodes] == [0, 1]
