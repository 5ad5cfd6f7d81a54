"""Children that die with their parent, even when the parent is killed with SIGKILL (issue 15).

A parent that unwinds (SIGINT, SIGTERM, an exception) ends its children
itself; one killed with SIGKILL cannot, and its children would run on,
reparented to PID 1 (a start-up encode at 99 % CPU for 24 s, a server's
workers for ever).  :func:`die_with_parent` gives a ``preexec_fn`` that asks
the kernel to send the child SIGKILL when its parent ends (Linux
``prctl(PR_SET_PDEATHSIG)``).  Only the function is here; the processes are
started by ``sgi.tools.launch`` and ``sgi.server.cli``.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable

#: prctl's option that sets the signal a process gets when its parent dies.
PR_SET_PDEATHSIG = 1


def die_with_parent() -> Callable[[], None] | None:
    """A ``preexec_fn`` for a child that must not outlive this process, even by SIGKILL.

    In the child, after the fork: ``prctl(PR_SET_PDEATHSIG, SIGKILL)``, then an
    immediate exit if the parent died before that call took effect (the
    child's parent is then no longer this process).  The kernel sends the
    signal when the *thread* that forked ends, so start such children from a
    thread that lives as long as the process (the main thread, or the event
    loop's).  Returns None where there is no ``prctl`` (not Linux).
    """
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl  # looked up before the fork
    except (OSError, AttributeError):
        return None
    parent = os.getpid()

    def preexec() -> None:
        prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        if os.getppid() != parent:
            os._exit(1)

    return preexec
