"""LeRobot v3.0: import a folder written by an independent minimal writer (PNG and mp4 features),
round trips baku -> LeRobot -> baku (PNG exact, video within codec error and frame-aligned),
resume, and bad input."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from baku.data import DatasetError, DatasetWriter, Episode, EpisodeStore  # noqa: E402
from baku.data.formats.lerobot import LeRobotOptions, import_lerobot  # noqa: E402
from baku.data.formats.lerobot_export import export_lerobot  # noqa: E402

FPS = 10
TASKS = ["push the T into the target", "stack the red cube"]


def frames(T: int, size: int = 16, seed: int = 0) -> np.ndarray:
    """Frames that differ strongly from one step to the next (brightness 20 apart) plus a gradient."""
    rng = np.random.default_rng(seed)
    level = (np.arange(T) * 20 + 30)[:, None, None, None]
    grad = np.linspace(0, 40, size)[None, :, None, None]
    return np.clip(level + grad + rng.integers(0, 3, (T, size, size, 3)), 0, 255).astype(np.uint8)


def png(frame: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


def write_lerobot_v3(root, lengths=(5, 4, 6), video=False):
    """A LeRobot v3.0 folder in the documented layout, written without baku's exporter."""
    rng = np.random.default_rng(0)
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    feats = {"action": {"dtype": "float32", "shape": [3], "names": ["x", "y", "grip"]},
             "observation.state": {"dtype": "float32", "shape": [4], "names": None},
             "observation.images.top": {"dtype": "image", "shape": [16, 16, 3], "names": ["height", "width", "channels"]}}
    if video:
        feats["observation.images.wrist"] = {"dtype": "video", "shape": [16, 16, 3],
                                             "names": ["height", "width", "channels"]}
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        feats[k] = {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
    info = {"codebase_version": "v3.0", "robot_type": "so100", "fps": FPS, "total_episodes": len(lengths),
            "total_frames": sum(lengths), "chunks_size": 1000, "features": feats,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4" if video else None}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    pq.write_table(pa.table({"task": TASKS, "task_index": [0, 1]}), root / "meta" / "tasks.parquet")
    rows, eps, truth, start = [], [], [], 0
    for e, T in enumerate(lengths):
        act, st = rng.normal(size=(T, 3)).astype(np.float32), rng.normal(size=(T, 4)).astype(np.float32)
        top, wrist = frames(T, seed=e), frames(T, seed=100 + e)
        truth.append({"actions": act, "proprio": st, "top": top, "wrist": wrist, "task": TASKS[e % 2]})
        for t in range(T):
            rows.append({"action": act[t].tolist(), "observation.state": st[t].tolist(),
                         "observation.images.top": {"bytes": png(top[t]), "path": f"frame_{t:06d}.png"},
                         "timestamp": t / FPS, "frame_index": t, "episode_index": e, "index": start + t,
                         "task_index": e % 2})
        ep = {"episode_index": e, "tasks": [TASKS[e % 2]], "length": T, "data/chunk_index": 0,
              "data/file_index": 0, "dataset_from_index": start, "dataset_to_index": start + T,
              "stats/action/mean": act.mean(0).tolist()}
        if video:
            ep.update({"videos/observation.images.wrist/chunk_index": 0,
                       "videos/observation.images.wrist/file_index": 0,
                       "videos/observation.images.wrist/from_timestamp": start / FPS,
                       "videos/observation.images.wrist/to_timestamp": (start + T) / FPS})
        eps.append(ep)
        start += T
    pq.write_table(pa.Table.from_pylist(rows), root / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.Table.from_pylist(eps), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    if video:
        iio = pytest.importorskip("imageio_ffmpeg")
        path = root / "videos" / "observation.images.wrist" / "chunk-000" / "file-000.mp4"
        path.parent.mkdir(parents=True)
        w = iio.write_frames(str(path), (16, 16), fps=FPS, codec="libx264", pix_fmt_out="yuv420p",
                             output_params=["-g", "2", "-crf", "18"], macro_block_size=1, quality=None,
                             ffmpeg_log_level="error")
        w.send(None)
        for tr in truth:
            for f in tr["wrist"]:
                w.send(np.ascontiguousarray(f))
        w.close()
    return truth


def assert_video_close(got: np.ndarray, want: np.ndarray, tol: float = 6.0) -> None:
    """Lossy codec: close to the right frame, and clearly closer to it than to its neighbours."""
    err = np.abs(got.astype(int) - want.astype(int)).mean(axis=(1, 2, 3))
    assert err.max() < tol, err
    shifted = np.abs(got[1:].astype(int) - want[:-1].astype(int)).mean()
    assert shifted > 3 * tol


def test_import_v3_png_and_video(tmp_path):
    truth = write_lerobot_v3(tmp_path / "lr", video=True)
    summary = import_lerobot(tmp_path / "lr", tmp_path / "out", LeRobotOptions(progress=False))
    assert summary["written"] == 3
    s = EpisodeStore(tmp_path / "out")
    assert s.cameras == ["top", "wrist"] and s.dim("proprio") == 4 and s.dim("actions") == 3
    assert s.info["fps"] == FPS and s.info["action_meaning"] == ["x", "y", "grip"]
    assert s.instructions == TASKS
    for i, t in enumerate(truth):
        ep = s.episode(i)
        assert ep.instruction == t["task"] and ep.meta["source_demo"] == i
        np.testing.assert_array_equal(ep.actions, t["actions"])
        np.testing.assert_array_equal(ep.proprio, t["proprio"])
        np.testing.assert_array_equal(ep.images["top"], t["top"])  # PNG: exact
        assert_video_close(ep.images["wrist"], t["wrist"])  # episode i starts mid-file: offsets honoured


def test_import_options_and_resume(tmp_path, monkeypatch):
    write_lerobot_v3(tmp_path / "lr")
    import baku.data.store as store

    real_add = store.DatasetWriter.add
    calls = {"n": 0}

    def flaky(self, ep):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real_add(self, ep)

    opts = LeRobotOptions(cameras={"observation.images.top": "front"}, proprio=[], flip="vertical", image_size=8,
                          progress=False)
    monkeypatch.setattr(store.DatasetWriter, "add", flaky)
    with pytest.raises(KeyboardInterrupt):
        import_lerobot(tmp_path / "lr", tmp_path / "out", opts)
    monkeypatch.setattr(store.DatasetWriter, "add", real_add)
    summary = import_lerobot(tmp_path / "lr", tmp_path / "out", opts)
    assert summary == {"out": str(tmp_path / "out"), "written": 2, "skipped": 1, "episodes": 3}
    s = EpisodeStore(tmp_path / "out")
    assert [e["meta"]["source_demo"] for e in s.episodes] == [0, 1, 2]
    assert s.cameras == ["front"] and "proprio" not in s.keys and s.keys["images.front"]["shape"] == [8, 8, 3]
    img = s.read(0, "images.front")
    assert img[:, 0].mean() > img[:, -1].mean()  # the gradient grows downwards in the source: flipped


def test_round_trip_png_exact(tmp_path):
    rng = np.random.default_rng(3)
    src = tmp_path / "baku"
    with DatasetWriter(src, meta={"fps": 15, "action_meaning": ["a", "b"]}) as w:
        for i in range(3):
            T = 4 + i
            w.add(Episode(actions=rng.normal(size=(T, 2)).astype(np.float32), instruction=TASKS[i % 2],
                          images={"front": frames(T, seed=i), "wrist": frames(T, seed=9 + i)},
                          proprio=rng.normal(size=(T, 5)).astype(np.float32),
                          state=rng.normal(size=(T, 6)).astype(np.float32)))
    export_lerobot(src, tmp_path / "lr", image_format="png", progress_bar=False)
    with pytest.raises(DatasetError, match="already exists"):
        export_lerobot(src, tmp_path / "lr")
    info = json.loads((tmp_path / "lr" / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 15 and info["total_frames"] == 15
    assert info["features"]["observation.images.front"]["dtype"] == "image" and info["video_path"] is None
    assert info["features"]["action"]["names"] == ["a", "b"]
    data = pq.read_table(tmp_path / "lr" / "data" / "chunk-000" / "file-000.parquet")
    assert data.column("index").to_pylist() == list(range(15))
    assert data.schema.field("action").type == pa.list_(pa.float32(), 2)
    tasks = pq.read_table(tmp_path / "lr" / "meta" / "tasks.parquet").to_pydict()
    assert tasks == {"task_index": [0, 1], "task": TASKS}
    eps = pq.read_table(tmp_path / "lr" / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in eps] == [(0, 4), (4, 9), (9, 15)]
    stats = json.loads((tmp_path / "lr" / "meta" / "stats.json").read_text())
    assert np.array(stats["observation.images.front"]["mean"]).shape == (3, 1, 1) and "q01" in stats["action"]
    allf = np.concatenate([frames(4 + i, seed=i) for i in range(3)]).reshape(-1, 3) / 255.0
    np.testing.assert_allclose(np.ravel(stats["observation.images.front"]["mean"]), allf.mean(0), rtol=1e-9)
    np.testing.assert_allclose(np.ravel(stats["observation.images.front"]["std"]), allf.std(0), rtol=1e-6)
    np.testing.assert_allclose(np.ravel(stats["observation.images.front"]["max"]), allf.max(0))
    import_lerobot(tmp_path / "lr", tmp_path / "back", LeRobotOptions(progress=False))
    export_lerobot(src, tmp_path / "lr_split", image_format="png", data_file_mb=1e-3)  # a data file per episode
    assert len(list((tmp_path / "lr_split" / "data" / "chunk-000").glob("file-*.parquet"))) == 3
    import_lerobot(tmp_path / "lr_split", tmp_path / "back_split", LeRobotOptions(progress=False))
    assert [e["meta"]["source_file"] for e in EpisodeStore(tmp_path / "back_split").episodes] == [
        f"data/chunk-000/file-{i:03d}.parquet" for i in range(3)]
    a, b = EpisodeStore(src), EpisodeStore(tmp_path / "back")
    assert b.cameras == a.cameras and b.instructions == a.instructions and b.info["fps"] == 15
    for i in range(3):
        x, y = a.episode(i), b.episode(i)
        for key in ("actions", "proprio", "state"):
            np.testing.assert_array_equal(getattr(x, key), getattr(y, key))
        for cam in x.images:
            np.testing.assert_array_equal(x.images[cam], y.images[cam])


def test_round_trip_video(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    src = tmp_path / "baku"
    with DatasetWriter(src, meta={"fps": 10}) as w:
        for i in range(2):
            w.add(Episode(actions=np.zeros((6, 2), np.float32), instruction="go", images={"cam": frames(6, seed=i)}))
    export_lerobot(src, tmp_path / "lr", image_format="video", progress_bar=False)
    assert (tmp_path / "lr" / "videos" / "observation.images.cam" / "chunk-000" / "file-000.mp4").exists()
    eps = pq.read_table(tmp_path / "lr" / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["videos/observation.images.cam/from_timestamp"] for e in eps] == [0.0, 0.6]
    import_lerobot(tmp_path / "lr", tmp_path / "back", LeRobotOptions(progress=False))
    for i in range(2):
        assert_video_close(EpisodeStore(tmp_path / "back").read(i, "images.cam"), frames(6, seed=i))


def test_bad_input(tmp_path):
    with pytest.raises(DatasetError, match="not a LeRobot dataset"):
        import_lerobot(tmp_path, tmp_path / "o")
    write_lerobot_v3(tmp_path / "lr")
    with pytest.raises(DatasetError, match=r"image feature 'observation.images.side'.*valid image features: "
                                           r"observation.images.top"):
        import_lerobot(tmp_path / "lr", tmp_path / "o", LeRobotOptions(cameras={"observation.images.side": "side"}))
    with pytest.raises(DatasetError, match=r"feature 'observation.joints'.*observation.state"):
        import_lerobot(tmp_path / "lr", tmp_path / "o", LeRobotOptions(proprio=["observation.joints"]))
    (tmp_path / "lr" / "data" / "chunk-000" / "file-000.parquet").unlink()
    with pytest.raises(DatasetError, match="data file is missing"):
        import_lerobot(tmp_path / "lr", tmp_path / "o", LeRobotOptions(progress=False))
    info = json.loads((tmp_path / "lr" / "meta" / "info.json").read_text())
    (tmp_path / "lr" / "meta" / "info.json").write_text(json.dumps({**info, "codebase_version": "v1.6"}))
    with pytest.raises(DatasetError, match="'v1.6' is not supported"):
        import_lerobot(tmp_path / "lr", tmp_path / "o")
    with pytest.raises(DatasetError, match="not a baku dataset"):
        export_lerobot(tmp_path / "nope", tmp_path / "o2")


def test_cli_export_and_import(tmp_path, capsys):
    from baku.cli import main

    src = tmp_path / "baku"
    with DatasetWriter(src, meta={"fps": 10}) as w:
        w.add(Episode(actions=np.ones((3, 2), np.float32), instruction="go", images={"cam": frames(3)}))
    assert main(["export", "lerobot", str(src), "--out", str(tmp_path / "lr"), "--image-format", "png"]) == 0
    assert main(["import", "lerobot", str(tmp_path / "lr"), "--out", str(tmp_path / "back"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["written"] == 1
    assert main(["import", "lerobot", str(tmp_path / "lr"), "--out", str(tmp_path / "x"), "--cameras", "nope"]) == 2
    assert "valid image features: observation.images.cam" in capsys.readouterr().err


# --- damaged inputs: an error naming the file and the episode, never frozen frames -------------------

DATA = ("data", "chunk-000", "file-000.parquet")


def test_truncated_parquet_names_file_and_episode(tmp_path):
    write_lerobot_v3(tmp_path / "lr")
    path = tmp_path / "lr" / "/".join(DATA)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])  # the footer is gone
    with pytest.raises(DatasetError, match=r"file-000.parquet: not a readable parquet file, episode 0"):
        import_lerobot(tmp_path / "lr", tmp_path / "out", LeRobotOptions(progress=False))
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.partial" / "index.json").exists()
    meta = tmp_path / "lr" / "meta" / "tasks.parquet"
    meta.write_bytes(meta.read_bytes()[:20])
    with pytest.raises(DatasetError, match=r"tasks.parquet: not a readable parquet file"):
        import_lerobot(tmp_path / "lr", tmp_path / "out")


def test_corrupt_parquet_pages_name_file_and_episode(tmp_path):
    write_lerobot_v3(tmp_path / "lr", lengths=(5, 4, 6))
    path = tmp_path / "lr" / "/".join(DATA)
    md = pq.ParquetFile(path).metadata
    col = [md.row_group(0).column(j) for j in range(md.num_columns)
           if md.row_group(0).column(j).path_in_schema == "action.list.element"][0]
    raw = bytearray(path.read_bytes())
    start = col.data_page_offset
    raw[start: start + col.total_compressed_size] = b"\xa5" * col.total_compressed_size  # page header and data
    path.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match=r"file-000.parquet: corrupt parquet data, episode 0: "):
        import_lerobot(tmp_path / "lr", tmp_path / "out", LeRobotOptions(progress=False))


def _rewrite_cell(root, episode: int, frame: int, data: bytes) -> None:
    path = root / "/".join(DATA)
    rows = pq.read_table(path).to_pylist()
    for r in rows:
        if r["episode_index"] == episode and r["frame_index"] == frame:
            r["observation.images.top"] = {"bytes": data, "path": None}
    pq.write_table(pa.Table.from_pylist(rows), path)


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_bad_png_cell_names_file_episode_and_frame(tmp_path, damage):
    truth = write_lerobot_v3(tmp_path / "lr")
    good = png(truth[1]["top"][2])
    bad = b"\x89PNG not an image at all" if damage == "garbage" else good[: len(good) // 2]
    _rewrite_cell(tmp_path / "lr", 1, 2, bad)
    with pytest.raises(DatasetError, match=r"file-000.parquet episode 1: column 'observation.images.top' frame 2: "
                                           r"not a decodable image"):
        import_lerobot(tmp_path / "lr", tmp_path / "out", LeRobotOptions(progress=False))


def _corrupt_mp4(path, frac: float = 0.5, n: int = 400) -> None:
    """Overwrite ``n`` bytes in the middle of the mp4's media data (the encoded frames) with 0xFF."""
    import struct

    raw = bytearray(path.read_bytes())
    at = raw.find(b"mdat")
    size = struct.unpack(">I", raw[at - 4: at])[0]
    mid = at + 4 + int((size - 8) * frac)
    raw[mid: mid + n] = b"\xff" * n
    path.write_bytes(bytes(raw))


def test_damaged_video_is_an_error_not_frozen_frames(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    write_lerobot_v3(tmp_path / "lr", lengths=(5, 4, 6), video=True)
    mp4 = tmp_path / "lr" / "videos" / "observation.images.wrist" / "chunk-000" / "file-000.mp4"
    good = mp4.read_bytes()
    _corrupt_mp4(mp4, frac=0.5, n=200)  # frames of episode 1 (frames 5-8 of 15)
    with pytest.raises(DatasetError, match=r"episode \d, feature 'observation.images.wrist': .*file-000.mp4: "
                                           r"damaged video"):
        import_lerobot(tmp_path / "lr", tmp_path / "out", LeRobotOptions(progress=False))
    mp4.write_bytes(good[: int(len(good) * 0.7)])  # truncated: the index (moov, written last) is gone
    with pytest.raises(DatasetError, match=r"episode 0, feature 'observation.images.wrist': .*file-000.mp4: "):
        import_lerobot(tmp_path / "lr", tmp_path / "o2", LeRobotOptions(progress=False))


def test_video_decode_checks_frame_count_and_stderr(tmp_path):
    """read_frames directly: a short span, a dropped frame, a clean file."""
    iio = pytest.importorskip("imageio_ffmpeg")
    from baku.data.formats.video import read_frames

    rng = np.random.default_rng(0)
    T, size = 30, 32
    want = np.clip((np.arange(T) * 8 + 10)[:, None, None, None] + rng.integers(0, 40, (T, size, size, 3)),
                   0, 255).astype(np.uint8)
    path = tmp_path / "v.mp4"
    w = iio.write_frames(str(path), (size, size), fps=FPS, codec="libx264", pix_fmt_out="yuv420p",
                         output_params=["-g", "2", "-crf", "18"], macro_block_size=1, quality=None,
                         ffmpeg_log_level="error")
    w.send(None)
    for f in want:
        w.send(np.ascontiguousarray(f))
    w.close()
    got = read_frames(path, 1.0, 10, FPS)  # frames 10..19, not one more
    assert got.shape == (10, size, size, 3)
    assert np.abs(got.astype(int) - want[10:20].astype(int)).mean() < 10
    with pytest.raises(DatasetError, match=r"has 10 frames from t=2.000s .* needs 11"):
        read_frames(path, 2.0, 11, FPS)  # past the end: no frame invented
    _corrupt_mp4(path, frac=0.5, n=200)
    with pytest.raises(DatasetError, match="v.mp4: damaged video: ffmpeg reported decode errors"):
        read_frames(path, 0.0, T, FPS)  # ffmpeg exits 0 here and would repeat the previous frame


def test_failed_append_leaves_the_dataset_as_it_was(tmp_path):
    write_lerobot_v3(tmp_path / "a", lengths=(5, 4))
    import_lerobot(tmp_path / "a", tmp_path / "out", LeRobotOptions(progress=False))
    before = {f: (tmp_path / "out" / f).read_text() for f in ("index.json", "meta.json", "stats.json")}
    write_lerobot_v3(tmp_path / "b", lengths=(5, 4, 6))
    _rewrite_cell(tmp_path / "b", 2, 0, b"garbage")
    (tmp_path / "b" / "data" / "chunk-000" / "file-000.parquet").rename(tmp_path / "b" / "data" / "chunk-000" /
                                                                        "file-001.parquet")
    info = json.loads((tmp_path / "b" / "meta" / "info.json").read_text())
    eps = tmp_path / "b" / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    rows = pq.read_table(eps).to_pylist()
    for r in rows:
        r["data/file_index"] = 1  # another source file: not already imported from "a"
    pq.write_table(pa.Table.from_pylist(rows), eps)
    (tmp_path / "b" / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="episode 2: column 'observation.images.top' frame 0"):
        import_lerobot(tmp_path / "b", tmp_path / "out", LeRobotOptions(progress=False))
    assert {f: (tmp_path / "out" / f).read_text() for f in before} == before
    assert len(EpisodeStore(tmp_path / "out")) == 2
