"""``baku compare``: the paper's Table 1 rebuilt on one dataset — BAKU, RT-1 and MT-ACT trained with the same
steps, batch and seed, evaluated on the same seeds, side by side with the paper's numbers.

The runs are ``baku ablate baselines`` (``baku.ablate.run_group``: one run per method, re-running resumes
unfinished runs and reuses finished runs and evaluations); this adds what a comparison needs beside the
success column: per-task rows, each method's parameter count, training steps and time. Writes
``compare.json`` and ``compare.md`` into the output folder.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from baku.ablate import GROUPS, PAPER_COLUMNS, Row, paper_column, run_group
from baku.config import Config, ConfigError
from baku.models.arch import ARCHITECTURES
from baku.suites.metric import Metric

GROUP = "baselines"
ARCH_OF_LABEL = {a.label: a.name for a in ARCHITECTURES.values()}  # the group's rows are labelled as the paper


def rows_with(extra: dict[str, list[str]] | None) -> list[Row]:
    """The group's rows, each with the overrides given for its architecture appended (``--set rt1:key=value``)."""
    extra = extra or {}
    return [replace(r, overrides=r.overrides + list(extra.get(ARCH_OF_LABEL[r.label], []))) for r in GROUPS[GROUP]]


def _params(run: str) -> int:
    from baku.policy import Policy

    return int(Policy.from_checkpoint(run, runtime="torch").model.param_counts()["total"])


def run_compare(base: Config, out: Path, eval_kw: dict | None, extra: dict[str, list[str]] | None = None,
                log=print) -> dict:
    """Train (or resume) and evaluate the three methods; returns and writes the comparison."""
    from baku.train.checkpoint import trained_steps

    if base.model.arch != "baku":  # the BAKU row is the base config itself; each baseline adds its own settings
        raise ConfigError(f"model.arch={base.model.arch}: baku compare starts from BAKU's settings (a suite preset "
                          f"such as metaworld or libero, not {base.preset}); each baseline adds the authors' own")
    out = Path(out)
    res = run_group(GROUP, base, out, eval_kw, log=log, group_rows=rows_with(extra))
    methods = []
    for row in res["rows"]:
        m = {"method": row["label"], "arch": ARCH_OF_LABEL[row["label"]], "overrides": row["overrides"],
             "run": row["run"], "steps": trained_steps(row["run"]), "train_s": row["train_s"],
             "params": _params(row["run"]), "paper": row["paper"]}
        if "success" in row:
            ev = json.loads((Path(f"{row['run']}-eval") / "results.json").read_text())
            m.update({"success": row["success"], "ci95": row["ci95"], "episodes": row["episodes"],
                      "metric": Metric.of(ev.get("metric")).value, "success_rule": ev.get("success_rule"),
                      "by_rule": {k: {"rate": v["rate"], "ci95": v["ci95"]}
                                  for k, v in (ev.get("by_rule") or {}).items()},
                      "tasks": {t: {"rate": r["rate"], "ci95": r["ci95"], "episodes": r["episodes"]}
                                for t, r in ev["tasks"].items()}})
        methods.append(m)
    col = paper_column(base.suite)
    result = {"suite": base.suite, "paper_column": None if col is None else PAPER_COLUMNS[col], "dataset": base.data.path, "steps": base.train.steps,
              "batch_size": base.train.batch_size, "seed": base.train.seed, "methods": methods}
    (out / "compare.json").write_text(json.dumps(result, indent=2))
    (out / "compare.md").write_text(markdown(result))
    return result


def _duration(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.1f} h"


def _cell(v: dict | None) -> str:
    return "—" if v is None else f"{v['rate']:.2f} [{v['ci95'][0]:.2f}, {v['ci95'][1]:.2f}]"


def _rule_text(r: dict) -> tuple[str, list[str]]:
    """(sentence naming the success rule, the other rules every method also has from the same episodes)."""
    from baku.eval.outcome import RULE_TEXT

    ev = [m for m in r["methods"] if "success" in m]
    rules = {m.get("success_rule") for m in ev}
    if not ev or rules == {None} or Metric.of(ev[0].get("metric")) is not Metric.SUCCESS:
        return "", []
    if len(rules) > 1:
        return " Methods were evaluated under different success rules; see each run's results.json.", []
    rule = rules.pop()
    others = [k for k in ev[0].get("by_rule", {}) if k != rule and all(k in m.get("by_rule", {}) for m in ev)]
    text = f" Success rule `{rule}` ({RULE_TEXT.get(rule, rule)})" + (
        f"; `{'`, `'.join(others)}` from the same episodes in its own column." if others else ".")
    return text, others


def markdown(r: dict) -> str:
    col = r["paper_column"] or "no paper column for this suite"
    rule_text, others = _rule_text(r)
    by_return = any(Metric.of(m.get("metric")).returns for m in r["methods"])
    score = ("Score: normalized return (episode return / 1000), 95% Student-t intervals of the mean over episodes."
             if by_return else "95% Wilson intervals.")
    lines = [f"BAKU vs. RT-1 vs. MT-ACT on {r['suite']} (dataset `{r['dataset']}`): {r['steps']} steps, batch "
             f"{r['batch_size']}, seed {r['seed']} for every method, evaluated on the same seeds; paper: Table 1, "
             f"{col}. {score}{rule_text}", "",
             "| method | ours (95% CI) | " + "".join(f"rule `{k}` (95% CI) | " for k in others)
             + "paper | parameters | steps | train time |", "|---|---|" + "---|" * len(others) + "---|---|---|---|"]
    for m in r["methods"]:
        ours = _cell({"rate": m["success"], "ci95": m["ci95"]}) if "success" in m else "not evaluated"
        extra = "".join(f"{_cell(m.get('by_rule', {}).get(k))} | " for k in others)
        paper = "—" if m["paper"] is None else f"{m['paper']:.2f}"
        lines.append(f"| {m['method']} | {ours} | {extra}{paper} | {m['params'] / 1e6:.2f}M | {m['steps']} | "
                     f"{_duration(m['train_s'])} |")
    tasks = list(dict.fromkeys(t for m in r["methods"] for t in m.get("tasks", {})))
    if tasks:
        lines += ["", "Per task:", "", "| task | " + " | ".join(m["method"] for m in r["methods"]) + " |",
                  "|---|" + "---|" * len(r["methods"])]
        for t in tasks:
            lines.append(f"| {t} | " + " | ".join(_cell(m.get("tasks", {}).get(t)) for m in r["methods"]) + " |")
    lines += ["", "Each method's settings are the authors' (docs/baselines.md); overrides per method:", ""]
    lines += [f"- {m['method']}: {' '.join(m['overrides']) or '(the preset)'}" for m in r["methods"]]
    return "\n".join(lines) + "\n"
