"""Operator fusion of an exported graph for ONNX Runtime's CPU kernels (part of ``baku export``, fp32-exact).

``torch.onnx.export`` writes the GPT trunk's tanh-GELU as eight primitive nodes (Pow, Mul, Add, Tanh, ...)
per layer and each residual add + LayerNorm as two nodes; ONNX Runtime's own graph optimizer
(``ORT_ENABLE_ALL``, applied at every load) does not recognise these patterns in this graph (its optimized
Meta-World graph still held 8 Pow and 9 Tanh nodes). ``onnxruntime.transformers.optimizer`` (the
offline optimizer shipped with onnxruntime) does: it rewrites them into ``FastGelu`` (8) and
``SkipLayerNormalization`` (16), ONNX Runtime contrib operators (domain ``com.microsoft``, in every
CPU build of onnxruntime), taking the Meta-World graph from 462 to 367 nodes. Every node is one kernel
launch and, at 2 threads, a thread-pool dispatch: at batch 1 these small nodes are a large part of the
~3 ms step (ONNX Runtime's profiler: Add, Mul, Reshape and Transpose together ~40% of node time).

The fused graph computes the same function in fp32 (actions within ~1e-6 of the unfused graph's);
``fuse_graph`` checks that on the export's example inputs and keeps the unfused graph when the
optimizer fails or the check does not hold, recording which in the metadata (``fusion``).
"""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import numpy as np

TOLERANCE = 1e-4  # largest action difference (raw units) the fused graph may have from the unfused one


def fuse_graph(path: Path, inputs: dict[str, np.ndarray], num_heads: int, hidden: int) -> dict:
    """Rewrite the ONNX file at ``path`` in place with the fusions above when they hold; returns the record
    for the metadata: {"applied": bool, "ops": {fused op: count}, "max_abs_diff" | "reason"}."""
    import onnx
    import onnxruntime as ort

    try:
        from onnxruntime.transformers.optimizer import optimize_model
    except ImportError as e:  # an onnxruntime build without its transformers tools
        return {"applied": False, "reason": f"onnxruntime.transformers unavailable ({e})"}
    model = onnx.load(str(path))
    del model.graph.value_info[:]  # the exporter's shapes disagree with the optimizer's inference; re-inferred
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # the optimizer logs every pattern it looks for
    try:
        with tempfile.TemporaryDirectory() as tmp:
            src = Path(tmp) / "in.onnx"
            onnx.save(model, str(src))
            opt = optimize_model(str(src), model_type="gpt2", num_heads=num_heads, hidden_size=hidden, opt_level=0)
            ops = {k: int(v) for k, v in opt.get_fused_operator_statistics().items() if v}
            fused = Path(tmp) / "fused.onnx"
            opt.save_model_to_file(str(fused))
            so = ort.SessionOptions()
            so.intra_op_num_threads = 1
            ref = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"]).run(None, inputs)[0]
            got = ort.InferenceSession(str(fused), so, providers=["CPUExecutionProvider"]).run(None, inputs)[0]
            diff = float(np.abs(ref - got).max())
            if not diff <= TOLERANCE:
                return {"applied": False, "reason": f"fused graph differs by {diff:.3g} > {TOLERANCE}"}
            if not ops:
                return {"applied": False, "reason": "no pattern to fuse"}
            path.write_bytes(fused.read_bytes())
            return {"applied": True, "ops": ops, "max_abs_diff": diff, "tool": "onnxruntime.transformers.optimizer"}
    except Exception as e:  # the optimizer raises assorted errors on graphs it does not know
        return {"applied": False, "reason": f"{type(e).__name__}: {str(e)[:200]}"}
    finally:
        root.setLevel(level)
