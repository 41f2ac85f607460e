"""The DMC experts that ship with baku: each is the file its manifest records (checksum, task, widths), a
shipped expert reaches its recorded return on two fresh seeds, and a changed, mislabelled or missing
expert is refused with the file or tasks named."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from baku.experts import expert_files as ef
from baku.suites.dmc_tasks import TASKS

MANIFEST = json.loads((ef.SHIPPED_DIR / ef.MANIFEST).read_text()) if (ef.SHIPPED_DIR / ef.MANIFEST).is_file() else {}


def test_every_shipped_expert_is_the_file_its_manifest_records():
    assert "cartpole_swingup" in MANIFEST  # the suite's fast task ships
    for task, meta in MANIFEST.items():
        path = ef.SHIPPED_DIR / meta["file"]
        assert meta["task"] == task and (meta["state_dim"], meta["action_dim"]) == TASKS[task][2:4]
        assert ef.sha256(path) == meta["sha256"], path
        assert meta["command"].startswith("baku experts dmc") and meta["env_steps"] <= meta["budget"]
    assert (ef.SHIPPED_DIR / "LICENSE").read_text().count("MIT") >= 1


@pytest.mark.parametrize("seed", [0, 1])
def test_a_shipped_expert_reaches_its_recorded_return(seed):
    """cartpole_swingup's shipped actor, one full episode (500 policy steps) from a demonstration seed."""
    pytest.importorskip("dm_control")
    from baku.suites import get_suite
    from baku.suites.base import demo_seed

    env = get_suite("dmc").make_env("cartpole_swingup")
    expert = ef.load_expert(ef.SHIPPED, "cartpole_swingup")
    env.reset(demo_seed(seed))
    total, widths = 0.0, set()
    for _ in range(500):
        a = np.asarray(expert(env.true_state))
        widths.add(a.shape)
        total += env.step(a)[2]["reward"]
    env.close()
    assert widths == {(TASKS["cartpole_swingup"][3],)}
    recorded = MANIFEST["cartpole_swingup"]["return"]
    assert total == pytest.approx(recorded, rel=0.05), (total, recorded)


@pytest.fixture
def shipped_copy(tmp_path, monkeypatch):
    dest = tmp_path / "dmc"
    shutil.copytree(ef.SHIPPED_DIR, dest)
    monkeypatch.setattr(ef, "SHIPPED_DIR", dest)
    return dest


def test_a_changed_expert_file_is_refused_by_name(shipped_copy):
    path = shipped_copy / MANIFEST["cartpole_swingup"]["file"]
    raw = bytearray(path.read_bytes())
    raw[-1] ^= 0x01  # one bit of one weight
    path.write_bytes(bytes(raw))
    with pytest.raises(ef.ExpertFileError, match=f"{path}.*checksum does not match"):
        ef.load_expert(ef.SHIPPED, "cartpole_swingup")


def test_an_expert_for_another_task_or_width_is_refused(shipped_copy, tmp_path):
    manifest = json.loads((shipped_copy / ef.MANIFEST).read_text())
    manifest["cartpole_swingup"]["task"] = "cartpole_balance"
    (shipped_copy / ef.MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(ef.ExpertFileError, match="for task 'cartpole_balance', not 'cartpole_swingup'"):
        ef.load_expert(ef.SHIPPED, "cartpole_swingup")
    # a trained folder whose record claims other widths than the suite's task
    folder = tmp_path / "experts" / "cartpole_swingup"
    folder.mkdir(parents=True)
    shutil.copyfile(shipped_copy / "cartpole_swingup.safetensors", folder / "expert.safetensors")
    meta = {**MANIFEST["cartpole_swingup"], "state_dim": 6}
    (folder / "expert.json").write_text(json.dumps(meta))
    with pytest.raises(ef.ExpertFileError, match=r"widths \(6, 1\) differ from the suite's \(5, 1\)"):
        ef.load_expert(tmp_path / "experts", "cartpole_swingup")


def test_missing_experts_are_listed_with_how_to_train_them(tmp_path):
    with pytest.raises(ef.ExpertFileError) as e:
        ef.check_experts(tmp_path, ["walker_walk", "hopper_stand"])
    msg = str(e.value)
    assert "2 of 2 tasks" in msg and f"baku experts dmc --tasks walker_walk,hopper_stand --out {tmp_path}" in msg
    unshipped = [t for t in ["hopper_stand", "walker_run", "quadruped_run"] if t not in MANIFEST]
    if unshipped:
        with pytest.raises(ef.ExpertFileError, match=f"baku ships no expert for {unshipped[0]}"):
            ef.check_experts(ef.SHIPPED, ["cartpole_swingup", unshipped[0]])


def test_ship_records_what_collect_loads(tmp_path):
    """A trained folder shipped into a new place loads from there with the same record and checksum."""
    folder = tmp_path / "trained" / "cartpole_swingup"
    folder.mkdir(parents=True)
    shutil.copyfile(ef.SHIPPED_DIR / "cartpole_swingup.safetensors", folder / "expert.safetensors")
    meta = {k: MANIFEST["cartpole_swingup"][k] for k in ("task", "state_dim", "action_dim", "hidden", "return",
                                                          "env_steps", "budget", "train_s")}
    (folder / "expert.json").write_text(json.dumps({**meta, "sha256": ef.sha256(folder / "expert.safetensors")}))
    out = ef.ship(tmp_path / "trained", ["cartpole_swingup"], "baku experts dmc --tasks cartpole_swingup",
                  dest=tmp_path / "dest", demos_return={"cartpole_swingup": 797.5})
    assert out["cartpole_swingup"]["demos_return"] == 797.5
    assert out["cartpole_swingup"]["sha256"] == MANIFEST["cartpole_swingup"]["sha256"]
