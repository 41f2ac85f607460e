"""Golden outputs: every architecture and head, the trainer, checkpoints, presets, evaluation plans and CLI
errors give exactly (bit for bit) the outputs stored in ``tests/golden/``. A restructuring of the code must
leave them as they are; an intended change of an output regenerates them with
``OMP_NUM_THREADS=1 python tests/golden/make.py`` (see ``tests/golden/cases.py`` for what is pinned)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

GOLDEN = Path(__file__).resolve().parent / "golden"
sys.path.insert(0, str(GOLDEN))

import cases  # noqa: E402

REGEN = "if the change is intended, regenerate with: OMP_NUM_THREADS=1 python tests/golden/make.py"


@pytest.fixture(scope="module")
def stored():
    return load_file(str(GOLDEN / "outputs.safetensors")), json.loads((GOLDEN / "golden.json").read_text())


def _diff(want, got, where: str, out: list[str], limit: int = 12) -> None:
    """Readable differences of two JSON values, at most ``limit`` lines."""
    if len(out) >= limit:
        return
    if isinstance(want, dict) and isinstance(got, dict):
        for k in sorted(set(want) | set(got), key=str):
            if k not in got:
                out.append(f"{where}.{k}: missing (expected {str(want[k])[:80]})")
            elif k not in want:
                out.append(f"{where}.{k}: unexpected (got {str(got[k])[:80]})")
            else:
                _diff(want[k], got[k], f"{where}.{k}", out, limit)
    elif isinstance(want, list) and isinstance(got, list) and len(want) == len(got):
        for i, (a, b) in enumerate(zip(want, got)):
            _diff(a, b, f"{where}[{i}]", out, limit)
    elif want != got:
        out.append(f"{where}: expected {str(want)[:200]!s}, got {str(got)[:200]!s}")


def _check_values(want, got, where: str) -> None:
    got = json.loads(json.dumps(got, sort_keys=True))
    if want != got:
        lines: list[str] = []
        _diff(want, got, where, lines)
        pytest.fail(f"{where} differs from the golden output:\n  " + "\n  ".join(lines) + f"\n{REGEN}",
                    pytrace=False)


def _check_tensors(stored_t: dict, got: dict[str, torch.Tensor], prefix: str) -> None:
    want = {k[len(prefix):]: v for k, v in stored_t.items() if k.startswith(prefix)}
    lines = [f"{prefix}{k}: missing" for k in sorted(set(want) - set(got))]
    lines += [f"{prefix}{k}: unexpected" for k in sorted(set(got) - set(want))]
    for k in sorted(set(want) & set(got)):
        a, b = want[k], got[k].detach().cpu()
        if a.shape != b.shape or a.dtype != b.dtype:
            lines.append(f"{prefix}{k}: shape/dtype {list(b.shape)} {b.dtype}, expected {list(a.shape)} {a.dtype}")
        elif not torch.equal(a, b):
            d = (a.double() - b.double()).abs()
            lines.append(f"{prefix}{k}: max |difference| {d.max().item():.3g} at {d.argmax().item()} "
                         f"({int((d > 0).sum())} of {d.numel()} values differ)")
    if lines:
        pytest.fail("tensors differ from the golden outputs:\n  " + "\n  ".join(lines) + f"\n{REGEN}", pytrace=False)


@pytest.mark.parametrize("case", list(cases.MODEL_CASES))
def test_model_forward_and_one_step(case, stored):
    tensors, values = cases.model_case(case)
    _check_tensors(stored[0], tensors, f"model/{case}/")
    _check_values(stored[1][f"model/{case}"], values, f"model/{case}")


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("golden")
    return cases.toy_dataset(root), root


@pytest.mark.parametrize("case", list(cases.TRAIN_CASES))
def test_training_run_checkpoint_and_policy(case, stored, toy):
    data, root = toy
    tensors, values = cases.train_case(case, data, root)
    _check_tensors(stored[0], tensors, f"train/{case}/")
    _check_values(stored[1][f"train/{case}"], values, f"train/{case}")


def test_presets(stored):
    _check_values(stored[1]["presets"], cases.presets(), "presets")


def test_eval_plans(stored):
    _check_values(stored[1]["eval_plan"], cases.eval_plans(), "eval_plan")


def test_cli_errors(stored, tmp_path):
    _check_values(stored[1]["cli_errors"], cases.cli_errors(tmp_path), "cli_errors")
