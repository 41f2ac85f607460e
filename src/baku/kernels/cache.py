"""Where the compiled kernel library is kept, and what is checked before it is loaded.

A shared library is code: whoever can write the file the process ``dlopen``\\s runs code as the user.
The cache folder is therefore only used when it is the user's own and nobody else can write to it:

- ``$BAKU_KERNEL_CACHE``, else ``$XDG_CACHE_HOME/baku/kernels`` (``~/.cache/baku/kernels``), created
  with mode 0700. Where that cannot be created (read-only home), ``<tmp>/baku-kernels-<uid>``, also
  created 0700.
- A folder (or a library in it) that is a symlink, owned by another user, or writable by group or
  others is refused with a warning. The library is then built into a fresh private folder
  (``tempfile.mkdtemp``, removed at exit), once per process. A predictable name in ``/tmp`` that
  another local user created first is the case this guards against.
- The library's sha256 is written to a sidecar (``<name>.so.sha256``) when it is built, and checked
  before every load; a missing sidecar or a mismatch means "rebuild", not "load". The sidecar lives in
  the same folder, so it proves nothing against someone who can write there (the ownership and
  permission checks are the defence); it catches truncated or corrupted files (a full disk, a killed
  build, a copy gone wrong).
- The file name carries a hash of the sources, the compiler flags, the compiler and the CPU's flags,
  so a library built for another CPU (one with avx512_bf16, say) is never loaded on this one.
"""

from __future__ import annotations

import atexit
import hashlib
import os
import shutil
import stat
import tempfile
import warnings
from pathlib import Path

_private: Path | None = None  # this process's mkdtemp fallback, once made


def default_dir() -> Path:
    if os.environ.get("BAKU_KERNEL_CACHE"):
        return Path(os.environ["BAKU_KERNEL_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "baku" / "kernels"


def temp_dir() -> Path:
    return Path(tempfile.gettempdir()) / f"baku-kernels-{os.getuid()}"


def unsafe_reason(path: Path, want_dir: bool) -> str | None:
    """Why ``path`` must not be trusted (None if it may be): not ours, writable by others, a symlink."""
    try:
        st = os.lstat(path)
    except OSError as e:
        return f"cannot stat it ({e.strerror})"
    if stat.S_ISLNK(st.st_mode):
        return "it is a symbolic link"
    if want_dir and not stat.S_ISDIR(st.st_mode):
        return "it is not a directory"
    if not want_dir and not stat.S_ISREG(st.st_mode):
        return "it is not a regular file"
    if st.st_uid != os.getuid():
        return f"it is owned by uid {st.st_uid}, not by this user (uid {os.getuid()})"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"it is writable by group or others (mode {stat.S_IMODE(st.st_mode):o})"
    return None


def _make(path: Path) -> Path:
    path.mkdir(mode=0o700, parents=True, exist_ok=True)  # the mode applies to the last folder only
    return path


def _fresh_private() -> Path:
    global _private
    if _private is None:
        _private = Path(tempfile.mkdtemp(prefix="baku-kernels-"))  # mode 0700, a name nobody can predict
        atexit.register(shutil.rmtree, _private, True)
    return _private


def library_dir() -> Path:
    """A folder only this user can write: the cache, the temp-dir fallback, or a fresh private one."""
    for path in (default_dir(), temp_dir()):
        try:
            _make(path)
        except OSError:
            continue  # read-only home, say: try the next
        reason = unsafe_reason(path, want_dir=True)
        if reason is None:
            return path
        warnings.warn(f"baku: not using kernel cache {path}: {reason}; building into a private "
                      "temporary folder instead (fix the folder's owner/mode, or set BAKU_KERNEL_CACHE)",
                      stacklevel=3)
        break  # a refused folder is not silently replaced by the predictable /tmp one
    return _fresh_private()


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sidecar(lib: Path) -> Path:
    return lib.with_name(lib.name + ".sha256")


def verified(lib: Path) -> bool:
    """True if ``lib`` may be loaded: ours, not writable by others, and its bytes match the sidecar's hash.
    A present but bad library gets a warning (it is rebuilt)."""
    if not os.path.lexists(lib):
        return False
    reason = unsafe_reason(lib, want_dir=False)
    if reason is None:
        try:
            recorded = sidecar(lib).read_text().strip()
        except OSError:
            return False  # no hash recorded (a build interrupted, or by a baku before the sidecar): rebuild
        if recorded == sha256(lib):
            return True
        reason = "its content does not match the sha256 recorded when it was built"
    warnings.warn(f"baku: not loading {lib}: {reason}; rebuilding it", stacklevel=3)
    return False


def publish(tmp: Path, lib: Path) -> None:
    """Move a freshly built library ``tmp`` to ``lib`` with its sidecar: private mode, hash first, then
    an atomic rename, so a reader sees either no library or a complete one with its hash."""
    os.chmod(tmp, 0o700)  # whatever the umask: a group-writable library would be refused next time
    digest = sha256(tmp)
    fd, side = tempfile.mkstemp(suffix=".sha256", dir=lib.parent)
    with os.fdopen(fd, "w") as f:
        f.write(digest + "\n")
    os.replace(side, sidecar(lib))
    os.replace(tmp, lib)
