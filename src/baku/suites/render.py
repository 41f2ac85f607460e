"""Headless MuJoCo rendering: backend selection, render settings, clear errors.

Render settings are part of a dataset's identity: a policy trained on images rendered one
way is evaluated on images rendered the same way. Three settings:

- ``default``: MuJoCo's visuals as the model file defines them (shadows, reflections, 4x MSAA).
- ``fast``: shadows, reflections and multisampling off, switched on the *model* before the
  first render (``light_castshadow``, ``mat_reflectance``, ``vis.quality.offsamples``).
  ~10-15x faster on a CPU (Mesa llvmpipe). Switching the viewer's scene flags instead gave
  all-black frames for the second env of a process, so we never do that.
- ``lowpoly``: ``fast`` and, in addition, every mesh drawn with about a tenth of its
  triangles (``baku.suites.lowpoly``; the physics is untouched): ~2x faster again on
  Meta-World, where the Sawyer's meshes are most of a frame's cost.

The backend is chosen by ``MUJOCO_GL`` before ``mujoco`` is imported; we default it to
``egl`` (an unset value makes MuJoCo-based packages try ``glfw``, which needs a display).

**Sharing a process with other MuJoCo renderers.** An OpenGL context is *current* per
thread, and GL calls go to whichever context is current. ``mujoco.Renderer`` (ours) makes
its own context current before each render, so our frames are right whatever else exists.
gymnasium's ``MujocoRenderer`` (Meta-World's ``env.render()``) does not: it makes its
context current once, at creation, and then renders into whatever is current. After one of
ours had rendered, its frames came out of our context, with our model's textures and
buffers (wrong images, silently). MuJoCo's EGL context also calls ``eglReleaseThread`` when
created and freed, which unbinds any other context of the thread. So every GL-touching
call of ``CameraRenderer`` (create, render, close) saves the thread's current context and
makes it current again afterwards (``_KeepCurrent``) unless it was one of ours or none.
With only our renderers (``baku eval``) that is one ``eglGetCurrentContext`` per frame.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

RENDER_SETTINGS = ("fast", "default", "lowpoly")
WORKING_BACKENDS = {
    "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0",
    "osmesa": "libosmesa6",
}


class RenderBackendError(RuntimeError):
    """The OpenGL backend did not start; the message says which MUJOCO_GL values work."""


def setup_environment() -> None:
    """Choose safe defaults for headless rendering; call before ``import mujoco``."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    if os.environ["MUJOCO_GL"] == "egl":
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    elif os.environ["MUJOCO_GL"] == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    # Mesa otherwise writes its shader cache under the home folder.
    cache = Path(os.environ.get("BAKU_CACHE_DIR", ".cache")).absolute() / "mesa"
    if "MESA_SHADER_CACHE_DIR" not in os.environ:
        try:
            cache.mkdir(parents=True, exist_ok=True)
            os.environ["MESA_SHADER_CACHE_DIR"] = str(cache)
        except OSError:
            pass  # read-only working folder: Mesa falls back to its default


def backend_help(error: BaseException | str) -> str:
    gl = os.environ.get("MUJOCO_GL", "<unset>")
    works = "; ".join(f"MUJOCO_GL={k} (Debian packages: {v})" for k, v in WORKING_BACKENDS.items())
    return (f"MuJoCo could not start an OpenGL context with MUJOCO_GL={gl} ({error}). On a headless machine use "
            f"{works}, e.g. `apt-get install -y {WORKING_BACKENDS['egl']} libosmesa6`. MUJOCO_GL=glfw needs a "
            f"display.")


def import_mujoco():
    """``import mujoco`` with the backend checks above; raises RenderBackendError with help."""
    setup_environment()
    gl = os.environ["MUJOCO_GL"]
    if gl not in ("egl", "osmesa", "glfw", "disable", "disabled", "off", "false", "0"):
        raise RenderBackendError(backend_help(f"unknown value {gl!r}"))
    if gl == "glfw" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        # Checked here: GLFW would only fail later, with warnings and a half-built renderer.
        raise RenderBackendError(backend_help("no DISPLAY or WAYLAND_DISPLAY is set"))
    try:
        import mujoco
    except Exception as e:  # noqa: BLE001  mujoco raises RuntimeError/ImportError for bad backends
        raise RenderBackendError(backend_help(f"{type(e).__name__}: {e}")) from None
    return mujoco


def apply_render_setting(model, setting: str) -> None:
    """Switch a MjModel's visuals for ``setting``; must run before the first render."""
    if setting not in RENDER_SETTINGS:
        raise ValueError(f"unknown render setting {setting!r}; choose one of {list(RENDER_SETTINGS)}")
    if setting in ("fast", "lowpoly"):
        model.light_castshadow[:] = 0
        model.mat_reflectance[:] = 0
        model.vis.quality.offsamples = 0
    if setting == "lowpoly":
        from baku.suites.lowpoly import simplify_render_meshes
        simplify_render_meshes(model)


def _gl_backend() -> str:
    return os.environ.get("MUJOCO_GL", "").lower()


def _context_id(ctx) -> int | None:
    """A comparable id of a native context handle (EGL/OSMesa pointer, GLFW window); None if null."""
    if ctx is None or not ctx:
        return None
    import ctypes

    addr = getattr(ctx, "address", None)  # PyOpenGL's opaque pointers (EGL)
    if addr is None:
        try:
            addr = ctypes.cast(ctx, ctypes.c_void_p).value
        except (TypeError, ctypes.ArgumentError):
            addr = id(ctx)
    return addr or None


