"""An exported BAKU network (``baku export CHECKPOINT --format onnx``) loaded into ONNX Runtime; numpy only.

    net = ExportedNetwork("exports/metaworld")        # checks the folder, loads the graph
    chunks = net.run({"images": u8[N, T, V, H, W, 3], "proprio": f32[N, T, P], "instruction": i64[N]})

The folder holds ``model.onnx`` and ``baku_export.json``. Everything is checked at load, so a bad export
fails before the first episode, never mid-episode: the metadata's format and fields; ``model.onnx``'s
sha256 against the metadata (a truncated or modified file); the graph's inputs and output against the
sizes the metadata states (cameras, image size, history, proprio/state dims, chunk, action dim), naming
the field that disagrees. ``check_inputs`` then refuses an input that does not fit, naming it.

Needs ``onnxruntime`` (``pip install 'baku-policy-client[onnx]'``); without it loading raises
``RuntimeMissing`` saying so.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

FORMAT = "baku-onnx-1"
META_NAME = "baku_export.json"
REQUIRED = ("format", "model_file", "model_sha256", "inputs", "outputs", "batch", "cameras", "image_size",
            "proprio_dim", "state_dim", "action_dim", "chunk", "history", "instructions", "ensemble", "ensemble_m")
_DTYPES = {"uint8": "tensor(uint8)", "float32": "tensor(float)", "int64": "tensor(int64)"}


class ExportError(ValueError):
    """An export folder is missing, corrupt, or does not agree with itself; the message names the field."""


class InputError(ValueError):
    """An input (observation) does not fit the exported graph; the message names the key."""


class RuntimeMissing(ImportError):
    """onnxruntime is not installed."""


def import_onnxruntime(extra: str = "pip install 'baku-policy-client[onnx]' (or pip install onnxruntime)"):
    try:
        import onnxruntime
    except ImportError as e:
        raise RuntimeMissing(f"running an exported policy needs onnxruntime, which is not installed ({e}); "
                             f"install it with: {extra}") from None
    return onnxruntime


def read_metadata(folder) -> dict:
    """The export's metadata, checked for format and the fields every runner needs."""
    folder = Path(folder)
    path = folder / META_NAME
    if not path.is_file():
        raise ExportError(f"{folder}: not an exported baku policy (no {META_NAME}; make one with "
                          "'baku export CHECKPOINT --format onnx --out DIR')")
    try:
        md = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ExportError(f"{path}: unreadable metadata ({e})") from None
    if not isinstance(md, dict) or md.get("format") != FORMAT:
        raise ExportError(f"{path}: format {md.get('format') if isinstance(md, dict) else None!r}, expected "
                          f"{FORMAT!r} (re-export with this baku version)")
    missing = [k for k in REQUIRED if k not in md]
    if missing:
        raise ExportError(f"{path}: metadata field {missing[0]!r} is missing")
    return md


def expected_inputs(md: dict) -> dict[str, list]:
    """name -> shape ("batch" or an int per dim) that the metadata's sizes imply, with the field behind each."""
    T, V, S = int(md["history"]), len(md["cameras"]), int(md["image_size"])
    b = "batch" if md["batch"] == "dynamic" else int(md["batch"])
    exp = {}
    if md["cameras"]:
        exp["images"] = [b, T, V, S, S, 3]
    if md["proprio_dim"]:
        exp["proprio"] = [b, T, int(md["proprio_dim"])]
    if md["state_dim"]:
        exp["state"] = [b, T, int(md["state_dim"])]
    if md.get("language", bool(md["instructions"])):
        exp["instruction"] = [b]
    if md.get("prompt", "text") != "text":
        exp["goal_images"] = [b, V, S, S, 3]
    return exp


_FIELDS = {"images": ["batch", "history", "cameras", "image_size", "image_size", "channels (3)"],
           "goal_images": ["batch", "cameras", "image_size", "image_size", "channels (3)"],
           "proprio": ["batch", "history", "proprio_dim"], "state": ["batch", "history", "state_dim"],
           "instruction": ["batch"], "actions": ["batch", "chunk", "action_dim"]}


def _compare(name: str, want: list, got: list, where: str) -> None:
    if len(want) != len(got):
        raise ExportError(f"{where}: graph {name} has shape {got}, the metadata implies {want}")
    for i, (w, g) in enumerate(zip(want, got)):
        dyn_w, dyn_g = not isinstance(w, int), not isinstance(g, int)
        if dyn_w != dyn_g or (not dyn_w and w != g):
            raise ExportError(f"{where}: metadata field {_FIELDS[name][i]!r} says {w} but the graph's {name!r} "
                              f"input has {g} there (shape {got}): the metadata does not belong to this model")


# ONNX Runtime's intra-op workers keep spinning for tens of ms after every run by default. A robot asks every
# 100 ms, so that spinning burned ~50 ms of CPU per request (half a core per 10 Hz robot) on a 2-vCPU Zen 3 and
# competed with the caller's own threads and other processes; stopped when a run returns (and spinning again
# inside the next run), the paced median was the same or better. The server and LocalPolicy both get it.
SESSION_DEFAULTS = {"session.force_spinning_stop": "1"}

