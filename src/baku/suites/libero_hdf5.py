"""Write LIBERO demonstrations in the layout of the released ``<task>_demo.hdf5`` files.

The layout and time alignment are those of LIBERO's ``scripts/create_dataset.py``, which replays each
teleoperated demo and writes what ``env.step`` returns::

    data/                    attrs: env_name, problem_info (JSON: problem_name, domain_name,
                             language_instruction), macros_image_convention ("opengl"),
                             bddl_file_name, bddl_file_content, env_args (JSON), num_demos, total
      demo_k/                attrs: num_samples, model_file (the MJCF XML), init_state (= states[0])
        actions              float64[T, 7]   OSC_POSE delta action applied at step t
        states               float64[T, S]   flattened MuJoCo state *before* actions[t]
        robot_states         float64[T, 9]   gripper qpos (2) + eef pos (3) + eef quat (4), after actions[t]
        rewards, dones       uint8[T]        0 except the last step (1)
        obs/agentview_rgb    uint8[T, H, W, 3]   as the renderer returns it (upside down, OpenGL)
        obs/eye_in_hand_rgb  uint8[T, H, W, 3]
        obs/joint_states     float64[T, 7]
        obs/gripper_states   float64[T, 2]
        obs/ee_states        float64[T, 6]   eef pos + axis-angle of the eef quat
        obs/ee_pos           float64[T, 3]
        obs/ee_ori           float64[T, 3]   (axis-angle)

Every ``obs/*[t]`` (and ``robot_states[t]``) is the observation returned by ``env.step(actions[t])``,
i.e. *after* the action; ``states[t]`` is the state before it. The first ``CAP_INDEX`` = 5 steps of a
rollout are stepped but not recorded (create_dataset.py: "the force sensor is not stable in the beginning").

baku adds its own attrs beside these (``baku_*``), which readers of the official files ignore.

Crash safety: each kept episode is written to its own part file (``write_part``: a temporary name, then
an atomic rename), and a task's file is assembled from its parts under a temporary name and renamed when
complete (``assemble``). Part and temporary files do not end in ``.hdf5``, so ``baku import libero`` on the
folder never sees them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

CAP_INDEX = 5
PART_SUFFIX = ".h5part"
OBS_KEYS = ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states", "ee_states", "ee_pos", "ee_ori")
DEMO_KEYS = ("actions", "states", "robot_states", "rewards", "dones")


def _h5py():
    import h5py

    return h5py


def _axis_angle(quat: np.ndarray) -> np.ndarray:
    """robosuite's quat2axisangle for an (x, y, z, w) quaternion: float64[3]."""
    q = np.asarray(quat, dtype=np.float64)
    w = float(np.clip(q[3], -1.0, 1.0))
    den = np.sqrt(1.0 - w * w)
    if np.isclose(den, 0.0):  # zero rotation: the axis is undefined
        return np.zeros(3)
    return q[:3] * 2.0 * np.arccos(w) / den


class EpisodeRecorder:
    """Rows of one rollout, as create_dataset.py keeps them: call ``step`` for every env step (the first
    ``CAP_INDEX`` are counted and dropped)."""

    def __init__(self) -> None:
        self.rows: dict[str, list[np.ndarray]] = {k: [] for k in OBS_KEYS + ("actions", "states", "robot_states")}
        self.steps = 0

    def step(self, state_before: np.ndarray, action: np.ndarray, obs: dict[str, Any]) -> None:
        """``state_before``: float64[S] flattened sim state before ``action`` (float64[7]); ``obs``: the raw dict
        robosuite's ``env.step(action)`` returned."""
        self.steps += 1
        if self.steps <= CAP_INDEX:
            return
        r = self.rows
        r["states"].append(np.asarray(state_before, dtype=np.float64).copy())
        r["actions"].append(np.asarray(action, dtype=np.float64).copy())
        pos, quat = np.asarray(obs["robot0_eef_pos"], np.float64), np.asarray(obs["robot0_eef_quat"], np.float64)
        grip = np.asarray(obs["robot0_gripper_qpos"], np.float64)
        ee = np.concatenate([pos, _axis_angle(quat)])
        r["agentview_rgb"].append(np.asarray(obs["agentview_image"], np.uint8).copy())
        r["eye_in_hand_rgb"].append(np.asarray(obs["robot0_eye_in_hand_image"], np.uint8).copy())
        r["joint_states"].append(np.asarray(obs["robot0_joint_pos"], np.float64).copy())
        r["gripper_states"].append(grip.copy())
        r["ee_states"].append(ee)
        r["ee_pos"].append(ee[:3])
        r["ee_ori"].append(ee[3:])
        r["robot_states"].append(np.concatenate([grip, pos, quat]))  # LIBERO's get_robot_state_vector

    def __len__(self) -> int:
        return len(self.rows["actions"])

    def arrays(self) -> dict[str, np.ndarray]:
        """The demo's datasets by their path inside ``demo_k`` (``obs/...`` for observations)."""
        if not len(self):
            raise ValueError(f"an episode needs more than {CAP_INDEX} steps (the first {CAP_INDEX} are not recorded)")
        T = len(self)
        last = np.zeros(T, dtype=np.uint8)
        last[-1] = 1  # create_dataset.py: rewards and dones are 1 at the last step only
        out = {k: np.stack(self.rows[k]) for k in ("actions", "states", "robot_states")}
        out.update({"rewards": last, "dones": last.copy()})
        out.update({f"obs/{k}": np.stack(self.rows[k]) for k in OBS_KEYS})
        return out