class _KeepCurrent:
    """``with _KeepCurrent():`` restores the thread's current GL context on exit.

    Does nothing when no context was current or when it was one of ours (``OURS``: ours
    make themselves current before each render, so they need no restoring). EGL: display,
    draw and read surfaces and context; OSMesa: context and its colour buffer (pointer,
    type, size); GLFW: the window. A restore that fails warns (the other renderer's next
    frame cannot be right) rather than raising over a frame that was rendered correctly.
    """

    OURS: set[int] = set()

    def __init__(self):
        self.backend, self.saved = _gl_backend(), None

    def __enter__(self):
        try:
            self.saved = self._save()
        except Exception:  # noqa: BLE001  no GL bindings for this backend: nothing to keep
            self.saved = None
        return self

    def _save(self):
        if self.backend == "egl":
            from mujoco.egl import egl_ext as EGL

            ctx = EGL.eglGetCurrentContext()
            if _context_id(ctx) in self.OURS | {None}:
                return None
            return (ctx, EGL.eglGetCurrentDisplay(), EGL.eglGetCurrentSurface(EGL.EGL_DRAW),
                    EGL.eglGetCurrentSurface(EGL.EGL_READ))
        if self.backend == "osmesa":
            from OpenGL import osmesa

            ctx = osmesa.OSMesaGetCurrentContext()
            if _context_id(ctx) in self.OURS | {None}:
                return None
            width, height, _, buffer = osmesa.OSMesaGetColorBuffer(ctx)
            return (ctx, buffer, osmesa.OSMesaGetIntegerv(osmesa.OSMESA_TYPE), width, height)
        if self.backend == "glfw":
            import glfw

            win = glfw.get_current_context()
            return None if _context_id(win) in self.OURS | {None} else (win,)
        return None

    def __exit__(self, *exc):
        if self.saved is None:
            return False
        ok = True
        if self.backend == "egl":
            from mujoco.egl import egl_ext as EGL

            ctx, display, draw, read = self.saved
            ok = bool(EGL.eglMakeCurrent(display, draw, read, ctx))
        elif self.backend == "osmesa":
            from OpenGL import osmesa

            ok = bool(osmesa.OSMesaMakeCurrent(*self.saved))
        elif self.backend == "glfw":
            import glfw

            glfw.make_context_current(self.saved[0])
        if not ok:
            warnings.warn("baku's renderer could not make the OpenGL context that was current before it "
                          "rendered current again; another MuJoCo renderer in this thread that relies on its "
                          "context staying current (gymnasium's) will not render correctly until it makes "
                          "its own context current", RuntimeWarning, stacklevel=3)
        return False


class CameraRenderer:
    """Renders named cameras of one MjModel/MjData into uint8[H, W, 3] upright images.

    ``flip``: MuJoCo's offscreen buffer for Meta-World's corner cameras comes out upside
    down; rotating by 180 degrees (``[::-1, ::-1]``) gives the physically correct view
    (flipping rows only, as the reference does, is upright but mirrored left-right).
    """

    def __init__(self, model, size: int, flip: bool = True):
        mujoco = import_mujoco()
        self._mujoco, self.model, self.size, self.flip = mujoco, model, int(size), flip
        if model.vis.global_.offwidth < size or model.vis.global_.offheight < size:
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
            model.vis.global_.offheight = max(model.vis.global_.offheight, size)
        self._renderer, self._ctx_id = None, None
        try:
            with _KeepCurrent():  # creation makes the new context current (EGL: releases the old one)
                self._renderer = mujoco.Renderer(model, self.size, self.size)
        except Exception as e:  # noqa: BLE001  GL context creation failures come as several types
            raise RenderBackendError(backend_help(f"{type(e).__name__}: {e}")) from None
        gl = getattr(self._renderer, "_gl_context", None)
        self._ctx_id = _context_id(getattr(gl, "_context", None))
        if self._ctx_id is not None:
            _KeepCurrent.OURS.add(self._ctx_id)
        self._ids: dict[str, int] = {}

    def camera_names(self) -> list[str]:
        return [self.model.camera(i).name for i in range(self.model.ncam)]

    def camera_id(self, name: str) -> int:
        if name not in self._ids:
            cid = self._mujoco.mj_name2id(self.model, self._mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cid < 0:
                raise ValueError(f"camera {name!r} does not exist; cameras: {', '.join(self.camera_names())}")
            self._ids[name] = cid
        return self._ids[name]

    def render(self, data, camera: str) -> np.ndarray:
        """uint8[size, size, 3], a fresh contiguous array."""
        if self._renderer is None:
            raise RuntimeError("render() called after close()")
        self._renderer.update_scene(data, camera=self.camera_id(camera))
        with _KeepCurrent():  # mujoco.Renderer.render makes our context current first
            img = self._renderer.render()
        if self.flip:
            img = img[::-1, ::-1]
        return np.ascontiguousarray(img)

    def close(self) -> None:
        r, self._renderer = getattr(self, "_renderer", None), None
        if r is None:
            return
        try:
            with _KeepCurrent():  # freeing releases the thread's current context (eglReleaseThread)
                gl = getattr(r, "_gl_context", None)
                if gl is not None and getattr(r, "_mjr_context", None) is not None:
                    # mujoco.Renderer.close frees the GL context before the MjrContext, whose GL
                    # objects would then be deleted in whatever context is current: free them in ours.
                    gl.make_current()
                    r._mjr_context.free()
                    r._mjr_context = None
                r.close()
        except Exception:  # noqa: BLE001  closing a dead context at interpreter exit
            pass
        # After the close: a context of ours current at entry must not be "restored" once freed.
        _KeepCurrent.OURS.discard(getattr(self, "_ctx_id", None))
