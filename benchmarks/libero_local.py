"""``benchmarks/libero.py local``: scripted experts -> collect -> import -> train -> evaluate as one resumable command.

The stages, each a baku command run as a subprocess (its own progress bar and ETA on the terminal):

    collect  baku collect libero   OUT/demos      (resumes itself; done when expert_success.json names every task)
    import   baku import libero    OUT/data       (done when the dataset exists; redone only if it is missing)
    train    baku train libero     OUT/runs/baku  (resumes itself; done at train.time_limit_min or train.steps)
    eval     baku eval             OUT/runs/baku-eval/results.json
  or, with --methods beyond baku:
    compare  baku compare libero   OUT/compare/compare.json (BAKU, RT-1 and MT-ACT at the same minutes each)

Each stage's time is estimated from measured rates (``benchmarks/results/libero-render/*.json``: env steps/s,
reset and build per render setting; ``benchmarks/results/libero-smoke/smoke.json``: policy time per evaluation
step and import rate; an interrupted collection's own attempts once it has some), under stated assumptions.
The report (``OUT/local.md``, ``OUT/local.json``) puts the experts' success per task beside each method's, each
with its 95% Wilson interval.
"""

from __future__ import annotations

import json
import math
import shlex
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
DEFAULT_TASKS = "libero_object,libero_spatial,libero_goal"
METHODS = {"baku": "BAKU", "rt1": "RT-1", "mtact": "MT-ACT"}
CAP_INDEX, HOLD = 5, 11  # steps stepped before recording; steps recorded after the first success
# Used only where no measurement is at hand (each says so in the plan):
ASSUMED = {"expert_success": 0.8, "demo_frac_of_horizon": 0.5, "policy_s": 0.25, "import_steps_per_s": 800.0}
FALLBACK_RENDER = {"benchmark": (3.1, 1.5, 10.0), "fast": (5.1, 1.3, 7.0), "lowpoly": (13.1, 1.1, 9.4)}


def rates(results: Path = RESULTS) -> dict:
    """Measured costs: per render setting env steps/s, reset s and build s; policy s per eval step; import steps/s."""
    out = {"render": {k: dict(zip(("env_steps_per_s", "reset_s", "build_s"), v)) for k, v in FALLBACK_RENDER.items()},
           "source": {"render": "docs/libero.md (loaded 2-core figures)"}}
    for f in sorted((results / "libero-render").glob("*.json")):
        rows = json.loads(f.read_text()).get("rows", [])
        for r in rows:
            out["render"][r["setting"]] = {k: r[k] for k in ("env_steps_per_s", "reset_s", "build_s")}
        if rows:
            out["source"]["render"] = str(f.relative_to(results.parent.parent))
    out["policy_s"], out["import_steps_per_s"] = ASSUMED["policy_s"], ASSUMED["import_steps_per_s"]
    smoke = results / "libero-smoke" / "smoke.json"
    if smoke.exists():
        s = json.loads(smoke.read_text())
        t, st = s["eval"]["timing"], s["settings"]
        bench = out["render"]["benchmark"]
        n_tasks, workers = len(s["tasks"]), max(1, t["workers"])
        # Each worker's wall time less its builds and resets, per step, less the env step: the policy's share.
        busy = t["wall_s"] * workers - n_tasks * bench["build_s"] - n_tasks * st["episodes"] * bench["reset_s"]
        out["policy_s"] = max(0.0, busy / max(1, t["env_steps"]) - 1 / bench["env_steps_per_s"])
        recorded = sum(r["env_steps"] for r in s["timings"]["record"]) - CAP_INDEX * n_tasks * st["demos"]
        out["import_steps_per_s"] = recorded / max(s["timings"]["import_s"], 1e-3)
        out["source"]["policy_and_import"] = str(smoke.relative_to(results.parent.parent))
    return out


def paths(out: Path) -> dict:
    out = Path(out)
    return {"demos": out / "demos", "data": out / "data", "runs": out / "runs", "run": out / "runs" / "baku",
            "eval": out / "runs" / "baku-eval", "compare": out / "compare", "md": out / "local.md",
            "json": out / "local.json"}


