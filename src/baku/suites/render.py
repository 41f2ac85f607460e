"""Headless MuJoCo rendering: backend selection, render settings, clear errors.

Render settings are part of a dataset's identity: a policy trained on images rendered one
way is evaluated on images rendered the same way. Two settings:

- ``default``: MuJoCo's visuals as the model file defines them (shadows, reflections, 4x MSAA).
- ``fast``: shadows, reflections and multisampling off, switched on the *model* before the
  first render (``light_castshadow``, ``mat_reflectance``, ``vis.quality.offsamples``).
  ~10-15x faster on a CPU (Mesa llvmpipe). Switching the viewer's scene flags instead gave
  all-black frames for the second env of a process, so we never do that.

The backend is chosen by ``MUJOCO_GL`` before ``mujoco`` is imported; we default it to
``egl`` (an unset value makes MuJoCo-based packages try ``glfw``, which needs a display).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

RENDER_SETTINGS = ("fast", "default")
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
    if setting == "fast":
        model.light_castshadow[:] = 0
        model.mat_reflectance[:] = 0
        model.vis.quality.offsamples = 0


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
        try:
            self._renderer = mujoco.Renderer(model, self.size, self.size)
        except Exception as e:  # noqa: BLE001  GL context creation failures come as several types
            raise RenderBackendError(backend_help(f"{type(e).__name__}: {e}")) from None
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
        self._renderer.update_scene(data, camera=self.camera_id(camera))
        img = self._renderer.render()
        if self.flip:
            img = img[::-1, ::-1]
        return np.ascontiguousarray(img)

    def close(self) -> None:
        r, self._renderer = getattr(self, "_renderer", None), None
        if r is not None:
            try:
                r.close()
            except Exception:  # noqa: BLE001  closing a dead context at interpreter exit
                pass
