"""LIBERO's render settings and what makes its renders cheaper (``baku.suites.libero`` uses this).

Where a LIBERO env step's time went (two 128 px cameras, Mesa llvmpipe, 2-vCPU AMD EPYC Zen 3,
``benchmarks/libero_render.py``): ~415k mesh triangles per scene (400k of them in visual meshes,
stored one vertex per corner) drawn twice per step with 4x multisampling, ~150 ms, against ~15 ms of
physics; textures (194 MB) cost nothing per frame. A reset cost 5-7 s: robosuite's ``hard_reset``
recompiles the model from its XML (~1.3 s), makes a new OpenGL context and uploads every texture and
mesh again (~1.9 s), and 24 frames were rendered of which one pair is ever read (2 by robosuite's
reset, 2 by ``set_init_state``, 2 in each of the 10 warm-up steps).

Settings:

- ``benchmark``: the frames of LIBERO's own renderer, pixel for pixel (what the official datasets
  were rendered with; ``baku import libero`` records it). What is saved changes no pixel: the XML's
  compiled model is kept and copied at each reset (the XML is the same at every reset of a task;
  a different one is compiled), the render context made for it is kept with it, so nothing is
  uploaded again, and no frame is rendered during a reset except in the last warm-up step, whose
  images the episode starts from (the cameras still sample at the same physics substep).
- ``fast``: ``benchmark`` and multisampling off (Meta-World's ``fast``: shadows, reflections and
  MSAA off; LIBERO's lights cast no shadows and no reflective plane is drawn, so MSAA is the change).
- ``lowpoly``: ``fast`` and every visual-only mesh drawn with about a tenth of its triangles
  (``baku.suites.lowpoly`` over welded vertices): ~415k -> ~48k triangles on LIBERO-10 task 0.
  Collision meshes and every compiled physical quantity are untouched: the physics is identical.

The setting is applied to the compiled model before its render context exists, once per XML.
"""

from __future__ import annotations

import copy
from contextlib import contextmanager

import numpy as np

from baku.suites.base import SuiteError

RENDER_SETTINGS = ("benchmark", "fast", "lowpoly")
DEFAULT = "benchmark"
"""Official LIBERO files were rendered this way; a dataset that records no setting was too."""
LOWPOLY_RATIO, LOWPOLY_ERROR = 0.1, 0.01


def check_setting(render: str | None) -> str:
    """The setting's name (None = ``benchmark``); SuiteError naming the valid ones otherwise."""
    render = DEFAULT if render in (None, "") else render
    if render not in RENDER_SETTINGS:
        raise SuiteError(f"unknown LIBERO render setting {render!r}; choose one of {', '.join(RENDER_SETTINGS)} "
                         f"(benchmark: the official datasets' frames, pixel for pixel)")
    return render


def visual_meshes(model) -> set[int]:
    """Mesh ids that only non-colliding geoms (contype = conaffinity = 0) draw."""
    used: dict[int, bool] = {}
    for g in np.flatnonzero(model.geom_dataid >= 0):
        if int(model.geom_type[g]) != 7:  # mjGEOM_MESH
            continue
        mid = int(model.geom_dataid[g])
        collides = bool(model.geom_contype[g] or model.geom_conaffinity[g])
        used[mid] = used.get(mid, False) or collides
    return {m for m, collides in used.items() if not collides}


def apply_setting(model, setting: str) -> dict:
    """Change a freshly compiled ``mujoco.MjModel``'s visuals for ``setting``; returns what changed."""
    if setting == "benchmark":
        return {}
    from baku.suites.render import apply_render_setting

    apply_render_setting(model, "fast")
    if setting != "lowpoly":
        return {"offsamples": 0}
    from baku.suites.lowpoly import simplify_render_meshes

    return {"offsamples": 0, **simplify_render_meshes(model, LOWPOLY_RATIO, LOWPOLY_ERROR, weld=True,
                                                      meshes=visual_meshes(model))}


