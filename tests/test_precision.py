"""train.precision=auto picks bf16 only where the hardware has native bf16 (baku.train.precision).

The CPU is injected (flags as /proc/cpuinfo spells them), so these tests do not depend on the machine
that runs them."""

from __future__ import annotations

import json

import pytest
from conftest import TINY

from baku.config import ConfigError, apply_overrides, preset
from baku.train.precision import CpuInfo, _proc_flags, _proc_model, cpu_native_bf16, resolve_precision

SPR = CpuInfo("x86_64", frozenset({"avx512f", "avx512_bf16", "amx_bf16", "amx_tile"}), "test")
COOPER_LAKE = CpuInfo("x86_64", frozenset({"avx512f", "avx512_bf16"}), "test")
OLD_XEON = CpuInfo("x86_64", frozenset({"avx2", "avx512f", "avx512bw", "avx512_vnni"}), "test")
LAPTOP = CpuInfo("x86_64", frozenset({"avx2", "fma", "avx_vnni"}), "test")
GRAVITON3 = CpuInfo("aarch64", frozenset({"fp", "asimd", "sve", "bf16", "i8mm"}), "test")
GRAVITON2 = CpuInfo("aarch64", frozenset({"fp", "asimd", "asimddp"}), "test")


@pytest.mark.parametrize("cpu,expected", [(SPR, "bf16"), (COOPER_LAKE, "bf16"), (OLD_XEON, "fp32"), (LAPTOP, "fp32"),
                                          (GRAVITON3, "bf16"), (GRAVITON2, "fp32"),
                                          (CpuInfo("ppc64le", frozenset({"altivec"})), "fp32")])
def test_auto_follows_native_bf16(cpu, expected):
    p = resolve_precision("auto", "cpu", cpu=cpu, kernels_available=True)
    assert p.precision == expected and p.fused_kernels == expected
    assert p.reason.startswith("auto: ")


def test_flags_parsed_from_proc_cpuinfo_text():
    x86 = "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Processor @ 2.00GHz\nflags\t\t: fpu avx512f avx512bw\n"
    arm = "processor\t: 0\nFeatures\t: fp asimd evtstrm bf16 i8mm\nCPU implementer\t: 0x41\n"
    assert _proc_flags(x86) == {"fpu", "avx512f", "avx512bw"}
    assert "bf16" in _proc_flags(arm)
    no_bf16 = CpuInfo("x86_64", frozenset(_proc_flags(x86)))
    assert resolve_precision("auto", cpu=no_bf16, kernels_available=True).precision == "fp32"
    with_bf16 = CpuInfo("x86_64", frozenset(_proc_flags(x86.replace("avx512bw", "avx512bw avx512_bf16"))))
    assert resolve_precision("auto", cpu=with_bf16, kernels_available=True).precision == "bf16"


def test_onednn_isa_cap_counts_as_no_bf16():
    capped = CpuInfo("x86_64", SPR.flags, "test", onednn_max_isa="AVX512_CORE")
    assert cpu_native_bf16(capped)[0] is False
    assert resolve_precision("auto", cpu=capped, kernels_available=True).precision == "fp32"
    uncapped = CpuInfo("x86_64", SPR.flags, "test", onednn_max_isa="AVX512_CORE_AMX")
    assert resolve_precision("auto", cpu=uncapped, kernels_available=True).precision == "bf16"


def test_override_wins_and_says_so():
    p = resolve_precision("bf16", "cpu", cpu=OLD_XEON, kernels_available=True)
    assert p.precision == "bf16" and "no native bf16" in p.reason and "likely faster" in p.reason
    p = resolve_precision("fp32", "cpu", cpu=SPR, kernels_available=True)
    assert p.precision == "fp32" and p.reason == "train.precision=fp32"
    assert "override with train.precision=bf16" in p.log_line()


def test_fused_kernels_mode():
    assert resolve_precision("auto", cpu=SPR, fused_kernels=False, kernels_available=True).fused_kernels == "off"
    assert resolve_precision("auto", cpu=OLD_XEON, kernels_available=False).fused_kernels == "off"
    cuda = resolve_precision("auto", "cuda:0", cuda_bf16=True)
    assert (cuda.precision, cuda.fused_kernels) == ("bf16", "off")  # the kernels are CPU code
    assert resolve_precision("auto", "cuda", cuda_bf16=False).precision == "fp32"


