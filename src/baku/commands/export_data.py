"""``baku export lerobot DATASET --out DST``: write a baku dataset as a LeRobot v3.0 dataset folder.
``baku export CHECKPOINT --format onnx --out DIR``: a policy as an ONNX graph (``export_policy``).

    baku export lerobot data/libero90 --out exports/libero90                  # mp4 (AV1), as LeRobot records
    baku export lerobot data/libero90 --out exports/libero90_png --image-format png   # lossless
"""

from __future__ import annotations

import argparse  # noqa: F401  (parse_known_args overrides argparse's)
import textwrap

from baku.commands.options import Parser, RawHelpFormatter


class _ExportParser(Parser):
    """``baku export``'s parser: ``lerobot`` as the first word exports a dataset; anything else is a
    checkpoint to export as a policy (``baku.commands.export_policy``), with its own arguments."""

    policy_parser: argparse.ArgumentParser

    def parse_known_args(self, args=None, namespace=None):
        if args and args[0] != "lerobot" and not args[0].startswith("-"):
            return self.policy_parser.parse_known_args(args, namespace)
        return super().parse_known_args(args, namespace)


def add_parser(sub) -> None:
    from baku.commands import export_policy

    p = sub.add_parser("export", help="export a dataset (lerobot) or a policy (CHECKPOINT --format onnx)",
                       description=textwrap.fill(
                           "Two forms. 'baku export lerobot DATASET --out DST': a baku dataset as a LeRobot v3.0 "
                           "dataset folder (the options right below). 'baku export CHECKPOINT --format onnx --out "
                           "DIR': a policy as an ONNX graph with its metadata (its options follow the LeRobot ones; "
                           "docs/deploy.md).", 78),
                       formatter_class=RawHelpFormatter)
    p.__class__ = _ExportParser
    p.add_argument("format", choices=["lerobot"], help="lerobot: export a dataset (to export a policy, name its "
                                                       "CHECKPOINT here instead: see below)")
    p.add_argument("dataset", help="baku dataset folder")
    p.add_argument("--out", required=True, help="folder to create (must not exist)")
    p.add_argument("--image-format", choices=["video", "png"], default="video",
                   help="video: mp4 per camera (lossy, small); png: PNG bytes in the parquet rows (lossless)")
    p.add_argument("--codec", default="libsvtav1", help="ffmpeg video encoder (libsvtav1 = av1, libx264 = h264)")
    p.add_argument("--crf", type=int, default=30, help="video quality (lower = better, larger)")
    p.add_argument("--fps", type=float, default=0, help="frame rate (default: the dataset's)")
    p.add_argument("--robot-type", help="robot_type written into meta/info.json")
    p.set_defaults(func=run)
    pp = Parser(prog="baku export", description=export_policy.DESCRIPTION, formatter_class=RawHelpFormatter)
    export_policy.add_arguments(pp)
    pp.set_defaults(func=export_policy.run, command="export")
    p.policy_parser = pp
    p.epilog = "ONNX policy export (baku export CHECKPOINT --format onnx --out DIR):\n\n" + pp.format_help()


def run(args) -> int:
    from baku.data.formats.lerobot_export import export_lerobot

    out = export_lerobot(args.dataset, args.out, image_format=args.image_format, fps=args.fps or None,
                         codec=args.codec, crf=args.crf, robot_type=args.robot_type)
    print(f"wrote {out} (LeRobot v3.0, images as {args.image_format})")
    return 0
