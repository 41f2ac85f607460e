"""The source side of the LIBERO / robomimic HDF5 import: finding files, instructions, and checking
every demo of every file before anything is written.

``plan()`` reads only metadata (group keys, dataset shapes and dtypes; no array data), so checking
all 50 demos of all 90 LIBERO-90 files costs a few seconds. Every error names the file, the demo and
the key. Data read afterwards (``read()``) turns an HDF5 read error (a corrupt compressed chunk, a
truncated file) into the same kind of one-line DatasetError.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from baku.data.formats.common import camera_name, unknown_key
from baku.data.store import DatasetError

if TYPE_CHECKING:
    from baku.data.formats.robomimic_hdf5 import Hdf5Options

# --align rerender: source image key -> the image the LIBERO suite's env renders for it.
RENDERED = {"agentview_rgb": "agentview", "eye_in_hand_rgb": "eye_in_hand"}
RENDERED_PROPRIO = ["joint_states", "gripper_states"]  # what the env's "proprio" holds (7 + 2)


def _h5py():
    try:
        import h5py
    except ImportError:
        from baku.install import install_hint

        raise DatasetError(f"reading HDF5 files needs h5py: {install_hint('libero')}") from None
    return h5py


def find_files(src: str | Path) -> list[tuple[Path, str]]:
    """The ``.hdf5``/``.h5`` files of ``src`` (a file or a folder, searched recursively), with their names
    relative to ``src`` (the resume key)."""
    src = Path(src)
    if not src.exists():
        raise DatasetError(f"{src}: no such file or folder")
    if src.is_file():
        return [(src, src.name)]
    files = sorted(p for p in src.rglob("*") if p.suffix in (".hdf5", ".h5") and p.is_file())
    if not files:
        raise DatasetError(f"{src}: no .hdf5 files in this folder")
    return [(p, p.relative_to(src).as_posix()) for p in files]


def open_file(path: Path):
    h5py = _h5py()
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path}: not a readable HDF5 file ({e})") from None
    if "data" not in f or not isinstance(f["data"], h5py.Group):
        keys = sorted(f.keys())
        f.close()
        raise DatasetError(f"{path}: no 'data' group (top-level keys: {keys}); expected the robomimic/LIBERO layout")
    return f


def read(group, key: str, where: str, rows: slice = slice(None)) -> np.ndarray:
    """``group[key][rows]``; an HDF5 read error (corrupt chunk, truncated file) -> DatasetError naming ``where``/key."""
    try:
        return group[key][rows]
    except (OSError, RuntimeError, ValueError, KeyError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DatasetError(f"{where}: key {key!r} could not be read ({first}); the file is damaged") from None


def _attr_json(group, name: str) -> dict:
    raw = group.attrs.get(name)
    if raw is None:
        return {}
    try:
        out = json.loads(raw.decode() if isinstance(raw, bytes) else str(raw))
    except (ValueError, UnicodeDecodeError):
        return {}
    return out if isinstance(out, dict) else {}


def demo_names(f, filter_key: str | None, where: str) -> list[str]:
    """Demo group names in numeric order (demo_2 before demo_10), optionally those of mask/<filter_key>."""
    names = [k for k in f["data"].keys() if k.startswith("demo")]
    if filter_key:
        if "mask" not in f or filter_key not in f["mask"]:
            have = sorted(f["mask"].keys()) if "mask" in f else []
            raise DatasetError(f"{where}: no filter key {filter_key!r} under mask/ (have: {have or 'none'})")
        wanted = {n.decode() if isinstance(n, bytes) else str(n) for n in f["mask"][filter_key][()]}
        names = [n for n in names if n in wanted]
    num = lambda n: int(m.group()) if (m := re.search(r"\d+", n)) else -1  # noqa: E731
    return sorted(names, key=lambda n: (num(n), n))


def task_name(path: Path) -> str:
    stem = path.stem
    return stem[: -len("_demo")] if stem.endswith("_demo") else stem


def instruction_from_filename(path: Path) -> str:
    """``KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5`` -> ``put the black bowl on the plate``."""
    words = task_name(path).split("_")
    while len(words) > 1 and words[0] and words[0] == words[0].upper() and any(c.isalpha() for c in words[0]):
        words = words[1:]  # drop the scene prefix (upper-case words like KITCHEN, SCENE1)
    return " ".join(w for w in words if w).strip()


def instruction_for(f, path: Path, opts: "Hdf5Options") -> str:
    if opts.instruction:
        return opts.instruction
    data = f["data"]
    info = _attr_json(data, "problem_info")
    lang = info.get("language_instruction") or data.attrs.get("language_instruction")
    if isinstance(lang, bytes):
        lang = lang.decode()
    if isinstance(lang, (list, tuple)):
        lang = " ".join(map(str, lang))
    if opts.instruction_from in ("auto", "problem_info") and lang and str(lang).strip():
        return str(lang).strip()
    if opts.instruction_from == "problem_info":
        raise DatasetError(f"{path}: data attrs have no problem_info.language_instruction; "
                           "use --instruction-from filename or --instruction TEXT")
    if opts.preset == "robomimic" and opts.instruction_from == "auto":
        env = _attr_json(data, "env_args").get("env_name")
        if env:  # "PickPlaceCan" -> "pick place can"
            return " ".join(re.findall(r"[A-Z][a-z0-9]*|[a-z0-9]+", str(env))).lower()
    text = instruction_from_filename(path)
    if not text:
        raise DatasetError(f"{path}: cannot derive an instruction from the file name; pass --instruction TEXT")
    return text


def _is_image(d) -> bool:
    return d.ndim == 4 and d.shape[-1] == 3 and d.dtype == np.uint8


def _is_lowdim(d) -> bool:
    return d.ndim in (1, 2) and (np.issubdtype(d.dtype, np.number) or d.dtype == bool)


def _obs_keys(obs) -> tuple[list[str], list[str]]:
    """(image keys, low-dim keys) of a demo's obs group."""
    items = [(k, d) for k, d in obs.items() if hasattr(d, "shape")]
    return sorted(k for k, d in items if _is_image(d)), sorted(k for k, d in items if _is_lowdim(d))


