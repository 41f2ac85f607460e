"""Every parser of the ``baku`` command line: the commands, their sub-commands and the hidden forms."""

from __future__ import annotations

import argparse

from baku.cli import build_parser


def parsers():
    """(name, parser) of every command and sub-command, the hidden ones (eval merge, export CHECKPOINT) too."""
    out, todo = [], [("baku", build_parser())]
    while todo:
        name, parser = todo.pop()
        out.append((name, parser))
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                todo += [(f"{name} {n}", sp) for n, sp in a.choices.items()]
        for extra, label in (("merge_parser", "merge"), ("policy_parser", "CHECKPOINT")):
            if hasattr(parser, extra):
                todo.append((f"{name} {label}", getattr(parser, extra)))
    return out
