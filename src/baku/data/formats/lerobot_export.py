"""Export a baku dataset as a LeRobot v3.0 dataset folder (what LeRobot's ``LeRobotDataset(root=...)`` loads).

Mapping: actions -> ``action``, proprio -> ``observation.state``, state ->
``observation.environment_state``, camera ``c`` -> ``observation.images.c``, instruction -> task.
Images are written either as mp4 videos (``image_format="video"``: SVT-AV1, yuv420p, keyframe every
2 frames, as LeRobot records; lossy, ~35x smaller) or as PNG bytes inside the parquet rows
(``"png"``: lossless, what LeRobot calls image features).

The folder is assembled in ``<out>.partial`` and renamed when complete, so a killed export never
leaves a folder that looks finished. Memory holds one episode at a time (plus the low-dim columns,
for the quantile statistics).
"""

from __future__ import annotations

import io
import json
import os
import shutil
from pathlib import Path

import numpy as np

from baku.data.formats.common import progress
from baku.data.formats.lerobot import _pa
from baku.data.store import DatasetError, EpisodeStore

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot's default)
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
CODECS = {"libsvtav1": "av1", "libx264": "h264", "libx265": "hevc", "libaom-av1": "av1"}
LOWDIM = {"actions": "action", "proprio": "observation.state", "state": "observation.environment_state"}


def _next(chunk: int, file: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)


def _png(frame: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG", compress_level=1)  # level 1: 3x faster, ~10% larger
    return buf.getvalue()


class _Stats:
    """Statistics of one feature, as LeRobot's stats.json holds them (min/max/mean/std/count + quantiles).

    Images (uint8, reported per channel in [0, 1] with shape [3, 1, 1]) keep a 256-bin histogram per
    channel: exact and ~50x faster than float sums over every pixel. Low-dim features keep their
    values (small) for exact quantiles.
    """

    def __init__(self, image: bool):
        self.image, self.hist, self.values = image, None, []

    def add(self, x: np.ndarray) -> None:
        if self.image:  # x: uint8[T, H, W, C]
            h = np.stack([np.bincount(x[..., c].ravel(), minlength=256) for c in range(x.shape[-1])])
            self.hist = h if self.hist is None else self.hist + h
        else:  # x: [T, D]
            self.values.append(np.asarray(x, dtype=np.float64).reshape(len(x), -1))

    def result(self, frames: int) -> dict:
        if self.image:
            levels = np.arange(256) / 255.0
            n = self.hist.sum(1)
            mean = (self.hist * levels).sum(1) / n
            std = np.sqrt(np.maximum((self.hist * levels**2).sum(1) / n - mean**2, 0.0))
            cdf = np.cumsum(self.hist, 1) / n[:, None]
            lo = levels[np.argmax(self.hist > 0, axis=1)]
            hi = levels[255 - np.argmax(self.hist[:, ::-1] > 0, axis=1)]
            col = lambda v: np.asarray(v).reshape(-1, 1, 1)  # noqa: E731
            out = {"min": col(lo), "max": col(hi), "mean": col(mean), "std": col(std)}
            for q in QUANTILES:
                out[f"q{round(q * 100):02d}"] = col(levels[np.argmax(cdf >= q, axis=1)])
        else:
            v = np.concatenate(self.values)
            out = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0)}
            for q in QUANTILES:
                out[f"q{round(q * 100):02d}"] = np.quantile(v, q, axis=0)
        out["count"] = np.array([frames])
        return {k: np.asarray(val).tolist() for k, val in out.items()}


def _features(store: EpisodeStore, image_format: str, codec: str, fps: float) -> dict:
    feats: dict[str, dict] = {}
    names = {"actions": list(store.info.get("action_meaning") or [])}
    for key, lr in LOWDIM.items():
        if key in store.keys:
            d = store.dim(key)
            n = names.get(key) or []
            feats[lr] = {"dtype": "float32", "shape": [d], "names": n if len(n) == d else [f"{lr}_{i}" for i in range(d)]}
    for cam in store.cameras:
        h, w, c = store.keys[f"images.{cam}"]["shape"]
        ft = {"dtype": "video" if image_format == "video" else "image", "shape": [h, w, c],
              "names": ["height", "width", "channels"]}
        if image_format == "video":
            ft["info"] = {"video.height": h, "video.width": w, "video.codec": CODECS.get(codec, codec),
                          "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                          "video.channels": c, "has_audio": False}
        feats[f"observation.images.{cam}"] = ft
    for key, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                       ("index", "int64"), ("task_index", "int64")):
        feats[key] = {"dtype": dtype, "shape": [1], "names": None}
    return feats