def overrides(args) -> list[str]:
    """``--set KEY=VALUE`` training overrides (baku config keys), passed to `baku train` / `baku compare` as given."""
    sets = list(getattr(args, "set", None) or [])
    bad = [s for s in sets if "=" not in s or s.startswith("=")]
    if bad:
        raise SystemExit(f"--set takes KEY=VALUE (got {', '.join(map(repr, bad))})")
    return sets


def _q(cmd: list[str]) -> str:
    return " ".join(shlex.quote(c) for c in cmd)


def _collect_measured(demos_dir: Path) -> dict | None:
    """Mean seconds and kept fraction of the attempts an interrupted collection has made (None before any)."""
    recs = []
    for log in demos_dir.glob(".collect/*/attempts.jsonl"):
        recs += [json.loads(ln) for ln in log.read_text().splitlines() if ln.strip()]
    if not recs:
        return None
    return {"attempts": len(recs), "secs": sum(r.get("secs", 0.0) for r in recs) / len(recs),
            "kept": sum(bool(r.get("kept")) for r in recs) / len(recs)}


def expert_summary(demos_dir: Path) -> dict:
    p = Path(demos_dir) / "expert_success.json"
    return json.loads(p.read_text()).get("tasks", {}) if p.exists() else {}


def train_done(run: Path, minutes: float) -> bool:
    """A run trained to its budget: its training clock reached ``minutes`` or its checkpoint reached train.steps."""
    run = Path(run)
    if not (run / "checkpoints" / "latest").exists() or not (run / "config.json").exists():
        return False
    from baku.train.checkpoint import trained_steps
    from baku.train.logger import last_logged

    if minutes > 0 and last_logged(run / "log.jsonl", "train_s") >= minutes * 60 - 1:
        return True
    return trained_steps(run) >= json.loads((run / "config.json").read_text())["train"]["steps"]


