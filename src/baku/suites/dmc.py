"""DeepMind Control (``dm_control`` 1.0.28, MuJoCo 3.3.0) as a baku suite: state-based locomotion.

Environment choices and why:

- **Tasks** (``baku.suites.dmc_tasks``): the paper's nine, named ``domain_task`` (``walker_walk``;
  ``walker-walk`` and ``walker walk`` are accepted), instruction = the task name in words as the
  authors' suite does (``"walker walk"``).
- **Action repeat 2** as the authors' suite (DrQ-v2's ``ActionRepeatWrapper``): one policy step
  applies its action for 2 dm_control steps and returns the sum of their rewards. Every task's
  episode is dm_control's 1000 env steps, i.e. ``horizon = 500`` policy steps, and the episode
  return (sum of per-step rewards, each in [0, 1]) is at most 1000.
- **Score.** DMC has no success: ``step`` returns ``success=False`` and ``info["reward"]``; the
  suite's ``metric = Metric.NORMALIZED_RETURN`` makes the evaluator report the normalized return (return / 1000)
  per task with a 95% t-interval and the suite mean (``baku.eval.stats.summarize_returns``).
- **Observation.** ``state`` = every key of dm_control's observation dict in its order, raveled
  (float32, the true width per task) and zero-padded to ``MAX_STATE_DIM`` (78); ``proprio`` is
  empty (the preset trains on ``data.obs=state``). Episodes record their true widths; see
  ``dmc_tasks`` for why padding instead of the reference's tiling.
- **Action.** float32[12] (``MAX_ACTION_DIM``) or the task's own width; a padded action is
  truncated to the task's width, clipped to [-1, 1] (every task's bounds) and applied.
- **Seeds.** ``reset(seed)`` reseeds the task's random state (``task._random``) before dm_control's
  reset, so the initial state is a function of the seed alone, whatever ran before.
- **No rendering** unless ``images=True`` (then ``pixels`` = camera 0, camera 2 for quadruped as
  DrQ-v2, at the policy's image size, baku's ``CameraRenderer``).
- **numpy 2.4** removed ``np.in1d``, which dm_control 1.0.28's quadruped still calls; baku patches
  that one method (``quadruped.Physics._get_sensor_names``) to ``np.isin``, same result.
"""

from __future__ import annotations

import os
import warnings
from typing import Any

import numpy as np

from baku.suites.base import Suite, SuiteEnv, SuiteError, TaskInfo, register
from baku.suites.metric import Metric
from baku.suites.dmc_tasks import (ACTION_REPEAT, HORIZON, MAX_ACTION_DIM, MAX_STATE_DIM, TASK_SETS, TASKS,
                                   canonical, instruction)

PACKAGES = "dm_control==1.0.28 mujoco==3.3.0"  # what the dmc extra brings
VIEW = "pixels"


def _import_dm_control():
    """dm_control's suite module, patched for numpy 2; SuiteError naming the extra when it is missing."""
    # dm_control picks its GL backend at import; without a display GLFW only warns. State use never renders.
    from baku.suites.render import setup_environment

    setup_environment()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from dm_control import suite
            from dm_control.suite import quadruped
    except ImportError as e:
        from baku.install import install_hint

        raise SuiteError(f"DeepMind Control is not installed ({e}); {install_hint('dmc')}  ({PACKAGES})") from None
    if not hasattr(np, "in1d") and not getattr(quadruped.Physics, "_baku_patched", False):
        def _get_sensor_names(self, *sensor_types):
            try:
                return self._sensor_types_to_names[sensor_types]
            except KeyError:
                ids = np.flatnonzero(np.isin(self.model.sensor_type, sensor_types))
                names = [self.model.id2name(i, "sensor") for i in ids]
                self._sensor_types_to_names[sensor_types] = names
                return names

        quadruped.Physics._get_sensor_names = _get_sensor_names
        quadruped.Physics._baku_patched = True
    return suite


def flatten_obs(observation: dict) -> np.ndarray:
    """dm_control's observation dict -> float32[S] (keys in their order, each raveled)."""
    return np.concatenate([np.asarray(v, dtype=np.float32).reshape(-1) for v in observation.values()])


def pad(x: np.ndarray, width: int) -> np.ndarray:
    """float32[..., d] -> float32[..., width] with zeros after the first d columns."""
    out = np.zeros((*x.shape[:-1], width), dtype=np.float32)
    out[..., : x.shape[-1]] = x
    return out


