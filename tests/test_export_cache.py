"""Exports cached beside the checkpoint (baku.export.cache): the second start loads the first one's export
without exporting; new weights get a new export; a tampered, stale or foreign-owned export is never loaded
(it is rebuilt); a read-only checkpoint folder falls back to the per-user cache; publishing is atomic."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")

from baku.export import cache as C  # noqa: E402
from baku.policy import Policy  # noqa: E402

CAMS, SIZE, PDIM, ADIM = ["front"], 32, 3, 2
INSTR = "reach the red cube"


def _obs(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {"images": {c: rng.integers(0, 256, (1, SIZE, SIZE, 3), dtype=np.uint8) for c in CAMS},
            "proprio": rng.normal(size=(1, PDIM)).astype(np.float32), "instruction": INSTR}


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    """(checkpoint, its cached export folder, a pristine copy of that folder) after one real export."""
    from baku.serve.random_checkpoint import random_checkpoint

    tmp = tmp_path_factory.mktemp("cache")
    ck = random_checkpoint(tmp, cameras=CAMS, image_size=SIZE, proprio_dim=PDIM, action_dim=ADIM)
    pol = Policy.from_checkpoint(ck, runtime="onnx", log=lambda s: None)
    folder = pol.backend.folder
    shutil.copytree(folder, tmp / "pristine")
    return Path(ck), folder, tmp / "pristine"


@pytest.fixture
def exports(monkeypatch, first):
    """Counts exports; each one copies the pristine export of the module's checkpoint (no tracing)."""
    calls = []

    def fake(model, meta, out, **kw):
        calls.append(Path(out))
        shutil.copytree(first[2], out)
        md = json.loads((Path(out) / "baku_export.json").read_text())
        md.pop("export_key", None)  # as export_onnx writes it: the cache adds the key
        (Path(out) / "baku_export.json").write_text(json.dumps(md))
        return Path(out)

    monkeypatch.setattr("baku.export.onnx_export.export_onnx", fake)
    return calls


def _load(ck, lines=None, runtime="onnx"):
    return Policy.from_checkpoint(ck, runtime=runtime, log=(lines.append if lines is not None else lambda s: None))


def test_second_start_loads_the_cached_export(first, exports):
    ck, folder, _ = first
    assert folder.parent == ck / "export" and len(folder.name) == 24
    md = json.loads((folder / "baku_export.json").read_text())
    assert md["export_key"] == folder.name
    pol = _load(ck)
    assert exports == [] and pol.backend.folder == folder and pol.runtime == "onnx"
    torch_pol = Policy.from_checkpoint(ck, runtime="torch")
    for t in range(3):
        assert np.abs(pol.act(_obs(t)) - torch_pol.act(_obs(t))).max() < 1e-5
    assert not [p for p in folder.parent.iterdir() if p.name.startswith(".")]  # no staging left behind


