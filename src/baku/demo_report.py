"""``baku demo``'s ``summary.md``: every sentence from the run's resolved config, its dataset's recorded
collection settings and its measured timings, never from the demo's defaults (a run trained with
``train.precision=fp32`` once said "bf16 autocast" because a template did)."""

from __future__ import annotations

import json
from pathlib import Path


def run_config(s: dict) -> dict:
    """The run's resolved config (its config.json): every sentence of the summary comes from it."""
    try:
        return json.loads(Path(s["files"]["config"]).read_text())
    except (OSError, KeyError, ValueError):
        return {}


def setting_lines(cfg: dict, results: dict) -> tuple[str, str, str]:
    """(title, demonstrations line, training line) from the resolved config and the evaluation results."""
    model, data, train = cfg.get("model", {}), cfg.get("data", {}), cfg.get("train", {})
    obs = data.get("obs", "pixels")
    size = results.get("image_size") or model.get("image_size")
    seen = (f"{size}x{size} pixels, {results.get('render', '?')} render setting" if obs == "pixels" else
            "state observations")
    width = model.get("encoder_width", 64)  # configs written before the key existed had the paper's 64
    paper = (model.get("trunk") == "gpt" and model.get("head") == "mlp" and model.get("mlp_loss", "mse") == "mse"
             and model.get("hidden_dim") == 256 and model.get("n_layer") == 8 and (obs != "pixels" or width == 64))
    encoder = f"image encoder width {width} (the paper: 64), " if obs == "pixels" and width != 64 else ""
    trunk = (f"mlp trunk {model.get('hidden_dim', '?')} wide (the paper: an 8-layer Transformer)"
             if model.get("trunk") == "mlp" else
             f"{model.get('trunk', '?')} trunk {model.get('n_layer', '?')}x{model.get('hidden_dim', '?')}")
    head = model.get("head", "?") + (" head (L1 loss)" if model.get("head") == "mlp" and model.get("mlp_loss") == "l1"
                                     else " head")
    arch = (f"{encoder}{trunk}, {head}, chunk {data.get('chunk', '?')}" + (" (the paper's architecture)"
                                                                        if paper else ""))
    precision = train.get("precision", "precision unknown")
    limit = train.get("time_limit_min") or 0
    suite = {"metaworld": "Meta-World", "libero": "LIBERO"}.get(results.get("suite"), results.get("suite", "?"))
    title = f"# baku demo: BAKU on {suite} from {'pixels' if obs == 'pixels' else 'state'}"
    budget = (f"; training clock limited to {limit:.1f} min (train.time_limit_min, planned from the command's "
              "--minutes budget)" if limit else "")
    return title, seen, f"{arch}, {precision} (as the run resolved train.precision){budget}"


def machine_line(s: dict) -> str:
    """The machine the run measured its timings on, and the training speed it got there."""
    rate = s.get("train_samples_per_s")
    return (f"- machine: {s.get('machine', 'not recorded')}, {s.get('torch_threads', '?')} torch threads"
            + (f"; training ran at {rate:.0f} samples/s" if rate else ""))


def starts_line(s: dict) -> str:
    """The start-state protocol the episodes ran under, and how many evaluation starts a demonstration shared."""
    seen = s.get("seen_starts")
    if s.get("starts") == "benchmark" and seen:
        return (f"- start states: `benchmark` (Meta-World's MT protocol: 50 fixed object/goal variations per task, "
                f"one drawn per seed); {seen['seen']} of {seen['episodes']} evaluation episodes start from a "
                f"variation that a demonstration of their task also started from: {seen['success_seen']} of them "
                f"succeeded, and {seen['success_unseen']} of the other {seen['episodes'] - seen['seen']}")
    return (f"- start states: `{s.get('starts') or 'random'}` (object and goal positions drawn afresh from each "
            "episode's seed: no evaluation episode starts where a demonstration did)")


def tail_text(s: dict) -> str:
    """What the demonstrations hold after the expert's first success ("" for a summary from before it was kept)."""
    tail, kind = s.get("tail"), s.get("after_success")
    if tail is None or kind is None:
        return ""
    if kind == "hold":
        return f", each ending with {tail} steps of the hand held still after the expert's first success"
    return f", each ending {tail} steps of the expert's own actions after its first success"


def summary_md(s: dict, results: dict) -> str:
    lo, hi = s["mean_ci95"]
    t = s["timings_s"]
    from baku.eval.outcome import RULE_TEXT

    rule = s.get("success_rule", "any")
    other = [f"rule `{k}` {v['rate']:.2f} ({v['ci95'][0]:.2f}-{v['ci95'][1]:.2f})"
             for k, v in (s.get("by_rule") or {}).items() if k != rule]
    title, seen, arch = setting_lines(run_config(s), results)
    lines = [title, "",
             f"**Mean success {s['mean_success']:.2f}** (95% Wilson CI {lo:.2f}-{hi:.2f}) over "
             f"{len(s['tasks'])} tasks x {results['episodes_per_task']} episodes, success rule `{rule}` "
             f"({RULE_TEXT[rule]})" + (f"; from the same episodes, {', '.join(other)}" if other else "") + ".", "",
             f"- demonstrations: {s['demos_per_task']} per task from Meta-World's scripted experts "
             f"(the paper: 35 from RL experts){tail_text(s)}, {seen}",
             starts_line(s),
             f"- training: {s['train_steps']} steps at batch {s['batch_size']} (the paper: 600k), {arch}",
             f"- wall time: {s['wall_s'] / 60:.1f} min (start-up {t.get('start-up', 0):.0f} s, collect "
             f"{t.get('collect demonstrations', 0):.0f} s, train "
             f"{t.get('train', 0):.0f} s, evaluate {t.get('evaluate', 0):.0f} s)",
             machine_line(s), "",
             "Files: `results.md` (table), `success.png` (per-task chart), `training_curve.png`, `config.json` "
             "(resolved config), `videos/`.", ""]
    return "\n".join(lines) + "\n" + Path(s["files"]["markdown"]).read_text()
