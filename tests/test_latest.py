"""``runs/latest`` points at the newest run after each ``baku train``; commands that take a run take it."""

from __future__ import annotations

import os
from pathlib import Path

from baku.cli import main
from baku.train import latest
from baku.train.checkpoint import resolve

from conftest import TINY


def _train(data, out, name, *extra):
    assert main(["train", "tiny", f"data.path={data}", f"train.out_dir={out}", f"train.run_name={name}",
                 "train.steps=2", "train.save_every=2", *TINY, *extra]) == 0


def test_latest_points_at_the_newest_run_and_commands_take_it(tmp_path, capsys):
    data = tmp_path / "toy"
    assert main(["synth", str(data), "--episodes-per-task", "2"]) == 0
    runs = tmp_path / "runs"
    _train(data, runs, "first")
    assert (runs / "latest").is_symlink() and os.readlink(runs / "latest") == "first"  # relative: folder can move
    _train(data, runs, "second")
    assert os.readlink(runs / "latest") == "second" and latest.newest(runs) == runs / "second"
    assert resolve(runs / "latest") == runs / "second" / "checkpoints" / "step_00000002"
    capsys.readouterr()
    assert main(["info", str(runs / "latest")]) == 0
    assert "step 2" in capsys.readouterr().out
    # --resume runs/latest continues the run it points at, under that run's own name
    assert main(["train", "--resume", str(runs / "latest"), "train.steps=4", *TINY]) == 0
    assert f"run directory: {runs / 'second'}" in capsys.readouterr().out
    assert resolve(runs / "latest").name == "step_00000004" and os.readlink(runs / "latest") == "second"
    assert sorted(p.name for p in runs.iterdir()) == ["first", "latest", "second"]  # no temporary left


def test_pointer_file_where_there_are_no_symlinks(tmp_path, monkeypatch):
    for name in ("a", "b"):
        (tmp_path / name / "checkpoints").mkdir(parents=True)
    monkeypatch.setattr(os, "symlink", lambda *a, **k: (_ for _ in ()).throw(OSError("no symlinks")))
    latest.update(tmp_path / "a")
    latest.update(tmp_path / "b")
    link = tmp_path / "latest"
    assert link.is_file() and not link.is_symlink() and link.read_text().strip() == "b"
    assert latest.follow(link) == tmp_path / "b" and latest.newest(tmp_path) == tmp_path / "b"
    assert latest.follow(tmp_path / "a") == tmp_path / "a"  # anything else passes through
    assert latest.newest(tmp_path / "nothing") is None
    assert Path(tmp_path / "latest").read_text() == "b\n"
