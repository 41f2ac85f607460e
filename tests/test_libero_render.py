"""LIBERO render settings (``baku.suites.libero_render``): ``benchmark`` keeps LIBERO's frames pixel for pixel,
``lowpoly`` changes frames but not physics, datasets record their setting, evaluation refuses another one.

The checksums below were computed with LIBERO's own render path (robosuite's ``hard_reset`` model reload, every
frame rendered) before baku's savings existed: LIBERO-10 task 0 at 32 px, init states 3 then 5 (two resets: the
second reuses the kept model and render context), three steps of ACTIONS after each.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np
import pytest

from baku.suites.base import SuiteError

sys.path.insert(0, str(Path(__file__).parent))
BENCHMARK_FRAMES = "05526fa269f07bd31ddeb81cdce8da6a6b4940ab8e982fcf9512673f317a5b39"
STATES = "ef8949d57c807b9fdfc212023f992116db8a3f35ad53d770585981722b9c649c"
ACTIONS = [np.array([0.6, -0.4, 0.5, 0.2, 0.0, 0.3, 1.0]), np.array([-0.3, 0.5, -0.2, 0.0, 0.4, -0.5, -1.0])]


def _rollout(render: str | None) -> tuple[str, str, dict]:
    pytest.importorskip("libero.libero", reason='LIBERO simulator not installed (pip install -e ".[libero]")')
    from baku.suites import get_suite

    env = get_suite("libero").make_env("libero_10:0", image_size=32, **({} if render is None else {"render": render}))
    frames, states = hashlib.sha256(), hashlib.sha256()
    try:
        for seed in (3, 5):
            obs = env.reset(seed)
            for i in range(4):
                for cam in ("agentview", "eye_in_hand"):
                    frames.update(obs["images"][cam].tobytes())
                states.update(obs["state"].tobytes())
                if i < 3:
                    obs = env.step(ACTIONS[i % 2])[0]
        info = {"setting": env.render_setting, "compiles": env._render.compiles, "changes": env._render.changes}
    finally:
        env.close()
    return frames.hexdigest(), states.hexdigest(), info


def test_benchmark_is_the_default_and_keeps_libero_frames():
    frames, states, info = _rollout(None)
    assert info["setting"] == "benchmark" and info["changes"] == {}
    assert info["compiles"] == 1  # the second reset reused the compiled model
    assert frames == BENCHMARK_FRAMES and states == STATES


def test_lowpoly_changes_frames_not_physics():
    frames, states, info = _rollout("lowpoly")
    assert info["setting"] == "lowpoly" and info["changes"]["faces_after"] < info["changes"]["faces_before"] / 4
    assert frames != BENCHMARK_FRAMES
    assert states == STATES  # same sim states after the same actions


def test_a_bad_setting_names_the_valid_ones():
    from baku.suites.libero_render import check_setting

    with pytest.raises(SuiteError, match="benchmark, fast, lowpoly"):
        check_setting("default")
    assert check_setting(None) == "benchmark"


def test_import_records_the_files_render_setting(tmp_path):
    h5py = pytest.importorskip("h5py")
    from baku.data import DatasetError, EpisodeStore
    from baku.data.formats.robomimic_hdf5 import Hdf5Options, import_hdf5
    from test_import_align import NAME, write_timed

    official, ours = tmp_path / "official", tmp_path / "ours"
    official.mkdir(), ours.mkdir()
    write_timed(official / NAME)
    write_timed(ours / NAME)
    with h5py.File(ours / NAME, "a") as f:
        f["data"].attrs["baku_render"] = "lowpoly"
    opts = Hdf5Options(progress=False)
    import_hdf5(official, tmp_path / "a", opts)
    import_hdf5(ours, tmp_path / "b", opts)
    assert EpisodeStore(tmp_path / "a").info["render"] == "benchmark"
    assert EpisodeStore(tmp_path / "b").info["render"] == "lowpoly"
    with pytest.raises(DatasetError, match="lowpoly.*benchmark|benchmark.*lowpoly"):
        import_hdf5(official, tmp_path / "b", opts)  # appending benchmark frames to a lowpoly dataset


def test_eval_refuses_another_render_setting_than_the_datasets():
    from baku.eval.plan import EvalConfig, render_setting

    class Libero:  # what render_setting reads from the LIBERO suite
        name, render_settings, default_render = "libero", ("benchmark", "fast", "lowpoly"), "benchmark"

    assert render_setting(Libero, {}, EvalConfig()) == "benchmark"  # an imported official dataset
    assert render_setting(Libero, {"render": "lowpoly"}, EvalConfig()) == "lowpoly"
    with pytest.raises(SuiteError, match="'lowpoly'.*--render-mismatch|benchmark.*lowpoly"):
        render_setting(Libero, {"render": "lowpoly"}, EvalConfig(render="benchmark"))
    assert render_setting(Libero, {"render": "lowpoly"}, EvalConfig(render="benchmark", render_mismatch=True)) \
        == "benchmark"
    with pytest.raises(SuiteError, match="benchmark, fast, lowpoly"):
        render_setting(Libero, {}, EvalConfig(render="default"))
