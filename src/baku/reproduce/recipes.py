"""The paper's protocol per suite as ``baku`` commands: data, training at the paper's settings, evaluation.

The training settings are the suite's preset (``baku.config.presets``, the paper's hyperparameter table);
they are written out on the command line (``train.steps``, ``train.batch_size``) so the plan shows them.
Each method of the paper's Table 1 (``Settings.methods``) is one training and its evaluations: BAKU from
the preset ``SUITE``, RT-1 and MT-ACT from ``rt1-SUITE`` / ``mtact-SUITE`` (the suite's preset plus the
authors' settings of that method, ``baku.config.ARCH_OVERRIDES``), all on the same dataset, with the same
steps, batch and seed, and evaluated by the same command (so on the same evaluation seeds). These are the
runs ``baku compare`` makes, as separate steps: each resumable and checked on its own, LIBERO's evaluations
sharded, and each runnable on its own machine.
Evaluation follows the paper's rule and the standard one:

- Meta-World: Meta-World's own start states (``--starts benchmark``, 50 fixed variations per task, as the
  authors' env) for the demonstrations and the evaluation; 10 episodes per task under ``--success last``
  (the authors' eval script: success at the final step of the full horizon), which also reports Meta-World's
  own any-step rule from the same episodes.
- LIBERO: the standard protocol, 50 episodes per task (one per fixed initial state), and the paper's
  count, 10 per task (states 0-9). LIBERO-90's 4,500 episodes are split into ``--shards`` steps.
- DMC: normalized return (return / 1000), 10 episodes per task: the paper's score and the only one.

Meta-World's and DMC's data are collected with baku's experts (the authors' demonstrations are not
published as files); LIBERO imports the official files with ``--data DIR`` or collects with baku's
scripted planners. DMC uses the experts baku ships (``baku.experts.expert_files.shipped_tasks()``, read
when the plan is made) and trains only the others: one collection per expert source, into one dataset.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from baku.reproduce import LABELS
from baku.reproduce import plan as P
from baku.reproduce.plan import Settings, Step

DEFAULT_TASKS = {"metaworld": "paper", "libero": "libero_90", "dmc": "paper"}
DEFAULT_SHARDS = {"metaworld": 1, "libero": 10, "dmc": 1}
# The paper's mean score per method for the task sets it reports (Table 1; LIBERO-10: BAKU and MT-ACT only).
PAPER = {("metaworld", "paper"): ("Table 1, Meta-World", {"baku": 0.79, "rt1": 0.65, "mtact": 0.13}),
         ("libero", "libero_90"): ("Table 1, LIBERO-90", {"baku": 0.90, "rt1": 0.16, "mtact": 0.54}),
         ("libero", "libero_10"): ("Table 1, LIBERO-10", {"baku": 0.86, "mtact": 0.68}),
         ("dmc", "paper"): ("Table 1, DMC", {"baku": 0.70, "rt1": 0.66, "mtact": 0.59})}
SCORE = {"metaworld": "mean success", "libero": "mean success", "dmc": "mean normalized return"}


def paper_figures(suite: str, spec: str) -> tuple[str, dict[str, float]]:
    """(where in the paper, method -> its figure) for the task set ``spec``; ('', {}) where it reports none."""
    return PAPER.get((suite, spec), ("", {}))


@dataclass(frozen=True)
class Report:
    """One evaluation report of one method: the plan's table reads ``path/results.json``."""

    method: str
    label: str
    """The table's column: which evaluation (its rule or episode count)."""
    path: Path


@dataclass
class Recipe:
    """A suite's plan: what data it needs (in words), the paper's figures to compare with, the steps, the
    reports they write."""

    suite: str
    tasks: list[str]
    data: str
    paper: str
    steps: list[Step]
    spec: str = ""
    reports: list[Report] = field(default_factory=list)


def _tasks(suite: str, spec: str) -> list[str]:
    """The task names of ``spec``; [] where the suite cannot list them here (its simulator is missing)."""
    from baku.suites import SuiteError, get_suite

    try:
        return get_suite(suite).resolve_tasks(spec)
    except (SuiteError, ImportError, OSError):
        return []


