"""DMC end to end at toy scale: experts -> baku collect dmc (store, reload, resume) -> mixed-width training ->
baku eval's normalized-return report; mixed widths that cannot be told apart fail before training."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("dm_control")

from baku.data.store import DatasetError, DatasetWriter, Episode, EpisodeStore  # noqa: E402
from baku.suites.base import DEMO_SEEDS, EVAL_SEEDS, SuiteError  # noqa: E402
from baku.suites.collect import CollectConfig, collect  # noqa: E402

TASKS = "cartpole_balance,reacher_easy"  # state widths 5 / 6, action widths 1 / 2
SMALL_MODEL = ["model.n_layer=1", "model.hidden_dim=32", "model.repr_dim=32", "model.head_hidden=32",
               "train.batch_size=8", "train.progress=false", "train.log_every=5"]


@pytest.fixture(scope="module")
def experts(tmp_path_factory):
    """Barely trained experts (1000 env steps, random actions + one evaluation): enough to act."""
    from baku.experts.train import ExpertConfig, train_experts

    out = tmp_path_factory.mktemp("experts")
    train_experts(ExpertConfig(tasks=TASKS, out=str(out), budget=1000, seed_steps=1000, eval_every=1000,
                               eval_episodes=1, hidden=16, batch=16, progress=False))
    return out


@pytest.fixture(scope="module")
def dataset(experts, tmp_path_factory):
    out = tmp_path_factory.mktemp("dmc") / "demos"
    summary = collect(CollectConfig(suite="dmc", tasks=TASKS, demos=2, out=str(out), images=False,
                                    experts=str(experts)), progress=False)
    return out, summary


def test_collect_records_states_actions_rewards_seeds(dataset):
    out, summary = dataset
    ds = EpisodeStore(out)
    assert len(ds) == 4 and ds.tasks == ["cartpole_balance", "reacher_easy"]
    assert ds.instructions == ["cartpole balance", "reacher easy"]
    assert ds.keys["state"]["shape"] == [78] and ds.keys["actions"]["shape"] == [12]
    assert ds.keys["rewards"]["shape"] == [1] and "proprio" not in ds.keys and ds.cameras == []
    assert ds.info["suite"] == "dmc" and "RL experts" in ds.info["source"]
    for i, e in enumerate(ds.episodes):
        ep = ds.episode(i)
        s_dim, a_dim = (5, 1) if e["task"] == "cartpole_balance" else (6, 2)
        assert (e["meta"]["state_dim"], e["meta"]["action_dim"]) == (s_dim, a_dim)
        assert e["length"] == 500  # the full horizon, no success rule
        assert not ep.state[:, s_dim:].any() and not ep.actions[:, a_dim:].any() and ep.state[:, :s_dim].any()
        assert e["meta"]["return"] == pytest.approx(float(ep.rewards.sum()), rel=1e-5)
        assert e["meta"]["seed"] in DEMO_SEEDS and e["meta"]["seed"] not in EVAL_SEEDS
    assert [e["meta"]["seed"] for e in ds.episodes if e["task"] == "reacher_easy"] == [0, 1]
    for t in ("cartpole_balance", "reacher_easy"):
        rets = [e["meta"]["return"] for e in ds.episodes if e["task"] == t]
        assert summary["expert"][t]["mean_return"] == pytest.approx(np.mean(rets))
        assert ds.info["expert"][t]["mean_return"] == pytest.approx(np.mean(rets))


def test_collect_replays_the_expert_exactly(dataset, experts):
    """The stored actions are the expert's on the stored states (padded), from the recorded seed."""
    from baku.experts.expert_files import load_expert
    from baku.suites import get_suite

    out, _ = dataset
    ds = EpisodeStore(out)
    e = next(i for i, x in enumerate(ds.episodes) if x["task"] == "reacher_easy")
    ep = ds.episode(e)
    expert = load_expert(experts, "reacher_easy")
    np.testing.assert_allclose(ep.actions[:50, :2], np.stack([expert(s[:6]) for s in ep.state[:50]]), atol=1e-6)
    env = get_suite("dmc").make_env("reacher_easy")
    np.testing.assert_array_equal(env.reset(ds.episodes[e]["meta"]["seed"])["state"], ep.state[0])


