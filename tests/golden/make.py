"""Regenerate the golden outputs that ``tests/test_golden.py`` compares against:

    OMP_NUM_THREADS=1 python tests/golden/make.py

Run it only when an output is meant to change (say why in the commit): the test exists to show that a
restructuring of the code left every output bit-for-bit as it was. Writes ``outputs.safetensors`` (tensors)
and ``golden.json`` (JSON values and sha256 of weights) beside this file.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from safetensors.torch import save_file  # noqa: E402

from cases import compute_all  # noqa: E402

TENSORS, VALUES = HERE / "outputs.safetensors", HERE / "golden.json"


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        tensors, values = compute_all(Path(tmp))
    save_file({k: v.detach().clone().contiguous() for k, v in tensors.items()}, str(TENSORS))
    VALUES.write_text(json.dumps(values, indent=1, sort_keys=True) + "\n")
    print(f"wrote {len(tensors)} tensors to {TENSORS} and {len(values)} groups to {VALUES}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
