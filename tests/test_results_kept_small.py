"""benchmarks/results keeps summaries, reports and plots; raw per-step logs are stored compressed and still
read as logs."""

from __future__ import annotations

import gzip
import json
import subprocess
from pathlib import Path

from baku.train.logger import read_log

ROOT = Path(__file__).resolve().parents[1]


def _tracked(pattern: str) -> list[str]:
    out = subprocess.run(["git", "ls-files", "--", pattern], cwd=ROOT, capture_output=True, text=True)
    return out.stdout.split() if out.returncode == 0 else []


def test_no_raw_per_step_log_or_checkpoint_is_kept():
    raw = [p for p in _tracked("benchmarks/results/") if p.endswith(".jsonl") or p.endswith(".safetensors")]
    assert not raw, f"store these compressed (gzip -9 -n FILE) or not at all: {raw}"


def test_a_compressed_log_reads_as_the_plain_one(tmp_path):
    rows = [{"step": s, "loss": 1.0 / (s + 1), "train_s": 2.5 * s} for s in range(5)]
    plain = tmp_path / "train_log.jsonl"
    plain.write_text("".join(json.dumps(r) + "\n" for r in rows) + "\n")
    packed = tmp_path / "train_log.jsonl.gz"
    packed.write_bytes(gzip.compress(plain.read_bytes()))
    assert read_log(packed) == read_log(plain) == rows


def test_the_kept_logs_are_training_logs():
    logs = _tracked("benchmarks/results/*train_log.jsonl.gz")
    for path in logs:
        rows = read_log(ROOT / path)
        steps = [r["step"] for r in rows if "step" in r]
        assert steps and steps == sorted(steps), f"{path}: not a training log in step order"
