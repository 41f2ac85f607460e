"""``baku ablate GROUP``: the paper's ablation table, one training run per row, everything else fixed.

Each group lists rows (a label and the config overrides that make the row) and the paper's
success rates for that row (Table "Study of design decisions", LIBERO-90 / Meta-World / DMC).
Every row trains on the same dataset with the same budget and seed, is evaluated on the same
evaluation seeds, and the table reports success with 95% Wilson intervals beside the paper.
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from baku.config import ARCH_OVERRIDES, Config, apply_overrides, model_size_overrides, to_dict
from baku.suites.metric import Metric

PAPER_COLUMNS = ("LIBERO-90", "Meta-World", "DMC")
"""The paper's columns of ``Row.paper``; a suite says which is its own (``Suite.paper_column``)."""


def paper_column(suite: str | None) -> int | None:
    """Index in ``Row.paper`` of ``suite``'s figures; None for a suite the paper has no figures for (and for
    data of no simulated suite)."""
    from baku.suites import is_simulated, suite_type

    return suite_type(suite).paper_column if is_simulated(suite) else None


@dataclass
class Row:
    label: str
    overrides: list[str]
    paper: tuple[float | None, float | None, float | None]  # LIBERO-90, Meta-World, DMC
    eval: dict = field(default_factory=dict)
    """Evaluation settings of this row (``EvalConfig`` fields, e.g. ``ensemble``): a row that differs
    from an earlier one only here reuses that row's trained run instead of training again."""


NONE3 = (None, None, None)


GROUPS: dict[str, list[Row]] = {
    "trunk": [Row("MLP", ["model.trunk=mlp"], (0.81, 0.78, 0.68)),
              Row("Transformer", [], (0.90, 0.79, 0.70))],
    "model_size": [Row(n, model_size_overrides(n), p) for n, p in
                   (("4.4M", (0.85, 0.78, 0.68)), ("10M", (0.90, 0.79, 0.70)), ("31M", (0.87, 0.81, 0.70)),
                    ("114M", (0.19, 0.81, 0.68)))],
    "action_head": [Row(label, [f"model.head={name}"], p) for label, name, p in
                    (("MLP", "mlp", (0.90, 0.79, 0.70)), ("GMM", "gmm", (0.84, 0.65, 0.67)),
                     ("BeT", "bet", (0.89, 0.78, 0.60)), ("VQ-BeT", "vqbet", (0.90, 0.78, 0.70)),
                     ("Diffusion", "diffusion", (0.89, 0.45, 0.61)))],
    "chunking": [Row("without chunking (q=1)", ["data.chunk=1"], (0.76, 0.78, 0.74)),
                 Row("with chunking", [], (0.90, 0.79, 0.70))],
    "history": [Row("no history", [], (0.90, 0.79, 0.70)),
                Row("history, last-step loss", ["data.history=10", "model.history_loss=last"], (0.54, 0.08, 0.37)),
                Row("history, multi-step loss", ["data.history=10", "model.history_loss=all"], (0.90, 0.82, 0.68))],
    # Goal rows without the instruction (the reference's use_language=false, which its instructions pair
    # with goal prompts): model.prompt=goal alone would prompt the goal images after the text token.
    "goal_modality": [Row("Text", [], (0.90, 0.79, None)),
                      Row("Goal image", ["model.prompt=goal", "model.language=false"], (0.88, 0.81, None)),
                      Row("Intermediate image", ["model.prompt=intermediate_goal", "model.language=false"],
                          (0.91, 0.80, None))],
    "film": [Row("without FiLM", ["model.film=false"], (0.87, 0.79, None)),
             Row("with FiLM", [], (0.90, 0.79, None))],
    "encoders": [Row("shared encoder", [], (None, None, None)),
                 Row("separate encoders", ["model.separate_encoders=true"], (None, None, None))],
    "tokens": [Row("separate tokens", [], (None, None, None)),
               Row("one concatenated token", ["model.tokens=concat"], (None, None, None))],
    # Levers beyond the paper (issue 14): training-side rows train; inference-side rows reuse one run.
    "augment": [Row("no augmentation (paper)", [], NONE3),
                Row("random shift, pad 4", ["data.augment=shift", "data.augment_pad=4"], NONE3)],
    "schedule": [Row("constant lr 1e-4 (paper)", [], NONE3),
                 Row("cosine, 200-step warm-up", ["train.schedule=cosine", "train.warmup_steps=200"], NONE3),
                 Row("cosine, 200-step warm-up, lr 3e-4",
                     ["train.schedule=cosine", "train.warmup_steps=200", "train.lr=3e-4"], NONE3)],
    "ema": [Row("no EMA (paper)", [], NONE3), Row("EMA 0.999", ["train.ema=0.999"], NONE3)],
    "loss": [Row("squared error (paper, up to scale)", [], NONE3),
             Row("absolute error (L1, as ACT)", ["model.mlp_loss=l1"], NONE3)],
    # The paper's Table 1: BAKU against its baselines on the same data (baku compare adds per-task rows and
    # parameter counts; docs/baselines.md). The paper's real-robot column is not a suite here.
    "baselines": [Row("BAKU", [], (0.90, 0.79, 0.70)), Row("RT-1", ARCH_OVERRIDES["rt1"], (0.16, 0.65, 0.66)),
                  Row("MT-ACT", ARCH_OVERRIDES["mtact"], (0.54, 0.13, 0.59))],
    "inference": [Row("temporal ensembling, m = 0.01 (paper)", [], NONE3, eval={"ensemble": "exp"}),
                  Row("open-loop chunks", [], NONE3, eval={"ensemble": "open_loop"}),
                  Row("first action only", [], NONE3, eval={"ensemble": "first"})],
}


