"""The inference runtime under a ``baku.policy.Policy``: PyTorch eager (``torch``), ONNX Runtime (``onnx``),
or ``auto`` (the default): ONNX Runtime wherever the checkpoint exports, else torch (``baku.export.select``).

``Policy`` builds the graph inputs (history stacking, instruction -> index) and keeps the temporal
ensembling either way; only the network's forward changes. With ONNX Runtime:

- ``Policy.from_checkpoint(ckpt)`` exports the checkpoint once into ``<checkpoint>/export/`` (or a per-user
  cache, ``baku.export.cache``) and loads that export on every later start; ``export_dir`` names a folder
  of your own instead;
- ``Policy.from_export(folder)`` loads an export alone (the checkpoint is not needed).

The graph runs no text encoder: with ``onnx`` a policy accepts only the instructions it was trained on;
with ``auto`` a request carrying another instruction runs on the PyTorch network instead.

``$BAKU_RUNTIME`` (auto, torch, onnx) sets the default of every ``Policy.from_checkpoint`` and command
that is not given a runtime.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

import baku.serve.protocol  # noqa: F401  (makes baku_client importable from a source checkout)
from baku_client.exported import META_NAME, ExportedNetwork, ExportError, InputError, RuntimeMissing  # noqa: F401

RUNTIMES = ("auto", "torch", "onnx")
RUNTIME_ENV = "BAKU_RUNTIME"
PARITY_TOL = 1e-3  # max abs action difference from PyTorch an export may have (as baku export checks)
PACKAGES = "onnx, onnxruntime, onnxscript"  # what the onnx extra brings


class RuntimeUnavailable(RuntimeError):
    """The runtime asked for cannot run here (onnxruntime missing, the head cannot export, ...)."""


def default_runtime() -> str:
    """The runtime a Policy or command gets when none is given: ``$BAKU_RUNTIME``, else auto."""
    rt = os.environ.get(RUNTIME_ENV) or "auto"
    if rt not in RUNTIMES:
        raise ValueError(f"${RUNTIME_ENV}={rt!r}: choose one of {list(RUNTIMES)}")
    return rt


def missing_package(mods=("onnxruntime", "onnx", "onnxscript")) -> str | None:
    """The first of ``mods`` (default: the onnx extra) that is not installed here (None: all are). Found, not
    imported: onnx and onnxscript take ~1 s to import and only an export needs them, not a cached one."""
    import importlib.util

    for mod in mods:
        try:
            if sys.modules.get(mod, False) is None or importlib.util.find_spec(mod) is None:
                return mod  # (a None entry in sys.modules is how an import is blocked)
        except (ImportError, ValueError):
            return mod
    return None


def check_runtime(runtime: str | None, mods=("onnxruntime", "onnx", "onnxscript")) -> str:
    """The runtime to use (None: ``default_runtime()``); ``onnx`` without its packages (``mods``) raises
    RuntimeUnavailable naming the install command."""
    runtime = runtime or default_runtime()
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime {runtime!r}: choose one of {list(RUNTIMES)}")
    mod = missing_package(mods) if runtime == "onnx" else None
    if mod is not None:
        from baku.install import install_hint

        raise RuntimeUnavailable(f"--runtime onnx needs the '{mod}' package, which is not installed; "
                                 f"install the onnx extra: {install_hint('onnx')}  ({PACKAGES})")
    return runtime


def is_export(path) -> bool:
    """True for a folder written by ``baku export ... --format onnx``."""
    return (Path(path) / META_NAME).is_file()


def _matches(folder: Path, meta: dict) -> bool:
    from baku.eval.shard import weights_hash
    from baku.export.onnx_export import config_hash

    try:
        md = json.loads((folder / META_NAME).read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return (md.get("config_hash") == config_hash(meta.get("config") or {})
            and md.get("weights_sha256") == weights_hash(meta.get("path")))


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def ensure_export(model, meta: dict, export_dir, deterministic: bool = False, log=_stderr) -> Path:
    """``export_dir`` if it already holds an export of the same weights and config, else a new export there."""
    from baku.export.onnx_export import export_onnx

    d = Path(export_dir)
    if is_export(d):
        if _matches(d, meta):
            return d
        raise RuntimeUnavailable(f"{d} holds an export of another checkpoint or config (config_hash / "
                                 "weights_sha256 differ); give an empty or new --export-dir")
    try:
        return export_onnx(model, meta, d, deterministic=deterministic, log=log)
    except ExportError as e:
        raise RuntimeUnavailable(f"--runtime onnx: {e}") from None




class OnnxBackend:
    """Policy's forward on ONNX Runtime: numpy graph inputs -> float32 chunks [N, q, A].

    solo_threads > 0 loads a second session of the same graph with that many intra-op threads and runs
    every batch of one row on it, the others on the ``threads`` session (``baku serve --solo-threads``, off
    by default): a lone robot's forward can leave a core to the server's event loop and decoding while a
    micro-batch of many robots still gets every thread. On 2 cores that tightened a small model's 1-robot
    tail and lengthened a large one's (docs/deploy.md, "Latency"). The two sessions compute the same
    function; their threads never run at once (one caller at a time).
    """

    name = "onnx"

    def __init__(self, folder, threads: int = 0, spin: bool = True, session_config: dict | None = None,
                 solo_threads: int = 0):
        check_runtime("onnx", mods=("onnxruntime",))  # running an export needs no exporter
        self.net = ExportedNetwork(folder, threads=threads, spin=spin, session_config=session_config)
        self.solo = None
        if solo_threads > 0 and solo_threads != threads:
            self.solo = ExportedNetwork(folder, threads=solo_threads, spin=spin, session_config=session_config)
        self.meta = self.net.meta
        self.folder = Path(folder)

    def check_against(self, model) -> None:
        """Refuse an export whose sizes disagree with the checkpoint's model (names the field)."""
        md, s = self.meta, model.spec
        want = {"cameras": list(model.cameras), "image_size": s.image_size if model.cameras else 0,
                "proprio_dim": s.proprio_dim if model.use_proprio else 0,
                "state_dim": s.state_dim if model.use_state else 0, "action_dim": s.action_dim,
                "chunk": model.chunk, "history": model.history,
                "instructions": list(s.instructions) if model.use_lang else []}
        for k, v in want.items():
            if md.get(k) != v:
                raise ExportError(f"{self.folder}: export metadata field {k!r} is {md.get(k)!r}, the checkpoint's "
                                  f"policy has {v!r}")

    def parity(self, model) -> float:
        """Max abs difference of this graph's actions from the PyTorch network's on fixed random inputs;
        ExportError above PARITY_TOL. Also the session's first (slowest) run, before any real request."""
        import torch

        from baku import kernels
        from baku.export.onnx_export import ExportGraph, example_inputs

        specs = self.meta["inputs"]
        rows = 2 if self.meta["batch"] == "dynamic" else int(self.meta["batch"])
        ex = example_inputs(specs, rows, len(self.meta["instructions"]), seed=12345)
        names = [sp["name"] for sp in specs]
        graph = ExportGraph(model.cpu().eval(), names, self.meta.get("head_inference"))
        was = kernels._enabled
        kernels.set_enabled(False)  # the layers the graph was traced from (no first-use kernel build)
        try:
            with torch.inference_mode():
                ref = graph(*(torch.from_numpy(ex[n]) for n in names)).numpy()
        finally:
            kernels.set_enabled(was)
        diff = float(np.abs(self.net.run(ex) - ref).max())
        if not diff <= PARITY_TOL:
            raise ExportError(f"{self.folder}: the export's actions differ from the PyTorch network's by {diff:.3g} "
                              f"(> {PARITY_TOL:g}) on random inputs")
        if self.solo is not None:
            self.solo.run(ex)
        return diff

    def predict(self, batch: dict[str, np.ndarray]) -> np.ndarray:
        """Graph inputs with N rows -> [N, q, A]; N = 1 runs on the solo session when there is one."""
        if self.solo is not None and len(next(iter(batch.values()))) == 1:
            return self.solo.run(batch)
        return self.net.run(batch)


