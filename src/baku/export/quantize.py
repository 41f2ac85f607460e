"""``baku export ... --quantize int8``: an opt-in int8 copy of an fp32 export (never the default).

ONNX Runtime's dynamic quantization (``onnxruntime.quantization.quantize_dynamic``) stores the weights
of the graph's MatMul and Gemm nodes as int8 (per output channel) and quantizes their activations to
uint8 at run time, per call, from the observed range; convolutions, normalization and everything else
stay fp32. The actions then differ from the fp32 policy's: the metadata records by how much on the
export's own example observations (``quantized.max_abs_action_diff``, in action units, un-normalized),
and ``baku export`` prints it. Whether it is faster depends on the CPU (VNNI / AMX int8 instructions)
and on how much of the step is MatMul: benchmarks/runtime_latency.py times it beside fp32
(``--onnx-variants "int8:quantize=int8"``), docs/results.md ("Inference and serving latency") has the figures.

The result is an ordinary export folder (``model.onnx``, ``baku_export.json`` with the new sha256,
``example.npz``): every runner (``--runtime onnx``, ``LocalPolicy``) loads it as it loads fp32 ones.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from baku_client.exported import META_NAME, ExportError, ExportedNetwork

SCHEMES = ("int8",)
OPS = ["MatMul", "Gemm"]


def quantize_export(src, out, scheme: str = "int8", log=print) -> Path:
    """Write ``out``: the export folder ``src`` with its MatMul/Gemm weights in int8; returns out."""
    if scheme not in SCHEMES:
        raise ExportError(f"--quantize {scheme!r}: choose one of {list(SCHEMES)}")
    try:
        from onnxruntime.quantization import QuantType, quantize_dynamic
    except ImportError as e:
        raise ExportError(f"--quantize needs onnxruntime.quantization ({e}); install the onnx extra") from None
    import hashlib

    src, out = Path(src), Path(out)
    md = json.loads((src / META_NAME).read_text())
    if md.get("quantized"):
        raise ExportError(f"{src} is already quantized ({md['quantized'].get('scheme')})")
    if out.exists() and any(out.iterdir()):
        raise ExportError(f"{out} exists and is not empty")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    t0 = time.perf_counter()
    try:
        import onnx

        # The exporter's value_info holds shapes the quantizer's own shape inference disagrees with
        # ("Inferred shape and existing shape differ"); ONNX Runtime re-infers them at load anyway.
        graph = onnx.load(str(src / md["model_file"]))
        del graph.graph.value_info[:]
        onnx.save(graph, str(tmp / "fp32.onnx"))
        logger = logging.getLogger()
        level = logger.level
        logger.setLevel(logging.ERROR)  # it suggests pre-processing on every call; shapes are re-inferred
        try:
            quantize_dynamic(str(tmp / "fp32.onnx"), str(tmp / md["model_file"]), op_types_to_quantize=OPS,
                             per_channel=True, weight_type=QuantType.QInt8,
                             # fused contrib ops (baku.export.fuse) have no ONNX shape inference: say fp32
                             extra_options={"DefaultTensorType": onnx.TensorProto.FLOAT})
        finally:
            logger.setLevel(level)
        (tmp / "fp32.onnx").unlink()
        data = (tmp / md["model_file"]).read_bytes()
        ex_path = src / "example.npz"
        shutil.copy(ex_path, tmp / "example.npz")
        md_q = dict(md, model_sha256=hashlib.sha256(data).hexdigest())
        md_q["quantized"] = {"scheme": "int8 dynamic (onnxruntime.quantization.quantize_dynamic)", "ops": OPS,
                             "weights": "int8 per channel", "activations": "uint8, range per call",
                             "from_sha256": md["model_sha256"]}
        (tmp / META_NAME).write_text(json.dumps(md_q, indent=1))
        ex = dict(np.load(ex_path))
        ref = ex.pop("actions")
        got = ExportedNetwork(tmp).run(ex)  # loads (the sha256 and graph checks) and runs the int8 graph
        md_q["quantized"]["max_abs_action_diff"] = float(np.abs(got - ref).max())
        md_q["quantized"]["example_rows"] = int(len(ref))
        md_q["quantized"]["seconds"] = round(time.perf_counter() - t0, 2)
        (tmp / META_NAME).write_text(json.dumps(md_q, indent=1))
    except ExportError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    except Exception as e:  # onnxruntime.quantization raises assorted types for graphs it cannot handle
        shutil.rmtree(tmp, ignore_errors=True)
        raise ExportError(f"int8 quantization of {src / md['model_file']} failed: {type(e).__name__}: "
                          f"{str(e)[:300]}") from e
    tmp.chmod(0o755)
    if out.exists():
        out.rmdir()
    tmp.rename(out)
    q = md_q["quantized"]
    log(f"quantized {src} -> {out / md['model_file']} (int8 {'/'.join(OPS)} weights, {len(data) / 2**20:.1f} MiB; "
        f"actions differ from the fp32 export's by up to {q['max_abs_action_diff']:.2e} on {q['example_rows']} "
        f"example observations)")
    return out
