"""The one token bucket (bytes, seconds): the server's pacing and the link proxy's rate."""

from __future__ import annotations

import numpy as np
import pytest

from sgi.errors import SGIError
from sgi.transport.session.pacing import SLACK, TokenBucket


def test_token_bucket_rate():
    bucket = TokenBucket(1000.0, 100.0, 0.0)
    assert bucket.take(100, 0.0) and not bucket.take(1, 0.0)
    assert bucket.when(50) == pytest.approx(0.05)
    assert bucket.take(50, 0.05) and not bucket.take(10, 0.05)


def test_sending_at_when_follows_the_rate_exactly():
    """Back to back at ``when``: bytes sent by the k-th send = depth + rate * t_k."""
    rng = np.random.default_rng(5)
    rate, depth = 12_500.0, 3000.0
    bucket = TokenBucket(rate, depth, 0.0)
    sent, now = 0, 0.0
    for size in rng.integers(20, 1500, 400):
        now = bucket.when(int(size))
        assert bucket.take(int(size), now)
        sent += int(size)
        # Never more than the depth plus what the rate carried; once the bucket
        # ran dry (after the first few), exactly that.
        assert sent <= depth + rate * now + 1e-6
        if sent > depth:
            assert sent == pytest.approx(depth + rate * now, abs=1e-6)


def test_idle_refill_stops_at_the_depth():
    bucket = TokenBucket(1000.0, 300.0, 0.0)
    assert bucket.take(300, 0.0)
    bucket.refill(100.0)  # 100 s idle would be 100 kB: the bucket holds 300
    assert bucket.tokens == 300.0
    assert bucket.take(300, 100.0) and not bucket.take(1, 100.0)


def test_a_datagram_larger_than_the_bucket_passes_full_and_leaves_debt():
    bucket = TokenBucket(100.0, 50.0, 0.0)
    assert bucket.when(120) == 0.0 and bucket.ready(120)  # a full bucket is enough
    assert bucket.take(120, 0.0)
    assert bucket.tokens == pytest.approx(-70.0)
    # 70 bytes of debt plus 10 for the next: 0.8 s at 100 bytes per second.
    assert bucket.when(10) == pytest.approx(0.8)
    assert not bucket.take(10, 0.79) and bucket.take(10, 0.8)


def test_a_float_shortfall_within_the_slack_is_no_debt():
    bucket = TokenBucket(1000.0, 100.0, 0.0)
    bucket.tokens = 100.0 - SLACK / 2
    assert bucket.take(100, 0.0) and bucket.tokens == 0.0


@pytest.mark.parametrize(
    "rate, depth", [(0.0, 10.0), (-1.0, 10.0), (float("inf"), 10.0), (10.0, 0.0)]
)
def test_a_bucket_needs_a_positive_rate_and_depth(rate, depth):
    with pytest.raises(SGIError, match="positive rate and depth"):
        TokenBucket(rate, depth, 0.0)