def test_collect_resumes_with_the_next_seed(dataset, experts, tmp_path):
    import shutil

    out, _ = dataset
    copy = tmp_path / "demos"
    shutil.copytree(out, copy)
    collect(CollectConfig(suite="dmc", tasks="reacher_easy", demos=3, out=str(copy), images=False,
                          experts=str(experts)), progress=False)
    ds = EpisodeStore(copy)
    assert len(ds) == 5
    assert [e["meta"]["seed"] for e in ds.episodes if e["task"] == "reacher_easy"] == [0, 1, 2]
    # the summary counts every run's steps: a task finished earlier keeps its 2 x 500, the resumed one has 3 x 500
    assert ds.info["expert"]["reacher_easy"]["steps"] == 1500 and ds.info["expert"]["reacher_easy"]["attempts"] == 3
    assert ds.info["expert"]["cartpole_balance"]["steps"] == 1000


def test_missing_expert_fails_before_writing(tmp_path, experts):
    from baku.experts.expert_files import ExpertFileError

    with pytest.raises(ExpertFileError, match=f"1 of 2 tasks: no expert for walker_walk in {experts}.*"
                                              f"baku experts dmc --tasks walker_walk --out {experts}"):
        collect(CollectConfig(suite="dmc", tasks="reacher_easy,walker_walk", demos=1, out=str(tmp_path / "d"),
                              images=False, experts=str(experts)), progress=False)
    assert not (tmp_path / "d.partial" / "index.json").exists()



def test_a_second_collection_adds_tasks_from_another_expert_source(tmp_path, experts):
    """Tasks collected into one dataset from two expert folders: the first task's episodes stay as they were,
    and each task records the source and checksum of the expert that made its demonstrations."""
    import shutil

    other = tmp_path / "other-experts"
    shutil.copytree(experts / "reacher_easy", other / "reacher_easy")
    out = tmp_path / "d"
    collect(CollectConfig(suite="dmc", tasks="cartpole_balance", demos=1, out=str(out), images=False,
                          experts=str(experts)), progress=False)
    first = EpisodeStore(out).episode(0).actions.copy()
    collect(CollectConfig(suite="dmc", tasks="reacher_easy", demos=1, out=str(out), images=False,
                          experts=str(other)), progress=False)
    ds = EpisodeStore(out)
    assert sorted(ds.tasks) == ["cartpole_balance", "reacher_easy"] and len(ds) == 2
    np.testing.assert_array_equal(ds.episode(0).actions, first)
    made_by = {t: ds.info["tasks_info"][t]["experts"] for t in ds.tasks}
    assert made_by["cartpole_balance"]["source"] == str(experts)
    assert made_by["reacher_easy"]["source"] == str(other)
    recorded = json.loads((experts / "reacher_easy" / "expert.json").read_text())["sha256"]
    assert made_by["reacher_easy"]["sha256"] == recorded != made_by["cartpole_balance"]["sha256"]


def test_action_noise_executes_a_perturbed_action_and_records_the_experts(tmp_path, experts):
    """--action-noise: the stored action is the expert's for the stored state, the env ran a perturbed one
    (the next stored state is where that one led), the same seed gives the same episode, and a dataset
    collected without noise refuses a noisy continuation."""
    from baku.experts.expert_files import load_expert
    from baku.suites import get_suite

    out = tmp_path / "noisy"
    collect(CollectConfig(suite="dmc", tasks="reacher_easy", demos=1, out=str(out), images=False,
                          experts=str(experts), action_noise=0.5), progress=False)
    ds = EpisodeStore(out)
    ep = ds.episode(0)
    expert = load_expert(experts, "reacher_easy")
    np.testing.assert_allclose(ep.actions[:40, :2], np.stack([expert(s[:6]) for s in ep.state[:40]]), atol=1e-6)
    assert ds.info["action_noise"] == 0.5
    env = get_suite("dmc").make_env("reacher_easy")
    env.reset(ds.episodes[0]["meta"]["seed"])
    clean_next = env.step(ep.actions[0])[0]["state"]  # the recorded action executed as it is
    env.close()
    assert not np.allclose(clean_next, ep.state[1])  # the stored trajectory followed the perturbed action
    again = tmp_path / "again"
    collect(CollectConfig(suite="dmc", tasks="reacher_easy", demos=1, out=str(again), images=False,
                          experts=str(experts), action_noise=0.5), progress=False)
    np.testing.assert_array_equal(EpisodeStore(again).episode(0).state, ep.state)
    clean = tmp_path / "clean"
    collect(CollectConfig(suite="dmc", tasks="reacher_easy", demos=1, out=str(clean), images=False,
                          experts=str(experts)), progress=False)
    with pytest.raises(SuiteError, match="action_noise: 0.0 there, 0.5 now"):
        collect(CollectConfig(suite="dmc", tasks="reacher_easy", demos=2, out=str(clean), images=False,
                              experts=str(experts), action_noise=0.5), progress=False)

