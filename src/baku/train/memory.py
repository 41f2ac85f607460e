"""Keep freed memory in the process instead of handing it back to the OS after every step.

A training step allocates and frees about 1 GB of activations (LIBERO config, batch 64). glibc
serves every block over 32 MiB (and, by its dynamic threshold, many smaller ones) with a fresh
``mmap`` and unmaps it on free, so each step faults every page in again: on our 2-core Xeon
~200,000-230,000 minor page faults per step, and the encoder's bf16 forward+backward (LIBERO
shapes, 128 images) took 1.0-1.3 s instead of 0.62-0.70 s with the setting below (0 faults).
Telling glibc to serve large blocks from the heap and never trim it makes step 2 onwards
fault-free. The cost: the process keeps its peak heap (it would reach that peak every step
anyway). ``benchmarks/train_throughput.py`` measures whole steps (``--release-memory``: without).

CPU only: CUDA memory has its own caching allocator. A no-op where libc is not glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
# glibc's defaults, for switching back.
_DEFAULT_MMAP_MAX = 65536
_DEFAULT_TRIM_THRESHOLD = 128 * 1024


def retain_freed_memory(enable: bool = True) -> bool:
    """Make glibc malloc keep freed memory for reuse (``enable=False``: back to glibc's default
    limits, though its dynamic mmap threshold stays off). True if the setting took effect."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        # mallopt's value is an int; -1 becomes SIZE_MAX inside glibc: never trim the heap top.
        return (libc.mallopt(_M_MMAP_MAX, 0 if enable else _DEFAULT_MMAP_MAX) == 1
                and libc.mallopt(_M_TRIM_THRESHOLD, -1 if enable else _DEFAULT_TRIM_THRESHOLD) == 1)
    except (OSError, AttributeError):
        return False