def plan(args, tasks: dict[str, int], cores: int, rate: dict) -> list[dict]:
    """The stages: name, cmd, needs, output, done (and why), estimate_s, basis. ``tasks``: task -> horizon."""
    p, baku = paths(args.out), [sys.executable, "-m", "baku"]
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if not methods or set(methods) - set(METHODS):
        raise SystemExit(f"--methods: choose from {', '.join(METHODS)} (got {args.methods!r})")
    r = rate["render"][args.render]
    par = max(1, min(args.workers, cores))
    stages = []
    # collect
    summary, measured = expert_summary(p["demos"]), _collect_measured(p["demos"])
    left = [t for t in tasks if t not in summary]
    p_ok = measured["kept"] if measured and measured["attempts"] >= 10 else ASSUMED["expert_success"]
    if measured:
        attempt_s = {t: measured["secs"] for t in tasks}
        basis = f"this collection's {measured['attempts']} attempts so far: {measured['secs']:.0f} s each"
    else:
        attempt_s = {t: r["reset_s"] + (p_ok * (ASSUMED["demo_frac_of_horizon"] * h + HOLD)
                                        + (1 - p_ok) * h + CAP_INDEX) / r["env_steps_per_s"] for t, h in tasks.items()}
        basis = (f"{r['env_steps_per_s']} env steps/s ({args.render}); assumed expert success {p_ok:.0%} and demos "
                 f"of {ASSUMED['demo_frac_of_horizon']:.0%} of the horizon")
    need = math.ceil(args.demos / max(p_ok, 0.05))
    collect_s = sum(need * attempt_s[t] + r["build_s"] for t in left) / par
    stages.append({"name": "collect", "cmd": baku + ["collect", "libero", "--tasks", args.tasks, "--demos", str(args.demos),
                                                     "--image-size", str(args.image_size), "--render", args.render,
                                                     "--workers", str(args.workers), "--out", str(p["demos"])],
                   "needs": f"the LIBERO simulator; {len(tasks)} tasks x {args.demos} demos",
                   "output": str(p["demos"] / "expert_success.json"), "done": not left,
                   "why": f"{len(tasks) - len(left)}/{len(tasks)} tasks finished", "estimate_s": collect_s,
                   "basis": f"~{need} attempts per task, {basis}; {par} at once"})
    # import
    steps = sum(args.demos * ASSUMED["demo_frac_of_horizon"] * h for h in tasks.values())
    stages.append({"name": "import", "cmd": baku + ["import", "libero", str(p["demos"]), "--out", str(p["data"])],
                   "needs": f"{p['demos']}/<task>_demo.hdf5", "output": str(p["data"]),
                   "done": (p["data"] / "index.json").exists(), "why": "the dataset exists",
                   "estimate_s": 5 + steps / rate["import_steps_per_s"],
                   "basis": f"~{steps:.0f} recorded steps at {rate['import_steps_per_s']:.0f} steps/s"})
    budget = [f"data.path={p['data']}", f"train.time_limit_min={args.minutes:g}", f"model.image_size={args.image_size}",
              *overrides(args)]
    eval_s = sum(args.episodes * (r["reset_s"] + h * (1 / r["env_steps_per_s"] + rate["policy_s"]))
                 for h in tasks.values()) / par + r["build_s"] * len(tasks) / par
    eval_basis = (f"at most: every episode to its horizon at {r['env_steps_per_s']} env steps/s + "
                  f"{rate['policy_s']:.2f} s policy per step, {par} workers at once")
    if set(methods) == {"baku"}:
        run = p["run"]
        resume = (run / "config.json").exists()
        cmd = (baku + ["train", "--resume", str(run), f"train.time_limit_min={args.minutes:g}"] if resume else
               baku + ["train", "libero", *budget, f"train.out_dir={p['runs']}", f"train.run_name={run.name}"])
        stages.append({"name": "train", "cmd": cmd, "needs": f"the dataset {p['data']}", "output": str(run),
                       "done": train_done(run, args.minutes), "why": "trained to its budget",
                       "estimate_s": args.minutes * 60 + 60, "basis": f"train.time_limit_min={args.minutes:g} + start-up"})
        res = p["eval"] / "results.json"
        stages.append({"name": "eval", "cmd": baku + ["eval", str(run), "--episodes", str(args.episodes), "--workers",
                                                      str(args.workers), "--out", str(p["eval"])],
                       "needs": f"the run {run}", "output": str(res), "done": _eval_done(res, args.episodes),
                       "why": "results.json exists", "estimate_s": eval_s, "basis": eval_basis})
    else:
        res = p["compare"] / "compare.json"
        stages.append({"name": "compare", "cmd": baku + ["compare", "libero", *budget, "--episodes", str(args.episodes),
                                                         "--workers", str(args.workers), "--out", str(p["compare"])],
                       "needs": f"the dataset {p['data']}", "output": str(res), "done": _compare_done(res),
                       "why": "compare.json has every method evaluated",
                       "estimate_s": 3 * (args.minutes * 60 + 60 + eval_s),
                       "basis": f"BAKU, RT-1 and MT-ACT each: {args.minutes:g} min training + evaluation ({eval_basis})"})
    return stages


def _eval_done(res: Path, episodes: int) -> bool:
    return res.exists() and json.loads(res.read_text()).get("episodes_per_task") == episodes


def _compare_done(res: Path) -> bool:
    return res.exists() and all("success" in m for m in json.loads(res.read_text()).get("methods", []))