@pytest.fixture(scope="module")
def run(dataset, tmp_path_factory):
    """The dmc preset (chunk 3, state obs) on two tasks of different widths, a few steps."""
    from baku.config import apply_overrides, preset
    from baku.train.loop import train

    out = tmp_path_factory.mktemp("runs")
    cfg = apply_overrides(preset("dmc"), [f"data.path={dataset[0]}", f"train.out_dir={out}", "train.run_name=dmc",
                                          "train.steps=20", "train.save_every=20", *SMALL_MODEL])
    return train(cfg)


def test_mixed_widths_train(run):
    rows = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if x.strip()]
    losses = [r["loss"] for r in rows if "loss" in r]
    assert losses and all(np.isfinite(losses))
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["data"]["chunk"] == 3 and cfg["data"]["obs"] == "state"


def test_eval_reports_normalized_return(run, tmp_path):
    from baku.eval.runner import evaluate_checkpoint
    from baku.train.checkpoint import resolve

    res = evaluate_checkpoint(resolve(run), tasks="reacher_easy", episodes=2, out=tmp_path / "eval", workers=0,
                              horizon=20, progress=False)
    assert res["metric"] == "normalized_return" and list(res["tasks"]) == ["reacher_easy"]
    t = res["tasks"]["reacher_easy"]
    rows = t["episodes_detail"]
    assert len(rows) == 2 and all(r["length"] == 20 for r in rows)
    assert [r["seed"] for r in rows] == [EVAL_SEEDS[0], EVAL_SEEDS[1]]
    assert t["rate"] == pytest.approx(np.mean([r["return"] for r in rows]) / 1000)
    assert t["ci95"][0] <= t["rate"] <= t["ci95"][1] and t["successes"] is None
    assert res["mean"]["rate"] == pytest.approx(t["rate"])
    md = (tmp_path / "eval" / "results.md").read_text()
    assert "normalized return" in md and "| reacher_easy | reacher easy |" in md
    assert (tmp_path / "eval" / "success.png").stat().st_size > 1000
    saved = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert saved["tasks"]["reacher_easy"]["mean_return"] == pytest.approx(t["mean_return"])


def test_eval_videos_of_a_state_policy(run, tmp_path):
    """A state policy's recorded episodes render for the video only: same returns as without videos, one
    frame per step plus the reset, frames that move, a name carrying the return; unrecorded episodes
    never render."""
    import imageio.v2 as imageio

    from baku.eval.runner import evaluate_checkpoint
    from baku.eval.workers import EnvHost
    from baku.train.checkpoint import resolve

    kw = dict(tasks="reacher_easy", episodes=2, workers=0, horizon=12, progress=False)
    plain = evaluate_checkpoint(resolve(run), out=tmp_path / "plain", videos=0, **kw)
    shot = evaluate_checkpoint(resolve(run), out=tmp_path / "shot", videos=1, video_size=64, **kw)
    rows = [r for r in shot["tasks"]["reacher_easy"]["episodes_detail"]]
    assert [r["return"] for r in rows] == [r["return"] for r in plain["tasks"]["reacher_easy"]["episodes_detail"]]
    assert not (tmp_path / "plain" / "videos").exists()
    files = sorted((tmp_path / "shot" / "videos").glob("*.mp4"))
    assert [f.name for f in files] == [f"reacher_easy_ep00_return{rows[0]['return']:.0f}.mp4"]
    with imageio.get_reader(files[0]) as reader:
        frames = np.stack([f for f in reader])
    assert frames.shape[0] == 13 and frames.shape[1] == frames.shape[2] == 256  # 64 px upscaled x4
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 0.5  # the arm moved

    host = EnvHost("dmc", 0, "fast", None, images=False, video_size=48)
    (_, quiet, _, _), = host.handle([("reset", 0, "reacher_easy", 5)])
    (_, filmed, _, _), = host.handle([("reset", 0, "reacher_easy", 5, True)])
    host.close()
    assert quiet["images"] == {} and [v.shape for v in filmed["images"].values()] == [(48, 48, 3)]
    assert np.array_equal(quiet["state"], filmed["state"])


def test_t_interval():
    from baku.eval.stats import summarize_returns, t975

    r = summarize_returns([200.0, 400.0, 600.0])
    # mean 0.4, sd 0.2, t(2) = 4.303: half-width 4.303 * 0.2 / sqrt(3)
    assert r["rate"] == pytest.approx(0.4)
    assert r["ci95"] == pytest.approx([0.0, 0.4 + 4.303 * 0.2 / 3 ** 0.5])
    assert t975(1000) == pytest.approx(1.9623, abs=1e-3) and t975(31) == pytest.approx(2.0395, abs=1e-3)


