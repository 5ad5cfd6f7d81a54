"""What a server's block computes hold in memory (issue 15's soak).

The soak's server computes a block for every new (units, channel) key its
clients' reports make, in worker threads; what one compute allocates is
transient, but several at once, sampled at the wrong moment, made the
server's RSS swing by tens of MB, and freed in the middle of the worker
threads' heaps it stayed resident.
"""

from __future__ import annotations

import tracemalloc

import numpy as np

from sgi.transport.channel import GilbertElliott
from sgi.transport.uep import allocate_unequal_protection


def _peak_bytes(fn) -> tuple[int, object]:
    """Peak traced bytes above the start while ``fn()`` runs (numpy's buffers included)."""
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        out = fn()
        return tracemalloc.get_traced_memory()[1] - base, out
    finally:
        tracemalloc.stop()


def test_the_unequal_allocation_keeps_one_byte_per_table_cell_and_layer():
    # The dynamic programme's tables are N x (M + 1) per layer: of each layer it
    # needs only the backtracking argument, a w < N <= 255 (one byte); the
    # value table of the current layer and the running maxima are float64.
    # Before, every layer's value table (float64) and argument (int64) were
    # kept: 16 B per cell and layer, 40 layers x 64 x 1201 cells = 49 MB here.
    n, columns, layers = 64, 1200, 40
    rng = np.random.default_rng(3)
    sizes = rng.integers(200, 900, layers)
    gains = np.sort(rng.uniform(0.1, 1.0, layers))[::-1]
    channel = GilbertElliott.from_loss_and_burst(0.05, 2.0)
    peak, allocation = _peak_bytes(
        lambda: allocate_unequal_protection(sizes, gains, n, packet_size=columns, channel=channel)
    )
    cells = n * (columns + 1)
    # One byte per cell and layer, plus a handful of float64 tables at a time.
    assert peak <= layers * cells + 8 * 8 * cells
    assert peak < 16 * layers * cells / 5
    # The allocation is the optimum it was: constraint 1 and the budget hold.
    w = np.array(allocation.source_rows)
    sent = w[w > 0]
    assert sent.size and np.all(np.diff(sent) >= 0)
    assert allocation.used_bytes == n * np.sum(-(-sizes[: sent.size] // sent)) <= n * columns
