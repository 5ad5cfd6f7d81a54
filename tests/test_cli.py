"""Every ``sgi`` subcommand explains itself and refuses unknown options cleanly."""

from __future__ import annotations

import subprocess
import sys

import pytest

from sgi.tools.cli import build_parser


def _choices(parser, dest):
    return next(a for a in parser._actions if a.dest == dest).choices


def _subcommands():
    """Every leaf command, as a tuple of words (``("study", "rd")`` for a group)."""
    leaves = []
    for name, sub in sorted(_choices(build_parser(), "command").items()):
        group = [a for a in sub._actions if a.dest == name]
        if group:
            leaves += [(name, study) for study in sorted(group[0].choices)]
        else:
            leaves.append((name,))
    return leaves


def sgi(*args):
    return subprocess.run(
        [sys.executable, "-m", "sgi.tools.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_top_level_help_lists_every_subcommand():
    proc = sgi("--help")
    assert proc.returncode == 0
    for words in _subcommands():
        assert words[0] in proc.stdout


@pytest.mark.parametrize("name", _subcommands())
def test_subcommand_help_and_json_option(name):
    proc = sgi(*name, "--help")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"usage: sgi {' '.join(name)}")
    assert "--json" in proc.stdout


@pytest.mark.parametrize("name", _subcommands())
def test_unknown_option_exits_2(name):
    proc = sgi(*name, "--no-such-option")
    assert proc.returncode == 2
    assert "unrecognized arguments" in proc.stderr or "error" in proc.stderr
