"""``baku import FORMAT --help`` shows that format's options and defaults; old command lines still work."""

from __future__ import annotations

import re

import pytest

from baku.cli import main


def help_of(fmt: str, capsys) -> str:
    with pytest.raises(SystemExit) as e:
        main(["import", fmt, "--help"])
    assert e.value.code == 0
    return " ".join(capsys.readouterr().out.split())  # argparse wraps lines: compare on single spaces


def options(text: str) -> set[str]:
    return set(re.findall(r"(?<![\w-])--[a-z][a-z-]+", text))


def test_each_format_lists_its_own_options_and_defaults(capsys):
    libero, robomimic, lerobot = (help_of(f, capsys) for f in ("libero", "robomimic", "lerobot"))
    hdf5_only = {"--align", "--filter-key", "--instruction-from", "--max-demos"}
    assert hdf5_only <= options(libero) and hdf5_only <= options(robomimic)
    assert "--action" not in options(libero) and "--max-episodes" not in options(libero)
    assert {"--action", "--max-episodes"} <= options(lerobot)
    assert not ({"--align", "--filter-key", "--instruction-from"} & options(lerobot))
    # Defaults, per format.
    assert "(default: agentview_rgb=agentview,eye_in_hand_rgb=eye_in_hand)" in libero
    assert "(default: joint_states,gripper_states)" in libero and "turn images upright (default: vertical)" in libero
    assert "{shift,rerender,none}" in libero and "(default: shift; see below)" in libero
    assert "(default: robot0_eef_pos,robot0_eef_quat,robot0_gripper_qpos)" in robomimic
    assert "turn images upright (default: none)" in robomimic and "(default: none; see below)" in robomimic
    assert "rerender" not in robomimic  # needs the LIBERO simulator
    assert "(default: observation.state)" in lerobot and "the action feature (default: action)" in lerobot
    assert "turn images upright (default: none)" in lerobot
    for text in (libero, robomimic, lerobot):
        assert "resize images to N x N (default: 0 = keep the source size)" in text


def test_import_without_format_lists_the_formats(capsys):
    with pytest.raises(SystemExit) as e:
        main(["import", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert all(f in out for f in ("libero", "robomimic", "lerobot"))
    with pytest.raises(SystemExit) as e:
        main(["import", "lerobot", "src", "--out", "x", "--align", "shift"])  # not a lerobot option
    assert e.value.code == 2 and "unrecognized arguments: --align shift" in capsys.readouterr().err


def test_old_command_lines_still_parse():
    from baku.cli import build_parser

    p = build_parser()
    a = p.parse_args(["import", "libero", "SRC", "--out", "DST", "--image-size", "84", "--max-demos", "3"])
    assert (a.format, a.src, a.out, a.image_size, a.max_demos, a.align) == ("libero", "SRC", "DST", 84, 3, None)
    a = p.parse_args(["import", "lerobot", "SRC", "--out", "DST", "--max-demos", "2", "--flip", "vertical"])
    assert (a.format, a.max_demos, a.flip) == ("lerobot", 2, "vertical")
    a = p.parse_args(["import", "robomimic", "SRC", "--out", "DST", "--filter-key", "train", "--state", "states"])
    assert (a.format, a.filter_key, a.state, a.align) == ("robomimic", "train", "states", None)
