"""Worker processes that end with the process that started them.

A ``kill -9`` of ``baku collect`` / ``baku demo`` / ``baku experts`` (or an OOM kill, or a closed terminal)
gives the parent no chance to stop its workers. Without this they went on: two collection workers kept
rendering a dataset nobody would write, at a full core each, until they ran out of jobs. Linux delivers
a signal to a process whose parent dies once it asks with ``prctl(PR_SET_PDEATHSIG)``; elsewhere the
workers' pipes to the parent are the only check (as before). The kernel ties the signal to the parent
*thread* that started the worker: start workers from a thread that outlives them (baku starts them from
the main thread).
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import signal
import sys

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def exit_with_parent(parent_pid: int | None = None) -> bool:
    """Make this process receive SIGTERM when its parent dies; exit at once if it already has.

    ``parent_pid``: the parent to outlive nothing of (default: multiprocessing's parent, for spawned workers).
    Returns True where the kernel took the request (Linux), False elsewhere."""
    if parent_pid is None:
        parent = mp.parent_process()
        parent_pid = parent.pid if parent is not None else os.getppid()
    armed = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    # The parent may have died before the request: then this process was re-parented already.
    if os.getppid() != parent_pid:
        os._exit(1)
    return armed
