"""sgi.tools.launch: services, one-shot commands and stops, on real child processes.

Every child is ``python -c SCRIPT``.  A child is "reaped" when ``waitpid`` no
longer knows it (ChildProcessError): no zombie of ours is left.  A grandchild
is "gone" when it no longer runs (absent, or a zombie its new parent owes a
wait): no orphan outlives the stop.
"""

from __future__ import annotations

import os
import signal
import sys
import textwrap
import time
from pathlib import Path

import pytest

from sgi.errors import SGIError
from sgi.tools import launch


def python(script: str) -> list[str]:
    return [sys.executable, "-c", textwrap.dedent(script)]


@pytest.fixture
def spawned(monkeypatch):
    """Every Popen the launcher starts during the test, in order."""
    procs = []
    spawn = launch._spawn

    def recording(*args, **kwargs):
        proc = spawn(*args, **kwargs)
        procs.append(proc)
        return proc

    monkeypatch.setattr(launch, "_spawn", recording)
    return procs


def assert_reaped(pid: int) -> None:
    with pytest.raises(ChildProcessError):
        os.waitpid(pid, os.WNOHANG)


def is_running(pid: int) -> bool:
    """Whether ``pid`` exists and is not a zombie (Linux /proc)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def wait_until_not_running(pid: int, attempts: int = 500) -> bool:
    # A SIGKILLed process leaves the run queue at once but may take a moment
    # to be torn down; look a bounded number of times.
    for _ in range(attempts):
        if not is_running(pid):
            return True
        time.sleep(0.02)
    return False


LISTENING_SERVICE = """
    import json, sys, time
    print("warming up", flush=True)
    print("booting", file=sys.stderr, flush=True)
    print(json.dumps({"listening": "127.0.0.1:4242"}), flush=True)
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        print(json.dumps({"event": "final", "served": 3}), flush=True)
        print("partial line without newline", end="", flush=True)
"""


def test_service_waits_for_its_first_json_line_and_keeps_every_line_after_stop(tmp_path, spawned):
    service = launch.Service("server", python(LISTENING_SERVICE), tmp_path, timeout=60)
    assert service.first == {"listening": "127.0.0.1:4242"}
    assert service.returncode is None
    assert service.stop() == 0  # it caught SIGINT and ended cleanly
    assert service.lines == [
        "warming up",
        {"listening": "127.0.0.1:4242"},
        {"event": "final", "served": 3},
        "partial line without newline",
    ]
    assert (tmp_path / "server.log").read_text() == "booting\n"
    assert (tmp_path / "server.stdout").read_text().startswith("warming up\n")
    assert service.stop() == 0  # a second stop signals nothing and says the same
    assert_reaped(spawned[0].pid)


def test_service_as_a_context_manager_is_stopped_on_leaving(tmp_path, spawned):
    with launch.Service("s", python(LISTENING_SERVICE), tmp_path, timeout=60) as service:
        assert service.first["listening"] == "127.0.0.1:4242"
    assert service.returncode == 0
    assert_reaped(spawned[0].pid)


def test_a_service_that_never_answers_times_out_and_is_gone(tmp_path, spawned, monkeypatch):
    # It prints text, never a JSON object, and ignores SIGINT: the timeout
    # stops it through the whole escalation.
    monkeypatch.setattr(launch, "STOP_GRACE", 0.2)
    script = """
        import signal, time
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        print("still starting", flush=True)
        time.sleep(600)
    """
    with pytest.raises(SGIError) as error:
        launch.Service("mute", python(script), tmp_path, timeout=0.5)
    message = str(error.value)
    assert "mute did not start within 0.5 s" in message
    assert str(tmp_path / "mute.log") in message
    (proc,) = spawned
    assert proc.returncode is not None
    assert_reaped(proc.pid)
    assert not is_running(proc.pid)


def test_a_service_that_exits_early_is_reported_with_its_status_and_log(tmp_path, spawned):
    script = """
        import sys
        print("sgi-server: error: no models in /nowhere", file=sys.stderr)
        sys.exit(3)
    """
    with pytest.raises(SGIError) as error:
        launch.Service("server-uep", python(script), tmp_path, timeout=60)
    log = tmp_path / "server-uep.log"
    assert str(error.value) == f"server-uep exited (status 3) before it was listening; see {log}"
    assert "no models in /nowhere" in log.read_text()
    assert_reaped(spawned[0].pid)


def test_a_service_that_cannot_start_is_one_clear_error(tmp_path):
    with pytest.raises(SGIError, match="cannot start /no/such/program"):
        launch.Service("ghost", ["/no/such/program"], tmp_path, timeout=1)


def test_stop_escalates_sigint_sigterm_sigkill_on_a_child_that_ignores_both(tmp_path, spawned):
    script = """
        import json, signal, sys, time
        def note(signum, frame):
            print(signal.Signals(signum).name, file=sys.stderr, flush=True)
        signal.signal(signal.SIGINT, note)
        signal.signal(signal.SIGTERM, note)
        print(json.dumps({"listening": "here"}), flush=True)
        while True:
            time.sleep(1)
    """
    service = launch.Service("stubborn", python(script), tmp_path, timeout=60)
    assert service.stop(grace=0.3) == -signal.SIGKILL
    # It saw SIGINT, then SIGTERM, each once, and SIGKILL ended it.
    assert (tmp_path / "stubborn.log").read_text().split() == ["SIGINT", "SIGTERM"]
    assert_reaped(spawned[0].pid)


def test_stop_leaves_no_orphan_when_the_child_exits_before_its_own_child(tmp_path):
    # The service starts a grandchild that ignores SIGINT and SIGTERM, then
    # exits on SIGINT without waiting for it: only the group's last SIGKILL
    # can end the grandchild.
    script = """
        import json, subprocess, sys, time
        grandchild = subprocess.Popen(
            [sys.executable, "-c",
             "import signal, sys, time\\n"
             "signal.signal(signal.SIGINT, signal.SIG_IGN)\\n"
             "signal.signal(signal.SIGTERM, signal.SIG_IGN)\\n"
             "print('ready', flush=True)\\n"
             "time.sleep(600)\\n"],
            stdout=subprocess.PIPE, text=True,
        )
        assert grandchild.stdout.readline() == "ready\\n"
        print(json.dumps({"grandchild": grandchild.pid}), flush=True)
        try:
            while True:
                time.sleep(1)
        except KeyboardInterrupt:
            sys.exit(0)
    """
    service = launch.Service("parent", python(script), tmp_path, timeout=60)
    grandchild = service.first["grandchild"]
    assert is_running(grandchild)
    assert service.stop(grace=5) == 0
    assert wait_until_not_running(grandchild)


def test_run_gives_the_exit_status_and_logs_stdout_and_stderr(tmp_path, spawned):
    log = tmp_path / "encode.log"
    script = """
        import sys
        print("out", flush=True)
        print("err", file=sys.stderr, flush=True)
        sys.exit(5)
    """
    outcome = launch.run(launch.Command(python(script), log, timeout=60))
    assert outcome == launch.Outcome(returncode=5, timed_out=False)
    assert log.read_text().split() == ["out", "err"]
    assert_reaped(spawned[0].pid)


def test_run_stops_a_command_at_its_timeout(tmp_path, spawned):
    log = tmp_path / "client.log"
    command = launch.Command(python("import time; time.sleep(600)"), log, timeout=0.3)
    outcome = launch.run(command)
    assert outcome.timed_out
    assert outcome.returncode != 0
    assert_reaped(spawned[0].pid)


RENDEZVOUS = """
    import os, sys, time
    index, folder, partner, status = int(sys.argv[1]), sys.argv[2], sys.argv[3], int(sys.argv[4])
    def journal(mark):
        fd = os.open(os.path.join(folder, "journal"), os.O_WRONLY | os.O_APPEND | os.O_CREAT)
        os.write(fd, f"{mark}{index}\\n".encode())
        os.close(fd)
    journal("+")
    open(os.path.join(folder, f"started-{index}"), "w").close()
    if partner != "-":
        # Succeeds only if the partner runs at the same time.
        for _ in range(1000):
            if os.path.exists(os.path.join(folder, f"started-{partner}")):
                break
            time.sleep(0.02)
        else:
            status = 99
    time.sleep(0.2)
    journal("-")
    sys.exit(status)
