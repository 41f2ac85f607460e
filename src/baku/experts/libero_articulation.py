"""Drawers, doors and knobs for the LIBERO expert: move a joint until the benchmark's test holds."""

from __future__ import annotations

import numpy as np

from baku.experts.libero_planner import Actions, LiberoExpert


def container_joint(ex: LiberoExpert, region: str) -> str | None:
    """The joint that must open before something can go into ``region`` (a drawer's or a door's), if any."""
    joints = ex.scene.joints(region) if ex.scene.is_site(region) else []
    return joints[0] if joints else None


def joint_goal(ex: LiberoExpert, name: str, how: str, joint: str) -> float | None:
    """The joint position to move ``joint`` to so that the benchmark's ``how`` test of ``name`` holds, with
    margin: well inside the satisfying part of the joint's range (its middle for a narrow window, such as a
    drawer's open range), None if no position satisfies it."""
    sc = ex.scene
    art = sc.articulated(name)
    test = getattr(art, {"open": "is_open", "close": "is_close", "turnon": "turn_on", "turnoff": "turn_off"}[how], None)
    if test is None:
        return None
    lo, hi = sc.joint_range(joint)
    grid = np.linspace(lo, hi, 201)
    good = grid[[bool(test(q)) for q in grid]]
    if not len(good):
        return None
    q = sc.qpos(joint)
    near = good[np.argmin(np.abs(good - q))]
    far = good[np.argmax(np.abs(good - near))]
    return float(near + 0.6 * (far - near)) if abs(far - near) < 0.05 else float(near + 0.35 * (far - near))


def turn(ex: LiberoExpert, name: str, how: str) -> Actions:
    """``Turnon`` / ``Turnoff``: grasp the knob of ``name`` from above and turn it about its (vertical) axis."""
    from baku.experts.libero_planner import CLOSED, OPEN

    sc = ex.scene
    joint = sc.joints(name)[0]
    goal = joint_goal(ex, name, how, joint)
    if goal is None:
        ex.failure = f"fatal: no position of {joint} satisfies {how} {name}"
        return False
    axis = sc.joint_axis(joint)
    if abs(axis[2]) < 0.9:
        ex.failure = f"fatal: {how} {name}: the knob's axis {np.round(axis, 2)} is not vertical"
        return False
    s = sc.shape(name, sc.moving_bodies(joint))
    center = np.r_[sc.joint_anchor(joint)[:2], s.zmax - min(0.015, 0.5 * s.height)]
    yaw = ex.yaw_for(s.axes[1])
    ex.note(f"{how} {name}: knob {joint} from {sc.qpos(joint):.2f} to {goal:.2f}, grasp at {np.round(center, 3)}")
    ex._grip = OPEN
    ok = yield from ex.move(center + [0, 0, 0.08], tol=0.015, yaw=yaw, max_steps=100)
    ok = ok and (yield from ex.move(center, tol=0.008, max_steps=50, speed=0.6))
    yield from ex.gripper(CLOSED, steps=8)
    turned = goal - sc.qpos(joint)
    target_yaw = ex._yaw + np.sign(axis[2]) * turned
    for _ in range(60):  # turn in slices the controller follows with the knob in hand
        left = target_yaw - ex._yaw
        if abs(left) < 1e-3 and ex._yaw_error() < 0.05:
            break
        ex._yaw += float(np.clip(left, -0.15, 0.15))
        yield ex._action(center)
    yield from ex.gripper(OPEN, steps=6)
    yield from ex.move(sc.eef_pos() + [0, 0, 0.08], tol=0.02, max_steps=30, settle_rot=False)
    return ok


def _handle(ex: LiberoExpert, joint: str, out: np.ndarray) -> np.ndarray:
    """float[3]: the centre of the moving part's front-most geometry along ``out`` (a drawer's handle)."""
    sc = ex.scene
    geoms = sc.geoms("", bodies=sc.moving_bodies(joint))
    reach = {g: float((sc.points([g]) @ out).max()) for g in geoms}
    front = max(reach.values())
    near = [g for g, r in reach.items() if r > front - 0.004]
    return np.mean([sc.sim.data.geom_xpos[g] for g in near], axis=0)


