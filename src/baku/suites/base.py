"""The suite/env protocol shared by demonstration collection and evaluation.

A *suite* (Meta-World, later DMC/LIBERO) names its tasks, gives each task an instruction
sentence, a camera, an episode horizon and a success rule, and builds environments. An
*environment* runs one task and returns observations shaped like one row of the
``Policy.act`` input::

    obs = {"images": {camera: uint8[H, W, 3]},   # upright, physically correct orientation
           "proprio": float32[P],
           "state": float32[S],
           "instruction": str}

``step(action)`` returns ``(obs, success, info)``; ``success`` is the suite's per-step
success flag (Meta-World's ``info["success"]`` is not sticky: the evaluation runner
decides how per-step flags become an episode result, see ``baku.eval.runner``).

Seeds: demonstrations draw their initial states from ``DEMO_SEEDS`` and evaluation from
``EVAL_SEEDS``; the two ranges are disjoint by construction, so no evaluation episode
starts from a state a demonstration started from.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from baku.errors import BakuError

from baku.suites.metric import Metric
from baku.suites.render import RENDER_SETTINGS

# Demonstration seeds are [0, 1e6); evaluation seeds start at 1e9. Disjoint by construction.
DEMO_SEEDS = range(0, 1_000_000)
EVAL_SEEDS = range(1_000_000_000, 1_000_000_000 + 1_000_000)


class SuiteError(BakuError, ValueError):
    """Bad suite input (unknown task, camera, render setting); the message lists valid choices."""


def demo_seed(k: int) -> int:
    """The k-th demonstration attempt's seed (per task)."""
    if not 0 <= k < len(DEMO_SEEDS):
        raise SuiteError(f"demonstration attempt {k} is outside the demo seed range [0, {len(DEMO_SEEDS)})")
    return DEMO_SEEDS[k]


def eval_seed(k: int) -> int:
    """The k-th evaluation episode's seed (per task): 1e9 + k, never a demonstration seed."""
    if not 0 <= k < len(EVAL_SEEDS):
        raise SuiteError(f"evaluation episode {k} is outside the eval seed range")
    return EVAL_SEEDS[k]


@dataclass(frozen=True)
class TaskInfo:
    """Static description of one task."""

    name: str
    instruction: str
    camera: str
    horizon: int
    """Evaluation episode length in env steps (one policy decision per env step)."""


class SuiteEnv(abc.ABC):
    """One environment of one task. Not thread-safe; one per worker slot."""

    task: TaskInfo
    cameras: list[str]
    image_size: int

    @abc.abstractmethod
    def reset(self, seed: int) -> dict[str, Any]:
        """Start an episode from the initial state drawn with ``seed``; returns the first obs."""

    @abc.abstractmethod
    def step(self, action: np.ndarray) -> tuple[dict[str, Any], bool, dict[str, Any]]:
        """Apply float32[A] ``action``; returns (obs, success at this step, info)."""

    @abc.abstractmethod
    def expert_action(self) -> np.ndarray:
        """The scripted expert's action float32[A] for the current state."""

    def hold_action(self, last: np.ndarray) -> np.ndarray:
        """float32[A]: the action that keeps the scene as it is, given the expert's last action float32[A]
        (what ``baku collect --after-success hold`` records after the first success)."""
        raise SuiteError(f"{type(self).__name__} has no hold action: collect with --after-success expert")

    _renderer: Any = None
    """A renderer with ``close()`` (``baku.suites.render.CameraRenderer``), released before the simulator."""
    _env: Any = None
    """The simulator's env, closed last."""

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        try:
            self._env.close()
        except Exception:  # noqa: BLE001  a simulator that was never started, or a dead context at exit
            pass


