"""Which precision training runs in: ``train.precision=auto|bf16|fp32`` resolved for the device at hand.

bf16 autocast is only fast where the hardware multiplies bf16 natively. On a CPU without it, oneDNN
and ATen convert every bf16 operand to fp32 and back, and a training step costs ~2.5x the fp32 one
(Meta-World, batch 64, 1 thread, on a Xeon with AVX-512F but no ``avx512_bf16``: 4.2-4.3 CPU-s in
bf16 against 1.6-2.0 in fp32). ``auto`` (the default) therefore chooses:

- CUDA: bf16 where ``torch.cuda.is_bf16_supported()`` (Ampere and newer), else fp32.
- x86-64 CPU: bf16 where the CPU has ``avx512_bf16`` or ``amx_bf16`` (Cooper Lake, Sapphire Rapids
  and newer Xeons, AMD Zen 4 and newer), else fp32 (most laptops, AMD before Zen 4, older Xeons).
  Flags come from torch's own cpuinfo (``torch.cpu.get_capabilities()``, what ATen dispatches on)
  and ``/proc/cpuinfo``. An ``ONEDNN_MAX_CPU_ISA`` below ``AVX512_CORE_BF16`` forbids oneDNN its bf16
  instructions, so it counts as "no native bf16" too.
- aarch64 CPU: bf16 where the CPU reports the ``bf16`` feature (FEAT_BF16: BFDOT/BFMMLA; Linux
  ``/proc/cpuinfo`` "Features", macOS ``hw.optional.arm.FEAT_BF16``). This is the check torch itself
  makes before taking its bf16 GEMM paths on Arm (``cpuinfo_has_arm_bf16``). It is a rule from the
  instruction set, not a measurement: we have not timed baku on an Arm CPU (Graviton 3+, Neoverse
  V1/V2, Apple M2+ have the feature; Graviton 2, Apple M1, Raspberry Pi do not and get fp32).
- anything else: fp32.

The fused encoder kernels (``baku.kernels``) run on CPU in whichever precision was chosen (they have
a bf16 and an fp32 path); on CUDA they do not apply. :func:`resolve_precision` returns the choice and
a reason; the trainer logs :meth:`Precision.log_line` once and records the resolved precision in the
run's ``config.json``. ``train.precision=bf16|fp32`` overrides ``auto``.
"""

from __future__ import annotations

import os
import platform
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

X86_BF16_FLAGS = ("avx512_bf16", "amx_bf16")
ARM_BF16_FLAGS = ("bf16",)
# oneDNN ISA caps (ONEDNN_MAX_CPU_ISA) that leave out its bf16 instructions.
ONEDNN_ISAS_WITHOUT_BF16 = frozenset({"SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE",
                                      "AVX512_CORE_VNNI"})


@dataclass(frozen=True)
class CpuInfo:
    """What the resolver knows about the CPU; tests build one by hand."""

    arch: str
    """``platform.machine()`` spelled the Linux way: 'x86_64', 'aarch64', ..."""
    flags: frozenset[str] = field(default_factory=frozenset)
    """Feature flags, lower case, /proc/cpuinfo spelling ('avx512_bf16', 'amx_bf16', 'bf16')."""
    source: str = "none"
    """Where the flags came from (for the log line)."""
    onednn_max_isa: str = ""
    """The ``ONEDNN_MAX_CPU_ISA`` environment variable, if set."""
    model: str = ""
    """The CPU's name ('AMD EPYC', 'Intel(R) Xeon(R) Processor @ 2.00GHz'; '' where unknown), for reports."""

    def describe(self) -> str:
        """One phrase for a report: the CPU's name, its vector ISA and whether it multiplies bf16 natively."""
        isa = next((name for flag, name in (("amx_bf16", "AMX"), ("avx512f", "AVX-512"), ("avx2", "AVX2"),
                                            ("sve", "SVE"), ("asimd", "NEON")) if flag in self.flags), "")
        native, _ = cpu_native_bf16(self)
        return ", ".join(x for x in (self.model or self.arch or "unknown CPU", isa,
                                     "native bf16" if native else "no native bf16") if x)


@dataclass(frozen=True)
class Precision:
    """The resolved choice. ``fused_kernels``: 'bf16', 'fp32' or 'off' (the kernels' precision)."""

    precision: str
    fused_kernels: str
    reason: str
    requested: str

    def log_line(self) -> str:
        other = "fp32" if self.precision == "bf16" else "bf16"
        return (f"precision: {self.precision} ({self.reason}); fused kernels: {self.fused_kernels}; "
                f"override with train.precision={other}")


# AMD's (family, model) -> core generation for the server parts we have met or expect: 'AMD EPYC' alone names
# CPUs from Zen 1 (256-bit AVX2 split in two 128-bit halves) to Zen 4 (AVX-512 with bf16), whose fp32
# training speed differs ~2.5x (the Quickstart's step: 150 samples/s on family 23 model 1, 375 on 25/1).
_AMD_CORES = {(23, 1): "Zen 1", (23, 8): "Zen+", (23, 49): "Zen 2", (23, 113): "Zen 2", (25, 1): "Zen 3",
              (25, 33): "Zen 3", (25, 17): "Zen 4", (25, 97): "Zen 4", (25, 160): "Zen 4c", (26, 2): "Zen 5"}


