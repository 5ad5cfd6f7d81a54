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


def _parsers():
    """``(words, parser)`` of every leaf command and of the ``study`` group itself."""
    found = []
    for name, sub in sorted(_choices(build_parser(), "command").items()):
        group = [a for a in sub._actions if a.dest == name]
        found.append(((name,), sub))
        for study, leaf in sorted(group[0].choices.items()) if group else []:
            found.append(((name, study), leaf))
    return found


def test_every_option_of_every_command_has_help():
    import argparse

    missing = set()
    for words, parser in _parsers():
        for action in parser._actions:
            if action.help is None and not isinstance(action, argparse._SubParsersAction):
                missing.add((" ".join(words), (action.option_strings or [action.dest])[0]))
    assert missing == set()


@pytest.mark.parametrize("script", ["sgi", "sgi-server", "sgi-client", "sgi-netem"])
def test_every_console_script_says_its_version(script):
    from sgi import __version__

    module = {"sgi": "sgi.tools.cli"}.get(script, f"sgi.{script.removeprefix('sgi-')}.cli")
    proc = subprocess.run(
        [sys.executable, "-m", module, "--version"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"{script} {__version__}"


def test_sgi_info_reports_on_stdout_so_it_can_be_redirected():
    # Issue 16: `sgi info > report.txt` was empty, the report went to stderr.
    from sgi.codec.mesh import DEFAULT_MESH

    proc = sgi("info")
    assert proc.returncode == 0 and proc.stderr == ""
    assert proc.stdout.splitlines()[0] == f"{DEFAULT_MESH}: 2930 vertices, 5856 faces, 8784 edges"
    assert proc.stdout.splitlines()[-1] == "  valid for SGI"
    model = DEFAULT_MESH.with_suffix(".sgi")
    proc = sgi("info", str(model))
    assert proc.returncode == 0 and proc.stderr == ""
    assert proc.stdout.startswith(f"{model}: format 3, sgi, grid-only, 2930 input vertices")


def test_sgi_decode_o_dash_writes_the_ply_to_stdout(tmp_path):
    # Issue 16: `-o -` for stdout where a single file is written.
    from sgi.codec.mesh import DEFAULT_MESH

    model = DEFAULT_MESH.with_suffix(".sgi")
    assert sgi("decode", str(model), "-o", str(tmp_path / "a.ply")).returncode == 0
    proc = subprocess.run(
        [sys.executable, "-m", "sgi.tools.cli", "decode", str(model), "-o", "-"],
        capture_output=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == (tmp_path / "a.ply").read_bytes()
    assert not (tmp_path / "-").exists() and list(tmp_path.iterdir()) == [tmp_path / "a.ply"]
    refused = sgi("decode", str(model), "-o", "-", "--json")
    assert refused.returncode == 2 and refused.stdout == ""


def test_sgi_encode_o_dash_writes_the_model_to_stdout(tmp_path):
    # Issue 16: `sgi encode -o -` wrote a file named "-".
    from sgi.codec.mesh import DEFAULT_MESH

    args = ["encode", str(DEFAULT_MESH), "--gi", "--res", "128", "--quiet"]
    assert sgi(*args, "-o", str(tmp_path / "a.sgi")).returncode == 0
    proc = subprocess.run(
        [sys.executable, "-m", "sgi.tools.cli", *args, "-o", "-"],
        capture_output=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == (tmp_path / "a.sgi").read_bytes()
    assert list(tmp_path.iterdir()) == [tmp_path / "a.sgi"]
    refused = sgi(*args, "-o", "-", "--json")
    assert refused.returncode == 2 and refused.stdout == ""
