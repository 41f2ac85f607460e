"""The paper's protocol per suite as ``baku`` commands: data, training at the paper's settings, evaluation.

The training settings are the suite's preset (``baku.config.presets``, the paper's hyperparameter table);
they are written out on the command line (``train.steps``, ``train.batch_size``) so the plan shows them.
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
scripted planners.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from baku.reproduce import plan as P
from baku.reproduce.plan import Settings, Step

DEFAULT_TASKS = {"metaworld": "paper", "libero": "libero_90", "dmc": "paper"}
PAPER_SCORE = {"metaworld": "BAKU 0.79 mean success over 30 tasks (Table 1)",
               "libero": "BAKU 0.90 on LIBERO-90, 0.86 on LIBERO-10 (Tables 1 and 3)",
               "dmc": "BAKU 0.70 mean normalized return over 9 tasks (Table 1)"}
DEFAULT_SHARDS = {"metaworld": 1, "libero": 10, "dmc": 1}


@dataclass
class Recipe:
    """A suite's plan: what data it needs (in words), the paper's figure to compare with, the steps."""

    suite: str
    tasks: list[str]
    data: str
    paper: str
    steps: list[Step]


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


def train_step(st: Settings, data: Path) -> Step:
    """``baku train SUITE`` at the preset's steps and batch, or ``--resume`` once the run folder exists."""
    from baku.config import preset

    cfg = preset(st.suite)
    run = st.out / "runs" / "baku"
    if (run / "config.json").is_file():
        argv = ["baku", "train", "--resume", str(run)]
    else:
        argv = ["baku", "train", st.suite, f"data.path={data}", f"train.steps={cfg.train.steps}",
                f"train.batch_size={cfg.train.batch_size}", f"train.out_dir={run.parent}", f"train.run_name={run.name}"]
    done, why = P.trained(run, cfg.train.steps)
    return Step("train", argv, str(run), done, why, "train", {"step": float(cfg.train.steps)},
                needs=f"the dataset {data}")


def eval_steps(st: Settings, label: str, out: Path, episodes: int, tasks: list[str], extra: list[str],
               rule: str | None = None) -> list[Step]:
    """One ``baku eval`` step, or ``--shards`` of them and a ``baku eval merge``, writing the report ``out``."""
    from baku.config import preset

    run, step = st.out / "runs" / "baku", preset(st.suite).train.steps
    base = ["baku", "eval", str(run), "--episodes", str(episodes), *extra, "--workers", str(st.workers)]
    units = {"episode": float(episodes * len(tasks)), "env step": float(episodes * _horizons(st.suite, tasks))}
    whole, why = P.evaluated(out, episodes, rule, step)
    if st.shards <= 1:
        return [Step(f"eval, {label}", base + ["--out", str(out)], str(out / "results.json"), whole, why, "eval", units,
                     needs=f"the trained run {run}")]
    n = st.shards
    steps = []
    for k in range(n):
        done, part_why = P.part_written(out, k, n, step)
        steps.append(Step(f"eval, {label}, shard {k + 1} of {n}", base + ["--shard", f"{k}/{n}", "--out", str(out)],
                          str(out), whole or done, why if whole else part_why, "eval",
                          {u: v / n for u, v in units.items()}, needs=f"the trained run {run}"))
    steps.append(Step(f"merge, {label}", ["baku", "eval", "merge", str(out), "--out", str(out)],
                      str(out / "results.json"), whole, why, "merge", needs=f"the {n} parts in {out}"))
    return steps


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
    evals = eval_steps(st, "the paper's last-step rule and Meta-World's any-step rule", st.out / "eval",
                       10, tasks, ["--success", "last", "--starts", "benchmark"], rule="last")
    return Recipe("metaworld", tasks, f"{len(tasks) or '?'} tasks x {cfg.demos_per_task} demonstrations at "
                  f"{cfg.model.image_size} px from Meta-World's scripted experts, collected here (the paper's "
                  "RL-expert demonstrations are not published)", PAPER_SCORE["metaworld"],
                  [collect, train_step(st, data), *evals])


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
    steps.append(train_step(st, data))
    steps += eval_steps(st, "the standard protocol (50 fixed initial states)", st.out / "eval-standard", 50,
                        tasks, [])
    steps += eval_steps(st, "the paper's count (10 episodes, initial states 0-9)", st.out / "eval-paper", 10, tasks, [])
    return Recipe("libero", tasks, what, PAPER_SCORE["libero"], steps)


def dmc(st: Settings) -> Recipe:
    from baku.config import preset

    cfg, spec = preset("dmc"), st.tasks or DEFAULT_TASKS["dmc"]
    tasks, data, experts = _tasks("dmc", spec), st.out / "data", st.out / "experts"
    e_done, e_why = P.experts_trained(experts, tasks)
    done, why = P.dataset_complete(data, cfg.demos_per_task)
    steps = [Step("experts", ["baku", "experts", "dmc", "--tasks", spec, "--jobs", str(st.workers),
                              "--out", str(experts)], str(experts), e_done or done, e_why, "experts",
                  {"task": float(len(tasks))}, needs="the dmc extra"),
             Step("collect", ["baku", "collect", "dmc", "--tasks", spec, "--demos", str(cfg.demos_per_task),
                              "--experts", str(experts), "--workers", str(st.workers), "--out", str(data)],
                  str(data), done, why, "collect", {"demo": float(cfg.demos_per_task * len(tasks))},
                  needs=f"the experts in {experts}"),
             train_step(st, data),
             *eval_steps(st, "normalized return (return / 1000)", st.out / "eval", 10, tasks, [])]
    return Recipe("dmc", tasks, f"{len(tasks) or '?'} tasks x {cfg.demos_per_task} state demonstrations from RL "
                  "experts trained here by `baku experts dmc` (the paper's DrQ-v2 demonstrations are not "
                  "published)", PAPER_SCORE["dmc"], steps)


BUILDERS = {"metaworld": metaworld, "libero": libero, "dmc": dmc}


def recipe(st: Settings) -> Recipe:
    return BUILDERS[st.suite](st)