def test_log_line_names_choice_reason_and_override():
    line = resolve_precision("auto", cpu=OLD_XEON, kernels_available=True).log_line()
    assert line == ("precision: fp32 (auto: CPU has no native bf16: no avx512_bf16/amx_bf16 flags); "
                    "fused kernels: fp32; override with train.precision=bf16")


def test_config_accepts_auto_and_rejects_others():
    assert preset("metaworld").train.precision == "auto"
    assert apply_overrides(preset("metaworld"), ["train.precision=fp32"]).train.precision == "fp32"
    with pytest.raises(ConfigError, match="train.precision"):
        apply_overrides(preset("metaworld"), ["train.precision=fp16"])
    with pytest.raises(ValueError, match="train.precision"):
        resolve_precision("fp16", cpu=SPR, kernels_available=True)


def test_trainer_logs_the_choice_once_and_records_it(toy_dataset, tmp_path, capsys, monkeypatch):
    """A real (tiny) run on a CPU faked to have no native bf16: fp32, one log line, config.json says fp32."""
    from baku.train import precision as prec
    from baku.train.loop import train

    monkeypatch.setattr(prec, "cpu_info", lambda: OLD_XEON)
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    cfg = apply_overrides(preset("tiny"), [f"data.path={toy_dataset}", f"train.out_dir={tmp_path}",
                                           "train.run_name=auto", "train.steps=2", *TINY])
    assert cfg.train.precision == "auto"
    run = train(cfg)
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if ln.startswith("precision: ")]
    assert len(lines) == 1 and lines[0].startswith("precision: fp32 (auto: CPU has no native bf16")
    assert json.loads((run / "config.json").read_text())["train"]["precision"] == "fp32"

    monkeypatch.setattr(prec, "cpu_info", lambda: SPR)  # the same CPU with bf16, and the override
    run = train(apply_overrides(preset("tiny"), [f"data.path={toy_dataset}", f"train.out_dir={tmp_path}",
                                                 "train.run_name=override", "train.steps=2",
                                                 "train.precision=fp32", *TINY]))
    assert "precision: fp32 (train.precision=fp32)" in capsys.readouterr().out
    assert json.loads((run / "config.json").read_text())["train"]["precision"] == "fp32"


def test_report_names_the_cpu_its_isa_and_bf16():
    x86 = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu fma avx avx2\n"
    assert _proc_model(x86) == "AMD EPYC" and _proc_model("Features\t: fp asimd\n") == ""
    epyc = CpuInfo("x86_64", frozenset(_proc_flags(x86)), "test", model=_proc_model(x86))
    assert epyc.describe() == "AMD EPYC, AVX2, no native bf16"
    spr = CpuInfo("x86_64", SPR.flags | {"avx2"}, "test", model="Intel Xeon")
    assert spr.describe() == "Intel Xeon, AMX, native bf16"
    # 'AMD EPYC' alone names Zen 1 to Zen 4: the family and model numbers tell them apart, and only the
    # first processor's block is read
    zen = "vendor_id\t: AuthenticAMD\ncpu family\t: {}\nmodel\t\t: {}\nmodel name\t: AMD EPYC\n\n"
    assert _proc_model(zen.format(23, 1) + zen.format(25, 1)) == "AMD EPYC (Zen 1, family 23 model 1)"
    assert _proc_model(zen.format(25, 1)) == "AMD EPYC (Zen 3, family 25 model 1)"
    assert _proc_model(zen.format(25, 250)) == "AMD EPYC (family 25 model 250)"  # unknown: the numbers only
    intel = "vendor_id\t: GenuineIntel\ncpu family\t: 6\nmodel\t\t: 143\nmodel name\t: Intel(R) Xeon(R)\n"
    assert _proc_model(intel) == "Intel(R) Xeon(R)"
    assert CpuInfo("x86_64", SPR.flags, "test", onednn_max_isa="AVX512_CORE").describe().endswith("no native bf16")
    assert GRAVITON3.describe() == "aarch64, SVE, native bf16"  # no model name: the architecture instead


def test_forced_bf16_warns_how_slow_it_is():
    on_avx2 = resolve_precision("bf16", cpu=LAPTOP, kernels_available=True)
    assert on_avx2.precision == "bf16" and "matmuls ~100x, convolutions ~20x slower" in on_avx2.reason
    on_avx512 = resolve_precision("bf16", cpu=OLD_XEON, kernels_available=True)
    assert "fp32 is likely faster here" in on_avx512.reason and "AVX2" not in on_avx512.reason
    assert "slower" not in resolve_precision("bf16", cpu=SPR, kernels_available=True).reason
