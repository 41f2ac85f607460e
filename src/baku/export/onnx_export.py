"""``baku export CHECKPOINT --format onnx``: the whole observation -> action-chunk network as one ONNX graph.

The graph holds everything ``BakuModel.predict`` does: uint8 -> float scaling of the camera frames,
proprio/state normalization, the instruction embeddings (a baked-in table, so no text encoder runs at
inference: the input is the instruction's index in the metadata's ``instructions`` list), encoders,
trunk, head and the action un-normalization. Inputs (only those the configuration uses)::

    images       uint8   [B, T, V, H, W, 3]   T = data.history, V = cameras (metadata order)
    proprio      float32 [B, T, P]            raw (normalized inside)
    state        float32 [B, T, S]            raw (state policies)
    instruction  int64   [B]                  index into metadata["instructions"]
    goal_images  uint8   [B, V, H, W, 3]      goal-image prompts
    -> actions   float32 [B, q, A]            raw (un-normalized) action chunk for the last step

B is dynamic by default (``batch=N`` fixes it). The folder holds ``model.onnx``,
``baku_export.json`` (see ``baku_client.exported`` for the metadata fields and the checks at load) and
``example.npz`` (random inputs with the PyTorch graph's actions on them: the self-check ``baku export``
runs, and a quick check on another machine).

Heads: ``mlp`` exports; ``gmm`` with inference mode/mean, ``bet`` and ``vqbet`` with argmax export
(their ``sample`` inference draws random numbers inside the graph: refused unless ``deterministic``,
which exports argmax / mode instead and records it); ``diffusion`` does not (its DDIM/DDPM sampling
loop draws fresh noise at every denoising step: exporting it would need the noise of every step as an
input and the loop unrolled, not done).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import shutil
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

import baku.serve.protocol  # noqa: F401  (makes baku_client importable from a source checkout)
from baku.models.baku import BakuModel
# One error class for "this export cannot be made / loaded as asked" on both sides (the message says why).
from baku_client.exported import ExportError

FORMAT = "baku-onnx-1"
MODEL_NAME = "model.onnx"
META_NAME = "baku_export.json"
OPSET = 18
# head -> (config key of its inference mode, the modes that draw random numbers, the deterministic one)
_SAMPLING = {"gmm": ("gmm_inference", ("sample",), "mode"), "bet": ("bet_inference", ("sample",), "argmax"),
             "vqbet": ("vqbet_inference", ("sample",), "argmax")}


@contextlib.contextmanager
def _quiet():
    """The exporter prints progress lines and warns about torchvision ops it cannot find; keep the CLI's
    output to baku's own lines (a failure still raises with the exporter's message)."""
    log = logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        log.setLevel(level)


def config_hash(config: dict) -> str:
    """sha256 (16 hex) of the canonical JSON of a checkpoint's config: ties an export to its training config."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


def head_inference(model: BakuModel, deterministic: bool = False) -> str | None:
    """The inference mode the export runs for this head (None: the head has no modes). Raises ExportError
    for a head, or a head's mode, that cannot be a fixed graph."""
    name = model.cfg.model.head
    if getattr(model.cfg.model, "arch", "baku") != "baku":  # RT-1 / MT-ACT: their own fixed heads
        return None
    if name == "diffusion":
        raise ExportError("model.head=diffusion cannot be exported: its sampling loop (DDIM/DDPM, "
                          f"{model.head.inference_steps} steps) draws fresh Gaussian noise at every denoising "
                          "step; an ONNX graph would need every step's noise as an input and the loop unrolled. "
                          "Use --runtime torch for this checkpoint")
    if name not in _SAMPLING:
        return None
    key, sampling, fixed = _SAMPLING[name]
    mode = model.head.inference
    if mode in sampling:
        if not deterministic:
            raise ExportError(f"model.head={name} runs with model.{key}={mode}, which draws random numbers inside "
                              f"the network (torch.multinomial / randn: not a deterministic graph). Export with "
                              f"--deterministic to run {key}={fixed} instead (recorded in the metadata), or "
                              f"train/serve it with --runtime torch")
        return fixed
    return mode


