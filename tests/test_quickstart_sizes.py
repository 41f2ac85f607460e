"""README's Quickstart on data of any image size: the ``tiny`` preset takes the dataset's size
(``model.image_size=0``), on synthetic two-camera data at 64 and 128 px and on imported LIBERO and LeRobot
folders; other presets keep their paper sizes and say how to match the data."""

from __future__ import annotations

import json

import numpy as np
import pytest

from baku.cli import main as cli
from baku.config import ConfigError, apply_overrides, preset
from baku.data.store import DatasetError, DatasetWriter, Episode, EpisodeStore
from baku.data.synthetic import make_toy_dataset
from baku.eval.runner import checkpoint_suite
from baku.policy import ObservationError, Policy
from baku.train.build import build
from baku.train.checkpoint import read_meta

QUICK = ["train.steps=2", "train.batch_size=4", "train.progress=false", "train.threads=1", "data.val_fraction=0"]


def _train_tiny(data, out, name) -> dict:
    """`baku train tiny data.path=D` as the Quickstart runs it (a couple of steps); the run's config.json."""
    assert cli(["train", "tiny", f"data.path={data}", f"train.out_dir={out}", f"train.run_name={name}", *QUICK]) == 0
    return json.loads((out / name / "config.json").read_text())


@pytest.mark.parametrize("size", [64, 128])
def test_tiny_takes_the_dataset_image_size(size, tmp_path):
    cams = ("agentview", "eye_in_hand")  # two cameras, as LIBERO
    data = make_toy_dataset(tmp_path / "toy", episodes_per_task=2, image_size=size, length=(8, 10), cameras=cams)
    cfg = _train_tiny(data, tmp_path, "run")
    assert cfg["model"]["image_size"] == size  # resolved from the data, recorded
    meta = read_meta(tmp_path / "run")
    assert meta["spec"]["image_size"] == size and meta["config"]["model"]["image_size"] == size
    pol = Policy.from_checkpoint(tmp_path / "run")
    pol.reset(num_envs=1)
    obs = {"images": {c: np.zeros((1, size, size, 3), np.uint8) for c in cams},
           "proprio": np.zeros((1, 2), np.float32), "instruction": ["push the block to the left"]}
    assert pol.act(obs).shape == (1, 2)
    with pytest.raises(ObservationError, match=f"{size}x{size}"):
        pol.act({**obs, "images": {c: np.zeros((1, 32, 32, 3), np.uint8) for c in cams}})


def test_tiny_on_imported_libero_and_lerobot(tmp_path):
    h5py = pytest.importorskip("h5py")  # noqa: F841
    from test_formats_hdf5 import LIBERO_NAME, write_libero

    (tmp_path / "libero").mkdir()
    write_libero(tmp_path / "libero" / LIBERO_NAME, demos=(8, 7), size=48)
    assert cli(["import", "libero", str(tmp_path / "libero"), "--out", str(tmp_path / "l10")]) == 0
    assert EpisodeStore(tmp_path / "l10").keys["images.agentview"]["shape"] == [48, 48, 3]
    assert _train_tiny(tmp_path / "l10", tmp_path, "libero")["model"]["image_size"] == 48
    assert checkpoint_suite(Policy.from_checkpoint(tmp_path / "libero"))[0] == "libero"  # baku eval's suite

    pytest.importorskip("pyarrow")
    from test_formats_lerobot import write_lerobot_v3

    write_lerobot_v3(tmp_path / "lr", lengths=(6, 5, 7))  # 16 x 16 PNG frames
    assert cli(["import", "lerobot", str(tmp_path / "lr"), "--out", str(tmp_path / "from-lr")]) == 0
    assert _train_tiny(tmp_path / "from-lr", tmp_path, "lerobot")["model"]["image_size"] == 16


def _store(path, sizes: dict[str, tuple[int, int]]):
    with DatasetWriter(path, meta={"suite": "custom"}) as w:
        for _ in range(2):
            w.add(Episode(actions=np.random.default_rng(0).normal(size=(6, 2)).astype(np.float32),
                          instruction="do it", images={c: np.zeros((6, h, w_, 3), np.uint8)
                                                       for c, (h, w_) in sizes.items()}))
    return str(path)


def test_sizes_that_do_not_fit_say_what_to_do(tmp_path):
    paper = apply_overrides(preset("libero"), [f"data.path={_store(tmp_path / 'a', {'front': (64, 64)})}"])
    with pytest.raises(DatasetError, match=r"images are 64x64 but model.image_size=128; set model.image_size=64 "
                                           r"\(or 0: the dataset's size\)"):
        build(paper, embed_text=False)
    assert paper.model.image_size == 128  # the paper presets keep their size
    mixed = apply_overrides(preset("tiny"), [f"data.path={_store(tmp_path / 'b', {'a': (32, 32), 'b': (64, 64)})}"])
    with pytest.raises(DatasetError, match=r"camera 'b' has 64x64 images, 'a' 32x32"):
        build(mixed, embed_text=False)
    wide = apply_overrides(preset("tiny"), [f"data.path={_store(tmp_path / 'c', {'a': (32, 48)})}"])
    with pytest.raises(DatasetError, match="32x48; the model takes square images: re-import with --image-size"):
        build(wide, embed_text=False)
    small = apply_overrides(preset("tiny"), [f"data.path={_store(tmp_path / 'd', {'a': (8, 8)})}"])
    with pytest.raises(DatasetError, match="must be >= 16"):
        build(small, embed_text=False)
    with pytest.raises(ConfigError, match="model.image_size=8: use 0"):
        apply_overrides(preset("tiny"), ["model.image_size=8"])
