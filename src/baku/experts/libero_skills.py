"""The LIBERO expert's skills: pick and place, move a drawer or door, turn a knob.

Each skill is a generator over actions (one per env step) that returns True when its motion
finished as planned; ``LiberoExpert`` then checks the goal predicate itself. Geometry comes from
``baku.experts.libero_scene`` (collision shapes, region sites, joints), so nothing here is written
for a particular task or object name.
"""

from __future__ import annotations

import numpy as np

from baku.experts.libero_planner import CLOSED, FINGER_SPAN, OPEN, Actions, LiberoExpert

HAND_RADIUS = 0.11  # the hand's body reaches this far around the grip site (its long side, along the fingers)
LIFT_MARGIN = 0.05  # clearance kept between a carried object's bottom and what it passes over
RIM_INSET = 0.008  # a rim grasp centres this far inside the rim's edge
RIM_DEPTH = 0.015  # and this far below the top
CARRY_SPEED = 0.7  # |action| limit while carrying: faster swings shake thin-walled objects loose
FLAT_HEIGHT = 0.03  # objects lower than this and wider than the hand are pushed, not carried
MAX_EEF_ABOVE_BASE = 0.55  # higher than this over its base the arm nears the end of its reach


def grasp_pose(ex: LiberoExpert, obj: str) -> tuple[np.ndarray, float, str]:
    """Where the grip site closes on ``obj``: (point float[3], yaw, kind) with kind ``solid`` (fingers
    across the footprint's short side) or ``rim`` (a wall of a bowl-like object wider than the hand)."""
    s = ex.shape(obj)
    long, short = s.extent
    if short <= FINGER_SPAN:
        depth = min(0.03, 0.5 * s.height)
        z = max(s.zmax - depth, s.zmin + 0.012)
        return np.r_[s.center[:2], z], ex.yaw_for(s.axes[1]), "solid"
    # Wider than the hand (a bowl): straddle its wall where it faces the robot (the arm reaches it without
    # crossing the object), one finger inside and one outside, closing radially across the wall.
    sc = ex.scene
    d = sc.robot_base()[:2] - s.center[:2]
    d /= np.linalg.norm(d) + 1e-9
    pts = sc.points(sc.geoms(obj))
    top = pts[pts[:, 2] > s.zmax - 0.01]
    reach = float(((top[:, :2] - s.center[:2]) @ d).max())
    point = s.center[:2] + (reach - RIM_INSET) * d
    return np.r_[point, s.zmax - min(RIM_DEPTH, 0.4 * s.height)], ex.yaw_for(d), "rim"


def clear_height(ex: LiberoExpert, a: np.ndarray, b: np.ndarray, carried: str | None = None,
                 below: float = 0.0) -> float:
    """The grip-site height at which the hand (and ``below`` metres of carried object under the grip site)
    passes over everything between ``a`` and ``b`` (float[2]): the hand's body reaches HAND_RADIUS around it."""
    exclude = (carried,) if carried else ()
    top = max(height_at(ex, a + f * (b - a), HAND_RADIUS, exclude) for f in np.linspace(0, 1, 5))
    return min(top + LIFT_MARGIN + below, ex.scene.robot_base()[2] + MAX_EEF_ABOVE_BASE)


def transit(ex: LiberoExpert, target: np.ndarray, carried: str | None = None, below: float = 0.0,
            speed: float = 1.0, final_tol: float = 0.01) -> Actions:
    """Go to ``target`` (float[3]) up, across above everything in the way, and down; True if it got there."""
    here = ex.scene.eef_pos()
    z = max(clear_height(ex, here[:2], target[:2], carried, below), target[2])
    if np.linalg.norm(here[:2] - target[:2]) < 0.03:
        return (yield from ex.move(target, tol=final_tol, max_steps=80, speed=speed))
    return (yield from ex.path([np.r_[here[:2], max(z, here[2])], np.r_[target[:2], z], target],
                               speed=speed, final_tol=final_tol))


def pick(ex: LiberoExpert, obj: str) -> Actions:
    """Grasp ``obj`` from above and lift it clear of its surroundings; True if it is held."""
    sc = ex.scene
    point, yaw, kind = grasp_pose(ex, obj)
    ex.note(f"pick {obj}: approach {kind} grasp at {np.round(point, 3)}")
    above = point + np.array([0, 0, 0.10])
    ex._grip = OPEN
    ex._yaw = yaw
    ok = yield from transit(ex, above, final_tol=0.02)
    point, yaw, kind = grasp_pose(ex, obj)  # again from close by: the object may have settled or been nudged
    ex.note(f"pick {obj}: {kind} grasp at {np.round(point, 3)} yaw {yaw:.2f}")
    above = point + np.array([0, 0, 0.10])
    ok = yield from ex.move(above, tol=0.01, yaw=yaw, max_steps=40)
    ok = ok and (yield from ex.move(point, tol=0.008, max_steps=60, speed=0.6))
    if not ok:
        ex.note(f"pick {obj}: grasp point not reached (eef {np.round(ex.scene.eef_pos(), 3)})")
    yield from ex.gripper(CLOSED, steps=10)
    # Contacts flicker from step to step; what counts is whether the object rises with the hand.
    z0, e0 = sc.body_pos(obj)[2], sc.eef_pos()[2]
    lift = sc.eef_pos() + np.array([0, 0, 0.08])
    yield from ex.move(lift, tol=0.02, max_steps=40, settle_rot=False, speed=0.6)
    rose, hand = sc.body_pos(obj)[2] - z0, sc.eef_pos()[2] - e0
    if rose < 0.6 * hand:
        ex.note(f"pick {obj}: not lifted (object rose {rose:.3f} m of the hand's {hand:.3f})")
        yield from ex.gripper(OPEN, steps=6)
        return False
    return True


