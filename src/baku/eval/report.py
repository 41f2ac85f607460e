"""Evaluation report folder: JSON, Markdown table, per-task bar chart, episode videos.

Layout::

    REPORT/
      results.json       everything ``evaluate_policy`` returns (per-episode seeds and outcomes included;
                         ``settings`` and ``weights_sha256`` identify the run, as ``baku eval merge`` checks)
      results.md         per-task success with 95% Wilson intervals, the suite mean, the protocol
      success.png        per-task success bars with interval whiskers, the mean as a line
      videos/<task>_ep<k>_<success|failure>.mp4   one file per episode (the first few of each task;
                                                  return-scored suites: <task>_ep<k>_return<R>.mp4)

Plots use matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from baku.suites.metric import Metric
from baku.train.logger import read_log


class VideoWriter:
    """Writes one MP4 per episode from uint8[H, W, 3] frames, upscaled for viewing."""

    def __init__(self, folder: str | os.PathLike, fps: float = 30.0, min_size: int = 256, score: bool = False):
        self.folder, self.fps, self.min_size = Path(folder), float(fps), min_size
        self.score = score
        """Return-scored suites (DMC) name a file by its episode return, not success/failure."""

    def _scale(self, size: int) -> int:
        # Integer upscaling keeps pixels sharp; H.264 wants sides divisible by 16.
        for k in range(1, 17):
            if size * k >= self.min_size and (size * k) % 16 == 0:
                return k
        return max(1, -(-self.min_size // size))

    def write(self, task: str, episode: int, success: bool, frames: list[np.ndarray], score: float = 0.0) -> str:
        import imageio.v2 as imageio

        self.folder.mkdir(parents=True, exist_ok=True)
        tag = f"return{score:.0f}" if self.score else ("success" if success else "failure")
        path = self.folder / f"{task}_ep{episode:02d}_{tag}.mp4"
        k = self._scale(frames[0].shape[0])
        tmp = path.with_name(f".{path.stem}.tmp.mp4")
        with imageio.get_writer(tmp, fps=self.fps, codec="libx264", quality=7, macro_block_size=1,
                                ffmpeg_log_level="error") as w:
            for f in frames:
                w.append_data(np.repeat(np.repeat(f, k, axis=0), k, axis=1) if k > 1 else f)
        os.replace(tmp, path)
        return str(path)


def collate(head: dict, s: dict, results: dict[str, list[dict]], timing: dict) -> dict[str, Any]:
    """The results dict from per-episode rows ({task: [row]}) and the settings ``s``; shared by a run and
    ``baku.eval.shard.merge_parts``, so a merged report is computed exactly as an unsharded one. Tasks
    without rows (a shard that holds none of their episodes) are left out."""
    from baku.eval.outcome import rule_summaries
    from baku.eval.stats import summarize, summarize_returns

    metric = Metric.of(s.get("metric"))
    by_return = metric.returns  # DMC: normalized return, no success rules
    scale = float(s.get("return_scale") or 1.0)
    per_task = {}
    for t in s["tasks"]:
        rows = sorted(results.get(t, []), key=lambda r: r["episode"])
        if not rows:
            continue
        score = summarize_returns([r["return"] for r in rows], scale) if by_return else \
            summarize([r["success"] for r in rows])
        per_task[t] = {**score, "instruction": s["instructions"][t],
                       "horizon": s["horizons"][t], "mean_length": float(np.mean([r["length"] for r in rows])),
                       "by_rule": None if by_return else rule_summaries(rows, s["success"], summarize),
                       "episodes_detail": rows}
    every_row = [r for t in per_task for r in per_task[t]["episodes_detail"]]
    everything = [r["success"] for r in every_row]
    mean = summarize_returns([r["return"] for r in every_row], scale) if by_return else summarize(everything)
    return {
        "metric": metric.value,
        "checkpoint": head.get("checkpoint"), "step": head.get("step"), "suite": s["suite"],
        "weights_sha256": head.get("weights_sha256"),
        "success_rule": s["success"],
        "by_rule": None if by_return else rule_summaries(every_row, s["success"], summarize),
        "episodes_per_task": s["episodes"], "render": s["render"], "image_size": s["image_size"],
        "seeds": f"eval seeds 1e9 + {s['seed_offset']} + k, k < {s['episodes']}",
        "ensemble": head.get("ensemble", s["ensemble"]), "tasks": per_task, "mean": mean,
        "settings": s, "timing": timing,
    }


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def _cell(r: dict, bold: bool = False) -> str:
    """``k/n (p%) [lo-hi%]`` of a summary."""
    b = "**" if bold else ""
    lo, hi = r["ci95"]
    return f"{b}{r['successes']}/{r['episodes']} ({_pct(r['rate'])}){b} [{_pct(lo)}-{_pct(hi)}]"


def markdown_returns(results: dict) -> str:
    """results.md of a return-scored suite (DMC): normalized return per task with its t interval."""
    scale = float((results.get("settings") or {}).get("return_scale") or 1000.0)
    lines = [f"# Evaluation: {results['suite']}, checkpoint step {results.get('step')}", "",
             f"- checkpoint: `{results.get('checkpoint')}`",
             f"- {results['episodes_per_task']} episodes per task, {results['seeds']}",
             f"- score: normalized return = episode return / {scale:g} (no success in this suite); 95% Student-t "
             "interval of the mean over episodes", f"- ensembling `{results.get('ensemble')}`", "",
             "| task | instruction | normalized return (95% t CI) | mean return | episodes | horizon |",
             "|---|---|---|---|---|---|"]

    def cell(r, b=""):
        return f"{b}{r['rate']:.3f}{b} [{r['ci95'][0]:.3f}-{r['ci95'][1]:.3f}]"

    for t, r in results["tasks"].items():
        lines.append(f"| {t} | {r['instruction']} | {cell(r)} | {r['mean_return']:.0f} | {r['episodes']} | "
                     f"{r['horizon']} |")
    m = results["mean"]
    lines.append(f"| **mean** | | {cell(m, '**')} | {m['mean_return']:.0f} | {m['episodes']} | |")
    tm = results.get("timing", {})
    if tm.get("wall_s"):
        lines += ["", f"Evaluation took {tm['wall_s']:.0f} s: {tm['env_steps']} policy steps "
                      f"({tm['steps_per_s']:.0f} steps/s including inference)."]
    return "\n".join(lines) + "\n"


def markdown(results: dict) -> str:
    from baku.eval.outcome import RULE_TEXT

    if Metric.of(results.get("metric")).returns:
        return markdown_returns(results)
    m, rule = results["mean"], results["success_rule"]
    # Both rules' columns when the episodes ran to the horizon (rule `last`), else the deciding one.
    rules = list(results.get("by_rule") or {rule: m})
    lines = [f"# Evaluation: {results['suite']}, checkpoint step {results.get('step')}", "",
             f"- checkpoint: `{results.get('checkpoint')}`",
             f"- {results['episodes_per_task']} episodes per task, {results['seeds']}",
             f"- success rule: `{rule}` ({RULE_TEXT[rule]})"
             + ("; every episode ran to its horizon, so both rules are given, from the same episodes"
                if len(rules) > 1 else ""),
             f"- render setting: `{results['render']}`, {results['image_size']}x{results['image_size']} pixels, "
             f"ensembling `{results.get('ensemble')}`"
             + (", per-env (exact) inference" if (results.get("settings") or {}).get("inference") == "exact" else ""),
             "",
             "| task | instruction | " + " | ".join(f"success `{r}` (95% Wilson CI)" for r in rules)
             + " | mean length | horizon |", "|---|---|" + "---|" * len(rules) + "---|---|"]
    for t, r in results["tasks"].items():
        by = r.get("by_rule") or {rule: r}
        lines.append(f"| {t} | {r['instruction']} | " + " | ".join(_cell(by[x]) for x in rules)
                     + f" | {r['mean_length']:.0f} | {r['horizon']} |")
    by = results.get("by_rule") or {rule: m}
    lines.append("| **mean** | | " + " | ".join(_cell(by[x], bold=True) for x in rules) + " | | |")
    tm = results.get("timing", {})
    if tm.get("shards"):
        lines += ["", f"Merged from {tm['shards']} shards: {tm['env_steps']} env steps in {tm['wall_s']:.0f} s of "
                      f"evaluation in all (the longest shard {tm['longest_shard_s']:.0f} s, start-up not counted; "
                      f"{tm['steps_per_s']:.0f} steps/s per shard including "
                      f"{'rendering and ' if tm.get('rendered', True) else ''}inference, up to {tm['workers']} "
                      f"worker processes and {tm['envs']} parallel envs per shard)."]
    elif tm:
        lines += ["", f"Evaluation took {tm['wall_s']:.0f} s after {tm.get('startup_s', 0):.0f} s of start-up: "
                      f"{tm['env_steps']} env steps ({tm['steps_per_s']:.0f} steps/s including "
                      f"{'rendering and ' if tm.get('rendered', True) else ''}inference, "
                      f"{tm['episodes_per_min']:.1f} episodes/min; {tm['workers']} worker processes, "
                      f"{tm['envs']} parallel envs)."]
    return "\n".join(lines) + "\n"


def bar_chart(results: dict, path: str | os.PathLike) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks, rule = list(results["tasks"]), results.get("success_rule", "any")
    rules = [x for x in ("any", "last") if x in (results.get("by_rule") or {})] or [rule]
    labels = [t.removesuffix("-v3") for t in tasks]
    # Full names (LIBERO's run to 90 characters and no abbreviation keeps them apart): the figure grows
    # to hold the rotated labels.
    longest = max(map(len, labels), default=0)
    fig, ax = plt.subplots(figsize=(max(4.0, (0.3 + 0.12 * len(rules)) * len(tasks) + 1.5) + 0.035 * longest,
                                    3.0 + max(1.2, 0.055 * longest)))
    x = np.arange(len(tasks))
    width = 0.8 / len(rules)
    for i, (name, color) in enumerate(zip(rules, ("#9ECAE9", "#4C78A8") if len(rules) > 1 else ("#4C78A8",))):
        per = [(results["tasks"][t].get("by_rule") or {rule: results["tasks"][t]})[name] for t in tasks]
        rates = np.array([r["rate"] for r in per])
        ci = np.array([r["ci95"] for r in per]).reshape(-1, 2)
        err = np.stack([rates - ci[:, 0], ci[:, 1] - rates])
        ax.bar(x + (i - (len(rules) - 1) / 2) * width, rates, width=width, color=color, yerr=err, capsize=3,
               ecolor="#333333", label=f"success rule `{name}`" if len(rules) > 1 else None)
    mean = results["mean"]
    ax.axhline(mean["rate"], color="#E45756", linestyle="--",
               label=f"mean ({rule}) {mean['rate']:.2f} [{mean['ci95'][0]:.2f}, {mean['ci95'][1]:.2f}]")
    ax.set_xticks(x, labels, rotation=60, ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("normalized return (95% t CI)" if Metric.of(results.get("metric")).returns
                  else "success rate (95% Wilson CI)")
    ax.set_title(f"{results['suite']}: {results['episodes_per_task']} episodes/task, step {results.get('step')}")
    ax.legend(loc="lower right", fontsize=8)
    return _save(fig, path)


def _save(fig, path) -> str:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def training_curve(log_jsonl: str | os.PathLike, path: str | os.PathLike) -> str | None:
    """Loss (and validation loss, eval success if logged) against step from a run's ``log.jsonl``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_log(log_jsonl)
    rows = [r for r in rows if "step" in r]
    if not rows:
        return None
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for key, style in (("loss", "-"), ("val_loss", "o--")):
        pts = [(r["step"], r[key]) for r in rows if key in r]
        if pts:
            ax.plot(*zip(*pts), style, label=key)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    evals = [(r["step"], r["eval_success"]) for r in rows if "eval_success" in r]
    if evals:
        ax2 = ax.twinx()
        ax2.plot(*zip(*evals), "s-", color="#E45756", label="eval success")
        ax2.set_ylim(0, 1.05)
        ax2.set_ylabel("eval success")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("training loss")
    return _save(fig, path)


