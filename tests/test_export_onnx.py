"""``baku export CHECKPOINT --format onnx``: parity of the exported network with the PyTorch policy on every
head that exports (state, pixel, pixel + proprio configs), the heads that cannot say why, dynamic and fixed
batch, and the checks at load (metadata vs graph, truncated or corrupt files) and at the first request."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("onnxruntime")

from baku.export.onnx_export import ExportError, export_onnx  # noqa: E402
from baku.export.runtime import ExportedNetwork, InputError  # noqa: E402
from baku.policy import ObservationError, Policy  # noqa: E402

INSTR = ("reach the red cube", "reach the blue cube")


def make_checkpoint(out, cameras=("front",), size=32, proprio=0, state=0, action_dim=3, overrides=()):
    """A random-weight tiny checkpoint with this observation layout (state: a state-only policy)."""
    from baku.data.store import DatasetWriter, Episode
    from baku.serve.random_checkpoint import random_checkpoint

    if not state:
        return random_checkpoint(out, cameras=list(cameras), image_size=size, proprio_dim=proprio,
                                 action_dim=action_dim, overrides=list(overrides))
    import torch

    from baku.config import apply_overrides, preset
    from baku.train.build import build
    from baku.train.checkpoint import save_checkpoint

    rng = np.random.default_rng(0)
    with DatasetWriter(out / "data", meta={"suite": "custom", "fps": 10.0}) as w:
        for instr in INSTR:
            for _ in range(2):
                w.add(Episode(actions=rng.uniform(-1, 1, (20, action_dim)).astype(np.float32), instruction=instr,
                              state=rng.normal(size=(20, state)).astype(np.float32), task=instr))
    cfg = apply_overrides(preset("tiny"), [f"data.path={out / 'data'}", "data.obs=state", "data.val_fraction=0",
                                           *overrides])
    torch.manual_seed(0)
    built = build(cfg, embed_text=False)
    emb = torch.randn(built.model.instr_emb.shape)
    built.model.instr_emb.copy_(emb / emb.norm(dim=1, keepdim=True))
    return save_checkpoint(out / "run", 0, built.model.state_dict(), built.meta,
                           torch.optim.AdamW(built.model.parameters()))


def observation(pol_or_meta, n: int, seed: int, instruction=INSTR[0]) -> dict:
    d = pol_or_meta.describe() if hasattr(pol_or_meta, "describe") else pol_or_meta
    rng = np.random.default_rng(seed)
    obs = {"instruction": instruction}
    if d["cameras"]:
        obs["images"] = {c: rng.integers(0, 256, (n, d["image_size"], d["image_size"], 3), dtype=np.uint8)
                         for c in d["cameras"]}
    for k in ("proprio", "state"):
        if d[f"{k}_dim"]:
            obs[k] = rng.normal(size=(n, d[f"{k}_dim"])).astype(np.float32)
    return obs


# (id, layout, overrides): every head that exports, across the three observation kinds
CASES = [
    ("mlp-pixels+proprio", dict(cameras=("front", "wrist"), proprio=5), []),
    ("mlp-state", dict(state=6), []),
    ("gmm-mode-pixels", dict(), ["model.head=gmm", "model.gmm_inference=mode"]),
    ("gmm-mean-state", dict(state=4), ["model.head=gmm", "model.gmm_inference=mean"]),
    ("bet-argmax-pixels+proprio", dict(proprio=3), ["model.head=bet", "model.bet_inference=argmax"]),
    ("vqbet-argmax-pixels", dict(), ["model.head=vqbet", "model.vqbet_inference=argmax"]),
    # the baselines (model.arch) export through the same predict interface
    ("rt1-pixels+proprio-history2", dict(proprio=3), ["model.arch=rt1", "data.chunk=1", "data.history=2"]),
    ("mtact-pixels", dict(), ["model.arch=mtact"]),
]


@pytest.mark.parametrize("name,layout,overrides", CASES, ids=[c[0] for c in CASES])
def test_exported_actions_match_pytorch(tmp_path, name, layout, overrides):
    ck = make_checkpoint(tmp_path, overrides=overrides, **layout)
    torch_pol = Policy.from_checkpoint(ck)
    out = export_onnx(torch_pol.model, torch_pol.meta, tmp_path / "onnx", log=lambda s: None)
    onnx_pol = Policy.from_export(out)
    assert onnx_pol.runtime == "onnx" and torch_pol.runtime == "torch"
    for seed, n in ((0, 1), (1, 3)):  # dynamic batch: 1 and 3 rows through the same graph
        for p in (torch_pol, onnx_pol):
            p.reset(num_envs=n)
        for t in range(2):  # two steps: with data.history=2 the second stacks two different observations
            obs = observation(torch_pol, n, seed + 10 * t, instruction=[INSTR[i % 2] for i in range(n)])
            torch_pol.act(obs), onnx_pol.act(obs)
            a, b = torch_pol.last_chunk, onnx_pol.last_chunk
            assert a.shape == b.shape == (n, torch_pol.chunk, torch_pol.action_dim)
            assert np.abs(a - b).max() < 1e-4, (name, np.abs(a - b).max())
            assert np.abs(a).max() > 1e-3  # not a trivially zero output
    md = json.loads((out / "baku_export.json").read_text())
    assert md["head"] == torch_pol.cfg.model.head and md["batch"] == "dynamic" and md["opset"] >= 17
    assert md["instructions"] == list(INSTR) and md["stats"]["actions"]["min"]
    assert len(md["config_hash"]) == 16 and md["torch_version"]


def test_heads_that_cannot_export_say_which_and_why(tmp_path):
    ck = make_checkpoint(tmp_path / "d", overrides=["model.head=diffusion"])
    pol = Policy.from_checkpoint(ck)
    with pytest.raises(ExportError, match="diffusion.*noise"):
        export_onnx(pol.model, pol.meta, tmp_path / "d" / "onnx", log=lambda s: None)
    assert not (tmp_path / "d" / "onnx").exists()
    ck = make_checkpoint(tmp_path / "b", overrides=["model.head=bet", "model.bet_inference=sample"])
    pol = Policy.from_checkpoint(ck)
    with pytest.raises(ExportError, match="bet_inference=sample.*--deterministic"):
        export_onnx(pol.model, pol.meta, tmp_path / "b" / "onnx", log=lambda s: None)
    # --deterministic exports the argmax bin, recorded in the metadata, equal to torch's argmax
    out = export_onnx(pol.model, pol.meta, tmp_path / "b" / "onnx", deterministic=True, log=lambda s: None)
    md = json.loads((out / "baku_export.json").read_text())
    assert md["head_inference"] == "argmax" and md["deterministic_override"] is True
    pol.model.head.inference = "argmax"
    obs = observation(pol, 2, 0)
    assert np.abs(pol.predict_chunk(obs) - Policy.from_export(out).predict_chunk(obs)).max() < 1e-4


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A two-camera + proprio checkpoint exported at a fixed batch of 1."""
    tmp = tmp_path_factory.mktemp("exp")
    pol = Policy.from_checkpoint(make_checkpoint(tmp, cameras=("front", "wrist"), proprio=4))
    return export_onnx(pol.model, pol.meta, tmp / "onnx", batch=1, log=lambda s: None), pol


