"""``baku import FORMAT SRC --out DST``: import demonstrations from other formats into a baku dataset.

    baku import libero datasets/libero_90 --out data/libero90             # 90 files, resumable
    baku import libero KITCHEN_SCENE1_..._demo.hdf5 --out data/k1 --image-size 84
    baku import robomimic can/ph/image.hdf5 --out data/can --instruction "pick up the can" --filter-key train
    baku import lerobot ~/.cache/huggingface/lerobot/lerobot/pusht --out data/pusht

Re-running the same command continues an interrupted import (and adds files that appeared since)
without duplicating episodes. See docs/data_formats.md for the key mappings.
"""

from __future__ import annotations

import json

from baku.cli import UserError


def add_parser(sub) -> None:
    p = sub.add_parser("import", help="import LIBERO/robomimic HDF5 or LeRobot datasets into a baku dataset")
    p.add_argument("format", choices=["libero", "robomimic", "lerobot"])
    p.add_argument("src", help="a file or a folder of files (hdf5), or a LeRobot dataset folder")
    p.add_argument("--out", required=True, help="baku dataset folder to write (re-run to resume)")
    p.add_argument("--cameras", help="source image keys to keep, as KEY[=NAME],... (default: the format's)")
    p.add_argument("--proprio", help="low-dim keys concatenated into proprio, comma-separated ('none' for none)")
    p.add_argument("--state", help="low-dim keys concatenated into state (hdf5: 'states' = the MuJoCo state)")
    p.add_argument("--action", default="action", help="lerobot: the action feature (default action)")
    p.add_argument("--flip", choices=["none", "vertical", "horizontal", "rotate180"],
                   help="turn images upright (default: vertical for libero, none otherwise)")
    p.add_argument("--image-size", type=int, default=0, help="resize images to N x N (default: keep)")
    p.add_argument("--instruction", help="use this instruction for every episode")
    p.add_argument("--instruction-from", choices=["auto", "problem_info", "filename"], default="auto",
                   help="hdf5: where the instruction comes from (auto: problem_info, else the file name)")
    p.add_argument("--filter-key", help="hdf5: only demos listed in mask/<KEY> (e.g. train)")
    p.add_argument("--max-demos", type=int, default=0, help="at most N demos per file (lerobot: episodes)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from baku.data.formats.common import parse_list, parse_mapping
    from baku.data.store import DatasetError

    if args.image_size < 0 or args.max_demos < 0:
        raise UserError("--image-size and --max-demos must be >= 0")
    try:
        cameras = parse_mapping(args.cameras)
        common = dict(cameras=cameras, proprio=parse_list(args.proprio), image_size=args.image_size or None,
                      instruction=args.instruction)
        if args.format == "lerobot":
            from baku.data.formats.lerobot import LeRobotOptions, import_lerobot

            opts = LeRobotOptions(**common, action=args.action, state=parse_list(args.state),
                                  flip=args.flip or "none", max_episodes=args.max_demos or None)
            summary = import_lerobot(args.src, args.out, opts)
        else:
            from baku.data.formats.robomimic_hdf5 import Hdf5Options, import_hdf5

            opts = Hdf5Options(**common, preset=args.format, state=parse_list(args.state) or [], flip=args.flip,
                               instruction_from=args.instruction_from, filter_key=args.filter_key,
                               max_demos=args.max_demos or None)
            summary = import_hdf5(args.src, args.out, opts)
    except DatasetError as e:
        raise UserError(str(e)) from None
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{summary['out']}: {summary['episodes']} episodes ({summary['written']} imported now, "
              f"{summary['skipped']} already there)")
    return 0
