"""Child processes of the ``sgi`` tool: the one module of the package that starts them.

``sgi sweep`` and ``sgi demo`` run the system as it is deployed, with
``sgi-server``, ``sgi-netem`` and ``sgi-client`` as separate processes on
loopback, and ``sgi sweep`` encodes its models with ``sgi encode`` in a child.
Everything they need of process management is here, so that the studies hold
no ``subprocess`` and no threads, and one module answers the question "what
becomes of a child when something goes wrong?":

- :class:`Service` starts a long-running child and waits, up to a timeout, for
  the first line on its stdout that is a JSON object (the server's
  ``{"listening": "HOST:PORT", ...}``, the proxy's ``{"event": "listening",
  ...}``), kept as :attr:`Service.first`.  A child that exits first, or stays
  silent past the timeout, is stopped, and an :class:`~sgi.errors.SGIError`
  names its log.
- :func:`run` runs one :class:`Command` to its end or to its timeout;
  :func:`run_all` runs several, at most ``parallel`` at once, and gives their
  outcomes in the order of the commands.
- :func:`stop` (which :meth:`Service.stop` calls) ends a child: SIGINT, then
  after ``grace`` seconds SIGTERM, then after ``grace`` more SIGKILL; it
  always reaps the child, so no zombie is left.  Every child leads a process
  group of its own and the signals go to the whole group, whose stragglers get
  a last SIGKILL, so nothing a child started outlives it (no orphan).

A child also dies with the tool: it asks the kernel (Linux ``prctl``,
``PR_SET_PDEATHSIG``) for SIGKILL when its parent ends, so even a tool
killed with SIGKILL, which unwinds nothing, leaves no child running (issue
15); a server's own children do the same, so the whole tree goes.

Children never read the terminal (their stdin is ``/dev/null``: a process
group in the background that reads the terminal would be stopped by it), and
Ctrl-C reaches them only through :func:`stop`, called by the tool as it
unwinds, so they always end in the same order.  A child inherits an ignored
SIGINT (``sgi sweep &`` from a script ignores it); the SIGTERM after the
grace period then ends it.

Where output goes: nowhere but files the caller names.  A service ``NAME``
started with ``log_dir`` writes its stderr to ``log_dir/NAME.log`` and its
stdout to ``log_dir/NAME.stdout``, which :attr:`Service.lines` reads back
(JSON objects where a line parses, text otherwise); a file rather than a pipe,
so a chatty child can never block on a full pipe, and no thread has to drain
one.  A command writes stdout and stderr, interleaved, to its ``log``.

Waiting is done by polling every :data:`POLL_INTERVAL` seconds with
``waitid(WNOWAIT)``, which sees that a child has exited without reaping it:
the child is reaped only in :func:`stop`, after its group has been signalled,
so a process-group ID is never signalled after the kernel could reuse it.
POSIX only, like the rest of the streaming system.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from sgi.errors import SGIError
from sgi.parent_death import die_with_parent

#: Seconds between two looks at a child that is being waited for.
POLL_INTERVAL = 0.02
#: Seconds :func:`stop` gives a child after SIGINT, and again after SIGTERM.
STOP_GRACE = 10.0
#: Seconds ``sgi-server`` may take to encode its models and start listening
#: (the eigen-solve of a large mesh is cached).
SERVER_START_TIMEOUT = 900.0
#: Seconds a service that encodes nothing (``sgi-netem``) may take to start listening.
SERVICE_START_TIMEOUT = 30.0


def python_module(module: str) -> list[str]:
    """The argv that runs ``python -m MODULE`` with this interpreter."""
    return [sys.executable, "-m", module]


def _spawn(argv: Sequence[str], stdout, stderr) -> subprocess.Popen:
    """Start ``argv`` as the leader of a new process group, stdin from /dev/null.

    The child gets SIGKILL if this process dies (:func:`sgi.parent_death.die_with_parent`).
    """
    try:
        return subprocess.Popen(
            list(argv),
            stdin=subprocess.DEVNULL,
            stdout=stdout,
            stderr=stderr,
            process_group=0,
            preexec_fn=die_with_parent(),
        )
    except OSError as exc:
        raise SGIError(f"cannot start {argv[0]}: {exc.strerror or exc}") from None


def _has_exited(proc: subprocess.Popen, timeout: float = 0.0) -> bool:
    """Whether ``proc`` has exited, waiting up to ``timeout`` s; never reaps it."""
    if proc.returncode is not None:
        return True
    deadline = time.monotonic() + timeout
    while True:
        if os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None:
            return True
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return False
        time.sleep(min(POLL_INTERVAL, remaining))


def _signal_group(proc: subprocess.Popen, signum: int) -> None:
    try:
        os.killpg(proc.pid, signum)
    except ProcessLookupError:  # the group is empty: nothing left to signal
        pass


def stop(proc: subprocess.Popen, grace: float | None = None) -> int:
    """End ``proc`` and its process group, reap it, and return its exit status.

    Parameters
    ----------
    proc : a child started by this module (it leads its own process group).
    grace : seconds, how long SIGINT, then SIGTERM, may take before the next
        signal (default :data:`STOP_GRACE`); SIGKILL is waited for without
        limit (it cannot be refused).

    Returns
    -------
    The status as :attr:`subprocess.Popen.returncode` gives it: the exit code,
    or minus the signal that ended the child.  Calling it again on the same
    child returns the same status and signals nothing.
    """
    if proc.returncode is not None:
        return proc.returncode
    grace = STOP_GRACE if grace is None else grace
    for signum in (signal.SIGINT, signal.SIGTERM):
        if _has_exited(proc):
            break
        _signal_group(proc, signum)
        if _has_exited(proc, grace):
            break
    # The leader is dead or unreaped, so its group ID is still its own: a
    # last SIGKILL ends whatever else is in the group, the leader included.
    _signal_group(proc, signal.SIGKILL)
    return proc.wait()


class Service:
    """A long-running child whose first JSON line on stdout says it is ready.

    Parameters
    ----------
    name : names its files, ``log_dir/NAME.log`` (stderr) and
        ``log_dir/NAME.stdout`` (stdout), and its errors.
    argv : the command.
    log_dir : an existing directory.
    timeout : seconds to wait for the first JSON object on stdout.

    Raises
    ------
    SGIError
        If the child cannot start, exits before that line, or stays silent
        past ``timeout``; the child is stopped first, and the message names
        its log.

    Use :meth:`stop` (or ``with``) when done; :attr:`lines` reads what the
    child wrote on stdout so far, all of it once stopped.
    """

    def __init__(self, name: str, argv: Sequence[str], log_dir: Path, timeout: float):
        self.name = name
        self.log = Path(log_dir) / f"{name}.log"
        self.stdout_path = Path(log_dir) / f"{name}.stdout"
        self._lines: list[dict | str] = []
        self._partial = b""
        # The parent closes its copies of the two files at once; the child keeps its own.
        with open(self.stdout_path, "wb") as out, open(self.log, "wb") as err:
            self.proc = _spawn(argv, out, err)
        self._reader = open(self.stdout_path, "rb")  # noqa: SIM115 (closed in stop)
        try:
            self.first: dict = self._wait_for_first(timeout)
        except BaseException:
            self.stop()
            raise

    def _wait_for_first(self, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            exited = _has_exited(self.proc)  # looked at before reading: no last line is missed
            for item in self.lines:
                if isinstance(item, dict):
                    return item
            if exited:
                status = self.stop()
                raise SGIError(
                    f"{self.name} exited (status {status}) before it was listening; see {self.log}"
                )
            if time.monotonic() >= deadline:
                self.stop()
                raise SGIError(f"{self.name} did not start within {timeout:g} s; see {self.log}")
            time.sleep(POLL_INTERVAL)

    @property
    def lines(self) -> list[dict | str]:
        """Every complete line of stdout so far: a dict where it is a JSON object."""
        if not self._reader.closed:
            self._take(self._reader.read())
        return list(self._lines)

    def _take(self, data: bytes, final: bool = False) -> None:
        *complete, self._partial = (self._partial + data).split(b"\n")
        if final and self._partial:
            complete.append(self._partial)
            self._partial = b""
        for raw in complete:
            text = raw.decode("utf-8", "replace")
            try:
                item = json.loads(text)
            except ValueError:
                item = text
            self._lines.append(item if isinstance(item, dict) else text)

    @property
    def returncode(self) -> int | None:
        """The exit status once stopped, None before."""
        return self.proc.returncode

    def stop(self, grace: float | None = None) -> int:
        """Stop the child as :func:`stop` does and read the rest of its stdout."""
        status = stop(self.proc, grace)
        if not self._reader.closed:
            self._take(self._reader.read(), final=True)
            self._reader.close()
        return status

    def __enter__(self) -> Service:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


@dataclass(frozen=True)
class Command:
    """A one-shot child: ``argv``, its ``log`` file (stdout and stderr), ``timeout`` in s."""

    argv: Sequence[str]
    log: Path
    timeout: float = math.inf


@dataclass(frozen=True)
class Outcome:
    """How a :class:`Command` ended: its exit status, and whether it was stopped
    at its timeout (then ``returncode`` is what the stop left, e.g. -2 for SIGINT)."""

    returncode: int
    timed_out: bool


def run(command: Command) -> Outcome:
    """Run ``command`` to its end, or stop it (:func:`stop`) at its timeout."""
    return run_all([command])[0]


def run_all(commands: Sequence[Command], parallel: int = 1) -> list[Outcome]:
    """Run ``commands``, at most ``parallel`` at once, in order of start.

    Returns one :class:`Outcome` per command, in the order of ``commands``.
    If anything interrupts the wait (Ctrl-C), the children still running are
    stopped before the exception goes on.
    """
    if parallel < 1:
        raise ValueError(f"parallel must be >= 1, not {parallel}")
    waiting = deque(enumerate(commands))
    running: dict[int, tuple[subprocess.Popen, float]] = {}
    outcomes: list[Outcome | None] = [None] * len(commands)
    try:
        while waiting or running:
            while waiting and len(running) < parallel:
                index, command = waiting.popleft()
                with open(command.log, "wb") as log:
                    proc = _spawn(command.argv, log, subprocess.STDOUT)
                running[index] = (proc, time.monotonic() + command.timeout)
            for index, (proc, deadline) in list(running.items()):
                if _has_exited(proc):
                    outcomes[index] = Outcome(stop(proc), timed_out=False)
                elif time.monotonic() >= deadline:
                    outcomes[index] = Outcome(stop(proc), timed_out=True)
                else:
                    continue
                del running[index]
            if running:
                time.sleep(POLL_INTERVAL)
    finally:
        for proc, _ in running.values():
            stop(proc)
    return outcomes  # type: ignore[return-value]  (every slot is filled by now)


def fork_repeating(action, every: float, stream=None) -> int:
    """Fork a child that calls ``action()`` every ``every`` seconds until it is killed; its pid.

    For :mod:`sgi.tools.ticker`, whose bar must be redrawn while this
    process is blocked in a call that holds the GIL (no thread of it can
    run).  The child ignores SIGINT (Ctrl-C is the parent's, which then ends
    it with :func:`end_repeating`), dies with the parent even after SIGKILL
    (``PR_SET_PDEATHSIG``), runs nothing but ``action`` and leaves by
    ``os._exit`` (no cleanup of the parent's state).  ``stream`` is flushed
    first, so nothing buffered is written twice.
    """
    preexec = die_with_parent()
    if stream is not None:
        stream.flush()
    pid = os.fork()
    if pid == 0:
        try:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            if preexec is not None:
                preexec()
            while True:
                time.sleep(every)
                action()
        finally:
            os._exit(0)
    return pid


def end_repeating(pid: int) -> None:
    """SIGKILL the child of :func:`fork_repeating` and reap it (gone already: nothing to do)."""
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    try:
        os.waitpid(pid, 0)
    except ChildProcessError:
        pass