def _copy(src, dst, edit=None):
    shutil.copytree(src, dst)
    if edit:
        md = json.loads((dst / "baku_export.json").read_text())
        edit(md)
        (dst / "baku_export.json").write_text(json.dumps(md))
    return dst


def test_fixed_batch_and_instruction_errors(exported):
    out, pol = exported
    onnx_pol = Policy.from_export(out)
    obs = observation(pol, 1, 0)
    assert np.abs(onnx_pol.predict_chunk(obs) - pol.predict_chunk(obs)).max() < 1e-4
    with pytest.raises(InputError, match="fixed batch of 1"):
        ExportedNetwork(out).run({"images": np.zeros((2, 1, 2, 32, 32, 3), np.uint8),
                                  "proprio": np.zeros((2, 1, 4), np.float32), "instruction": np.zeros(2, np.int64)})
    with pytest.raises(ObservationError, match="'pick the cup' is not one this exported policy"):
        onnx_pol.act(observation(pol, 1, 0, instruction="pick the cup"))
    assert onnx_pol.describe()["accepts_new_instructions"] is False


def test_metadata_that_does_not_fit_the_graph_is_refused_at_load(exported, tmp_path):
    out, _ = exported
    bad = _copy(out, tmp_path / "size", lambda md: md.update(image_size=64))
    with pytest.raises(ExportError, match="'image_size' says 64"):
        ExportedNetwork(bad)
    bad = _copy(out, tmp_path / "cams", lambda md: md.update(cameras=["front"]))
    with pytest.raises(ExportError, match="'cameras' says 1"):
        ExportedNetwork(bad)
    bad = _copy(out, tmp_path / "field", lambda md: md.pop("chunk"))
    with pytest.raises(ExportError, match="'chunk' is missing"):
        ExportedNetwork(bad)


