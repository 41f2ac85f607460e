"""Meta-World start-state protocols: ``benchmark`` starts are Meta-World's own 50 train tasks per env, picked by
the episode's seed; collection records them, evaluation uses the dataset's protocol, reports count shared starts."""

from __future__ import annotations

import json
import pickle
import warnings

import numpy as np
import pytest

pytest.importorskip("metaworld")

from baku.suites import get_suite  # noqa: E402
from baku.suites.base import SuiteError, demo_seed, eval_seed  # noqa: E402
from baku.suites.metaworld import N_VARIATIONS, benchmark_variations, seen_starts, variation_of  # noqa: E402


def _metaworld_own_start(task: str, variation: int) -> np.ndarray:
    """The first observation of Meta-World's MT1 train task ``variation``, through Meta-World's own set_task."""
    import metaworld

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bench = metaworld.MT1(task, seed=0)
        env = bench.train_classes[task]()
        env.set_task(bench.train_tasks[variation])
        obs, _ = env.reset()
    env.close()
    return obs


@pytest.mark.parametrize("task", ["reach-v3", "pick-place-v3"])
def test_benchmark_starts_are_metaworlds_train_tasks(task):
    env = get_suite("metaworld").make_env(task, images=False, starts="benchmark")
    try:
        for seed in (eval_seed(3), demo_seed(11)):
            obs = env.reset(seed)
            assert env.variation == variation_of(task, seed)
            np.testing.assert_allclose(obs["state"], _metaworld_own_start(task, env.variation), atol=1e-5)
    finally:
        env.close()


def test_one_variation_one_start_and_random_starts_differ():
    by_variation: dict[int, list[int]] = {}
    for s in range(200):
        by_variation.setdefault(variation_of("push-v3", eval_seed(s)), []).append(eval_seed(s))
    twins = next(v for v in by_variation.values() if len(v) >= 2)
    other = next(v[0] for k, v in by_variation.items() if k != variation_of("push-v3", twins[0]))
    assert len(by_variation) > 40  # draws cover the 50 variations, not a few of them
    suite = get_suite("metaworld")
    bench, rand = suite.make_env("push-v3", images=False, starts="benchmark"), suite.make_env("push-v3", images=False)
    try:
        a, b, c = (bench.reset(s)["state"] for s in (twins[0], twins[1], other))
        np.testing.assert_array_equal(a, b)
        assert not np.allclose(a[4:7], c[4:7])  # puck position
        goal = benchmark_variations("push-v3")[variation_of("push-v3", twins[0])][3:5]
        np.testing.assert_allclose(a[36:38], goal, atol=1e-6)  # goal x, y (push lifts its z slightly)
        ra, rb = (rand.reset(s)["state"] for s in twins[:2])
        assert not np.allclose(ra[4:7], rb[4:7])
    finally:
        bench.close()
        rand.close()


def test_variations_come_from_metaworld_with_a_fixed_seed():
    import metaworld

    v = benchmark_variations("drawer-open-v3")
    assert v.shape[0] == N_VARIATIONS and len(np.unique(v, axis=0)) == N_VARIATIONS
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        other = metaworld.MT1("drawer-open-v3", seed=1).train_tasks
    assert not np.allclose(v[0], pickle.loads(other[0].data)["rand_vec"])  # the seed matters: it is recorded


def test_bad_protocols_name_the_choices():
    with pytest.raises(SuiteError, match="random, benchmark"):
        get_suite("metaworld").make_env("reach-v3", images=False, starts="fixed")
    with pytest.raises(SuiteError, match="does not apply to dmc"):
        get_suite("dmc").start_kwargs("benchmark")
    assert get_suite("dmc").start_kwargs(None) == {}


@pytest.fixture(scope="module")
def bench_data(tmp_path_factory):
    from baku.suites.collect import CollectConfig, collect

    out = tmp_path_factory.mktemp("mwstarts") / "demos"
    collect(CollectConfig(tasks="drawer-close", demos=3, image_size=32, out=str(out), tail=2, starts="benchmark"),
            progress=False)
    return out


