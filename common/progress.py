"""Progress on stderr for long work: a rewritten line on a terminal, plain lines elsewhere."""

from __future__ import annotations

import sys
import time

#: Seconds of work before a line carries an estimate of the time left.
ETA_AFTER = 1.0


def time_left(elapsed: float, done: float, total: float) -> float | None:
    """Seconds left at the rate so far, ``elapsed (total - done) / done``; None before any."""
    if not 0 < done < total:
        return None
    return elapsed * (total - done) / done


class Progress:
    """Report ``done / total`` of a named task at most every ``interval`` seconds.

    Call it as ``progress(done, total, detail)``.  ``Progress.quiet()`` gives
    one that prints nothing, for library use and tests.  A line of unfinished
    work with a total, after :data:`ETA_AFTER` seconds, also says about how
    long is left at the rate so far (:func:`time_left`).
    """

    def __init__(self, label: str, stream=None, interval: float = 0.5, enabled: bool = True):
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.interval = interval
        self.enabled = enabled
        self.start = time.perf_counter()
        self._last = -float("inf")
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._open_line = False

    @classmethod
    def quiet(cls) -> Progress:
        return cls("", enabled=False)

    def __call__(self, done: float, total: float | None = None, detail: str = "") -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        final = total is not None and done >= total
        if not final and now - self._last < self.interval:
            return
        self._last = now
        pct = f" {100.0 * done / total:5.1f}%" if total else ""
        elapsed = now - self.start
        left = time_left(elapsed, done, total) if total and elapsed >= ETA_AFTER else None
        eta = f", about {left:.0f} s left" if left is not None else ""
        text = f"{self.label}:{pct} {detail} ({elapsed:.1f} s{eta})".rstrip()
        if self._tty:
            self.stream.write("\r\x1b[K" + text)
            self._open_line = not final
            if final:
                self.stream.write("\n")
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def done(self, detail: str = "done") -> None:
        if self.enabled:
            if self._open_line:
                self.stream.write("\n")
                self._open_line = False
            elapsed = time.perf_counter() - self.start
            self.stream.write(f"{self.label}: {detail} ({elapsed:.1f} s)\n")
            self.stream.flush()

    def note(self, text: str) -> None:
        """A line of its own, e.g. what ``--repair`` did."""
        if self.enabled:
            if self._open_line:
                self.stream.write("\n")
                self._open_line = False
            self.stream.write(text + "\n")
            self.stream.flush()