def _write_attrs(node, attrs: dict[str, Any]) -> None:
    for k, v in attrs.items():
        node.attrs[k] = v


def _replace_atomically(tmp: Path, final: Path) -> None:
    with open(tmp, "rb") as f:  # the bytes reach the disk before the name says the file is complete
        os.fsync(f.fileno())
    os.replace(tmp, final)


def write_part(path: Path, rec: EpisodeRecorder, model_file: str, attrs: dict[str, Any]) -> None:
    """One kept episode as its own file holding group ``demo`` (the layout of ``demo_k``), written atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    arrays = rec.arrays()
    with _h5py().File(tmp, "w") as f:
        g = f.create_group("demo")
        for key, a in arrays.items():
            g.create_dataset(key, data=a)
        _write_attrs(g, {"num_samples": len(rec), "model_file": model_file, "init_state": arrays["states"][0],
                         **attrs})
    _replace_atomically(tmp, path)


def part_attrs(path: Path) -> dict[str, Any]:
    """The attrs of a part file's demo (its ``baku_*`` bookkeeping), or raises OSError if it is unreadable."""
    with _h5py().File(path, "r") as f:
        return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in f["demo"].attrs.items()
                if k.startswith("baku_") or k == "num_samples"}


def assemble(parts: list[Path], out: Path, data_attrs: dict[str, Any]) -> int:
    """Copy ``parts`` (in order, as ``demo_0`` ...) into ``out``; returns the total number of samples."""
    h5py = _h5py()
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp")
    total = 0
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        for i, part in enumerate(parts):
            with h5py.File(part, "r") as p:
                p.copy(p["demo"], data, name=f"demo_{i}")
                total += int(p["demo"].attrs["num_samples"])
        _write_attrs(data, {**data_attrs, "num_demos": len(parts), "total": total})
    _replace_atomically(tmp, out)
    return total


def data_attrs(env, render: str) -> dict[str, Any]:
    """The ``data`` group's attrs for a LiberoEnv's task (``env._env`` is LIBERO's ControlEnv)."""
    from robosuite import macros

    from baku.suites.libero import catalogue

    inner, raw = env._env, env._env.env
    bddl = catalogue()[env.task.name]["bddl"]
    # The benchmark's instruction (what evaluation gives the policy): 29 of the 130 BDDL files word theirs
    # differently ("put the black bowl in the middle on the plate"), kept as baku_bddl_language.
    problem_info = {"problem_name": inner.problem_name, "domain_name": inner.domain_name,
                    "language_instruction": env.task.instruction}
    # What create_dataset.py records under env_kwargs, from the env as built (controller, cameras, sizes).
    env_kwargs = {"robots": ["Panda"], "controller_configs": raw.robots[0].controller_config,
                  "bddl_file_name": bddl, "has_renderer": False, "has_offscreen_renderer": True,
                  "ignore_done": bool(raw.ignore_done), "use_camera_obs": bool(raw.use_camera_obs),
                  "camera_depths": False, "camera_names": list(raw.camera_names),
                  "reward_shaping": bool(raw.reward_shaping), "control_freq": int(raw.control_freq),
                  "camera_heights": int(raw.camera_heights[0]), "camera_widths": int(raw.camera_widths[0]),
                  "camera_segmentations": None}
    env_args = {"type": 1, "env_name": type(raw).__name__, "problem_name": inner.problem_name, "bddl_file": bddl,
                "env_kwargs": env_kwargs}
    return {"env_name": type(raw).__name__, "problem_info": json.dumps(problem_info),
            "macros_image_convention": macros.IMAGE_CONVENTION, "bddl_file_name": bddl,
            "bddl_file_content": Path(bddl).read_text(), "env_args": json.dumps(env_args, default=_jsonable),
            "baku_render": render, "baku_starts": "sampled", "baku_bddl_language": inner.language_instruction}


def _jsonable(o: Any) -> Any:
    return o.tolist() if isinstance(o, np.ndarray) else (o.item() if isinstance(o, np.generic) else str(o))
