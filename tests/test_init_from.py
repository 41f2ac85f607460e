"""Pre-train -> fine-tune (``train.init_from``): what loads, what is re-initialized and why, what comes from
the new data, what the run records, and that ``--resume`` continues from the run's own weights.

The source is a tiny run on the toy dataset (1 camera, 2-d actions, proprio width 2, two "push" tasks).
The fine-tune data is a different robot: 2 cameras, 3-d actions, proprio width 3, other instructions.
"""

from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pytest
import torch

from baku.cli import main as cli
from baku.config import ConfigError, apply_overrides, preset
from baku.data.store import DatasetWriter, Episode
from baku.data.synthetic import make_toy_dataset, render_block
from baku.models.text import embed
from baku.train.build import build
from baku.train.checkpoint import MODEL_FILE, load_weights, read_meta, resolve
from baku.train import rng
from baku.train.init_from import init_from
from baku.train.loop import train

from conftest import TINY

NEW_INSTR = ["stack the red cube on the plate", "open the top drawer"]
BASE = [*TINY, "data.val_fraction=0", "train.threads=1", "train.precision=fp32"]


def _other_robot(path, cameras=("agentview", "wrist"), action_dim=3, proprio_dim=3, size=32):
    rng = np.random.default_rng(1)
    with DatasetWriter(path, meta={"suite": "synthetic", "fps": 10}) as w:
        for i, instr in enumerate(NEW_INSTR):
            for _ in range(3):
                T = 12
                x = rng.uniform(0.2, 0.8, T)
                w.add(Episode(actions=(rng.normal(size=(T, action_dim)) * 3 + 5).astype(np.float32),
                              instruction=instr, task=f"task{i}",
                              images={c: render_block(x, size) for c in cameras},
                              proprio=(rng.normal(size=(T, proprio_dim)) * 2 - 1).astype(np.float32)))
    return str(path)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    root = tmp_path_factory.mktemp("init_src")
    data = make_toy_dataset(root / "toy", episodes_per_task=3, length=(10, 14))
    cfg = apply_overrides(preset("tiny"), [f"data.path={data}", f"train.out_dir={root}", "train.run_name=src",
                                           "train.steps=3", *BASE])
    return train(cfg), data


@pytest.fixture(scope="module")
def new_data(tmp_path_factory):
    return _other_robot(tmp_path_factory.mktemp("init_new") / "robot")


def _cfg(data, *extra):
    return apply_overrides(preset("tiny"), [f"data.path={data}", *BASE, *extra])


def _build(cfg):
    rng.seed_all(cfg.train.seed)  # as the trainer seeds before building: the same fresh init each time
    return build(cfg)


def test_loads_matching_weights_and_reinitializes_the_rest(source, new_data):
    run, _ = source
    src = load_weights(run)
    model = _build(_cfg(new_data, f"train.init_from={run}")).model
    fresh = _build(_cfg(new_data)).model.state_dict()
    report = init_from(model, model.cfg, run)
    own = model.state_dict()
    # The shared encoder (now fed 2 cameras), language projector, trunk blocks and action token load.
    for prefix in ("encoders.0.", "lang_proj.", "trunk.blocks.", "action_token"):
        keys = [k for k in report.loaded if k.startswith(prefix)]
        assert keys, prefix
        for k in keys:
            assert torch.equal(own[k], src[k]), k
        assert any(not torch.equal(fresh[k], src[k]) for k in keys), prefix  # a fresh init is not the source
    # The head of another action dimension: re-initialized, this run's fresh init, not the source's.
    assert own["head.net.4.weight"].shape[0] == 3 * model.chunk != src["head.net.4.weight"].shape[0]
    head_keys = [k for k in own if k.startswith("head.")]
    assert all("action dimension 2 in the source, 3 here" in report.reinitialized[k] for k in head_keys)
    assert all(torch.equal(own[k], fresh[k]) for k in head_keys)
    assert not torch.equal(own["head.net.0.weight"], src["head.net.0.weight"])  # same shape, still not loaded
    # Proprio of another width, and the position table of a longer token sequence (2 cameras): re-initialized.
    proprio = [k for k in own if k.startswith("proprio_proj.")]  # the whole projector, biases too
    assert all("proprio width 2 in the source, 3 here" in report.reinitialized[k] for k in proprio)
    assert "token sequence differs" in report.reinitialized["trunk.wpe.weight"]
    assert set(report.loaded).isdisjoint(report.reinitialized)
    assert "re-initialized head.*" in report.summary()