def minutes_at(rows: list[dict]):
    """``minutes(step) -> float`` from the training clock (``train_s``) of a run's log rows, linear between
    logged steps; None when the log has no clock (a run from before the clock was logged)."""
    clock = sorted((r["step"], r["train_s"]) for r in rows if "train_s" in r and "step" in r)
    if not clock:
        return None
    steps, secs = np.array([c[0] for c in clock], float), np.array([c[1] for c in clock], float)
    return lambda step: float(np.interp(step, steps, secs)) / 60


def success_points(rows: list[dict]) -> dict[str, list[tuple[float, float]]]:
    """{eval key: [(training minutes, success)]} from log rows; {} without training clock or evaluations."""
    minutes = minutes_at(rows)
    evals = [r for r in rows if "eval_success" in r and "step" in r]
    if minutes is None or not evals:
        return {}
    return {key: sorted((minutes(r["step"]), float(r[key])) for r in evals if key in r)
            for key in ("eval_success", "eval_success_any", "eval_success_last")}


def success_curve(log_jsonl: str | os.PathLike, path: str | os.PathLike) -> str | None:
    """Evaluation success against training minutes from a run's ``log.jsonl`` (None without evaluations).

    Evaluations are logged at their checkpoint's step; the training clock (``train_s``, logged with
    every training row and continued across resumes) at that step gives the minute, so a user sees
    when more training stops paying.
    """
    rows = read_log(log_jsonl)
    return plot_success(success_points(rows), path)


