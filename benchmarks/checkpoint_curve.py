"""Success (or, on DMC, normalized return) against training minutes from evaluations of a run's saved
checkpoints.

Training with ``train.eval_every`` logs the curve as it goes (``success_vs_minutes.png`` in the run
folder). A long run trained without it, or resumed for more minutes, still has its checkpoints: evaluate
each with ``baku eval CKPT --json`` (or take ``benchmarks/metaworld.py``'s result JSON, which evaluates the
last one), then give the JSON files here with the run's ``log.jsonl``. Each evaluation's checkpoint step is
placed at the training minute the log's clock (``train_s``, continued across resumes) gives for it.

    python benchmarks/checkpoint_curve.py --log RUN/log.jsonl --evals e24k.json e32k.json final.json \\
        --out benchmarks/results/curve

Writes ``--out``/success_vs_minutes.png (both success rules where the evaluations recorded both, 95%
Wilson intervals as whiskers; for a return-scored suite, DMC, the suite's mean normalized return with its
95% t interval) and ``--out``/curve.json; prints the table.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_info  # noqa: E402

from baku.suites.metric import Metric  # noqa: E402

RULES = ("any", "last", "return")
SERIES = {"any": "eval_success_any", "last": "eval_success_last", "return": "eval_normalized_return"}


def eval_point(d: dict, source: str) -> dict:
    """One evaluation JSON (``baku eval --json``: ``step``; ``benchmarks/metaworld.py``: ``steps``) as
    {step, rules: {rule: {rate, ci95, successes, episodes}}}."""
    step = d.get("step", d.get("steps"))
    if not isinstance(step, int):
        raise ValueError(f"{source}: no checkpoint step ('step' or 'steps') in the evaluation JSON")
    rules = {}
    if Metric.of(d.get("metric")).returns:  # DMC: the suite mean of the per-task normalized returns
        m = d.get("mean") or {}
        if "rate" not in m:
            raise ValueError(f"{source}: a return-scored evaluation without its 'mean'")
        rules["return"] = {k: m[k] for k in ("rate", "ci95", "episodes") if k in m}
    for rule, r in (d.get("by_rule") or {}).items():
        if rule in RULES and "rate" in r:
            rules[rule] = {k: r[k] for k in ("rate", "ci95", "successes", "episodes") if k in r}
    if not rules:
        raise ValueError(f"{source}: no 'by_rule' success rates or normalized return in the evaluation JSON")
    return {"step": step, "source": source, "rules": rules,
            "success_rule": d.get("success_rule"), "episodes_per_task": d.get("episodes_per_task")}


def curve(rows: list[dict], points: list[dict]) -> list[dict]:
    """Points sorted by step, each with its training minute from the log's clock."""
    from baku.eval.report import minutes_at

    minutes = minutes_at(rows)
    if minutes is None:
        raise ValueError("the run's log.jsonl has no training clock ('train_s'): it predates the clock")
    last = max(r["step"] for r in rows if "train_s" in r and "step" in r)
    out = []
    for p in sorted(points, key=lambda p: p["step"]):
        if p["step"] > last:
            raise ValueError(f"{p['source']}: step {p['step']} is past the log's last clocked step {last}: "
                             "is this the log of the run that saved the checkpoint?")
        out.append({**p, "train_min": round(minutes(p["step"]), 2)})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--log", required=True, help="the run's log.jsonl")
    ap.add_argument("--evals", nargs="+", required=True, help="evaluation JSON files, one per checkpoint")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    from baku.eval.report import plot_success
    from baku.train.logger import read_log

    rows = read_log(a.log)
    pts = curve(rows, [eval_point(json.loads(Path(f).read_text()), f) for f in a.evals])
    lines = {SERIES[r]: [(p["train_min"], p["rules"][r]["rate"]) for p in pts if r in p["rules"]] for r in RULES}
    bands = {SERIES[r]: [tuple(p["rules"][r]["ci95"]) for p in pts if r in p["rules"]] for r in RULES}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    png = plot_success(lines, out / "success_vs_minutes.png", bands)
    record = {"command": " ".join(shlex.quote(x) for x in [sys.executable, *sys.argv]), "machine": machine_info(),
              "log": a.log, "points": pts, "png": png}
    (out / "curve.json").write_text(json.dumps(record, indent=1))
    shown = [r for r in RULES if any(r in p["rules"] for p in pts)]
    names = {"any": "success, any", "last": "success, last", "return": "normalized return"}
    print("| step | training min | " + " | ".join(names[r] for r in shown) + " |\n|---|---|" + "---|" * len(shown))
    for p in pts:
        cell = {r: (f"{p['rules'][r]['rate']:.3f} ({p['rules'][r]['ci95'][0]:.3f}–{p['rules'][r]['ci95'][1]:.3f})"
                    if r in p["rules"] else "—") for r in shown}
        print(f"| {p['step']} | {p['train_min']:.1f} | " + " | ".join(cell[r] for r in shown) + " |")
    print(f"wrote {out / 'curve.json'} and {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
