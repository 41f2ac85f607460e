"""Read LeRobot datasets (format v3.0, and v2.0/v2.1) and import them into a baku dataset.

LeRobot v3.0 layout (``codebase_version: "v3.0"`` in meta/info.json)::

    meta/info.json                      fps, features {key: {dtype, shape, names}}, data_path, video_path
    meta/tasks.parquet                  task (the instruction; the pandas index) <-> task_index
    meta/episodes/chunk-000/file-000.parquet
                                        one row per episode: episode_index, tasks, length,
                                        dataset_from_index/to_index, data/chunk_index, data/file_index,
                                        videos/<key>/{chunk_index, file_index, from_timestamp, to_timestamp}
    data/chunk-000/file-000.parquet     one row per frame, many episodes per file: index, episode_index,
                                        frame_index, timestamp, task_index, action, observation.state,
                                        image features as struct<bytes (PNG), path>
    videos/<key>/chunk-000/file-000.mp4 video features: many episodes back to back

v2.x differs only in the bookkeeping: one parquet file (and one mp4 per camera) per episode,
meta/episodes.jsonl and meta/tasks.jsonl.

Mapping into baku (every part can be overridden):

* ``action`` -> actions; ``observation.state`` -> proprio; ``observation.environment_state`` -> state;
* every image/video feature -> a camera named after the key's last part
  (``observation.images.top`` -> ``top``, ``observation.image`` -> ``image``);
* the frame's task string -> instruction (and task name).

Reading streams parquet record batches and keeps at most one episode's rows in memory.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from baku.data.formats.common import (FLIPS, ResumeIndex, camera_name, check_resume, concat_lowdim, orient, progress,
                                      resize, unknown_key)
from baku.data.store import DatasetError, DatasetWriter, Episode

SUPPORTED = ("v2.0", "v2.1", "v3.0")


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        from baku.install import install_hint

        raise DatasetError(f"LeRobot datasets need pyarrow: {install_hint('lerobot')}") from None
    return pa, pq


@dataclass
class EpisodeRef:
    """Where one LeRobot episode lives: its parquet file and, per video key, (mp4 path, start seconds)."""

    index: int
    length: int
    data_file: str
    tasks: list[str] = field(default_factory=list)
    videos: dict[str, tuple[str, float]] = field(default_factory=dict)


class LeRobotSource:
    """The metadata of a local LeRobot dataset folder (nothing but metadata is read here)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.exists():
            raise DatasetError(f"{self.root}: not a LeRobot dataset (no meta/info.json)")
        try:
            self.info = json.loads(info_path.read_text())
        except ValueError as e:
            raise DatasetError(f"{info_path}: not valid JSON ({e})") from None
        self.version = str(self.info.get("codebase_version", "?"))
        if self.version not in SUPPORTED:
            raise DatasetError(f"{self.root}: LeRobot codebase_version {self.version!r} is not supported "
                               f"({', '.join(SUPPORTED)} are)")
        self.fps = float(self.info.get("fps") or 0)
        self.features: dict[str, dict] = self.info.get("features") or {}
        for key in ("episode_index", "frame_index"):
            if key not in self.features:
                self.features[key] = {"dtype": "int64", "shape": [1]}
        self.tasks = self._tasks()
        self.episodes = self._episodes_v3() if self.version.startswith("v3") else self._episodes_v2()

    # --- features -----------------------------------------------------------------------------
    @property
    def camera_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") in ("image", "video")]

    @property
    def vector_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") not in ("image", "video", "string")]

    def names(self, key: str) -> list[str]:
        names = self.features.get(key, {}).get("names")
        return [str(n) for n in names] if isinstance(names, list) and all(isinstance(n, str) for n in names) else []

    # --- bookkeeping --------------------------------------------------------------------------
    def _tasks(self) -> dict[int, str]:
        if self.version.startswith("v3"):
            path = self.root / "meta" / "tasks.parquet"
            if not path.exists():
                raise DatasetError(f"{self.root}: meta/tasks.parquet is missing")
            t = _meta_table(path).to_pydict()
            text_col = next((c for c in ("task", "__index_level_0__") if c in t), None)
            text_col = text_col or next((c for c, v in t.items() if v and isinstance(v[0], str)), None)
            if "task_index" not in t or text_col is None:
                raise DatasetError(f"{path}: expected columns task and task_index, found {sorted(t)}")
            return {int(i): str(s) for i, s in zip(t["task_index"], t[text_col])}
        path = self.root / "meta" / "tasks.jsonl"
        if not path.exists():
            raise DatasetError(f"{self.root}: meta/tasks.jsonl is missing")
        rows = _jsonl(path)
        return {int(r["task_index"]): str(r["task"]) for r in rows}

    def _episodes_v3(self) -> list[EpisodeRef]:
        files = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
        if not files:
            raise DatasetError(f"{self.root}: no meta/episodes/chunk-*/file-*.parquet")
        data_tpl = self.info.get("data_path") or "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        video_tpl = self.info.get("video_path") or "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
        out = []
        for f in files:
            for r in _meta_table(f, skip_prefix="stats/").to_pylist():
                videos = {}
                for key in self.camera_keys:
                    if self.features[key]["dtype"] == "video":
                        path = video_tpl.format(video_key=key, chunk_index=r[f"videos/{key}/chunk_index"],
                                                file_index=r[f"videos/{key}/file_index"])
                        videos[key] = (path, float(r[f"videos/{key}/from_timestamp"]))
                data = data_tpl.format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"])
                out.append(EpisodeRef(int(r["episode_index"]), int(r["length"]), data,
                                      list(r.get("tasks") or []), videos))
        return sorted(out, key=lambda e: e.index)

    def _episodes_v2(self) -> list[EpisodeRef]:
        path = self.root / "meta" / "episodes.jsonl"
        if not path.exists():
            raise DatasetError(f"{self.root}: meta/episodes.jsonl is missing")
        chunk = int(self.info.get("chunks_size") or 1000)
        data_tpl = self.info.get("data_path") or "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        video_tpl = self.info.get("video_path") or \
            "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        out = []
        for r in _jsonl(path):
            i = int(r["episode_index"])
            fmt = {"episode_chunk": i // chunk, "episode_index": i}
            videos = {k: (video_tpl.format(video_key=k, **fmt), 0.0) for k in self.camera_keys
                      if self.features[k]["dtype"] == "video"}
            out.append(EpisodeRef(i, int(r["length"]), data_tpl.format(**fmt), list(r.get("tasks") or []), videos))
        return sorted(out, key=lambda e: e.index)

    # --- frames -------------------------------------------------------------------------------
    def iter_episode_tables(self, wanted: list[EpisodeRef], columns: list[str]):
        """Yield (EpisodeRef, pyarrow.Table of its rows sorted by frame_index), file by file, streaming."""
        pa, pq = _pa()
        by_file: dict[str, dict[int, EpisodeRef]] = {}
        for e in wanted:
            by_file.setdefault(e.data_file, {})[e.index] = e
        for rel, eps in by_file.items():
            path = self.root / rel
            if not path.exists():
                raise DatasetError(f"{path}: data file is missing (episode {min(eps)})")
            try:
                pf = pq.ParquetFile(path, pre_buffer=False)  # pre-buffering reads far ahead: +100 MB on PNG data
            except (pa.ArrowException, OSError) as e:
                raise DatasetError(f"{path}: not a readable parquet file, episode {min(eps)}: "
                                   f"{_first_line(e)}") from None
            missing = [c for c in columns if c not in pf.schema_arrow.names]
            if missing:
                raise DatasetError(f"{path}: column {missing[0]!r} is missing (columns: {pf.schema_arrow.names})")
            pending: dict[int, list] = {}
            counts: dict[int, int] = {}
            for batch in _batches(pf, columns, path, eps):
                ep_col = batch.column(columns.index("episode_index")).to_numpy(zero_copy_only=False)
                for i in np.unique(ep_col):
                    i = int(i)
                    if i not in eps:
                        continue  # another episode (already imported, or not asked for)
                    part = batch.filter(pa.array(ep_col == i))
                    pending.setdefault(i, []).append(part)
                    counts[i] = counts.get(i, 0) + part.num_rows
                    if counts[i] >= eps[i].length:
                        table = pa.Table.from_batches(pending.pop(i))
                        order = np.argsort(table.column("frame_index").to_numpy(), kind="stable")
                        yield eps.pop(i), table.take(pa.array(order))
            if eps:
                e = next(iter(eps.values()))
                got = counts.get(e.index, 0)
                raise DatasetError(f"{path}: episode {e.index} has {got} rows, meta/episodes says {e.length}")


def _jsonl(path: Path) -> list[dict]:
    out = []
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except ValueError as e:
                raise DatasetError(f"{path}: line {n} is not valid JSON ({e})") from None
    return out


def _meta_table(path: Path, skip_prefix: str | None = None):
    """A metadata parquet file as a table (without columns starting with ``skip_prefix``)."""
    pa, pq = _pa()
    try:
        names = pq.read_schema(path).names
        cols = None if skip_prefix is None else [c for c in names if not c.startswith(skip_prefix)]
        return pq.read_table(path, columns=cols)
    except (pa.ArrowException, OSError) as e:
        raise DatasetError(f"{path}: not a readable parquet file ({_first_line(e)})") from None


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0][:300] if text else type(e).__name__


