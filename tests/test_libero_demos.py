"""`baku collect libero`: demonstrations in LIBERO's official layout, on the real simulator.

The expert here is this module's ``LiberoExpert`` (passed as the collection's expert module): its actions
encode the step index, it records what every env step returned, and it makes the env report success after
``SUCCESS_AT`` steps. Each env costs seconds to build and a reset ~5 s, so the tests share one collection
(2 demos of one task at 24 px) and keep the others to a few attempts.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason='LIBERO simulator not installed (pip install -e ".[libero]")')
h5py = pytest.importorskip("h5py")

from baku.data import DatasetError, EpisodeStore  # noqa: E402
from baku.data.formats.robomimic_hdf5 import Hdf5Options, import_hdf5  # noqa: E402
from baku.suites import SuiteError  # noqa: E402
from baku.suites import libero_demos as ld  # noqa: E402
from baku.suites.libero import init_states  # noqa: E402

TASK = "libero_spatial:0"
SIZE = 24
SUCCESS_AT = 8  # the env reports success from the 8th step on
EXPERT = __name__


class LiberoExpert:
    """Moves by (t/1000, 0, 0, ...) at step t; ``ATTEMPTS`` keeps, per attempt, the start state and what each
    ``env.step`` returned; ``INTERRUPT_AT``: raise KeyboardInterrupt when that attempt (0-based, per process)
    starts; ``GIVE_UP``: set ``failure`` at once."""

    ATTEMPTS: list[dict] = []
    INTERRUPT_AT: int | None = None
    GIVE_UP = False

    def __init__(self, env):
        self.env, self.failure, self.t = env, None, 0
        raw, inner = env._env.env, env._env
        raw._check_success = lambda: self.t >= SUCCESS_AT  # an instance attribute: the class keeps its own
        step = inner.step

        def recording_step(a):
            out = step(a)
            obs = out[0]
            self.ATTEMPTS[-1]["seen"].append({"joint": obs["robot0_joint_pos"].copy(),
                                              "grip": obs["robot0_gripper_qpos"].copy(),
                                              "agentview": obs["agentview_image"].copy()})
            return out

        inner.step = recording_step

    def reset(self) -> None:
        if self.INTERRUPT_AT is not None and len(self.ATTEMPTS) == self.INTERRUPT_AT:
            raise KeyboardInterrupt
        self.t, self.failure = 0, ("told to" if self.GIVE_UP else None)
        self.ATTEMPTS.append({"start": self.env._env.get_sim_state().copy(), "seen": []})

    def act(self) -> np.ndarray:
        a = np.zeros(7)
        a[0], a[6] = self.t / 1000, -1.0
        self.t += 1
        return a


UNSUPPORTED: dict[str, str] = {}


def plan_support(task: str) -> str | None:
    return UNSUPPORTED.get(task)


def _cfg(out, **kw) -> ld.LiberoCollectConfig:
    return ld.LiberoCollectConfig(**{"tasks": TASK, "demos": 2, "out": str(out), "image_size": SIZE,
                                     "expert": EXPERT, **kw})


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    out = tmp_path_factory.mktemp("libero_demos")
    LiberoExpert.ATTEMPTS = []
    summary = ld.collect_libero(_cfg(out), progress=False)
    return out, summary, list(LiberoExpert.ATTEMPTS)


def _file(out):
    files = sorted(out.glob("*_demo.hdf5"))
    assert len(files) == 1
    return files[0]


def test_layout_matches_create_dataset(collected):
    """Keys, dtypes, shapes and attrs as LIBERO's scripts/create_dataset.py writes them."""
    from robosuite.utils.transform_utils import quat2axisangle

    out, summary, _ = collected
    with h5py.File(_file(out), "r") as f:
        data = f["data"]
        for k in ("env_name", "problem_info", "macros_image_convention", "bddl_file_name", "bddl_file_content",
                  "env_args", "num_demos", "total"):
            assert k in data.attrs, k
        assert data.attrs["macros_image_convention"] == "opengl" and data.attrs["num_demos"] == 2
        info = json.loads(data.attrs["problem_info"])
        assert set(info) == {"problem_name", "domain_name", "language_instruction"}
        assert info["language_instruction"].startswith("pick up the black bowl")
        env_args = json.loads(data.attrs["env_args"])
        assert set(env_args) == {"type", "env_name", "problem_name", "bddl_file", "env_kwargs"}
        assert env_args["env_kwargs"]["camera_heights"] == SIZE and env_args["env_kwargs"]["control_freq"] == 20
        assert "(:goal" in data.attrs["bddl_file_content"]
        assert data.attrs["baku_starts"] == "sampled" and data.attrs["baku_render"] == "benchmark"
        assert sorted(data.keys()) == ["demo_0", "demo_1"]
        total = 0
        for name in ("demo_0", "demo_1"):
            d = data[name]
            T = d["actions"].shape[0]
            total += T
            assert sorted(d.keys()) == ["actions", "dones", "obs", "rewards", "robot_states", "states"]
            assert sorted(d["obs"].keys()) == ["agentview_rgb", "ee_ori", "ee_pos", "ee_states", "eye_in_hand_rgb",
                                               "gripper_states", "joint_states"]
            shapes = {"actions": (T, 7), "robot_states": (T, 9), "rewards": (T,), "dones": (T,),
                      "obs/agentview_rgb": (T, SIZE, SIZE, 3), "obs/eye_in_hand_rgb": (T, SIZE, SIZE, 3),
                      "obs/joint_states": (T, 7), "obs/gripper_states": (T, 2), "obs/ee_states": (T, 6),
                      "obs/ee_pos": (T, 3), "obs/ee_ori": (T, 3)}
            for k, shape in shapes.items():
                assert d[k].shape == shape, k
                want = np.uint8 if k in ("rewards", "dones") or k.endswith("_rgb") else np.float64
                assert d[k].dtype == want, (k, d[k].dtype)
            assert d["states"].dtype == np.float64
            assert d["states"].shape == (T, init_states(summary_task(summary)).shape[1])
            np.testing.assert_array_equal(d["rewards"][:], np.eye(T, dtype=np.uint8)[-1])
            np.testing.assert_array_equal(d["dones"][:], np.eye(T, dtype=np.uint8)[-1])
            assert d.attrs["num_samples"] == T
            np.testing.assert_array_equal(d.attrs["init_state"], d["states"][0])
            assert str(d.attrs["model_file"]).lstrip().startswith("<mujoco")
            ee, rs = d["obs/ee_states"][:], d["robot_states"][:]
            np.testing.assert_allclose(ee[:, :3], rs[:, 2:5])
            np.testing.assert_allclose(ee[:, 3:], np.stack([quat2axisangle(q) for q in rs[:, 5:9]]), atol=1e-9)
            np.testing.assert_array_equal(d["obs/ee_ori"][:], ee[:, 3:])
            np.testing.assert_array_equal(d["obs/gripper_states"][:], rs[:, :2])
            # ended as a teleoperated demo: first success, 10 held steps, one more; the first 5 not recorded
            assert d.attrs["baku_success_step"] == SUCCESS_AT - 1
            assert T == SUCCESS_AT + ld.HOLD_STEPS + 1 - 5
        assert data.attrs["total"] == total