def plot_success(curves: dict[str, list[tuple[float, float]]], path: str | os.PathLike,
                 bands: dict[str, list[tuple[float, float]]] | None = None) -> str | None:
    """Plot ``{eval_success | eval_success_any | eval_success_last | eval_normalized_return: [(minutes, rate)]}`` (None when
    empty); ``bands`` gives the same keys' 95% intervals as [(low, high)], one per point, drawn as whiskers."""
    if not any(curves.values()):
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.8))
    for key, style, label in (("eval_success", "o-", "success"), ("eval_success_any", "s--", "success (any)"),
                              ("eval_success_last", "^--", "success (last)"),
                              ("eval_normalized_return", "d-", "normalized return")):
        pts = curves.get(key)
        if not pts:
            continue
        line, = ax.plot(*zip(*pts), style, label=label)
        if bands and bands.get(key):
            x, y = zip(*pts)
            lo, hi = zip(*bands[key])
            ax.errorbar(x, y, yerr=[np.subtract(y, lo), np.subtract(hi, y)], fmt="none", capsize=3,
                        color=line.get_color())
    what = "normalized return" if set(k for k, v in curves.items() if v) == {"eval_normalized_return"} else "success"
    ax.set_xlabel("training minutes")
    ax.set_ylabel(f"evaluation {what}")
    ax.set_ylim(0, 1.05)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"{what} against training time")
    return _save(fig, path)


def write_report(results: dict, out: str | os.PathLike) -> dict[str, str]:
    """Write results.json / results.md / success.png into ``out``; returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {"json": str(out / "results.json"), "markdown": str(out / "results.md"),
             "chart": bar_chart(results, out / "success.png")}
    Path(files["markdown"]).write_text(markdown(results))
    videos = sorted(str(p) for p in (out / "videos").glob("*.mp4")) if (out / "videos").exists() else []
    files["videos"] = videos
    tmp = out / ".results.json.tmp"
    tmp.write_text(json.dumps({**results, "report": files}, indent=1, default=str))
    os.replace(tmp, files["json"])
    return files
