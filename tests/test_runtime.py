"""``--runtime torch|onnx``: the ensembling state is identical across runtimes over an episode; the torch-free
in-process runner (baku_client.runner) imports and runs without torch and ensembles as baku does; baku act /
baku serve run on ONNX Runtime; a missing onnxruntime says which extra to install."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")

from baku.ensemble import TemporalEnsembler  # noqa: E402
from baku.policy import Policy  # noqa: E402

CLIENT_DIR = Path(__file__).resolve().parents[1] / "clients" / "python"
CAMS, SIZE, PDIM, ADIM = ["front", "wrist"], 32, 5, 4
INSTR = "reach the red cube"


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """(checkpoint, export folder) of a random two-camera + proprio tiny policy."""
    from baku.serve.random_checkpoint import random_checkpoint

    tmp = tmp_path_factory.mktemp("rt")
    ck = random_checkpoint(tmp, cameras=CAMS, image_size=SIZE, proprio_dim=PDIM, action_dim=ADIM)
    pol = Policy.from_checkpoint(ck, runtime="onnx", export_dir=tmp / "onnx")
    return ck, tmp / "onnx", pol


def _obs(n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {"images": {c: rng.integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8) for c in CAMS},
            "proprio": rng.normal(size=(n, PDIM)).astype(np.float32), "instruction": INSTR}


def test_ensembling_state_identical_across_runtimes_over_an_episode(setup):
    ck, export, onnx_pol = setup
    torch_pol = Policy.from_checkpoint(ck)
    for p in (torch_pol, onnx_pol):
        p.reset(num_envs=2)
    for t in range(14):
        if t == 6:  # env 1 starts a new episode mid-way
            torch_pol.reset(env_ids=[1])
            onnx_pol.reset(env_ids=[1])
        ids = [0, 1] if t % 3 else [0]  # env 1 skips some steps
        obs = _obs(len(ids), t)
        a, b = torch_pol.act(obs, env_ids=ids), onnx_pol.act(obs, env_ids=ids)
        assert np.abs(a - b).max() < 1e-5
    e, f = torch_pol._ens, onnx_pol._ens
    assert (e.t == f.t).all() and (e.valid == f.valid).all() and (e.slot_step == f.slot_step).all()
    assert e.t.tolist() == [14, 5]
    assert np.abs(e.buf - f.buf).max() < 1e-5 and np.abs(e.buf).max() > 1e-3
    # the export folder is reused (same weights and config), not exported again
    again = Policy.from_checkpoint(ck, runtime="onnx", export_dir=export)
    assert again.backend.folder == Path(export)


def test_export_dir_of_another_checkpoint_is_refused(setup, tmp_path):
    from baku.export.runtime import RuntimeUnavailable
    from baku.serve.random_checkpoint import random_checkpoint

    _, export, _ = setup
    other = random_checkpoint(tmp_path, cameras=CAMS, image_size=SIZE, proprio_dim=PDIM, action_dim=ADIM, seed=1)
    with pytest.raises(RuntimeUnavailable, match="another checkpoint"):
        Policy.from_checkpoint(other, runtime="onnx", export_dir=export)


def test_client_ensembler_matches_baku_on_the_same_chunk_sequence():
    from baku_client.runner import Ensembler

    rng = np.random.default_rng(0)
    ours, theirs = TemporalEnsembler(3, 5, 2, m=0.3), Ensembler(3, 5, 2, m=0.3)
    for t in range(40):
        ids = np.flatnonzero(rng.random(3) < 0.7)
        if not len(ids):
            continue
        if t % 11 == 10:
            ours.reset([ids[0]])
            theirs.reset([ids[0]])
        chunks = rng.normal(size=(len(ids), 5, 2))
        assert np.array_equal(ours.update(chunks, ids), theirs.update(chunks, ids))
    assert np.array_equal(ours.buf, theirs.buf) and np.array_equal(ours.t, theirs.t)


@pytest.mark.parametrize("mode", ["exp", "open_loop", "first"])
def test_local_runner_acts_as_the_onnx_policy(setup, mode):
    from baku_client.runner import LocalPolicy

    ck, export, _ = setup
    pol = Policy.from_export(export, ensemble=mode)
    local = LocalPolicy(export, ensemble=mode)
    for t in range(9):
        obs = _obs(1, 100 + t)
        assert np.abs(pol.act(obs) - local.act(obs)).max() < 1e-6
    from baku_client.exported import InputError

    with pytest.raises(InputError, match="images.wrist' is missing"):
        local.act({"images": {"front": np.zeros((SIZE, SIZE, 3), np.uint8)}, "proprio": np.zeros(PDIM),
                   "instruction": INSTR})
    with pytest.raises(InputError, match="not one this exported policy"):
        local.act({**_obs(1, 0), "instruction": "dance"})


def test_runner_imports_and_runs_without_torch(setup):
    _, export, pol = setup
    obs = _obs(1, 7)
    expected = Policy.from_export(export).act(obs)
    np.savez(export.parent / "obs.npz", front=obs["images"]["front"], wrist=obs["images"]["wrist"],
             proprio=obs["proprio"], expected=expected)
    from test_client_package import BLOCK_TORCH  # the client tests' import blocker for torch and baku

    code = BLOCK_TORCH + rf"""
