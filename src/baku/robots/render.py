"""A tiny numpy renderer for the simulated arm: pinhole cameras, a checkered table, shaded sprites.

Not a graphics engine: spheres and cubes are drawn as depth-sorted shaded discs and
squares (sizes from perspective), with a contact shadow under each object, which is
enough for several camera views to carry the depth and colour cues a policy needs. About
a millisecond per 128x128 view, so recording and CI stay fast and need no GPU or OpenGL.

World frame: table plane z = 0, z up, metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SKY_TOP, SKY_BOTTOM = np.array([150, 170, 200], np.float32), np.array([205, 210, 220], np.float32)
TILE = 0.05  # checker size, m
TABLE_HALF = 0.4


@dataclass
class Sprite:
    """Something to draw: a sphere ("disc") or a cube ("box") of radius/half-size ``size`` at ``pos`` [3]."""

    pos: np.ndarray
    size: float
    color: tuple[int, int, int]
    kind: str = "disc"
    shadow: bool = True


class Camera:
    """A pinhole camera at ``eye`` looking at ``target`` (fov in degrees), rendering size x size images."""

    def __init__(self, eye, target, size: int, fov: float = 60.0, up=(0.0, 0.0, 1.0)):
        self.size = size
        self.f = (size / 2) / np.tan(np.radians(fov) / 2)
        self.set_pose(eye, target, up)
        self._floor: np.ndarray | None = None

    def set_pose(self, eye, target, up=(0.0, 0.0, 1.0)) -> None:
        self.eye = np.asarray(eye, np.float64)
        fwd = np.asarray(target, np.float64) - self.eye
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, up)
        if np.linalg.norm(right) < 1e-6:  # looking along `up`: any perpendicular will do
            right = np.cross(fwd, (0.0, 1.0, 0.0))
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        self.R = np.stack([right, down, fwd])  # world -> camera rows (x right, y down, z forward)
        self._floor = None

    def project(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points [N, 3] -> pixel coordinates [N, 2] (u, v) and depths [N]."""
        c = (np.atleast_2d(p) - self.eye) @ self.R.T
        z = np.maximum(c[:, 2], 1e-6)
        uv = self.f * c[:, :2] / z[:, None] + self.size / 2
        return uv, c[:, 2]

    def floor(self) -> np.ndarray:
        """The background (table + sky) as float32[H, W, 3]; cached until the camera moves."""
        if self._floor is None:
            s = self.size
            v, u = np.mgrid[0:s, 0:s].astype(np.float64) + 0.5
            rays = np.stack([(u - s / 2) / self.f, (v - s / 2) / self.f, np.ones_like(u)], -1) @ self.R  # world dirs
            with np.errstate(divide="ignore", invalid="ignore"):
                t = -self.eye[2] / rays[..., 2]
            hit = self.eye + t[..., None] * rays
            on_floor = (t > 0) & np.isfinite(t)
            checker = ((np.floor(hit[..., 0] / TILE) + np.floor(hit[..., 1] / TILE)) % 2 == 0)
            table = on_floor & (np.abs(hit[..., 0]) < TABLE_HALF) & (np.abs(hit[..., 1]) < TABLE_HALF)
            frac = (v / s)[..., None]
            img = SKY_TOP * (1 - frac) + SKY_BOTTOM * frac
            img[on_floor] = (90, 80, 70)
            img[table] = np.where(checker[table][:, None], (185, 165, 130), (160, 140, 108))
            self._floor = img.astype(np.float32)
        return self._floor

    def render(self, sprites: list[Sprite]) -> np.ndarray:
        """uint8[H, W, 3] image of the sprites over the table."""
        img = self.floor().copy()
        s = self.size
        shadows = [Sprite(np.array([sp.pos[0], sp.pos[1], 0.0]), sp.size * 1.1, (0, 0, 0), "shadow")
                   for sp in sprites if sp.shadow and sp.pos[2] > 0]
        for group in (shadows, sprites):
            if not group:
                continue
            uv, depth = self.project(np.stack([sp.pos for sp in group]))
            for i in np.argsort(-depth):  # far to near
                if depth[i] <= 0.01:
                    continue
                sp, (u, v) = group[i], uv[i]
                r = self.f * sp.size / depth[i]
                if u + r < 0 or v + r < 0 or u - r > s or v - r > s:
                    continue
                _draw(img, sp, u, v, max(r, 0.7))
        return np.clip(img, 0, 255).astype(np.uint8)


def _draw(img: np.ndarray, sp: Sprite, u: float, v: float, r: float) -> None:
    s = img.shape[0]
    x0, x1 = max(int(u - r), 0), min(int(u + r) + 2, s)
    y0, y1 = max(int(v - r), 0), min(int(v + r) + 2, s)
    if x0 >= x1 or y0 >= y1:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32) + 0.5
    dx, dy = (xx - u) / r, (yy - v) / r
    patch = img[y0:y1, x0:x1]
    if sp.kind == "shadow":
        m = dx * dx + (dy * 1.6) ** 2 <= 1.0  # a flattened ellipse on the floor
        patch[m] *= 0.55
        return
    color = np.asarray(sp.color, np.float32)
    if sp.kind == "box":
        m = (np.abs(dx) <= 1.0) & (np.abs(dy) <= 1.0)
        shade = np.where(dy < -0.3, 1.15, 0.9)  # lit top face, darker front face
    else:
        d2 = dx * dx + dy * dy
        m = d2 <= 1.0
        shade = 1.1 - 0.45 * np.sqrt(np.minimum(d2, 1.0)) - 0.15 * dy
    patch[m] = (color * shade[..., None])[m] if np.ndim(shade) else color * shade