def duration(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min" if s < 7200 else f"{s / 3600:.1f} h"


def print_plan(stages: list[dict], out=print) -> float:
    """Print each stage (command, needs, output, estimate or why skipped); returns the seconds still to run."""
    total = 0.0
    for i, s in enumerate(stages, 1):
        state = f"skip ({s['why']})" if s["done"] else f"~{duration(s['estimate_s'])}"
        out(f"[{i}/{len(stages)}] {s['name']}: {state}\n    $ {_q(s['cmd'])}\n    needs: {s['needs']}\n"
            f"    writes: {s['output']}\n    estimate: {duration(s['estimate_s'])} ({s['basis']})")
        total += 0.0 if s["done"] else s["estimate_s"]
    out(f"to run: ~{duration(total)}")
    return total


def method_results(p: dict, methods: list[str]) -> dict[str, dict]:
    """method -> {task: {rate, ci95, episodes}} from the eval's results.json or compare.json (missing: absent)."""
    res = {}
    if set(methods) == {"baku"}:
        f = p["eval"] / "results.json"
        if f.exists():
            res["baku"] = json.loads(f.read_text())["tasks"]
    elif (p["compare"] / "compare.json").exists():
        for m in json.loads((p["compare"] / "compare.json").read_text())["methods"]:
            if m["arch"] in methods and "tasks" in m:
                res[m["arch"]] = m["tasks"]
    return res


def _cell(rate: float | None, ci, n) -> str:
    return "—" if rate is None else f"{rate:.2f} [{ci[0]:.2f}, {ci[1]:.2f}] (n={n})"


def table(tasks: list[str], expert: dict, results: dict[str, dict], methods: list[str]) -> tuple[list[str], list[dict]]:
    """Markdown lines and JSON rows: per task the experts' success (kept / attempts) and each method's, Wilson 95%."""
    from baku.eval.stats import wilson

    head = "| task | expert (kept / attempts) | " + " | ".join(METHODS[m] for m in methods) + " |"
    lines, rows = [head, "|---|---|" + "---|" * len(methods)], []
    tot = {"expert": [0, 0], **{m: [0, 0] for m in methods}}
    for t in tasks:
        e = expert.get(t)
        row = {"task": t, "expert": None, **{m: None for m in methods}}
        if e and e.get("attempts"):
            k, n = e["successes"], e["attempts"]
            row["expert"] = {"successes": k, "attempts": n, "rate": k / n, "ci95": list(wilson(k, n)),
                             "status": e.get("status")}
            tot["expert"][0] += k
            tot["expert"][1] += n
        for m in methods:
            r = results.get(m, {}).get(t)
            if r:
                k = r.get("successes", round(r["rate"] * r["episodes"]))
                row[m] = {"successes": k, "episodes": r["episodes"], "rate": r["rate"], "ci95": list(r["ci95"])}
                tot[m][0] += k
                tot[m][1] += r["episodes"]
        ex = row["expert"]
        status = "" if not e or e.get("status") in (None, "complete") else f"; {e['status']}"
        cells = [(_cell(ex["rate"], ex["ci95"], ex["attempts"]) if ex else "—") + status]
        cells += [_cell(row[m]["rate"], row[m]["ci95"], row[m]["episodes"]) if row[m] else "—" for m in methods]
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
        rows.append(row)
    mean = [_cell(k / n, wilson(k, n), n) if n else "—" for k, n in tot.values()]
    lines.append("| **all (pooled)** | " + " | ".join(mean) + " |")
    return lines, rows


def _clock(t: float) -> str:
    import time

    return time.strftime("%a %H:%M", time.localtime(t))


def add_stage_seconds(out: Path, name: str, secs: float) -> dict:
    """Add ``secs`` to stage ``name`` in OUT/local_stages.json (seconds of every stage, summed over calls)."""
    f = out / "local_stages.json"
    times = json.loads(f.read_text()) if f.exists() else {}
    times[name] = round(times.get(name, 0.0) + secs, 1)
    f.write_text(json.dumps(times, indent=1))
    return times


def run_stages(args, stages: list[dict], tasks: dict, run, now) -> dict:
    """Run the stages not done, in order, with each one's estimate and ETA; returns name -> seconds (this call)."""
    p, spent = paths(args.out), {}
    for i, s in enumerate(stages, 1):
        if s["done"]:
            print(f"[{i}/{len(stages)}] {s['name']}: skipped, {s['why']} ({s['output']})", flush=True)
            continue
        t0, rest = now(), sum(x["estimate_s"] for x in stages[i - 1:] if not x["done"])
        print(f"[{i}/{len(stages)}] {s['name']}: ~{duration(s['estimate_s'])}, ETA {_clock(t0 + s['estimate_s'])}; "
              f"all stages ETA {_clock(t0 + rest)}\n$ {_q(s['cmd'])}", flush=True)
        rc = run(s["cmd"])
        spent[s["name"]] = now() - t0
        add_stage_seconds(Path(args.out), s["name"], spent[s["name"]])  # now: a later stage may fail or be stopped
        print(f"[{i}/{len(stages)}] {s['name']}: exit {rc} after {duration(spent[s['name']])}", flush=True)
        # baku collect exits 1 when a task ended short or unsupported; the others go on to training.
        if rc and not (s["name"] == "collect" and set(tasks) <= set(expert_summary(p["demos"]))):
            raise SystemExit(f"{s['name']} failed (exit {rc}); re-run the same command to resume")
    return spent


def report(args, tasks: list[str], stages: list[dict], spent: dict, env: dict) -> dict:
    """Write OUT/local.md and OUT/local.json (the table, the commands, stage times, machine, load); returns the JSON."""
    p = paths(args.out)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    times_f = Path(args.out) / "local_stages.json"  # run_stages adds each stage's seconds as it ends
    times = json.loads(times_f.read_text()) if times_f.exists() else {}
    lines, rows = table(tasks, expert_summary(p["demos"]), method_results(p, methods), methods)
    head = [f"LIBERO end to end on {env['machine']['cpu']} ({env['load']['label']}): {len(tasks)} tasks, "
            f"{args.demos} expert demos each at {args.image_size} px, render `{args.render}`, "
            f"{args.minutes:g} min training per method"
            + (f" ({' '.join(overrides(args))})" if overrides(args) else "")
            + f", {args.episodes} evaluation episodes per task "
            "(one per fixed init state). Expert: demos kept / attempts of baku's scripted planners "
            "(expert_success.json); methods: success rate; 95% Wilson intervals.", ""]
    stage_lines = ["", "| stage | seconds | command |", "|---|---|---|"]
    stage_lines += [f"| {s['name']} | {times.get(s['name'], '—')} | `{_q(s['cmd'])}` |" for s in stages]
    text = "\n".join(head + lines + stage_lines) + "\n"
    p["md"].write_text(text)
    body = {"command": env["command"], "machine": env["machine"], "load": env["load"], "settings": vars(args),
            "stages": [{k: s[k] for k in ("name", "cmd", "output", "estimate_s", "basis")} | {
                "seconds": times.get(s["name"]), "skipped_now": s["done"]} for s in stages],
            "tasks": rows}
    p["json"].write_text(json.dumps(body, indent=1, default=str))
    print(text, flush=True)
    return body


def local(args, tasks: dict[str, int], helpers: dict, run=None, now=None) -> dict | None:
    """The whole command: plan (print and stop with --dry-run), run the stages, write the report.

    ``tasks``: task -> evaluation horizon; ``helpers``: load_info / machine_info / quiet_label (benchmarks/machine.py);
    ``run(cmd) -> exit code`` and ``now()`` default to subprocess.call and time.time (tests replace them)."""
    import os
    import subprocess
    import time

    run, now = run or subprocess.call, now or time.time
    before = helpers["load_info"]()
    stages = plan(args, tasks, os.cpu_count() or 1, rates())
    print_plan(stages)
    if args.dry_run:
        return None
    Path(args.out).mkdir(parents=True, exist_ok=True)
    spent = run_stages(args, stages, tasks, run, now)
    env = {"command": " ".join([Path(sys.executable).name, *sys.argv]), "machine": helpers["machine_info"](),
           "load": helpers["quiet_label"](before, helpers["load_info"](), own_threads=max(1, args.workers))}
    return report(args, list(tasks), stages, spent, env)
