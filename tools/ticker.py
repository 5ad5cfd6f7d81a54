"""A bar that advances on its estimate while a blocking call holds the interpreter.

The core's progress reads its clock only when called (:mod:`sgi.progress`);
a stage that blocks in one library call (the dense eigen-solve) announces its
estimated length with ``Progress.expect``.  SciPy's LAPACK wrappers hold the
GIL for the whole call (measured: a thread ticking every 50 ms ran once
during a 31 s ``eigh``), so no thread of this process can redraw the bar.
This adapter forks a small child for the estimated stage
(:func:`sgi.tools.launch.fork_repeating`, the module that starts processes): it redraws the bar
every :data:`TICK_SECONDS` from its copy of the progress and is killed (and
reaped) the moment the stage reports anything else.  Only on a terminal: in a
log the stage's first line says the estimate, and the child would only add
lines.  The child dies with this process even after SIGKILL and ignores
SIGINT (Ctrl-C is for the parent, which then ends it).
"""

from __future__ import annotations

import contextlib
import sys

from sgi.progress import Progress
from sgi.tools import launch

#: Seconds between two redraws of the bar.
TICK_SECONDS = 0.25


class TickingProgress(Progress):
    """A :class:`Progress` whose estimated stages redraw themselves from a forked child."""

    def __init__(self, label: str, every: float = TICK_SECONDS, **kwargs):
        super().__init__(label, **kwargs)
        self.every = every
        self.child: int | None = None

    def expect(self, seconds: float, total: float, detail: str = "") -> None:
        self.stop_ticking()
        super().expect(seconds, total, detail)
        if self.enabled and self._bar:
            self._fork()

    def __call__(self, done: float, total: float | None = None, detail: str = "") -> None:
        self.stop_ticking()
        super().__call__(done, total, detail)

    def done(self, detail: str = "done") -> None:
        self.stop_ticking()
        super().done(detail)

    def note(self, text: str) -> None:
        self.stop_ticking()
        super().note(text)

    def _fork(self) -> None:
        self.child = launch.fork_repeating(lambda: Progress.tick(self), self.every, self.stream)

    def stop_ticking(self) -> None:
        """Kill and reap the redrawing child, if any (its next line never starts)."""
        if self.child is not None:
            pid, self.child = self.child, None
            launch.end_repeating(pid)


@contextlib.contextmanager
def ticking(label: str, enabled: bool = True, every: float = TICK_SECONDS, stream=None):
    """A :class:`TickingProgress` for ``label``; no child outlives the block, however it ends.

    ``with ticking("eigen-solve", enabled=not quiet) as progress: ...``
    """
    progress = TickingProgress(
        label, every=every, enabled=enabled, stream=stream if stream is not None else sys.stderr
    )
    try:
        yield progress
    finally:
        progress.stop_ticking()