def camera_mapping(f, demo_name: str, opts: "Hdf5Options", where: str) -> dict[str, str]:
    """Source image key -> camera name, from the options or (robomimic) every ``*_image``/``*_rgb`` key."""
    demo = f["data"][demo_name]
    if opts.cameras is not None:
        cameras = dict(opts.cameras)
    elif "obs" in demo:
        cameras = {k: camera_name(k) for k in _obs_keys(demo["obs"])[0] if k.endswith(("_image", "_rgb"))}
    else:
        cameras = {}
    if len(set(cameras.values())) != len(cameras):
        raise DatasetError(f"{where}: two image keys map to the same camera name: {cameras}")
    return cameras


@dataclass
class Widths:
    """The first width seen per key across all files and demos, and where: later demos must match."""

    seen: dict[str, tuple[tuple, str]] = field(default_factory=dict)

    def check(self, key: str, shape: tuple, where: str, hint: str = "") -> None:
        first = self.seen.setdefault(key, (shape, where))
        if first[0] != shape:
            raise DatasetError(f"{where}: key {key!r} has shape [T, {', '.join(map(str, shape))}] but "
                               f"{first[1]} has [T, {', '.join(map(str, first[0]))}]; every demo of every file "
                               f"must agree{hint}")


def check_demo(f, name: str, cameras: dict[str, str], opts: "Hdf5Options", where: str, widths: Widths) -> int:
    """Check one demo against the options from metadata alone; returns its number of steps T.

    Checks: the demo, ``actions`` and (where used) ``obs`` and ``states`` exist; every used key has
    T rows like the actions; images are uint8[T, H, W, 3]; widths (and image sizes, unless resized)
    equal those of the first demo seen.
    """
    where = f"{where}/{name}"
    data = f["data"]
    if not hasattr(data[name], "keys"):
        raise DatasetError(f"{where}: is not a group")
    demo = data[name]
    if "actions" not in demo or not hasattr(demo["actions"], "shape"):
        raise DatasetError(f"{where}: key 'actions' is missing (keys: {sorted(demo.keys())})")
    act = demo["actions"]
    if act.ndim not in (1, 2) or not np.issubdtype(act.dtype, np.number):
        raise DatasetError(f"{where}: key 'actions' has shape {act.shape} and dtype {act.dtype}; "
                           "expected a numeric [T, A] array")
    T = int(act.shape[0])
    widths.check("actions", tuple(act.shape[1:]) or (1,), where)
    rerender = opts.align == "rerender"
    obs_keys = ([] if rerender else list(cameras)) + (opts.proprio if not rerender else []) + \
        [k for k in opts.state if k != "states"]
    if obs_keys and ("obs" not in demo or not hasattr(demo["obs"], "keys")):
        raise DatasetError(f"{where}: group 'obs' is missing (keys: {sorted(demo.keys())})")
    images, lowdim = _obs_keys(demo["obs"]) if "obs" in demo and hasattr(demo["obs"], "keys") else ([], [])
    if not rerender:
        for k in cameras:
            if k not in images:
                if k in demo["obs"]:
                    d = demo["obs"][k]
                    raise DatasetError(f"{where}: key 'obs/{k}' has shape {d.shape} and dtype {d.dtype}; "
                                       "expected uint8 images [T, H, W, 3]")
                raise unknown_key("image key", k, images, where, "--cameras")
            d = demo["obs"][k]
            if len(d) != T:
                raise DatasetError(f"{where}: key 'obs/{k}' has {len(d)} frames, 'actions' has {T} steps")
            if not opts.image_size:
                widths.check(f"obs/{k}", tuple(d.shape[1:]), where, " (pass --image-size N to resize them all)")
    lowdim_keys = [("--proprio", k) for k in ([] if rerender else opts.proprio)] + [("--state", k) for k in opts.state]
    for flag, k in lowdim_keys:
        if k == "states" and flag == "--state":
            if "states" not in demo or not hasattr(demo["states"], "shape") or demo["states"].ndim != 2:
                raise DatasetError(f"{where}: key 'states' is missing or not [T, S] (keys: {sorted(demo.keys())})")
            d, label = demo["states"], "states"
        elif k not in lowdim:
            raise unknown_key("low-dim key", k, lowdim, where, flag)
        else:
            d, label = demo["obs"][k], f"obs/{k}"
        if len(d) != T:
            raise DatasetError(f"{where}: key {label!r} has {len(d)} rows, 'actions' has {T} steps")
        widths.check(label, tuple(d.shape[1:]) or (1,), where)
    if rerender:
        if "states" not in demo or not hasattr(demo["states"], "shape") or demo["states"].ndim != 2:
            raise DatasetError(f"{where}: key 'states' is missing or not [T, S]; --align rerender renders from it")
        if len(demo["states"]) != T:
            raise DatasetError(f"{where}: key 'states' has {len(demo['states'])} rows, 'actions' has {T} steps")
    if T < (2 if opts.align == "shift" else 1):
        raise DatasetError(f"{where}: key 'actions' has {T} steps; --align shift drops the first, leaving none")
    return T


