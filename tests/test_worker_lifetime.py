"""Workers end with the process that started them, even when it is killed with SIGKILL (no cleanup ran)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _wait(pred, limit_s: float) -> bool:
    """Poll ``pred`` until it holds; a generous liveness bound, not a speed assertion."""
    end = time.monotonic() + limit_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.2)
    return pred()


SCRIPT = """
import multiprocessing as mp, time, sys
from baku.lifetime import exit_with_parent

def work():
    exit_with_parent()
    while True:
        time.sleep(0.1)

if __name__ == "__main__":
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=work) for _ in range(2)]  # not daemonic: only the kernel's signal can end them
    for p in procs:
        p.start()
    print("started", flush=True)
    time.sleep(600)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_spawned_workers_die_with_a_sigkilled_parent(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(SCRIPT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        assert parent.stdout.readline().strip() == "started"
        assert _wait(lambda: len([c for c in _children(parent.pid) if _is_worker(c)]) == 2, 60)
        workers = [c for c in _children(parent.pid) if _is_worker(c)]
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        assert _wait(lambda: not any(_alive(w) for w in workers), 60), "workers outlived their killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()


def _is_worker(pid: int) -> bool:
    try:
        return b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


def test_a_worker_whose_parent_is_gone_exits_at_once():
    code = ("import os\nfrom baku.lifetime import exit_with_parent\n"
            "exit_with_parent(parent_pid=os.getppid() + 10**7)\nprint('still here')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 1 and "still here" not in out.stdout
