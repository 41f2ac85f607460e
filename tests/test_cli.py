"""The command line end to end on tiny data: synth -> train -> info -> act, resume, and bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def baku(*args, check=True):
    r = subprocess.run([sys.executable, "-m", "baku", *map(str, args)], capture_output=True, text=True, env=ENV,
                       timeout=600)
    if check:
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    return r


def test_synth_train_info_act(tmp_path):
    data = tmp_path / "toy"
    baku("synth", data, "--episodes-per-task", 4)
    out = baku("info", data).stdout
    assert "episodes 8" in out and "push the block to the left" in out and "images.front" in out
    run = tmp_path / "runs" / "r"
    baku("train", "tiny", f"data.path={data}", f"train.out_dir={tmp_path / 'runs'}", "train.run_name=r",
         "train.steps=6", "train.save_every=3", "train.progress=false")
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["train"]["steps"] == 6 and cfg["data"]["path"] == str(data)
    assert (run / "log.jsonl").exists() and list((run / "tb").iterdir())
    info = baku("info", run).stdout
    assert "step 6" in info and "parameters:" in info and "push the block to the right" in info
    act = json.loads(baku("act", run, "--dataset", data, "--steps", 5, "--json").stdout.strip().splitlines()[-1])
    assert act["steps"] == 5 and len(act["first_actions"][0]) == 2
    # Extend the same run by resuming it with a larger budget.
    baku("train", "--resume", run, "train.steps=9")
    assert "step 9" in baku("info", run).stdout


def test_bad_input_gets_one_line_errors(tmp_path):
    r = baku("train", "tiny", "data.path=/nonexistent", check=False)
    assert r.returncode == 2 and "not a baku dataset" in r.stderr and "Traceback" not in r.stderr
    r = baku("train", "tiny", "train.stepz=3", check=False)
    assert r.returncode == 2 and "unknown config key 'train.stepz'" in r.stderr
    r = baku("train", "tiny", "train.steps=lots", check=False)
    assert r.returncode == 2 and "train.steps: 'lots' is not a valid int" in r.stderr
    r = baku("train", "nopreset", check=False)
    assert r.returncode == 2 and "unknown preset 'nopreset'" in r.stderr
    r = baku("info", tmp_path, check=False)
    assert r.returncode == 2 and "not a baku checkpoint" in r.stderr


def test_presets_follow_the_paper_table():
    from baku.config import preset

    expect = {"metaworld": (84, 10, 600_000, 64, 35), "libero": (128, 10, 600_000, 64, 50),
              "dmc": (None, 3, 2_000_000, 128, 500), "xarm": (128, 20, 200_000, 64, 15)}
    for name, (size, q, steps, batch, demos) in expect.items():
        c = preset(name)
        assert (c.data.chunk, c.train.steps, c.train.batch_size, c.demos_per_task) == (q, steps, batch, demos)
        assert size is None or c.model.image_size == size
        assert c.train.lr == 1e-4 and c.train.weight_decay == 1e-4
        assert (c.model.n_layer, c.model.n_head, c.model.hidden_dim) == (8, 4, 256)
    assert preset("dmc").data.obs == "state"
