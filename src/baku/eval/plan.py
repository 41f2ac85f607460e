"""What an evaluation will run, resolved before any env starts: its settings (``EvalConfig``), the suite and
tasks a checkpoint was trained on, episodes, horizons, render settings, env slots and goal images.

Every check here fails with a SuiteError (or a DatasetError for goal demonstrations) naming the checkpoint,
the option and the valid values, before a worker process is spawned (``baku.eval.runner`` runs the plan).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from baku.eval.outcome import RULES
from baku.suites import is_simulated, run_suite, suite_names
from baku.suites.base import Suite, SuiteError
from baku.suites.metric import Metric

IMAGE_SIZES = (8, 1024)  # the square image sides an env renders


@dataclass
class EvalConfig:
    tasks: list[str] | str | None = None
    """Task names or a task set; None = every task the checkpoint was trained on."""
    episodes: int | None = None
    """Episodes per task (None = the suite's ``default_episodes``: Meta-World 10, LIBERO 50)."""
    workers: int = 1
    """Env worker processes (0 = envs in this process)."""
    envs: int = 0
    """Parallel env slots in all (0 = min(total episodes, 10), at most ``envs_per_process`` per worker)."""
    horizon: int = 0
    """Episode length for every task (0 = each task's own horizon)."""
    success: str = "any"
    """'any' (success at any step, episode ends there) or 'last' (success at the final step; every episode
    runs to its horizon and both rules are reported). See ``baku.eval.outcome``."""
    videos: int = 2
    """Episodes per task saved as MP4 (the first ones; needs ``out``). A state policy's recorded episodes
    are rendered for the video alone (at ``video_size``); its other episodes never render."""
    video_size: int = 128
    """Side of a state policy's video frames (pixel policies' videos show the camera they see)."""
    seed_offset: int = 0
    threads: int = 0
    """Torch threads for inference (0 = 1 when workers render in other processes, else all cores)."""
    out: str = ""
    progress: bool = True
    ensemble: str | None = None
    """Override the checkpoint's temporal-ensembling mode (exp / open_loop / first)."""
    dataset: str | None = None
    """Dataset holding the demonstrations for goal images (goal-conditioned policies; None = the
    checkpoint's recorded dataset)."""
    shard: tuple[int, int] | str | None = None
    """(K, N) or "K/N": run only shard K (0-based) of N (``baku.eval.shard``)."""
    exact: bool | None = None
    """Per-env inference, independent of batch composition (None = on for shards and for suites of one env
    per process, where it costs nothing; see the module docstring)."""
    starts: str | None = None
    """Start-state protocol (Meta-World: random / benchmark; None = the one the dataset was collected with)."""
    render: str | None = None
    """Render setting (None = the dataset's; another one than the dataset's is refused unless ``render_mismatch``)."""
    render_mismatch: bool = False
    """Allow ``render`` to differ from the dataset's setting (the policy sees images unlike its training images)."""
    extra: dict = field(default_factory=dict)


def checkpoint_suite(policy) -> tuple[str, dict]:
    """(suite name, dataset info) of a policy; SuiteError if it is not from a simulated suite."""
    info = (policy.meta.get("dataset") or {}).get("info") or {}
    suite = run_suite(policy.cfg.suite, info.get("suite", policy.cfg.suite))
    if not is_simulated(suite):
        raise SuiteError(f"checkpoint {policy.meta.get('path')} was trained on suite {suite!r}; baku eval runs "
                         f"simulated suites: {', '.join(suite_names())} (use the suite's own tools for others)")
    return suite, info


def trained_tasks(policy, suite, info: dict, explicit: bool) -> list[str]:
    """The suite tasks a checkpoint was trained on, in the order of its instructions.

    From the dataset's ``tasks_info`` (task name -> instruction) when it has one: every task
    whose instruction the checkpoint knows. Else from the suite's own instructions; an
    instruction several suite tasks share is ambiguous, an error unless ``explicit`` (--tasks)."""
    by_instr: dict[str, list[str]] = {}
    tasks_info = info.get("tasks_info") or {}
    if tasks_info:
        for name, v in tasks_info.items():
            canon = suite.canonical(str(v.get("name", name))) or suite.canonical(str(name))
            if canon is not None:
                by_instr.setdefault(v.get("instruction"), []).append(canon)
    else:
        for t in suite.task_names():
            by_instr.setdefault(suite.task(t).instruction, []).append(t)
        shared = {i: ts for i, ts in by_instr.items() if len(ts) > 1 and i in policy.spec.instructions}
        if shared and not explicit:
            lines = "; ".join(f"{i!r}: {', '.join(ts)}" for i, ts in shared.items())
            raise SuiteError(f"the checkpoint's dataset records no task names (no tasks_info) and these instructions "
                             f"belong to several {suite.name} tasks: {lines}. Pass the tasks with --tasks")
    trained = list(dict.fromkeys(t for i in policy.spec.instructions for t in by_instr.get(i, [])))
    if not trained:
        raise SuiteError(f"none of the checkpoint's instructions belong to {suite.name} tasks: "
                         f"{policy.spec.instructions}")
    return trained


@dataclass(frozen=True)
class EvalPlan:
    """What an evaluation runs, resolved from the checkpoint and its ``EvalConfig`` before any env starts."""

    suite: str
    """The suite's registered name (what results record and worker processes look up)."""
    suite_def: Suite
    """The suite itself: its env limits (``envs_per_process``) and the rest of its contract."""
    tasks: list[str]
    horizons: dict[str, int]
    """Episode length per task: the task's own, or ``EvalConfig.horizon`` for every task."""
    episodes: int
    """Episodes per task."""
    render: str
    image_size: int
    camera: str | None
    """The camera every task renders (the dataset's ``--camera`` override; None: each task's own)."""
    starts: str | None
    instructions: dict[str, str]
    metric: Metric
    return_scale: float
    """The return that counts as 1 (``Metric.NORMALIZED_RETURN``; DMC: 1000)."""

    def record(self) -> dict[str, Any]:
        """The plan as plain values, in the order evaluations have always listed them (the suite by name, the
        metric in its settings spelling, ``Metric.setting``)."""
        return {"suite": self.suite, "tasks": self.tasks, "horizons": self.horizons, "episodes": self.episodes,
                "render": self.render, "image_size": self.image_size, "camera": self.camera, "starts": self.starts,
                "instructions": self.instructions, "metric": self.metric.setting, "return_scale": self.return_scale}


def plan(policy, cfg: EvalConfig) -> EvalPlan:
    """Resolve suite, tasks, episodes, horizons and render settings from the checkpoint and ``cfg``."""
    from baku.suites import get_suite

    suite_name, info = checkpoint_suite(policy)
    suite = get_suite(suite_name)
    explicit = cfg.tasks not in (None, "", [])
    trained = trained_tasks(policy, suite, info, explicit)
    tasks = suite.resolve_tasks(cfg.tasks) if explicit else trained
    unknown = [t for t in tasks if t not in trained]
    if unknown:
        raise SuiteError(f"the checkpoint was not trained on {', '.join(unknown)}; its tasks: {', '.join(trained)}")
    episodes = suite.default_episodes if cfg.episodes is None else cfg.episodes
    if episodes < 1:
        raise SuiteError("--episodes must be >= 1")
    if cfg.success not in RULES:
        raise SuiteError(f"success rule {cfg.success!r}: choose 'any' or 'last'")
    max_h = int(suite.max_horizon)
    if not 0 <= cfg.horizon <= max_h:
        raise SuiteError(f"--horizon must be in [1, {max_h}] ({suite_name} episodes run at most {max_h} steps), "
                         "or 0 for per-task")
    image_size = int(info.get("image_size") or policy.spec.image_size)
    if policy.spec.image_size and image_size != policy.spec.image_size:
        raise SuiteError(f"dataset images are {image_size}px but the policy expects {policy.spec.image_size}px")
    cams = list(policy.model.cameras)
    if cams:
        _check_cameras(policy, suite, suite_name, tasks, cams, image_size)
    horizons = {t: cfg.horizon or suite.task(t).horizon for t in tasks}
    starts = suite.start_protocol(cfg.starts or info.get("starts"))  # SuiteError before any env starts
    return EvalPlan(suite=suite_name, suite_def=suite, tasks=tasks, horizons=horizons, episodes=episodes,
                    render=render_setting(suite, info, cfg), image_size=image_size,
                    camera=info.get("camera_override"), starts=starts,
                    instructions={t: suite.task(t).instruction for t in tasks},
                    # DMC has no success: its episodes are scored by return / return_scale (baku.eval.stats)
                    metric=suite.metric, return_scale=float(suite.return_scale))


def render_setting(suite, info: dict, cfg: EvalConfig) -> str:
    """The setting episodes render with: the dataset's (``info["render"]``; a dataset that records none was
    rendered with the suite's ``default_render``, Meta-World ``fast``, LIBERO ``benchmark``). An explicit
    ``cfg.render`` must be one of the suite's settings and, unless ``cfg.render_mismatch``, the dataset's."""
    trained = info.get("render") or suite.default_render
    if cfg.render in (None, ""):
        return trained
    valid = tuple(suite.render_settings)
    if cfg.render not in valid:
        raise SuiteError(f"unknown {suite.name} render setting {cfg.render!r}; choose one of {', '.join(valid)}")
    if cfg.render != trained and not cfg.render_mismatch:
        raise SuiteError(f"--render {cfg.render}: the checkpoint's dataset was rendered with {trained!r}, so its "
                         f"policy would see images unlike its training images; evaluate with {trained!r} (the "
                         f"default) or pass --render-mismatch to render with {cfg.render!r} anyway")
    return cfg.render


def _check_cameras(policy, suite, suite_name: str, tasks: list[str], cams: list[str], image_size: int) -> None:
    """SuiteError naming the checkpoint's and the suite's cameras / image size when they do not fit."""
    where = f"checkpoint {policy.meta.get('path')} (cameras {', '.join(cams)}, {image_size}x{image_size} images)"
    if not IMAGE_SIZES[0] <= image_size <= IMAGE_SIZES[1]:
        raise SuiteError(f"{where}: {suite_name} envs render square images of {IMAGE_SIZES[0]} to {IMAGE_SIZES[1]} "
                         "pixels")
    for t in tasks:
        have = list(suite.cameras_for(t))
        missing = [c for c in cams if c not in have]
        if missing:
            raise SuiteError(f"{where} does not match {suite_name}: task {t} renders cameras {', '.join(have)}, not "
                             f"{', '.join(missing)}")


def env_slots(suite, cfg: EvalConfig, n_jobs: int) -> tuple[int, int]:
    """(env slots, worker processes) for ``n_jobs`` episodes; at most ``suite.envs_per_process`` envs per
    process (workers=0: this process). SuiteError when an explicit ``envs`` needs more processes."""
    n_slots = max(1, min(n_jobs, cfg.envs or 10))
    cap = suite.envs_per_process
    if cap:
        limit = cap * max(1, cfg.workers)
        if cfg.envs > limit:
            raise SuiteError(f"--envs {cfg.envs}: {suite.name} holds at most {cap} env(s) per process, so "
                             f"{cfg.envs} envs need --workers {-(-cfg.envs // cap)} (given {cfg.workers})")
        n_slots = min(n_slots, limit)
    return n_slots, max(0, min(cfg.workers, n_slots))


def goal_provider(policy, cfg: EvalConfig, tasks: list[str]):
    """A GoalProvider for a goal-conditioned policy (None for text prompts); DatasetError, one line,
    naming the checkpoint and ``--dataset``, if its demonstrations cannot be read."""
    if policy.cfg.model.prompt == "text":
        return None
    from baku.data.store import DatasetError
    from baku.goals import GoalProvider

    where = (f"checkpoint {policy.meta.get('path')} is conditioned on {policy.cfg.model.prompt} images and takes "
             "them from its training demonstrations")
    hint = "pass the dataset with --dataset PATH (EvalConfig.dataset)"
    try:
        goals = GoalProvider.from_policy(policy, dataset=cfg.dataset)
    except DatasetError as e:
        raise DatasetError(f"{where}: {e}; {hint}") from None
    missing = [f"images.{c}" for c in goals.cameras if f"images.{c}" not in goals.store.keys]
    size = goals.store.info.get("image_size")
    if missing or (size and policy.spec.image_size and int(size) != policy.spec.image_size):
        raise DatasetError(f"{where}: {goals.store.root} does not fit it ("
                           f"{'no ' + missing[0] if missing else f'{size}px images'}); {hint}")
    absent = [t for t in tasks if not goals.has_task(t)]
    if absent:
        raise DatasetError(f"{where}: {goals.store.root} holds no demonstration of {', '.join(absent)}; {hint}")
    return goals
