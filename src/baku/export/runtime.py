"""The inference runtime under a ``baku.policy.Policy``: PyTorch eager (``torch``) or ONNX Runtime (``onnx``).

``Policy`` builds the graph inputs (history stacking, instruction -> index) and keeps the temporal
ensembling either way; only the network's forward changes. With ``onnx``:

- ``Policy.from_checkpoint(ckpt, runtime="onnx")`` exports the checkpoint (``baku.export.onnx_export``)
  into ``export_dir`` (reused when it already holds an export of the same weights and config) or into a
  temporary folder (a few seconds), then loads it;
- ``Policy.from_export(folder)`` loads an export alone (the checkpoint is not needed).

The graph runs no text encoder, so an ONNX policy accepts only the instructions it was trained on.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

import baku.serve.protocol  # noqa: F401  (makes baku_client importable from a source checkout)
from baku_client.exported import META_NAME, ExportedNetwork, ExportError, InputError, RuntimeMissing  # noqa: F401

RUNTIMES = ("torch", "onnx")
TEMP_PREFIX = "baku-onnx-"
PACKAGES = "onnx, onnxruntime, onnxscript"  # what the onnx extra brings


class RuntimeUnavailable(RuntimeError):
    """The runtime asked for cannot run here (onnxruntime missing, the head cannot export, ...)."""


def check_runtime(runtime: str) -> str:
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime {runtime!r}: choose one of {list(RUNTIMES)}")
    if runtime == "onnx":
        for mod in ("onnxruntime", "onnx", "onnxscript"):
            try:
                __import__(mod)
            except ImportError:
                from baku.install import install_hint

                raise RuntimeUnavailable(f"--runtime onnx needs the '{mod}' package, which is not installed; "
                                         f"install the onnx extra: {install_hint('onnx')}  ({PACKAGES})") from None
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


def ensure_export(model, meta: dict, export_dir=None, deterministic: bool = False, log=_stderr) -> Path:
    """An export folder of this checkpoint: ``export_dir`` if it already holds one of the same weights and
    config, else a new export there (or in a temporary folder when export_dir is None: the caller removes
    it once loaded, see ``drop_temporary``)."""
    from baku.export.onnx_export import export_onnx

    if export_dir is not None:
        d = Path(export_dir)
        if is_export(d):
            if _matches(d, meta):
                return d
            raise RuntimeUnavailable(f"{d} holds an export of another checkpoint or config (config_hash / "
                                     "weights_sha256 differ); give an empty or new --export-dir")
        out = d
    else:
        out = Path(tempfile.mkdtemp(prefix=TEMP_PREFIX)) / "export"
    try:
        return export_onnx(model, meta, out, deterministic=deterministic, log=log)
    except ExportError as e:
        raise RuntimeUnavailable(f"--runtime onnx: {e}") from None


def drop_temporary(folder: Path) -> None:
    """Remove an export ``ensure_export`` made in a temporary folder (ONNX Runtime holds the graph in memory)."""
    if folder.parent.name.startswith(TEMP_PREFIX) and folder.parent.parent == Path(tempfile.gettempdir()):
        shutil.rmtree(folder.parent, ignore_errors=True)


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
        check_runtime("onnx")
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

    def predict(self, batch: dict[str, np.ndarray]) -> np.ndarray:
        """Graph inputs with N rows -> [N, q, A]; N = 1 runs on the solo session when there is one."""
        if self.solo is not None and len(next(iter(batch.values()))) == 1:
            return self.solo.run(batch)
        return self.net.run(batch)


def add_runtime_args(p) -> None:
    """``--runtime`` and ``--export-dir`` for the commands that run a policy (eval, serve, act)."""
    p.add_argument("--runtime", choices=list(RUNTIMES), default="torch",
                   help="inference runtime: torch (PyTorch eager) or onnx (ONNX Runtime; exports the "
                        "checkpoint first; serve and act also take an export folder as CHECKPOINT; needs the onnx "
                        "extra)")
    p.add_argument("--export-dir", default=None, metavar="DIR",
                   help="--runtime onnx: keep the export in DIR and reuse it next time (default: a temporary "
                        "folder, re-exported each start, a few seconds)")


def policy_from_args(args, threads: int = 0, **kw):
    """The Policy of ``args.checkpoint`` with ``args.runtime``; runtime problems become UserErrors."""
    from baku.cli import UserError
    from baku.policy import Policy

    try:
        return Policy.from_checkpoint(args.checkpoint, runtime=args.runtime, export_dir=args.export_dir,
                                      threads=threads, **kw)
    except (RuntimeUnavailable, ExportError) as e:
        raise UserError(str(e)) from None
