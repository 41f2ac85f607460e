"""Checkpoints: safetensors only (never pickle), self-contained, written atomically.

A checkpoint is a folder ``<run>/checkpoints/step_XXXXXXXX/``:

- ``model.safetensors``: the policy's weights (the EMA copy when EMA is on), including the
  normalizer and the instruction-embedding table; its metadata holds the resolved config,
  the data spec, the normalization statistics and the step, so evaluation and serving
  need nothing else.
- ``train_state.safetensors``: optimizer moments, RNG state (torch CPU, the training CUDA device,
  numpy, python ``random``), raw weights when EMA is on;
  metadata holds the optimizer's param groups and the step. Only ``--resume`` reads it.

The folder is written under a temporary name and renamed; ``checkpoints/latest`` names
the newest complete one and is replaced atomically.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from safetensors import safe_open

MODEL_FILE, STATE_FILE = "model.safetensors", "train_state.safetensors"


from baku.errors import CheckpointError  # noqa: E402  (torch-free, for the CLI)
from baku.train import rng  # noqa: E402


def _tensors(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in sd.items()}


def save_checkpoint(run_dir: Path, step: int, model_sd: dict, meta: dict, optimizer: torch.optim.Optimizer,
                    raw_sd: dict | None = None, keep: int = 2, device: torch.device | None = None) -> Path:
    """Write checkpoint ``step`` of ``run_dir``; ``meta`` = {config, spec, stats} (JSON-able).
    ``device``: the training device, whose CUDA generator is saved with the CPU, numpy and python ones."""
    ck_root = Path(run_dir) / "checkpoints"
    ck_root.mkdir(parents=True, exist_ok=True)
    name = f"step_{step:08d}"
    tmp = ck_root / f".tmp-{name}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    md = {k: json.dumps(v) for k, v in meta.items()}
    md["step"] = str(step)
    md["format"] = "baku-checkpoint-1"
    save_file(_tensors(model_sd), str(tmp / MODEL_FILE), metadata=md)

    osd = optimizer.state_dict()
    state: dict[str, torch.Tensor] = {}
    for idx, st in osd["state"].items():
        for k, v in st.items():
            state[f"opt.{idx}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    # The state after step ``step``'s update: the trainer runs validation and other side work in
    # rng.isolated(), so nothing has drawn from the generators since (see baku.train.rng).
    state.update(rng.capture(device))
    if raw_sd is not None:
        state.update({f"raw.{k}": v for k, v in raw_sd.items()})
    save_file(_tensors(state), str(tmp / STATE_FILE),
              metadata={"param_groups": json.dumps(osd["param_groups"]), "step": str(step)})
    final = ck_root / name
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    latest_tmp = ck_root / f".latest-{uuid.uuid4().hex[:8]}"
    latest_tmp.write_text(name)
    os.replace(latest_tmp, ck_root / "latest")
    done = sorted(p for p in ck_root.glob("step_*") if p.is_dir())
    for old in done[:-keep] if keep > 0 else []:
        shutil.rmtree(old, ignore_errors=True)
    return final


def resolve(path: str | os.PathLike) -> Path:
    """A run folder (``runs/latest`` too), a checkpoint folder or a model.safetensors file -> the checkpoint
    folder."""
    from baku.train.latest import follow

    p = follow(path)
    if p.is_file() and p.name == MODEL_FILE:
        return p.parent
    if (p / MODEL_FILE).exists():
        return p
    latest = p / "checkpoints" / "latest"
    if latest.exists():
        return p / "checkpoints" / latest.read_text().strip()
    if not p.exists():
        raise CheckpointError(f"{p}: no such file or folder")
    raise CheckpointError(f"{p}: not a baku checkpoint or run folder (no {MODEL_FILE}, no checkpoints/latest)")


def trained_steps(run_dir: str | os.PathLike) -> int:
    """The step of a run directory's latest checkpoint (0 when it has none yet)."""
    if not (Path(run_dir) / "checkpoints" / "latest").exists():
        return 0
    return int(read_meta(run_dir)["step"])


def read_meta(path) -> dict:
    """config / spec / stats / step of a checkpoint, without loading weights."""
    ck = resolve(path)
    with safe_open(str(ck / MODEL_FILE), "pt") as f:
        md = f.metadata() or {}
    if md.get("format") != "baku-checkpoint-1":
        raise CheckpointError(f"{ck}: not a baku checkpoint (format {md.get('format')!r})")
    out = {k: json.loads(v) for k, v in md.items() if k not in ("step", "format")}
    out["step"] = int(md["step"])
    out["path"] = str(ck)
    return out


def load_weights(path) -> dict[str, torch.Tensor]:
    return load_file(str(resolve(path) / MODEL_FILE))


def load_train_state(path, optimizer: torch.optim.Optimizer,
                     device: torch.device | None = None) -> tuple[int, dict | None]:
    """Restore optimizer moments and RNG (``device``'s CUDA generator); returns (step, raw weights or None)."""
    ck = resolve(path)
    tensors = load_file(str(ck / STATE_FILE))
    with safe_open(str(ck / STATE_FILE), "pt") as f:
        md = f.metadata()
    state: dict[int, dict] = {}
    for key, v in tensors.items():
        if key.startswith("opt."):
            _, idx, name = key.split(".", 2)
            state.setdefault(int(idx), {})[name] = v
    optimizer.load_state_dict({"state": state, "param_groups": json.loads(md["param_groups"])})
    # Moments were saved contiguous; give them their parameter's strides again (channels-last conv
    # weights). The fused AdamW kernel walks parameter and moments as flat memory, so a moment with
    # other strides than its parameter would be updated element-for-wrong-element.
    for group in optimizer.param_groups:
        for p in group["params"]:
            for name, v in optimizer.state.get(p, {}).items():
                if torch.is_tensor(v) and v.shape == p.shape and v.stride() != p.stride():
                    optimizer.state[p][name] = torch.empty_like(p, dtype=v.dtype).copy_(v)
    rng.restore(tensors, device)
    raw = {k[4:]: v for k, v in tensors.items() if k.startswith("raw.")}
    return int(md["step"]), (raw or None)
