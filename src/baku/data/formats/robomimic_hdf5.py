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

Alignment (``--align``). A policy must see the observation *before* the action it is trained to
output. LIBERO's scripts/create_dataset.py replays each demo and stores, for step j, the ``obs``
returned by ``env.step(actions[j])`` (after the action) next to ``states[j]`` (the state before it).
robomimic's dataset_states_to_obs.py stores ``obs[t]`` rendered from ``states[t]`` (before the
action). So (docs/data_formats.md quotes both scripts):

* ``shift`` (LIBERO's default): step t of the imported episode is ``actions[t+1]`` with ``obs[t]``
  (= the observation before ``actions[t+1]``) and ``states[t+1]``; the first step is dropped (T-1 steps).
* ``rerender``: ``actions[t]`` with the observation re-rendered from ``states[t]`` by the LIBERO
  simulator (libero_rerender.py): T steps, any image size, a simulator frame per step.
* ``none`` (robomimic's default): ``actions[t]`` with ``obs[t]`` as stored.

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
  environment name. task name: the file stem less ``_demo`` (LIBERO's task name; several
  LIBERO-90 tasks share one instruction, so ``meta.info.tasks_info`` maps each task name to its
  instruction for the evaluator).

Every demo of every file is checked before anything is written (hdf5_source.plan); a read error
later (a corrupt chunk) is a DatasetError naming file/demo/key, and an append to an existing
dataset that fails part-way is rolled back (DatasetWriter.rollback), so the dataset keeps its
episodes and statistics. Memory stays bounded by one demo: demos are read and committed one at a time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from baku.data.formats.common import (FLIPS, ResumeIndex, check_resume, concat_lowdim, existing_info, orient,
                                      progress, resize)
from baku.data.formats.hdf5_source import (RENDERED, FilePlan, instruction_from_filename, open_file, plan,  # noqa: F401
                                           read)
from baku.data.store import DatasetError, DatasetWriter, Episode

ALIGNS = ("shift", "rerender", "none")
ALIGN_NOTES = {
    "shift": "actions[t] paired with obs[t-1] (LIBERO stores obs after the action); first step dropped",
    "rerender": "actions[t] paired with the observation re-rendered from states[t] by the LIBERO simulator",
    "none": "actions[t] paired with obs[t] as stored (robomimic stores obs before the action)",
}

PRESETS: dict[str, dict[str, Any]] = {
    "libero": {
        "cameras": {"agentview_rgb": "agentview", "eye_in_hand_rgb": "eye_in_hand"},
        "proprio": ["joint_states", "gripper_states"],
        "flip": "vertical",
        "align": "shift",
        "fps": 20,  # LIBERO's control frequency
        "action_meaning": ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"],
        "suite": "libero",  # the simulated suite the files come from
        "rerender": True,  # its simulator re-renders them (--align rerender, baku.data.formats.libero_rerender)
    },
    "robomimic": {
        "cameras": None,  # every *_image key
        "proprio": ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"],
        "flip": "none",
        "align": "none",
        "fps": 20,
        "action_meaning": [],
        "suite": None,
        "rerender": False,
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
    align: str | None = None  # shift | rerender | none (None = the preset's)
    instruction: str | None = None  # one instruction for every file (overrides the file's own)
    instruction_from: str = "auto"  # auto | problem_info | filename
    filter_key: str | None = None  # only demos listed in mask/<filter_key>
    max_demos: int | None = None  # at most this many demos per file (first ones)
    progress: bool | None = None

    def resolved(self) -> "Hdf5Options":
        if self.preset not in PRESETS:
            raise DatasetError(f"unknown preset {self.preset!r}; choose one of {', '.join(PRESETS)}")
        p = PRESETS[self.preset]
        align = self.align or p["align"]
        if align not in ALIGNS:
            raise DatasetError(f"unknown alignment {align!r}; choose one of {', '.join(ALIGNS)}")
        if align == "rerender" and not p["rerender"]:
            raise DatasetError("--align rerender needs the LIBERO simulator: only for 'baku import libero'")
        # Re-rendered frames come from the suite the right way up: no flip applies.
        flip = "none" if align == "rerender" else (self.flip or p["flip"])
        if flip not in FLIPS:
            raise DatasetError(f"unknown flip {flip!r}; choose one of {', '.join(FLIPS)}")
        if self.instruction_from not in ("auto", "problem_info", "filename"):
            raise DatasetError(f"unknown instruction source {self.instruction_from!r} (auto, problem_info, filename)")
        return Hdf5Options(**{**self.__dict__, "flip": flip, "align": align,
                              "cameras": self.cameras if self.cameras is not None else p["cameras"],
                              "proprio": self.proprio if self.proprio is not None else list(p["proprio"])})


def read_demo(f, name: str, p: FilePlan, opts: Hdf5Options, renderer=None) -> Episode:
    """One demo as an Episode: images uint8[T', S, S, 3] per camera, proprio/state float32[T', D].

    T' = T - 1 under ``align="shift"`` (see the module docstring), else T.
    """
    demo = f["data"][name]
    where = f"{p.source}/{name}"
    T = p.steps[name]
    shift = opts.align == "shift"
    before = slice(1, T) if shift else slice(0, T)  # actions and states: already "before action t"
    obs_rows = slice(0, T - 1) if shift else slice(0, T)  # obs[t-1]: the observation before actions[t]
    actions = np.asarray(read(demo, "actions", where, before), dtype=np.float32)
    if actions.ndim == 1:
        actions = actions[:, None]
    n = len(actions)
    if renderer is not None:
        r = renderer.render(p.task, read(demo, "states", where), where, [RENDERED[k] for k in p.cameras])
        images = {cam: resize(r["images"][RENDERED[k]], opts.image_size) for k, cam in p.cameras.items()}
        proprio = r["proprio"] if opts.proprio else None
    else:
        images = {cam: resize(orient(read(demo, f"obs/{k}", where, obs_rows), opts.flip), opts.image_size)
                  for k, cam in p.cameras.items()}
        proprio = concat_lowdim([read(demo, f"obs/{k}", where, obs_rows) for k in opts.proprio], n,
                                opts.proprio, where)
    state = concat_lowdim([read(demo, "states", where, before) if k == "states" else
                           read(demo, f"obs/{k}", where, obs_rows) for k in opts.state], n, opts.state, where)
    return Episode(actions=actions, instruction=p.instruction, images=images, proprio=proprio, state=state,
                   task=p.task, meta={"source_file": p.source, "source_demo": name})


def _settings(opts: Hdf5Options, cameras: dict[str, str], image_size: int | None) -> dict:
    return {"preset": opts.preset, "cameras": cameras, "proprio": opts.proprio, "state": opts.state,
            "flip": opts.flip, "image_size": image_size, "filter_key": opts.filter_key, "align": opts.align}


def _render_size(plans: list[FilePlan], opts: Hdf5Options) -> int:
    """--align rerender without --image-size renders at the source frames' size (128 if none stored)."""
    if opts.image_size:
        return opts.image_size
    p = plans[0]
    with open_file(p.path) as f:
        obs = f["data"][p.demos[0]].get("obs")
        for k in p.cameras:
            if obs is not None and k in obs and obs[k].ndim == 4:
                return int(obs[k].shape[1])
    return 128


def render_setting(plans: list[FilePlan], existing: str | None) -> str:
    """The one render setting of the files' frames (``hdf5_source.render_of``); DatasetError, naming files and
    settings, when they differ from each other or from the dataset being appended to (``existing``)."""
    found = {p.render: p.source for p in plans}
    if len(found) > 1 or (existing and existing not in found):
        where = ", ".join(f"{r} ({s})" for r, s in found.items())
        old = f"; {existing} in the dataset it would append to" if existing and existing not in found else ""
        raise DatasetError(f"the files' frames were rendered with different LIBERO render settings: {where}{old}. "
                           "Import each setting into its own dataset (evaluation renders with one setting)")
    return next(iter(found))


def import_hdf5(src: str | Path, out: str | Path, opts: Hdf5Options | None = None) -> dict:
    """Import one file or a folder of files. Returns a summary (episodes written/skipped, files)."""
    opts = (opts or Hdf5Options()).resolved()
    plans = plan(src, opts)
    out = Path(out)
    image_size = _render_size(plans, opts) if opts.align == "rerender" else opts.image_size
    settings = _settings(opts, plans[0].cameras, image_size)
    check_resume(out, settings)
    render = render_setting(plans, existing_info(out).get("render"))
    renderer = None
    if opts.align == "rerender":
        from baku.data.formats.libero_rerender import Rerenderer

        renderer = Rerenderer(image_size, render)  # fails here, before writing, when the simulator is missing
        for p in plans:
            renderer.check_task(p.task, p.source)
        opts = Hdf5Options(**{**opts.__dict__, "image_size": image_size})
    preset = PRESETS[opts.preset]
    tasks = {p.task: {"name": p.task, "instruction": p.instruction} for p in plans}
    meta = {"source": opts.preset, "fps": preset["fps"], "import": settings, "image_size": image_size or 0,
            "action_meaning": preset["action_meaning"], "alignment": ALIGN_NOTES[opts.align],
            "tasks_info": {**existing_info(out).get("tasks_info", {}), **tasks}}
    if preset["suite"] is not None:
        meta["suite"], meta["render"] = preset["suite"], render
    written = skipped = 0
    try:
        with DatasetWriter(out, meta=meta) as w, w.rollback_on_error():  # a failed append: as it was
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
                            ep = read_demo(f, name, p, opts, renderer)
                            try:
                                w.add(ep)
                            except DatasetError as e:
                                hint = " (different image sizes: pass --image-size)" if "images." in str(e) else ""
                                raise DatasetError(f"{p.source}/{name}: {e}{hint}") from None
                            written += 1
                            bar.update(1)
            finally:
                bar.close()
    finally:
        if renderer is not None:
            renderer.close()
    return {"out": str(out), "files": len(plans), "written": written, "skipped": skipped,
            "episodes": written + skipped, "align": opts.align}
