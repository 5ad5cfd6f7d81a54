"""Every ``sgi`` subcommand explains itself and refuses unknown options cleanly."""

from __future__ import annotations

import json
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


def _report_cases():
    """``(argv, the report's first line starts with, marks)`` of every command that reports."""
    from sgi.codec.mesh import DEFAULT_MESH

    mesh, model = str(DEFAULT_MESH), str(DEFAULT_MESH.with_suffix(".sgi"))
    slow = pytest.mark.slow
    return [
        pytest.param(["param", mesh], f"{mesh}: 0 flipped triangles", id="param"),
        pytest.param(["gi", mesh, "--res", "64"], f"{mesh}: 64 x 64 16-bit GI", id="gi"),
        pytest.param(
            ["encode", mesh, "--gi", "--res", "64", "-o", "{tmp}/a.sgi"],
            "{tmp}/a.sgi: GI [64x64",
            id="encode",
        ),
        pytest.param(
            ["decode", model, "-o", "{tmp}/a.ply"], "{tmp}/a.ply: 16386 vertices", id="decode"
        ),
        pytest.param(
            ["render", model, "--size", "64", "48", "-o", "{tmp}/a.png"],
            "{tmp}/a.png: 64 x 48 render",
            id="render",
        ),
        pytest.param(
            ["spectrum", mesh, "--m", "40"],
            f"{mesh}: 2930 vertices, 40 eigenfunctions",
            id="spectrum",
            marks=slow,
        ),
        pytest.param(["eval", mesh, model], f"{model}: grid-only", id="eval", marks=slow),
    ]


@pytest.mark.parametrize(("argv", "first"), _report_cases())
def test_every_command_reports_on_stdout_and_keeps_stderr_for_progress(argv, first, tmp_path):
    # Issue 16: reports on stdout (`sgi X > report.txt`), progress and logs on stderr;
    # with --json the JSON object alone is on stdout and no text report anywhere.
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    first = first.replace("{tmp}", str(tmp_path))
    proc = sgi(*argv)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(first), proc.stdout
    assert first not in proc.stderr
    for line in proc.stderr.splitlines():  # progress lines only: "stage: ..."
        assert line.split(":")[0] in {"ricci flow", "eigen-solve", "jpeg 2000"}, line
    proc = sgi(*argv, "--json")
    assert proc.returncode == 0, proc.stderr
    assert isinstance(json.loads(proc.stdout), dict)
    assert first not in proc.stderr


def test_every_command_that_encodes_has_the_one_default_budget():
    # Issue 16: --bpp defaulted to 0.4 (encode), 2 (sgi-server), 4 (sweep) and 12 (demo).
    # The studies that tabulate the paper's budgets take lists (table1, rd): no default
    # budget of a run, so they are not counted here.
    from sgi.codec.constants import DEFAULT_BPP
    from sgi.server.cli import build_parser as server_parser

    found = {}
    for words, parser in [*_parsers(), (("sgi-server",), server_parser())]:
        for action in parser._actions:
            if "--bpp" in action.option_strings and action.nargs is None:
                found[" ".join(words)] = action.default
    assert set(found) >= {"encode", "sweep", "demo", "sgi-server"}, found
    assert all(value == DEFAULT_BPP for value in found.values()), found
