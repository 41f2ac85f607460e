"""The kernel cache loads only a library that is the user's own, private, and intact (baku.kernels.cache).

A fake compiler (a shell script writing known bytes) stands in for gcc, so these tests run in
milliseconds and need no C toolchain; another user is simulated by changing the uid baku compares to."""

from __future__ import annotations

import os
import stat
import warnings

import pytest

from baku import kernels
from baku.kernels import cache


@pytest.fixture
def fake_cc(tmp_path, monkeypatch):
    """A 'compiler' that writes b'OBJ' to its -o file when called with -c (the units, compiled side by side)
    and b'LIB <n>' when linking, counting its builds (links) in tmp_path/builds."""
    cc = tmp_path / "fakecc"
    cc.write_text('#!/bin/sh\n[ "$1" = --version ] && { echo fakecc 1.0; exit 0; }\n'
                  'c=0; for a in "$@"; do [ "$a" = -c ] && c=1; done\n'
                  'while [ $# -gt 0 ]; do [ "$1" = -o ] && out="$2"; shift; done\n'
                  '[ $c = 1 ] && { printf OBJ > "$out"; exit 0; }\n'
                  f'n=$(cat {tmp_path}/builds 2>/dev/null || echo 0); n=$((n+1)); echo $n > {tmp_path}/builds\n'
                  'printf "LIB $n" > "$out"\n')
    cc.chmod(0o755)
    monkeypatch.setattr(cache, "_private", None)
    monkeypatch.delenv("BAKU_KERNEL_CFLAGS", raising=False)
    return str(cc)


def _builds(tmp_path) -> int:
    return int((tmp_path / "builds").read_text())


def test_cache_dir_is_created_private_and_reused(tmp_path, monkeypatch, fake_cc):
    monkeypatch.setenv("BAKU_KERNEL_CACHE", str(tmp_path / "k"))
    lib = kernels._build(fake_cc)
    assert lib.parent == tmp_path / "k" and stat.S_IMODE(lib.parent.stat().st_mode) == 0o700
    assert stat.S_IMODE(lib.stat().st_mode) & 0o022 == 0
    assert cache.sidecar(lib).read_text().strip() == cache.sha256(lib)
    assert kernels._build(fake_cc) == lib and _builds(tmp_path) == 1  # verified, loaded, not rebuilt


def test_group_or_other_writable_dir_is_refused(tmp_path, monkeypatch, fake_cc):
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    monkeypatch.setenv("BAKU_KERNEL_CACHE", str(shared))
    with pytest.warns(UserWarning, match="writable by group or others"):
        lib = kernels._build(fake_cc)
    assert lib.parent != shared and not list(shared.iterdir())  # built elsewhere, nothing written there
    assert stat.S_IMODE(lib.parent.stat().st_mode) == 0o700  # the fresh mkdtemp folder


def test_dir_owned_by_another_user_is_refused(tmp_path, monkeypatch, fake_cc):
    monkeypatch.setenv("BAKU_KERNEL_CACHE", str(tmp_path / "k"))
    kernels._build(fake_cc)
    monkeypatch.setattr(os, "getuid", lambda: os.stat(tmp_path).st_uid + 1)  # now the folder is "theirs"
    with pytest.warns(UserWarning, match="owned by uid"):
        assert cache.library_dir() != tmp_path / "k"


def test_planted_temp_dir_is_not_used(tmp_path, monkeypatch, fake_cc):
    """Read-only home: the fallback <tmp>/baku-kernels-<uid>. If someone else made it first (here: world
    writable, with a library under the name baku would load), it is refused and nothing in it is loaded."""
    monkeypatch.delenv("BAKU_KERNEL_CACHE", raising=False)
    (tmp_path / "notadir").write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "notadir"))  # mkdir under a file fails, even as root
    monkeypatch.setattr(cache.tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    lib = kernels._build(fake_cc)  # first: the fallback is created by us, private
    assert lib.parent == tmp_path / "tmp" / f"baku-kernels-{os.getuid()}"
    assert stat.S_IMODE(lib.parent.stat().st_mode) == 0o700

    lib.parent.chmod(0o777)  # as if another user had made it
    lib.write_bytes(b"EVIL")
    cache.sidecar(lib).write_text(cache.sha256(lib))  # a matching sidecar proves nothing in their folder
    with pytest.warns(UserWarning, match="not using kernel cache"):
        other = kernels._build(fake_cc)
    assert other.parent != lib.parent and other.read_bytes() != b"EVIL"


def test_tampered_library_is_rebuilt_not_loaded(tmp_path, monkeypatch, fake_cc):
    monkeypatch.setenv("BAKU_KERNEL_CACHE", str(tmp_path / "k"))
    lib = kernels._build(fake_cc)
    assert lib.read_bytes() == b"LIB 1"
    lib.write_bytes(b"LIB 1 but truncated or tampered")
    with pytest.warns(UserWarning, match="does not match the sha256"):
        assert kernels._build(fake_cc) == lib
    assert lib.read_bytes() == b"LIB 2" and _builds(tmp_path) == 2
    cache.sidecar(lib).unlink()  # no hash recorded (an older baku's cache): rebuilt, quietly
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        kernels._build(fake_cc)
    assert _builds(tmp_path) == 3


def test_library_not_ours_or_a_symlink_is_rebuilt(tmp_path, monkeypatch, fake_cc):
    monkeypatch.setenv("BAKU_KERNEL_CACHE", str(tmp_path / "k"))
    lib = kernels._build(fake_cc)
    lib.chmod(0o777)
    with pytest.warns(UserWarning, match="writable by group or others"):
        kernels._build(fake_cc)
    assert stat.S_IMODE(lib.stat().st_mode) & 0o022 == 0 and _builds(tmp_path) == 2
    target = tmp_path / "elsewhere.so"
    target.write_bytes(lib.read_bytes())
    lib.unlink()
    lib.symlink_to(target)
    with pytest.warns(UserWarning, match="symbolic link"):
        kernels._build(fake_cc)
    assert not lib.is_symlink() and _builds(tmp_path) == 3


def test_cache_is_keyed_on_cpu_flags_and_extra_cflags(tmp_path, monkeypatch, fake_cc):
    """A cache copied from a machine with avx512_bf16 is not loaded on one without it."""
    monkeypatch.setenv("BAKU_KERNEL_CACHE", str(tmp_path / "k"))
    monkeypatch.setattr(kernels, "_cpu_key", lambda: "flags : avx512f avx512_bf16 amx_bf16")
    with_bf16 = kernels._build(fake_cc)
    monkeypatch.setattr(kernels, "_cpu_key", lambda: "flags : avx512f")
    without = kernels._build(fake_cc)
    monkeypatch.setenv("BAKU_KERNEL_CFLAGS", "-mno-avx512bf16")
    assert len({with_bf16, without, kernels._build(fake_cc)}) == 3 and _builds(tmp_path) == 3
