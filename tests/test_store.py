"""The episodic store: round trip, validation of bad input, atomic writes, lazy bounded-memory reads, stats."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from baku.data import DatasetError, DatasetWriter, Episode, EpisodeStore


def _ep(T=10, A=3, cam=(8, 8), seed=0, instruction="open the drawer", task="drawer"):
    rng = np.random.default_rng(seed)
    return Episode(actions=rng.normal(size=(T, A)).astype(np.float32), instruction=instruction, task=task,
                   images={"front": rng.integers(0, 255, (T, *cam, 3), dtype=np.uint8)},
                   proprio=rng.normal(size=(T, 2)).astype(np.float32), meta={"seed": seed})


def test_round_trip_and_stats(tmp_path):
    eps = [_ep(T=5 + i, seed=i, task=f"t{i % 2}", instruction=f"do {i % 2}") for i in range(4)]
    with DatasetWriter(tmp_path / "d", meta={"fps": 10, "suite": "x"}) as w:
        for e in eps:
            w.add(e)
    s = EpisodeStore(tmp_path / "d")
    assert len(s) == 4 and s.cameras == ["front"] and s.info["fps"] == 10
    assert s.instructions == ["do 0", "do 1"] and s.tasks == ["t0", "t1"]
    for i, e in enumerate(eps):
        got = s.episode(i)
        np.testing.assert_array_equal(got.actions, e.actions)
        np.testing.assert_array_equal(got.images["front"], e.images["front"])
        np.testing.assert_array_equal(s.read(i, "actions", 2, 4), e.actions[2:4])
        assert got.meta == {"seed": i}
    allact = np.concatenate([e.actions for e in eps]).astype(np.float64)
    st = s.stats["actions"]
    np.testing.assert_allclose(st["min"], allact.min(0), rtol=1e-6)
    np.testing.assert_allclose(st["max"], allact.max(0), rtol=1e-6)
    np.testing.assert_allclose(st["mean"], allact.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st["std"], allact.std(0), rtol=1e-5)
    assert "images.front" not in s.stats


@pytest.mark.parametrize("mutate,needle", [
    (lambda e: setattr(e, "instruction", "  "), "'instruction' is empty"),
    (lambda e: setattr(e, "actions", e.actions[:-1]), "mismatched lengths"),
    (lambda e: e.images.__setitem__("front", e.images["front"].astype(np.float32)), "'images.front' has dtype"),
    (lambda e: e.actions.__setitem__((3, 1), np.nan), "'actions' contains NaN"),
    (lambda e: setattr(e, "proprio", np.full((10, 2), np.inf, np.float32)), "'proprio' contains NaN or inf"),
    (lambda e: setattr(e, "actions", np.zeros((10, 4), np.float32)), "'actions' action dimension differs"),
    (lambda e: setattr(e, "proprio", None), "'proprio' is missing"),
    (lambda e: e.images.__setitem__("side", e.images["front"]), "'images.side' is not in the dataset"),
])
def test_bad_episode_names_episode_and_key_and_damages_nothing(tmp_path, mutate, needle):
    w = DatasetWriter(tmp_path / "d")
    w.add(_ep(seed=0))
    bad = _ep(seed=1)
    mutate(bad)
    with pytest.raises(DatasetError, match="episode 1") as err:
        w.add(bad)
    assert needle in str(err.value)
    w.add(_ep(seed=2))
    w.close()
    s = EpisodeStore(tmp_path / "d")
    assert len(s) == 2
    np.testing.assert_array_equal(s.episode(1).actions, _ep(seed=2).actions)


WRITER = textwrap.dedent("""
    import sys, numpy as np
    from baku.data import DatasetWriter, Episode
    w = DatasetWriter(sys.argv[1])
    i = len(w)
    while True:
        T = 50
        w.add(Episode(actions=np.full((T, 2), i, np.float32), instruction="go", task="t",
                      images={"c": np.full((T, 64, 64, 3), i % 255, np.uint8)}))
        i += 1
""")


def _kill_after(path, partial, n):
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)])
    index = partial / "index.json"
    t0 = time.time()
    while time.time() - t0 < 60:
        if index.exists() and len(json.loads(index.read_text())["episodes"]) >= n:
            break
        time.sleep(0.01)
    time.sleep(0.013)  # land somewhere inside the next episode's write
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def test_killed_new_write_does_not_load_and_resumes(tmp_path):
    path = tmp_path / "d"
    _kill_after(path, tmp_path / "d.partial", 3)
    with pytest.raises(DatasetError, match="incomplete"):
        EpisodeStore(path)
    w = DatasetWriter(path)  # resumes the partial dataset
    n = len(w)
    assert n >= 3
    w.add(Episode(actions=np.zeros((50, 2), np.float32), instruction="go", task="t",
                  images={"c": np.zeros((50, 64, 64, 3), np.uint8)}))
    w.close()
    s = EpisodeStore(path)
    assert len(s) == n + 1
    for i in range(n):
        assert s.read(i, "actions")[0, 0] == i  # every committed episode is intact
    assert not list((path / "episodes").glob(".tmp-*"))


def test_killed_append_leaves_previous_dataset_valid(tmp_path):
    path = tmp_path / "d"
    with DatasetWriter(path) as w:
        w.add(Episode(actions=np.zeros((50, 2), np.float32), instruction="go", task="t",
                      images={"c": np.zeros((50, 64, 64, 3), np.uint8)}))
    _kill_after(path, path, 3)
    s = EpisodeStore(path)  # valid at every moment while appending
    assert len(s) >= 3
    for i in range(len(s)):
        assert s.read(i, "images.c").shape == (50, 64, 64, 3)


READER = textwrap.dedent("""
    import resource, sys, numpy as np
    from baku.data import EpisodeStore
    from baku.data.sampler import WindowSampler
    def vm():
        for line in open("/proc/self/status"):
            if line.startswith("VmSize"):
                return int(line.split()[1]) * 1024
    cap = vm() + int(sys.argv[2]) * 2**20
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    s = EpisodeStore(sys.argv[1])
    sampler = WindowSampler(s, history=2, chunk=10)
    seen = 0
    for step in range(int(sys.argv[3])):
        b = sampler.batch(step, 32)
        seen += b.images.nbytes
    print(seen, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
""")


def test_lazy_reading_under_memory_cap(tmp_path):
    """A dataset 4x larger than the address-space cap trains (samples) with bounded memory."""
    path = tmp_path / "big"
    frame = np.zeros((128, 128, 3), np.uint8)
    with DatasetWriter(path) as w:
        for i in range(20):
            T = 256
            w.add(Episode(actions=np.full((T, 4), i, np.float32), instruction=f"task {i % 4}", task=str(i % 4),
                          images={"c": np.broadcast_to(frame, (T, 128, 128, 3)).copy()}))
    size = sum(f.stat().st_size for f in path.rglob("*.npy"))
    cap_mb = 60
    assert size > 4 * cap_mb * 2**20
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", READER, str(path), str(cap_mb), "300"], capture_output=True,
                         text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    seen, _ = map(int, out.stdout.split())
    assert seen > size  # read more bytes than the cap allows to hold


def test_empty_dataset_is_refused(tmp_path):
    w = DatasetWriter(tmp_path / "d")
    with pytest.raises(DatasetError, match="no episodes"):
        w.close()