def test_new_instructions_and_statistics_come_from_the_new_data(source, new_data):
    run, _ = source
    built = _build(_cfg(new_data, f"train.init_from={run}"))
    model = built.model
    src = load_weights(run)
    report = init_from(model, model.cfg, run)
    assert model.spec.instructions == NEW_INSTR and "instr_emb" in report.from_data
    np.testing.assert_allclose(model.instr_emb.numpy(), embed(NEW_INSTR), atol=1e-6)
    assert model.instr_emb.shape == (2, 384) and not torch.allclose(model.instr_emb, src["instr_emb"])
    a = built.store.stats["actions"]
    np.testing.assert_allclose(model.normalizer.actions_offset.numpy(),
                               (np.array(a["max"]) + np.array(a["min"])) / 2, rtol=1e-5)
    assert model.normalizer.actions_offset.shape != src["normalizer.actions_offset"].shape
    assert built.meta["stats"] == built.store.stats


def test_same_robot_loads_the_head_too(source):
    run, data = source
    src = load_weights(run)
    other = make_toy_dataset(source[0].parent / "toy2", episodes_per_task=2, length=(10, 12), seed=5)
    model = _build(_cfg(other, f"train.init_from={run}")).model
    report = init_from(model, model.cfg, run)
    assert not report.reinitialized
    own = model.state_dict()
    assert all(torch.equal(own[k], src[k]) for k in own if k.startswith("head."))
    # Statistics are still the new data's (another seed: other action ranges).
    assert not torch.equal(own["normalizer.actions_offset"], src["normalizer.actions_offset"])


def test_a_loaded_fitted_head_keeps_its_bins(source, tmp_path):
    """BeT: the head loads with its k-means bins and is not re-fitted (its offsets belong to those bins)."""
    _, data = source
    bet = ["model.head=bet", "model.bet_bins=4", "model.bet_kmeans_iters=5", f"train.out_dir={tmp_path}"]
    src_run = train(_cfg(data, *bet, "train.run_name=bet", "train.steps=2"))
    other = make_toy_dataset(tmp_path / "toy3", episodes_per_task=2, length=(10, 12), seed=7)
    model = _build(_cfg(other, *bet, f"train.init_from={src_run}")).model
    assert model.head.needs_fit()
    report = init_from(model, model.cfg, src_run)
    assert not report.reinitialized and not model.head.needs_fit()
    assert torch.equal(model.head.centers, load_weights(src_run)["head.centers"])


def test_architecture_mismatch_is_an_error_unless_not_strict(source, new_data):
    run, _ = source
    model = _build(_cfg(new_data, "model.hidden_dim=32", f"train.init_from={run}")).model
    with pytest.raises(ConfigError, match=r"model.hidden_dim=64 in the source checkpoint .* model.hidden_dim=32"):
        init_from(model, model.cfg, run)
    report = init_from(model, model.cfg, run, strict=False)
    src, own = load_weights(run), model.state_dict()
    assert all(torch.equal(own[k], src[k]) for k in own if k.startswith("encoders."))
    assert "train.init_strict=false" in report.reinitialized["trunk.blocks.0.attn.c_attn.weight"]
    assert any("model.hidden_dim" in n for n in report.notes)
    with pytest.raises(ConfigError, match="train.init_from=.*no such file"):
        train(_cfg(new_data, f"train.init_from={run}/nowhere", f"train.out_dir={run.parent}"))


def test_the_run_records_its_source_and_resume_does_not_reload(source, new_data, tmp_path, capsys):
    run, _ = source
    src_copy = shutil.copytree(run, tmp_path / "pretrained")  # removed before the resume
    ck_file = resolve(src_copy) / MODEL_FILE
    over = [f"train.init_from={src_copy}", f"train.out_dir={tmp_path}", "train.steps=4", "train.save_every=2"]
    straight = train(_cfg(new_data, *over, "train.run_name=straight"))
    meta = read_meta(straight)
    rec = meta["init_from"]
    assert rec["source"] == str(resolve(src_copy).resolve()) and rec["step"] == 3
    assert rec["sha256"] == hashlib.sha256(ck_file.read_bytes()).hexdigest()
    assert "encoders.0.stem.0.weight" in rec["loaded"] and "head.net.4.weight" in rec["reinitialized"]
    assert json.loads((straight / "init_from.json").read_text()) == rec
    assert json.loads((straight / "config.json").read_text())["train"]["init_from"] == str(src_copy)
    assert cli(["info", str(straight)]) == 0
    assert f"initialized from {rec['source']} (step 3" in capsys.readouterr().out

    paused = train(_cfg(new_data, *over, "train.run_name=paused"), max_steps=2)
    shutil.rmtree(src_copy)  # a resume that tried to load init_from again would fail here
    resumed = train(_cfg(new_data, *over, "train.run_name=paused"), resume=paused)
    assert read_meta(resumed)["step"] == 4 and read_meta(resumed)["init_from"] == rec
    assert cli(["train", "--resume", str(paused), f"train.init_from={straight}"]) == 2  # refused, names the key
    a, b = load_weights(straight), load_weights(resumed)
    for k in a:  # exact resume: the fine-tune continued from its own step-2 weights, not the source's
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6, msg=k)