class DMCEnv(SuiteEnv):
    """One dm_control task with action repeat 2 and padded state/action (see the module docstring)."""

    def __init__(self, task: TaskInfo, image_size: int = 84, render: str = "fast", camera: str | None = None,
                 images: bool = False):
        suite = _import_dm_control()
        self.task, self.image_size = task, int(image_size)
        domain, name, self.state_dim, self.action_dim = TASKS[task.name]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._env = suite.load(domain, name, task_kwargs={"random": 0})
        self.cameras = [VIEW] if images else []
        self.camera = camera or task.camera
        self._renderer = None
        if images:
            from baku.suites.render import CameraRenderer, apply_render_setting

            model = self._env.physics.model.ptr
            apply_render_setting(model, render)
            cam = int(self.camera) if str(self.camera).isdigit() else self.camera
            self._renderer = CameraRenderer(model, self.image_size, flip=False)
            self._cam = model.camera(cam).name if isinstance(cam, int) else cam
        self._state: np.ndarray | None = None
        self.expert = None
        """A callable float32[S_true] -> float32[A_true] (an RL expert, ``baku.experts``) for ``expert_action``."""
        self.t = 0

    def _observe(self) -> dict[str, Any]:
        images = {}
        if self._renderer is not None:
            images[VIEW] = self._renderer.render(self._env.physics.data.ptr, self._cam)
        return {"images": images, "proprio": np.zeros(0, np.float32), "state": pad(self._state, MAX_STATE_DIM),
                "instruction": self.task.instruction}

    def reset(self, seed: int) -> dict[str, Any]:
        self._env.task._random = np.random.RandomState(int(seed) % (2 ** 32))
        ts = self._env.reset()
        self._state = flatten_obs(ts.observation)
        self.t = 0
        return self._observe()

    def true_action(self, action: np.ndarray) -> np.ndarray:
        """float32[A_true] or padded float32[12] -> the clipped float64[A_true] applied to the physics."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] not in (self.action_dim, MAX_ACTION_DIM):
            raise ValueError(f"DMC {self.task.name} takes {self.action_dim}-d actions (or {MAX_ACTION_DIM}-d padded), "
                             f"got shape {a.shape}")
        return np.clip(a[: self.action_dim], -1.0, 1.0)

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset(seed) before step()")
        if self.t >= HORIZON:
            raise RuntimeError(f"DMC episodes end at {HORIZON} policy steps ({HORIZON * ACTION_REPEAT} env steps)")
        a = self.true_action(action)
        reward, ts = 0.0, None
        for _ in range(ACTION_REPEAT):
            ts = self._env.step(a)
            reward += float(ts.reward or 0.0)
            if ts.last():
                break
        self._state = flatten_obs(ts.observation)
        self.t += 1
        return self._observe(), False, {"reward": reward, "action": pad(a.astype(np.float32), MAX_ACTION_DIM),
                                         "last": bool(ts.last())}

    @property
    def true_state(self) -> np.ndarray:
        """float32[S_true] of the current step (the expert's input)."""
        return self._state

    def expert_action(self) -> np.ndarray:
        if self.expert is None:
            raise SuiteError(f"DMC has no scripted expert: train one (baku experts dmc --tasks {self.task.name}) "
                             "and collect with --experts DIR")
        return pad(np.clip(np.asarray(self.expert(self._state), np.float32), -1, 1), MAX_ACTION_DIM)


class DMCSuite(Suite):
    name = "dmc"
    action_dim = MAX_ACTION_DIM
    action_meaning = [f"a{i} (zero-padded past the task's width)" for i in range(MAX_ACTION_DIM)]
    fps = 50.0  # nominal: control timesteps differ per domain (10-25 ms) x action repeat 2
    max_horizon = HORIZON
    default_episodes = 10
    metric = Metric.NORMALIZED_RETURN
    """The evaluator scores episodes by normalized return (return / ``return_scale``), not success."""
    return_scale = 1000.0
    state_dim = MAX_STATE_DIM
    rl_experts = True  # trained with ``baku experts dmc``
    padded_widths = True  # states to MAX_STATE_DIM, actions to MAX_ACTION_DIM
    collect_tasks = "paper"
    collect_demos = 500  # the paper's
    collect_images = False  # DMC policies run on states
    # Paper appendix, table "List of hyperparameters".
    preset = {"demos_per_task": collect_demos, "data.obs": "state", "data.chunk": 3, "train.steps": 2_000_000,
              "train.batch_size": 128}
    paper_column = 2

    def task_names(self) -> list[str]:
        return list(TASKS)

    def task_sets(self) -> dict[str, list[str]]:
        return {k: list(v) for k, v in TASK_SETS.items()}

    def canonical(self, name: str) -> str | None:
        return canonical(name)

    def task(self, name: str) -> TaskInfo:
        canon = canonical(name)
        if canon is None:
            raise SuiteError(f"unknown dmc task {name!r}. Valid tasks: {', '.join(self.task_names())}")
        camera = "2" if TASKS[canon][0] == "quadruped" else "0"
        return TaskInfo(name=canon, instruction=instruction(canon), camera=camera, horizon=HORIZON)

    def widths(self, name: str) -> tuple[int, int]:
        """(true state width, true action width) of a task."""
        t = TASKS[self.task(name).name]
        return t[2], t[3]

    def cameras_for(self, task: str) -> list[str]:
        self.task(task)
        return [VIEW]

    def make_env(self, task: str, image_size: int = 84, render: str = "fast", camera: str | None = None,
                 images: bool = False) -> DMCEnv:
        if images and not 8 <= int(image_size) <= 1024:
            raise SuiteError(f"image size {image_size} is out of range [8, 1024]")
        return DMCEnv(self.task(task), image_size=image_size, render=render, camera=camera, images=images)


os.environ.setdefault("MUJOCO_GL", "egl")  # before any dm_control import in this process
register("dmc", DMCSuite)
