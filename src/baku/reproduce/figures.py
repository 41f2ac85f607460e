"""This machine, the figures measured in the repository, and each step's estimated time from them.

An estimate is only ever a measured rate times the step's work: a figure from ``benchmarks/results/``
whose recorded machine (CPU model and core count) is this one. Where none is, the step's time is
"unknown" and the plan names the nearest thing measured (another machine's rate, with the file), and, for
training, the paper's own figure (its appendix: one NVIDIA RTX A4000). No rate is scaled from one machine
to another. The figures are read from a source checkout; an installed wheel has none, so every time is
unknown there.

Which files count (each recorded with its ``machine``):

- Meta-World (``benchmarks/metaworld.py``'s JSON, pixels, no ``model.`` override, so the paper's model):
  training seconds per step at batch 64; collection seconds per demonstration at the ``fast`` render
  setting (``baku collect``'s default); evaluation seconds per episode under ``--success last`` (every
  episode to its horizon), with the ``--workers`` it ran with.
- LIBERO: the training step alone at the preset's size (``benchmarks/train_throughput.py``, in the
  precision baku picks on that CPU), and evaluation env steps per second (``benchmarks/libero.py smoke``).
- DMC: training seconds per step at batch 128 of BAKU, RT-1 and MT-ACT, each at its preset's settings
  (``baku compare dmc`` in ``benchmarks/dmc.py``).

A training or evaluation figure is of one method (``Figure.method``) and estimates only that method's
steps: RT-1's history of 6 and MT-ACT's ResNet-18 cost several times BAKU's step. The Meta-World and
LIBERO figures are BAKU's, so a baseline's step there is unknown.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

from baku.config.presets import ARCH_OVERRIDES
from baku.reproduce import LABELS
from baku.reproduce.plan import Estimate, Step, duration

# The paper's appendix, "Training time", on one NVIDIA RTX A4000 (hours for the preset's steps).
PAPER_TRAIN_HOURS = {"metaworld": 8.0, "libero": 10.5, "dmc": 26.0}
PAPER_GPU = "NVIDIA RTX A4000"


@dataclass(frozen=True)
class Machine:
    """Where the plan would run: the CPU's name and cores, and the GPU's name ('' without CUDA)."""

    cpu: str
    cores: int
    gpu: str = ""

    @property
    def name(self) -> str:
        cpu = f"{self.cpu}, {self.cores} cores"
        return f"{self.gpu} ({cpu})" if self.gpu else cpu


@dataclass(frozen=True)
class Figure:
    """One measured rate: ``seconds`` per ``unit`` of a suite's stage, on a named machine, from a file."""

    suite: str
    stage: str
    seconds: float
    unit: str
    cpu: str
    cores: int
    source: str
    what: str
    """What was measured, in words (amount, time, settings)."""
    amount: float = 0.0
    """How much was measured (the largest measurement is preferred)."""
    method: str = "baku"
    """The method trained or evaluated (data steps have no method)."""

    @property
    def machine(self) -> str:
        return f"{self.cpu}, {self.cores} cores"


def this_machine() -> Machine:
    from baku.train.precision import cpu_info

    gpu = ""
    try:
        import torch

        if torch.cuda.is_available():
            gpu = torch.cuda.get_device_name(0)
    except (ImportError, RuntimeError):
        pass
    return Machine(cpu_info().model or "unknown CPU", os.cpu_count() or 1, gpu)


def results_dir() -> Path | None:
    """``benchmarks/results`` of the checkout baku runs from (None for an installed wheel)."""
    from baku.install import _checkout

    root = _checkout()
    return root / "benchmarks" / "results" if root and (root / "benchmarks" / "results").is_dir() else None


def _load(path: Path) -> dict:
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) else {}


def _machine(d: dict) -> tuple[str, int] | None:
    m = d.get("machine")
    if not isinstance(m, dict) or not m.get("cpu") or not m.get("cores"):
        return None
    return str(m["cpu"]), int(m["cores"])


def _metaworld(root: Path, rel) -> list[Figure]:
    out = []
    for f in sorted(root.glob("**/metaworld-*.json")):
        d = _load(f)
        mach, cmd = _machine(d), str(d.get("command", ""))
        if not mach or d.get("observation") != "pixels" or " model." in cmd:
            continue  # a state policy or a changed model: not the paper's step
        tasks, fast = len(d.get("tasks", [])), d.get("render") in (None, "fast")
        clock, steps = d.get("train_clock_s") or d.get("train_s"), d.get("steps")
        if steps and clock and d.get("batch_size") == 64:
            out.append(Figure("metaworld", "train", clock / steps, "step", *mach, rel(f),
                              f"{steps:,} steps x 64 in {duration(clock)}", steps))
        demos, col = tasks * int(d.get("demos_per_task") or 0), float(d.get("collect_s") or 0)
        if fast and demos and col >= tasks:  # ~1 s in all: the dataset was found collected, nothing measured
            out.append(Figure("metaworld", "collect", col / demos, "demo", *mach, rel(f),
                              f"{demos:,} demonstrations in {duration(col)}", demos))
        eps = sum(int(r.get("episodes", 0)) for r in d.get("results", {}).values())
        if fast and d.get("success_rule") == "last" and eps and d.get("eval_s"):
            w = re.search(r"--workers (\d+)", cmd)
            out.append(Figure("metaworld", "eval", d["eval_s"] / eps, "episode", *mach, rel(f),
                              f"{eps} episodes to the full horizon in {duration(d['eval_s'])} with --workers "
                              f"{w.group(1) if w else 1}", eps))
    return out


