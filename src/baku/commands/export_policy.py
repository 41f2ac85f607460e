"""``baku export CHECKPOINT --format onnx --out DIR``: a checkpoint's policy network as one ONNX graph.

    baku export runs/mw/checkpoints/latest --format onnx --out exports/mw           # dynamic batch
    baku export RUN --format onnx --out exports/xarm --batch 1                      # batch fixed at 1
    baku export RUN --format onnx --out exports/bet --deterministic                 # sampling heads -> argmax

The folder holds ``model.onnx`` and ``baku_export.json`` (cameras, sizes, chunk, action meaning, stats,
config and its hash, instruction list, opset, torch version; see ``baku.export.onnx_export``). The export
is checked before the command returns: ONNX Runtime loads it and its actions on random inputs match the
PyTorch network's (max abs difference printed). Run it with ``--runtime onnx`` (``baku eval/serve/act``),
``Policy.from_export(DIR)`` or the torch-free ``baku_client.runner.LocalPolicy(DIR)``.
"""

from __future__ import annotations

import json

from baku.cli import UserError


def add_arguments(p) -> None:
    p.add_argument("checkpoint", help="run folder, checkpoint folder or model.safetensors")
    p.add_argument("--format", choices=["onnx"], default="onnx", help="export format (onnx)")
    p.add_argument("--out", required=True, help="folder to create (must not exist or be empty)")
    p.add_argument("--batch", type=int, default=0, help="fix the batch size at N (default 0: dynamic batch)")
    p.add_argument("--deterministic", action="store_true",
                   help="heads that sample (bet/vqbet 'sample', gmm 'sample') export their argmax / mode instead")
    p.add_argument("--opset", type=int, default=18, help="ONNX opset (default 18)")
    p.add_argument("--json", action="store_true", help="print the check's result as JSON")


def run(args) -> int:
    from pathlib import Path

    import numpy as np

    from baku.export.onnx_export import MODEL_NAME, ExportError, export_onnx
    from baku.export.runtime import RuntimeUnavailable, check_runtime
    from baku.policy import Policy

    if args.batch < 0:
        raise UserError(f"--batch {args.batch}: give N >= 1, or 0 for a dynamic batch")
    try:
        check_runtime("onnx")
    except RuntimeUnavailable as e:
        raise UserError(str(e).replace("--runtime onnx", "baku export --format onnx")) from None
    policy = Policy.from_checkpoint(args.checkpoint)
    try:
        out = export_onnx(policy.model, policy.meta, args.out, batch=args.batch or None,
                          deterministic=args.deterministic, opset=args.opset)
    except ExportError as e:
        raise UserError(str(e)) from None
    from baku.export.runtime import OnnxBackend

    ex = dict(np.load(Path(out) / "example.npz"))
    ref = ex.pop("actions")
    got = OnnxBackend(out).predict(ex)
    diff = float(np.abs(got - ref).max())
    size = (Path(out) / MODEL_NAME).stat().st_size
    if args.json:
        print(json.dumps({"out": str(out), "bytes": size, "max_abs_diff": diff}))
    else:
        print(f"check: onnxruntime actions vs PyTorch on {len(ref)} random observations: max abs diff {diff:.2e}")
    if not diff <= 1e-3:
        raise UserError(f"the export's actions differ from PyTorch's by {diff:.3g} (> 1e-3): do not use it")
    return 0
