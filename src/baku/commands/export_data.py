"""``baku export lerobot DATASET --out DST``: write a baku dataset as a LeRobot v3.0 dataset folder.
``baku export CHECKPOINT --format onnx --out DIR``: a policy as an ONNX graph (``export_policy``).

    baku export lerobot data/libero90 --out exports/libero90                  # mp4 (AV1), as LeRobot records
    baku export lerobot data/libero90 --out exports/libero90_png --image-format png   # lossless
"""

from __future__ import annotations

import argparse

from baku.cli import UserError


class _ExportParser(argparse.ArgumentParser):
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
                       description="'baku export lerobot DATASET --out DST': a baku dataset as LeRobot v3.0. "
                                   "'baku export CHECKPOINT --format onnx --out DIR': a policy as an ONNX graph "
                                   "with its metadata (see 'baku export CHECKPOINT --help' and docs/deploy.md).")
    p.__class__ = _ExportParser
    p.add_argument("format", choices=["lerobot"])
    p.add_argument("dataset", help="baku dataset folder")
    p.add_argument("--out", required=True, help="folder to create (must not exist)")
    p.add_argument("--image-format", choices=["video", "png"], default="video",
                   help="video: mp4 per camera (lossy, small); png: PNG bytes in the parquet rows (lossless)")
    p.add_argument("--codec", default="libsvtav1", help="ffmpeg video encoder (libsvtav1 = av1, libx264 = h264)")
    p.add_argument("--crf", type=int, default=30, help="video quality (lower = better, larger)")
    p.add_argument("--fps", type=float, default=0, help="frame rate (default: the dataset's)")
    p.add_argument("--robot-type", help="robot_type written into meta/info.json")
    p.set_defaults(func=run)
    pp = argparse.ArgumentParser(prog="baku export", description=export_policy.__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    export_policy.add_arguments(pp)
    pp.set_defaults(func=export_policy.run, command="export")
    p.policy_parser = pp


def run(args) -> int:
    from baku.data.formats.lerobot_export import export_lerobot
    from baku.data.store import DatasetError

    try:
        out = export_lerobot(args.dataset, args.out, image_format=args.image_format, fps=args.fps or None,
                             codec=args.codec, crf=args.crf, robot_type=args.robot_type)
    except DatasetError as e:
        raise UserError(str(e)) from None
    print(f"wrote {out} (LeRobot v3.0, images as {args.image_format})")
    return 0