class ExportGraph(nn.Module):
    """``model.predict`` (any architecture of ``baku.models.arch``: BAKU, RT-1, MT-ACT) with positional
    tensor inputs (``names``, in order; the instruction as an index into ``instr_emb``) and the head's
    inference mode fixed to ``inference`` while it runs."""

    def __init__(self, model: nn.Module, names: list[str], inference: str | None):
        super().__init__()
        self.model, self.names, self.inference = model, list(names), inference

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        head = getattr(self.model, "head", None)
        old = getattr(head, "inference", None)
        if self.inference is not None:
            head.inference = self.inference
        try:
            return self.model.predict(dict(zip(self.names, inputs))).float()  # [B, q, A] raw actions
        finally:
            if self.inference is not None:
                head.inference = old


def input_specs(model: BakuModel) -> list[dict]:
    """Name, dtype and shape (first dim "batch") of each graph input this configuration uses."""
    s, T, V = model.spec, model.history, len(model.cameras)
    specs = []
    if model.cameras:
        specs.append({"name": "images", "dtype": "uint8", "shape": ["batch", T, V, s.image_size, s.image_size, 3]})
    if model.use_proprio:
        specs.append({"name": "proprio", "dtype": "float32", "shape": ["batch", T, s.proprio_dim]})
    if model.use_state:
        specs.append({"name": "state", "dtype": "float32", "shape": ["batch", T, s.state_dim]})
    if model.use_lang:
        specs.append({"name": "instruction", "dtype": "int64", "shape": ["batch"]})
    if model.goal:
        specs.append({"name": "goal_images", "dtype": "uint8", "shape": ["batch", V, s.image_size, s.image_size, 3]})
    return specs


