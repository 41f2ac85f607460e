"""The embedded default main job: Meta-World demonstrations -> BAKU from pixels -> evaluation -> report.

``baku demo`` on a 2-core CPU machine, end to end within a wall-clock budget (``--minutes``, default 25,
so that ``make demo`` with its set-up stays near 30 minutes):

1. **collect** scripted-expert demonstrations for the MT10 tasks at 84x84 (lowpoly render setting:
   shadows, reflections, MSAA off, meshes drawn at a tenth of their triangles), in parallel worker processes;
2. **train** the paper's BAKU architecture (FiLM ResNet-18 stem + 2 stages, 8-layer GPT trunk, MLP
   head, chunk 10, temporal ensembling; where training runs in fp32, the image encoder at half width and
   the paper's MLP-trunk ablation, see ``_FP32_RULES``) for as many steps as the budget
   leaves after collection and a reserve for evaluation (``train.time_limit_min``; a fixed ``--steps``
   instead when ``--minutes 0``), so that a slower CPU trains fewer steps rather than overrunning;
3. **evaluate** 10 episodes per task on evaluation seeds disjoint from the demonstrations;
4. write a **report folder**: resolved config, training curve, success table and chart,
   videos, and ``summary.md`` with the headline numbers and the wall time of each stage.

Every stage is resumable: re-running the same command reuses a finished dataset, resumes an
interrupted training run (with the training budget planned by the first run, ``plan.json``) and
re-evaluates. The trade-off (tasks, demos, minutes) is documented in docs/metaworld.md.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from baku.errors import BakuError

DEFAULT_STEPS = 3000
DEFAULT_DEMOS = 20
DEFAULT_MINUTES = 25.0
MAX_STEPS = 100_000
"""The step cap of a budgeted run (the time limit stops it long before on a CPU)."""


@dataclass
class DemoConfig:
    out: str = "runs/demo"
    tasks: str = "mt10"
    demos: int = DEFAULT_DEMOS
    steps: int = 0
    """Training steps; 0 = as many as the budget allows (``minutes`` must be > 0). With both, a cap."""
    minutes: float = DEFAULT_MINUTES
    """Wall-clock budget of the whole command (collection + training + evaluation); 0 = no budget."""
    batch_size: int = 64
    episodes: int = 10
    image_size: int = 84
    render: str = "lowpoly"
    """Render setting of collection and hence of evaluation (``baku.suites.render``). ``lowpoly`` (fast, with the
    meshes drawn at a tenth of their triangles): on an AMD EPYC Zen 1 collection took 71-74 s against 168-218 and
    evaluation 171-177 s against 277-316, so training got 19-21 of the 25 minutes against 14-17, at the same
    success (docs/metaworld.md)."""
    workers: int = min(2, os.cpu_count() or 1)
    videos: int = 2
    starts: str = "random"
    """Meta-World start states (``baku.suites.metaworld``): ``random`` or ``benchmark`` (Meta-World's MT protocol,
    50 fixed variations per task)."""
    tail: int = 5
    """Frames kept after the expert's first success (``baku collect --tail``). The demo's budget and success were
    measured with 5 of the expert's own actions; Meta-World's collection default is 25 held still."""
    after_success: str = "expert"
    """What those frames record (``baku collect --after-success``): ``expert`` or ``hold`` (the hand held still)."""
    success: str = "any"
    """Evaluation success rule (``baku.eval.outcome``); ``last`` runs every episode to its horizon and
    reports both rules."""
    overrides: tuple[str, ...] = ()
    progress: bool = True


def process_age_s() -> float:
    """Seconds since this process started (Linux; 0 elsewhere): the budget counts Python's and torch's
    start-up too, which a user waits through as well."""
    try:
        start_ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        return max(0.0, uptime - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return 0.0


def _stage(name: str, timings: dict, fn):
    print(f"== {name}", flush=True)
    t0 = time.perf_counter()
    out = fn()
    timings[name] = time.perf_counter() - t0
    print(f"== {name} done in {timings[name]:.0f} s", flush=True)
    return out


class BudgetError(BakuError, ValueError):
    """A --minutes / --steps combination that cannot run (the message names the option)."""


def check_budget(dc: DemoConfig) -> None:
    if dc.minutes < 0 or dc.steps < 0:
        raise BudgetError(f"--minutes={dc.minutes:g} and --steps={dc.steps} must be >= 0")
    if dc.minutes == 0 and dc.steps == 0:
        raise BudgetError("--minutes 0 (no budget) needs a step count: give --steps N")
    from baku.config import MIN_IMAGE_SIZE

    if dc.image_size < MIN_IMAGE_SIZE:  # before collection renders at that size, not at training
        raise BudgetError(f"--image-size={dc.image_size}: must be >= {MIN_IMAGE_SIZE} (the image encoder downsamples "
                          "by 8)")


FP32_ENCODER_WIDTH = 32
"""The demo's image-encoder width where training runs in fp32 (a CPU without native bf16): compute-bound there,
so half the paper's width (~2x the steps in the same minutes) is the better trade. Measured on an AMD EPYC Zen 3,
25-min budget: width 64 0.57 (1,580 steps), 32 0.63 (3,499 steps); width 64 at 41.5 min of training 0.62."""

FP32_TRUNK = "mlp"
"""The demo's observation trunk where training runs in fp32: the paper's MLP-trunk ablation (0.78 against the
Transformer's 0.79 on Meta-World), whose step is 1.39x the 8-layer Transformer's at width 32 on an AMD EPYC Zen 3
(benchmarks/model_step.py). Same success at equal steps there; in the 25-minute budget, one machine, runs interleaved:
0.66-0.73 over four seeds (280/400) against the Transformer's 0.63-0.64 over three (190/300), docs/results.md."""

_TRUNK_KEYS = ("model.trunk", "model.n_layer", "model.n_head", "model.arch")
"""Overrides that say which trunk the user wants: any of them keeps the preset's (the paper's) trunk rule out."""

_FP32_RULES = (
    # (model field, overrides that decide it when given, value in fp32, noun for the log, why in fp32)
    ("encoder_width", ("model.encoder_width",), FP32_ENCODER_WIDTH, "width",
     "compute-bound, so half the paper's 64, which trains ~2x the steps in the same minutes (docs/metaworld.md)"),
    ("trunk", _TRUNK_KEYS, FP32_TRUNK, "trunk",
     "the paper's MLP-trunk ablation, whose step is ~1.4x the Transformer's here (docs/metaworld.md)"),
)
"""Where training runs in fp32 the demo departs from the paper in these model fields. Each field, in order of
precedence: the value given in the overrides (any of its keys), the value of the run being resumed, the paper's
(the preset's) where training runs in bf16 (a CPU with native bf16, or a GPU), the fp32 value otherwise."""


def _given(dc: DemoConfig, keys) -> str | None:
    """The first of ``keys`` set in the demo's overrides, or None."""
    for o in dc.overrides:
        key = o.split("=", 1)[0].strip()
        if key in keys:
            return key
    return None


def _resumed_model(cfg):
    """The model section of the run being resumed (None when this is a fresh run)."""
    existing = Path(cfg.train.out_dir) / cfg.train.run_name / "config.json"
    if not existing.exists():
        return None
    from baku.config import from_dict

    return from_dict(json.loads(existing.read_text())).model


def _precision(cfg) -> tuple[str, str]:
    """(precision, reason) as the trainer will resolve ``cfg.train.precision``."""
    from baku.train.loop import device_type
    from baku.train.precision import resolve_precision

    p = resolve_precision(cfg.train.precision, device_type(cfg.train.device), kernels_available=False)
    return p.precision, p.reason


def fp32_choices(dc: DemoConfig, cfg, precision: tuple[str, str] | None = None) -> dict[str, tuple[object, str]]:
    """{model field: (value, why)} for each of _FP32_RULES. ``precision``: (resolved precision, reason), injected
    by tests; resolved from ``cfg.train`` as the trainer will when None (and only when a rule needs it)."""
    resumed = _resumed_model(cfg)
    out = {}
    for field, keys, fp32_value, noun, fp32_why in _FP32_RULES:
        key = _given(dc, keys)
        if key:
            out[field] = getattr(cfg.model, field), f"{key} given"
        elif resumed is not None:
            out[field] = getattr(resumed, field), f"the {noun} of the run being resumed"
        else:
            precision = precision or _precision(cfg)
            out[field] = ((getattr(cfg.model, field), f"the paper's {noun}; training runs in bf16 ({precision[1]})")
                          if precision[0] == "bf16" else
                          (fp32_value, f"training runs in fp32 ({precision[1]}): {fp32_why}"))
    return out


def train_config(dc: DemoConfig, data: Path, out: Path, time_limit_min: float = 0.0,
                 precision: tuple[str, str] | None = None):
    """The training config of the demo, and why its image encoder and trunk are what they are:
    (config, {"encoder_width": why, "trunk": why}), see _FP32_RULES."""
    from baku.config import apply_overrides, preset

    steps = dc.steps or MAX_STEPS
    cfg = preset("metaworld")
    overrides = [f"data.path={data}", f"train.steps={steps}", f"train.batch_size={dc.batch_size}",
                 f"train.out_dir={out}", "train.run_name=train",
                 f"train.save_every={max(500, steps // 4) if not time_limit_min else 1000}",
                 f"train.log_every={max(10, min(100, steps // 60))}", f"model.image_size={dc.image_size}",
                 f"train.time_limit_min={time_limit_min:.2f}", f"train.progress={str(dc.progress).lower()}",
                 *dc.overrides]
    cfg = apply_overrides(cfg, overrides)
    choices = fp32_choices(dc, cfg, precision)
    return (apply_overrides(cfg, [f"model.{field}={value}" for field, (value, _) in choices.items()]),
            {field: why for field, (_, why) in choices.items()})


EVAL_MARGIN_S = 45.0
"""Start-up of training and evaluation, report and videos: not counted by either clock."""
EVAL_RATE_OF_COLLECT = {"fast": 0.45, "default": 0.45, "lowpoly": 0.25}
"""Evaluation's env steps/s as a fraction of collection's, per render setting (both with the demo's workers; the
policy's inference replaces the scripted expert). ``fast``: seven MT10 demo runs on two CPUs needed 0.43-1.24 for
their evaluation to fit; 0.6 let two of them overrun (an AMD EPYC: 244 s against a 208-s reserve; the Xeon: 189
against 149). ``lowpoly`` renders ~2.3x faster, so inference, which it does not change, is a larger share of an
evaluation step than of a collection step: on an AMD EPYC Zen 1 collection ran at ~257 steps/s and evaluation at
59 (0.23), and 0.45 left a 166-s reserve for a 177-s evaluation; 0.25 covers every episode run to its horizon
at that rate."""


def eval_reserve_s(tasks: list[str], episodes: int, workers: int, collect_steps_per_s: float,
                   render: str) -> float:
    """Seconds to keep for the final evaluation: every episode to its full horizon at EVAL_RATE_OF_COLLECT
    (of the render setting) times the env steps/s collection measured (without a measured rate, 20 steps/s per
    worker: the slowest of seven demo evaluations ran 21 per worker, the fastest 45), plus EVAL_MARGIN_S."""
    from baku.suites import get_suite

    suite = get_suite("metaworld")
    steps = episodes * sum(suite.task(t).horizon for t in tasks)
    rate = EVAL_RATE_OF_COLLECT[render] * collect_steps_per_s if collect_steps_per_s > 0 else 20.0 * workers
    return steps / max(rate, 10.0) + EVAL_MARGIN_S


def collect_config(dc: DemoConfig, data: Path):
    """The demonstrations the demo collects: its tasks, count, image size, render setting, starts and tail."""
    from baku.suites.collect import CollectConfig

    return CollectConfig(suite="metaworld", tasks=dc.tasks, demos=dc.demos, image_size=dc.image_size, out=str(data),
                         workers=dc.workers, render=dc.render, starts=dc.starts, tail=dc.tail,
                         after_success=dc.after_success)


def plan_training(dc: DemoConfig, out: Path, elapsed_s: float, tasks: list[str], collect_rate: float) -> dict:
    """The training time limit (minutes) for this budget, planned once and kept in ``out/plan.json`` so
    that a re-run resumes to the same budget instead of re-planning with the collection already done."""
    path = out / "plan.json"
    if path.exists():
        plan = json.loads(path.read_text())
        if plan.get("minutes") == dc.minutes:
            return plan
    reserve = eval_reserve_s(tasks, dc.episodes, dc.workers, collect_rate, dc.render)
    train_s = dc.minutes * 60 - elapsed_s - reserve if dc.minutes else 0.0
    if dc.minutes and train_s < 60:
        raise BudgetError(f"--minutes {dc.minutes:g} leaves {train_s:.0f} s for training after collection "
                         f"({elapsed_s:.0f} s) and the evaluation reserve ({reserve:.0f} s): give more minutes, "
                         "fewer tasks or episodes")
    plan = {"minutes": dc.minutes, "collect_and_setup_s": round(elapsed_s, 1), "eval_reserve_s": round(reserve, 1),
            "time_limit_min": round(train_s / 60, 2) if dc.minutes else 0.0}
    path.write_text(json.dumps(plan, indent=1))
    return plan


def run_demo(dc: DemoConfig) -> dict:
    """Run every stage; returns the summary (also written to ``<out>/report/summary.json``)."""
    from baku.commands.options import eval_workers
    from baku.data.store import EpisodeStore
    from baku.demo_report import summary_md
    from baku.eval.report import success_curve, training_curve, write_report
    from baku.eval.runner import EvalConfig, evaluate_policy
    from baku.policy import Policy
    from baku.suites.collect import collect
    from baku.suites.metaworld import seen_starts
    from baku.train.checkpoint import trained_steps
    from baku.train.loop import train
    from baku.train.precision import cpu_info

    check_budget(dc)
    out = Path(dc.out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    data, run_dir, report = out / "data", out / "train", out / "report"
    timings: dict[str, float] = {}
    t_all, started_s = time.perf_counter(), process_age_s()
    timings["start-up"] = started_s
    ccfg = collect_config(dc, data)
    collected = _stage("collect demonstrations", timings, lambda: collect(ccfg, progress=dc.progress))
    plan = plan_training(dc, out, time.perf_counter() - t_all + started_s, list(ccfg.tasks),
                         collected.get("steps_per_s", 0.0))
    if plan["time_limit_min"]:
        print(f"== budget {dc.minutes:g} min: collection took {plan['collect_and_setup_s']:.0f} s, "
              f"{plan['eval_reserve_s']:.0f} s kept for evaluation; training gets {plan['time_limit_min']:.1f} min",
              flush=True)
    cfg, why = train_config(dc, data, out, plan["time_limit_min"])
    print(f"== image encoder width {cfg.model.encoder_width}: {why['encoder_width']}", flush=True)
    print(f"== observation trunk {cfg.model.trunk}: {why['trunk']}", flush=True)
    done = trained_steps(run_dir)
    if done >= cfg.train.steps:
        print(f"== train: {run_dir} already has step {done}; skipping")
        timings["train"] = 0.0
    else:
        resume = str(run_dir) if done > 0 else None
        _stage("train", timings, lambda: train(cfg, resume=resume))
    # Inference threads: 1 while a worker renders in another process (see EvalConfig.threads).
    policy = Policy.from_checkpoint(run_dir)
    if report.exists():
        shutil.rmtree(report)  # a re-run re-evaluates; stale videos would mislead
    ecfg = EvalConfig(tasks=None, episodes=dc.episodes, workers=eval_workers(dc.workers), videos=dc.videos,
                      success=dc.success, out=str(report), progress=dc.progress)
    results = _stage("evaluate", timings, lambda: evaluate_policy(policy, ecfg))
    seen = seen_starts(EpisodeStore(data).episodes, results)
    files = write_report(results, report)
    (report / "config.json").write_text((run_dir / "config.json").read_text())
    curve = training_curve(run_dir / "log.jsonl", report / "training_curve.png")
    learning = success_curve(run_dir / "log.jsonl", report / "success_vs_minutes.png")  # with train.eval_every
    wall = time.perf_counter() - t_all + started_s
    steps = trained_steps(run_dir)
    summary = {"report": str(report), "run": str(run_dir), "dataset": str(data), "tasks": results["tasks"] and
               list(results["tasks"]), "demos_per_task": dc.demos, "train_steps": steps,
               "batch_size": dc.batch_size, "budget": plan, "mean_success": results["mean"]["rate"],
               "mean_ci95": results["mean"]["ci95"], "success_rule": results["success_rule"],
               "by_rule": {k: {"rate": v["rate"], "ci95": v["ci95"]} for k, v in results["by_rule"].items()},
               "per_task": {t: r["rate"] for t, r in results["tasks"].items()}, "timings_s": timings,
               "starts": results["settings"].get("starts"), "seen_starts": seen,
               "tail": ccfg.tail, "after_success": ccfg.after_success,
               "wall_s": wall, "expert_success": {t: s["success_rate"] for t, s in collected["expert"].items()},
               "files": {**files, "training_curve": curve, "success_vs_minutes": learning,
                         "config": str(report / "config.json")},
               "machine": f"{cpu_info().describe()}; {os.cpu_count()} CPUs",
               "torch_threads": cfg.train.threads or os.cpu_count(),
               "encoder_width": {"width": cfg.model.encoder_width, "why": why["encoder_width"]},
               "trunk": {"trunk": cfg.model.trunk, "why": why["trunk"]},
               # this invocation's steps over its training time: a resumed run's earlier steps are not in it
               "train_samples_per_s": (round((steps - done) * dc.batch_size / timings["train"], 1)
                                       if timings.get("train") else None)}
    (report / "summary.json").write_text(json.dumps(summary, indent=1))
    (report / "summary.md").write_text(summary_md(summary, results))
    return summary
