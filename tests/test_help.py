"""Every ``baku`` option has help and shows its default; ``--workers`` means one thing everywhere;
``baku export --help`` shows both export forms and ``baku eval --help`` how each suite is scored."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from cli_walk import parsers
from baku.commands.options import WORKERS_HELP, cli_workers, eval_workers, processes


def _parsers():
    return parsers()


def _options(parser):
    return [a for a in parser._actions if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction))]


def test_every_option_of_every_command_has_help():
    missing = [f"{name}: {'/'.join(a.option_strings) or a.dest}"
               for name, parser in _parsers() for a in _options(parser) if not (a.help or "").strip()]
    assert not missing, "options without help:\n" + "\n".join(missing)
    assert len(_parsers()) > 15  # the walk reached the sub-commands


def test_every_default_is_shown():
    hidden = []
    for name, parser in _parsers():
        fmt = parser._get_formatter()
        for a in _options(parser):
            if a.default in (None, False, "", []) or a.default is argparse.SUPPRESS:
                continue  # no value to show: the help says what happens without the option
            text = fmt._get_help_string(a) % {"default": a.default} if a.help else ""
            if "default" not in text:
                hidden.append(f"{name}: {'/'.join(a.option_strings) or a.dest} = {a.default!r}")
    assert not hidden, "defaults not shown:\n" + "\n".join(hidden)


def test_workers_means_one_thing_in_every_command():
    seen = {}
    for name, parser in _parsers():
        for a in _options(parser):
            if "--workers" in a.option_strings:
                seen[name] = a.help
    assert {"baku eval", "baku collect", "baku demo", "baku ablate", "baku compare"} <= set(seen)
    for name, text in seen.items():
        assert "1 = in this process" in text, (name, text)
        if name != "baku collect":
            assert text.startswith(WORKERS_HELP), (name, text)


def test_workers_zero_is_read_as_one_with_a_note(capsys):
    assert processes(3) == 3 and processes(1) == 1
    assert processes(0, "eval") == 1
    assert "note: baku eval --workers 0 now reads as --workers 1 (in this process)" in capsys.readouterr().err
    assert [eval_workers(n) for n in (1, 2, 4)] == [0, 2, 4]  # EvalConfig counts workers besides this process
    assert [cli_workers(n) for n in (0, 1, 2)] == [1, 1, 2]
    from baku.cli import UserError

    with pytest.raises(UserError, match="--workers -1"):
        processes(-1)


def _help(*args) -> str:
    r = subprocess.run([sys.executable, "-m", "baku", *args, "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


def test_export_help_shows_both_formats_and_eval_help_every_suite():
    text = _help("export")
    assert "baku export lerobot DATASET --out DST" in text and "--image-format" in text
    assert "ONNX policy export (baku export CHECKPOINT --format onnx --out DIR)" in text
    assert "--quantize" in text and "--opset" in text
    text = _help("eval")
    for suite in ("metaworld", "libero", "dmc"):
        assert f"\n  {suite} " in text, suite
    assert "success at any step" in text and "final step of the" in text  # Meta-World's two rules
    assert "50 fixed initial states" in text and "episode return / 1000" in text
