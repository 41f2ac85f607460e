"""LIBERO / robomimic HDF5 import: values, instructions, orientation, proprio, resume, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")

from baku.data import DatasetError, EpisodeStore  # noqa: E402
from baku.data.formats.robomimic_hdf5 import Hdf5Options, import_hdf5, instruction_from_filename  # noqa: E402

LIBERO_NAME = "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5"


def upright(T: int, size: int = 16, seed: int = 0) -> np.ndarray:
    """Frames whose top rows are bright and bottom rows dark, plus noise: orientation is checkable."""
    rng = np.random.default_rng(seed)
    rows = np.linspace(250, 0, size)[None, :, None, None]
    base = np.broadcast_to(rows, (T, size, size, 3))
    return np.clip(base + rng.integers(0, 5, (T, size, size, 3)), 0, 255).astype(np.uint8)


def write_libero(path, demos=(6, 4), instruction="put the black bowl on the plate", problem_info=True, size=16):
    """A file in LIBERO's layout: images stored upside down (OpenGL), as LIBERO's create_dataset.py does."""
    rng = np.random.default_rng(1)
    truth = {}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Libero_Kitchen_Tabletop_Manipulation", "type": 1})
        if problem_info:
            data.attrs["problem_info"] = json.dumps({"problem_name": "libero_kitchen", "domain_name": "robosuite",
                                                     "language_instruction": instruction})
        data.attrs["num_demos"] = len(demos)
        data.attrs["total"] = sum(demos)
        for i, T in enumerate(demos):
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = T
            act = rng.uniform(-1, 1, (T, 7))
            g["actions"] = act
            g["states"] = rng.normal(size=(T, 47))
            g["rewards"] = np.zeros(T)
            g["dones"] = np.r_[np.zeros(T - 1), 1]
            ag, eih = upright(T, size, seed=i), upright(T, size, seed=10 + i)
            o = g.create_group("obs")
            o["agentview_rgb"] = ag[:, ::-1]
            o["eye_in_hand_rgb"] = eih[:, ::-1]
            js, gs = rng.normal(size=(T, 7)), rng.normal(size=(T, 2))
            o["joint_states"], o["gripper_states"] = js, gs
            o["ee_pos"], o["ee_ori"] = rng.normal(size=(T, 3)), rng.normal(size=(T, 3))
            truth[f"demo_{i}"] = {"actions": act, "agentview": ag, "eye_in_hand": eih, "proprio": np.c_[js, gs]}
    return truth


def test_libero_file_values_orientation_proprio(tmp_path):
    truth = write_libero(tmp_path / LIBERO_NAME)
    summary = import_hdf5(tmp_path / LIBERO_NAME, tmp_path / "out", Hdf5Options(progress=False))
    assert summary["written"] == 2
    s = EpisodeStore(tmp_path / "out")
    assert s.cameras == ["agentview", "eye_in_hand"] and s.dim("proprio") == 9 and "state" not in s.keys
    assert s.instructions == ["put the black bowl on the plate"]
    assert s.tasks == ["KITCHEN_SCENE1_put_the_black_bowl_on_the_plate"]
    assert s.info["fps"] == 20 and s.info["suite"] == "libero"
    for i, name in enumerate(["demo_0", "demo_1"]):
        ep, t = s.episode(i), truth[name]
        assert ep.meta == {"source_file": LIBERO_NAME, "source_demo": name}
        # --align shift (LIBERO's default): actions[t] with obs[t-1]; tests/test_import_align.py checks the timing
        np.testing.assert_allclose(ep.actions, t["actions"][1:], rtol=1e-6)
        np.testing.assert_allclose(ep.proprio, t["proprio"][:-1], rtol=1e-6)  # joint_states then gripper_states
        np.testing.assert_array_equal(ep.images["agentview"], t["agentview"][:-1])  # flipped back upright
        np.testing.assert_array_equal(ep.images["eye_in_hand"], t["eye_in_hand"][:-1])
        assert ep.images["agentview"][:, 0].mean() > ep.images["agentview"][:, -1].mean() + 100  # top is bright


def test_options_cameras_flip_resize_state_instruction(tmp_path):
    write_libero(tmp_path / LIBERO_NAME, problem_info=False)
    opts = Hdf5Options(cameras={"agentview_rgb": "front"}, proprio=["ee_pos"], state=["states"], flip="none",
                       image_size=8, progress=False)
    import_hdf5(tmp_path / LIBERO_NAME, tmp_path / "out", opts)
    s = EpisodeStore(tmp_path / "out")
    assert s.cameras == ["front"] and s.dim("proprio") == 3 and s.dim("state") == 47
    assert s.keys["images.front"]["shape"] == [8, 8, 3]
    img = s.read(0, "images.front")
    assert img[:, -1].mean() > img[:, 0].mean() + 100  # no flip: still upside down
    assert s.instructions == ["put the black bowl on the plate"]  # from the file name (no problem_info)


def test_instruction_from_filename():
    from pathlib import Path

    assert instruction_from_filename(Path(LIBERO_NAME)) == "put the black bowl on the plate"
    assert instruction_from_filename(Path("LIVING_ROOM_SCENE2_pick_up_the_book_demo.hdf5")) == "pick up the book"
    assert instruction_from_filename(Path("pick_up_the_alphabet_soup_demo.hdf5")) == "pick up the alphabet soup"


def test_folder_import_resumes_without_duplicates(tmp_path, monkeypatch):
    src = tmp_path / "libero_90"
    src.mkdir()
    write_libero(src / LIBERO_NAME, demos=(5, 6, 7))
    write_libero(src / "STUDY_SCENE1_pick_up_the_book_demo.hdf5", demos=(4, 5), instruction="pick up the book")
    import baku.data.store as store

    real_add, calls = store.DatasetWriter.add, {"n": 0}

    def flaky_add(self, ep):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt  # killed mid-import
        return real_add(self, ep)

    monkeypatch.setattr(store.DatasetWriter, "add", flaky_add)
    with pytest.raises(KeyboardInterrupt):
        import_hdf5(src, tmp_path / "out", Hdf5Options(progress=False))
    with pytest.raises(DatasetError, match="incomplete"):
        EpisodeStore(tmp_path / "out")
    monkeypatch.setattr(store.DatasetWriter, "add", real_add)
    summary = import_hdf5(src, tmp_path / "out", Hdf5Options(progress=False))
    assert summary["skipped"] == 3 and summary["written"] == 2
    s = EpisodeStore(tmp_path / "out")
    pairs = [(e["meta"]["source_file"], e["meta"]["source_demo"]) for e in s.episodes]
    assert len(pairs) == 5 == len(set(pairs))
    assert set(s.instructions) == {"put the black bowl on the plate", "pick up the book"}
    again = import_hdf5(src, tmp_path / "out", Hdf5Options(progress=False))  # idempotent
    assert again["written"] == 0 and len(EpisodeStore(tmp_path / "out")) == 5
    with pytest.raises(DatasetError, match="other options"):
        import_hdf5(src, tmp_path / "out", Hdf5Options(image_size=8, progress=False))


def test_robomimic_layout(tmp_path):
    rng = np.random.default_rng(0)
    with h5py.File(tmp_path / "image.hdf5", "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "PickPlaceCan", "type": 1, "env_kwargs": {}})
        for i in range(3):
            o = data.create_group(f"demo_{i}/obs")
            data[f"demo_{i}/actions"] = rng.uniform(-1, 1, (5, 7))
            for cam in ("agentview", "robot0_eye_in_hand"):
                o[f"{cam}_image"] = upright(5, 8, seed=i)
            o["robot0_eef_pos"], o["robot0_eef_quat"] = rng.normal(size=(5, 3)), rng.normal(size=(5, 4))
            o["robot0_gripper_qpos"] = rng.normal(size=(5, 2))
        f["mask/train"] = np.array([b"demo_0", b"demo_2"])
    import_hdf5(tmp_path / "image.hdf5", tmp_path / "out",
                Hdf5Options(preset="robomimic", filter_key="train", progress=False))
    s = EpisodeStore(tmp_path / "out")
    assert s.cameras == ["agentview", "robot0_eye_in_hand"] and s.dim("proprio") == 9 and len(s) == 2
    assert [e["meta"]["source_demo"] for e in s.episodes] == ["demo_0", "demo_2"]
    assert s.instructions == ["pick place can"]
    np.testing.assert_array_equal(s.read(0, "images.agentview"), upright(5, 8, seed=0))  # no flip for robomimic


def test_bad_input_messages(tmp_path):
    write_libero(tmp_path / LIBERO_NAME)
    with pytest.raises(DatasetError, match=r"image key 'wrist_rgb'.*valid image keys: agentview_rgb, eye_in_hand_rgb"):
        import_hdf5(tmp_path / LIBERO_NAME, tmp_path / "o1",
                    Hdf5Options(cameras={"wrist_rgb": "wrist"}, progress=False))
    with pytest.raises(DatasetError, match=r"low-dim key 'joint_pos'.*ee_ori, ee_pos, gripper_states, joint_states"):
        import_hdf5(tmp_path / LIBERO_NAME, tmp_path / "o2", Hdf5Options(proprio=["joint_pos"], progress=False))
    (tmp_path / "notes.hdf5").write_text("not an hdf5 file")
    with pytest.raises(DatasetError, match="notes.hdf5: not a readable HDF5 file"):
        import_hdf5(tmp_path / "notes.hdf5", tmp_path / "o3")
    with h5py.File(tmp_path / "noact.hdf5", "w") as f:
        f["data/demo_0/obs/agentview_rgb"] = np.zeros((3, 4, 4, 3), np.uint8)
    with pytest.raises(DatasetError, match="demo_0: key 'actions' is missing"):
        import_hdf5(tmp_path / "noact.hdf5", tmp_path / "o4")
    with h5py.File(tmp_path / "flat.hdf5", "w") as f:
        f["actions"] = np.zeros((3, 2))
    with pytest.raises(DatasetError, match="no 'data' group"):
        import_hdf5(tmp_path / "flat.hdf5", tmp_path / "o5")
    with pytest.raises(DatasetError, match="no such file"):
        import_hdf5(tmp_path / "missing", tmp_path / "o6")
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o1.partial").exists()  # checked before writing


def test_cli_import_libero(tmp_path, capsys):
    from baku.cli import main

    write_libero(tmp_path / LIBERO_NAME)
    assert main(["import", "libero", str(tmp_path), "--out", str(tmp_path / "out"), "--image-size", "8"]) == 0
    assert "2 episodes (2 imported now, 0 already there)" in capsys.readouterr().out
    assert EpisodeStore(tmp_path / "out").keys["images.agentview"]["shape"] == [8, 8, 3]
    assert main(["import", "libero", str(tmp_path), "--out", str(tmp_path / "o2"), "--cameras", "front_rgb"]) == 2
    assert "valid image keys: agentview_rgb, eye_in_hand_rgb" in capsys.readouterr().err
