"""DMC expert files: the actors baku ships, the folders ``baku experts dmc`` writes, and the checks that
make either safe to load.

Two sources, one loader (:func:`load_expert`):

- ``shipped`` (the default of ``baku collect dmc --experts``): the final actors kept in the package,
  ``baku/experts/dmc/<task>.safetensors`` with ``manifest.json`` (per task: true widths, hidden width,
  evaluation return, the command and budget that trained it, sha256 of the file). A fresh clone collects
  demonstrations without training an expert.
- a folder of ``baku experts dmc --out DIR``: ``DIR/<task>/expert.safetensors`` with ``expert.json``
  (which records the file's sha256 since that field exists; older folders without it are loaded unchecked).

Refused, naming the file: a checksum that does not match, a record for another task, or widths that differ
from the suite's task (``baku.suites.dmc_tasks.TASKS``): a mismatched actor would act, silently wrong.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

from baku.suites.base import SuiteError

SHIPPED = "shipped"
SHIPPED_DIR = Path(__file__).with_name("dmc")
MANIFEST = "manifest.json"


class ExpertFileError(SuiteError):
    """An expert file that is missing, damaged or made for something else."""


def sha256(path: str | os.PathLike) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _shipped_manifest() -> dict:
    path = SHIPPED_DIR / MANIFEST
    return json.loads(path.read_text()) if path.is_file() else {}


def shipped_tasks() -> list[str]:
    """Tasks whose expert is in the package."""
    return sorted(_shipped_manifest())


def locate(source: str | os.PathLike, task: str) -> tuple[Path, dict]:
    """(weights file, its record) of ``task``'s expert in ``source`` (``"shipped"`` or a folder)."""
    if str(source) == SHIPPED:
        meta = _shipped_manifest().get(task)
        if meta is None:
            raise ExpertFileError(f"baku ships no expert for {task} (shipped: {', '.join(shipped_tasks()) or 'none'})")
        return SHIPPED_DIR / meta["file"], meta
    meta_path = Path(source) / task / "expert.json"
    if not meta_path.is_file():
        raise ExpertFileError(f"no expert for {task} in {source} (no {meta_path}); train it with "
                              f"`baku experts dmc --tasks {task} --out {source}`")
    return Path(source) / task / "expert.safetensors", json.loads(meta_path.read_text())


def verify(path: Path, meta: dict, task: str) -> None:
    """Raise :class:`ExpertFileError` naming ``path`` unless it is ``task``'s actor at the suite's widths."""
    from baku.suites.dmc_tasks import TASKS

    if meta.get("task") != task:
        raise ExpertFileError(f"{path}: its record is for task {meta.get('task')!r}, not {task!r}")
    want = TASKS[task][2:4]
    have = (meta.get("state_dim"), meta.get("action_dim"))
    if have != want:
        raise ExpertFileError(f"{path}: state/action widths {have} differ from the suite's {want} for {task}")
    if not path.is_file():
        raise ExpertFileError(f"{path}: the expert's weights file is missing")
    digest = sha256(path) if meta.get("sha256") else None
    if digest is not None and digest != meta["sha256"]:
        raise ExpertFileError(f"{path}: checksum does not match its record (sha256 {digest[:12]}…, "
                              f"recorded {meta['sha256'][:12]}…): the file was changed or damaged; refusing it")


def load_expert(source: str | os.PathLike, task: str):
    """``task``'s actor as a callable float32[S_true] -> float32[A_true] (deterministic, its mean action);
    ``fn.meta`` is its record. ``source``: ``"shipped"`` or a ``baku experts dmc --out`` folder."""
    from safetensors.torch import load_file

    from baku.experts.agent import AgentConfig, DDPGAgent

    path, meta = locate(source, task)
    verify(path, meta, task)
    agent = DDPGAgent(meta["state_dim"], meta["action_dim"], AgentConfig(hidden=meta["hidden"]))
    try:
        agent.load_tensors(load_file(str(path)), weights_only=True)
    except Exception as e:  # noqa: BLE001 - a truncated file or other shapes: name the file
        raise ExpertFileError(f"{path}: not a {meta['hidden']}-wide actor for {task} ({e})") from None
    agent.actor.eval()
    fn = lambda s: agent.act(s)  # noqa: E731
    fn.meta = meta
    return fn


def check_experts(source: str | os.PathLike, tasks: list[str]) -> dict[str, dict]:
    """Every task's expert record ({task: record}) once each has been verified, else one error listing each
    task whose expert does not load, and how to get it."""
    bad, records = {}, {}
    for t in tasks:
        try:
            path, records[t] = locate(source, t)
            verify(path, records[t], t)
        except ExpertFileError as e:
            bad[t] = str(e)
    if bad:
        names = ",".join(bad)
        out = "DIR" if str(source) == SHIPPED else str(source)
        raise ExpertFileError(
            f"no usable expert for {len(bad)} of {len(tasks)} tasks: " + "; ".join(bad.values())
            + f". Train them with `baku experts dmc --tasks {names} --out {out}` and collect with `--experts {out}`")
    return records


def ship(folder: str | os.PathLike, tasks: list[str], command: str, dest: Path = SHIPPED_DIR,
         demos_return: dict[str, float] | None = None) -> dict:
    """Copy each task's trained actor from a ``baku experts dmc`` folder into ``dest`` with its record and
    checksum (what ``--experts shipped`` loads); returns the manifest."""
    dest.mkdir(parents=True, exist_ok=True)
    manifest_path = dest / MANIFEST
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {}
    for t in tasks:
        path, meta = locate(folder, t)
        verify(path, meta, t)
        shutil.copyfile(path, dest / f"{t}.safetensors")
        manifest[t] = {
            "task": t, "file": f"{t}.safetensors", "sha256": sha256(dest / f"{t}.safetensors"),
            "state_dim": meta["state_dim"], "action_dim": meta["action_dim"], "hidden": meta["hidden"],
            "return": meta["return"], "keep": meta.get("keep"), "best_env_steps": meta.get("best_env_steps"),
            "env_steps": meta["env_steps"], "budget": meta["budget"], "train_s": round(meta["train_s"], 1),
            "learner": meta.get("learner"), "command": command,
            "evaluation": "mean return of 5 deterministic episodes, seeds 6e8 + k, at the kept snapshot",
        }
        if demos_return and t in demos_return:
            manifest[t]["demos_return"] = demos_return[t]
    tmp = manifest_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(dict(sorted(manifest.items())), indent=1) + "\n")
    os.replace(tmp, manifest_path)
    return manifest
