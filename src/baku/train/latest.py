"""``OUT_DIR/latest``: the newest run of an output folder (``runs/latest`` by default).

Every ``baku train`` points it at its run when the run starts (a resumed run too), so commands that
take a run folder can be given ``runs/latest`` instead of a name or a glob. It is a relative symlink
(``latest -> tiny-20261213-120000``); where the file system has no symlinks it is a small text file
holding the run's folder name, which :func:`follow` reads.
"""

from __future__ import annotations

import os
from pathlib import Path

NAME = "latest"


def update(run_dir: str | os.PathLike) -> Path:
    """Point ``run_dir``'s sibling ``latest`` at ``run_dir`` (atomically: a reader sees the old or the new)."""
    run_dir = Path(run_dir)
    link = run_dir.parent / NAME
    if run_dir.name == NAME:
        return link
    tmp = run_dir.parent / f".{NAME}.{os.getpid()}"
    try:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        try:
            os.symlink(run_dir.name, tmp, target_is_directory=True)
        except (OSError, NotImplementedError):  # no symlinks here: a pointer file
            tmp.write_text(run_dir.name + "\n")
        if link.is_dir() and not link.is_symlink():
            raise OSError(f"{link} is a folder, not baku's pointer to the newest run")
        os.replace(tmp, link)
    except OSError as e:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        print(f"note: could not update {link} ({e})", flush=True)
    return link


def follow(path: str | os.PathLike) -> Path:
    """``path``, or the run folder it names when it is a ``latest`` pointer (symlink or pointer file), so a
    run is written to and reported under its own name."""
    p = Path(path)
    if p.name != NAME:
        return p
    if p.is_symlink():
        target = os.readlink(p)
        return p.parent / target if not os.path.isabs(target) else Path(target)
    if p.is_file():
        target = p.read_text().strip()
        if target and "/" not in target and (p.parent / target).is_dir():
            return p.parent / target
    return p


def newest(out_dir: str | os.PathLike) -> Path | None:
    """The run ``OUT_DIR/latest`` points at, or None when there is none."""
    p = follow(Path(out_dir) / NAME)
    return p if p.name != NAME and p.is_dir() else None