def _batches(pf, columns: list[str], path: Path, eps: dict[int, EpisodeRef]):
    """Record batches of one parquet file; a read error (truncated or corrupt file) -> DatasetError naming
    the file and the first episode of it not yet yielded (the one whose rows were being read)."""
    import pyarrow as pa

    it = pf.iter_batches(batch_size=256, columns=columns)
    while True:
        try:
            batch = next(it)
        except StopIteration:
            return
        except (pa.ArrowException, OSError) as e:
            raise DatasetError(f"{path}: corrupt parquet data, episode {min(eps)}: {_first_line(e)}") from None
        yield batch


def vectors(table, key: str) -> np.ndarray:
    """A numeric column (scalars, lists or fixed-size lists) as float32[T, D]."""
    import pyarrow as pa

    col = table.column(key).combine_chunks()
    T = len(col)
    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_fixed_size_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        if T and flat.size % T:
            raise DatasetError(f"column {key!r} has rows of different lengths")
        return flat.astype(np.float32).reshape(T, -1)
    return col.to_numpy(zero_copy_only=False).astype(np.float32).reshape(T, 1)


def decode_images(table, key: str, root: Path, where: str = "") -> np.ndarray:
    """An image column (struct<bytes, path> with PNG/JPEG bytes) as uint8[T, H, W, 3].

    A cell that is not a decodable image, or whose size differs from the first frame's, is a
    DatasetError naming ``where`` (file and episode), the column and the frame."""
    from PIL import Image

    frames = []
    frame_index = table.column("frame_index").to_pylist() if "frame_index" in table.column_names else None
    for i, cell in enumerate(table.column(key).to_pylist()):
        at = f"{where}: column {key!r} frame {frame_index[i] if frame_index else i}"
        data = cell.get("bytes") if isinstance(cell, dict) else cell
        if data is None and isinstance(cell, dict) and cell.get("path") and (root / cell["path"]).exists():
            data = (root / cell["path"]).read_bytes()
        if data is None:
            raise DatasetError(f"{at}: image has neither bytes nor a readable path")
        try:
            img = Image.open(io.BytesIO(data))
            frame = np.asarray(img.convert("RGB"))  # convert() decodes the whole image: errors surface here
        except Exception as e:  # PIL raises OSError, UnidentifiedImageError, SyntaxError, ValueError, ...
            raise DatasetError(f"{at}: not a decodable image ({type(e).__name__}: {_first_line(e)})") from None
        if frames and frame.shape != frames[0].shape:
            raise DatasetError(f"{at}: image of shape {frame.shape}, the episode's first is {frames[0].shape}")
        frames.append(frame)
    return np.stack(frames)


