"""Import LIBERO and robomimic demonstration files (the robomimic HDF5 layout) into a baku dataset.

Source layout (one file per task for LIBERO, e.g. ``KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5``)::

    data/                     attrs: env_args (JSON), total, [LIBERO: problem_info (JSON with
                              language_instruction), num_demos, bddl_file_name, ...]
      demo_0/                 attrs: num_samples
        actions               float[T, A]
        obs/<key>             images uint8[T, H, W, 3] (LIBERO: agentview_rgb, eye_in_hand_rgb;
                              robomimic: <camera>_image) and low-dim float[T, D] (LIBERO:
                              joint_states [T,7], gripper_states [T,2], ee_pos, ee_ori, ...)
        states, rewards, dones
    mask/<filter>             optional lists of demo names (robomimic train/valid splits)

Mapping (``preset`` gives the defaults, every part can be overridden):

* cameras: source image key -> baku camera name. LIBERO: agentview_rgb -> agentview,
  eye_in_hand_rgb -> eye_in_hand. robomimic: every ``*_image`` key, less the suffix.
* proprio: low-dim obs keys concatenated in the given order. LIBERO: joint_states +
  gripper_states (9-d, as in the BAKU paper). robomimic: robot0_eef_pos + robot0_eef_quat +
  robot0_gripper_qpos (9-d, robomimic's standard image configs).
* state: optional low-dim keys (or ``states``, the flattened MuJoCo state) -> baku ``state``.
* flip: LIBERO frames are stored upside down (OpenGL convention); the preset flips rows
  ("vertical"), as BAKU's generate_libero.py does. robomimic files are already upright.
* instruction: LIBERO's ``problem_info.language_instruction``; else derived from the file
  name (scene prefix dropped, underscores -> spaces); robomimic: ``--instruction`` or the
  environment name. task name: the file stem less ``_demo``.

Memory stays bounded by one demo: demos are read and committed one at a time.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from baku.data.formats.common import (FLIPS, ResumeIndex, camera_name, check_resume, concat_lowdim, orient, progress,
                                      resize, unknown_key)
from baku.data.store import DatasetError, DatasetWriter, Episode

PRESETS: dict[str, dict[str, Any]] = {
    "libero": {
        "cameras": {"agentview_rgb": "agentview", "eye_in_hand_rgb": "eye_in_hand"},
        "proprio": ["joint_states", "gripper_states"],
        "flip": "vertical",
        "fps": 20,  # LIBERO's control frequency
        "action_meaning": ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"],
    },
    "robomimic": {
        "cameras": None,  # every *_image key
        "proprio": ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"],
        "flip": "none",
        "fps": 20,
        "action_meaning": [],
    },
}


@dataclass
class Hdf5Options:
    """What to take from each file. ``None`` fields take the preset's default."""

    preset: str = "libero"
    cameras: dict[str, str] | None = None  # source obs key -> camera name ({} = no images)
    proprio: list[str] | None = None  # obs keys concatenated into proprio ([] = none)
    state: list[str] = field(default_factory=list)  # obs keys (or "states") concatenated into state
    flip: str | None = None
    image_size: int | None = None  # square resize target (None = keep the source size)
    instruction: str | None = None  # one instruction for every file (overrides the file's own)
    instruction_from: str = "auto"  # auto | problem_info | filename
    filter_key: str | None = None  # only demos listed in mask/<filter_key>
    max_demos: int | None = None  # at most this many demos per file (first ones)
    progress: bool | None = None

    def resolved(self) -> "Hdf5Options":
        if self.preset not in PRESETS:
            raise DatasetError(f"unknown preset {self.preset!r}; choose one of {', '.join(PRESETS)}")
        p = PRESETS[self.preset]
        flip = self.flip or p["flip"]
        if flip not in FLIPS:
            raise DatasetError(f"unknown flip {flip!r}; choose one of {', '.join(FLIPS)}")
        if self.instruction_from not in ("auto", "problem_info", "filename"):
            raise DatasetError(f"unknown instruction source {self.instruction_from!r} (auto, problem_info, filename)")
        return Hdf5Options(**{**self.__dict__, "flip": flip,
                              "cameras": self.cameras if self.cameras is not None else p["cameras"],
                              "proprio": self.proprio if self.proprio is not None else list(p["proprio"])})


def _h5py():
    try:
        import h5py
    except ImportError:
        raise DatasetError("reading HDF5 files needs h5py: pip install 'baku[libero]'") from None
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


def instruction_for(f, path: Path, opts: Hdf5Options) -> str:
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


def _obs_keys(demo) -> tuple[list[str], list[str]]:
    """(image keys, low-dim keys) of a demo's obs group."""
    images, lowdim = [], []
    for k, d in demo["obs"].items():
        if d.ndim == 4 and d.shape[-1] == 3 and d.dtype == np.uint8:
            images.append(k)
        elif d.ndim in (1, 2) and (np.issubdtype(d.dtype, np.number) or d.dtype == bool):
            lowdim.append(k)
    return sorted(images), sorted(lowdim)