def facing(direction: np.ndarray, vertical: bool = True) -> np.ndarray:
    """float[3, 3]: a grip-site orientation pointing the hand along horizontal ``direction`` with the fingers
    closing vertically (``vertical``) or horizontally (the grip site's x axis is the fingers' axis, its z axis
    the pointing direction). The hand's long side runs along the fingers."""
    z = np.r_[direction[:2], 0.0] / (np.linalg.norm(direction[:2]) + 1e-9)
    x = np.array([0.0, 0.0, 1.0]) if vertical else np.cross(np.array([0.0, 0.0, 1.0]), z)
    return np.stack([x, np.cross(z, x), z], axis=1)


def articulate(ex: LiberoExpert, name: str, how: str) -> Actions:
    """``Open`` / ``Close`` of a drawer (a slide joint): pull it out by its handle, or push it shut."""
    from baku.experts.libero_planner import CLOSED, OPEN
    from baku.experts.libero_skills import transit

    sc = ex.scene
    joints = sc.joints(name)
    if not joints:
        ex.failure = f"fatal: {how} {name}: no joint to move"
        return False
    joint = joints[0]
    if sc.model.jnt_type[sc.model.joint_name2id(joint)] != 2:
        ex.failure = f"fatal: {how} {name}: {joint} is a hinge; the planner moves drawers (slide joints) only"
        return False
    goal = joint_goal(ex, name, how, joint)
    if goal is None:
        ex.failure = f"fatal: no position of {joint} satisfies {how} {name}"
        return False
    q0 = sc.qpos(joint)
    travel = sc.joint_axis(joint) * np.sign(goal - q0)  # where the drawer moves, in world
    dist = abs(goal - q0)
    out = travel if how == "open" else -travel  # the drawer's front faces out of the cabinet
    handle = _handle(ex, joint, out)
    ex.note(f"{how} {name}: {joint} from {q0:.3f} to {goal:.3f}, handle at {np.round(handle, 3)}")
    if how == "open":
        ex.orient = facing(-out)
        ex._grip = OPEN
        pre = handle + 0.10 * out
        ok = yield from transit(ex, pre)
        ok = ok and (yield from ex.move(handle + 0.005 * out, tol=0.008, max_steps=50, speed=0.5))
        yield from ex.gripper(CLOSED, steps=8)
        end = sc.eef_pos() + (dist + 0.01) * travel
        yield from ex.move(end, tol=0.008, max_steps=90, speed=0.5, settle_rot=False)
        yield from ex.gripper(OPEN, steps=6)
        # Clear the handle and the cabinet with the hand still horizontal, then turn it down in free space.
        yield from ex.move(sc.eef_pos() + 0.08 * out, tol=0.02, max_steps=30, settle_rot=False)
        yield from ex.move(sc.eef_pos() + [0, 0, 0.06], tol=0.02, max_steps=30, settle_rot=False)
        ex.orient = None
        yield from ex.move(sc.eef_pos(), tol=0.03, max_steps=40)
    else:  # push the handle in with the closed fingertips leading, the hand horizontal: a hand pointing down
        # would meet the cabinet's frame above the drawer before the drawer is shut
        ex.orient = facing(-out)
        ex._grip = CLOSED
        pre = handle + 0.06 * out
        ok = yield from transit(ex, pre)
        end = handle - (dist + 0.015) * out
        yield from ex.move(end, tol=0.008, max_steps=90, speed=0.5, settle_rot=False)
        yield from ex.move(sc.eef_pos() + 0.08 * out, tol=0.02, max_steps=30, settle_rot=False)
        yield from ex.move(sc.eef_pos() + [0, 0, 0.06], tol=0.02, max_steps=30, settle_rot=False)
        ex.orient = None
    return ok