def test_tampered_graph_is_refused_and_rebuilt(first, exports):
    ck, folder, _ = first
    data = bytearray((folder / "model.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (folder / "model.onnx").write_bytes(bytes(data))
    lines: list[str] = []
    pol = _load(ck, lines)
    assert len(exports) == 1 and any("not used" in s and "sha256" in s for s in lines)
    assert pol.backend.folder == folder and (folder / "model.onnx").read_bytes() == (first[2] / "model.onnx").read_bytes()


@pytest.mark.parametrize("edit, why", [
    (lambda md: md.update(export_key="0" * 24), "another export key"),
    (lambda md: md.update(weights_sha256="f" * 64), "other weights"),
])
def test_stale_metadata_is_rebuilt_never_loaded(first, exports, edit, why):
    ck, folder, _ = first
    md = json.loads((folder / "baku_export.json").read_text())
    edit(md)
    (folder / "baku_export.json").write_text(json.dumps(md))
    lines: list[str] = []
    _load(ck, lines)
    assert len(exports) == 1 and any(why in s for s in lines)
    assert json.loads((folder / "baku_export.json").read_text())["export_key"] == folder.name


def test_a_graph_that_disagrees_with_the_weights_is_refused(first):
    """Hash and metadata intact but the graph is another network's: the parity check refuses it."""
    import torch

    from baku.export.runtime import ExportError
    from baku.export.select import _load_checked

    ck, folder, _ = first
    model = Policy.from_checkpoint(ck, runtime="torch").model
    assert _load_checked(folder, model, 0, 0).parity(model) < 1e-4
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.5)
    with pytest.raises(ExportError, match="differ from the PyTorch network"):
        _load_checked(folder, model, 0, 0)


def test_new_weights_get_a_new_export(first, tmp_path):
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    from baku.train.checkpoint import MODEL_FILE

    ck, folder, _ = first
    other = tmp_path / "ck"
    shutil.copytree(ck, other, ignore=shutil.ignore_patterns("export"))
    with safe_open(str(other / MODEL_FILE), "pt") as f:
        meta = f.metadata()
    tensors = {k: v + 0.01 if v.is_floating_point() else v for k, v in load_file(str(other / MODEL_FILE)).items()}
    save_file(tensors, str(other / MODEL_FILE), metadata=meta)  # retrained in place: same path, new weights
    (other / "export").mkdir()
    shutil.copytree(folder, other / "export" / folder.name)  # the old weights' export is there too
    pol = _load(other)
    assert pol.backend.folder.name != folder.name and pol.backend.folder.parent == other / "export"
    torch_pol = Policy.from_checkpoint(other, runtime="torch")
    assert np.abs(pol.act(_obs(5)) - torch_pol.act(_obs(5))).max() < 1e-5


def test_read_only_checkpoint_uses_the_user_cache(first, exports, tmp_path, monkeypatch):
    ck, folder, _ = first
    shutil.rmtree(ck / "export")
    monkeypatch.setattr(C, "_writable", lambda root: False)  # as a read-only folder (root ignores chmod)
    user = tmp_path / "user-cache"
    monkeypatch.setenv(C.ENV, str(user))
    pol = _load(ck)
    assert len(exports) == 1 and pol.backend.folder == user / folder.name
    assert (user.stat().st_mode & 0o777) == 0o700 and not (ck / "export" / folder.name).exists()
    assert all((f.stat().st_mode & 0o077) == 0 for f in pol.backend.folder.iterdir())
    _load(ck)
    assert len(exports) == 1  # found there the second time
    (pol.backend.folder / "model.onnx").chmod(0o666)  # writable by others: refused, rebuilt
    lines: list[str] = []
    _load(ck, lines)
    assert len(exports) == 2 and any("writable by group or others" in s for s in lines)


def test_user_cache_owned_by_nobody_safe_is_not_used(tmp_path, monkeypatch):
    bad = tmp_path / "shared"
    bad.mkdir(mode=0o777)
    bad.chmod(0o777)
    monkeypatch.setenv(C.ENV, str(bad))
    monkeypatch.setattr(C, "_private", None)
    with pytest.warns(UserWarning, match="not using export cache"):
        got = C.user_cache_dir()
    assert got != bad and (got.stat().st_mode & 0o777) == 0o700


def test_publish_keeps_the_export_another_process_published_first(tmp_path):
    entry = C.CacheEntry(tmp_path / "export" / ("a" * 24), "a" * 24, "w", False)

    def racing_export(out: Path) -> Path:
        out.mkdir()
        (out / "baku_export.json").write_text(json.dumps({"mine": True}))
        entry.folder.mkdir(parents=True)  # the other process renames its export into place meanwhile
        (entry.folder / "baku_export.json").write_text(json.dumps({"theirs": True}))
        return out

    assert C.write_export(entry, racing_export) == entry.folder
    assert json.loads((entry.folder / "baku_export.json").read_text()) == {"theirs": True}
    assert os.listdir(entry.folder.parent) == [entry.folder.name]  # the staging folder is gone


def test_cache_key_depends_on_weights_and_settings():
    base = C.cache_key("w1", C.ExportSettings())
    assert base == C.cache_key("w1", C.ExportSettings())
    assert len({base, C.cache_key("w2", C.ExportSettings()), C.cache_key("w1", C.ExportSettings(batch=1)),
                C.cache_key("w1", C.ExportSettings(deterministic=True)), C.cache_key("w1", C.ExportSettings(fuse=False))
                }) == 5
