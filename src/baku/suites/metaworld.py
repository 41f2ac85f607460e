"""Meta-World (``metaworld`` 3.x, v3 tasks) as a baku suite.

Environment choices and why:

- **Goal observable, random positions.** The scripted experts read the goal from
  obs[36:39], so demonstrations are generated with the goal in the state
  (``_partially_observable = False``; the pixel policy never sees the state). Object and
  goal positions are redrawn at every reset from the env's own seeded generator
  (``seeded_rand_vec``), so an episode's initial state is a function of its seed alone.
- **Camera per task** (``corner`` / ``corner3``, see ``metaworld_tasks``), rendered at the
  policy's image size and rotated 180 degrees to the physically correct view, stored
  under the image key ``pixels`` for every task.
- **Observations.** ``proprio`` = hand xyz + gripper opening (obs[0:4]); ``state`` = the
  full 39-d Meta-World observation (saved for state-based baselines).
- **Actions** are the 4-d [dx, dy, dz, gripper] in [-1, 1], clipped before being applied
  and recorded exactly as applied.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from baku.suites.base import Suite, SuiteEnv, SuiteError, TaskInfo, register
from baku.suites.metaworld_tasks import TASK_SETS, TASKS, check_table, policy_class_name
from baku.suites.render import RENDER_SETTINGS, CameraRenderer, apply_render_setting, import_mujoco

MAX_PATH_LENGTH = 500  # Meta-World truncates at 500 steps and raises when stepped past them
VIEW = "pixels"  # the image key of the third-person view, in datasets and observations
INSTALL_HINT = "pip install 'baku[metaworld]'  (metaworld==3.1.1 mujoco==3.3.0 packaging)"


def _import_metaworld():
    import_mujoco()  # backend checks first: metaworld imports mujoco
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from metaworld.env_dict import ALL_V3_ENVIRONMENTS
            import metaworld.policies as policies
    except ImportError as e:
        raise SuiteError(f"Meta-World is not installed ({e}); {INSTALL_HINT}") from None
    return ALL_V3_ENVIRONMENTS, policies


class MetaWorldEnv(SuiteEnv):
    """One goal-observable Meta-World v3 env with its own renderer and scripted expert."""

    def __init__(self, task: TaskInfo, image_size: int = 84, render: str = "fast", camera: str | None = None,
                 images: bool = True):
        envs, policies = _import_metaworld()
        if render not in RENDER_SETTINGS:
            raise SuiteError(f"unknown render setting {render!r}; choose one of {list(RENDER_SETTINGS)}")
        if not 8 <= int(image_size) <= 1024:
            raise SuiteError(f"image size {image_size} is out of range [8, 1024]")
        self.task, self.image_size, self.render_setting = task, int(image_size), render
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = envs[task.name]()
        env._partially_observable = False
        env.__dict__.pop("sawyer_observation_space", None)  # cached with the goal zeroed; recompute
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env._set_task_called = True
        self._env = env
        apply_render_setting(env.model, render)
        self.camera = camera or task.camera
        # One image key for every task, whatever physical camera renders it: a multi-task
        # dataset needs the same keys in every episode (the camera is in the metadata).
        self.cameras = [VIEW] if images else []
        mujoco = import_mujoco()
        if mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, self.camera) < 0:
            names = [env.model.camera(i).name for i in range(env.model.ncam)]
            raise SuiteError(f"Meta-World task {task.name}: camera {self.camera!r} does not exist; cameras: "
                             f"{', '.join(names)}")
        # State-only use (state policies, state datasets) skips the renderer: ~20x faster.
        self._renderer = CameraRenderer(env.model, self.image_size) if images else None
        self._expert = getattr(policies, policy_class_name(task.name[:-3]))()
        self._obs: np.ndarray | None = None
        self.t = 0

    def _observe(self) -> dict[str, Any]:
        o = self._obs
        images = {VIEW: self._renderer.render(self._env.data, self.camera)} if self._renderer is not None else {}
        return {"images": images,
                "proprio": o[:4].astype(np.float32), "state": o.astype(np.float32),
                "instruction": self.task.instruction}

    def reset(self, seed: int) -> dict[str, Any]:
        self._env.seed(int(seed))
        self._obs, _ = self._env.reset()
        self.t = 0
        return self._observe()

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], bool, dict[str, Any]]:
        if self._obs is None:
            raise RuntimeError("call reset(seed) before step()")
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1.0, 1.0)
        if a.shape != (4,):
            raise ValueError(f"Meta-World actions are 4-d [dx, dy, dz, gripper], got shape {a.shape}")
        if self.t >= MAX_PATH_LENGTH:
            raise RuntimeError(f"Meta-World episodes end at {MAX_PATH_LENGTH} steps")
        self._obs, reward, _, _, info = self._env.step(a)
        self.t += 1
        return self._observe(), bool(info.get("success", 0.0) >= 1.0), {"reward": float(reward), "action": a}

    def expert_action(self) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Constant(s) may be too high": the env clips anyway
            a = self._expert.get_action(self._obs)
        return np.clip(np.asarray(a, dtype=np.float32), -1.0, 1.0)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        try:
            self._env.close()
        except Exception:  # noqa: BLE001
            pass


class MetaWorldSuite(Suite):
    name = "metaworld"
    action_dim = 4
    action_meaning = ["dx", "dy", "dz", "gripper"]
    fps = 80.0  # MuJoCo timestep 2.5 ms x frame_skip 5

    def __init__(self):
        check_table()

    def task_names(self) -> list[str]:
        return [f"{t}-v3" for t in TASKS]

    def task_sets(self) -> dict[str, list[str]]:
        return {k: [f"{t}-v3" for t in v] for k, v in TASK_SETS.items()}

    def canonical(self, name: str) -> str | None:
        """Accept ``drawer-open``, ``drawer-open-v3`` and the paper's ``drawer-open-v2``."""
        base = name.strip().lower().replace("_", "-")
        for suffix in ("-v3", "-v2"):
            if base.endswith(suffix):
                base = base[: -len(suffix)]
        return f"{base}-v3" if base in TASKS else None

    def task(self, name: str) -> TaskInfo:
        canon = self.canonical(name)
        if canon is None:
            raise SuiteError(f"unknown metaworld task {name!r}. Valid tasks: {', '.join(self.task_names())}")
        base = canon[:-3]
        instruction, camera, horizon = TASKS[base]
        return TaskInfo(name=canon, instruction=instruction, camera=camera, horizon=horizon)

    def cameras_for(self, task: str) -> list[str]:
        self.task(task)  # validates the name
        return [VIEW]

    def make_env(self, task: str, image_size: int = 84, render: str = "fast", camera: str | None = None,
                 images: bool = True) -> MetaWorldEnv:
        return MetaWorldEnv(self.task(task), image_size=image_size, render=render, camera=camera, images=images)


register("metaworld", MetaWorldSuite)
