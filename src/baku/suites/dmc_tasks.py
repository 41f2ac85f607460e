"""The DeepMind Control tasks baku knows: dm_control (domain, task), true state / action widths, instruction.

The paper's nine tasks (appendix table "List of tasks"; it misspells reacher easy as
"teacher easy") are the ``paper`` set. ``cartpole_balance`` and ``reacher_hard`` are extra
(quick to learn: tests and smoke runs). Widths are those of dm_control 1.0.28's flattened
observation (every key of ``time_step.observation`` in its order, raveled) and action spec,
measured and checked by ``tests/test_dmc_suite.py``.

Padding (why not the reference's tiling): one store key must have one width, so every
state is zero-padded to ``MAX_STATE_DIM`` and every action to ``MAX_ACTION_DIM``; each
episode records its true widths (``meta.state_dim`` / ``meta.action_dim``) and the env
truncates a padded action back to the task's width. Tiling (repeating the state floor(78/d)
times) makes the copies indistinguishable from real features and carries no record of the
width; zero padding with the recorded width keeps the model unchanged (the instruction token
tells the tasks apart) and lets ``baku.data.checks`` refuse a dataset whose widths cannot be
told apart.
"""

from __future__ import annotations

# name -> (domain, task, state width, action width)
TASKS: dict[str, tuple[str, str, int, int]] = {
    "cartpole_swingup": ("cartpole", "swingup", 5, 1),
    "cheetah_run": ("cheetah", "run", 17, 6),
    "hopper_stand": ("hopper", "stand", 15, 4),
    "quadruped_run": ("quadruped", "run", 78, 12),
    "quadruped_walk": ("quadruped", "walk", 78, 12),
    "reacher_easy": ("reacher", "easy", 6, 2),
    "walker_stand": ("walker", "stand", 24, 6),
    "walker_walk": ("walker", "walk", 24, 6),
    "walker_run": ("walker", "run", 24, 6),
    # not in the paper: fast to learn (tests, smoke runs)
    "cartpole_balance": ("cartpole", "balance", 5, 1),
    "reacher_hard": ("reacher", "hard", 6, 2),
}

PAPER = ["cartpole_swingup", "cheetah_run", "hopper_stand", "quadruped_run", "quadruped_walk", "reacher_easy",
         "walker_stand", "walker_walk", "walker_run"]
TASK_SETS = {"paper": PAPER, "easy": ["cartpole_balance", "cartpole_swingup", "reacher_easy"],
             "all": list(TASKS)}

MAX_STATE_DIM = max(v[2] for v in TASKS.values())  # 78 (quadruped)
MAX_ACTION_DIM = max(v[3] for v in TASKS.values())  # 12 (quadruped)

ACTION_REPEAT = 2  # as the authors' suite (DrQ-v2's dmc.py): each policy action is applied for 2 env steps
EPISODE_ENV_STEPS = 1000  # dm_control's time limit for every task above
HORIZON = EPISODE_ENV_STEPS // ACTION_REPEAT  # 500 policy steps

# Paper Table 1 has only the suite mean per method (BAKU 0.70, RT-1 0.66, MT-ACT 0.59): no per-task numbers.
PAPER_MEAN = {"BAKU": 0.70, "RT-1": 0.66, "MT-ACT": 0.59}


def instruction(name: str) -> str:
    """The authors' instruction: the task name in words (``walker walk``)."""
    domain, task = TASKS[name][:2]
    return f"{domain} {task}"


def canonical(name: str) -> str | None:
    """``walker_walk`` / ``walker-walk`` / ``walker walk`` / ``Walker Walk`` -> ``walker_walk``; None if unknown."""
    key = "_".join(str(name).strip().lower().replace("-", " ").replace("_", " ").split())
    if key == "teacher_easy":  # the paper's table misspells it
        key = "reacher_easy"
    return key if key in TASKS else None
