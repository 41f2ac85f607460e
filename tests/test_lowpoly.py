"""The lowpoly render setting draws fewer triangles and leaves the physics exactly as it was."""

from __future__ import annotations

import re
import sys

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("meshoptimizer")

from baku.suites.base import SuiteError  # noqa: E402
from baku.suites.lowpoly import MIN_FACES, simplify_render_meshes, simplify_triangles  # noqa: E402
from baku.suites.render import CameraRenderer, apply_render_setting  # noqa: E402


def _sphere(n_lat: int = 40, n_lon: int = 60, r: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """A UV sphere: float[V, 3] vertices and int[F, 3] outward triangles (F = 2 * n_lon * (n_lat - 1))."""
    verts = [[0.0, 0.0, r]]
    for i in range(1, n_lat):
        th = np.pi * i / n_lat
        for j in range(n_lon):
            ph = 2 * np.pi * j / n_lon
            verts.append([r * np.sin(th) * np.cos(ph), r * np.sin(th) * np.sin(ph), r * np.cos(th)])
    verts.append([0.0, 0.0, -r])
    faces, last = [], len(verts) - 1
    ring = lambda i, j: 1 + (i - 1) * n_lon + (j % n_lon)  # noqa: E731
    for j in range(n_lon):
        faces.append([0, ring(1, j), ring(1, j + 1)])
        faces.append([last, ring(n_lat - 1, j + 1), ring(n_lat - 1, j)])
    for i in range(1, n_lat - 1):
        for j in range(n_lon):
            a, b, c, d = ring(i, j), ring(i, j + 1), ring(i + 1, j), ring(i + 1, j + 1)
            faces += [[a, c, b], [b, c, d]]
    return np.array(verts), np.array(faces)


def _model(rangefinder: bool = False):
    """A mesh ball that collides, falling and rolling onto a tilted plane, and a visual-only mesh beside it."""
    v, f = _sphere()
    vs = " ".join(f"{x:.6f}" for x in v.reshape(-1))
    fs = " ".join(str(int(x)) for x in f.reshape(-1))
    sensor = '<sensor><rangefinder site="eye"/></sensor>' if rangefinder else ""
    xml = f"""
    <mujoco>
      <asset><mesh name="ball" vertex="{vs}" face="{fs}"/></asset>
      <worldbody>
        <light pos="0 0 2"/>
        <camera name="cam" pos="0 -0.8 0.5" xyaxes="1 0 0 0 0.5 1"/>
        <geom type="plane" size="1 1 0.1" euler="8 0 0"/>
        <body pos="0 0 0.4"><freejoint/><geom type="mesh" mesh="ball" density="500"/>
          <site name="eye" pos="0 0 0.15" euler="180 0 0"/></body>
        <geom type="mesh" mesh="ball" pos="0.3 0 0.1" contype="0" conaffinity="0"/>
      </worldbody>
      {sensor}
    </mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def _rollout(model, steps: int = 300) -> np.ndarray:
    data = mujoco.MjData(model)
    data.qvel[:6] = [0.3, 0.1, 0.0, 2.0, -1.0, 0.5]
    out = []
    for _ in range(steps):
        mujoco.mj_step(model, data)
        out.append(np.concatenate([data.qpos, data.qvel]))
    return np.array(out)


def test_physics_is_bit_identical_and_only_faces_change():
    fast, low = _model(), _model()
    apply_render_setting(fast, "fast")
    verts_before = np.array(low.mesh_vert)
    faces_before = np.array(low.mesh_face[:low.mesh_facenum[0]])
    apply_render_setting(low, "lowpoly")
    assert low.mesh_facenum[0] < 0.5 * fast.mesh_facenum[0]
    np.testing.assert_array_equal(low.mesh_vert, verts_before)
    # every kept triangle is over vertices the original mesh used
    assert set(np.unique(low.mesh_face[:low.mesh_facenum[0]])) <= set(np.unique(faces_before))
    a, b = _rollout(fast), _rollout(low)
    assert np.ptp(a[:, 2]) > 0.1  # the ball fell: the contact with the mesh hull mattered
    np.testing.assert_array_equal(a, b)


def test_simplified_ball_renders_as_nearly_the_same_ball():
    fast, low = _model(), _model()
    apply_render_setting(fast, "fast")
    apply_render_setting(low, "lowpoly")
    assert low.mesh_facenum[0] < 0.5 * fast.mesh_facenum[0]
    images = []
    for m in (fast, low):
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        r = CameraRenderer(m, 96, flip=False)
        images.append(r.render(d, "cam").astype(int))
        r.close()
    fast_img, low_img = images
    diff = np.abs(fast_img - low_img).sum(-1)
    background = fast_img[0, 0]
    ball = np.abs(fast_img - background).sum(-1) > 30
    assert ball.sum() > 200  # the balls are in view
    assert (diff > 30).mean() < 0.03  # but hardly any pixel changed


def test_small_meshes_and_errors():
    v, f = _sphere(6, 8)
    assert len(f) < MIN_FACES
    m = _model()
    new = simplify_triangles(np.array(m.mesh_face[:m.mesh_facenum[0]]), m.mesh_vert, ratio=0.1, error=1.0)
    assert 0 < len(new) <= 0.1 * m.mesh_facenum[0] + 1
    stats = simplify_render_meshes(m)
    assert stats["meshes"] == 1 and stats["faces_after"] < stats["faces_before"] == 4680
    with pytest.raises(SuiteError, match="rangefinder"):
        simplify_render_meshes(_model(rangefinder=True))


def test_missing_meshoptimizer_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "meshoptimizer", None)
    from baku.install import install_hint

    with pytest.raises(SuiteError, match=re.escape(install_hint("metaworld"))):
        apply_render_setting(_model(), "lowpoly")


def test_metaworld_expert_episode_same_states_close_images():
    pytest.importorskip("metaworld")
    from baku.suites.metaworld import MetaWorldSuite

    suite = MetaWorldSuite()
    runs = {}
    for setting in ("fast", "lowpoly"):
        env = suite.make_env("push-v3", image_size=84, render=setting)
        obs = env.reset(3)
        states, frames = [obs["state"]], [obs["images"]["pixels"]]
        for _ in range(40):
            obs, _, _ = env.step(env.expert_action())
            states.append(obs["state"])
            frames.append(obs["images"]["pixels"])
        faces = int(env._env.model.mesh_facenum.sum())
        env.close()
        runs[setting] = np.array(states), np.array(frames).astype(int), faces
    (s_fast, f_fast, n_fast), (s_low, f_low, n_low) = runs["fast"], runs["lowpoly"]
    np.testing.assert_array_equal(s_fast, s_low)
    assert n_low < 0.2 * n_fast
    assert 0 < np.abs(f_fast - f_low).mean() < 3.0