def _hf_features(feats: dict) -> bytes:
    """The ``huggingface`` schema metadata, so ``datasets`` decodes image columns and fixed-length lists."""
    hf = {}
    for key, ft in feats.items():
        if ft["dtype"] == "video":
            continue
        if ft["dtype"] == "image":
            hf[key] = {"_type": "Image"}
        elif ft["shape"] == [1]:
            hf[key] = {"dtype": ft["dtype"], "_type": "Value"}
        else:
            hf[key] = {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": ft["shape"][0],
                       "_type": "Sequence"}
    return json.dumps({"info": {"features": hf}}).encode()


def _tasks_table(tasks: list[str]):
    """meta/tasks.parquet with the pandas metadata that makes ``task`` the index, as LeRobot writes it."""
    pa, _ = _pa()
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
         "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())],
                       metadata={b"pandas": json.dumps(pandas_meta).encode()})
    return pa.table({"task_index": list(range(len(tasks))), "task": tasks}, schema=schema)


def export_lerobot(dataset: str | Path, out: str | Path, image_format: str = "video", fps: float | None = None,
                   codec: str = "libsvtav1", crf: int = 30, robot_type: str | None = None,
                   data_file_mb: float = 100, video_file_mb: float = 500, progress_bar: bool | None = None) -> Path:
    """Write ``dataset`` as LeRobot v3.0 at ``out`` (must not exist). Returns ``out``."""
    pa, pq = _pa()
    store = EpisodeStore(dataset)
    out = Path(out)
    if out.exists():
        raise DatasetError(f"{out} already exists; choose a new folder")
    if image_format not in ("video", "png"):
        raise DatasetError(f"unknown image format {image_format!r} (video, png)")
    fps = float(fps or store.info.get("fps") or 0)
    if fps <= 0:
        raise DatasetError(f"{dataset}: the dataset records no fps; pass --fps")
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)  # an interrupted export: start over (there is no partial state to trust)
    (tmp / "meta").mkdir(parents=True)
    feats = _features(store, image_format, codec, fps)
    tasks = store.instructions
    task_id = {t: i for i, t in enumerate(tasks)}
    schema = _schema(pa, feats)
    stats = {k: _Stats(image=ft["dtype"] in ("image", "video")) for k, ft in feats.items()}
    data_loc, data_writer, data_bytes = (0, 0), None, 0
    videos: dict[str, list] = {}  # camera -> [writer, (chunk, file)]
    ep_rows, index = [], 0
    bar = progress(len(store), "export lerobot", progress_bar)
    try:
        for i in range(len(store)):
            T = store.episodes[i]["length"]
            cols, lowdim = _episode_columns(store, i, index, task_id, fps)
            for cam in store.cameras:
                frames = store.read(i, f"images.{cam}")
                stats[f"observation.images.{cam}"].add(frames)
                if image_format == "png":
                    cols[f"observation.images.{cam}"] = [{"bytes": _png(f), "path": None} for f in frames]
            table = pa.table(cols, schema=schema)
            if data_writer is not None and data_bytes + table.nbytes > data_file_mb * 2**20:
                data_writer.close()
                data_writer, data_bytes, data_loc = None, 0, _next(*data_loc)
            if data_writer is None:
                path = tmp / DATA_PATH.format(chunk_index=data_loc[0], file_index=data_loc[1])
                path.parent.mkdir(parents=True, exist_ok=True)
                data_writer = pq.ParquetWriter(path, schema, compression="snappy")
            data_writer.write_table(table)
            data_bytes += table.nbytes
            row = {"episode_index": i, "tasks": [store.episodes[i]["instruction"]], "length": T,
                   "data/chunk_index": data_loc[0], "data/file_index": data_loc[1],
                   "dataset_from_index": index, "dataset_to_index": index + T}
            if image_format == "video":
                row.update(_write_videos(store, i, tmp, videos, fps, codec, crf, video_file_mb))
            ep_stats: dict = {}
            for lr, x in lowdim.items():
                stats[lr].add(x)
                ep_stats.update({f"stats/{lr}/min": x.min(0).tolist(), f"stats/{lr}/max": x.max(0).tolist(),
                                 f"stats/{lr}/mean": x.mean(0).tolist(), f"stats/{lr}/std": x.std(0).tolist(),
                                 f"stats/{lr}/count": [T]})
            for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
                stats[key].add(np.asarray(cols[key], dtype=np.float64)[:, None])
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, **ep_stats})
            ep_rows.append(row)
            index += T
            bar.update(1)
    finally:
        bar.close()
        if data_writer is not None:
            data_writer.close()
        for writer, _ in videos.values():
            writer.close()
    _write_meta(tmp, store, feats, tasks, ep_rows, stats, index, fps, image_format, robot_type,
                data_file_mb, video_file_mb)
    os.rename(tmp, out)
    return out


