"""Our renderer beside other MuJoCo renderers in one process (issue 10, item 16).

gymnasium's ``MujocoRenderer`` makes its GL context current only when it is created; our
``CameraRenderer`` must leave the thread's current context as it found it (creation,
render, close), and its own frames must not depend on what else was created. Each frame
is compared with a reference rendered when that renderer was alone.

The two tiny models differ in their plane texture (checker vs gradient) so that a frame
drawn with the other context's GL objects comes out visibly different (it did: up to 249
of 255 before the fix).
"""

from __future__ import annotations

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("gymnasium")

XML = """<mujoco><visual><global offwidth='64' offheight='64'/></visual>
<asset><texture name='t' type='2d' builtin='{builtin}' rgb1='{rgb}' rgb2='1 1 1' width='64' height='64'/>
<material name='m' texture='t' texrepeat='4 4'/></asset>
<worldbody><light pos='0 0 3'/><geom type='plane' size='2 2 .1' material='m'/>
<geom type='box' size='.3 .3 .3' pos='0 0 .3' rgba='1 1 0 1'/>
<camera name='cam' pos='0 -2 1.5' xyaxes='1 0 0 0 .6 .8'/></worldbody></mujoco>"""


def _scene(builtin: str, rgb: str):
    model = mujoco.MjModel.from_xml_string(XML.format(builtin=builtin, rgb=rgb))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def _gym(model, data):
    from gymnasium.envs.mujoco.mujoco_rendering import MujocoRenderer

    return MujocoRenderer(model, data, width=64, height=64, camera_name="cam")


def _diff(a: np.ndarray, b: np.ndarray) -> int:
    return int(np.abs(a.astype(np.int16) - b.astype(np.int16)).max())


@pytest.fixture
def scenes():
    return _scene("checker", "1 0 0"), _scene("gradient", "0 0 1")


def test_ours_then_gymnasium_then_ours_again(scenes):
    from baku.suites.render import CameraRenderer

    (ma, da), (mb, db) = scenes
    ours = CameraRenderer(ma, 64, flip=False)
    ref = ours.render(da, "cam")  # alone in the process
    gym = _gym(mb, db)
    gref = gym.render("rgb_array").copy()  # gymnasium's own context is current right after creation
    assert _diff(gref, ref) > 50  # the two scenes look different: a mix-up would show
    try:
        assert _diff(ours.render(da, "cam"), ref) == 0
        # gymnasium renders into whatever is current: ours must have put its context back
        assert _diff(gym.render("rgb_array"), gref) == 0
        foreign = mujoco.Renderer(mb, 64, 64)  # makes itself current at creation and each render
        foreign.update_scene(db, camera="cam")
        foreign.render()
        assert _diff(ours.render(da, "cam"), ref) == 0
        foreign.close()
        assert _diff(ours.render(da, "cam"), ref) == 0
    finally:
        ours.close()
        gym.close()


def test_gymnasium_created_first_survives_our_create_render_and_close(scenes):
    from baku.suites.render import CameraRenderer

    (ma, da), (mb, db) = scenes
    gym = _gym(mb, db)
    gref = gym.render("rgb_array").copy()
    try:
        ours = CameraRenderer(ma, 64, flip=False)  # creating a context makes it current (EGL: releases the old)
        assert _diff(gym.render("rgb_array"), gref) == 0
        first = ours.render(da, "cam")
        assert _diff(first, gref) > 50
        assert _diff(gym.render("rgb_array"), gref) == 0
        second = CameraRenderer(ma, 64, flip=False)  # two of ours and a foreign one, interleaved
        assert _diff(second.render(da, "cam"), first) == 0
        assert _diff(ours.render(da, "cam"), first) == 0
        assert _diff(gym.render("rgb_array"), gref) == 0
        ours.close()  # freeing a context releases the thread's current one (eglReleaseThread)
        second.close()
        assert _diff(gym.render("rgb_array"), gref) == 0
        with pytest.raises(RuntimeError, match="after close"):
            ours.render(da, "cam")
    finally:
        gym.close()


def test_metaworld_frames_unchanged_by_a_gymnasium_renderer_on_another_env():
    """The user's case: baku's Meta-World env beside Meta-World's own ``env.render()`` (gymnasium)."""
    pytest.importorskip("metaworld")
    from baku.suites import get_suite

    suite = get_suite("metaworld")
    ours = suite.make_env("drawer-close-v3", image_size=32)
    ref = ours.reset(1_000_000_000)["images"]["pixels"]
    other = suite.make_env("reach-v3", image_size=32, images=False)  # no renderer of ours
    other.reset(1_000_000_001)
    raw = other._env
    raw.render_mode, raw.width, raw.height = "rgb_array", 64, 64
    try:
        from gymnasium.envs.mujoco.mujoco_rendering import MujocoRenderer

        raw.mujoco_renderer = MujocoRenderer(raw.model, raw.data, width=64, height=64, camera_name="corner")
        theirs = raw.render().copy()
        again = ours.reset(1_000_000_000)["images"]["pixels"]
        assert _diff(again, ref) == 0
        assert _diff(raw.render(), theirs) == 0
    finally:
        raw.mujoco_renderer.close()
        ours.close()
        other.close()