class RenderState:
    """One env's compiled model, its render context and whether renders are skipped right now."""

    def __init__(self, setting: str):
        self.setting = check_setting(setting)
        self.xml: str | None = None
        self.model = None  # mujoco.MjModel as compiled from ``xml``, with the setting applied; never simulated
        self.ctx = None  # robosuite's render context made for ``model``
        self.changes: dict = {}
        self.skip = False
        self.renders = 0
        self.compiles = 0

    def sim_for(self, xml: str):
        """A robosuite MjSim on a copy of the compiled model of ``xml`` (compiled once per XML)."""
        import mujoco
        from robosuite.utils.binding_utils import MjSim

        if xml != self.xml:
            model = mujoco.MjModel.from_xml_string(xml)
            self.changes = apply_setting(model, self.setting)
            self.xml, self.model, self.ctx = xml, model, None
            self.compiles += 1
        sim = MjSim(copy.copy(self.model))
        if self.ctx is not None:  # the same assets: the context's textures and meshes are still right
            self.ctx.sim, self.ctx.model, self.ctx.data = sim, sim.model, sim.data
            sim._render_context_offscreen = self.ctx
        sim.render = self._gated(sim)
        return sim

    def _gated(self, sim):
        plain = type(sim).render.__get__(sim)

        def render(width=None, height=None, *args, depth=False, **kwargs):
            if self.skip:  # a frame nobody reads: the observable still samples at its substep
                rgb = np.zeros((height, width, 3), np.uint8)
                return (rgb, np.zeros((height, width), np.float32)) if depth else rgb
            self.renders += 1
            return plain(width, height, *args, depth=depth, **kwargs)
        return render

    def keep_context(self, sim) -> None:
        """Before robosuite frees ``sim``: keep its render context if it was made for our model."""
        ctx = getattr(sim, "_render_context_offscreen", None) if sim is not None else None
        if self.ctx is None and ctx is not None and getattr(ctx, "model", None) is not None:
            self.ctx = ctx

    def close(self) -> None:
        self.ctx = self.model = self.xml = None

    @contextmanager
    def skipping(self):
        self.skip = True
        try:
            yield
        finally:
            self.skip = False


def _initialize_sim(env, xml_string=None):
    """robosuite's ``MujocoEnv._initialize_sim``, through the env's RenderState."""
    xml = xml_string if xml_string else env.model.get_xml()
    if env._xml_processor is not None:
        xml = env._xml_processor(xml)
    env.sim = env._baku_render.sim_for(xml)
    env.sim.forward()
    env.initialize_time(env.control_freq)


def _destroy_sim(env):
    env._baku_render.keep_context(env.sim)
    type(env)._destroy_sim(env)


def attach(env, state: RenderState) -> None:
    """Route ``env`` (a robosuite env) through ``state`` from now on (instance attributes only)."""
    env._baku_render = state
    env._initialize_sim = _initialize_sim.__get__(env)
    env._destroy_sim = _destroy_sim.__get__(env)


@contextmanager
def building(state: RenderState):
    """While a LIBERO env is constructed, its first model compiles through ``state`` too (robosuite compiles
    and makes its render context inside the constructor). Every robosuite env built meanwhile does."""
    from robosuite.environments.base import MujocoEnv

    plain = MujocoEnv.__dict__["_initialize_sim"]

    def first(env, xml_string=None):
        env._baku_render = state
        return _initialize_sim(env, xml_string)

    MujocoEnv._initialize_sim = first
    try:
        yield
    finally:
        MujocoEnv._initialize_sim = plain


def warm_up(wrapper, state: RenderState, init_state: np.ndarray, steps: int, noop: np.ndarray, cameras: int):
    """``reset`` + ``set_init_state`` + ``steps`` no-op steps with no render but the last step's; returns
    that step's raw observation. RuntimeError if the cameras did not sample in it (never seen: robosuite's
    camera observables sample once per control step, at its first or second physics substep)."""
    with state.skipping():
        wrapper.reset()
        raw = wrapper.set_init_state(init_state)
        for _ in range(steps - 1):
            raw, _, _, _ = wrapper.step(noop)
    before = state.renders
    if steps:
        raw, _, _, _ = wrapper.step(noop)
    if cameras and state.renders - before < cameras:
        raise RuntimeError(f"LIBERO's cameras rendered {state.renders - before} of {cameras} images in the last "
                           "warm-up step; its observation would hold skipped frames")
    return raw