def _write(path, metas, instr=("cartpole balance", "reacher easy")):
    w = DatasetWriter(path, meta={"suite": "dmc"})
    for k, m in enumerate(metas):
        s = np.zeros((10, 78), np.float32)
        s[:, :5] = 1.0
        w.add(Episode(actions=np.zeros((10, 12), np.float32), state=s, instruction=instr[k % len(instr)],
                      task=["cartpole_balance", "reacher_easy"][k % 2], meta=m))
    return w.close()


def test_widths_that_cannot_be_told_apart_fail(tmp_path):
    from baku.data.checks import check_store

    ok = _write(tmp_path / "ok", [{"state_dim": 5, "action_dim": 1}, {"state_dim": 6, "action_dim": 2}])
    check_store(EpisodeStore(ok), ["state"])
    bad = _write(tmp_path / "none", [{"state_dim": 5, "action_dim": 1}, {}])
    with pytest.raises(DatasetError, match="episode 1 .*records no true state_dim"):
        check_store(EpisodeStore(bad), ["state"])
    shared = _write(tmp_path / "shared", [{"state_dim": 5, "action_dim": 1}, {"state_dim": 6, "action_dim": 2}],
                    instr=("balance",))
    with pytest.raises(DatasetError, match="instruction 'balance' also names task cartpole_balance"):
        check_store(EpisodeStore(shared), ["state"])
    wrong = _write(tmp_path / "wrong", [{"state_dim": 4, "action_dim": 1}])
    with pytest.raises(DatasetError, match="not zero past its recorded width 4"):
        check_store(EpisodeStore(wrong), ["state"])


def test_collect_summary_reports_returns_not_success(dataset):
    from baku.commands.collect import format_summary

    _, summary = dataset
    text = format_summary(summary)
    assert "expert return per task" in text and "success" not in text and "%" not in text
    assert "no rendering" in text and "incl. rendering" not in text  # state-only: nothing was rendered
    for t in ("cartpole_balance", "reacher_easy"):
        r = summary["expert"][t]["mean_return"]
        line = next(x for x in text.splitlines() if x.strip().startswith(t))
        assert f"{r:.1f}" in line and f"({r / 1000:.3f})" in line and " 2 episodes" in line


def test_compare_on_dmc_scores_by_normalized_return(dataset, tmp_path):
    """BAKU, RT-1 and MT-ACT train on the mixed-width DMC store (state widths 5 / 6, actions 1 / 2) and are
    scored by normalized return on the same seeds; the tables say so instead of "success" and Wilson."""
    from baku.ablate import markdown as ablate_markdown
    from baku.compare import run_compare
    from baku.config import apply_overrides, preset

    small = {"rt1": ["data.history=2", "model.hidden_dim=32", "model.repr_dim=32", "model.n_layer=1", "model.n_head=2",
                     "model.rt1_bins=16", "model.rt1_tokens=2"],
             "mtact": ["model.hidden_dim=32", "model.n_layer=1", "model.n_head=2", "model.mtact_ffn=64",
                       "model.mtact_latent=4"]}
    base = apply_overrides(preset("dmc"), [f"data.path={dataset[0]}", "train.steps=2", "train.threads=1",
                                           "train.precision=fp32", "data.val_fraction=0", *SMALL_MODEL])
    eval_kw = {"episodes": 2, "horizon": 6, "workers": 0, "envs": 2, "videos": 0, "progress": False}
    res = run_compare(base, tmp_path / "cmp", eval_kw, small, log=lambda *a: None)
    assert [m["arch"] for m in res["methods"]] == ["baku", "rt1", "mtact"]
    assert [m["paper"] for m in res["methods"]] == [0.70, 0.66, 0.59]  # Table 1, DMC
    seeds = set()
    for m in res["methods"]:
        assert m["metric"] == "normalized_return" and set(m["tasks"]) == {"cartpole_balance", "reacher_easy"}
        ev = json.loads((tmp_path / "cmp" / f"{m['run'].rsplit('/', 1)[1]}-eval" / "results.json").read_text())
        returns = [e["return"] for t in ev["tasks"].values() for e in t["episodes_detail"]]
        assert len(returns) == 4 and m["success"] == pytest.approx(np.mean(returns) / 1000)
        seeds.add(ev["seeds"])
    assert len(seeds) == 1
    md = (tmp_path / "cmp" / "compare.md").read_text()
    assert "normalized return" in md and "Student-t" in md and "Wilson" not in md and "DMC" in md
    assert "| cartpole_balance |" in md and "| MT-ACT |" in md
    table = json.loads((tmp_path / "cmp" / "ablation_baselines.json").read_text())
    amd = ablate_markdown(table)
    assert "normalized return (95% CI)" in amd and "success" not in amd
