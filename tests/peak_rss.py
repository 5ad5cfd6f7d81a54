"""Peak memory of a command, measured honestly: in a fresh process of its own.

``resource.getrusage(RUSAGE_CHILDREN)`` in the test process would report the
largest child the test run ever waited for (an earlier encode, say), so the
command runs under a small wrapper process whose only child it is; the wrapper
prints that child's peak resident set size.
"""

from __future__ import annotations

import json
import subprocess
import sys

_WRAPPER = """
import json, resource, subprocess, sys
proc = subprocess.run(sys.argv[1:], capture_output=True, text=True, timeout=300)
peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
print(json.dumps({"rc": proc.returncode, "stdout": proc.stdout, "stderr": proc.stderr,
                  "peak_kib": peak_kib}))
"""


def run_measured(args: list[str], timeout: float = 300) -> tuple[int, str, str, float]:
    """Run ``args``; return ``(exit status, stdout, stderr, peak RSS in MB)``.

    Linux reports ``ru_maxrss`` in KiB; the figure is in MiB.
    """
    out = subprocess.run(
        [sys.executable, "-c", _WRAPPER, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=True,
    )
    result = json.loads(out.stdout)
    return result["rc"], result["stdout"], result["stderr"], result["peak_kib"] / 1024.0


def sgi_command(*args) -> list[str]:
    """The ``sgi`` command line of this interpreter, for :func:`run_measured`."""
    return [sys.executable, "-m", "sgi.tools.cli", *map(str, args)]
