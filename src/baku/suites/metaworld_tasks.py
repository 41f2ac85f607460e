"""Meta-World v3 task table: instruction sentence, camera and evaluation horizon per task.

Cameras and horizons follow the reference implementation's per-task choices (``corner`` or
``corner3``; 125 or 175 env steps). Two v3 tasks the reference does not list get our own
choice: ``door-close`` uses ``corner3`` like ``door-open``; ``lever-pull`` uses ``corner``, 125.

The ``paper`` set is the 36 names of the paper's appendix task table (the caption says 30
tasks; the table lists 36 and we support all of them), renamed from v2 to v3 ids.
"""

from __future__ import annotations

START_PROTOCOLS = ("random", "benchmark")
"""Start-state protocols (``baku.suites.metaworld``), the first the default; here so the CLI can offer them
without importing the suite."""

# name: (instruction, camera, horizon)
TASKS: dict[str, tuple[str, str, int]] = {
    "assembly": ("put the ring onto the peg", "corner", 125),
    "basketball": ("put the ball into the basket", "corner", 175),
    "bin-picking": ("move the cube from the red bin to the blue bin", "corner", 175),
    "box-close": ("put the lid on the box", "corner", 125),
    "button-press-topdown": ("press the button from the top", "corner", 125),
    "button-press-topdown-wall": ("press the button from the top behind the wall", "corner", 125),
    "button-press": ("press the button from the front", "corner", 125),
    "button-press-wall": ("press the button from the front behind the wall", "corner", 125),
    "coffee-button": ("press the button on the coffee machine", "corner", 125),
    "coffee-pull": ("pull the mug away from the coffee machine", "corner", 125),
    "coffee-push": ("push the mug under the coffee machine", "corner", 125),
    "dial-turn": ("turn the dial", "corner", 125),
    "disassemble": ("pull the ring off the peg", "corner", 175),
    "door-close": ("close the door", "corner3", 125),
    "door-lock": ("lock the door by turning the lock", "corner", 125),
    "door-open": ("open the door", "corner3", 125),
    "door-unlock": ("unlock the door by turning the lock", "corner", 125),
    "hand-insert": ("put the gripper into the hole", "corner", 125),
    "drawer-close": ("close the drawer", "corner", 125),
    "drawer-open": ("open the drawer", "corner", 125),
    "faucet-open": ("turn the faucet on", "corner", 125),
    "faucet-close": ("turn the faucet off", "corner", 125),
    "hammer": ("hammer the nail into the wall", "corner3", 125),
    "handle-press-side": ("press the handle down from the side", "corner3", 175),
    "handle-press": ("press the handle down", "corner3", 175),
    "handle-pull-side": ("pull the handle up from the side", "corner3", 175),
    "handle-pull": ("pull the handle up", "corner3", 175),
    "lever-pull": ("pull the lever up", "corner", 125),
    "pick-place-wall": ("pick up the puck and place it at the goal behind the wall", "corner", 125),
    "pick-out-of-hole": ("pick the peg out of the hole", "corner", 125),
    "pick-place": ("pick up the puck and place it at the goal", "corner", 125),
    "plate-slide": ("slide the plate into the goal", "corner3", 125),
    "plate-slide-side": ("slide the plate sideways into the goal", "corner3", 125),
    "plate-slide-back": ("slide the plate back out of the goal", "corner3", 125),
    "plate-slide-back-side": ("slide the plate sideways back out of the goal", "corner3", 125),
    "peg-insert-side": ("insert the peg into the hole from the side", "corner3", 175),
    "peg-unplug-side": ("unplug the peg from the side", "corner3", 175),
    "soccer": ("kick the ball into the goal", "corner3", 125),
    "stick-push": ("use the stick to push the bottle to the goal", "corner3", 175),
    "stick-pull": ("use the stick to pull the bottle to the goal", "corner3", 175),
    "push": ("push the puck to the goal", "corner", 125),
    "push-wall": ("push the puck around the wall to the goal", "corner", 125),
    "push-back": ("pull the puck back to the goal", "corner", 125),
    "reach": ("move the gripper to the goal", "corner", 125),
    "reach-wall": ("move the gripper to the goal behind the wall", "corner", 125),
    "shelf-place": ("put the block on the shelf", "corner3", 175),
    "sweep-into": ("sweep the puck into the hole", "corner", 125),
    "sweep": ("sweep the puck off the table", "corner", 125),
    "window-open": ("slide the window open", "corner3", 125),
    "window-close": ("slide the window closed", "corner3", 125),
}

PAPER = [
    "basketball", "bin-picking", "button-press", "button-press-topdown", "button-press-topdown-wall",
    "button-press-wall", "coffee-button", "coffee-pull", "coffee-push", "dial-turn", "disassemble", "door-lock",
    "door-open", "door-unlock", "drawer-close", "drawer-open", "faucet-close", "faucet-open", "hammer",
    "handle-press", "handle-press-side", "handle-pull", "handle-pull-side", "peg-insert-side", "peg-unplug-side",
    "plate-slide", "plate-slide-back", "plate-slide-back-side", "plate-slide-side", "shelf-place", "soccer",
    "stick-push", "sweep", "sweep-into", "window-close", "window-open",
]

MT10 = ["reach", "push", "pick-place", "door-open", "drawer-open", "drawer-close", "button-press-topdown",
        "peg-insert-side", "window-open", "window-close"]

# The default task set of ``baku demo``: tasks a pixel policy learns from a few demonstrations
# in a few thousand CPU steps (chosen by measurement, see docs/metaworld.md).
EASY = ["button-press-topdown", "drawer-close", "window-close", "handle-press", "plate-slide"]

TASK_SETS: dict[str, list[str]] = {"paper": PAPER, "mt10": MT10, "mt50": list(TASKS), "easy": EASY}

# Expert policy class names follow Sawyer<CamelCase>V3Policy, except:
POLICY_CLASS_EXCEPTIONS = {"peg-insert-side": "SawyerPegInsertionSideV3Policy"}


def policy_class_name(task: str) -> str:
    if task in POLICY_CLASS_EXCEPTIONS:
        return POLICY_CLASS_EXCEPTIONS[task]
    return "Sawyer" + "".join(p.capitalize() for p in task.split("-")) + "V3Policy"


def check_table() -> None:
    """Invariants the tests rely on (unique instructions, set members known)."""
    instr = [v[0] for v in TASKS.values()]
    assert len(set(instr)) == len(instr), "instructions must be unique per task"
    for name, members in TASK_SETS.items():
        missing = [m for m in members if m not in TASKS]
        assert not missing, f"task set {name} has unknown tasks {missing}"
    assert len(PAPER) == 36 and len(TASKS) == 50
