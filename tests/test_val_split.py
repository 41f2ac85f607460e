"""Validation hold-out: none by default (every demonstration trains), a fraction or named episodes on request."""

from __future__ import annotations

import json

import pytest

from baku.cli import main as cli
from baku.config import ConfigError, DataConfig, apply_overrides, preset
from baku.data.store import DatasetError, EpisodeStore
from baku.train.build import build
from baku.train.checkpoint import read_meta
from baku.train.loop import train

from conftest import TINY

PER_TASK = 12  # conftest's toy dataset: 2 tasks x 12 episodes, left = 0-11, right = 12-23


def _build(data, *overrides, name="metaworld"):
    extra = ["model.image_size=32"] if name == "metaworld" else []
    return build(apply_overrides(preset(name), [f"data.path={data}", *extra, *overrides]), embed_text=False)


def test_default_trains_on_every_demonstration(toy_dataset, tmp_path):
    assert DataConfig().val_fraction == 0 and DataConfig().val_episodes == []
    for name in ("metaworld", "libero", "dmc", "xarm"):
        assert preset(name).data.val_fraction == 0 and not preset(name).data.val_episodes, name
    b = _build(toy_dataset)
    assert b.train_sampler.episodes.tolist() == list(range(2 * PER_TASK)) and b.val_sampler is None
    # A run without a validation split trains, checkpoints and never logs val_loss.
    run = train(apply_overrides(preset("tiny"), [f"data.path={toy_dataset}", f"train.out_dir={tmp_path}",
                                                 "train.run_name=all", "train.steps=3", "data.val_fraction=0",
                                                 "train.val_every=1", *TINY]))
    ds = read_meta(run)["dataset"]
    assert ds["train_episodes"] == 2 * PER_TASK and ds["train_episode_ids"] == list(range(2 * PER_TASK))
    assert ds["val_episodes"] == 0 and ds["val_episode_ids"] == []
    assert not any("val_loss" in json.loads(line) for line in open(run / "log.jsonl"))


def test_fraction_holds_out_per_task(toy_dataset):
    b = _build(toy_dataset, "data.val_fraction=0.25")
    train_ids, val_ids = b.train_sampler.episodes.tolist(), b.val_sampler.episodes.tolist()
    assert not set(train_ids) & set(val_ids) and sorted(train_ids + val_ids) == list(range(2 * PER_TASK))
    assert sum(i < PER_TASK for i in val_ids) == 3 and sum(i >= PER_TASK for i in val_ids) == 3
    assert b.meta["dataset"]["val_episode_ids"] == val_ids and b.meta["dataset"]["train_episode_ids"] == train_ids
    # Seeded: the same split again, another one with another train.seed.
    assert _build(toy_dataset, "data.val_fraction=0.25").val_sampler.episodes.tolist() == val_ids
    assert _build(toy_dataset, "data.val_fraction=0.25", "train.seed=1").val_sampler.episodes.tolist() != val_ids


def test_named_episodes_are_held_out_and_never_trained_on(toy_dataset, tmp_path):
    b = _build(toy_dataset, "data.val_episodes=17,3")
    assert b.val_sampler.episodes.tolist() == [3, 17]
    assert b.train_sampler.episodes.tolist() == [i for i in range(2 * PER_TASK) if i not in (3, 17)]
    # max_episodes_per_task caps what remains for training, after the hold-out.
    b = _build(toy_dataset, "data.val_episodes=0", "data.max_episodes_per_task=4")
    assert b.train_sampler.episodes.tolist() == [1, 2, 3, 4, 12, 13, 14, 15]
    assert b.val_sampler.episodes.tolist() == [0]
    # Through the CLI: the run validates on them and the checkpoint says so.
    assert cli(["train", "tiny", f"data.path={toy_dataset}", f"train.out_dir={tmp_path}", "train.run_name=named",
                "train.steps=2", "data.val_fraction=0", "data.val_episodes=5", *TINY]) == 0
    ds = read_meta(tmp_path / "named")["dataset"]
    assert ds["val_episode_ids"] == [5] and 5 not in ds["train_episode_ids"] and ds["train_episodes"] == 23
    log = [json.loads(line) for line in open(tmp_path / "named" / "log.jsonl")]
    assert "val_loss" in log[-1]


def test_bad_hold_outs_get_clear_errors(toy_dataset, tmp_path, capsys):
    with pytest.raises(DatasetError, match=r"data.val_episodes: episode 24 is not in .* 24 episodes, 0-23"):
        _build(toy_dataset, "data.val_episodes=3,24")
    with pytest.raises(ConfigError, match=r"data.val_episodes: episode indices are >= 0, got \[-2\]"):
        _build(toy_dataset, "data.val_episodes=-2")
    with pytest.raises(ConfigError, match="data.val_episodes: 'x' is not a valid int"):
        _build(toy_dataset, "data.val_episodes=3,x")
    with pytest.raises(ConfigError, match="data.val_episodes and data.val_fraction"):
        _build(toy_dataset, "data.val_episodes=3", "data.val_fraction=0.1")
    every = ",".join(str(i) for i in range(len(EpisodeStore(toy_dataset))))
    with pytest.raises(DatasetError, match="holds out all 24 episodes"):
        _build(toy_dataset, f"data.val_episodes={every}")
    assert cli(["train", "tiny", f"data.path={toy_dataset}", f"train.out_dir={tmp_path}", "data.val_fraction=0",
                "data.val_episodes=99"]) == 2
    err = capsys.readouterr().err
    assert "baku train: error: data.val_episodes: episode 99 is not in" in err and "Traceback" not in err