"""


def test_run_all_keeps_the_order_of_the_commands_and_at_most_parallel_at_once(tmp_path):
    # Commands 0 and 1 each wait for the other to have started, so they pass
    # only if run side by side; 2 and 3 exit with their own statuses.
    plan = [(0, "1", 0), (1, "0", 0), (2, "-", 3), (3, "-", 4), (4, "-", 0)]
    commands = [
        launch.Command(
            python(RENDEZVOUS) + [str(i), str(tmp_path), partner, str(status)],
            tmp_path / f"c{i}.log",
            timeout=120,
        )
        for i, partner, status in plan
    ]
    outcomes = launch.run_all(commands, parallel=2)
    assert [o.returncode for o in outcomes] == [0, 0, 3, 4, 0]
    assert not any(o.timed_out for o in outcomes)
    # Each child writes "+i" when it starts and "-i" just before it exits, so
    # the journal can only understate how many ran at once.
    running = peak = 0
    for mark in (tmp_path / "journal").read_text().split():
        running += 1 if mark[0] == "+" else -1
        peak = max(peak, running)
    assert peak == 2


def test_run_all_with_one_at_a_time_never_overlaps(tmp_path):
    commands = [
        launch.Command(
            python(RENDEZVOUS) + [str(i), str(tmp_path), "-", "0"], tmp_path / f"{i}.log", 120
        )
        for i in range(3)
    ]
    assert [o.returncode for o in launch.run_all(commands)] == [0, 0, 0]
    assert (tmp_path / "journal").read_text().split() == ["+0", "-0", "+1", "-1", "+2", "-2"]


def test_run_all_stops_the_children_it_started_when_it_fails_midway(tmp_path, spawned):
    # The second command's log cannot be opened; the first, already running,
    # must not be left behind.
    sleeper = launch.Command(python("import time; time.sleep(600)"), tmp_path / "a.log")
    broken = launch.Command(python("pass"), tmp_path / "missing" / "b.log")
    with pytest.raises(FileNotFoundError):
        launch.run_all([sleeper, broken], parallel=2)
    (proc,) = spawned
    assert proc.returncode is not None
    assert_reaped(proc.pid)


def test_run_all_refuses_a_parallelism_below_one(tmp_path):
    with pytest.raises(ValueError, match="parallel must be >= 1"):
        launch.run_all([], parallel=0)
