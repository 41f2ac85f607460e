"""The reproduction's result: every method's report beside the paper's figure, as a markdown table.

One row per method, one column per evaluation of the plan (Meta-World's adds Meta-World's any-step rule
from the same episodes), then the paper's figure for the task set (Table 1; LIBERO-10: BAKU and MT-ACT).
A report not written yet is named with its path, so a partial table says what is left. ``baku reproduce``
prints it when its steps have run (and with ``--dry-run`` once any report exists) and writes it to
``OUT/table.md``.
"""

from __future__ import annotations

import json
from pathlib import Path

from baku.reproduce import LABELS
from baku.reproduce.recipes import SCORE, Recipe, Report, paper_figures
from baku.suites import suite_type

TABLE = "table.md"


def _report(r: Report) -> dict:
    try:
        d = json.loads((r.path / "results.json").read_text())
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) and isinstance(d.get("mean"), dict) else {}


def _cell(v: dict | None) -> str:
    if not v or v.get("rate") is None:
        return "—"
    ci = v.get("ci95")
    return f"{v['rate']:.2f}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")


def has_reports(rec: Recipe) -> bool:
    return any(_report(r) for r in rec.reports)


def markdown(rec: Recipe) -> str:
    """The table of ``rec``'s reports (those written so far) beside the paper's figures."""
    where, paper = paper_figures(rec.suite, rec.spec)
    labels = list(dict.fromkeys(r.label for r in rec.reports))
    methods = list(dict.fromkeys(r.method for r in rec.reports))
    found = {(r.method, r.label): (r, _report(r)) for r in rec.reports}
    extra = {}  # report label -> the other success rule its reports also have (Meta-World: any-step)
    for label in labels:
        rules = [set(d.get("by_rule") or {}) - {d.get("success_rule")} for m in methods
                 for _, d in [found[(m, label)]] if d]
        common = set.intersection(*rules) if rules else set()
        if common:
            extra[label] = sorted(common)
    suite = suite_type(rec.suite)
    score = SCORE[rec.suite] + (f" (return / {suite.return_scale:g})" if suite.metric.returns else "")
    head = ["method"]
    for label in labels:
        head.append(label)
        head += [f"rule `{k}`, same episodes" for k in extra.get(label, [])]
    head.append(f"paper, {where}" if where else "paper (no figure for this task set)")
    lines = [f"baku reproduce {rec.suite} ({rec.spec}, {len(rec.tasks) or '?'} tasks): {score} per method, 95% "
             f"intervals; every method on the same dataset and evaluation seeds", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in methods:
        row = [LABELS[m]]
        for label in labels:
            r, d = found[(m, label)]
            row.append(_cell(d.get("mean")) if d else f"not yet (`{r.path / 'results.json'}`)")
            row += [_cell((d.get("by_rule") or {}).get(k)) for k in extra.get(label, [])]
        row.append(f"{paper[m]:.2f}" if m in paper else "—")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def write(rec: Recipe, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / TABLE
    path.write_text(markdown(rec))
    return path
