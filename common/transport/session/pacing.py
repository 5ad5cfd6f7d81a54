"""The one token bucket: ``rate`` in bytes per second, ``depth`` in bytes, time in seconds.

The server paces each session with it, and the lossy-link proxy
(:mod:`sgi.transport.forwarding`) limits each link's rate with it.  Tokens
(bytes) accrue at ``rate`` up to ``depth``; a datagram of ``size`` bytes may
leave when the bucket holds ``min(size, depth)`` of them, and spends ``size``:
a datagram larger than the whole bucket still passes on a full bucket and
leaves it in debt (Linux netem's tbf does the same), so no size is stuck.
"""

from __future__ import annotations

import math

from sgi.errors import SGIError

#: Bytes of tolerance in every check of the bucket against a size: a float
#: refill may land a fraction of a byte short of the size :meth:`TokenBucket.when`
#: promised, which would leave the caller waking up again and again for nothing.
SLACK = 1e-6


class TokenBucket:
    """Tokens in bytes, refilled at ``rate`` bytes per second up to ``depth`` bytes.

    Full at ``now``, the time of its creation.  The callers pass the current
    time (seconds) to every method that refills; nothing reads a clock.
    """

    __slots__ = ("rate", "depth", "tokens", "stamp")

    def __init__(self, rate: float, depth: float, now: float):
        if not (math.isfinite(rate) and rate > 0 and depth > 0):
            raise SGIError(f"pacing needs a positive rate and depth, got {rate}, {depth}")
        self.rate, self.depth = float(rate), float(depth)
        self.tokens, self.stamp = float(depth), float(now)

    def refill(self, now: float) -> None:
        """Add what accrued since the last refill (nothing if ``now`` is not later)."""
        if now > self.stamp:
            self.tokens = min(self.depth, self.tokens + (now - self.stamp) * self.rate)
            self.stamp = now

    def ready(self, size: int) -> bool:
        """Whether a datagram of ``size`` bytes may leave on the tokens held now."""
        return self.tokens + SLACK >= min(size, self.depth)

    def spend(self, size: int) -> None:
        """Take ``size`` bytes out (into debt if ``size`` exceeds what is held)."""
        self.tokens -= size
        if -SLACK < self.tokens < 0.0:
            self.tokens = 0.0  # a float shortfall within the slack is not a debt

    def take(self, size: int, now: float) -> bool:
        """Refill, then spend ``size`` bytes if :meth:`ready`; True if it did."""
        self.refill(now)
        if self.ready(size):
            self.spend(size)
            return True
        return False

    def when(self, size: int) -> float:
        """When (seconds) a datagram of ``size`` bytes may leave, at or after the last refill."""
        return self.stamp + max(0.0, min(size, self.depth) - self.tokens) / self.rate