def summary_task(summary) -> str:
    (task,) = summary["tasks"]
    return task


def test_import_pairs_each_action_with_the_observation_before_it(collected, tmp_path):
    """Actions encode their raw step index t; the imported frame and proprio at that step must be what the env
    returned after step t-1 (i.e. before action t)."""
    out, _, attempts = collected
    import_hdf5(out, tmp_path / "data", Hdf5Options(progress=False))
    store = EpisodeStore(tmp_path / "data")
    assert len(store) == 2
    for i in range(2):
        ep, seen = store.episode(i), attempts[i]["seen"]
        steps = np.rint(ep.actions[:, 0] * 1000).astype(int)
        np.testing.assert_array_equal(steps, np.arange(6, 6 + len(steps)))  # the first 5 + the shifted-out one
        for j, t in enumerate(steps):
            before = seen[t - 1]
            np.testing.assert_allclose(ep.proprio[j], np.concatenate([before["joint"], before["grip"]]), atol=1e-6)
            np.testing.assert_array_equal(ep.images["agentview"][j], before["agentview"][::-1])
        # and not the one after: the test can tell them apart
        assert not np.allclose(ep.proprio[1], np.concatenate([seen[steps[1]]["joint"], seen[steps[1]]["grip"]]),
                               atol=1e-6)


