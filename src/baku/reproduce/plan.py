"""A reproduction step, the settings every step is built from, when a step's output is complete, and the
printout of a plan.

A step is complete when what it writes is there *and* finished: a dataset that left its ``.partial`` folder
with every task's demonstrations, a run whose latest checkpoint reached ``train.steps``, a report with the
episodes per task and the success rule asked for, a shard's part file. A step stopped half-way is not
complete, and its own command resumes it (every ``baku`` command used here is resumable), so re-running
``baku reproduce`` continues where it stopped.
"""

from __future__ import annotations

import json
import shlex
from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class Settings:
    """What ``baku reproduce`` was asked for; every step's command is a function of these."""

    suite: str
    out: Path
    """The folder everything is written under (data, experts, runs, reports)."""
    workers: int = 1
    """``--workers`` of collection and evaluation (processes; 1 = in this process)."""
    shards: int = 1
    """Evaluation split into this many ``baku eval --shard K/N`` steps, then merged."""
    data: str = ""
    """LIBERO: a folder of the official ``<task>_demo.hdf5`` files to import instead of collecting."""
    tasks: str = ""
    """The task set (default: the paper's for the suite)."""
    methods: tuple[str, ...] = ("baku", "rt1", "mtact")
    """The methods trained and evaluated (``baku.reproduce.METHODS``), each on the same data and seeds."""


@dataclass
class Estimate:
    """A step's expected seconds on this machine, or None where no measurement applies; ``basis`` says which
    figure it came from (file and machine) or why it is unknown."""

    seconds: float | None
    basis: str


@dataclass
class Step:
    """One ``baku`` command of a plan."""

    name: str
    argv: list[str]
    """The command as a user would type it: ``["baku", "train", ...]``."""
    writes: str
    """The output whose completeness skips the step."""
    done: bool
    why: str
    """When the step counts as complete (and, when done, that it is)."""
    stage: str
    """Which measured figure estimates it: experts, collect, import, train, eval or merge."""
    units: dict[str, float] = field(default_factory=dict)
    """How much work, per unit a measured figure may be in: demo, step, episode, env step, task."""
    needs: str = ""
    method: str = ""
    """The method a training or evaluation step is of (its measured figures are that method's); '' for data."""
    estimate: Estimate = field(default_factory=lambda: Estimate(None, "unknown"))

    @property
    def command(self) -> str:
        return " ".join(shlex.quote(a) for a in self.argv)


# --- completeness -------------------------------------------------------------------------------------


def _json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def dataset_complete(path: Path, demos: int, tasks: list[str] | None = None) -> tuple[bool, str]:
    """A collected dataset out of its ``.partial`` folder with ``demos`` demonstrations of every task it was
    asked for, or the collection's recorded give-up on a task (``info.expert``: attempts ran out).
    ``tasks``: judge only these (one of several collections into the dataset); default: every task it has."""
    index, meta = _json(path / "index.json"), _json(path / "meta.json")
    what = "every task" if tasks is None else f"each of its {len(tasks)} tasks"
    if not index:
        return False, f"{path}/index.json exists with {demos} demos for {what}"
    info = meta.get("info", {})
    counts: dict[str, int] = {}
    for e in index.get("episodes", []):
        counts[e.get("task")] = counts.get(e.get("task"), 0) + 1
    if tasks is None:
        tasks = list(info.get("tasks_info", {})) or list(counts)
    short = [t for t in tasks if counts.get(t, 0) < demos and t not in info.get("expert", {})]
    if short:
        return False, f"{what} has {demos} demos ({len(tasks) - len(short)} of {len(tasks)} now)"
    return True, f"{len(tasks)} tasks collected"


def imported(path: Path) -> tuple[bool, str]:
    """An imported dataset: ``baku import`` renames it into place (with its index) only when it is finished."""
    ok = (path / "index.json").is_file()
    return ok, "the dataset exists" if ok else f"{path}/index.json exists"


def trained(run: Path, steps: int) -> tuple[bool, str]:
    """A run whose latest checkpoint reached ``steps``."""
    from baku.train.checkpoint import trained_steps

    done = trained_steps(run) if (run / "config.json").is_file() else 0
    if done >= steps:
        return True, f"trained to {done:,} steps"
    return False, f"the run reached {steps:,} steps" + (f" (at {done:,} now)" if done else "")