def rows(group: str) -> list[Row]:
    from baku.cli import UserError

    if group not in GROUPS:
        raise UserError(f"unknown ablation group {group!r}; choose one of {sorted(GROUPS)}")
    return GROUPS[group]


def run_group(group: str, base: Config, out: Path, eval_kw: dict, log=print,
              group_rows: list[Row] | None = None) -> dict:
    """Train + evaluate every row of ``group`` from ``base``; writes ``out/ablation_<group>.{json,md}``.
    ``group_rows``: the group's rows with extra overrides (``baku compare --set``); default ``rows(group)``."""
    group_rows = group_rows or rows(group)
    from baku.train.checkpoint import trained_steps
    from baku.train.loop import train

    out.mkdir(parents=True, exist_ok=True)
    col = paper_column(base.suite)
    table = out / f"ablation_{group}.json"
    prev = json.loads(table.read_text()) if table.exists() else {}
    results = {"group": group, "suite": base.suite, "steps": base.train.steps, "dataset": base.data.path,
               "rows": []}
    trained: dict[str, tuple[Path, float]] = {}  # training config -> (run, train seconds) of this group
    for i, row in enumerate(group_rows):
        cfg = copy.deepcopy(base)  # a fresh copy per row
        apply_overrides(cfg, [*row.overrides, f"train.out_dir={out}", f"train.run_name={group}-{i}"])
        log(f"[ablate {group}] row {i + 1}/{len(group_rows)}: {row.label} "
            f"{row.overrides or '(base)'}{f' eval {row.eval}' if row.eval else ''}")
        key = json.dumps({**to_dict(cfg), "train": {**to_dict(cfg)["train"], "run_name": ""}}, sort_keys=True)
        run_dir = out / f"{group}-{i}"
        done, finished = trained_steps(run_dir), trained_out(run_dir, cfg)
        t0 = time.time()
        if key in trained:  # differs from an earlier row only in evaluation: the same weights
            run_dir, train_s = trained[key]
            done, finished = trained_steps(run_dir), trained_out(run_dir, cfg)
            log(f"[ablate {group}] evaluating {run_dir} (trained for an earlier row)")
        else:
            if not finished:  # a re-run of the same command resumes: finished rows are kept
                train(cfg, resume=str(run_dir) if done else None)
            else:
                log(f"[ablate {group}] {run_dir} already trained to step {done}; reusing it")
            train_s = time.time() - t0 if not finished else _previous(prev, i, "train_s", 0.0)
            trained[key] = (run_dir, train_s)
        entry = {"label": row.label, "overrides": row.overrides, "eval": row.eval, "run": str(run_dir),
                 "train_s": round(train_s, 1), "paper": row.paper[col] if col is not None else None}
        if eval_kw is not None:
            from baku.eval.runner import evaluate_checkpoint

            ev_dir = out / f"{group}-{i}-eval"
            rule = eval_kw.get("success", "any")
            res = json.loads((ev_dir / "results.json").read_text()) if finished and (
                ev_dir / "results.json").exists() else None
            reusable = res is not None and (Metric.of(res.get("metric")).returns  # DMC: no success rule
                                            or res.get("success_rule", "any") == rule)
            if not reusable:  # reuse only an evaluation under this rule
                res = evaluate_checkpoint(run_dir, out=ev_dir, **{**eval_kw, **row.eval})
            entry.update({"success": res["mean"]["rate"], "ci95": res["mean"]["ci95"],
                          "metric": Metric.of(res.get("metric")).value, "episodes": res["mean"]["episodes"],
                          "success_rule": None if Metric.of(res.get("metric")).returns else rule,
                          "by_rule": {k: {"rate": v["rate"], "ci95": v["ci95"]}
                                      for k, v in (res.get("by_rule") or {}).items()}})
        results["rows"].append(entry)
        (out / f"ablation_{group}.json").write_text(json.dumps(results, indent=2))
    (out / f"ablation_{group}.md").write_text(markdown(results))
    return results


