"""``baku export lerobot DATASET --out DST``: write a baku dataset as a LeRobot v3.0 dataset folder.

    baku export lerobot data/libero90 --out exports/libero90                  # mp4 (AV1), as LeRobot records
    baku export lerobot data/libero90 --out exports/libero90_png --image-format png   # lossless
"""

from __future__ import annotations

from baku.cli import UserError


def add_parser(sub) -> None:
    p = sub.add_parser("export", help="export a baku dataset to another format (LeRobot v3.0)")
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
