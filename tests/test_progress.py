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
