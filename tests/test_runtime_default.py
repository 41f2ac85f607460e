"""The default runtime (auto): ONNX Runtime when the onnx extra is installed and the checkpoint exports and
matches PyTorch, else torch with a one-line reason; an instruction the graph lacks runs on torch; --runtime
forces either; --runtime onnx without the extra names the install command."""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")

from baku.policy import Policy  # noqa: E402

CAMS, SIZE, PDIM, ADIM = ["front"], 32, 3, 2
INSTR = "reach the red cube"


def _obs(seed: int, instruction: str = INSTR) -> dict:
    rng = np.random.default_rng(seed)
    return {"images": {c: rng.integers(0, 256, (1, SIZE, SIZE, 3), dtype=np.uint8) for c in CAMS},
            "proprio": rng.normal(size=(1, PDIM)).astype(np.float32), "instruction": instruction}


@pytest.fixture(scope="module")
def ck(tmp_path_factory):
    """A tiny random checkpoint whose export is already cached (made by runtime auto)."""
    from baku.serve.random_checkpoint import random_checkpoint

    ck = random_checkpoint(tmp_path_factory.mktemp("auto"), cameras=CAMS, image_size=SIZE, proprio_dim=PDIM,
                           action_dim=ADIM)
    assert Policy.from_checkpoint(ck, runtime="auto", log=lambda s: None).runtime == "onnx"
    return Path(ck)


@pytest.fixture
def no_env(monkeypatch):
    monkeypatch.delenv("BAKU_RUNTIME", raising=False)


def test_auto_is_the_default_and_runs_onnx(ck, no_env):
    lines: list[str] = []
    pol = Policy.from_checkpoint(ck, log=lines.append)
    assert pol.runtime == "onnx" and pol.runtime_note is None and lines == []  # cached: nothing to say
    assert pol.describe()["accepts_new_instructions"] is True
    opts = pol.backend.net.session.get_session_options()  # idle workers stop spinning between paced requests
    assert opts.get_session_config_entry("session.force_spinning_stop") == "1"
    from baku_client.runner import LocalPolicy  # the robot-side runner of the same export, no server

    local = LocalPolicy(next(p.parent for p in Path(ck).rglob("baku_export.json")))
    assert local.net.session.get_session_options().get_session_config_entry("session.force_spinning_stop") == "1"
    ref = Policy.from_checkpoint(ck, runtime="torch")
    assert ref.runtime == "torch" and ref.backend is None
    for t in range(3):
        assert np.abs(pol.act(_obs(t)) - ref.act(_obs(t))).max() < 1e-5


def test_a_new_instruction_runs_on_torch_with_the_same_actions(ck):
    pol, ref = Policy.from_checkpoint(ck, runtime="auto", log=lambda s: None), Policy.from_checkpoint(ck, runtime="torch")
    vec = np.random.default_rng(0).normal(size=pol._emb[INSTR].shape).astype(np.float32)
    for p in (pol, ref):
        p._emb["pick the cup"] = vec / np.linalg.norm(vec)  # as the text encoder would have embedded it
    calls = []
    real = pol.backend.predict
    pol.backend.predict = lambda batch: calls.append(1) or real(batch)
    a, b = pol.act(_obs(1, "pick the cup")), ref.act(_obs(1, "pick the cup"))
    assert calls == [] and np.abs(a - b).max() < 1e-5
    pol.act(_obs(2))
    assert calls == [1]  # a trained instruction is back on the graph


def test_onnx_refuses_new_instructions(ck):
    from baku.policy import ObservationError

    pol = Policy.from_checkpoint(ck, runtime="onnx", log=lambda s: None)
    assert pol.describe()["accepts_new_instructions"] is False
    with pytest.raises(ObservationError, match="not one this exported policy"):
        pol.act(_obs(0, "pick the cup"))


def test_auto_without_the_extra_falls_back_with_the_install_command(ck, monkeypatch):
    from baku.install import install_hint

    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime -> ImportError
    lines: list[str] = []
    pol = Policy.from_checkpoint(ck, runtime="auto", log=lines.append)
    assert pol.runtime == "torch" and install_hint("onnx") in pol.runtime_note
    assert len(lines) == 1 and lines[0].startswith("runtime torch: ") and "\n" not in lines[0]