class ExportedNetwork:
    """folder: an export folder. threads: ONNX Runtime intra-op threads (0 = its default). spin: let idle
    worker threads spin-wait (ONNX Runtime's default: lowest latency on free cores; False yields the CPU,
    kinder to other busy processes on a shared machine). session_config: more ONNX Runtime session
    config entries ({"session.set_denormal_as_zero": "1"}, ...), applied after baku's own."""

    def __init__(self, folder, threads: int = 0, providers: list[str] | None = None, spin: bool = True,
                 session_config: dict[str, str] | None = None):
        self.folder = Path(folder)
        self.meta = md = read_metadata(self.folder)
        ort = import_onnxruntime()
        path = self.folder / md["model_file"]
        if not path.is_file():
            raise ExportError(f"{self.folder}: {md['model_file']} is missing")
        data = path.read_bytes()
        self.model_bytes = len(data)
        if hashlib.sha256(data).hexdigest() != md["model_sha256"]:
            raise ExportError(f"{path}: sha256 does not match the metadata's model_sha256 (a truncated, corrupt or "
                              f"replaced file; {len(data)} bytes): re-export it")
        opts = ort.SessionOptions()
        if threads > 0:
            opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        if not spin:
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        for key, value in {**SESSION_DEFAULTS, **(session_config or {})}.items():
            opts.add_session_config_entry(str(key), str(value))
        try:
            self.session = ort.InferenceSession(data, opts, providers=providers or ["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for an unparsable graph
            raise ExportError(f"{path}: onnxruntime cannot load it ({type(e).__name__}: {str(e)[:300]})") from None
        self._check_graph()
        self.instructions = list(md["instructions"])
        self._index = {s: i for i, s in enumerate(self.instructions)}

    def _check_graph(self) -> None:
        md, where = self.meta, str(self.folder)
        graph = {i.name: i for i in self.session.get_inputs()}
        want = expected_inputs(md)
        for name in want:
            if name not in graph:
                raise ExportError(f"{where}: the metadata implies a graph input {name!r} that the graph lacks "
                                  f"(its inputs: {sorted(graph)})")
        for name, node in graph.items():
            if name not in want:
                raise ExportError(f"{where}: graph input {name!r} is not described by the metadata")
            _compare(name, want[name], list(node.shape), where)
            spec = {s["name"]: s for s in md["inputs"]}.get(name)
            if spec is None or _DTYPES.get(spec["dtype"]) != node.type:
                raise ExportError(f"{where}: input {name!r} is {node.type} in the graph, metadata says "
                                  f"{spec and spec['dtype']}")
        self.input_names = list(graph)
        self._want = want  # for check_inputs, per call
        self._dtypes = {s["name"]: np.dtype(s["dtype"]) for s in md["inputs"]}
        outs = self.session.get_outputs()
        if len(outs) != 1:
            raise ExportError(f"{where}: the graph has {len(outs)} outputs, expected one ('actions')")
        b = "batch" if md["batch"] == "dynamic" else int(md["batch"])
        _compare("actions", [b, int(md["chunk"]), int(md["action_dim"])], list(outs[0].shape), where)
        self.output_name = outs[0].name

    def instruction_index(self, texts: list[str]) -> np.ndarray:
        """int64 [N] indices of the instructions baked into the graph; an unknown one is an InputError."""
        out = []
        for t in texts:
            i = self._index.get(t.strip() if isinstance(t, str) else t)
            if i is None:
                raise InputError(f"instruction {t!r} is not one this exported policy was trained on (an export "
                                 f"runs no text encoder; known: {self.instructions})")
            out.append(i)
        return np.asarray(out, np.int64)

    def check_inputs(self, inputs: dict[str, np.ndarray]) -> int:
        """The batch size N of graph inputs, after checking names, dtypes and shapes (InputError names the key)."""
        n = None
        for name, shape in self._want.items():
            if name not in inputs:
                raise InputError(f"input {name!r} is missing (shape {shape})")
            x = inputs[name]
            if x.dtype != self._dtypes[name]:
                raise InputError(f"input {name!r} must be {self._dtypes[name]}, got {x.dtype}")
            if x.ndim != len(shape) or any(isinstance(w, int) and w != g for w, g in zip(shape[1:], x.shape[1:])):
                raise InputError(f"input {name!r} has shape {list(x.shape)}, the export takes {shape}")
            n = len(x) if n is None else n
            if len(x) != n:
                raise InputError(f"input {name!r} has {len(x)} rows, others have {n}")
        if self.meta["batch"] != "dynamic" and n != int(self.meta["batch"]):
            raise InputError(f"this export has a fixed batch of {self.meta['batch']}, got {n} rows")
        if "instruction" in inputs and len(inputs["instruction"]) and (
                inputs["instruction"].min() < 0 or inputs["instruction"].max() >= len(self.instructions)):
            raise InputError(f"input 'instruction' holds an index outside 0..{len(self.instructions) - 1}")
        return int(n or 0)

    def run(self, inputs: dict[str, np.ndarray]) -> np.ndarray:
        """Graph inputs (see the module docstring) -> float32 action chunks [N, q, A]."""
        self.check_inputs(inputs)
        feed = {k: np.ascontiguousarray(inputs[k]) for k in self.input_names}
        return self.session.run([self.output_name], feed)[0]
