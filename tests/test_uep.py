"""UEP allocation: constraints, optimality against brute force, UEP >= EEP."""

from itertools import product

import numpy as np
import pytest

from sgi.errors import AllocationError
from sgi.transport import fec
from sgi.transport.channel import GilbertElliott
from sgi.transport.uep import (
    DEFAULT_MAX_BASE_LOSS,
    allocate_equal_protection,
    allocate_unequal_protection,
    decodable_probabilities,
    expected_gain,
)


def gain_by_received_count(w, gains, pmf):
    """E by conditioning on the number m of lost packets (independent of the module's CDF form)."""
    n = pmf.size - 1
    total = 0.0
    for m, prob in enumerate(pmf):
        received = n - m
        for i in range(len(w)):
            if all(0 < wj <= received for wj in w[: i + 1]):
                total += prob * gains[i]
    return total


def brute_force(sizes, gains, n, budget_columns, pmf, base_rows=None):
    """Best E over every w in {0..N}^l with sent layers a prefix, w non-decreasing, in budget.

    ``base_rows``: if given, only these ``w_1`` (the base layer's source rows).
    """
    best, best_w = 0.0, (0,) * len(sizes)
    for w in product(range(n + 1), repeat=len(sizes)):
        if base_rows is not None and w[0] not in base_rows:
            continue
        sent = [x for x in w if x]
        if any(w[i] == 0 and w[i + 1] > 0 for i in range(len(w) - 1)):
            continue  # a layer above an unsent one
        if any(a > b for a, b in zip(sent, sent[1:], strict=False)):
            continue  # violates r_1 >= r_2 >= ...
        if sum(-(-s // x) for s, x in zip(sizes, w, strict=True) if x) > budget_columns:
            continue
        value = gain_by_received_count(w, gains, pmf)
        if value > best + 1e-12:
            best, best_w = value, w
    return best, best_w


def base_loss(w, pmf):
    """P(the base layer is lost) for ``w_1 = w``: more than ``N - w`` of ``N`` packets lost."""
    n = pmf.size - 1
    return float(sum(pmf[m] for m in range(n + 1) if n - m < w))


def random_case(rng):
    n = int(rng.integers(3, 10))
    layers = int(rng.integers(1, 4))
    sizes = rng.integers(1, 40, layers).tolist()
    gains = np.sort(rng.uniform(0, 1, layers))[::-1].tolist()  # base layer matters most
    budget = int(rng.integers(1, 45))
    loss = float(rng.uniform(0.01, 0.3))
    ch = GilbertElliott.from_loss_and_burst(loss, float(rng.uniform(1, 4)))
    return sizes, gains, n, budget, ch


def check_constraints(alloc, sizes, n, budget):
    w = [x for x in alloc.source_rows if x]
    assert all(a <= b for a, b in zip(w, w[1:], strict=False))  # r_1 >= r_2 >= ...
    r = [x for x in alloc.parity_rows[: len(w)]]
    assert all(a >= b for a, b in zip(r, r[1:], strict=False))
    assert all(alloc.source_rows[len(w) :][i] == 0 for i in range(len(sizes) - len(w)))
    assert alloc.used_bytes <= n * budget
    assert alloc.used_bytes == n * sum(alloc.columns)
    assert list(alloc.columns) == fec.columns_needed(sizes, alloc.source_rows).tolist()
    # The allocation must be realizable as an actual PET block.
    plan = fec.plan_block(sizes, alloc.source_rows, n, budget)
    assert plan.columns == alloc.columns


@pytest.mark.parametrize("seed", range(40))
def test_dynamic_programme_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    sizes, gains, n, budget, ch = random_case(rng)
    alloc = allocate_unequal_protection(
        sizes, gains, n, packet_size=budget, channel=ch, max_base_loss=None
    )
    check_constraints(alloc, sizes, n, budget)
    pmf = ch.loss_pmf(n)
    best, _ = brute_force(sizes, gains, n, budget, pmf)
    assert alloc.expected_gain == pytest.approx(best, rel=1e-12, abs=1e-15)
    assert gain_by_received_count(alloc.source_rows, gains, pmf) == pytest.approx(
        alloc.expected_gain, rel=1e-12, abs=1e-15
    )


@pytest.mark.parametrize("seed", range(40))
def test_unequal_at_least_equal_protection(seed):
    rng = np.random.default_rng(100 + seed)
    sizes, gains, n, budget, ch = random_case(rng)
    try:
        eep = allocate_equal_protection(sizes, gains, n, packet_size=budget, channel=ch)
    except AllocationError:
        return
    uep = allocate_unequal_protection(
        sizes, gains, n, packet_size=budget, channel=ch, max_base_loss=None
    )
    check_constraints(eep, sizes, n, budget)
    assert len(set(eep.source_rows)) == 1
    assert uep.expected_gain >= eep.expected_gain - 1e-12
    # EEP is the best common w: one stronger would not fit.
    w = eep.source_rows[0]
    if w > 1:
        assert fec.columns_needed(sizes, [w - 1] * len(sizes)).sum() > budget


def test_base_layer_gets_more_protection_when_it_matters_most():
    # Three layers of 100 bytes in 64 packets of 8 bytes (512 bytes for 300 of source)
    # at 20% bursty loss: EEP can only afford w = 50 for all, which fails often.
    ch = GilbertElliott.from_loss_and_burst(0.2, 2.0)
    sizes, gains, n, m = [100, 100, 100], [10.0, 1.0, 0.1], 64, 8
    uep = allocate_unequal_protection(sizes, gains, n, packet_size=m, channel=ch)
    eep = allocate_equal_protection(sizes, gains, n, packet_size=m, channel=ch)
    assert eep.source_rows == (50, 50, 50)
    assert uep.source_rows[0] < uep.source_rows[2]  # strictly unequal
    assert uep.expected_gain > eep.expected_gain + 1.0
    assert uep.used_bytes <= n * m


def test_single_layer_takes_the_strongest_code_that_fits():
    ch = GilbertElliott.from_loss_and_burst(0.05, 2.0)
    for size, budget in [(100, 10), (101, 10), (7, 100), (640, 10)]:
        alloc = allocate_unequal_protection([size], [1.0], 64, packet_size=budget, channel=ch)
        assert alloc.source_rows == (-(-size // budget),)
        assert alloc.decodable[0] == pytest.approx(
            np.cumsum(ch.loss_pmf(64))[64 - -(-size // budget)]
        )


def test_budget_in_bytes_is_floor_divided_into_columns():
    ch = GilbertElliott.from_loss_and_burst(0.05, 2.0)
    a = allocate_unequal_protection([50, 80], [2.0, 1.0], 20, budget_bytes=20 * 13 + 19, channel=ch)
    b = allocate_unequal_protection([50, 80], [2.0, 1.0], 20, packet_size=13, channel=ch)
    assert a == b


def test_lossless_channel_sends_everything_at_full_value():
    pmf = np.zeros(17)
    pmf[0] = 1.0
    alloc = allocate_unequal_protection([30, 40], [3.0, 2.0], 16, packet_size=5, loss_pmf=pmf)
    assert alloc.expected_gain == pytest.approx(5.0)
    assert alloc.decodable == (1.0, 1.0)


def test_tight_budget_drops_the_top_layers_and_eep_refuses():
    ch = GilbertElliott.from_loss_and_burst(0.05, 2.0)
    # 8 packets x 4 bytes: the 20-byte base layer fits (w >= 5), the others cannot.
    alloc = allocate_unequal_protection([20, 30, 30], [1.0, 1.0, 1.0], 8, packet_size=4, channel=ch)
    assert alloc.source_rows[1:] == (0, 0) and alloc.source_rows[0] >= 5
    assert alloc.decodable[1:] == (0.0, 0.0)
    with pytest.raises(AllocationError, match="even without parity"):
        allocate_equal_protection([20, 30, 30], [1.0, 1.0, 1.0], 8, packet_size=4, channel=ch)
    nothing = allocate_unequal_protection([100], [1.0], 8, packet_size=4, channel=ch)
    assert nothing.source_rows == (0,) and nothing.expected_gain == 0.0


def test_decodable_probabilities_use_the_worst_layer_below():
    pmf = np.array([0.5, 0.3, 0.15, 0.05])  # N = 3
    # Non-monotone w: layer 2 needs 2 packets but layer 1 already needs 3.
    assert decodable_probabilities([3, 2, 0], pmf).tolist() == pytest.approx([0.5, 0.5, 0.0])
    assert decodable_probabilities([1, 2, 3], pmf).tolist() == pytest.approx([0.95, 0.8, 0.5])
    assert expected_gain([1, 2, 3], [1, 1, 1], pmf) == pytest.approx(2.25)


def test_inputs_are_validated():
    ch = GilbertElliott.from_loss_and_burst(0.05, 2.0)
    with pytest.raises(AllocationError, match="exactly one of packet_size"):
        allocate_unequal_protection([1], [1.0], 8, channel=ch)
    with pytest.raises(AllocationError, match="exactly one of channel"):
        allocate_unequal_protection([1], [1.0], 8, packet_size=4)
    with pytest.raises(AllocationError, match="gains"):
        allocate_unequal_protection([1, 2], [1.0], 8, packet_size=4, channel=ch)
    with pytest.raises(AllocationError, match=">= 0"):
        allocate_unequal_protection([1], [-1.0], 8, packet_size=4, channel=ch)
    with pytest.raises(AllocationError, match="law over 0..8"):
        allocate_unequal_protection([1], [1.0], 8, packet_size=4, loss_pmf=np.ones(9))


def test_allocation_predicts_decoding_under_sampled_gilbert_elliott_loss():
    # End to end: allocate, lay out a real block, lose packets by the channel, decode.
    ch = GilbertElliott.from_loss_and_burst(0.2, 3.0)
    sizes, gains, n, m = [120, 200, 300], [5.0, 2.0, 1.0], 32, 30
    alloc = allocate_unequal_protection(sizes, gains, n, packet_size=m, channel=ch)
    plan = fec.plan_block(sizes, alloc.source_rows, n, m)
    rng = np.random.default_rng(42)
    layers = [rng.integers(0, 256, s, dtype=np.uint8).tobytes() for s in sizes]
    block = fec.pack_block(plan, layers)

    lost = ch.sample_losses(rng, n, 50_000)
    received_count = n - lost.sum(axis=1)
    w = np.array(alloc.source_rows)
    empirical = (received_count[:, None] >= np.maximum.accumulate(w)[None, :]).mean(axis=0)
    predicted = np.array(alloc.decodable)
    sigma = np.sqrt(predicted * (1 - predicted) / lost.shape[0])
    assert np.all(np.abs(empirical - predicted) <= 5 * sigma + 1e-9)

    # Layer 3 (decodable w.p. ~0.64) fails in many of these, layer 1 in a few.
    flags = []
    for pattern in lost[:200]:
        received = ~pattern
        garbled = np.where(received[:, None], block, 0xFF).astype(np.uint8)
        out, ok = fec.unpack_block(plan, garbled, received)
        assert ok.tolist() == [received.sum() >= wi for wi in alloc.source_rows]
        assert all(o == layer for o, layer, good in zip(out, layers, ok, strict=True) if good)
        flags.append(ok)
    assert 0 < np.mean(flags, axis=0)[2] < 1


@pytest.mark.parametrize("seed", range(40))
def test_base_layer_loss_cap_matches_brute_force(seed):
    # The capped optimum: the best E over the w whose base layer is lost with
    # probability <= the cap, when such a w_1 fits; else the plain optimum.
    rng = np.random.default_rng(300 + seed)
    sizes, gains, n, budget, ch = random_case(rng)
    cap = float(rng.choice([0.005, 0.05, 0.2]))
    pmf = ch.loss_pmf(n)
    alloc = allocate_unequal_protection(
        sizes, gains, n, packet_size=budget, channel=ch, max_base_loss=cap
    )
    check_constraints(alloc, sizes, n, budget)
    feasible = [
        w for w in range(1, n + 1) if -(-sizes[0] // w) <= budget and base_loss(w, pmf) <= cap
    ]
    best, _ = brute_force(sizes, gains, n, budget, pmf, base_rows=feasible or None)
    assert alloc.expected_gain == pytest.approx(best, rel=1e-12, abs=1e-15)
    if feasible and alloc.source_rows[0]:
        assert 1.0 - alloc.decodable[0] <= cap + 1e-12


@pytest.mark.parametrize("seed", range(40))
def test_capped_unequal_at_least_equal_protection_that_keeps_the_base(seed):
    # An EEP allocation that meets the cap is one the capped UEP may choose.
    rng = np.random.default_rng(500 + seed)
    sizes, gains, n, budget, ch = random_case(rng)
    try:
        eep = allocate_equal_protection(sizes, gains, n, packet_size=budget, channel=ch)
    except AllocationError:
        return
    uep = allocate_unequal_protection(sizes, gains, n, packet_size=budget, channel=ch)
    if 1.0 - eep.decodable[0] <= DEFAULT_MAX_BASE_LOSS:
        assert uep.expected_gain >= eep.expected_gain - 1e-12


def test_base_layer_cap_at_twenty_percent_bursty_loss():
    # Three 1 kB layers in 64 packets of 64 bytes at 20 % loss, mean burst 2: the
    # plain optimum risks the base layer for the others; the cap keeps it.
    ch = GilbertElliott.from_loss_and_burst(0.2, 2.0)
    sizes, gains, n, m = [1000, 1000, 1000], [10.0, 6.0, 4.0], 64, 64
    plain = allocate_unequal_protection(
        sizes, gains, n, packet_size=m, channel=ch, max_base_loss=None
    )
    capped = allocate_unequal_protection(sizes, gains, n, packet_size=m, channel=ch)
    pmf = ch.loss_pmf(n)
    assert base_loss(capped.source_rows[0], pmf) <= DEFAULT_MAX_BASE_LOSS
    assert base_loss(plain.source_rows[0], pmf) > DEFAULT_MAX_BASE_LOSS
    assert capped.expected_gain <= plain.expected_gain
