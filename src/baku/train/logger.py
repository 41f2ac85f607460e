"""Training logs: a JSONL file (one object per log step) and TensorBoard, written by rank 0 only."""

from __future__ import annotations

import gzip
import json
from pathlib import Path


class RunLogger:
    def __init__(self, run_dir: Path, enabled: bool = True):
        self.enabled = enabled
        self.tb = None
        if not enabled:
            return
        self.file = open(Path(run_dir) / "log.jsonl", "a")
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(Path(run_dir) / "tb"))
        except ImportError:  # tensorboard is a dependency, but logging must never stop training
            self.tb = None

    def last(self, key: str, default: float = 0.0) -> float:
        """The latest logged value of ``key`` (a resumed run continues its training clock from it)."""
        return last_logged(self.file.name, key, default) if self.enabled else default

    def log(self, step: int, values: dict) -> None:
        if not self.enabled:
            return
        row = {"step": step, **{k: (round(v, 6) if isinstance(v, float) else v) for k, v in values.items()}}
        self.file.write(json.dumps(row) + "\n")
        self.file.flush()
        if self.tb is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)):
                    self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        if self.enabled:
            self.file.close()
            if self.tb is not None:
                self.tb.close()


def read_log(log_jsonl) -> list[dict]:
    """Every row of a run's ``log.jsonl``, in order (blank lines skipped); a ``.gz`` file is read the same,
    as the kept benchmark runs store their per-step logs compressed."""
    path = Path(log_jsonl)
    text = gzip.decompress(path.read_bytes()).decode() if path.suffix == ".gz" else path.read_text()
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def last_logged(log_jsonl, key: str, default: float = 0.0) -> float:
    """The latest value of ``key`` in a run's ``log.jsonl`` (``default`` if never logged or no file)."""
    path = Path(log_jsonl)
    value = default
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            value = json.loads(line).get(key, value)
        except ValueError:  # a line cut by a crash
            continue
    return value