def trained_out(run_dir: Path, cfg: Config) -> bool:
    """The run has its whole budget: train.steps, or train.time_limit_min of training clock (``train_s``, continued
    across resumes), after which a resumed run trains nothing. Its evaluation can then be reused."""
    from baku.train.checkpoint import trained_steps
    from baku.train.logger import last_logged

    done = trained_steps(run_dir)
    limit_s = cfg.train.time_limit_min * 60.0
    return done >= cfg.train.steps or (done > 0 and limit_s > 0
                                       and last_logged(Path(run_dir) / "log.jsonl", "train_s") >= limit_s - 1.0)


def _previous(prev: dict, i: int, key: str, default):
    """A value from the row's entry in an earlier run's table (for rows that are reused)."""
    rows_ = prev.get("rows", [])
    return rows_[i].get(key, default) if i < len(rows_) else default


def markdown(results: dict) -> str:
    evaluated = [r for r in results["rows"] if "success" in r]
    if evaluated and all(Metric.of(r.get("metric")).returns for r in evaluated):
        return _return_markdown(results)
    rule = evaluated[0].get("success_rule", "any") if evaluated else "any"
    # Rule `last` ran every episode to its horizon: both rules' columns, from the same episodes.
    both = bool(evaluated) and all(len(r.get("by_rule") or {}) > 1 for r in evaluated)
    cols = ["any", "last"] if both else [rule]
    lines = [f"Ablation **{results['group']}** on {results['suite']} ({results['steps']} steps, dataset "
             f"`{results['dataset']}`), one run per row, everything else fixed; success rule `{rule}`"
             + (" (both rules given, from the same episodes)." if both else "."), "",
             "| variant | " + " | ".join(f"success `{c}` (95% CI)" for c in cols) + " | paper | train time | "
             "success per train hour |", "|---|" + "---|" * len(cols) + "---|---|---|"]
    for r in results["rows"]:
        cells = []
        for c in cols:
            v = (r.get("by_rule") or {}).get(c) or ({"rate": r["success"], "ci95": r["ci95"]} if "success" in r
                                                      else None)
            cells.append("—" if v is None else f"{v['rate']:.2f} [{v['ci95'][0]:.2f}, {v['ci95'][1]:.2f}]")
        lines.append(f"| {r['label']} | " + " | ".join(cells) + f" | {_tail_cells(r)} |")
    return "\n".join(lines) + "\n"


def _tail_cells(r: dict) -> str:
    """A row's paper, train time and score-per-train-hour cells."""
    paper = "—" if r["paper"] is None else f"{r['paper']:.2f}"
    per_hour = f"{r['success'] / (r['train_s'] / 3600):.2f}" if "success" in r and r["train_s"] > 0 else "—"
    return f"{paper} | {r['train_s'] / 60:.1f} min | {per_hour}"


def _return_markdown(results: dict) -> str:
    """The table of a return-scored suite (DMC): normalized return with its t interval, no success rule."""
    lines = [f"Ablation **{results['group']}** on {results['suite']} ({results['steps']} steps, dataset "
             f"`{results['dataset']}`), one run per row, everything else fixed; score: normalized return "
             "(episode return / 1000), 95% Student-t interval of the mean over episodes.", "",
             "| variant | normalized return (95% CI) | paper | train time | return per train hour |",
             "|---|---|---|---|---|"]
    for r in results["rows"]:
        cell = f"{r['success']:.3f} [{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}]" if "success" in r else "—"
        lines.append(f"| {r['label']} | {cell} | {_tail_cells(r)} |")
    return "\n".join(lines) + "\n"
