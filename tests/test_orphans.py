"""kill -9 of a parent leaves no child running (issue 15): ``PR_SET_PDEATHSIG`` in the child.

A parent killed with SIGKILL unwinds nothing, so its children used to run on
under PID 1: a server's start-up encode at 99 % CPU for about 24 s, its
``--workers`` for ever.  Each child now asks the kernel for SIGKILL when its
parent dies (:func:`sgi.parent_death.die_with_parent`).  The full check,
with ``sgi demo``'s server, proxy and client, is ``python -m bench.reliability
--only orphans``.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time

import pytest
from conftest import SPOT

from bench.reliability import ORPHAN_GRACE, orphans_after_kill

pytestmark = [
    pytest.mark.timeout(300),
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's"),
]

SLEEPER = [sys.executable, "-c", "import time; time.sleep(120)"]


def _parent(argv: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        argv,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def _spawns(code: str) -> list[str]:
    return [sys.executable, "-c", f"import subprocess, sys, time\n{code}\ntime.sleep(120)"]


def test_a_plain_child_outlives_a_killed_parent_so_the_check_can_fail():
    parent = _parent(_spawns(f"subprocess.Popen({SLEEPER!r})"))
    result = orphans_after_kill(parent, lambda c: any("sleep(120)" in x for x in c.values()))
    assert result["children"] == 1 and result["alive_after_s"] is None
    assert result["survivors"] and "sleep(120)" in result["survivors"][0]


def test_a_child_the_tool_starts_dies_with_it():
    code = f"from sgi.tools import launch\nlaunch._spawn({SLEEPER!r}, None, None)"
    result = orphans_after_kill(
        _parent(_spawns(code)), lambda c: any("sleep(120)" in x for x in c.values())
    )
    assert result["children"] == 1 and result["survivors"] == []
    assert result["alive_after_s"] is not None and result["alive_after_s"] < ORPHAN_GRACE


def test_die_with_parent_exits_a_child_whose_parent_is_already_gone(tmp_path):
    # The race the getppid check closes: the parent gone before prctl took effect.
    mark = tmp_path / "survived"
    code = (
        "import os, time\nfrom sgi.parent_death import die_with_parent\n"
        "f = die_with_parent()\nif os.fork() == 0:\n"
        f"    time.sleep(0.5); f(); open({str(mark)!r}, 'w').close(); os._exit(0)\n"
        "os._exit(0)"
    )
    subprocess.run([sys.executable, "-c", code], timeout=60, check=True)
    time.sleep(2.0)  # the orphaned grandchild's f() ran long ago
    assert not mark.exists()


@pytest.mark.slow
def test_a_killed_server_s_start_up_encode_dies_with_it(tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    shutil.copy(SPOT, models / "spot.ply")
    argv = [sys.executable, "-m", "sgi.server.cli", "--models", str(models), "--port", "0"]
    argv += ["--cache-dir", str(tmp_path / "cache"), "--quiet"]
    result = orphans_after_kill(
        _parent(argv), lambda c: any("sgi.tools.cli encode" in x for x in c.values())
    )
    assert result["children"] >= 1 and result["survivors"] == [], result
