"""Fused CPU kernels for the image encoder's memory-bound layers, compiled on first use.

On CPU the encoder's convolutions run near the bf16 peak; what is left of a training step is
memory-bound: GroupNorm, ReLU, max-pool, FiLM and residual adds, each a full pass (or several) over a
large feature map, and the spatial softmax. ``norm_act.c`` and ``spatial_softmax.c`` do each layer
group in one or two passes per direction, one image at a time so that the passes hit L2 (see
``baku.models.fused_layers`` for what they replace; measurements in docs/performance.md).

Every kernel exists for bf16 (``*_bf16``, bf16 stored as uint16, converted in integer code: no
avx512_bf16 instruction is needed, so the library builds and runs on any x86-64 or Arm CPU) and for
fp32 (``*_f32``, the path on CPUs without native bf16, where training runs in fp32); arithmetic is fp32
in both. The C files are compiled with the system C compiler (``$CC``, else ``cc``/``gcc``) the first
time they are needed (``-O2 -ftree-vectorize -march=native -fopenmp``, ~7 s here, plus
``$BAKU_KERNEL_CFLAGS``), into ``$BAKU_KERNEL_CACHE`` (default ``~/.cache/baku/kernels``), keyed by
a hash of the sources, the flags, the compiler and the CPU, and loaded with ctypes once the folder's
ownership and mode and the library's sha256 check out (``baku.kernels.cache``). No compiler, a failed
build or ``BAKU_KERNELS=0``: :func:`load` returns None once, with a warning saying why, and the model
runs its plain PyTorch layers (same results to rounding, slower).

Threads: built with ``-fopenmp``, the library's loops run on torch's own OpenMP threads (its
``libgomp.so.1`` is the one torch loaded; two thread pools spinning on two cores would stall each
other). Built without it, ctypes releases the GIL and :func:`parallel` runs one call per torch
thread on disjoint ranges of images from Python threads.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

from baku.kernels import cache

_DIR = Path(__file__).parent
# Compilation units: norm_act.c once per element type (see instantiate.h), so that they build in parallel.
_UNITS = [(_DIR / "norm_act.c", ["-DBAKU_ONLY_BF16"]), (_DIR / "norm_act.c", ["-DBAKU_ONLY_F32"]),
          (_DIR / "spatial_softmax.c", [])]
_SOURCES = list(dict.fromkeys(src for src, _ in _UNITS))
_HEADERS = [_DIR / n for n in ("common.h", "instantiate.h", "norm_act_body.h", "spatial_softmax_body.h")]
# -O2 with the vectorizer: as fast here as -O3 (108 ms of kernels per LIBERO step) and compiles in
# ~7 s instead of ~13 (-O3 fully unrolls the 64/128-channel loops).
_FLAGS = ["-O2", "-ftree-vectorize", "-fvect-cost-model=dynamic", "-march=native", "-mprefer-vector-width=512",
          "-fopenmp", "-fPIC", "-shared", "-fno-math-errno", "-std=c11"]
_PORTABLE_FLAGS = ["-O2", "-ftree-vectorize", "-fPIC", "-shared", "-fno-math-errno", "-std=c11"]  # other compilers
_X86_ONLY = {"-mprefer-vector-width=512"}  # gcc on aarch64 rejects it (and would fall back to no OpenMP)
_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_tried = False
_error: str | None = None
_pool: ThreadPoolExecutor | None = None
_pool_workers = 0
_enabled = True
_openmp = False

P = ctypes.c_void_p
I64 = ctypes.c_int64
INT = ctypes.c_int
F32 = ctypes.c_float
_KERNELS = {  # each exists as <name>_bf16 (bf16 tensors, stored as uint16) and <name>_f32
    "baku_gn_act_fwd": [P, P, P, P, P, P, P, P, P, I64, I64, I64, INT, INT, F32, INT],
    "baku_gn_act_bwd": [P, P, P, P, P, P, P, P, P, P, P, P, P, P, I64, I64, I64, INT, INT, INT],
    "baku_gn_pool_relu_fwd": [P, P, P, P, P, P, P, I64, I64, I64, I64, INT, INT, F32],
    "baku_gn_pool_relu_bwd": [P, P, P, P, P, P, P, P, P, P, I64, I64, I64, I64, INT, INT],
    "baku_spatial_softmax_fwd": [P, P, P, P, P, P, I64, I64, I64, INT],
    "baku_spatial_softmax_bwd": [P, P, P, P, P, P, P, P, I64, I64, I64, INT],
}
_SIGNATURES = {**{f"{k}_{t}": v for k, v in _KERNELS.items() for t in ("bf16", "f32")}, "baku_openmp": []}
# 0 = ok, 1 = out of memory (pool backward's scratch image)
_RETURNS_STATUS = {"baku_gn_pool_relu_bwd_bf16", "baku_gn_pool_relu_bwd_f32", "baku_openmp"}


def cache_dir() -> Path:
    """The preferred cache folder (see ``baku.kernels.cache`` for where a build really goes)."""
    return cache.default_dir()


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _cpu_key() -> str:
    try:  # -march=native: a library built for one CPU must not be loaded on another
        flags = [ln for ln in Path("/proc/cpuinfo").read_text().splitlines()
                 if ln.startswith(("flags", "Features", "model name"))]
        return "\n".join(flags[:2])
    except OSError:
        return platform.processor()


def _flag_sets() -> list[list[str]]:
    """Compiler flags to try, best first; ``$BAKU_KERNEL_CFLAGS`` is appended to each (e.g.
    ``-mno-avx512bf16``: the kernels need no bf16 instructions, see common.h)."""
    extra = os.environ.get("BAKU_KERNEL_CFLAGS", "").split()
    best = [f for f in _FLAGS if platform.machine().lower() in ("x86_64", "amd64") or f not in _X86_ONLY]
    return [best + extra, _PORTABLE_FLAGS + extra]


def _build(cc: str) -> Path:
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout
    text = [p.read_text() for p in _SOURCES + _HEADERS]
    flag_sets = _flag_sets()
    units = " ".join(f"{src.name}:{','.join(d)}" for src, d in _UNITS)
    key = hashlib.sha256("\0".join([*text, " ".join(flag_sets[0]), units, version, _cpu_key(),
                                    platform.machine()]).encode()).hexdigest()[:16]
    out = cache.library_dir() / f"baku_kernels-{key}.so"
    if cache.verified(out):
        return out
    # Build to a private name, then rename: concurrent ranks or an interrupted build never leave a
    # half-written library under the final name.
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    print(f"baku: compiling the fused CPU kernels into {out.parent} (once per machine, ~10 s)", file=sys.stderr,
          flush=True)
    objs = tempfile.mkdtemp(prefix="baku-kernel-objs-", dir=out.parent)
    try:
        for flags in flag_sets:
            proc = _compile_units(cc, flags, Path(objs), tmp)
            if proc.returncode == 0:
                break
        if proc.returncode != 0:
            raise RuntimeError(f"{cc} failed: {proc.stderr.strip()[-2000:]}")
        cache.publish(Path(tmp), out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
        shutil.rmtree(objs, ignore_errors=True)
    return out


def _compile_units(cc: str, flags: list[str], objs: Path, lib: str) -> subprocess.CompletedProcess:
    """Compile ``_UNITS`` into ``objs`` side by side, one compiler each (norm_act.c in one gcc took 18 s on a
    2-vCPU AMD EPYC, its bf16 and fp32 halves in two 9.5 s), then link them into ``lib``. Returns the first
    failed step's result, or the link's."""
    compile_flags = [f for f in flags if f != "-shared"]
    jobs = []
    for i, (src, defines) in enumerate(_UNITS):
        cmd = [cc, *compile_flags, *defines, "-c", "-o", str(objs / f"unit{i}.o"), str(src)]
        jobs.append((cmd, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))
    results = []
    for cmd, p in jobs:
        stdout, stderr = p.communicate()
        results.append(subprocess.CompletedProcess(cmd, p.returncode, stdout, stderr))
    failed = [r for r in results if r.returncode != 0]
    if failed:
        return failed[0]
    return subprocess.run([cc, *flags, "-o", lib, *(str(objs / f"unit{i}.o") for i in range(len(_UNITS))), "-lm"],
                          capture_output=True, text=True)


def load() -> ctypes.CDLL | None:
    """The compiled library, building it if needed; None (and one warning) where it cannot be had."""
    global _lib, _tried, _error, _openmp
    if _tried:
        return _lib
    with _lock:
        if _tried:
            return _lib
        try:
            if os.environ.get("BAKU_KERNELS", "1") == "0":
                raise RuntimeError("disabled by BAKU_KERNELS=0")
            import torch  # noqa: F401  (first: its libgomp.so.1 is then the one the library binds to)

            cc = _compiler()
            if cc is None:
                raise RuntimeError("no C compiler found (set CC, or install gcc)")
            lib = ctypes.CDLL(str(_build(cc)))
            for name, args in _SIGNATURES.items():
                fn = getattr(lib, name)
                fn.argtypes, fn.restype = args, (INT if name in _RETURNS_STATUS else None)
            _lib = lib
            _openmp = bool(lib.baku_openmp())
        except Exception as e:  # any failure means the PyTorch layers, never a crash
            _error = str(e)
            if os.environ.get("BAKU_KERNELS", "1") != "0":
                warnings.warn(f"baku: fused CPU kernels unavailable, using PyTorch layers ({_error})", stacklevel=2)
        _tried = True
    return _lib


def set_enabled(flag: bool) -> None:
    """Switch the fused kernels on or off for this process (``train.fused_kernels``)."""
    global _enabled
    _enabled = bool(flag)


def available() -> bool:
    """True when the fused kernels are switched on and the library loads."""
    return _enabled and load() is not None


def unavailable_reason() -> str | None:
    load()
    return _error


def parallel(call: Callable[[int, int], None], n: int, threads: int) -> None:
    """Run ``call(n0, n1)`` over images ``range(n)``: once, when the library threads itself (OpenMP);
    else over ``threads`` disjoint ranges from Python threads, the last in this thread."""
    global _pool, _pool_workers
    threads = 1 if _openmp else max(1, min(threads, n))
    bounds = [n * i // threads for i in range(threads + 1)]
    if threads == 1:
        call(0, n)
        return
    if _pool_workers < threads - 1:
        _pool = ThreadPoolExecutor(max_workers=threads - 1, thread_name_prefix="baku-kernel")
        _pool_workers = threads - 1
    futures = [_pool.submit(call, bounds[i], bounds[i + 1]) for i in range(threads - 1)]
    call(bounds[-2], bounds[-1])
    for f in futures:
        f.result()
