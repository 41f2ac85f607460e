"""``baku export CHECKPOINT --format onnx --out DIR``: a checkpoint's policy network as one ONNX graph.

    baku export runs/mw/checkpoints/latest --format onnx --out exports/mw           # dynamic batch
    baku export RUN --format onnx --out exports/xarm --batch 1                      # batch fixed at 1
    baku export RUN --format onnx --out exports/bet --deterministic                 # sampling heads -> argmax
    baku export RUN --format onnx --out exports/mw-int8 --quantize int8             # opt-in int8 MatMul/Gemm

The folder holds ``model.onnx`` and ``baku_export.json`` (cameras, sizes, chunk, action meaning, stats,
config and its hash, instruction list, opset, torch version; see ``baku.export.onnx_export``). The export
is checked before the command returns: ONNX Runtime loads it and its actions on random inputs match the
PyTorch network's (max abs difference printed). Run it with ``--runtime onnx`` (``baku eval/serve/act``),
``Policy.from_export(DIR)`` or the torch-free ``baku_client.runner.LocalPolicy(DIR)``.

``--quantize int8`` (opt-in, never the default; ``baku.export.quantize``) writes the fp32 export's int8
copy instead: the fp32 graph is exported and checked first, in a temporary folder, and the command
prints how far the int8 actions are from the PyTorch ones, which it does not refuse (they differ by design).
"""

from __future__ import annotations

import json

from baku.cli import UserError


DESCRIPTION = """A checkpoint's policy network as one ONNX graph (model.onnx) with its metadata
(baku_export.json), checked against PyTorch before the command returns:

  baku export runs/latest --format onnx --out exports/mw        # dynamic batch
  baku export RUN --format onnx --out exports/xarm --batch 1    # batch fixed at 1
  baku export RUN --format onnx --out exports/mw-int8 --quantize int8"""


def add_arguments(p) -> None:
    p.add_argument("checkpoint", help="run folder (runs/latest: the newest run), checkpoint folder or "
                                      "model.safetensors")
    p.add_argument("--format", choices=["onnx"], default="onnx", help="export format")
    p.add_argument("--out", required=True, help="folder to create (must not exist or be empty)")
    p.add_argument("--batch", type=int, default=0, help="fix the batch size at N (default 0: dynamic batch)")
    p.add_argument("--deterministic", action="store_true",
                   help="heads that sample (bet/vqbet 'sample', gmm 'sample') export their argmax / mode instead")
    p.add_argument("--opset", type=int, default=18, help="ONNX opset (default 18)")
    p.add_argument("--quantize", choices=["int8"], default=None,
                   help="opt-in: store MatMul/Gemm weights in int8 (ONNX Runtime dynamic quantization); actions "
                        "differ from the fp32 policy's, by the amount printed (see docs/results.md, 'Inference and serving latency')")
    p.add_argument("--json", action="store_true", help="print the check's result as JSON")


def run(args) -> int:
    from pathlib import Path

    from baku.export.onnx_export import MODEL_NAME, ExportError, export_onnx
    from baku.export.runtime import RuntimeUnavailable, check_runtime
    from baku.policy import Policy

    if args.batch < 0:
        raise UserError(f"--batch {args.batch}: give N >= 1, or 0 for a dynamic batch")
    try:
        check_runtime("onnx")
    except RuntimeUnavailable as e:
        raise UserError(str(e).replace("--runtime onnx", "baku export --format onnx")) from None
    policy = Policy.from_checkpoint(args.checkpoint, runtime="torch")
    final = Path(args.out)
    if final.exists() and any(final.iterdir()):
        raise UserError(f"{final} exists and is not empty")
    staging = None
    if args.quantize:  # the fp32 export is made and checked first, next to the final folder
        import tempfile

        final.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{final.name}-fp32-", dir=final.parent))
    try:
        try:
            out = export_onnx(policy.model, policy.meta, staging / "fp32" if staging else final,
                              batch=args.batch or None, deterministic=args.deterministic, opset=args.opset)
        except ExportError as e:
            raise UserError(str(e)) from None
        diff, n = _check(out)
        if not diff <= 1e-3:
            raise UserError(f"the export's actions differ from PyTorch's by {diff:.3g} (> 1e-3): do not use it")
        result = {"out": str(final), "max_abs_diff": diff}
        if not args.json:
            print(f"check: onnxruntime actions vs PyTorch on {n} random observations: max abs diff {diff:.2e}")
        if args.quantize:
            from baku.export.quantize import quantize_export

            try:
                out = quantize_export(out, final, args.quantize, log=(lambda *a: None) if args.json else print)
            except ExportError as e:
                raise UserError(str(e)) from None
            qdiff, _ = _check(out)
            result.update(fp32_max_abs_diff=diff, max_abs_diff=qdiff, quantized=args.quantize)
            if not args.json:
                print(f"check: int8 actions vs PyTorch on the same observations: max abs diff {qdiff:.2e} "
                      f"(opt-in: the fp32 export's was {diff:.2e})")
    finally:
        if staging is not None:
            import shutil

            shutil.rmtree(staging, ignore_errors=True)
    result["bytes"] = (final / MODEL_NAME).stat().st_size
    if args.json:
        print(json.dumps(result))
    return 0


def _check(folder) -> tuple[float, int]:
    """(max abs difference of ONNX Runtime's actions from the PyTorch graph's on example.npz, rows)."""
    from pathlib import Path

    import numpy as np

    from baku.export.runtime import OnnxBackend

    ex = dict(np.load(Path(folder) / "example.npz"))
    ref = ex.pop("actions")
    return float(np.abs(OnnxBackend(folder).predict(ex) - ref).max()), len(ref)
