"""Sharded evaluation: which (task, episode) pairs a shard runs, and merging the parts into one report.

A full evaluation is the ordered list of pairs ``(task, k)``: tasks in the evaluation's task
order, ``k = 0 .. episodes - 1`` within each (task-major). Shard ``K`` of ``N`` (0-based,
``0 <= K < N``: SLURM's ``--array=0-(N-1)``, Kubernetes' indexed-job ``JOB_COMPLETION_INDEX``)
runs pair ``i`` iff ``i mod N == K``. The split is a function of the settings alone, the same
on every machine, and round-robin spreads each task's episodes (and so its cost: failures run
to the horizon) over every shard instead of giving one shard the slow tasks.

Episode ``k`` of a task starts from evaluation seed ``eval_seed(seed_offset + k)`` whichever
shard runs it, and sharded runs use per-env inference (``EvalConfig.exact``), so an episode's
outcome does not depend on which other episodes shared its process: the merged numbers equal
those of an unsharded ``--exact`` run on the same hardware and software (not bit-for-bit across
different CPUs / GPUs / library builds, whose float rounding differs).

A shard writes ``OUT/shard-K-of-N.json`` (and its videos into ``OUT/videos/``), so every shard
may share one ``--out`` folder; ``merge`` checks the parts (same weights hash, same settings,
every pair exactly once) and writes the ordinary report (``baku.eval.report``).
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import re
import shutil
from pathlib import Path
from typing import Any

from baku.errors import BakuError
from baku.suites.base import SuiteError

PART_GLOB = "shard-*-of-*.json"


class MergeError(BakuError, ValueError):
    """Parts that cannot be merged; the message names the part files and what differs."""


def parse_shard(spec: str | tuple[int, int] | None) -> tuple[int, int] | None:
    """``"K/N"`` (0-based K) -> (K, N); None stays None. SuiteError on anything else."""
    if spec is None or spec == "":
        return None
    if isinstance(spec, (tuple, list)):
        k, n = (int(x) for x in spec)
    else:
        m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(spec))
        if not m:
            raise SuiteError(f"--shard {spec!r}: expected K/N with 0 <= K < N, e.g. 0/4 (shards are 0-based)")
        k, n = int(m.group(1)), int(m.group(2))
    if n < 1 or not 0 <= k < n:
        raise SuiteError(f"--shard {k}/{n}: K must be in [0, {max(n, 1) - 1}] (shards are 0-based: with SLURM use "
                         f"--array=0-{max(n, 1) - 1} and --shard $SLURM_ARRAY_TASK_ID/{max(n, 1)})")
    return k, n


def all_pairs(tasks: list[str], episodes: int) -> list[tuple[str, int]]:
    """Every (task, episode) pair of an evaluation, in its fixed order (task-major)."""
    return [(t, k) for t in tasks for k in range(episodes)]


def shard_pairs(tasks: list[str], episodes: int, shard: tuple[int, int] | None) -> list[tuple[str, int]]:
    """The pairs shard (K, N) runs: pair i of ``all_pairs`` iff i mod N == K (all of them for None)."""
    pairs = all_pairs(tasks, episodes)
    if shard is None:
        return pairs
    k, n = shard
    return pairs[k::n]


def part_name(shard: tuple[int, int]) -> str:
    return f"shard-{shard[0]}-of-{shard[1]}.json"


def weights_hash(checkpoint: str | os.PathLike | None) -> str | None:
    """sha256 of a checkpoint's ``model.safetensors`` (weights and metadata); None if there is none."""
    from baku.train.checkpoint import MODEL_FILE

    if not checkpoint:
        return None
    p = Path(checkpoint)
    p = p if p.is_file() else p / MODEL_FILE
    if not p.is_file():
        return None
    h = hashlib.sha256()
    with open(p, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_part(results: dict, out: str | os.PathLike) -> str:
    """Write one shard's results JSON into ``out`` (atomically); returns its path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    s = results["shard"]
    path = out / part_name((s["index"], s["count"]))
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(results, indent=1, default=str))
    os.replace(tmp, path)
    return str(path)


def find_parts(paths: list[str]) -> list[Path]:
    """Part files from folders (their ``shard-*-of-*.json``), files, or glob patterns; sorted, de-duplicated."""
    found: list[Path] = []
    for spec in paths:
        p = Path(spec)
        if p.is_dir():
            hits = sorted(p.glob(PART_GLOB))
            if not hits:
                raise MergeError(f"{p}: no shard results ({PART_GLOB}) in this folder")
            found += hits
        elif p.is_file():
            found.append(p)
        else:
            hits = sorted(Path(h) for h in glob.glob(spec))
            if not hits:
                raise MergeError(f"{spec}: no such file or folder")
            for h in hits:
                found += sorted(h.glob(PART_GLOB)) if h.is_dir() else [h]
    out, seen = [], set()
    for f in found:
        key = f.resolve()
        if key not in seen:
            seen.add(key)
            out.append(f)
    return sorted(out, key=lambda f: _shard_order(f))


def _shard_order(f: Path) -> tuple:
    m = re.search(r"shard-(\d+)-of-(\d+)", f.name)
    return (int(m.group(2)), int(m.group(1)), str(f)) if m else (0, 0, str(f))


def _load(f: Path) -> dict:
    try:
        part = json.loads(f.read_text())
    except (OSError, ValueError) as e:
        raise MergeError(f"{f}: not a readable results JSON ({e})") from None
    if not isinstance(part, dict) or "shard" not in part or "settings" not in part:
        raise MergeError(f"{f}: not a shard's results (no 'shard' field; write parts with baku eval --shard K/N)")
    return part


def _short(pairs: list[tuple[str, int]], n: int = 12) -> str:
    text = ", ".join(f"{t}#{k}" for t, k in pairs[:n])
    return text + (f" and {len(pairs) - n} more" if len(pairs) > n else "")


def check_parts(parts: dict[Path, dict]) -> None:
    """MergeError unless the parts share weights and settings and cover every pair exactly once."""
    files = list(parts)
    first = files[0]
    ref = parts[first]
    for f in files[1:]:
        p = parts[f]
        if p.get("weights_sha256") != ref.get("weights_sha256"):
            raise MergeError(f"parts come from different checkpoints: {first} ({ref.get('checkpoint')}, weights "
                             f"sha256 {str(ref.get('weights_sha256'))[:12]}) and {f} ({p.get('checkpoint')}, "
                             f"sha256 {str(p.get('weights_sha256'))[:12]})")
        diff = sorted(k for k in set(ref["settings"]) | set(p["settings"])
                      if ref["settings"].get(k) != p["settings"].get(k))
        if diff:
            what = "; ".join(f"{k}: {ref['settings'].get(k)!r} vs {p['settings'].get(k)!r}" for k in diff)
            raise MergeError(f"parts were run with different evaluation settings: {first} and {f} differ in {what}")
    s = ref["settings"]
    owners: dict[tuple[str, int], list[Path]] = {}
    for f, p in parts.items():
        for t, r in p["tasks"].items():
            for row in r["episodes_detail"]:
                owners.setdefault((t, int(row["episode"])), []).append(f)
    expected = all_pairs(s["tasks"], s["episodes"])
    extra = sorted(set(owners) - set(expected))
    if extra:
        raise MergeError(f"parts hold episodes outside the evaluation ({len(expected)} pairs): {_short(extra)} in "
                         f"{', '.join(sorted({str(f) for pr in extra for f in owners[pr]}))}")
    dup = [pr for pr in expected if len(owners.get(pr, [])) > 1]
    if dup:
        where = sorted({", ".join(str(f) for f in owners[pr]) for pr in dup})
        raise MergeError(f"{len(dup)} (task, episode) pairs are in several parts: {_short(dup)}; parts: "
                         f"{' | '.join(where)} (the same shard twice, or shards of different N overlapping?)")
    missing = [pr for pr in expected if pr not in owners]
    if missing:
        counts = {p["shard"]["count"] for p in parts.values()}
        hint = ""
        if len(counts) == 1:
            n = counts.pop()
            have = {p["shard"]["index"] for p in parts.values()}
            hint = f"; missing shards (of {n}): {', '.join(f'{k}/{n}' for k in range(n) if k not in have)}"
        raise MergeError(f"{len(missing)} of {len(expected)} (task, episode) pairs are in no part: "
                         f"{_short(missing)}{hint}; parts given: {', '.join(str(f) for f in files)}")


def merge_parts(paths: list[str], out: str | os.PathLike) -> dict[str, Any]:
    """Check and merge shard parts into the report an unsharded run writes; returns the results."""
    from baku.eval.report import collate, write_report

    files = find_parts(paths)
    if not files:
        raise MergeError("no shard parts given")
    parts = {f: _load(f) for f in files}
    check_parts(parts)
    ref = parts[files[0]]
    s = ref["settings"]
    out = Path(out)
    rows: dict[str, list[dict]] = {t: [] for t in s["tasks"]}
    for f, p in parts.items():
        for t, r in p["tasks"].items():
            for row in r["episodes_detail"]:
                row = dict(row)
                if row.get("video"):
                    row["video"] = _bring_video(f, row["video"], out)
                rows[t].append(row)
    timings = [dict(p["timing"], shard=f"{p['shard']['index']}/{p['shard']['count']}", file=str(f))
               for f, p in parts.items()]
    wall = sum(t["wall_s"] for t in timings)
    steps = sum(t["env_steps"] for t in timings)
    n_eps = sum(len(v) for v in rows.values())
    timing = {"wall_s": wall, "env_steps": steps, "steps_per_s": steps / wall if wall else 0.0,
              "episodes_per_min": 60 * n_eps / wall if wall else 0.0,
              "startup_s": sum(t.get("startup_s", 0.0) for t in timings),
              "workers": max(t["workers"] for t in timings), "envs": max(t["envs"] for t in timings),
              "rendered": ref["timing"].get("rendered", True), "shards": len(parts),
              "longest_shard_s": max(t["wall_s"] for t in timings), "parts": timings}
    head = {k: ref.get(k) for k in ("checkpoint", "step", "suite", "weights_sha256", "ensemble")}
    results = collate(head, s, rows, timing)
    for key in ("goals",):
        if key in ref:
            results[key] = ref[key]
    results["merged_from"] = [str(f) for f in files]
    results["report"] = write_report(results, out)
    return results


def _bring_video(part_file: Path, video: str, out: Path) -> str:
    """The video's path in the merged report: copied into ``out/videos`` unless already there."""
    src = Path(video)
    if not src.is_absolute() or not src.exists():
        alt = part_file.parent / "videos" / src.name  # the part folder moved since it was written
        src = alt if alt.exists() else src
    if not src.exists():
        return video  # referenced as the part recorded it
    dst = out / "videos" / src.name
    if dst.resolve() != src.resolve():
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst)
    return str(dst)