def _horizons(suite: str, tasks: list[str]) -> int:
    from baku.suites import get_suite

    try:
        s = get_suite(suite)
        return sum(s.task(t).horizon for t in tasks)
    except Exception:  # noqa: BLE001  (only an estimate's unit: the plan stands without it)
        return 0


def preset_name(suite: str, method: str) -> str:
    """The preset a method trains from: the suite's own for BAKU, ``rt1-SUITE`` / ``mtact-SUITE`` else."""
    return suite if method == "baku" else f"{method}-{suite}"


def run_dir(st: Settings, method: str) -> Path:
    return st.out / "runs" / method


def report_dir(st: Settings, folder: str, method: str) -> Path:
    """BAKU's report is ``OUT/folder``; a baseline's ``OUT/folder-METHOD``."""
    return st.out / (folder if method == "baku" else f"{folder}-{method}")


def train_step(st: Settings, data: Path, method: str = "baku") -> Step:
    """``baku train PRESET`` at the preset's steps and batch, or ``--resume`` once the run folder exists."""
    from baku.config import preset

    name = preset_name(st.suite, method)
    cfg = preset(name)
    run = run_dir(st, method)
    if (run / "config.json").is_file():
        argv = ["baku", "train", "--resume", str(run)]
    else:
        argv = ["baku", "train", name, f"data.path={data}", f"train.steps={cfg.train.steps}",
                f"train.batch_size={cfg.train.batch_size}", f"train.out_dir={run.parent}", f"train.run_name={run.name}"]
    done, why = P.trained(run, cfg.train.steps)
    return Step(f"train {LABELS[method]}", argv, str(run), done, why, "train", {"step": float(cfg.train.steps)},
                needs=f"the dataset {data}", method=method)


def eval_steps(st: Settings, label: str, out: Path, episodes: int, tasks: list[str], extra: list[str],
               rule: str | None = None, method: str = "baku") -> list[Step]:
    """One ``baku eval`` step, or ``--shards`` of them and a ``baku eval merge``, writing the report ``out``."""
    from baku.config import preset

    run, step = run_dir(st, method), preset(preset_name(st.suite, method)).train.steps
    base = ["baku", "eval", str(run), "--episodes", str(episodes), *extra, "--workers", str(st.workers)]
    units = {"episode": float(episodes * len(tasks)), "env step": float(episodes * _horizons(st.suite, tasks))}
    whole, why = P.evaluated(out, episodes, rule, step)
    name, needs = f"eval {LABELS[method]}, {label}", f"the trained run {run}"
    if st.shards <= 1:
        return [Step(name, base + ["--out", str(out)], str(out / "results.json"), whole, why, "eval", units,
                     needs=needs, method=method)]
    n = st.shards
    steps = []
    for k in range(n):
        done, part_why = P.part_written(out, k, n, step)
        steps.append(Step(f"{name}, shard {k + 1} of {n}", base + ["--shard", f"{k}/{n}", "--out", str(out)],
                          str(out), whole or done, why if whole else part_why, "eval",
                          {u: v / n for u, v in units.items()}, needs=needs, method=method))
    steps.append(Step(f"merge {LABELS[method]}, {label}", ["baku", "eval", "merge", str(out), "--out", str(out)],
                      str(out / "results.json"), whole, why, "merge", needs=f"the {n} parts in {out}"))
    return steps


@dataclass(frozen=True)
class Evaluation:
    """One evaluation every method gets: its label in the plan and column in the table, report folder
    (BAKU's; a baseline's adds ``-METHOD``), episodes per task, extra ``baku eval`` options, the success rule
    a complete report has."""

    label: str
    column: str
    folder: str
    episodes: int
    extra: tuple[str, ...] = ()
    rule: str | None = None