def check_keys(f, demo_name: str, opts: Hdf5Options, where: str) -> dict[str, str]:
    """Validate the options against one demo; returns the camera mapping to use."""
    demo = f["data"][demo_name]
    if "actions" not in demo:
        raise DatasetError(f"{where}/{demo_name}: key 'actions' is missing (keys: {sorted(demo.keys())})")
    if "obs" not in demo:
        raise DatasetError(f"{where}/{demo_name}: group 'obs' is missing (keys: {sorted(demo.keys())})")
    images, lowdim = _obs_keys(demo)
    cameras = opts.cameras if opts.cameras is not None else {k: camera_name(k) for k in images if
                                                             k.endswith("_image") or k.endswith("_rgb")}
    for k in cameras:
        if k not in images:
            raise unknown_key("image key", k, images, f"{where}/{demo_name}", "--cameras")
    if len(set(cameras.values())) != len(cameras):
        raise DatasetError(f"{where}: two image keys map to the same camera name: {cameras}")
    for flag, keys in (("--proprio", opts.proprio or []), ("--state", opts.state)):
        for k in keys:
            if k == "states" and flag == "--state" and "states" in demo:
                continue
            if k not in lowdim:
                raise unknown_key("low-dim key", k, lowdim, f"{where}/{demo_name}", flag)
    return cameras


def read_demo(f, name: str, cameras: dict[str, str], opts: Hdf5Options, instruction: str, task: str,
              source: str) -> Episode:
    """One demo as an Episode: images uint8[T, S, S, 3] per camera, proprio/state float32[T, D]."""
    demo = f["data"][name]
    where = f"{source}/{name}"
    actions = np.asarray(demo["actions"][()], dtype=np.float32)
    if actions.ndim == 1:
        actions = actions[:, None]
    T = len(actions)
    images = {}
    for key, cam in cameras.items():
        frames = demo["obs"][key][()]
        if len(frames) != T:
            raise DatasetError(f"{where}: obs/{key} has {len(frames)} frames, actions have {T}")
        images[cam] = resize(orient(frames, opts.flip), opts.image_size)
    proprio = concat_lowdim([demo["obs"][k][()] for k in opts.proprio or []], T, opts.proprio or [], where)
    state = concat_lowdim([demo[k][()] if k == "states" else demo["obs"][k][()] for k in opts.state], T,
                          opts.state, where)
    return Episode(actions=actions, instruction=instruction, images=images, proprio=proprio, state=state,
                   task=task, meta={"source_file": source, "source_demo": name})


@dataclass
class _Plan:
    path: Path
    source: str
    demos: list[str]
    instruction: str
    task: str
    cameras: dict[str, str]


def plan(src: str | Path, opts: Hdf5Options) -> list[_Plan]:
    """Open every file once (metadata only) and check it before anything is written."""
    out = []
    for path, source in find_files(src):
        with open_file(path) as f:
            demos = demo_names(f, opts.filter_key, str(path))
            if not demos:
                raise DatasetError(f"{path}: no demo_* groups under data/")
            if opts.max_demos:
                demos = demos[: opts.max_demos]
            cameras = check_keys(f, demos[0], opts, str(path))
            out.append(_Plan(path, source, demos, instruction_for(f, path, opts), task_name(path), cameras))
    cams = {tuple(sorted(p.cameras.items())) for p in out}
    if len(cams) > 1:
        raise DatasetError(f"the files have different image keys ({sorted(cams)}); choose them with --cameras")
    return out


def _settings(opts: Hdf5Options, cameras: dict[str, str]) -> dict:
    return {"preset": opts.preset, "cameras": cameras, "proprio": opts.proprio, "state": opts.state,
            "flip": opts.flip, "image_size": opts.image_size, "filter_key": opts.filter_key}


def import_hdf5(src: str | Path, out: str | Path, opts: Hdf5Options | None = None) -> dict:
    """Import one file or a folder of files. Returns a summary (episodes written/skipped, files)."""
    opts = (opts or Hdf5Options()).resolved()
    plans = plan(src, opts)
    out = Path(out)
    settings = _settings(opts, plans[0].cameras)
    check_resume(out, settings)
    preset = PRESETS[opts.preset]
    meta = {"source": opts.preset, "fps": preset["fps"], "import": settings,
            "image_size": opts.image_size or 0, "action_meaning": preset["action_meaning"]}
    if opts.preset == "libero":
        meta["suite"] = "libero"
    written = skipped = 0
    with DatasetWriter(out, meta=meta) as w:
        done = ResumeIndex(w)
        bar = progress(sum(len(p.demos) for p in plans), f"import {opts.preset}", opts.progress)
        try:
            for p in plans:
                todo = [d for d in p.demos if (p.source, d) not in done]
                skipped += len(p.demos) - len(todo)
                bar.update(len(p.demos) - len(todo))
                if not todo:
                    continue
                bar.set_postfix_str(p.task[:40])
                with open_file(p.path) as f:
                    for name in todo:
                        ep = read_demo(f, name, p.cameras, opts, p.instruction, p.task, p.source)
                        try:
                            w.add(ep)
                        except DatasetError as e:
                            hint = " (different image sizes: pass --image-size)" if "images." in str(e) else ""
                            raise DatasetError(f"{p.source}/{name}: {e}{hint}") from None
                        written += 1
                        bar.update(1)
        finally:
            bar.close()
    return {"out": str(out), "files": len(plans), "written": written, "skipped": skipped,
            "episodes": written + skipped}