def test_starts_are_fresh_placements_disjoint_from_the_evaluation_states(collected):
    out, summary, attempts = collected
    task = summary_task(summary)
    init = init_states(task)
    names = ["akita_black_bowl_1", "akita_black_bowl_2", "cookies_1", "glazed_rim_porcelain_ramekin_1", "plate_1"]
    from baku.suites import get_suite

    env = get_suite("libero").make_env(task, image_size=8, images=False)
    try:
        m = env._env.env.sim.model
        cols = np.concatenate([1 + m.get_joint_qpos_addr(f"{n}_joint0")[0] + np.arange(3) for n in names])
    finally:
        env.close()
    for a in attempts:
        pos = a["start"][cols].reshape(-1, 3)
        nearest = np.linalg.norm(init[:, cols].reshape(50, -1, 3) - pos, axis=-1).max(axis=1).min()
        assert nearest > ld.START_TOL_M
    assert not np.allclose(attempts[0]["start"][cols], attempts[1]["start"][cols])  # two different placements
    with h5py.File(_file(out), "r") as f:
        for name in ("demo_0", "demo_1"):
            d = f["data"][name]
            assert d.attrs["baku_start_distance_m"] > ld.START_TOL_M and d.attrs["baku_start_draws"] >= 1
        assert [f["data"][n].attrs["baku_seed"] for n in ("demo_0", "demo_1")] == [0, 1]


def test_a_start_too_close_is_drawn_again_and_seeds_reproduce(monkeypatch):
    from baku.suites import get_suite

    env = get_suite("libero").make_env(TASK, image_size=8, images=False)
    try:
        _, a = ld.sample_start(env, 7)
        s7 = env._env.get_sim_state().copy()
        _, b = ld.sample_start(env, 7)
        np.testing.assert_array_equal(env._env.get_sim_state()[1:], s7[1:])  # same seed, same placement
        assert a == b
        monkeypatch.setattr(ld, "START_TOL_M", 10.0)  # every placement is "near" one of the 50
        monkeypatch.setattr(ld, "MAX_DRAWS", 2)
        with pytest.raises(SuiteError, match="2 placements from seed 7 were all within"):
            ld.sample_start(env, 7)
    finally:
        env.close()