def _schema(pa, feats: dict):
    fields = []
    for key, ft in feats.items():
        if ft["dtype"] == "video":
            continue
        if ft["dtype"] == "image":
            fields.append((key, pa.struct([("bytes", pa.binary()), ("path", pa.string())])))
        elif ft["shape"] == [1]:
            fields.append((key, pa.from_numpy_dtype(np.dtype(ft["dtype"]))))
        else:
            fields.append((key, pa.list_(pa.float32(), ft["shape"][0])))
    return pa.schema(fields, metadata={b"huggingface": _hf_features(feats)})


def _episode_columns(store: EpisodeStore, i: int, start: int, task_id: dict[str, int], fps: float):
    """(parquet columns of episode ``i`` less the images, its low-dim arrays float32[T, D] by LeRobot key)."""
    pa, _ = _pa()
    T = store.episodes[i]["length"]
    lowdim = {lr: store.read(i, key).astype(np.float32) for key, lr in LOWDIM.items() if key in store.keys}
    cols = {lr: pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1]) for lr, x in lowdim.items()}
    cols.update({"timestamp": (np.arange(T, dtype=np.float64) / fps).astype(np.float32),
                 "frame_index": np.arange(T, dtype=np.int64), "episode_index": np.full(T, i, dtype=np.int64),
                 "index": np.arange(start, start + T, dtype=np.int64),
                 "task_index": np.full(T, task_id[store.episodes[i]["instruction"]], dtype=np.int64)})
    return cols, lowdim


def _write_videos(store, i, tmp: Path, videos: dict, fps: float, codec: str, crf: int, limit_mb: float) -> dict:
    """Append episode ``i``'s frames to each camera's current mp4 (a new file past ``limit_mb``)."""
    from baku.data.formats.video import VideoWriter

    row = {}
    for cam in store.cameras:
        key = f"observation.images.{cam}"
        frames = store.read(i, f"images.{cam}")
        slot = videos.get(cam)
        if slot is not None and slot[0].bytes_written() > limit_mb * 2**20:
            slot[0].close()
            slot = [None, _next(*slot[1])]
        if slot is None or slot[0] is None:
            loc = slot[1] if slot else (0, 0)
            path = tmp / VIDEO_PATH.format(video_key=key, chunk_index=loc[0], file_index=loc[1])
            slot = [VideoWriter(path, fps, frames.shape[2], frames.shape[1], codec=codec, crf=crf), loc]
            videos[cam] = slot
        start = slot[0].frames / fps
        slot[0].write(frames)
        row.update({f"videos/{key}/chunk_index": slot[1][0], f"videos/{key}/file_index": slot[1][1],
                    f"videos/{key}/from_timestamp": start, f"videos/{key}/to_timestamp": slot[0].frames / fps})
    return row


def _write_meta(tmp: Path, store, feats, tasks, ep_rows, stats, frames, fps, image_format, robot_type,
                data_file_mb, video_file_mb) -> None:
    pa, pq = _pa()
    path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), path)
    pq.write_table(_tasks_table(tasks), tmp / "meta" / "tasks.parquet")
    (tmp / "meta" / "stats.json").write_text(json.dumps({k: s.result(frames) for k, s in stats.items()}, indent=1))
    info = {"codebase_version": "v3.0", "robot_type": robot_type or store.info.get("robot_type") or None,
            "total_episodes": len(ep_rows), "total_frames": frames, "total_tasks": len(tasks),
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": data_file_mb,
            "video_files_size_in_mb": video_file_mb, "fps": int(fps) if float(fps).is_integer() else fps,
            "splits": {"train": f"0:{len(ep_rows)}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if image_format == "video" else None, "features": feats}
    (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4))