@dataclass
class LeRobotOptions:
    """What to take. ``None`` = default: all cameras, observation.state -> proprio, environment_state -> state."""

    cameras: dict[str, str] | None = None
    action: str = "action"
    proprio: list[str] | None = None
    state: list[str] | None = None
    flip: str = "none"
    image_size: int | None = None
    instruction: str | None = None
    max_episodes: int | None = None
    progress: bool | None = None


def _resolve(src: LeRobotSource, opts: LeRobotOptions) -> tuple[dict[str, str], list[str], list[str]]:
    where = str(src.root)
    cams = opts.cameras if opts.cameras is not None else {k: camera_name(k) for k in src.camera_keys}
    for k in cams:
        if k not in src.camera_keys:
            raise unknown_key("image feature", k, src.camera_keys, where, "--cameras")
    if len(set(cams.values())) != len(cams):
        raise DatasetError(f"{where}: two image features map to the same camera name: {cams}")
    if opts.action not in src.vector_keys:
        raise unknown_key("action feature", opts.action, src.vector_keys, where, "--action")
    default = lambda k: [k] if k in src.features else []  # noqa: E731
    proprio = opts.proprio if opts.proprio is not None else default("observation.state")
    state = opts.state if opts.state is not None else default("observation.environment_state")
    for flag, keys in (("--proprio", proprio), ("--state", state)):
        for k in keys:
            if k not in src.vector_keys:
                raise unknown_key("feature", k, src.vector_keys, where, flag)
    if opts.flip not in FLIPS:
        raise DatasetError(f"unknown flip {opts.flip!r}; choose one of {', '.join(FLIPS)}")
    return cams, proprio, state


