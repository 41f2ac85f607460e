"""How baku was installed, and the install command for an extra that matches it.

baku is published as the distribution ``baku-policy`` (the package index's ``baku`` is an unrelated
project); it is imported as ``baku`` and run as ``baku``. Its torch-free client, ``clients/python`` in
the repository, is the distribution ``baku-policy-client``, imported as ``baku_client``.

``install_hint("libero")`` is the command that adds an extra to *this* installation:

- an editable install of a source checkout (``pip install -e .``): ``pip install -e ".[libero]"``
  (the checkout's path instead of ``.`` when the current folder is not the checkout);
- a source checkout imported without being installed: the same command, from the checkout;
- an install from a local folder (not editable): ``pip install "PATH[libero]"``;
- a wheel (from the index or a file): ``pip install 'baku-policy[libero]==VERSION'``, which keeps the
  installed version and only adds the extra's packages.

Only the standard library is imported here: error messages use it before anything heavy is loaded.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from urllib.parse import unquote, urlparse

DIST = "baku-policy"
CLIENT_DIST = "baku-policy-client"


def _checkout() -> Path | None:
    """The source checkout this ``baku`` package was imported from (``src/baku`` under a pyproject.toml)."""
    root = Path(__file__).resolve().parents[2]
    return root if (root / "pyproject.toml").is_file() and (root / "src" / "baku").is_dir() else None


def installation() -> tuple[str, str]:
    """(kind, where): ``("editable", PATH)``, ``("folder", PATH)``, ``("wheel", VERSION)`` or
    ``("checkout", PATH)`` (imported from a source tree that pip did not install)."""
    from importlib import metadata

    try:
        dist = metadata.distribution(DIST)
    except metadata.PackageNotFoundError:
        root = _checkout()
        return ("checkout", str(root)) if root else ("wheel", "")
    try:
        direct = json.loads(dist.read_text("direct_url.json") or "null")
    except (OSError, ValueError):
        direct = None
    if isinstance(direct, dict) and "dir_info" in direct:
        url = urlparse(direct.get("url", ""))
        path = unquote(url.path) if url.scheme == "file" else ""
        if path and Path(path).is_dir():
            return ("editable" if direct["dir_info"].get("editable") else "folder", path)
    return ("wheel", dist.version)


def _here(path: str) -> str:
    """``.`` when ``path`` is the current folder, else ``path`` itself."""
    try:
        return "." if Path(path).resolve() == Path(os.getcwd()).resolve() else path
    except OSError:
        return path


def install_hint(extra: str | None = None) -> str:
    """The pip command that installs ``extra`` (or baku itself, for ``None``) for this installation."""
    kind, where = installation()
    suffix = f"[{extra}]" if extra else ""
    if kind in ("editable", "checkout"):
        return f'pip install -e "{_here(where)}{suffix}"'
    if kind == "folder":
        return f'pip install "{_here(where)}{suffix}"'
    pin = f"=={where}" if where else ""
    return f"pip install '{DIST}{suffix}{pin}'"


def client_hint(extra: str | None = None) -> str:
    """The pip command that installs the client package (``baku_client``) beside this baku."""
    kind, where = installation()
    suffix = f"[{extra}]" if extra else ""
    if kind in ("editable", "checkout", "folder"):
        client = Path(where) / "clients" / "python"
        if client.is_dir():
            return f'pip install -e "{"clients/python" if _here(where) == "." else client}{suffix}"'
    return f"pip install '{CLIENT_DIST}{suffix}'"
