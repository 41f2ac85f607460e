"""The ``baku`` command. Each sub-command lives in ``baku/commands/<name>.py`` and exposes
``add_parser(subparsers)``, which registers its arguments and sets ``func(args) -> int``.
"""

from __future__ import annotations

import argparse  # noqa: F401  (build_parser returns an argparse.ArgumentParser)
import importlib
import sys

from baku.errors import BakuError, UserError  # noqa: F401  (UserError: the commands import it from here)

COMMANDS = ["train", "info", "act", "synth", "collect", "eval", "serve", "record", "ablate", "compare", "demo",
            "import_data", "export_data", "experts", "reproduce"]


def build_parser() -> argparse.ArgumentParser:
    from baku.commands.options import Parser  # defaults shown in every command's help

    parser = Parser(prog="baku", description="Train, evaluate and deploy BAKU multi-task policies.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"baku.commands.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"baku.commands.{name}":
                continue  # command not part of this build
            raise
        mod.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (BakuError, FileNotFoundError) as e:  # bad input: one line, no traceback
        print(f"baku {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"baku {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