import numpy as np
from baku_client.runner import LocalPolicy
d = np.load({str(export.parent / 'obs.npz')!r})
p = LocalPolicy({str(export)!r}, threads=1)
a = p.act({{"images": {{"front": d["front"], "wrist": d["wrist"]}}, "proprio": d["proprio"], "instruction": {INSTR!r}}})
assert np.abs(a - d["expected"]).max() < 1e-6, (a, d["expected"])
assert not any(m.split(".")[0] in ("torch", "baku") for m in sys.modules)
print("ok")
"""
    env = {**os.environ, "PYTHONPATH": str(CLIENT_DIR)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_missing_onnxruntime_names_the_extra(setup, monkeypatch, capsys):
    from baku.cli import main
    from baku.export.runtime import RuntimeUnavailable

    ck, export, _ = setup
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime -> ImportError
    from baku.install import install_hint

    with pytest.raises(RuntimeUnavailable, match=re.escape(install_hint("onnx"))):
        Policy.from_checkpoint(ck, runtime="onnx")
    assert main(["act", str(ck), "--dataset", str(Path(ck).parents[2] / "data"), "--runtime", "onnx"]) == 2
    assert install_hint("onnx") in capsys.readouterr().err
    with pytest.raises(ValueError, match="runtime 'tensorrt'"):
        Policy.from_checkpoint(ck, runtime="tensorrt")


def test_act_command_runtime_choice(setup, capsys):
    from baku.cli import main

    ck, export, _ = setup
    data = str(Path(ck).parents[2] / "data")
    res = {}
    for rt in ("torch", "onnx"):
        assert main(["act", str(ck), "--dataset", data, "--steps", "6", "--json", "--runtime", rt,
                     "--export-dir", str(export)]) == 0
        res[rt] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert abs(res["torch"]["mse"] - res["onnx"]["mse"]) < 1e-5
    assert np.allclose(res["torch"]["first_actions"], res["onnx"]["first_actions"], atol=1e-4)


def test_serve_with_onnx_runtime(setup):
    from baku_client import PolicyClient, PolicyError
    from baku.serve.process import ServerProcess

    ck, export, _ = setup
    local = Policy.from_export(export)
    with ServerProcess(ck, "--runtime", "onnx", "--export-dir", str(export), "--solo-threads", "1", threads=2) as srv:
        client = PolicyClient(srv.url, timeout=10)
        assert client.metadata["runtime"] == "onnx" and client.metadata["accepts_new_instructions"] is False
        for t in range(4):
            obs = _obs(1, 50 + t)
            a = client.infer({"images": {c: v[0] for c, v in obs["images"].items()}, "proprio": obs["proprio"][0],
                              "instruction": INSTR})["action"]
            assert np.abs(a - local.act(obs)[0]).max() < 1e-5
        with pytest.raises(PolicyError):
            client.infer({"images": {c: v[0] for c, v in _obs(1, 0)["images"].items()},
                          "proprio": np.zeros(PDIM, np.float32), "instruction": "an instruction never trained"})
        client.close()


def test_solo_session_runs_lone_rows_and_gives_the_same_actions(setup):
    _, export, _ = setup
    plain = Policy.from_export(export, threads=2)
    dual = Policy.from_export(export, threads=2, solo_threads=1)
    assert plain.backend.solo is None and dual.backend.solo is not None
    calls = []
    for name in ("net", "solo"):
        net = getattr(dual.backend, name)
        net.run = (lambda f, tag: lambda inputs: calls.append(tag) or f(inputs))(net.run, name)
    for p in (plain, dual):
        p.reset(num_envs=2)
    for t in range(6):
        ids = [0, 1] if t % 2 else [0]
        obs = _obs(len(ids), 80 + t)
        assert np.abs(plain.act(obs, env_ids=ids) - dual.act(obs, env_ids=ids)).max() < 1e-5
    assert calls == ["solo", "net"] * 3
    assert np.abs(plain._ens.buf - dual._ens.buf).max() < 1e-5


def test_serve_solo_threads_errors(setup, capsys):
    from baku.cli import main

    ck = setup[0]
    assert main(["serve", str(ck), "--runtime", "onnx", "--solo-threads", "-1", "--port", "0"]) == 2
    assert "--solo-threads -1 must be >= 0" in capsys.readouterr().err
    assert main(["serve", str(ck), "--solo-threads", "1", "--port", "0"]) == 2
    assert "--solo-threads applies to --runtime onnx" in capsys.readouterr().err


def test_eval_command_with_onnx_runtime(tmp_path, capsys):
    """baku eval --runtime onnx on real Meta-World episodes: the same episodes as with torch."""
    pytest.importorskip("metaworld")
    from baku.cli import main
    from baku.config import apply_overrides, preset
    from baku.suites.collect import CollectConfig, collect
    from baku.train.checkpoint import resolve
    from baku.train.loop import train

    data = tmp_path / "demos"
    collect(CollectConfig(tasks="drawer-close", demos=2, image_size=32, out=str(data), tail=2), progress=False)
    cfg = apply_overrides(preset("tiny"), [
        "suite=metaworld", f"data.path={data}", "model.image_size=32", "data.use_proprio=false", "train.steps=5",
        "train.batch_size=8", f"train.out_dir={tmp_path}", "train.run_name=run", "train.progress=false",
        "data.val_fraction=0"])
    ck = resolve(train(cfg))
    res = {}
    for rt in ("torch", "onnx"):
        assert main(["eval", str(ck), "--episodes", "2", "--horizon", "10", "--workers", "0", "--videos", "0",
                     "--no-progress", "--json", "--runtime", rt, "--out", str(tmp_path / rt)]) == 0
        saved = json.loads((tmp_path / rt / "results.json").read_text())
        assert saved["timing"]["runtime"] == rt
        res[rt] = saved["tasks"]["drawer-close-v3"]
    capsys.readouterr()
    for a, b in zip(res["torch"]["episodes_detail"], res["onnx"]["episodes_detail"]):
        assert a["seed"] == b["seed"] and a["length"] == b["length"] and a["success"] == b["success"]


def test_latency_benchmark_alternates_whole_episodes(setup, monkeypatch, import_benchmark):
    """benchmarks/runtime_latency.py: every policy runs whole episodes in turn (the first steps of each untimed),
    the order rotating each round, and the variants' actions are compared with torch's."""
    rl = import_benchmark("runtime_latency")
    ck, export, _ = setup
    assert rl.parse_variants("1t:threads=1;d:session.set_denormal_as_zero=1") == {
        "onnx_1t": {"threads": "1"}, "onnx_d": {"session.set_denormal_as_zero": "1"}}
    calls = []
    real_act = Policy.act

    def act(self, obs, *a, **k):
        calls.append(self.runtime + ("-1t" if getattr(self.backend, "net", None) is not None
                                     and self.backend.net.session.get_session_options().intra_op_num_threads == 1
                                     else ""))
        return real_act(self, obs, *a, **k)

    monkeypatch.setattr(Policy, "act", act)
    monkeypatch.setattr(rl, "observation", lambda pol, seed: _obs(1, seed))
    # the benchmark's export folder (next to the checkpoint's run) is this module's: reused, not re-exported
    out = rl.compare(ck, threads=2, steps=6, block=4, block_warmup=1, variants=rl.parse_variants("1t:threads=1"))
    assert out["episodes_per_policy"] == 2 and all(out[k]["n"] == 6 for k in ("torch", "onnx", "onnx_1t"))
    runs = [calls[i] for i in range(0, len(calls), 4)]  # one entry per episode
    assert all(len(set(calls[i:i + 4])) == 1 for i in range(0, len(calls), 4))  # an episode is one policy's
    assert runs == ["torch", "onnx", "onnx-1t", "onnx", "onnx-1t", "torch"]  # rotated order each round
    assert out["max_abs_action_diff"] < 1e-4 and out["max_abs_action_diff_by_variant"]["onnx_1t"] < 1e-4


def test_latency_benchmark_in_one_process_per_policy(setup, monkeypatch):
    """--processes: each policy runs its episodes in its own spawned process; the parent still alternates
    whole episodes and compares the children's actions with torch's."""
    # spawned children import the script by module name, as `python benchmarks/runtime_latency.py` lets them;
    # monkeypatch puts sys.path back afterwards (a leftover entry would shadow LIBERO in later tests' workers)
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import runtime_latency as rl
    ck, _, _ = setup
    out = rl.compare(ck, threads=1, steps=3, block=3, block_warmup=1, processes=True)
    assert out["processes"] == "one per policy" and out["episodes_per_policy"] == 2
    assert out["torch"]["n"] == out["onnx"]["n"] == 4  # 2 episodes x (3 steps - 1 untimed)
    assert out["max_abs_action_diff"] < 1e-4