def method_steps(st: Settings, data: Path, tasks: list[str], evals: list[Evaluation]) -> tuple[list[Step],
                                                                                              list[Report]]:
    """Per method, in Table 1's order: its training, then each evaluation of its run."""
    steps, reports = [], []
    for m in st.methods:
        steps.append(train_step(st, data, m))
        for e in evals:
            out = report_dir(st, e.folder, m)
            steps += eval_steps(st, e.label, out, e.episodes, tasks, list(e.extra), e.rule, m)
            reports.append(Report(m, e.column, out))
    return steps, reports


def paper_line(suite: str, spec: str, what: str) -> str:
    """The header's paper line: the figures of every method, or that the paper reports none for ``spec``."""
    where, figs = paper_figures(suite, spec)
    if not figs:
        return f"no figure for the task set {spec!r}; the paper reports {what}"
    return f"{where} ({SCORE[suite]}): " + ", ".join(f"{LABELS[m]} {v:.2f}" for m, v in figs.items())


def metaworld(st: Settings) -> Recipe:
    from baku.config import preset

    cfg, spec = preset("metaworld"), st.tasks or DEFAULT_TASKS["metaworld"]
    tasks, data = _tasks("metaworld", spec), st.out / "data"
    done, why = P.dataset_complete(data, cfg.demos_per_task)
    collect = Step("collect", ["baku", "collect", "metaworld", "--tasks", spec, "--demos", str(cfg.demos_per_task),
                               "--image-size", str(cfg.model.image_size), "--starts", "benchmark",
                               "--workers", str(st.workers), "--out", str(data)],
                   str(data), done, why, "collect", {"demo": float(cfg.demos_per_task * len(tasks))},
                   needs="the metaworld extra (Meta-World's scripted experts)")
    steps, reports = method_steps(st, data, tasks, [Evaluation(
        "the paper's last-step rule and Meta-World's any-step rule", "rule `last` (the paper's)", "eval", 10,
        ("--success", "last", "--starts", "benchmark"), rule="last")])
    return Recipe("metaworld", tasks, f"{len(tasks) or '?'} tasks x {cfg.demos_per_task} demonstrations at "
                  f"{cfg.model.image_size} px from Meta-World's scripted experts, collected here (the paper's "
                  "RL-expert demonstrations are not published)",
                  paper_line("metaworld", spec, "--tasks paper"),
                  [collect, *steps], spec, reports)


def libero(st: Settings) -> Recipe:
    from baku.config import preset

    cfg, spec = preset("libero"), st.tasks or DEFAULT_TASKS["libero"]
    tasks, data = _tasks("libero", spec), st.out / "data"
    done, why = P.imported(data)
    steps = []
    if st.data:
        what = f"the official LIBERO files in {st.data} ({len(tasks) or '?'} <task>_demo.hdf5, imported)"
        steps.append(Step("import", ["baku", "import", "libero", st.data, "--out", str(data)], str(data), done, why,
                          "import", needs=f"{st.data}/<task>_demo.hdf5 and the libero extra (h5py)"))
    else:
        demos = st.out / "demos"
        what = (f"{len(tasks) or '?'} tasks x {cfg.demos_per_task} demonstrations at {cfg.model.image_size} px "
                "from baku's scripted planners, collected here in LIBERO's file layout (pass --data DIR to "
                "import the official files instead)")
        c_done, c_why = P.libero_collected(demos, tasks)
        steps.append(Step("collect", ["baku", "collect", "libero", "--tasks", spec, "--demos",
                                      str(cfg.demos_per_task), "--image-size", str(cfg.model.image_size),
                                      "--workers", str(st.workers), "--out", str(demos)],
                          str(demos), c_done or done, c_why, "collect",
                          {"demo": float(cfg.demos_per_task * len(tasks))}, needs="the libero extra"))
        steps.append(Step("import", ["baku", "import", "libero", str(demos), "--out", str(data)], str(data), done, why,
                          "import", needs=f"{demos}/<task>_demo.hdf5"))
    runs, reports = method_steps(st, data, tasks, [
        Evaluation("the standard protocol (50 fixed initial states)", "50 episodes per task (standard)",
                   "eval-standard", 50),
        Evaluation("the paper's count (10 episodes, initial states 0-9)", "10 episodes per task (the paper's)",
                   "eval-paper", 10)])
    return Recipe("libero", tasks, what, paper_line("libero", spec, "--tasks libero_90 and libero_10"),
                  steps + runs, spec, reports)