def example_inputs(specs: list[dict], batch: int, n_instructions: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random inputs of these specs with ``batch`` rows (instruction indices < n_instructions)."""
    rng = np.random.default_rng(seed)
    out = {}
    for sp in specs:
        shape = [batch] + list(sp["shape"][1:])
        if sp["dtype"] == "uint8":
            out[sp["name"]] = rng.integers(0, 256, shape, dtype=np.uint8)
        elif sp["dtype"] == "int64":
            out[sp["name"]] = rng.integers(0, max(1, n_instructions), shape).astype(np.int64)
        else:
            out[sp["name"]] = rng.normal(size=shape).astype(np.float32)
    return out


def export_onnx(model: BakuModel, meta: dict, out, batch: int | None = None, deterministic: bool = False,
                opset: int = OPSET, log=print, fuse: bool = True) -> Path:
    """Write ``out/model.onnx`` + ``out/baku_export.json`` for a loaded model (weights in place); returns out.

    meta: the checkpoint's metadata (read_meta); batch: None = dynamic batch, N = fixed at N.
    fuse: rewrite GELU and residual-add + LayerNorm patterns into ONNX Runtime's fused operators
    (``baku.export.fuse``: fp32, checked on the example inputs, recorded as metadata "fusion").
    Written into a temporary sibling folder and renamed, so a failed export leaves nothing half-written.
    """
    from baku import kernels

    model = model.cpu().eval()
    inference = head_inference(model, deterministic)
    specs = input_specs(model)
    names = [sp["name"] for sp in specs]
    n_instr = len(model.spec.instructions)
    if model.use_lang and n_instr == 0:
        raise ExportError("the policy is language-conditioned but its checkpoint holds no instructions to bake in")
    ex_batch = batch or 2  # an example batch of 1 would make the exporter specialize the batch dimension to 1
    ex = example_inputs(specs, ex_batch, n_instr)
    args = tuple(torch.from_numpy(ex[n]) for n in names)
    graph = ExportGraph(model, names, inference).eval()
    dyn = None
    if batch is None:
        b = torch.export.Dim("batch", min=1, max=4096)
        dyn = (tuple({0: b} for _ in names),)  # forward(*inputs): one varargs parameter
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise ExportError(f"{out} exists and is not empty")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    was = kernels._enabled
    kernels.set_enabled(False)  # the compiled CPU kernels are opaque to the exporter; trace the PyTorch layers
    t0 = time.perf_counter()
    try:
        with torch.no_grad(), _quiet():
            ref = graph(*args).numpy()
            torch.onnx.export(graph, args, str(tmp / MODEL_NAME), dynamo=True, input_names=names,
                              output_names=["actions"], dynamic_shapes=dyn, opset_version=opset,
                              external_data=False, verbose=False)
    except ExportError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    except Exception as e:
        shutil.rmtree(tmp, ignore_errors=True)
        root = e
        while root.__cause__ is not None:  # the exporter wraps the error that says what failed
            root = root.__cause__
        raise ExportError(f"torch.onnx.export failed for model.head={model.cfg.model.head}, "
                          f"model.trunk={model.cfg.model.trunk}: {type(root).__name__}: {str(root)[:500]}") from e
    finally:
        kernels.set_enabled(was)
    fusion = {"applied": False, "reason": "fuse=False"}
    if fuse:
        from baku.export.fuse import fuse_graph

        fusion = fuse_graph(tmp / MODEL_NAME, ex, model.cfg.model.n_head, model.cfg.model.hidden_dim)
    seconds = time.perf_counter() - t0
    data = (tmp / MODEL_NAME).read_bytes()
    md = metadata(model, meta, specs, batch, inference, opset, hashlib.sha256(data).hexdigest())
    md["export_seconds"] = round(seconds, 2)
    md["fusion"] = fusion
    (tmp / META_NAME).write_text(json.dumps(md, indent=1))
    np.savez(tmp / "example.npz", **ex, actions=ref)  # what the exporter's PyTorch graph gave: a self-check
    tmp.chmod(0o755)  # mkdtemp's folder is private; the export is an ordinary folder
    if out.exists():
        out.rmdir()
    tmp.rename(out)
    log(f"exported {meta.get('path')} -> {out / MODEL_NAME} ({len(data) / 2**20:.1f} MiB, {seconds:.1f} s, "
        f"batch {'dynamic' if batch is None else batch}, opset {opset})")
    return out


def metadata(model: BakuModel, meta: dict, specs: list[dict], batch: int | None, inference: str | None,
             opset: int, sha256: str) -> dict:
    import onnx

    from baku.eval.shard import weights_hash

    s, cfg = model.spec, model.cfg
    return {
        "format": FORMAT, "model_file": MODEL_NAME, "model_sha256": sha256,
        "inputs": specs, "outputs": [{"name": "actions", "dtype": "float32",
                                      "shape": ["batch", model.chunk, s.action_dim]}],
        "batch": "dynamic" if batch is None else int(batch),
        "cameras": list(model.cameras), "image_size": s.image_size if model.cameras else 0,
        "proprio_dim": s.proprio_dim if model.use_proprio else 0, "state_dim": s.state_dim if model.use_state else 0,
        "action_dim": s.action_dim, "action_meaning": list(s.action_meaning), "chunk": model.chunk,
        "history": model.history, "control_hz": s.fps, "instructions": list(s.instructions) if model.use_lang else [],
        "language": bool(model.use_lang), "prompt": cfg.model.prompt, "head": cfg.model.head,
        "head_inference": inference,
        # True when --deterministic replaced the configured sampling mode: actions differ from the torch policy's
        "deterministic_override": inference is not None and inference != getattr(model.head, "inference", None),
        "ensemble": cfg.policy.ensemble, "ensemble_m": cfg.policy.ensemble_m, "suite": cfg.suite,
        "stats": meta.get("stats"), "spec": s.to_dict(), "config": meta.get("config"),
        "config_hash": config_hash(meta.get("config") or {}), "step": meta.get("step", 0),
        "checkpoint": meta.get("path"), "weights_sha256": weights_hash(meta.get("path")),
        "opset": opset, "torch_version": torch.__version__, "onnx_version": onnx.__version__,
    }
