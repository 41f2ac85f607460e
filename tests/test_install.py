"""The documented installs, into scratch virtual environments, offline, from a copy of this tree.

- the published form: wheels of ``baku-policy`` and ``baku-policy-client``, installed side by side, with
  baku's declared requirement on the client met (``pip check``);
- a source checkout: ``pip install -e clients/python -e ".[lerobot]"`` in one command (README's form).

Each venv sees the test environment's packages (torch and the rest) through a ``.pth`` line, so pip only
installs the two distributions and nothing is downloaded. Then each imports what it promises: ``baku``
and ``baku_client``, the modules that need the client (export, serve protocol), the ``baku`` command,
and ``baku.install_hint`` naming the right command for the way it was installed.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from baku.install import CLIENT_DIST, DIST, install_hint, installation

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1", "PIP_NO_INDEX": "1"}
PROMISES = r"""
import importlib.metadata as m, json, sys
import baku, baku_client, baku_client.runner, baku.serve.protocol, baku.export.runtime, baku.cli
import baku.install as bi
print(json.dumps({"baku": baku.__file__, "client": baku_client.__file__, "kind": bi.installation()[0],
                  "hint": baku.install_hint("libero"), "client_hint": bi.client_hint(),
                  "requires": m.requires("baku-policy"), "version": m.version("baku-policy-client")}))
"""


def _copy_tree(dst: Path) -> Path:
    """The files a build reads (pyproject, README, src, clients/python), without build leftovers."""
    skip = shutil.ignore_patterns("__pycache__", "*.egg-info", "build", "*.pyc")
    dst.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, dst / name)
    shutil.copytree(ROOT / "src", dst / "src", ignore=skip)
    shutil.copytree(ROOT / "clients" / "python", dst / "clients" / "python", ignore=skip)
    return dst


def _venv(path: Path) -> Path:
    """A venv without pip of its own whose path ends with this environment's site-packages."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(path)], check=True, timeout=60)
    py = path / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    Path(site, "outer.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return py


def _pip(py: Path, *args: str, cwd: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", *args], cwd=cwd,
                       env=ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]


def _promises(py: Path, cwd: Path) -> dict:
    r = subprocess.run([str(py), "-c", PROMISES], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    cli = subprocess.run([str(py.parent / "baku"), "--help"], env=ENV, capture_output=True, text=True, timeout=60)
    assert cli.returncode == 0 and "train" in cli.stdout, cli.stderr[-2000:]
    assert any(req.startswith(CLIENT_DIST) for req in out["requires"]), out["requires"]
    return out


@pytest.mark.timeout(240)
def test_wheels_and_a_source_checkout_install_offline_and_import(tmp_path):
    pytest.importorskip("setuptools")
    tree = _copy_tree(tmp_path / "tree")
    wheels = tmp_path / "wheels"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                        str(wheels), "./tree", "./tree/clients/python"], cwd=tmp_path, env=ENV,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert {p.name.split("-")[0] for p in wheels.glob("*.whl")} == {"baku_policy", "baku_policy_client"}

    # Published: the two wheels, and baku's declared requirement on the client met (pip check). The wheels are
    # named as files: the test environment's own baku-policy, seen through the .pth, would satisfy the name.
    py = _venv(tmp_path / "wheel-env")
    _pip(py, "--no-deps", "--force-reinstall", *map(str, sorted(wheels.glob("*.whl"))), cwd=tmp_path)
    check = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "check"], env=ENV,
                           capture_output=True, text=True, timeout=120)
    assert "baku-policy" not in check.stdout + check.stderr, check.stdout[-2000:]
    out = _promises(py, cwd=tmp_path)
    assert out["kind"] == "wheel" and str(tmp_path / "wheel-env") in out["baku"]
    assert str(tmp_path / "wheel-env") in out["client"]
    assert out["hint"] == f"pip install '{DIST}[libero]==0.1.0'"
    assert out["client_hint"] == f"pip install '{CLIENT_DIST}'"

    # Source checkout, README's by-hand form: both folders in one pip command.
    py = _venv(tmp_path / "edit-env")
    _pip(py, "--no-build-isolation", "-e", "clients/python", "-e", ".[lerobot]", cwd=tree)
    out = _promises(py, cwd=tree)
    assert out["kind"] == "editable" and out["baku"] == str(tree / "src" / "baku" / "__init__.py")
    assert out["client"] == str(tree / "clients" / "python" / "baku_client" / "__init__.py")
    assert out["hint"] == 'pip install -e ".[libero]"'  # run from the checkout
    assert out["client_hint"] == 'pip install -e "clients/python"'
    out = _promises(py, cwd=tmp_path)  # elsewhere: the checkout's path
    assert out["hint"] == f'pip install -e "{tree}[libero]"'


def test_install_hint_follows_the_installation(monkeypatch, tmp_path):
    import baku
    import baku.install as bi

    assert baku.install_hint is install_hint
    monkeypatch.chdir(tmp_path)
    for kind, where, want in [("editable", str(tmp_path), 'pip install -e ".[onnx]"'),
                              ("checkout", "/src/baku-checkout", 'pip install -e "/src/baku-checkout[onnx]"'),
                              ("folder", "/src/baku-copy", 'pip install "/src/baku-copy[onnx]"'),
                              ("wheel", "0.1.0", "pip install 'baku-policy[onnx]==0.1.0'"),
                              ("wheel", "", "pip install 'baku-policy[onnx]'")]:
        monkeypatch.setattr(bi, "installation", lambda kind=kind, where=where: (kind, where))
        assert install_hint("onnx") == want
    assert install_hint() == "pip install 'baku-policy'"
    monkeypatch.undo()
    assert installation()[0] in ("editable", "checkout", "folder", "wheel")
