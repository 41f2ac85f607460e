"""What a scripted LIBERO expert may read from the simulator: poses, shapes, joints, goals.

Privileged state only (no images): the robot's end-effector pose and gripper opening, each
object's collision geometry in world coordinates, the region sites the BDDL goal names, and the
articulated joints (drawers, doors, knobs) with the benchmark's own open / close / turn-on tests.

Everything here reads the robosuite environment inside LIBERO's wrapper (``LiberoEnv._env.env``)
and changes nothing in it, so an expert that uses it leaves the physics exactly as a learned
policy would find it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BOX, MESH = 6, 7  # MuJoCo geom types with extents we can read


@dataclass(frozen=True)
class Shape:
    """An object's collision geometry, summarised for grasping (world frame, metres).

    ``axes``: float[2, 2], unit horizontal directions of the footprint's long and short sides;
    ``extent``: (long, short) full widths along them; ``center``: float[3], the footprint's centre
    at mid height; ``zmin`` / ``zmax``: bottom and top."""

    center: np.ndarray
    axes: np.ndarray
    extent: tuple[float, float]
    zmin: float
    zmax: float

    @property
    def height(self) -> float:
        return self.zmax - self.zmin


class Scene:
    """Read-only view of one LIBERO robosuite env ``env`` (``LiberoEnv._env.env``)."""

    def __init__(self, env):
        self.env = env
        self.sim = env.sim
        self.model = env.sim.model
        self.robot = env.robots[0]
        m = self.model
        self._children: dict[int, list[int]] = {}
        self._geoms: dict[tuple, list[int]] = {}
        for b in range(1, m.nbody):
            self._children.setdefault(int(m.body_parentid[b]), []).append(b)

    # --- the robot ---------------------------------------------------------------------------
    def eef_pos(self) -> np.ndarray:
        """float[3]: the grip site (between the finger pads)."""
        return self.sim.data.site_xpos[self.robot.eef_site_id].copy()

    def eef_mat(self) -> np.ndarray:
        """float[3, 3]: the grip site's orientation (columns: its axes in world)."""
        return self.sim.data.site_xmat[self.robot.eef_site_id].reshape(3, 3).copy()

    def robot_base(self) -> np.ndarray:
        """float[3]: the robot's base (root body)."""
        return self.sim.data.body_xpos[self.model.body_name2id(self.robot.robot_model.root_body)].copy()

    # --- objects -------------------------------------------------------------------------------
    def object(self, name: str):
        return self.env.get_object(name)

    def is_site(self, name: str) -> bool:
        return name in self.env.object_sites_dict

    def body_id(self, name: str) -> int:
        return int(self.env.obj_body_id[name])

    def body_pos(self, name: str) -> np.ndarray:
        """float[3]: the position the BDDL predicates test (the object's root body)."""
        return self.sim.data.body_xpos[self.body_id(name)].copy()

    def _bodies(self, root: int) -> list[int]:
        out, todo = [], [root]
        while todo:
            b = todo.pop()
            out.append(b)
            todo.extend(self._children.get(b, []))
        return out

    def geoms(self, name: str, bodies: list[int] | None = None) -> list[int]:
        """Collision geoms of object ``name`` (or of the given bodies)."""
        key = (name, tuple(bodies) if bodies is not None else None)
        if key not in self._geoms:  # fixed for the attempt (a Scene per reset); asked often
            m = self.model
            ids = set(bodies if bodies is not None else self._bodies(self.body_id(name)))
            self._geoms[key] = [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in ids
                                and (m.geom_contype[g] or m.geom_conaffinity[g])]
        return self._geoms[key]

    def points(self, geoms: list[int]) -> np.ndarray:
        """float[N, 3]: the corners of the geoms' boxes (meshes: their vertices), in world."""
        m, d = self.model, self.sim.data
        pts = []
        for g in geoms:
            pos, mat = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3)
            if m.geom_type[g] == MESH:
                mid = int(m.geom_dataid[g])
                a, n = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
                local = m.mesh_vert[a:a + n]
            else:  # boxes; other primitives approximated by their bounding box
                s = np.asarray(m.geom_size[g], dtype=float)
                s = np.array([s[0], s[0] if s[1] == 0 else s[1], s[1] if m.geom_type[g] in (3, 5) else s[2]])
                local = np.array([[sx, sy, sz] for sx in (-s[0], s[0]) for sy in (-s[1], s[1])
                                  for sz in (-s[2], s[2])])
            pts.append(local @ mat.T + pos)
        return np.concatenate(pts) if pts else np.zeros((0, 3))

    def shape(self, name: str, bodies: list[int] | None = None) -> Shape:
        """The footprint of object ``name``'s collision geometry: its principal horizontal axes."""
        pts = self.points(self.geoms(name, bodies))
        if not len(pts):
            p = self.body_pos(name)
            return Shape(p, np.eye(2), (0.0, 0.0), float(p[2]), float(p[2]))
        xy = pts[:, :2]
        mid = xy.mean(0)
        w, v = np.linalg.eigh(np.cov((xy - mid).T) + 1e-12 * np.eye(2))
        axes = v[:, ::-1].T  # long side first
        proj = (xy - mid) @ axes.T
        lo, hi = proj.min(0), proj.max(0)
        center_xy = mid + ((lo + hi) / 2) @ axes
        zmin, zmax = float(pts[:, 2].min()), float(pts[:, 2].max())
        return Shape(np.r_[center_xy, (zmin + zmax) / 2], axes, (float(hi[0] - lo[0]), float(hi[1] - lo[1])),
                     zmin, zmax)

    def table_height(self) -> float:
        """The surface the scene stands on: the table's top, or the floor (0) in LIBERO's floor scenes."""
        m = self.model
        for i in range(m.nsite):
            if m.site_id2name(i) == "table_top":
                return float(self.sim.data.site_xpos[i][2])
        return 0.0

    # --- region sites ------------------------------------------------------------------------
    def site(self, name: str):
        return self.env.object_sites_dict[name]

    def site_frame(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position float[3], orientation float[3, 3], half-sizes float[3]) of region site ``name``."""
        d = self.sim.data
        sid = self.model.site_name2id(name)
        return d.site_xpos[sid].copy(), d.site_xmat[sid].reshape(3, 3).copy(), np.asarray(self.site(name).size, float)

    def parent(self, name: str) -> str | None:
        """The object or fixture a region site belongs to (None for the table's own regions)."""
        p = self.site(name).parent_name
        return p if p in self.env.objects_dict or p in self.env.fixtures_dict else None

    # --- articulation ------------------------------------------------------------------------
    def joints(self, name: str) -> list[str]:
        """The joints that the benchmark's Open / Close / Turnon tests read for ``name`` (object or site)."""
        if self.is_site(name):
            return list(self.site(name).joints or [])
        return list(self.object(name).joints)

    def qpos(self, joint: str) -> float:
        return float(self.sim.data.qpos[self.model.get_joint_qpos_addr(joint)])

    def joint_range(self, joint: str) -> tuple[float, float]:
        j = self.model.joint_name2id(joint)
        lo, hi = self.model.jnt_range[j]
        return float(lo), float(hi)

    def joint_body(self, joint: str) -> int:
        return int(self.model.jnt_bodyid[self.model.joint_name2id(joint)])

    def joint_axis(self, joint: str) -> np.ndarray:
        """float[3]: the joint's axis in world."""
        j = self.model.joint_name2id(joint)
        b = self.joint_body(joint)
        return self.sim.data.xmat[b].reshape(3, 3) @ self.model.jnt_axis[j]

    def joint_anchor(self, joint: str) -> np.ndarray:
        """float[3]: a point on the joint's axis, in world."""
        return self.sim.data.xanchor[self.model.joint_name2id(joint)].copy()

    def moving_bodies(self, joint: str) -> list[int]:
        """The bodies that move with ``joint`` (its body and everything below it)."""
        return self._bodies(self.joint_body(joint))

    def articulated(self, name: str):
        """The object whose ``is_open`` / ``is_close`` / ``turn_on`` thresholds apply to ``name``."""
        return self.object(self.site(name).parent_name) if self.is_site(name) else self.object(name)
