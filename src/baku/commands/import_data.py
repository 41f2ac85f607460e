"""``baku import FORMAT SRC --out DST``: import demonstrations from other formats into a baku dataset.

    baku import libero datasets/libero_90 --out data/libero90             # 90 files, resumable
    baku import libero KITCHEN_SCENE1_..._demo.hdf5 --out data/k1 --image-size 84
    baku import libero datasets/libero_10 --out data/libero10 --align rerender --image-size 128
    baku import robomimic can/ph/image.hdf5 --out data/can --instruction "pick up the can" --filter-key train
    baku import lerobot ~/.cache/huggingface/lerobot/lerobot/pusht --out data/pusht

Each format is its own sub-command with its own options and defaults (``baku import libero --help``).
Re-running the same command continues an interrupted import (and adds files that appeared since)
without duplicating episodes. See docs/data_formats.md for the key mappings and the alignment.
"""

from __future__ import annotations

import argparse
import json
import textwrap

from baku.cli import UserError

FLIPS = ["none", "vertical", "horizontal", "rotate180"]

HDF5_DEFAULTS = {
    "libero": {"cameras": "agentview_rgb=agentview,eye_in_hand_rgb=eye_in_hand",
               "proprio": "joint_states,gripper_states", "flip": "vertical", "align": "shift",
               "aligns": ["shift", "rerender", "none"], "what": "official LIBERO HDF5 files",
               "instruction_fallback": "the file name"},
    "robomimic": {"cameras": "every *_image key, named without the suffix",
                  "proprio": "robot0_eef_pos,robot0_eef_quat,robot0_gripper_qpos", "flip": "none", "align": "none",
                  "aligns": ["none", "shift"], "what": "robomimic HDF5 files",
                  "instruction_fallback": "the env name, else the file name"},
}
ALIGN_HELP = {
    "shift": "pair actions[t] with obs[t-1] and drop each demo's first step (LIBERO stores obs after the action)",
    "rerender": "re-render the observation before each action from states[t] with the LIBERO simulator "
                "(any --image-size; ~0.4 CPU-s per step)",
    "none": "pair actions[t] with obs[t] as stored (robomimic stores obs before the action)",
}


def _wrap(head: str, text: str) -> str:
    return textwrap.fill(text, width=78, initial_indent=head, subsequent_indent=" " * len(head))


def _common(p, src_help: str) -> None:
    p.add_argument("src", help=src_help)
    p.add_argument("--out", required=True, metavar="DST",
                   help="baku dataset folder to write (re-run to resume; an existing dataset is appended to)")
    p.add_argument("--image-size", type=int, default=0, metavar="N",
                   help="resize images to N x N (default: 0 = keep the source size)")
    p.add_argument("--instruction", help="use this instruction for every episode (default: the source's)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON (default: one line of text)")


def _hdf5_parser(sub, fmt: str) -> None:
    d = HDF5_DEFAULTS[fmt]
    what = d["what"]
    p = sub.add_parser(fmt, help=f"import {what}", description=f"Import {what} into a baku dataset.",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="alignment (--align):\n" + "\n".join(_wrap(f"  {a:9s} ", ALIGN_HELP[a])
                                                                   for a in d["aligns"]))
    _common(p, "an .hdf5 file or a folder of them (searched recursively)")
    p.add_argument("--cameras", help=f"source image keys to keep, as KEY[=NAME],... (default: {d['cameras']})")
    p.add_argument("--proprio", help=f"obs keys concatenated into proprio, comma-separated, 'none' for none "
                                     f"(default: {d['proprio']})")
    p.add_argument("--state", help="obs keys (or 'states', the flattened MuJoCo state) concatenated into state "
                                   "(default: none)")
    p.add_argument("--flip", choices=FLIPS, help=f"turn images upright (default: {d['flip']})")
    p.add_argument("--align", choices=d["aligns"], help=f"which observation goes with actions[t] (default: "
                                                        f"{d['align']}; see below)")
    p.add_argument("--instruction-from", choices=["auto", "problem_info", "filename"], default="auto",
                   help=f"where the instruction comes from (default: auto = problem_info, else "
                        f"{d['instruction_fallback']})")
    p.add_argument("--filter-key", help="only demos listed in mask/<KEY>, e.g. train (default: every demo)")
    p.add_argument("--max-demos", type=int, default=0, metavar="N", help="at most N demos per file (default: 0 = all)")
    p.set_defaults(func=run, format=fmt)


def _lerobot_parser(sub) -> None:
    p = sub.add_parser("lerobot", help="import a local LeRobot dataset (v3.0, v2.x)",
                       description="Import a local LeRobot dataset folder (v3.0, v2.0, v2.1) into a baku dataset.")
    _common(p, "a LeRobot dataset folder (with meta/info.json)")
    p.add_argument("--cameras", help="image/video features to keep, as KEY[=NAME],... (default: every one, "
                                     "named after the key's last part)")
    p.add_argument("--action", default="action", help="the action feature (default: action)")
    p.add_argument("--proprio", help="features concatenated into proprio, comma-separated, 'none' for none "
                                     "(default: observation.state)")
    p.add_argument("--state", help="features concatenated into state, comma-separated, 'none' for none "
                                   "(default: observation.environment_state when present)")
    p.add_argument("--flip", choices=FLIPS, default="none", help="turn images upright (default: none)")
    p.add_argument("--max-episodes", "--max-demos", dest="max_demos", type=int, default=0, metavar="N",
                   help="at most N episodes, the first ones (default: 0 = all)")
    p.set_defaults(func=run, format="lerobot")


def add_parser(sub) -> None:
    p = sub.add_parser("import", help="import LIBERO/robomimic HDF5 or LeRobot datasets into a baku dataset",
                       description="Import demonstrations into a baku dataset. "
                                   "'baku import FORMAT --help' lists FORMAT's options and defaults.")
    formats = p.add_subparsers(dest="format", metavar="FORMAT", required=True)
    _hdf5_parser(formats, "libero")
    _hdf5_parser(formats, "robomimic")
    _lerobot_parser(formats)


def run(args) -> int:
    from baku.data.formats.common import parse_list, parse_mapping

    if args.image_size < 0 or args.max_demos < 0:
        raise UserError("--image-size and --max-demos/--max-episodes must be >= 0")
    common = dict(cameras=parse_mapping(args.cameras), proprio=parse_list(args.proprio),
                  image_size=args.image_size or None, instruction=args.instruction)
    if args.format == "lerobot":
        from baku.data.formats.lerobot import LeRobotOptions, import_lerobot

        opts = LeRobotOptions(**common, action=args.action, state=parse_list(args.state), flip=args.flip,
                              max_episodes=args.max_demos or None)
        summary = import_lerobot(args.src, args.out, opts)
    else:
        from baku.data.formats.robomimic_hdf5 import Hdf5Options, import_hdf5

        opts = Hdf5Options(**common, preset=args.format, state=parse_list(args.state) or [], flip=args.flip,
                           align=args.align, instruction_from=args.instruction_from,
                           filter_key=args.filter_key, max_demos=args.max_demos or None)
        summary = import_hdf5(args.src, args.out, opts)
    if args.json:
        print(json.dumps(summary))
    else:
        align = f"; observations aligned by --align {summary['align']}" if "align" in summary else ""
        print(f"{summary['out']}: {summary['episodes']} episodes ({summary['written']} imported now, "
              f"{summary['skipped']} already there){align}")
    return 0
