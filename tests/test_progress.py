"""Progress lines (issue 16): a long stage says how long is left at the rate so far."""

from __future__ import annotations

import io

import pytest

from sgi import progress
from sgi.progress import Progress, time_left


def test_time_left_is_the_rest_at_the_rate_so_far():
    assert time_left(10.0, 25, 100) == pytest.approx(30.0)
    assert time_left(3.0, 1, 4) == pytest.approx(9.0)
    assert time_left(5.0, 0, 100) is None  # nothing done: no rate yet
    assert time_left(5.0, 100, 100) is None  # done


def test_a_line_after_a_second_carries_the_estimate(monkeypatch):
    clock = iter([0.0, 0.5, 4.0, 8.0])
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    out = io.StringIO()
    bar = Progress("eigen-solve", stream=out, interval=0.0)  # start at 0.0
    bar(1, 10, "band 1")  # 0.5 s: too early for an estimate
    bar(4, 10, "band 4")  # 4 s for 4 of 10: 6 s left
    bar(10, 10, "band 10")  # finished: no estimate
    assert out.getvalue().splitlines() == [
        "eigen-solve:  10.0% band 1 (0.5 s)",
        "eigen-solve:  40.0% band 4 (4.0 s, about 6 s left)",
        "eigen-solve: 100.0% band 10 (8.0 s)",
    ]


def test_an_estimated_stage_advances_on_its_estimate_and_ends_when_it_reports(monkeypatch):
    # Issue 16: the dense eigen-solve is one LAPACK call; its bar advances on an
    # estimate of its length and finishes when the solve returns.
    now = [0.0]
    monkeypatch.setattr(progress.time, "perf_counter", lambda: now[0])
    out = io.StringIO()
    bar = Progress("eigen-solve", stream=out, interval=0.0)
    bar.expect(20.0, 1000, "dense solve")
    for t in (5.0, 10.0, 30.0):  # 30 s: past the estimate, held below 100 %
        now[0] = t
        bar.tick()
    now[0] = 31.0
    bar(1000, 1000, "1000/1000 eigenpairs (dense)")
    bar.tick()  # after the end: nothing more
    assert out.getvalue().splitlines() == [
        "eigen-solve:   0.0% dense solve, about 20 s estimated (0.0 s)",
        "eigen-solve:  25.0% dense solve (estimated) (5.0 s, about 15 s left)",
        "eigen-solve:  50.0% dense solve (estimated) (10.0 s, about 10 s left)",
        "eigen-solve:  99.0% dense solve (estimated) (30.0 s, about 0 s left)",
        "eigen-solve: 100.0% 1000/1000 eigenpairs (dense) (31.0 s)",
    ]
    assert progress.estimated_done(5.0, 20.0, 1000) == 250.0
    assert progress.estimated_done(99.0, 20.0, 1000) == 990.0


class FakeTerminal(io.StringIO):
    def isatty(self):
        return True


def test_on_a_terminal_the_line_is_a_bar_with_the_time_left(monkeypatch):
    now = [0.0]
    monkeypatch.setattr(progress.time, "perf_counter", lambda: now[0])
    out = FakeTerminal()
    bar = Progress("eigen-solve", stream=out, interval=0.0)
    bar.expect(40.0, 200, "dense solve")
    now[0] = 10.0
    bar.tick()
    now[0] = 12.0
    bar(200, 200, "done")
    lines = out.getvalue().split("\r\x1b[K")[1:]
    assert lines[0].startswith("eigen-solve:   0%|") and lines[0].endswith(
        "dense solve, about 40 s estimated"
    )
    # a quarter of 40 s gone: a quarter of the bar, 00:10 elapsed, 00:30 left
    assert lines[1].startswith("eigen-solve:  25%|") and "[00:10<00:30]" in lines[1]
    assert lines[2].startswith("eigen-solve: 100%|") and lines[2].endswith("done\n")
    filled = lines[1].split("|")[1]
    assert filled.count("█") == pytest.approx(len(filled) / 4, abs=1)


def test_a_forked_child_redraws_the_bar_while_the_parent_is_blocked(tmp_path):
    # SciPy's eigh holds the GIL: the bar is redrawn by a child process.
    import os
    import time

    from sgi.tools.ticker import TickingProgress

    with open(tmp_path / "tty", "w") as stream:
        bar = TickingProgress("x", every=0.02, stream=stream, bar=True, interval=0.1)
        bar.expect(100.0, 10, "wait")
        child = bar.child
        assert child is not None
        time.sleep(1.0)  # the parent does nothing: any redraw is the child's
        bar(10, 10, "over")
        assert bar.child is None
        with pytest.raises(ChildProcessError):
            os.waitpid(child, 0)  # killed and reaped already
    with open(tmp_path / "tty", newline="") as written:
        frames = written.read().split("\r\x1b[K")[1:]
    assert frames[0].startswith("x:   0%|") and frames[-1].startswith("x: 100%|")
    redrawn = [f for f in frames if "(estimated)" in f]
    assert len(redrawn) >= 3 and all("[00:0" in f for f in redrawn)


def test_off_a_terminal_an_estimated_stage_starts_no_child(tmp_path):
    from sgi.tools.ticker import ticking

    with open(tmp_path / "log", "w") as stream, ticking("x", stream=stream) as bar:
        bar.expect(5.0, 10, "wait")
        assert bar.child is None


def test_the_dense_solve_estimate_is_the_timed_small_solve_scaled_by_n_cubed(monkeypatch):
    from sgi.codec import spectrum

    ticks = iter([10.0, 12.0])  # the calibration solve takes 2 s
    monkeypatch.setattr(spectrum.time, "perf_counter", lambda: next(ticks))
    assert spectrum.dense_solve_seconds(1000, calibration_n=500) == pytest.approx(16.0)
    ticks = iter([0.0, 0.5])
    assert spectrum.dense_solve_seconds(300, calibration_n=500) == pytest.approx(0.5)  # n <= k