def _proc_model(text: str) -> str:
    """The first processor's name in /proc/cpuinfo text ('model name'; '' where the kernel gives none, as most
    Arm kernels), with AMD's core generation and family/model numbers where the name does not say them:
    'AMD EPYC (Zen 1, family 23 model 1)'."""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if not key:
            break  # the end of the first processor's block
        fields.setdefault(key, value.strip())
    name = fields.get("model name", "")
    if name and fields.get("vendor_id") == "AuthenticAMD" and fields.get("cpu family", "").isdigit() \
            and fields.get("model", "").isdigit():
        family, model = int(fields["cpu family"]), int(fields["model"])
        core = _AMD_CORES.get((family, model))
        name += f" ({core + ', ' if core else ''}family {family} model {model})"
    return name


def _proc_flags(text: str) -> set[str]:
    """Flags of the first processor in /proc/cpuinfo text ('flags' on x86, 'Features' on Arm)."""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip().lower() in ("flags", "features"):
            return set(value.lower().split())
    return set()


def _torch_flags() -> set[str]:
    """The capability names torch's cpuinfo reports true (x86 spelling matches /proc/cpuinfo's for the
    flags used here: avx512_bf16, amx_bf16)."""
    try:
        import torch

        return {k.lower() for k, v in torch.cpu.get_capabilities().items() if v is True}
    except Exception:  # older torch without get_capabilities
        return set()


def _macos_arm_flags() -> set[str]:
    try:
        out = subprocess.run(["sysctl", "-n", "hw.optional.arm.FEAT_BF16"], capture_output=True, text=True,
                             timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return set()
    return {"bf16"} if out == "1" else set()


def cpu_info() -> CpuInfo:
    """This machine's CPU, as far as the resolver needs it."""
    arch = platform.machine().lower()
    arch = {"amd64": "x86_64", "arm64": "aarch64"}.get(arch, arch)
    flags, sources, model = set(), [], ""
    try:
        text = Path("/proc/cpuinfo").read_text()
        flags |= _proc_flags(text)
        model = _proc_model(text)
        sources.append("/proc/cpuinfo")
    except OSError:
        pass
    tf = _torch_flags()
    if tf:
        flags |= tf
        sources.append("torch cpuinfo")
    if arch == "aarch64" and platform.system() == "Darwin":
        flags |= _macos_arm_flags()
        sources.append("sysctl")
    return CpuInfo(arch, frozenset(flags), " + ".join(sources) or "none",
                   os.environ.get("ONEDNN_MAX_CPU_ISA", "").strip().upper(), model or platform.processor())


def cpu_native_bf16(cpu: CpuInfo) -> tuple[bool, str]:
    """(True if this CPU multiplies bf16 natively, why)."""
    if cpu.arch in ("x86_64", "i686", "i386"):
        have = [f for f in X86_BF16_FLAGS if f in cpu.flags]
        if not have:
            return False, f"CPU has no native bf16: no {'/'.join(X86_BF16_FLAGS)} flags"
        if cpu.onednn_max_isa in ONEDNN_ISAS_WITHOUT_BF16:
            return False, f"ONEDNN_MAX_CPU_ISA={cpu.onednn_max_isa} rules out oneDNN's bf16 instructions"
        return True, f"CPU has native bf16: {', '.join(have)}"
    if cpu.arch == "aarch64":
        if "bf16" in cpu.flags:
            return True, "Arm CPU has the bf16 feature (BFDOT/BFMMLA)"
        return False, "Arm CPU has no bf16 feature flag"
    return False, f"no native bf16 known for {cpu.arch or 'this'} CPUs"


def resolve_precision(requested: str, device: str = "cpu", fused_kernels: bool = True, *,
                      cpu: CpuInfo | None = None, kernels_available: bool | None = None,
                      cuda_bf16: bool | None = None) -> Precision:
    """Resolve ``train.precision`` for ``device`` ('cpu', 'cuda', 'cuda:0', a torch.device).

    ``fused_kernels``: ``train.fused_kernels``. ``cpu``, ``kernels_available``, ``cuda_bf16``: injected
    by tests; detected when None (the kernels' library is built then, as the first forward would)."""
    if requested not in ("auto", "bf16", "fp32"):
        raise ValueError(f"train.precision: {requested!r} is not one of ['auto', 'bf16', 'fp32']")
    dev = str(getattr(device, "type", device)).split(":")[0]
    if dev == "cuda":
        if cuda_bf16 is None:
            import torch

            cuda_bf16 = bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
        native, why = cuda_bf16, ("GPU supports bf16" if cuda_bf16 else "GPU has no bf16 support")
    else:
        cpu = cpu if cpu is not None else cpu_info()
        native, why = cpu_native_bf16(cpu)
    if requested == "auto":
        precision, reason = ("bf16" if native else "fp32"), f"auto: {why}"
    elif requested == "bf16" and not native:
        # AVX2 without AVX-512: oneDNN has no bf16 path, ATen falls back to scalar code (an AMD EPYC: matmul
        # 1.3 against 154 GFLOP/s, a 3x3 conv 23x slower than fp32); AVX-512 without bf16: ~2.5x slower
        slow = ("without AVX-512 bf16 runs in fallback code (measured on an AMD EPYC: matmuls ~100x, convolutions "
                "~20x slower than fp32)" if dev == "cpu" and cpu.arch == "x86_64"
                and "avx512f" not in cpu.flags else "fp32 is likely faster here")
        precision, reason = "bf16", f"train.precision=bf16, but {why}; {slow}"
    else:
        precision, reason = requested, f"train.precision={requested}"
    if dev != "cpu":
        fused = "off"
    elif not fused_kernels:
        fused = "off"
    else:
        if kernels_available is None:
            from baku import kernels

            kernels_available = kernels.load() is not None
        fused = precision if kernels_available else "off"
    return Precision(precision, fused, reason, requested)