def add_runtime_args(p) -> None:
    """``--runtime`` and ``--export-dir`` for the commands that run a policy (eval, serve, act)."""
    p.add_argument("--runtime", choices=list(RUNTIMES), default=None,
                   help="inference runtime: auto (default, or $BAKU_RUNTIME): ONNX Runtime when the onnx extra is "
                        "installed and the checkpoint exports and matches PyTorch, else torch, saying why; torch "
                        "(PyTorch eager); onnx (ONNX Runtime or an error; serve and act also take an export folder "
                        "as CHECKPOINT). The export is made once and kept in CHECKPOINT/export/")
    p.add_argument("--export-dir", default=None, metavar="DIR",
                   help="keep the ONNX export in DIR instead of CHECKPOINT/export/ (reused when it holds this "
                        "checkpoint's export)")


def policy_from_args(args, threads: int = 0, runtime: str | None = None, **kw):
    """The Policy of ``args.checkpoint`` with ``runtime`` (default ``args.runtime``); runtime problems become
    UserErrors."""
    from baku.cli import UserError
    from baku.policy import Policy

    try:
        return Policy.from_checkpoint(args.checkpoint, runtime=runtime or args.runtime, export_dir=args.export_dir,
                                      threads=threads, **kw)
    except (RuntimeUnavailable, ExportError) as e:
        raise UserError(str(e)) from None
