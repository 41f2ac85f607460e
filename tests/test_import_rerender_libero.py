"""``baku import libero --align rerender`` and ``shift`` on a file made by the real LIBERO simulator the way
LIBERO's scripts/create_dataset.py makes one (obs after each action, states before it).

One demo of 3 steps at 32 px; creates real LIBERO envs, so run it under the machine lock
(``flock /tmp/baku-heavy.lock``). Skipped when the simulator is not installed.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason='LIBERO simulator not installed (pip install -e ".[libero]")')
h5py = pytest.importorskip("h5py")

from baku.data import EpisodeStore  # noqa: E402
from baku.data.formats.robomimic_hdf5 import Hdf5Options, import_hdf5  # noqa: E402
from baku.suites import get_suite  # noqa: E402

SIZE, STEPS = 32, 3
ACTION = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.9, -1.0])  # a fast yaw: the wrist joint moves visibly each step


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A one-demo file in the official layout, plus what the live env showed before each action."""
    suite = get_suite("libero")
    task = suite.task("libero_10:0")
    env = suite.make_env(task.name, image_size=SIZE)
    try:
        obs = env.reset(seed=0)
        states, before, after = [], [], []
        for _ in range(STEPS):
            states.append(env._env.get_sim_state().astype(np.float64))  # exact, as LIBERO records it
            before.append(obs)
            obs, _, _ = env.step(ACTION)
            after.append(obs)
        rendered = [env.observe_state(st) for st in states]  # what --align rerender must produce
    finally:
        env.close()
    path = tmp_path_factory.mktemp("libero") / f"{task.name}_demo.hdf5"
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": task.instruction})
        g = data.create_group("demo_0")
        g["actions"] = np.repeat(ACTION[None], STEPS, axis=0)
        g["states"] = np.stack(states)
        o = g.create_group("obs")
        # LIBERO stores the renderer's buffer (upside down); the suite's observations are upright.
        o["agentview_rgb"] = np.stack([a["images"]["agentview"][::-1] for a in after])
        o["eye_in_hand_rgb"] = np.stack([a["images"]["eye_in_hand"][::-1] for a in after])
        o["joint_states"] = np.stack([a["proprio"][:7] for a in after])
        o["gripper_states"] = np.stack([a["proprio"][7:] for a in after])
    return path, before, after, rendered


def _max_err(got: np.ndarray, obs: list[dict], key: str) -> float:
    return float(np.abs(got - np.stack([o[key] for o in obs])).max())


def test_rerender_gives_the_observation_before_each_action(recorded, tmp_path):
    path, before, after, rendered = recorded
    import_hdf5(path, tmp_path / "out", Hdf5Options(align="rerender", state=["states"], progress=False))
    s = EpisodeStore(tmp_path / "out")
    assert s.info["import"]["align"] == "rerender" and list(s.lengths) == [STEPS]
    ep = s.episode(0)
    np.testing.assert_allclose(ep.proprio, np.stack([r["proprio"] for r in rendered]), atol=1e-6)
    for cam in ("agentview", "eye_in_hand"):
        want = np.stack([r["images"][cam] for r in rendered]).astype(int)
        assert np.abs(ep.images[cam].astype(int) - want).mean() < 0.5  # states[t] rendered upright
    # The live observation before each action, not the one after it. (robosuite samples its
    # observables during the step, so the live proprio lags the final state a little.)
    assert _max_err(ep.proprio, before, "proprio") < 0.2 * _max_err(ep.proprio, after, "proprio")


def test_shift_pairs_each_action_with_the_observation_before_it(recorded, tmp_path):
    path, before, after, _ = recorded
    import_hdf5(path, tmp_path / "shift", Hdf5Options(progress=False))
    ep = EpisodeStore(tmp_path / "shift").episode(0)
    assert len(ep.actions) == STEPS - 1
    # obs[t-1] is what the env returned before action t: exactly the live observation then.
    np.testing.assert_allclose(ep.proprio, np.stack([b["proprio"] for b in before[1:]]), atol=1e-6)
    live = np.stack([b["images"]["agentview"] for b in before[1:]])
    np.testing.assert_array_equal(ep.images["agentview"], live)  # flipped back upright
