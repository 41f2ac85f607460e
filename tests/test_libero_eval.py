"""`baku eval` of a tiny LIBERO policy in the real simulator: 1 task x 2 episodes writes the report.

The policy is trained for a few steps on a small dataset laid out as `baku import libero` writes it
(two cameras, 9-d proprio, 7-d actions, the task's instruction and tasks_info), at 32 px so each
env step costs ~0.1 s. Episodes run 3 steps after the 10 no-op warm-up.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason='LIBERO simulator not installed (pip install -e ".[libero]")')

from baku.suites import SuiteError, get_suite  # noqa: E402
from baku.suites.base import EVAL_SEEDS  # noqa: E402

SIZE = 32


def _libero_like_dataset(path, tasks: list[str], size: int = SIZE) -> None:
    from baku.data.store import DatasetWriter, Episode

    suite = get_suite("libero")
    info = {t: {"name": t, "instruction": suite.task(t).instruction} for t in tasks}
    rng = np.random.default_rng(0)
    with DatasetWriter(path, meta={"suite": "libero", "source": "libero", "fps": 20, "image_size": size,
                                   "tasks_info": info}) as w:
        for t in tasks:
            for _ in range(3):
                T = 12
                w.add(Episode(actions=rng.uniform(-1, 1, (T, 7)).astype(np.float32), instruction=info[t]["instruction"],
                              images={c: rng.integers(0, 255, (T, size, size, 3), dtype=np.uint8)
                                      for c in ("agentview", "eye_in_hand")},
                              proprio=rng.normal(size=(T, 9)).astype(np.float32), task=t))


def _train(root, data, image_size: int = SIZE):
    from baku.config import apply_overrides, preset
    from baku.train.checkpoint import resolve
    from baku.train.loop import train

    cfg = apply_overrides(preset("tiny"), [
        "suite=libero", f"data.path={data}", f"model.image_size={image_size}", "train.steps=4",
        "train.batch_size=4", f"train.out_dir={root}", "train.run_name=run", "train.progress=false",
        "data.val_fraction=0"])
    return resolve(train(cfg))


@pytest.fixture(scope="module")
def libero_checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("liberoeval")
    tasks = [get_suite("libero").task_sets()["libero_10"][0], "KITCHEN_SCENE1_open_the_top_drawer_of_the_cabinet",
             "KITCHEN_SCENE2_open_the_top_drawer_of_the_cabinet"]  # the last two share one instruction
    _libero_like_dataset(root / "data", tasks)
    return _train(root, root / "data"), tasks


def test_eval_one_task_two_episodes_writes_the_report(libero_checkpoint, tmp_path):
    from baku.eval.runner import evaluate_checkpoint

    ckpt, tasks = libero_checkpoint
    out = tmp_path / "report"
    res = evaluate_checkpoint(ckpt, tasks=tasks[0], episodes=2, out=out, workers=1, videos=1, horizon=3,
                              progress=False)
    assert res["suite"] == "libero" and list(res["tasks"]) == [tasks[0]]
    rows = res["tasks"][tasks[0]]["episodes_detail"]
    assert [r["seed"] for r in rows] == [EVAL_SEEDS[0], EVAL_SEEDS[1]]  # init states 0 and 1
    assert all(r["length"] == 3 for r in rows) and res["mean"]["episodes"] == 2
    for f in ("results.json", "results.md", "success.png"):
        assert (out / f).stat().st_size > 0
    assert len(list((out / "videos").glob("*.mp4"))) == 1
    saved = json.loads((out / "results.json").read_text())
    assert saved["tasks"][tasks[0]]["instruction"] == get_suite("libero").task(tasks[0]).instruction


def test_tasks_sharing_an_instruction_are_both_evaluated(libero_checkpoint):
    """Both 'open the top drawer of the cabinet' tasks come from tasks_info, not from the instruction."""
    from baku.eval.runner import EvalConfig, plan
    from baku.policy import Policy

    ckpt, tasks = libero_checkpoint
    p = plan(Policy.from_checkpoint(ckpt), EvalConfig())
    assert sorted(p.tasks) == sorted(tasks)
    assert p.horizons[tasks[0]] == 520 and p.horizons[tasks[1]] == 400


def test_default_episodes_is_the_standard_protocol(libero_checkpoint):
    assert get_suite("libero").default_episodes == 50


def test_checkpoint_with_foreign_cameras_is_refused(tmp_path):
    from baku.data.store import DatasetWriter, Episode
    from baku.eval.runner import evaluate_checkpoint

    task = get_suite("libero").task_sets()["libero_10"][0]
    instruction = get_suite("libero").task(task).instruction
    rng = np.random.default_rng(0)
    with DatasetWriter(tmp_path / "data", meta={"suite": "libero", "image_size": SIZE, "tasks_info": {
            task: {"name": task, "instruction": instruction}}}) as w:
        for _ in range(2):
            w.add(Episode(actions=rng.uniform(-1, 1, (8, 7)).astype(np.float32), instruction=instruction,
                          images={"frontview": rng.integers(0, 255, (8, SIZE, SIZE, 3), dtype=np.uint8)},
                          proprio=rng.normal(size=(8, 9)).astype(np.float32), task=task))
    ckpt = _train(tmp_path, tmp_path / "data")
    with pytest.raises(SuiteError, match="frontview"):
        evaluate_checkpoint(ckpt, episodes=1, workers=0, horizon=2, progress=False)