def _of_step(r: dict, step: int | None) -> bool:
    """A report of the trained checkpoint: one of an earlier checkpoint (a run evaluated before it ended)
    is not the reproduction's."""
    return step is None or r.get("step", step) == step


def evaluated(report: Path, episodes: int, rule: str | None = None, step: int | None = None) -> tuple[bool, str]:
    """A report (``results.json``) of the checkpoint at ``step`` with ``episodes`` per task, and the success
    rule ``rule`` where given."""
    r = _json(report / "results.json")
    ok = bool(r) and r.get("episodes_per_task") == episodes and (rule is None or r.get("success_rule") == rule)
    if ok and _of_step(r, step):
        return True, "the report exists"
    at = f" of step {step:,}" if step is not None else ""
    return False, f"{report}/results.json{at} has {episodes} episodes per task"


def part_written(out: Path, k: int, n: int, step: int | None = None) -> tuple[bool, str]:
    """Shard ``k`` of ``n``: its part file (written atomically when the shard ends), of the checkpoint at ``step``."""
    from baku.eval.shard import part_name

    path = out / part_name((k, n))
    ok = path.is_file() and _of_step(_json(path), step)
    return ok, "its part exists" if ok else f"{path} exists"


def experts_trained(folder: Path, tasks: list[str]) -> tuple[bool, str]:
    """Every task's final expert (``expert.json`` is written when its training ends)."""
    have = [t for t in tasks if (folder / t / "expert.json").is_file()]
    ok = bool(tasks) and len(have) == len(tasks)
    if ok:
        return True, f"{len(tasks)} experts trained"
    return False, f"every task has its expert.json ({len(have)} of {len(tasks)} now)" if tasks else \
        "every task has its expert.json"


def libero_collected(folder: Path, tasks: list[str]) -> tuple[bool, str]:
    """``baku collect libero``'s summary names every task (each finished or given up on)."""
    from baku.suites.libero_demos import SUMMARY

    have = set(_json(folder / SUMMARY).get("tasks", {}))
    left = [t for t in tasks if t not in have]
    if tasks and not left:
        return True, f"{SUMMARY} names all {len(tasks)} tasks"
    return False, f"{folder / SUMMARY} names every task" + (f" ({len(tasks) - len(left)} of {len(tasks)} now)"
                                                           if tasks else "")


# --- printout -----------------------------------------------------------------------------------------


def duration(s: float) -> str:
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    if s < 3 * 86400:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.1f} days"


def total(steps: list[Step]) -> tuple[float, bool]:
    """Seconds of the steps still to run, and whether every one of them has an estimate."""
    left = [s for s in steps if not s.done]
    return sum(s.estimate.seconds or 0.0 for s in left), all(s.estimate.seconds is not None for s in left)


def describe(steps: list[Step], header: list[str]) -> str:
    """The plan as printed before anything runs: the header, then per step its state, command, needs, output
    and estimate, then the time still to run."""
    lines, last_needs, last_basis = list(header), "", ""
    for i, s in enumerate(steps, 1):
        est = s.estimate
        state = f"skip: {s.why}" if s.done else ("~" + duration(est.seconds) if est.seconds is not None else "to run")
        lines += [f"[{i}/{len(steps)}] {s.name} ({state})", f"    $ {s.command}"]
        if s.needs and s.needs != last_needs:  # shards of one evaluation need the same: said once
            lines.append(f"    needs:    {s.needs}")
        last_needs = s.needs
        lines.append(f"    writes:   {s.writes}" + ("" if s.done else f" (complete when {s.why})"))
        if not s.done:
            basis = est.basis if est.basis != last_basis else "as the step above"
            lines.append(f"    estimate: " + (f"{duration(est.seconds)}; " if est.seconds is not None else "") + basis)
            last_basis = est.basis
    secs, known = total(steps)
    left = sum(not s.done for s in steps)
    if not left:
        lines.append("every step is complete")
    elif known:
        lines.append(f"to run: {left} steps, ~{duration(secs)} on this machine")
    else:
        lines.append(f"to run: {left} steps; time on this machine unknown"
                     + (f" (at least {duration(secs)} for the steps with a measured figure)" if secs else ""))
    return "\n".join(lines)
