"""HDF5 import robustness: every demo of every file is checked before writing; errors name file, demo
and key; a corrupt compressed chunk is a one-line error; a failed append leaves the dataset as it was."""

from __future__ import annotations

import json

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")

from baku.data import DatasetError, EpisodeStore  # noqa: E402
from baku.data.formats.robomimic_hdf5 import Hdf5Options, import_hdf5  # noqa: E402

A = "KITCHEN_SCENE1_open_the_drawer_demo.hdf5"
B = "KITCHEN_SCENE2_close_the_drawer_demo.hdf5"
OPTS = dict(progress=False)


def write(path, lengths=(5, 5, 5), size=8, gripper=2, seed=0, compress=False, edit=None):
    """A LIBERO-layout file; ``edit(demo_index, group)`` damages one demo after it is written."""
    rng = np.random.default_rng(seed)
    kw = dict(compression="gzip", chunks=True) if compress else {}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": path.stem.split("_", 2)[-1]})
        for i, T in enumerate(lengths):
            g = data.create_group(f"demo_{i}")
            g.create_dataset("actions", data=rng.uniform(-1, 1, (T, 7)), **kw)
            g.create_dataset("states", data=rng.normal(size=(T, 11)), **kw)
            o = g.create_group("obs")
            for key in ("agentview_rgb", "eye_in_hand_rgb"):
                o.create_dataset(key, data=rng.integers(0, 255, (T, size, size, 3), dtype=np.uint8),
                                 **(dict(compression="gzip", chunks=(1, size, size, 3)) if compress else {}))
            o.create_dataset("joint_states", data=rng.normal(size=(T, 7)), **kw)
            o.create_dataset("gripper_states", data=rng.normal(size=(T, gripper)), **kw)
            if edit:
                edit(i, g)


def replace(demo: int, key: str, arr: np.ndarray):
    """An ``edit`` for ``write``: demo ``demo`` gets ``arr`` as ``key``."""
    def edit(i, g):
        if i == demo:
            del g[key]
            g[key] = arr
    return edit


def corrupt_chunk(path, dataset: str, chunk: int = 0) -> None:
    """Overwrite one gzip chunk of ``dataset`` in place: reading it then fails inside HDF5's filter."""
    with h5py.File(path, "r") as f:
        info = f[dataset].id.get_chunk_info(chunk)
    with open(path, "r+b") as fh:
        fh.seek(info.byte_offset)
        fh.write(b"\xff" * info.size)


def assert_nothing_written(out):
    assert not out.exists() and not out.with_name(out.name + ".partial").exists()


def test_later_demo_of_a_later_file_without_actions(tmp_path):
    write(tmp_path / A)
    write(tmp_path / B, edit=lambda i, g: i == 2 and g.__delitem__("actions"))
    with pytest.raises(DatasetError, match=rf"{B}/demo_2: key 'actions' is missing \(keys: \['obs', 'states'\]\)"):
        import_hdf5(tmp_path, tmp_path / "out", Hdf5Options(**OPTS))
    assert_nothing_written(tmp_path / "out")


@pytest.mark.parametrize("key,rows", [("obs/joint_states", 4), ("obs/agentview_rgb", 6)])
def test_mismatched_lengths_name_the_key(tmp_path, key, rows):
    shape = (rows, 8, 8, 3) if key.endswith("rgb") else (rows, 7)
    write(tmp_path / A, edit=replace(1, key, np.zeros(shape, np.uint8 if key.endswith("rgb") else np.float64)))
    with pytest.raises(DatasetError, match=rf"{A}/demo_1: key '{key}' has {rows} (rows|frames), 'actions' has 5"):
        import_hdf5(tmp_path / A, tmp_path / "out", Hdf5Options(**OPTS))
    assert_nothing_written(tmp_path / "out")


def test_states_length_mismatch_when_imported_as_state(tmp_path):
    write(tmp_path / A, edit=replace(2, "states", np.zeros((3, 11))))
    with pytest.raises(DatasetError, match=rf"{A}/demo_2: key 'states' has 3 rows, 'actions' has 5"):
        import_hdf5(tmp_path / A, tmp_path / "out", Hdf5Options(state=["states"], **OPTS))
    import_hdf5(tmp_path / A, tmp_path / "ok", Hdf5Options(**OPTS))  # states unused: fine


