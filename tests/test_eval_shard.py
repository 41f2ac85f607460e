"""Sharded evaluation: the split, the merge's checks, and merged numbers identical to an unsharded run.

The identity test runs a tiny state policy in real Meta-World (no rendering: ~ms per step) on
2 tasks x 3 episodes, unsharded and in N = 2 and N = 3 shards with another env count, and
compares every episode's row and every summary number, and the exact float actions each
episode sent to its env (a one-ulp difference in one action would show there, long before it
changed a success flag).
"""

from __future__ import annotations

import json

import pytest

from baku.eval.shard import MergeError, all_pairs, parse_shard, shard_pairs
from baku.suites.base import SuiteError

TASKS = ["drawer-close-v3", "reach-v3"]


def test_parse_shard_is_zero_based_and_names_the_slurm_array():
    assert parse_shard("0/4") == (0, 4) and parse_shard(" 3 / 4 ") == (3, 4) and parse_shard(None) is None
    for bad in ("4/4", "1/0", "-1/3", "a/b", "2"):
        with pytest.raises(SuiteError, match="0-based|K/N"):
            parse_shard(bad)
    with pytest.raises(SuiteError, match="--array=0-3"):
        parse_shard("4/4")


def test_shards_partition_the_pairs_round_robin():
    pairs = all_pairs(TASKS, 5)
    assert pairs[:2] == [("drawer-close-v3", 0), ("drawer-close-v3", 1)] and len(pairs) == 10
    for n in (1, 2, 3, 7, 10, 11):
        parts = [shard_pairs(TASKS, 5, (k, n)) for k in range(n)]
        flat = [p for part in parts for p in part]
        assert sorted(flat) == sorted(pairs) and len(flat) == len(set(flat))  # each pair exactly once
        assert max(map(len, parts)) - min(map(len, parts)) <= 1  # balanced
    assert shard_pairs(TASKS, 5, (1, 3)) == [pairs[1], pairs[4], pairs[7]]
    assert shard_pairs(TASKS, 5, None) == pairs


@pytest.fixture(scope="module")
def mw_state_checkpoint(tmp_path_factory):
    """A tiny state policy trained for a few steps on 2 real demos each of two Meta-World tasks."""
    pytest.importorskip("metaworld")
    from baku.config import apply_overrides, preset
    from baku.suites.collect import CollectConfig, collect
    from baku.train.checkpoint import resolve
    from baku.train.loop import train

    root = tmp_path_factory.mktemp("mwshard")
    data = root / "demos"
    collect(CollectConfig(tasks=TASKS, demos=2, images=False, out=str(data), tail=2), progress=False)
    cfg = apply_overrides(preset("tiny"), [
        "suite=metaworld", f"data.path={data}", "data.obs=state", "train.steps=10", "train.batch_size=8",
        f"train.out_dir={root}", "train.run_name=run", "train.progress=false", "train.log_every=5",
        "data.val_fraction=0"])
    return resolve(train(cfg))


def _log_actions(mp: pytest.MonkeyPatch) -> dict[tuple, list[bytes]]:
    """{(task, seed): [action bytes per step]}: what every episode sent to its env (in-process workers)."""
    from baku.eval import workers

    log: dict[tuple, list[bytes]] = {}
    current: dict[int, tuple] = {}
    real = workers.EnvHost.handle

    def handle(self, commands):
        for cmd in commands:
            if cmd[0] == "reset":
                current[cmd[1]] = (cmd[2], cmd[3])
                log[current[cmd[1]]] = []
            else:
                log[current[cmd[1]]].append(bytes(memoryview(cmd[2].astype("float32").copy())))
        return real(self, commands)

    mp.setattr(workers.EnvHost, "handle", handle)
    return log


KW = dict(tasks=TASKS, episodes=3, workers=0, videos=0, horizon=15, progress=False, seed_offset=3)


@pytest.fixture(scope="module")
def unsharded(mw_state_checkpoint, tmp_path_factory):
    """(results, action log) of the unsharded exact run with 4 envs."""
    from baku.eval.runner import evaluate_checkpoint

    with pytest.MonkeyPatch.context() as mp:
        log = _log_actions(mp)
        res = evaluate_checkpoint(mw_state_checkpoint, out=tmp_path_factory.mktemp("whole"), envs=4, exact=True, **KW)
    return res, dict(log)


def _numbers(res: dict) -> dict:
    """Everything a report states, less timing and where files are."""
    tasks = {t: {k: v for k, v in r.items()} for t, r in res["tasks"].items()}
    return {"tasks": tasks, "mean": res["mean"], "by_rule": res["by_rule"], "settings": res["settings"],
            "episodes_per_task": res["episodes_per_task"], "seeds": res["seeds"],
            "weights_sha256": res["weights_sha256"]}


@pytest.mark.parametrize("n", [2, 3])
def test_merged_shards_equal_an_unsharded_run(mw_state_checkpoint, unsharded, tmp_path, monkeypatch, n):
    from baku.eval.runner import evaluate_checkpoint
    from baku.eval.shard import merge_parts

    whole, whole_actions = unsharded
    action_log = _log_actions(monkeypatch)
    parts = tmp_path / "parts"
    covered = []
    for k in range(n):  # 2 envs per shard: other batch neighbours, other env reuse than the whole run
        part = evaluate_checkpoint(mw_state_checkpoint, out=parts, envs=2, shard=f"{k}/{n}", **KW)
        assert part["shard"]["index"] == k and part["settings"]["inference"] == "exact"
        covered += [tuple(p) for p in part["shard"]["pairs"]]
        assert (parts / f"shard-{k}-of-{n}.json").exists()
    assert sorted(covered) == sorted(all_pairs(TASKS, 3))
    merged = merge_parts([str(parts)], tmp_path / "merged")
    assert _numbers(merged) == _numbers(whole)
    assert merged["timing"]["shards"] == n and merged["timing"]["env_steps"] == whole["timing"]["env_steps"]
    assert action_log == whole_actions and len(whole_actions) == 6  # every episode's actions, bit for bit
    lengths = [r["length"] for t in TASKS for r in whole["tasks"][t]["episodes_detail"]]
    assert all(1 <= x <= 15 for x in lengths)
    for f in ("results.json", "results.md", "success.png"):
        assert (tmp_path / "merged" / f).stat().st_size > 0
    saved = json.loads((tmp_path / "merged" / "results.json").read_text())
    assert _numbers(saved) == json.loads(json.dumps(_numbers(whole)))
    assert f"Merged from {n} shards" in (tmp_path / "merged" / "results.md").read_text()