def test_onnx_without_the_extra_names_the_install_command(ck, monkeypatch, capsys):
    from baku.cli import main
    from baku.install import install_hint

    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    assert main(["serve", str(ck), "--runtime", "onnx", "--port", "0"]) == 2
    assert install_hint("onnx") in capsys.readouterr().err


def test_auto_falls_back_for_a_head_that_cannot_export(tmp_path, monkeypatch):
    from baku.serve.random_checkpoint import random_checkpoint

    diff = random_checkpoint(tmp_path, cameras=CAMS, image_size=SIZE, proprio_dim=PDIM, action_dim=ADIM,
                             overrides=["model.head=diffusion"])

    def no_export(*a, **k):
        raise AssertionError("a head that cannot export must not be traced")

    monkeypatch.setattr("baku.export.onnx_export.export_onnx", no_export)
    lines: list[str] = []
    pol = Policy.from_checkpoint(diff, runtime="auto", log=lines.append)
    assert pol.runtime == "torch" and "diffusion" in pol.runtime_note and len(lines) == 1
    assert not (Path(diff) / "export").exists() or not any((Path(diff) / "export").iterdir())


def test_auto_falls_back_when_the_export_fails(ck, tmp_path, monkeypatch):
    from baku.export.runtime import ExportError

    fresh = tmp_path / "ck"
    shutil.copytree(ck, fresh, ignore=shutil.ignore_patterns("export"))

    def failing(*a, **k):
        raise ExportError("torch.onnx.export failed for model.head=mlp: RuntimeError: an op it cannot trace")

    monkeypatch.setattr("baku.export.onnx_export.export_onnx", failing)
    pol = Policy.from_checkpoint(fresh, runtime="auto", log=lambda s: None)
    assert pol.runtime == "torch" and "an op it cannot trace" in pol.runtime_note
    assert not [p for p in (fresh / "export").iterdir()]  # nothing half-written left


def test_auto_falls_back_when_the_parity_check_fails(ck, monkeypatch):
    from baku.export.runtime import ExportError, OnnxBackend

    def bad(self, model):
        raise ExportError(f"{self.folder}: the export's actions differ from the PyTorch network's by 0.5")

    monkeypatch.setattr(OnnxBackend, "parity", bad)
    pol = Policy.from_checkpoint(ck, runtime="auto", log=lambda s: None)
    assert pol.runtime == "torch" and "differ from the PyTorch network" in pol.runtime_note


def test_runtime_environment_variable(monkeypatch):
    from baku.export.runtime import check_runtime, default_runtime

    monkeypatch.delenv("BAKU_RUNTIME", raising=False)
    assert default_runtime() == "auto" and check_runtime(None) == "auto"
    monkeypatch.setenv("BAKU_RUNTIME", "torch")
    assert check_runtime(None) == "torch" and check_runtime("onnx") == "onnx"
    monkeypatch.setenv("BAKU_RUNTIME", "tensorrt")
    with pytest.raises(ValueError, match="BAKU_RUNTIME"):
        default_runtime()


def test_serve_runtime_choice(monkeypatch, capsys):
    from baku.cli import UserError
    from baku.commands.serve import _runtime

    monkeypatch.delenv("BAKU_RUNTIME", raising=False)
    args = argparse.Namespace(runtime=None, precision="bf16", device="cpu", solo_threads=0)
    assert _runtime(args) == "torch" and "runtime torch: --precision bf16" in capsys.readouterr().err
    args.precision = "fp32"
    assert _runtime(args) == "auto"
    args.runtime, args.precision = "onnx", "bf16"
    with pytest.raises(UserError, match="apply to --runtime torch"):
        _runtime(args)


def test_serve_defaults_to_onnx_and_still_takes_new_instructions(ck):
    from baku_client import PolicyClient

    from baku.serve.process import ServerProcess

    with ServerProcess(ck, "--quiet", threads=1, env={"BAKU_RUNTIME": ""}) as srv:
        client = PolicyClient(srv.url, timeout=30)
        assert client.metadata["runtime"] == "onnx" and client.metadata["accepts_new_instructions"] is True
        assert any(line.endswith("runtime onnx") for line in srv.stdout_lines)
        obs = _obs(3)
        a = client.infer({"images": {c: v[0] for c, v in obs["images"].items()}, "proprio": obs["proprio"][0],
                          "instruction": INSTR})["action"]
        client.close()
    assert np.abs(a - Policy.from_checkpoint(ck, runtime="torch").act(obs)[0]).max() < 1e-5