def test_widths_differing_across_files_and_demos(tmp_path):
    write(tmp_path / A)
    write(tmp_path / B, gripper=1)
    with pytest.raises(DatasetError, match=rf"{B}/demo_0: key 'obs/gripper_states' has shape \[T, 1\] but "
                                           rf".*{A}/demo_0 has \[T, 2\]"):
        import_hdf5(tmp_path, tmp_path / "out", Hdf5Options(**OPTS))
    (tmp_path / B).unlink()
    write(tmp_path / A, edit=replace(2, "states", np.zeros((5, 12))))
    with pytest.raises(DatasetError, match=rf"{A}/demo_2: key 'states' has shape \[T, 12\] but .*{A}/demo_0 "
                                           r"has \[T, 11\]"):
        import_hdf5(tmp_path, tmp_path / "out", Hdf5Options(state=["states"], **OPTS))
    assert_nothing_written(tmp_path / "out")


def test_image_sizes_differing_need_image_size(tmp_path):
    write(tmp_path / A)
    write(tmp_path / B, size=12)
    with pytest.raises(DatasetError, match=rf"{B}/demo_0: key 'obs/agentview_rgb' has shape \[T, 12, 12, 3\].*"
                                           r"pass --image-size N"):
        import_hdf5(tmp_path, tmp_path / "out", Hdf5Options(**OPTS))
    import_hdf5(tmp_path, tmp_path / "out", Hdf5Options(image_size=8, **OPTS))
    assert EpisodeStore(tmp_path / "out").keys["images.agentview"]["shape"] == [8, 8, 3]


def test_image_key_of_the_wrong_kind(tmp_path):
    write(tmp_path / A, edit=replace(1, "obs/eye_in_hand_rgb", np.zeros((5, 8, 8))))
    with pytest.raises(DatasetError, match=rf"{A}/demo_1: key 'obs/eye_in_hand_rgb' has shape \(5, 8, 8\) and dtype "
                                           r"float64; expected uint8 images"):
        import_hdf5(tmp_path / A, tmp_path / "out", Hdf5Options(**OPTS))


def test_corrupt_chunk_is_one_line_naming_file_demo_key(tmp_path, capsys):
    from baku.cli import main

    write(tmp_path / A, compress=True)
    corrupt_chunk(tmp_path / A, "data/demo_2/obs/agentview_rgb", chunk=1)
    with pytest.raises(DatasetError, match=rf"{A}/demo_2: key 'obs/agentview_rgb' could not be read \(.*\); "
                                           "the file is damaged"):
        import_hdf5(tmp_path / A, tmp_path / "out", Hdf5Options(**OPTS))
    assert main(["import", "libero", str(tmp_path / A), "--out", str(tmp_path / "cli")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "demo_2: key 'obs/agentview_rgb' could not be read" in err[0], err
    assert "Traceback" not in "".join(err)


def test_failed_append_leaves_the_dataset_as_it_was(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    write(src / A, seed=1)
    out = tmp_path / "out"
    import_hdf5(src, out, Hdf5Options(**OPTS))
    files = ("index.json", "meta.json", "stats.json")
    before = {f: (out / f).read_text() for f in files}
    first = EpisodeStore(out)
    # A new file whose first demos are fine and whose last one has a corrupt actions chunk.
    write(src / B, lengths=(6, 7, 8), seed=2, compress=True)
    corrupt_chunk(src / B, "data/demo_2/actions")
    with pytest.raises(DatasetError, match=rf"{B}/demo_2: key 'actions' could not be read"):
        import_hdf5(src, out, Hdf5Options(**OPTS))
    after = EpisodeStore(out)
    assert {f: (out / f).read_text() for f in files} == before  # episodes, tasks_info and statistics
    assert len(after) == len(first) == 3 and after.stats == first.stats
    assert sorted(p.name for p in (out / "episodes").iterdir()) == ["000000", "000001", "000002"]
    for i in range(3):
        np.testing.assert_array_equal(after.episode(i).actions, first.episode(i).actions)
    # Repaired source: the append now goes through, and the statistics cover every episode.
    write(src / B, lengths=(6, 7, 8), seed=2)
    assert import_hdf5(src, out, Hdf5Options(**OPTS))["written"] == 3
    final = EpisodeStore(out)
    assert len(final) == 6 and final.stats != first.stats
    assert sorted(final.info["tasks_info"]) == ["KITCHEN_SCENE1_open_the_drawer", "KITCHEN_SCENE2_close_the_drawer"]