def test_corrupt_or_truncated_export_fails_at_load(exported, tmp_path):
    out, _ = exported
    bad = _copy(out, tmp_path / "trunc")
    data = (bad / "model.onnx").read_bytes()
    (bad / "model.onnx").write_bytes(data[: len(data) // 2])
    with pytest.raises(ExportError, match="truncated, corrupt or replaced"):
        Policy.from_export(bad)
    # a file whose recorded hash was updated too: ONNX Runtime itself refuses it, still at load
    import hashlib

    bad2 = _copy(out, tmp_path / "trunc2", lambda md: md.update(
        model_sha256=hashlib.sha256(data[:4096]).hexdigest()))
    (bad2 / "model.onnx").write_bytes(data[:4096])
    with pytest.raises(ExportError, match="onnxruntime cannot load it"):
        ExportedNetwork(bad2)
    (tmp_path / "none").mkdir()
    with pytest.raises(ExportError, match="not an exported baku policy"):
        ExportedNetwork(tmp_path / "none")


def test_observation_not_matching_the_metadata_is_refused_at_the_first_request(exported):
    out, pol = exported
    onnx_pol = Policy.from_export(out)
    obs = observation(pol, 1, 0)
    del obs["images"]["wrist"]
    with pytest.raises(ObservationError, match="images.wrist' is missing"):
        onnx_pol.act(obs)
    obs = observation(pol, 1, 0)
    obs["images"]["front"] = np.zeros((1, 48, 48, 3), np.uint8)
    with pytest.raises(ObservationError, match="images.front' is 48x48"):
        onnx_pol.act(obs)


def test_cli_export_and_lerobot_dispatch(exported, tmp_path, capsys):
    from baku.cli import main

    _, pol = exported
    assert main(["export", pol.meta["path"], "--format", "onnx", "--out", str(tmp_path / "cli"), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["max_abs_diff"] < 1e-4 and (tmp_path / "cli" / "model.onnx").is_file()
    assert main(["export", pol.meta["path"], "--out", str(tmp_path / "cli")]) == 2  # exists: refused, not clobbered
    assert "not empty" in capsys.readouterr().err
    # the dataset export still parses as before
    assert main(["export", "lerobot", str(tmp_path / "missing"), "--out", str(tmp_path / "lr")]) != 0


def test_int8_quantization_is_an_opt_in_copy_with_its_action_difference_recorded(exported, tmp_path, capsys):
    from baku.cli import main
    from baku.export.quantize import quantize_export

    folder, pol = exported
    q = quantize_export(folder, tmp_path / "int8", log=lambda *a: None)
    md = json.loads((q / "baku_export.json").read_text())
    fp32 = json.loads((folder / "baku_export.json").read_text())
    assert md["quantized"]["from_sha256"] == fp32["model_sha256"] != md["model_sha256"]
    assert "quantized" not in fp32  # the fp32 export is left as it was
    net = ExportedNetwork(q)  # an ordinary export: the sha256 and graph checks pass
    ops = {n.op_type for n in __import__("onnx").load(str(q / "model.onnx")).graph.node}
    assert ops & {"DynamicQuantizeLinear", "MatMulInteger", "DynamicQuantizeMatMul"}, ops
    ex = dict(np.load(q / "example.npz"))
    ref = ex.pop("actions")
    diff = float(np.abs(net.run(ex) - ref).max())
    assert diff == pytest.approx(md["quantized"]["max_abs_action_diff"]) and diff > 0  # int8 is not fp32
    with pytest.raises(ExportError, match="already quantized"):
        quantize_export(q, tmp_path / "again")
    # the CLI: fp32 checked first, the int8 folder written, its difference printed; no staging left behind
    assert main(["export", pol.meta["path"], "--out", str(tmp_path / "cli-int8"), "--quantize", "int8", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["quantized"] == "int8" and res["fp32_max_abs_diff"] < 1e-4 and res["max_abs_diff"] > 0
    assert json.loads((tmp_path / "cli-int8" / "baku_export.json").read_text())["quantized"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cli-int8", "int8"]  # refused: nothing half-written


def test_session_config_entries_reach_onnx_runtime(exported):
    folder, _ = exported
    net = ExportedNetwork(folder, threads=1, spin=False, session_config={"session.set_denormal_as_zero": "1"})
    opts = net.session.get_session_options()
    assert opts.get_session_config_entry("session.set_denormal_as_zero") == "1"
    assert opts.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert opts.intra_op_num_threads == 1


def test_gelu_and_layernorm_are_fused_for_onnx_runtime(exported, tmp_path):
    """The GPT trunk's GELU / residual + LayerNorm become ONNX Runtime's fused ops; fuse=False keeps the
    exporter's primitive nodes; both give the PyTorch actions."""
    import onnx

    folder, pol = exported
    md = json.loads((folder / "baku_export.json").read_text())
    assert md["fusion"]["applied"] and md["fusion"]["ops"].get("FastGelu") == pol.model.cfg.model.n_layer
    fused = [n.op_type for n in onnx.load(str(folder / "model.onnx")).graph.node]
    plain_dir = export_onnx(pol.model, pol.meta, tmp_path / "plain", batch=1, log=lambda s: None, fuse=False)
    plain = [n.op_type for n in onnx.load(str(plain_dir / "model.onnx")).graph.node]
    assert "FastGelu" in fused and "SkipLayerNormalization" in fused and "Pow" not in fused  # x^3 of tanh-GELU
    assert "FastGelu" not in plain and plain.count("Pow") == pol.model.cfg.model.n_layer
    assert len(fused) < len(plain)
    ex = dict(np.load(folder / "example.npz"))
    ref = ex.pop("actions")
    for f in (folder, plain_dir):
        assert np.abs(ExportedNetwork(f).run(ex) - ref).max() < 1e-4