@dataclass
class FilePlan:
    path: Path
    source: str
    demos: list[str]
    steps: dict[str, int]  # demo -> T in the source file
    instruction: str
    task: str
    cameras: dict[str, str]
    render: str = "benchmark"  # data.attrs["baku_render"] (baku's LIBERO demo writer); official files: benchmark


def render_of(f) -> str:
    """The render setting a file's frames were made with: ``data.attrs["baku_render"]``, else ``benchmark``
    (LIBERO's own renderer, which made the official files)."""
    v = f["data"].attrs.get("baku_render")
    return (v.decode() if isinstance(v, bytes) else str(v)) if v is not None else "benchmark"


def plan(src: str | Path, opts: "Hdf5Options") -> list[FilePlan]:
    """Open every file (metadata only) and check every demo before anything is written."""
    out, widths = [], Widths()
    for path, source in find_files(src):
        with open_file(path) as f:
            demos = demo_names(f, opts.filter_key, str(path))
            if not demos:
                raise DatasetError(f"{path}: no demo_* groups under data/")
            if opts.max_demos:
                demos = demos[: opts.max_demos]
            cameras = camera_mapping(f, demos[0], opts, str(path))
            if opts.align == "rerender":
                bad = [k for k in cameras if k not in RENDERED]
                if bad or (opts.proprio and opts.proprio != RENDERED_PROPRIO) or set(opts.state) - {"states"}:
                    raise DatasetError(f"{path}: --align rerender renders the image keys {', '.join(RENDERED)}, "
                                       f"proprio {','.join(RENDERED_PROPRIO)} (or none) and --state states; "
                                       f"got cameras {sorted(cameras)}, proprio {opts.proprio}, state {opts.state}")
            steps = {d: check_demo(f, d, cameras, opts, str(path), widths) for d in demos}
            out.append(FilePlan(path, source, demos, steps, instruction_for(f, path, opts), task_name(path), cameras,
                                render_of(f)))
    cams = {tuple(sorted(p.cameras.items())) for p in out}
    if len(cams) > 1:
        raise DatasetError(f"the files have different image keys ({sorted(cams)}); choose them with --cameras")
    return out