def import_lerobot(src_path: str | Path, out: str | Path, opts: LeRobotOptions | None = None) -> dict:
    """Import a local LeRobot dataset folder; resumable like the HDF5 import. Returns a summary."""
    opts = opts or LeRobotOptions()
    src = LeRobotSource(src_path)
    cams, proprio, state = _resolve(src, opts)
    episodes = src.episodes[: opts.max_episodes] if opts.max_episodes else src.episodes
    columns = list(dict.fromkeys(["episode_index", "frame_index", "task_index", opts.action, *proprio, *state,
                                  *[k for k in cams if src.features[k]["dtype"] == "image"]]))
    columns = [c for c in columns if c != "task_index" or "task_index" in src.features]
    settings = {"cameras": cams, "action": opts.action, "proprio": proprio, "state": state, "flip": opts.flip,
                "image_size": opts.image_size}
    out = Path(out)
    check_resume(out, settings)
    meta = {"source": "lerobot", "fps": src.fps, "import": settings, "image_size": opts.image_size or 0,
            "robot_type": src.info.get("robot_type"), "action_meaning": src.names(opts.action),
            "lerobot_version": src.version}
    written = skipped = 0
    with DatasetWriter(out, meta=meta) as w, w.rollback_on_error():  # a failed append: as it was
        done = ResumeIndex(w)
        todo = [e for e in episodes if (e.data_file, e.index) not in done]
        skipped = len(episodes) - len(todo)
        bar = progress(len(episodes), "import lerobot", opts.progress)
        bar.update(skipped)
        try:
            for ref, table in src.iter_episode_tables(todo, columns):
                w.add(_episode(src, ref, table, cams, proprio, state, opts))
                written += 1
                bar.update(1)
        finally:
            bar.close()
    return {"out": str(out), "written": written, "skipped": skipped, "episodes": written + skipped}


def _episode(src: LeRobotSource, ref: EpisodeRef, table, cams: dict[str, str], proprio: list[str],
             state: list[str], opts: LeRobotOptions) -> Episode:
    """One episode's rows -> Episode (images decoded from PNG bytes or from the episode's mp4 span)."""
    where = f"{src.root / ref.data_file} episode {ref.index}"
    T = table.num_rows
    actions = vectors(table, opts.action)
    images = {}
    for key, cam in cams.items():
        if src.features[key]["dtype"] == "image":
            frames = decode_images(table, key, src.root, where)
        else:
            from baku.data.formats.video import read_frames

            path, start = ref.videos[key]
            if not src.fps:
                raise DatasetError(f"{src.root}: meta/info.json has no fps (needed to read videos)")
            try:
                frames = read_frames(src.root / path, start, T, src.fps)
            except DatasetError as e:  # the message names the mp4; add the episode and the feature
                raise DatasetError(f"episode {ref.index}, feature {key!r}: {e}") from None
        images[cam] = resize(orient(frames, opts.flip), opts.image_size)
    lowdim = lambda keys: concat_lowdim([vectors(table, k) for k in keys], T, keys, where)  # noqa: E731
    task_ids = table.column("task_index").to_numpy() if "task_index" in table.column_names else []
    texts = [src.tasks.get(int(t)) for t in dict.fromkeys(task_ids.tolist() if len(task_ids) else [])]
    texts = [t for t in texts if t] or ref.tasks
    instruction = opts.instruction or (texts[0] if texts else "")
    if not instruction.strip():
        raise DatasetError(f"{where}: no task string (meta/tasks); pass --instruction TEXT")
    meta = {"source_file": ref.data_file, "source_demo": ref.index}
    if len(texts) > 1:
        meta["tasks"] = texts  # baku keeps one instruction per episode: the first
    return Episode(actions=actions, instruction=instruction, images=images, proprio=lowdim(proprio),
                   state=lowdim(state), task=instruction, meta=meta)
