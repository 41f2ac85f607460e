"""Before and while a plan runs: the extra each suite needs, the no-GPU gate, and running the steps in order.

Each step runs as its own process (``python -m baku ...``, its progress bar on the terminal), so a step
that fails or is stopped leaves the earlier steps' outputs complete and the next ``baku reproduce`` skips
them. ``baku collect`` exits 1 when some task ended short of its demonstrations (an expert that does not
solve it); the plan goes on to train on what was collected, as the suite's collection docs describe.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import time
from collections.abc import Callable

from baku.reproduce.figures import Machine
from baku.reproduce.plan import Step, duration, total

# The extra whose packages each suite's steps import, and the modules that show it is installed.
EXTRAS = {"metaworld": ("metaworld", ("metaworld", "mujoco")), "libero": ("libero", ("libero", "h5py", "mujoco")),
          "dmc": ("dmc", ("dm_control", "mujoco"))}


def missing_extra(suite: str) -> str:
    """The install command of ``suite``'s extra when one of its modules is missing here, else ''."""
    from baku.install import install_hint

    extra, modules = EXTRAS[suite]
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    return f"{install_hint(extra)} (missing here: {', '.join(missing)})" if missing else ""


def no_gpu_cost(steps: list[Step], machine: Machine) -> str:
    """What running ``steps`` on this CPU would cost, in the figures the plan has (or that it is unknown)."""
    secs, known = total(steps)
    train = next((s for s in steps if s.stage == "train" and not s.done), None)
    lines = [f"this machine has no GPU ({machine.name}); the paper's protocol is a GPU job."]
    if known and secs:
        lines.append(f"Measured on this CPU, the steps left would take ~{duration(secs)}.")
    elif train is not None:
        lines.append(f"Training alone ({train.units.get('step', 0):,.0f} steps): {train.estimate.basis}.")
    else:
        lines.append("The time of the steps left is unknown on this CPU.")
    lines.append("Pass --yes to run it here anyway, or --dry-run to print the plan only.")
    return " ".join(lines)


def run_steps(steps: list[Step], run: Callable[[list[str]], int] | None = None,
              now: Callable[[], float] = time.time) -> dict[str, float]:
    """Run the steps not complete, in order; returns step name -> seconds. ``run(argv) -> exit code`` runs one
    command (default: ``python -m baku ...`` in a subprocess; tests pass their own)."""
    from baku.cli import UserError

    run = run or (lambda argv: subprocess.call([sys.executable, "-m", "baku", *argv[1:]]))
    spent: dict[str, float] = {}
    for i, s in enumerate(steps, 1):
        head = f"[{i}/{len(steps)}] {s.name}"
        if s.done:
            print(f"{head}: skipped, {s.why} ({s.writes})", flush=True)
            continue
        est = f" (~{duration(s.estimate.seconds)})" if s.estimate.seconds is not None else ""
        print(f"{head}{est}\n$ {s.command}", flush=True)
        t0 = now()
        rc = run(s.argv)
        spent[s.name] = now() - t0
        print(f"{head}: exit {rc} after {duration(spent[s.name])}", flush=True)
        if rc == 1 and s.stage == "collect":
            print(f"{head}: some tasks ended short of their demonstrations (the summary above names them); "
                  "training goes on with what was collected", flush=True)
        elif rc == 130:
            raise KeyboardInterrupt
        elif rc:
            raise UserError(f"step {s.name!r} failed (exit {rc}): `{s.command}`. Fix what it reports and run the "
                            "same baku reproduce command again: the complete steps are skipped")
    return spent