def _fake_part(tmp_path, k, n, sha="a" * 64, episodes=2, horizon=5, pairs=None):
    """A part file as a shard writes it, with rows for the pairs it covers."""
    settings = {"suite": "metaworld", "tasks": TASKS, "episodes": episodes, "seed_offset": 0,
                "horizons": {t: horizon for t in TASKS}, "success": "any", "ensemble": "exp", "render": "fast",
                "image_size": 32, "camera": None, "goal": None, "inference": "exact",
                "instructions": {t: t for t in TASKS}}
    pairs = shard_pairs(TASKS, episodes, (k, n)) if pairs is None else pairs
    tasks: dict = {}
    for t, e in pairs:
        tasks.setdefault(t, {"episodes_detail": []})["episodes_detail"].append(
            {"episode": e, "seed": 10 ** 9 + e, "success": e % 2 == 0, "success_any": e % 2 == 0,
             "success_last": None, "first_success": 1, "length": 1 + e})
    part = {"checkpoint": "ck", "step": 1, "suite": "metaworld", "weights_sha256": sha, "ensemble": "exp",
            "settings": settings, "tasks": tasks, "shard": {"index": k, "count": n, "pairs": pairs},
            "timing": {"wall_s": 1.0, "env_steps": 3, "workers": 1, "envs": 1, "startup_s": 0.5}}
    path = tmp_path / f"shard-{k}-of-{n}.json"
    path.write_text(json.dumps(part))
    return path


def test_merge_names_missing_and_duplicate_pairs_and_the_parts(tmp_path):
    from baku.eval.shard import merge_parts

    p0 = _fake_part(tmp_path, 0, 3)
    _fake_part(tmp_path, 2, 3)
    with pytest.raises(MergeError, match=r"1 of 4 .*pairs are in no part: drawer-close-v3#1; "
                                         r"missing shards \(of 3\): 1/3; parts given: .*shard-0-of-3.json"):
        merge_parts([str(tmp_path)], tmp_path / "out")
    dup = tmp_path / "dup"
    dup.mkdir()
    _fake_part(dup, 0, 2)
    _fake_part(dup, 1, 2)
    (dup / "extra.json").write_text(p0.read_text())  # shard 0/3 overlaps 0/2 on drawer-close#0
    with pytest.raises(MergeError, match=r"in several parts: drawer-close-v3#0.*shard-0-of-2.json.*extra.json"):
        merge_parts([str(dup), str(dup / "extra.json")], tmp_path / "out")
    res = merge_parts([str(dup / "shard-*-of-2.json")], tmp_path / "out")  # a glob works too
    assert res["mean"]["episodes"] == 4 and res["mean"]["successes"] == 2
    assert res["tasks"]["reach-v3"]["mean_length"] == 1.5 and (tmp_path / "out" / "results.md").exists()


def test_merge_refuses_other_checkpoints_and_settings(tmp_path):
    from baku.eval.shard import merge_parts

    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    _fake_part(a, 0, 2)
    _fake_part(b, 1, 2, sha="b" * 64)
    with pytest.raises(MergeError, match="different checkpoints.*shard-0-of-2.json.*shard-1-of-2.json"):
        merge_parts([str(a), str(b)], tmp_path / "out")
    _fake_part(b, 1, 2, horizon=7)
    with pytest.raises(MergeError, match="different evaluation settings.*horizons"):
        merge_parts([str(a), str(b)], tmp_path / "out")
    (b / "shard-1-of-2.json").write_text(json.dumps({"mean": {}}))
    with pytest.raises(MergeError, match="no 'shard' field"):
        merge_parts([str(a), str(b)], tmp_path / "out")


def test_eval_cli_shard_then_merge(mw_state_checkpoint, tmp_path, capsys):
    from baku.cli import main

    out = tmp_path / "rep"
    common = ["--tasks", ",".join(TASKS), "--episodes", "2", "--horizon", "4", "--workers", "0", "--no-progress",
              "--out", str(out)]
    for k in range(2):
        assert main(["eval", str(mw_state_checkpoint), "--shard", f"{k}/2", *common]) == 0
    assert "baku eval merge" in capsys.readouterr().out
    assert main(["eval", "merge", str(out)]) == 0  # the report goes into the parts' folder
    assert "drawer-close-v3" in capsys.readouterr().out
    saved = json.loads((out / "results.json").read_text())
    assert saved["mean"]["episodes"] == 4 and saved["timing"]["shards"] == 2
    assert main(["eval", "merge", str(out / "shard-0-of-2.json"), "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err
    assert "baku eval merge: error" in err and "missing shards (of 2): 1/2" in err and "Traceback" not in err
    assert main(["eval", str(mw_state_checkpoint), "--shard", "2/2", *common]) == 2
    assert "--array=0-1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "merge", "--help"])
    assert "weights hash" in capsys.readouterr().out