def dmc_sources(tasks: list[str], shipped: list[str]) -> tuple[list[str], list[str]]:
    """(the tasks whose expert baku ships, the tasks whose expert is trained here), in the task set's order."""
    have = set(shipped)
    return [t for t in tasks if t in have], [t for t in tasks if t not in have]


def dmc(st: Settings) -> Recipe:
    """The experts baku ships collect their tasks' demonstrations (``--experts shipped``); an expert is
    trained (``baku experts dmc``) only for a task baku ships none for, and those tasks are collected from
    that folder into the same dataset (a collection adds its tasks to an existing dataset). Which tasks ship
    is read now, from the package: a plan made after more experts ship trains fewer."""
    from baku.config import preset
    from baku.experts.expert_files import SHIPPED, shipped_tasks

    cfg, spec = preset("dmc"), st.tasks or DEFAULT_TASKS["dmc"]
    tasks, data, experts = _tasks("dmc", spec), st.out / "data", st.out / "experts"
    shipped, trained = dmc_sources(tasks, shipped_tasks()) if tasks else ([], [])
    both = bool(shipped and trained)

    def collect(source: str, subset: list[str], label: str, needs: str) -> Step:
        done, why = P.dataset_complete(data, cfg.demos_per_task, subset or None)
        names = ",".join(subset) if both else spec  # one source: the task set as asked for
        return Step(label, ["baku", "collect", "dmc", "--tasks", names, "--demos", str(cfg.demos_per_task),
                            "--experts", source, "--workers", str(st.workers), "--out", str(data)],
                    str(data), done, why, "collect", {"demo": float(cfg.demos_per_task * len(subset or tasks))},
                    needs=needs)

    steps = []
    if shipped:
        steps.append(collect(SHIPPED, shipped, "collect, the tasks baku ships experts for" if both else "collect",
                             f"the experts baku ships ({len(shipped)}: {', '.join(shipped)}) and the dmc extra"))
    if trained or not tasks:  # no task list here (the dmc extra is missing): train the whole set
        c = collect(str(experts), trained, "collect, the tasks of the experts trained here, into the same dataset"
                    if both else "collect", f"the experts in {experts}")
        e_done, e_why = P.experts_trained(experts, trained)
        steps += [Step("experts", ["baku", "experts", "dmc", "--tasks", ",".join(trained) if both else spec,
                                   "--jobs", str(st.workers), "--out", str(experts)], str(experts),
                       e_done or c.done, e_why, "experts", {"task": float(len(trained))},
                       needs="the dmc extra" + (" (baku ships no expert for these tasks)" if shipped else "")), c]
    if both:
        source = (f"RL experts: {len(shipped)} that baku ships (--experts shipped) and {len(trained)} trained here "
                  f"by `baku experts dmc` into {experts} ({', '.join(trained)}); two collections, one dataset")
    elif shipped:
        source = f"the RL experts baku ships (--experts shipped: all {len(shipped)} tasks)"
    else:
        source = ("RL experts trained here by `baku experts dmc` (baku ships none for these tasks; "
                  "the paper's DrQ-v2 demonstrations are not published)")
    runs, reports = method_steps(st, data, tasks, [
        Evaluation("normalized return (return / 1000)", "10 episodes per task", "eval", 10)])
    return Recipe("dmc", tasks, f"{len(tasks) or '?'} tasks x {cfg.demos_per_task} state demonstrations from "
                  + source, paper_line("dmc", spec, "--tasks paper"), steps + runs, spec, reports)


BUILDERS = {"metaworld": metaworld, "libero": libero, "dmc": dmc}


def recipe(st: Settings) -> Recipe:
    return BUILDERS[st.suite](st)
