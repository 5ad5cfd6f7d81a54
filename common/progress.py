"""Progress on stderr for long work: a bar on a terminal (tqdm's meter), plain lines elsewhere.

The core of it is sans-I/O in time: a :class:`Progress` only reads its clock
when it is called.  A stage that cannot report as it goes (one LAPACK call,
the dense eigen-solve) announces how long it is expected to take with
:meth:`Progress.expect`; then something outside the core (an adapter,
:mod:`sgi.tools.ticker`) calls :meth:`Progress.tick` a few times a second
and the bar advances on that estimate until the stage reports its end.
Nothing here starts a thread or a process.
"""

from __future__ import annotations

import contextlib
import sys
import time

#: Seconds of work before a line carries an estimate of the time left.
ETA_AFTER = 1.0
#: Fraction an estimated stage shows at most before it reports its end: a
#: solve slower than its estimate waits at 99 % rather than claiming to be done.
ESTIMATE_CAP = 0.99
#: Columns of a terminal bar when the terminal does not say.
BAR_COLUMNS = 100


def time_left(elapsed: float, done: float, total: float) -> float | None:
    """Seconds left at the rate so far, ``elapsed (total - done) / done``; None before any."""
    if not 0 < done < total:
        return None
    return elapsed * (total - done) / done


def estimated_done(elapsed: float, seconds: float, total: float) -> float:
    """Work done after ``elapsed`` of an ``seconds``-long estimated stage of ``total`` units.

    ``total * min(elapsed / seconds, ESTIMATE_CAP)``: at this rate
    :func:`time_left` is ``seconds - elapsed``, the estimate's own rest.
    """
    if seconds <= 0:
        return total * ESTIMATE_CAP
    return total * min(max(elapsed, 0.0) / seconds, ESTIMATE_CAP)


def _meter(label: str, done: float, total: float, elapsed: float, detail: str) -> str:
    """One terminal line: tqdm's meter (bar, percent, elapsed<left) with the detail after it."""
    from tqdm import tqdm  # the formatter only: no tqdm instance, so no monitor thread

    try:
        import shutil

        columns = shutil.get_terminal_size((BAR_COLUMNS, 24)).columns
    except (OSError, ValueError):  # pragma: no cover - no terminal size at all
        columns = BAR_COLUMNS
    width = max(40, min(columns - 1, BAR_COLUMNS))
    fmt = "{l_bar}{bar}| [{elapsed}<{remaining}]{postfix}"  # postfix: ", detail"
    return tqdm.format_meter(
        done,
        total,
        elapsed,
        ncols=width,
        prefix=label,
        bar_format=fmt,
        postfix=detail[: max(0, width // 2)],
    ).rstrip()


class Progress:
    """Report ``done / total`` of a named task at most every ``interval`` seconds.

    Call it as ``progress(done, total, detail)``.  ``Progress.quiet()`` gives
    one that prints nothing, for library use and tests.  A line of unfinished
    work with a total, after :data:`ETA_AFTER` seconds, also says about how
    long is left at the rate so far (:func:`time_left`).  On a terminal the
    line is a bar (tqdm's meter) rewritten in place; elsewhere (a log, a pipe)
    each report is a plain line.

    ``lock``: a context manager held around every write, for an adapter that
    calls :meth:`tick` from another thread (default: none).
    """

    def __init__(
        self,
        label: str,
        stream=None,
        interval: float = 0.5,
        enabled: bool = True,
        lock=None,
        bar: bool | None = None,
    ):
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.interval = interval
        self.enabled = enabled
        self.start = time.perf_counter()
        self._last = -float("inf")
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._bar = self._tty if bar is None else bar
        self._open_line = False
        self._lock = lock if lock is not None else contextlib.nullcontext()
        #: ``(start, seconds, total, detail)`` of the stage under way, or None.
        self.expected = None

    @classmethod
    def quiet(cls) -> Progress:
        return cls("", enabled=False)

    def __call__(self, done: float, total: float | None = None, detail: str = "") -> None:
        if not self.enabled:
            return
        with self._lock:
            self._report(done, total, detail, time.perf_counter())

    def _report(self, done, total, detail, now, force: bool = False) -> None:
        final = total is not None and done >= total
        if final:
            self.expected = None
        if not (final or force) and now - self._last < self.interval:
            return
        self._last = now
        elapsed = now - self.start
        if self._bar and total:
            self.stream.write("\r\x1b[K" + _meter(self.label, done, total, elapsed, detail))
            self._open_line = not final
            if final:
                self.stream.write("\n")
            self.stream.flush()
            return
        pct = f" {100.0 * done / total:5.1f}%" if total else ""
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

    def expect(self, seconds: float, total: float, detail: str = "") -> None:
        """A stage of ``total`` units that will report nothing until it ends, in about ``seconds``.

        Reports 0 done now (saying the estimate); each :meth:`tick` until the
        stage's final report (``done >= total``) shows it advanced by
        :func:`estimated_done`.
        """
        if not self.enabled:
            return
        with self._lock:
            now = time.perf_counter()
            self.expected = (now, float(seconds), float(total), detail)
            self._report(0, total, f"{detail}, about {seconds:.0f} s estimated", now, force=True)

    def tick(self) -> None:
        """Advance an expected stage on its estimate (no-op without one)."""
        if not self.enabled or self.expected is None:
            return
        with self._lock:
            if self.expected is None:
                return
            start, seconds, total, detail = self.expected
            now = time.perf_counter()
            done = estimated_done(now - start, seconds, total)
            if not self._bar:  # plain lines: one every few seconds is enough for a log
                if now - self._last < max(self.interval, 5.0):
                    return
            self._report(done, total, f"{detail} (estimated)", now)

    def done(self, detail: str = "done") -> None:
        if self.enabled:
            with self._lock:
                self.expected = None
                if self._open_line:
                    self.stream.write("\n")
                    self._open_line = False
                elapsed = time.perf_counter() - self.start
                self.stream.write(f"{self.label}: {detail} ({elapsed:.1f} s)\n")
                self.stream.flush()

    def note(self, text: str) -> None:
        """A line of its own, e.g. what ``--repair`` did."""
        if self.enabled:
            with self._lock:
                if self._open_line:
                    self.stream.write("\n")
                    self._open_line = False
                self.stream.write(text + "\n")
                self.stream.flush()


def expect(progress, seconds: float, total: float, detail: str) -> None:
    """``progress.expect(...)`` when ``progress`` is a :class:`Progress`, else its 0-done call.

    For library code whose ``progress`` may be any ``(done, total, detail)`` callable.
    """
    if progress is None:
        return
    if isinstance(progress, Progress):
        progress.expect(seconds, total, detail)
    else:
        progress(0, total, f"{detail}, about {seconds:.0f} s estimated")