def test_interrupted_collection_leaves_nothing_loadable_and_resumes(tmp_path):
    LiberoExpert.ATTEMPTS, LiberoExpert.INTERRUPT_AT = [], 1
    try:
        with pytest.raises(KeyboardInterrupt):
            ld.collect_libero(_cfg(tmp_path), progress=False)
    finally:
        LiberoExpert.INTERRUPT_AT = None
    (ld.task_dir(tmp_path, ld_tasks()[0]) / "demo_1.h5part.tmp").write_bytes(b"cut short")  # a killed write
    assert not list(tmp_path.glob("*.hdf5"))
    with pytest.raises(DatasetError, match="no .hdf5 files"):
        import_hdf5(tmp_path, tmp_path / "data", Hdf5Options(progress=False))
    LiberoExpert.ATTEMPTS = []
    summary = ld.collect_libero(_cfg(tmp_path), progress=False)
    assert len(LiberoExpert.ATTEMPTS) == 1  # attempt 0 was kept before the interruption: only attempt 1 ran
    (stats,) = summary["tasks"].values()
    assert stats["successes"] == 2 and stats["attempts"] == 2 and stats["status"] == "complete"
    assert not list(tmp_path.glob(".collect/*/*.h5part*"))
    with h5py.File(_file(tmp_path), "r") as f:
        assert [f["data"][n].attrs["baku_seed"] for n in ("demo_0", "demo_1")] == [0, 1]
    assert import_hdf5(tmp_path, tmp_path / "data", Hdf5Options(progress=False))["episodes"] == 2
    saved = json.loads((tmp_path / ld.SUMMARY).read_text())
    assert list(saved["tasks"].values())[0]["successes"] == 2
    # a settings mismatch on resume is refused, naming both values
    with pytest.raises(SuiteError, match=r"image_size: 24 there, 32 now"):
        ld.collect_libero(_cfg(tmp_path, image_size=32), progress=False)
    with pytest.raises(SuiteError, match=r"render: 'benchmark' there, 'fast' now"):
        ld.collect_libero(_cfg(tmp_path, render="fast"), progress=False)


def ld_tasks() -> list[str]:
    from baku.suites import get_suite

    return get_suite("libero").resolve_tasks(TASK)


def test_unsupported_and_over_budget_tasks_are_reported(tmp_path, monkeypatch, capsys):
    from baku.cli import main

    tasks = ld_tasks() + [ld_tasks_goal()]
    UNSUPPORTED[tasks[1]] = "predicate Turnon(flat_stove_1) is not planned"
    LiberoExpert.GIVE_UP, LiberoExpert.ATTEMPTS = True, []
    monkeypatch.setattr(ld, "DEFAULT_EXPERT", EXPERT)
    try:
        rc = main(["collect", "libero", "--tasks", ",".join(tasks), "--demos", "1", "--max-attempts", "1",
                   "--image-size", str(SIZE), "--out", str(tmp_path), "--no-progress"])
    finally:
        LiberoExpert.GIVE_UP = False
        UNSUPPORTED.clear()
    assert rc == 1
    printed = capsys.readouterr().out
    assert "Turnon(flat_stove_1)" in printed and "0/1 kept in 1 attempts" in printed
    saved = json.loads((tmp_path / ld.SUMMARY).read_text())["tasks"]
    assert saved[tasks[0]]["failures"] == {"expert gave up: told to": 1} and saved[tasks[0]]["attempts"] == 1
    assert saved[tasks[1]]["status"].startswith("unsupported: predicate Turnon")


def ld_tasks_goal() -> str:
    from baku.suites import get_suite

    return get_suite("libero").resolve_tasks("libero_goal:0")[0]


def test_help_shows_the_defaults(capsys):
    from baku.cli import main

    with pytest.raises(SystemExit):
        main(["collect", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "LIBERO: libero_spatial" in text and "LIBERO 50" in text and "LIBERO 128" in text
    assert "LIBERO 2 x demos + 10" in text and "benchmark (default" in text


def test_workers_collect_tasks_in_their_own_processes(tmp_path):
    """--workers 2: each task in a spawned process with its own env, writing its own file."""
    tasks = ld_tasks() + [ld_tasks_goal()]
    summary = ld.collect_libero(_cfg(tmp_path, tasks=tasks, demos=1, workers=2), progress=False)
    assert not summary["short"] and {s["successes"] for s in summary["tasks"].values()} == {1}
    assert sorted(p.name for p in tmp_path.glob("*_demo.hdf5")) == sorted(f"{t}_demo.hdf5" for t in tasks)
    assert import_hdf5(tmp_path, tmp_path / "data", Hdf5Options(progress=False))["episodes"] == 2