def place_target(ex: LiberoExpert, obj: str, target: str, inside: bool) -> tuple[np.ndarray, float]:
    """(xy float[2] for ``obj``'s body, the height its bottom is released at)."""
    sc = ex.scene
    s = sc.shape(obj)
    radius = 0.5 * float(np.hypot(*s.extent))
    if sc.is_site(target):
        pos, _, size = sc.site_frame(target)
        xy = pos[:2]
        surface = height_at(ex, xy, radius, exclude=(obj,))
        if not inside:
            surface = max(surface, pos[2] + size[2])
    else:
        xy = sc.body_pos(target)[:2]
        surface = sc.shape(target).zmax
    return xy, surface + 0.015


def height_at(ex: LiberoExpert, xy: np.ndarray, radius: float, exclude: tuple[str, ...] = ()) -> float:
    """The top of the collision geometry under a disc of ``radius`` at ``xy`` (the table if nothing else)."""
    sc = ex.scene
    top = sc.table_height()
    for name in list(sc.env.objects_dict) + list(sc.env.fixtures_dict):
        if name in exclude:
            continue
        for g in sc.geoms(name):
            pts = sc.points([g])
            lo, hi = pts[:, :2].min(0) - radius, pts[:, :2].max(0) + radius
            if np.all(xy > lo) and np.all(xy < hi):
                top = max(top, float(pts[:, 2].max()))
    return top


def pick_place(ex: LiberoExpert, obj: str, target: str, inside: bool) -> Actions:
    """``On`` / ``In``: carry ``obj`` over ``target`` (an object or a region site) and release it there."""
    from baku.experts.libero_articulation import articulate, container_joint

    sc = ex.scene
    if inside and sc.is_site(target):
        joint = container_joint(ex, target)  # a drawer region: open the drawer first
        if joint is not None:
            ok = yield from articulate(ex, target, "open")
            if not ok:
                return False
    s = sc.shape(obj)
    if min(s.extent) > FINGER_SPAN and s.height < FLAT_HEIGHT and sc.is_site(target) and not inside:
        return (yield from push(ex, obj, target))  # a plate: too wide to grasp, too low to grasp by its rim
    held = yield from pick(ex, obj)
    if not held:
        return False
    xy, release_z = place_target(ex, obj, target, inside)
    start = sc.eef_pos()
    s = sc.shape(obj)
    below = start[2] - s.zmin  # grip site above the object's bottom
    carried = sc.body_pos(obj) - start
    offset = carried[:2]
    ex.note(f"place {obj} on/in {target}: body to {np.round(xy, 3)}, release bottom at {release_z:.3f}")
    ok = yield from transit(ex, np.r_[xy - offset, release_z + below], carried=obj, below=below, speed=CARRY_SPEED)
    if np.linalg.norm(sc.body_pos(obj) - sc.eef_pos() - carried) > 0.03:
        ex.note(f"place {obj}: dropped on the way")
        return False
    yield from ex.gripper(OPEN, steps=8)
    up = sc.eef_pos() + np.array([0, 0, 0.08])
    yield from ex.move(up, tol=0.02, max_steps=30, settle_rot=False)
    return ok


def push(ex: LiberoExpert, obj: str, region: str, max_pushes: int = 3) -> Actions:
    """``On(obj, region)`` for a flat object wider than the hand: push it across the table with the closed
    hand from the side away from the region, re-aiming after each stroke; True once its body is in the region."""
    sc = ex.scene
    goal = sc.site_frame(region)[0][:2]
    ex._grip = CLOSED
    for k in range(max_pushes):
        s = sc.shape(obj)
        here = sc.body_pos(obj)[:2]
        gap = goal - here
        dist = float(np.linalg.norm(gap))
        if dist < 0.01:
            return True
        v = gap / dist
        reach = float(((sc.points(sc.geoms(obj))[:, :2] - s.center[:2]) @ -v).max())
        start = s.center[:2] - (reach + 0.03) * v
        low = s.zmin + 0.022  # the finger tips reach ~1 cm below the grip site: keep them off the table
        ex.note(f"push {obj} toward {region}: stroke {k + 1}, {dist:.3f} m along {np.round(v, 2)}")
        ex._yaw = ex.yaw_for(np.array([-v[1], v[0]]))  # fingers across the stroke: the hand's narrow side leads
        ok = yield from transit(ex, np.r_[start, low])
        if not ok:
            ex.note(f"push {obj}: start not reached (eef {np.round(sc.eef_pos(), 3)}, start {np.round(start, 3)})")
            return False
        yield from ex.move(np.r_[start + (dist + 0.03) * v, low], tol=0.01, max_steps=80, speed=0.5, settle_rot=False)
        yield from ex.move(sc.eef_pos() + [0, 0, 0.08], tol=0.02, max_steps=30, settle_rot=False)
        if ex._holds(["on", obj, region]):
            return True
    return ex._holds(["on", obj, region])