def test_collection_records_protocol_and_variations(bench_data, tmp_path):
    from baku.data.store import EpisodeStore
    from baku.suites.collect import CollectConfig, collect

    ds = EpisodeStore(bench_data)
    assert ds.info["starts"] == "benchmark"
    for e in ds.episodes:
        assert e["meta"]["variation"] == variation_of("drawer-close-v3", e["meta"]["seed"])
    with pytest.raises(SuiteError, match="starts: 'benchmark' there, 'random' now"):
        collect(CollectConfig(tasks="drawer-close", demos=4, image_size=32, out=str(bench_data), tail=2),
                progress=False)
    # A dataset collected before protocols were recorded had random starts: resuming it as benchmark is refused.
    old = tmp_path / "old"
    collect(CollectConfig(tasks="drawer-close", demos=1, image_size=32, out=str(old), tail=2), progress=False)
    meta = json.loads((old / "meta.json").read_text())
    assert meta["info"].pop("starts") == "random"
    (old / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(SuiteError, match="starts: 'random' there, 'benchmark' now"):
        collect(CollectConfig(tasks="drawer-close", demos=2, image_size=32, out=str(old), tail=2,
                              starts="benchmark"), progress=False)


def test_evaluation_runs_under_the_datasets_protocol(bench_data, tmp_path):
    from baku.config import apply_overrides, preset
    from baku.eval.runner import EvalConfig, evaluate_policy
    from baku.policy import Policy
    from baku.train.checkpoint import resolve
    from baku.train.loop import train

    cfg = apply_overrides(preset("tiny"), [
        "suite=metaworld", f"data.path={bench_data}", "model.image_size=32", "data.use_proprio=false",
        "train.steps=2", "train.batch_size=4", f"train.out_dir={tmp_path}", "train.run_name=run",
        "train.progress=false", "data.val_fraction=0"])
    policy = Policy.from_checkpoint(resolve(train(cfg)))
    res = evaluate_policy(policy, EvalConfig(episodes=3, horizon=2, workers=0, videos=0, progress=False))
    assert res["settings"]["starts"] == "benchmark"
    rows = res["tasks"]["drawer-close-v3"]["episodes_detail"]
    from baku.data.store import EpisodeStore

    demo_vars = {e["meta"]["variation"] for e in EpisodeStore(bench_data).episodes}
    seen = seen_starts(EpisodeStore(bench_data).episodes, res)
    assert seen["episodes"] == 3
    assert seen["seen"] == sum(variation_of("drawer-close-v3", r["seed"]) in demo_vars for r in rows)
    override = evaluate_policy(policy, EvalConfig(episodes=1, horizon=2, workers=0, videos=0, progress=False,
                                                  starts="random"))
    assert override["settings"]["starts"] == "random" and seen_starts([], override) is None
    with pytest.raises(SuiteError, match="random, benchmark"):
        evaluate_policy(policy, EvalConfig(episodes=1, horizon=2, workers=0, videos=0, progress=False,
                                           starts="fixed"))


def test_env_host_applies_the_protocol():
    from baku.eval.workers import EnvHost

    host = EnvHost("metaworld", 32, "fast", None, False, 0, "benchmark")
    try:
        (_, obs, _, _), = host.handle([("reset", 0, "reach-v3", eval_seed(5))])
        goal = benchmark_variations("reach-v3")[variation_of("reach-v3", eval_seed(5))][3:]
        np.testing.assert_allclose(obs["state"][36:39], goal, atol=1e-6)
    finally:
        host.close()


def test_tasks_draw_their_own_variations():
    draws = {t: [variation_of(t, eval_seed(k)) for k in range(10)] for t in ("reach-v3", "push-v3")}
    assert draws["reach-v3"] != draws["push-v3"]
    assert draws["reach-v3"] == [variation_of("reach-v3", eval_seed(k)) for k in range(10)]  # a function of both


def test_seen_starts_counts_per_task():
    seeds = [eval_seed(k) for k in range(6)]
    demos = [{"task": "a", "meta": {"variation": variation_of("a", seeds[0])}},
             {"task": "b", "meta": {"variation": variation_of("b", seeds[4])}}]
    results = {"settings": {"starts": "benchmark"},
               "tasks": {"a": {"episodes_detail": [{"seed": s, "success": True} for s in seeds[:3]]},
                         "b": {"episodes_detail": [{"seed": s, "success": False} for s in seeds[3:]]}}}
    out = seen_starts(demos, results)
    want_a = sum(variation_of("a", s) == variation_of("a", seeds[0]) for s in seeds[:3])
    want_b = sum(variation_of("b", s) == variation_of("b", seeds[4]) for s in seeds[3:])
    assert out["per_task"] == {"a": [want_a, 3], "b": [want_b, 3]} and want_a >= 1 and want_b >= 1
    assert out["seen"] == want_a + want_b
    assert out["success_seen"] == want_a and out["success_unseen"] == 3 - want_a  # only task a's episodes succeed
