"""Unequal error protection: the channel allocation of section 6.1.

Layer ``i`` (``i = 1..l``, base layer first) of ``S_i`` bytes is laid out in one
block of ``N`` packets (see :mod:`common.fec`) with ``w_i`` source rows, so it is
decodable iff at least ``w_i`` of the ``N`` packets arrive, and it occupies
``ceil(S_i / w_i)`` columns: ``N`` bytes each, source and parity together.  The
paper's channel rate is ``r_i = N - w_i`` parity packets.

The allocation maximizes the expected distortion reduction

    E = sum_i R_i * P(layers 1..i are all decodable)

subject to constraint 1, ``r_1 >= r_2 >= ... >= r_l`` (``w_1 <= ... <= w_l``,
lower layers at least as protected) and constraint 2, source plus parity bytes
``N * sum_i ceil(S_i / w_i) <= Q``.  Under constraint 1 the event "layer ``i``
and every layer below it decodable" is just "at most ``N - w_i`` packets lost",
whose probability is the cumulative Gilbert-Elliott law ``sum_{m <= N - w_i}
p(m, N)`` (the paper's ``P(i)``).  (The paper writes "min D"; it means the
expected distortion, so this maximizes the expected *reduction*.)

As an extension, when the budget cannot carry every layer, a suffix of layers may
be left out (``w_i = 0``): a layer above a missing one is useless, so only a
suffix is ever worth dropping.

The optimum is found exactly by dynamic programming over layers with state
``(w_i, columns used)``: ``V_i[w, c]`` is the best ``E`` of layers ``1..i`` with
``w_i = w`` in at most ``c`` columns, and ``V_i[w, c] = R_i F(N - w) +
max_{w' <= w} V_{i-1}[w', c - ceil(S_i / w)]``; the inner maximum is a running
maximum over ``w'``.  ``O(l N C)`` work for ``C = Q // N`` columns.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sgi.errors import AllocationError
from sgi.transport.channel import GilbertElliott
from sgi.transport.fec import MAX_PACKETS, columns_needed

#: The base layer's loss probability the unequal allocation keeps to when the
#: budget allows (issue 13: losing layer 1 shows nothing at all, which no
#: expected-gain trade-off should accept more often than this).
DEFAULT_MAX_BASE_LOSS = 0.005
#: With ``deferred`` credits, a prefix of fewer layers replaces a longer one only if it
#: is better by more than this share of the gains (rounding is not a reason to defer).
DEFERRED_TIE = 1e-9


@dataclass(frozen=True)
class Allocation:
    """A protection allocation for one block.

    Attributes
    ----------
    source_rows : tuple of int
        ``w_i`` per layer: packets needed to decode it; 0 if it is not sent.
    parity_rows : tuple of int
        ``r_i = N - w_i`` per layer (0 if not sent).
    columns : tuple of int
        Block columns (bytes per packet) per layer, ``ceil(S_i / w_i)``.
    decodable : tuple of float
        P(layers ``1..i`` all decodable) per layer.
    expected_gain : float
        ``sum_i R_i * decodable[i]``.
    used_bytes : int
        Source plus parity bytes, ``N * sum(columns)``.
    """

    source_rows: tuple[int, ...]
    parity_rows: tuple[int, ...]
    columns: tuple[int, ...]
    decodable: tuple[float, ...]
    expected_gain: float
    used_bytes: int


def _check_inputs(
    layer_sizes: Sequence[int],
    gains: Sequence[float],
    n_packets: int,
    packet_size: int | None,
    budget_bytes: int | None,
    channel: GilbertElliott | None,
    loss_pmf: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    sizes = np.asarray(layer_sizes, dtype=np.int64)
    r = np.asarray(gains, dtype=np.float64)
    if sizes.ndim != 1 or sizes.size == 0 or r.shape != sizes.shape:
        raise AllocationError(f"{sizes.shape} layer sizes but {r.shape} gains")
    if np.any(sizes < 1):
        raise AllocationError(f"layer sizes must be positive, got {sizes.tolist()}")
    if not np.all(np.isfinite(r)) or np.any(r < 0):
        raise AllocationError(f"distortion reductions must be finite and >= 0, got {r.tolist()}")
    if not 1 <= n_packets <= MAX_PACKETS:
        raise AllocationError(f"a block has 1..{MAX_PACKETS} packets, not {n_packets}")
    if (packet_size is None) == (budget_bytes is None):
        raise AllocationError("give exactly one of packet_size and budget_bytes")
    budget_columns = packet_size if packet_size is not None else budget_bytes // n_packets
    if budget_columns < 0:
        raise AllocationError(f"negative budget: {budget_columns} columns")
    if (channel is None) == (loss_pmf is None):
        raise AllocationError("give exactly one of channel and loss_pmf")
    pmf = channel.loss_pmf(n_packets) if channel is not None else np.asarray(loss_pmf, float)
    if pmf.shape != (n_packets + 1,) or np.any(pmf < 0) or not np.isclose(pmf.sum(), 1.0):
        raise AllocationError(f"loss pmf must be a law over 0..{n_packets} lost packets")
    return sizes, r, int(budget_columns), pmf


def decodable_probabilities(source_rows: Sequence[int], loss_pmf: np.ndarray) -> np.ndarray:
    """P(layers ``1..i`` all decodable) for any ``w`` (monotone or not).

    Parameters
    ----------
    source_rows : (l,) int
        ``w_i`` in ``0..N``; 0 means not sent.
    loss_pmf : (N + 1,) float64
        P(m of the N packets are lost).

    Returns
    -------
    (l,) float64
        ``F(N - max_{j <= i} w_j)`` with ``F`` the loss CDF, or 0 once a layer
        at or below ``i`` is not sent.
    """
    w = np.asarray(source_rows, dtype=np.int64)
    n = loss_pmf.shape[0] - 1
    cdf = np.cumsum(loss_pmf)
    needed = np.maximum.accumulate(w)
    prob = cdf[np.clip(n - needed, 0, n)]
    sent = np.minimum.accumulate(w > 0)
    return np.where(sent, prob, 0.0)


def _allocation(
    w: np.ndarray, sizes: np.ndarray, gains: np.ndarray, n_packets: int, pmf: np.ndarray
) -> Allocation:
    cols = columns_needed(sizes, w)
    decodable = decodable_probabilities(w, pmf)
    return Allocation(
        source_rows=tuple(int(x) for x in w),
        parity_rows=tuple(int(n_packets - x) if x else 0 for x in w),
        columns=tuple(int(c) for c in cols),
        decodable=tuple(float(x) for x in decodable),
        expected_gain=float(gains @ decodable),
        used_bytes=int(n_packets * cols.sum()),
    )


def expected_gain(
    source_rows: Sequence[int], gains: Sequence[float], loss_pmf: np.ndarray
) -> float:
    """``sum_i R_i P(layers 1..i decodable)`` for the given ``w``.

    See :func:`decodable_probabilities` for the arguments.
    """
    return float(np.asarray(gains, float) @ decodable_probabilities(source_rows, loss_pmf))


def allocate_unequal_protection(
    layer_sizes: Sequence[int],
    gains: Sequence[float],
    n_packets: int,
    *,
    packet_size: int | None = None,
    budget_bytes: int | None = None,
    channel: GilbertElliott | None = None,
    loss_pmf: np.ndarray | None = None,
    max_base_loss: float | None = DEFAULT_MAX_BASE_LOSS,
    deferred: Sequence[float] | None = None,
) -> Allocation:
    """The exact UEP optimum of section 6.1 for one block.

    Parameters
    ----------
    layer_sizes : (l,) int
        Source bytes per layer, base layer first; each >= 1.
    gains : (l,) float
        Distortion reduction ``R_i >= 0`` that layer ``i`` brings when it and all
        layers below it are decoded.
    n_packets : int
        ``N``, packets per block (<= 255).
    packet_size, budget_bytes : int
        Exactly one: the payload bytes ``M`` per packet, or the total budget ``Q``
        in bytes of source plus parity (then ``M = Q // N``).
    channel : GilbertElliott, optional
        Loss model; the block starts in its stationary law.
    loss_pmf : (N + 1,) float64, optional
        Or the law of lost packets per block directly.
    max_base_loss : float or None
        Keep the base layer: only base-layer ``w_1`` whose loss probability
        ``1 - F(N - w_1)`` is at most this are allowed, when one of them fits
        the budget (else the constraint is dropped and the allocation's
        ``decodable[0]`` says what the base layer gets).  ``None``: the plain
        optimum.
    deferred : (l,) float, optional
        ``D_i >= 0``: what the layers above ``i`` bring if they are left to a
        later block (their gains there, times the chance it delivers them).
        An allocation whose top sent layer is ``i`` is then worth
        ``expected_gain + D_i * F(N - w_i)`` (they count only above decoded
        layers), and ties go to the most layers.  None: layers left out are
        lost (``D = 0``), ties to the fewest.

    Returns
    -------
    Allocation
        Maximizes ``expected_gain`` under ``w_1 <= ... <= w_l`` (for the sent
        layers, a prefix) and ``N * sum ceil(S_i / w_i) <= N * M``.  Ties go to
        the fewest layers, then to the strongest protection of the top layer.
        If not even the base layer fits, nothing is sent (all ``w_i = 0``).
    """
    if max_base_loss is not None and not 0 <= max_base_loss < 1:
        raise AllocationError(f"max_base_loss must be in [0, 1), not {max_base_loss}")
    sizes, r, budget, pmf = _check_inputs(
        layer_sizes, gains, n_packets, packet_size, budget_bytes, channel, loss_pmf
    )
    n, layers = n_packets, sizes.size
    credit = np.zeros(layers) if deferred is None else np.asarray(deferred, dtype=np.float64)
    if credit.shape != (layers,) or not np.all(np.isfinite(credit)) or np.any(credit < 0):
        raise AllocationError(f"need {layers} finite deferred gains >= 0, got {credit.tolist()}")
    # With credits a shorter prefix must win by more than rounding: ties to the most layers.
    tie = 0.0 if deferred is None else -DEFERRED_TIE * float(r.sum() + credit.max())
    cdf = np.cumsum(pmf)
    w_all = np.arange(1, n + 1)
    base_allowed = np.ones(n, dtype=bool)
    if max_base_loss is not None:
        # 1 - cdf with a little slack for the sum's rounding.
        safe = (1.0 - cdf[n - w_all] <= max_base_loss + 1e-12) & (-(-sizes[0] // w_all) <= budget)
        if safe.any():
            base_allowed = safe
    # Row w - 1 of each table is for w_i = w.
    prefix_best = np.zeros((n, budget + 1))  # max_{w' <= w} V_{i-1}[w', c]
    prefix_arg: list[np.ndarray] = []  # uint8: w - 1 < N <= 255 (a table per layer, kept)
    best_value, best_layers, best_w = 0.0, 0, 0
    for i in range(layers):
        cost = -(-sizes[i] // w_all)
        gain = r[i] * cdf[n - w_all]
        v = np.full((n, budget + 1), -np.inf)
        for w in range(1, n + 1):
            c0 = int(cost[w - 1])
            if c0 <= budget and (i or base_allowed[w - 1]):
                v[w - 1, c0:] = gain[w - 1] + prefix_best[w - 1, : budget + 1 - c0]
        stop_here = v[:, budget] + credit[i] * cdf[n - w_all]
        top = int(np.argmax(stop_here))
        if stop_here[top] > best_value + (tie if best_layers else 0.0):
            best_value, best_layers, best_w = float(stop_here[top]), i + 1, top + 1
        # Running maximum over w' <= w, with the argument for backtracking.
        arg = np.zeros((n, budget + 1), dtype=np.uint8)
        running = v[0].copy()
        running_arg = np.zeros(budget + 1, dtype=np.uint8)
        prefix_best = np.empty_like(v)
        prefix_best[0] = running
        for w in range(1, n):
            better = v[w] > running
            running = np.where(better, v[w], running)
            running_arg = np.where(better, w, running_arg)
            prefix_best[w] = running
            arg[w] = running_arg
        prefix_arg.append(arg)

    w_opt = np.zeros(layers, dtype=np.int64)
    c = budget
    w = best_w
    for i in range(best_layers - 1, -1, -1):
        w_opt[i] = w
        c -= int(-(-sizes[i] // w))
        if i:
            w = int(prefix_arg[i - 1][w - 1, c]) + 1
    allocation = _allocation(w_opt, sizes, r, n, pmf)
    credited = allocation.expected_gain
    if best_layers:
        credited += credit[best_layers - 1] * allocation.decodable[best_layers - 1]
    if best_layers and not np.isclose(credited, best_value, rtol=1e-12, atol=0):
        raise AssertionError("UEP backtracking lost the optimum")  # an internal bug, never input
    return allocation


def allocate_equal_protection(
    layer_sizes: Sequence[int],
    gains: Sequence[float],
    n_packets: int,
    *,
    packet_size: int | None = None,
    budget_bytes: int | None = None,
    channel: GilbertElliott | None = None,
    loss_pmf: np.ndarray | None = None,
) -> Allocation:
    """Equal error protection, the baseline: one ``w`` for every layer, all sent.

    With a common ``w`` the expected gain is ``F(N - w) * sum R_i``, which does
    not increase with ``w``, so the best EEP is the smallest ``w`` whose columns
    ``sum_i ceil(S_i / w)`` fit in the budget.  Parameters as for
    :func:`allocate_unequal_protection`.

    Raises
    ------
    AllocationError
        If the layers do not fit even without parity (``w = N``).
    """
    sizes, r, budget, pmf = _check_inputs(
        layer_sizes, gains, n_packets, packet_size, budget_bytes, channel, loss_pmf
    )
    w_all = np.arange(1, n_packets + 1)
    total = (-(-sizes[None, :] // w_all[:, None])).sum(axis=1)
    fits = np.flatnonzero(total <= budget)
    if fits.size == 0:
        raise AllocationError(
            f"{int(sizes.sum())} source bytes need {int(total[-1])} columns even without "
            f"parity; the budget has {budget}"
        )
    w = np.full(sizes.size, w_all[fits[0]], dtype=np.int64)
    return _allocation(w, sizes, r, n_packets, pmf)