def _libero(root: Path, rel) -> list[Figure]:
    out = []
    for f in sorted(root.glob("train_throughput*.json")):
        d = _load(f)
        mach, m = _machine(d), d.get("machine", {})
        if not mach or m.get("native_bf16") is None:
            continue
        want = f"baku {'bf16' if m['native_bf16'] else 'fp32'} + channels_last + fused kernels"  # baku's pick there
        for r in d.get("rows", []):
            if r.get("config") == "libero" and r.get("variant") == want and r.get("samples_per_s"):
                out.append(Figure("libero", "train", 64 / r["samples_per_s"], "step", *mach, rel(f),
                                  f"the training step alone at {r['samples_per_s']:.0f} samples/s ({want}; no data "
                                  "loading)", 1.0))
    smoke = root / "libero-smoke" / "smoke.json"
    d = _load(smoke)
    rate, mach = d.get("cost", {}).get("eval_env_steps_per_s"), _machine(d)
    if rate and mach:
        t = d.get("eval", {}).get("timing", {})
        out.append(Figure("libero", "eval", 1 / rate, "env step", *mach, rel(smoke),
                          f"{rate:.1f} env steps/s with --workers {t.get('workers', 1)}, every episode taken to "
                          "its horizon (an upper bound)", float(t.get("env_steps", 0))))
    return out


def _dmc(root: Path, rel) -> list[Figure]:
    f = root / "dmc_compare_paper.json"
    d, out = _load(f), []
    mach = _machine(d)
    for m in d.get("methods", []) if mach else []:
        arch = m.get("arch")
        at_preset = arch in ARCH_OVERRIDES and list(m.get("overrides") or []) == ARCH_OVERRIDES[arch]
        if at_preset and m.get("steps") and m.get("train_s"):
            out.append(Figure("dmc", "train", m["train_s"] / m["steps"], "step", *mach, rel(f),
                              f"{m.get('method', arch)}: {m['steps']:,} steps x 128 in {duration(m['train_s'])}",
                              m["steps"], method=arch))
    return out


def figures(root: Path | None = None) -> list[Figure]:
    """Every usable figure in ``root`` (default: the checkout's ``benchmarks/results``)."""
    root = root or results_dir()
    if root is None:
        return []
    base = root.parent.parent

    def rel(p: Path) -> str:
        try:
            return str(p.relative_to(base))
        except ValueError:
            return str(p)

    return _metaworld(root, rel) + _libero(root, rel) + _dmc(root, rel)


def _best(cands: list[Figure]) -> Figure | None:
    return max(cands, key=lambda f: f.amount) if cands else None


def estimate(step: Step, suite: str, machine: Machine, figs: list[Figure]) -> Estimate:
    """``step``'s seconds from a figure measured on ``machine``, else None with what is known instead."""
    cands = [f for f in figs if f.suite == suite and f.stage == step.stage and step.units.get(f.unit)
             and (not step.method or f.method == step.method)]
    paper = ""
    if step.stage == "train" and step.method in ("", "baku"):  # the paper gives BAKU's training time only
        paper = f"; the paper reports ~{PAPER_TRAIN_HOURS[suite]:g} h on one {PAPER_GPU}"
    if machine.gpu:
        return Estimate(None, f"unknown on {machine.gpu}: no figure measured on a GPU is in benchmarks/results"
                        + paper)
    here = _best([f for f in cands if (f.cpu, f.cores) == (machine.cpu, machine.cores)])
    if here:
        secs = here.seconds * step.units[here.unit]
        return Estimate(secs, f"measured on this CPU: {here.what} ({here.source})")
    other = _best(cands)
    if other:
        secs = other.seconds * step.units[other.unit]
        return Estimate(None, f"unknown on this CPU; measured on {other.machine}: {other.what}, so ~{duration(secs)} "
                        f"there ({other.source})" + paper)
    of = f" of {LABELS[step.method]}" if step.method not in ("", "baku") else ""
    return Estimate(None, f"unknown: no figure for this step{of} is measured in benchmarks/results" + paper)


def fill(steps: list[Step], suite: str, machine: Machine, figs: list[Figure]) -> None:
    for s in steps:
        s.estimate = estimate(s, suite, machine, figs)