class Suite(abc.ABC):
    """A named family of tasks."""

    name: str
    action_dim: int
    action_meaning: list[str]
    fps: float
    max_horizon: int = 500
    """The longest episode an env of this suite may run (``--horizon`` above it is an error)."""
    default_episodes: int = 10
    """Evaluation episodes per task when the user gives none (the suite's standard protocol)."""
    envs_per_process: int | None = None
    """At most this many live envs in one process (None: no limit). robosuite (LIBERO) keeps one
    render context per process; a second one in the same process failed on our machines."""

    metric: Metric = Metric.SUCCESS
    """How evaluation scores an episode (``baku.suites.metric``): its success flag (``baku.eval.outcome``) or its
    return over the full horizon divided by ``return_scale``."""
    return_scale: float = 1.0
    """The return that counts as 1 (DMC: 1000), for ``Metric.NORMALIZED_RETURN``."""
    rl_experts: bool = False
    """Demonstrations come from trained RL experts (``baku experts``) run for the full horizon, not from
    scripted experts stopped after their first success."""
    padded_widths: bool = False
    """Tasks of different state / action widths are zero-padded to one width; every episode records its true
    widths (``baku.data.checks.check_widths``)."""
    render_settings: tuple[str, ...] = RENDER_SETTINGS
    """Render settings ``make_env(render=...)`` accepts (``baku.suites.render``)."""
    default_render: str = "fast"
    """The render setting ``baku collect`` uses when given none, and so that of a dataset that records none."""

    preset: dict[str, Any] | None = None
    """``baku train NAME``'s settings for this suite (the paper's hyperparameters): config overrides by dotted key,
    e.g. ``{"data.chunk": 10}``; the presets ``rt1-NAME`` / ``mtact-NAME`` add the baselines' own (None: no
    preset; ``tiny`` trains on any suite's dataset). ``baku.config.presets`` reads it."""
    paper_column: int | None = None
    """Which column of the paper's ablation tables holds this suite's figures (``baku.ablate.Row.paper``: 0
    LIBERO-90, 1 Meta-World, 2 DMC); None: the paper has none, and the tables show only what baku measures."""

    collector: str = "experts"
    """The ``baku collect`` pipeline: ``experts`` (``baku.suites.collect``: the env's ``expert_action`` into a
    baku dataset) or ``libero_planners`` (``baku.suites.libero_demos``: files in LIBERO's own HDF5 layout)."""
    collect_tasks: str | None = None
    """``baku collect --tasks`` when none is given: a task set or list (None: every task)."""
    collect_demos: int = 35
    """``baku collect --demos`` when none is given: demonstrations per task."""
    collect_image_size: int = 84
    """``baku collect --image-size`` when none is given."""
    collect_images: bool = True
    """Whether ``baku collect`` renders camera images (False: state-only datasets, for suites whose policies run on
    states; ``--no-images`` turns them off for the others)."""
    collect_tail: int = 5
    """``baku collect --tail`` when none is given: steps recorded after the expert's first success."""
    collect_after_success: str = "expert"
    """``baku collect --after-success`` when none is given: ``expert`` or ``hold`` (needs ``SuiteEnv.hold_action``)."""

    start_protocols: tuple[str, ...] = ()
    """Start-state protocols ``make_env(starts=...)`` accepts (Meta-World: random / benchmark); () = none."""

    def start_protocol(self, starts: str | None) -> str | None:
        """``starts`` validated, None/"" resolved to the suite's default (its first protocol; None for a suite
        without protocols); SuiteError naming the choices otherwise."""
        if starts in (None, ""):
            return self.start_protocols[0] if self.start_protocols else None
        if starts not in self.start_protocols:
            have = f"one of {', '.join(self.start_protocols)}" if self.start_protocols else "none (omit it)"
            raise SuiteError(f"start protocol {starts!r} does not apply to {self.name}; its protocols: {have}")
        return starts

    def start_kwargs(self, starts: str | None) -> dict:
        """``{"starts": protocol}`` to pass to ``make_env`` ({} for a suite without protocols)."""
        protocol = self.start_protocol(starts)
        return {} if protocol is None else {"starts": protocol}

    def cameras_for(self, task: str) -> list[str]:
        """Camera names an env of ``task`` renders (the image keys of its observations)."""
        return [self.task(task).camera]

    @abc.abstractmethod
    def task_names(self) -> list[str]:
        """Every task the suite knows."""

    @abc.abstractmethod
    def task_sets(self) -> dict[str, list[str]]:
        """Named task lists (e.g. ``paper``, ``mt10``)."""

    @abc.abstractmethod
    def task(self, name: str) -> TaskInfo:
        """Description of one task (raises SuiteError listing the valid names)."""

    @abc.abstractmethod
    def make_env(self, task: str, image_size: int = 84, render: str = "fast", camera: str | None = None,
                 images: bool = True) -> SuiteEnv:
        """A ready environment for ``task`` rendering ``image_size`` square images (none if not ``images``)."""

    def resolve_tasks(self, spec: str | list[str]) -> list[str]:
        """``"paper"`` / ``"mt10"`` / ``"a,b,c"`` / a list -> canonical task names, validated, in order.

        An item of a list may itself be a task set (``"libero_object,libero_spatial"``): it stands for its tasks."""
        sets = self.task_sets()
        if isinstance(spec, str):
            spec = spec.strip()
            if spec in sets:
                return list(sets[spec])
            items = [s.strip() for s in spec.split(",") if s.strip()]
        else:
            items = [str(s).strip() for s in spec]
        if not items:
            raise SuiteError(f"no tasks given; use a task set ({', '.join(sets)}) or a comma-separated list")
        out, unknown = [], []
        for item in [t for i in items for t in (sets[i] if i in sets else [i])]:
            name = self.canonical(item)
            if name is None:
                unknown.append(item)
            elif name not in out:
                out.append(name)
        if unknown:
            raise SuiteError(f"unknown {self.name} task(s): {', '.join(unknown)}. Task sets: {', '.join(sets)}. "
                             f"Valid tasks: {', '.join(self.task_names())}")
        return out

    def canonical(self, name: str) -> str | None:
        """Map an accepted spelling to the canonical task name, or None."""
        return name if name in self.task_names() else None

    def instruction_to_task(self) -> dict[str, str]:
        return {self.task(t).instruction: t for t in self.task_names()}


_SUITES: dict[str, Callable[[], Suite]] = {}


def register(name: str, factory: Callable[[], Suite]) -> None:
    _SUITES[name] = factory


def get_suite(name: str) -> Suite:
    """The suite called ``name`` (``metaworld``); raises SuiteError listing the known suites."""
    if name not in _SUITES:
        raise SuiteError(f"unknown suite {name!r}; simulated suites: {', '.join(sorted(_SUITES))}")
    return _SUITES[name]()
