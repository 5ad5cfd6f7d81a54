"""The proxy's sans-I/O core, driven by an explicit clock: loss, rate, delay, flows."""

from __future__ import annotations

import numpy as np
import pytest
from loss_statistics import (
    batch_means_standard_errors,
    loss_rate_standard_error,
    mean_burst,
)

from sgi.errors import ConfigError
from sgi.transport.channel import GilbertElliott
from sgi.transport.forwarding import (
    TO_CLIENT,
    TO_SERVER,
    FlowClosed,
    FlowOpened,
    ForwardingConfig,
    ForwardingCore,
    GilbertElliottProcess,
    LinkModel,
)

#: Sockets and subprocesses: never let one hang the suite.
pytestmark = pytest.mark.timeout(180)

CLIENT = ("10.0.0.2", 40000)
BURSTY = GilbertElliott.from_loss_and_burst(0.12, 2.5)
#: Losses in both states: bursts are not 1/r and the loss indicators are not the state.
GENERAL = GilbertElliott(p=0.05, r=0.3, k=0.98, h=0.25)


def core(to_server=None, to_client=None, **kwargs):
    return ForwardingCore(
        ForwardingConfig(
            to_server=to_server or LinkModel(), to_client=to_client or LinkModel(), **kwargs
        )
    )


def numbered(i, size=16):
    return i.to_bytes(4, "big") + bytes(size - 4)


def loss_pattern(channel, n, seed=1):
    """Which of ``n`` datagrams of one client the core drops, as ``(n,) bool``."""
    proxy = core(to_server=LinkModel(channel=channel), seed=seed)
    kept = np.zeros(n, dtype=bool)
    for i in range(n):
        proxy.datagram_from_client(numbered(i), CLIENT, now=0.0)
        for out in proxy.datagrams_to_send(0.0):
            kept[int.from_bytes(out.payload[:4], "big")] = True
    return ~kept, proxy


def run_clock(proxy, until, start=0.0):
    """What is due at ``start``, then step the clock from timer to timer: ``[(time, Outgoing)]``."""
    sent = [(start, out) for out in proxy.datagrams_to_send(start)]
    while (when := proxy.get_timer()) is not None and when <= until:
        sent += [(when, out) for out in proxy.datagrams_to_send(when)]
    return sent


def test_lossless_link_forwards_at_once_both_ways_byte_identical():
    proxy = core()
    payloads = [bytes([i]) * (i + 1) for i in range(50)]
    for p in payloads:
        proxy.datagram_from_client(p, CLIENT, now=1.0)
    out = proxy.datagrams_to_send(1.0)
    assert [o.payload for o in out] == payloads
    assert {o.direction for o in out} == {TO_SERVER} and {o.flow for o in out} == {0}
    assert proxy.next_event() == FlowOpened(0, CLIENT) and proxy.next_event() is None
    proxy.datagram_from_server(b"reply", 0, now=1.5)
    (reply,) = proxy.datagrams_to_send(1.5)
    assert (reply.direction, reply.address, reply.payload) == (TO_CLIENT, CLIENT, b"reply")
    report = proxy.report()
    assert report[TO_SERVER]["forwarded"] == 50 and report[TO_SERVER]["lost"] == 0
    assert report[TO_SERVER]["forwarded_bytes"] == sum(map(len, payloads))
    assert report[TO_CLIENT]["packets"] == 1


@pytest.mark.parametrize("channel", [BURSTY, GENERAL], ids=["gilbert", "general"])
def test_measured_loss_and_burst_match_the_model_within_sampling_error(channel):
    n = 100_000
    lost, proxy = loss_pattern(channel, n)
    stats = proxy.stats[TO_SERVER]
    assert stats.lost == lost.sum() and stats.packets == n
    assert stats.mean_burst == pytest.approx(mean_burst(lost))
    se_loss = loss_rate_standard_error(channel, n)
    se_loss_batches, se_burst = batch_means_standard_errors(lost)
    # The closed-form error and the batch-means one estimate the same thing.
    assert 0.6 < se_loss_batches / se_loss < 1.6
    assert abs(stats.loss_rate - channel.loss_rate) < 4 * se_loss
    assert abs(stats.mean_burst - channel.mean_burst_length) < 4 * se_burst
    # The i.i.d. error would be too small: the losses really are correlated.
    iid = np.sqrt(channel.loss_rate * (1 - channel.loss_rate) / n)
    assert se_loss > 1.2 * iid


def test_lag_one_autocorrelation_is_the_chains():
    """Cov(L_0, L_1) = (1 - p - r) Var_S(l_S) (see loss_statistics)."""
    n = 100_000
    lost, _ = loss_pattern(GENERAL, n, seed=3)
    x = lost.astype(float)
    cov1 = np.mean(x[1:] * x[:-1]) - x.mean() ** 2
    pi, ell = GENERAL.stationary, GENERAL.loss_probabilities
    expected = (1 - GENERAL.p - GENERAL.r) * (pi @ ell**2 - GENERAL.loss_rate**2)
    assert cov1 == pytest.approx(expected, abs=0.003)


def test_process_starts_from_the_stationary_law():
    """P(first packet lost) over many fresh processes is the stationary loss rate."""
    ch = GilbertElliott.from_loss_and_burst(0.3, 4.0)
    firsts = [GilbertElliottProcess(ch, np.random.default_rng(s)).lost() for s in range(4000)]
    assert abs(np.mean(firsts) - 0.3) < 4 * np.sqrt(0.3 * 0.7 / 4000)


def test_same_seed_same_pattern_other_seed_other_pattern():
    a, _ = loss_pattern(BURSTY, 2000, seed=5)
    b, _ = loss_pattern(BURSTY, 2000, seed=5)
    c, _ = loss_pattern(BURSTY, 2000, seed=6)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_each_flow_has_its_own_chain_whatever_the_others_send():
    alone, _ = loss_pattern(BURSTY, 3000, seed=9)
    proxy = core(to_server=LinkModel(channel=BURSTY), seed=9)
    kept = np.zeros(3000, dtype=bool)
    other = ("10.0.0.3", 40001)
    for i in range(3000):
        proxy.datagram_from_client(numbered(i), CLIENT, now=0.0)
        for _ in range(i % 3):  # the other client's traffic interleaves irregularly
            proxy.datagram_from_client(b"x", other, now=0.0)
        for out in proxy.datagrams_to_send(0.0):
            if out.flow == 0:
                kept[int.from_bytes(out.payload[:4], "big")] = True
    assert np.array_equal(~kept, alone)


def test_directions_are_independent():
    proxy = core(to_server=LinkModel(channel=BURSTY), to_client=LinkModel(channel=BURSTY))
    up, down = [], []
    for i in range(4000):
        proxy.datagram_from_client(numbered(i), CLIENT, now=0.0)
        proxy.datagram_from_server(numbered(i), 0, now=0.0)
        out = proxy.datagrams_to_send(0.0)
        up.append(not any(o.direction == TO_SERVER for o in out))
        down.append(not any(o.direction == TO_CLIENT for o in out))
    up, down = np.array(up), np.array(down)
    assert not np.array_equal(up, down)
    # Both lost together as often as independence predicts (0.12^2 of the packets).
    both = np.mean(up & down)
    assert abs(both - 0.12**2) < 4 * np.sqrt(0.12**2 / 4000) * 2


def test_token_bucket_releases_at_the_configured_rate():
    """10 kB/s with a 1500-byte bucket: datagram k >= 1 of 1000 bytes leaves at 0.1 k - 0.05 s."""
    proxy = core(to_client=LinkModel(rate=80_000, bucket=1500, delay=0.02))
    proxy.datagram_from_client(b"hello", CLIENT, now=0.0)
    proxy.datagrams_to_send(0.0)
    for i in range(20):
        proxy.datagram_from_server(numbered(i, 1000), 0, now=0.0)
    sent = run_clock(proxy, until=10.0)
    times = np.array([t for t, _ in sent])
    expected = 0.02 + np.concatenate(([0.0], 0.1 * np.arange(1, 20) - 0.05))
    assert np.allclose(times, expected, atol=1e-12)
    assert [int.from_bytes(o.payload[:4], "big") for _, o in sent] == list(range(20))


def test_token_bucket_refills_while_idle_up_to_its_depth():
    proxy = core(to_server=LinkModel(rate=8_000, bucket=3000))  # 1000 bytes/s
    for i in range(3):
        proxy.datagram_from_client(numbered(i, 1000), CLIENT, now=0.0)
    first = run_clock(proxy, until=100.0)
    assert [t for t, _ in first] == [0.0, 0.0, 0.0]  # the full bucket passes three at once
    # Ten seconds idle refill the bucket to 3000 bytes, not to 10000.
    for i in range(4):
        proxy.datagram_from_client(numbered(i, 1000), CLIENT, now=10.0)
    later = run_clock(proxy, until=100.0, start=10.0)
    assert [t for t, _ in later] == pytest.approx([10.0, 10.0, 10.0, 11.0])


def test_datagram_larger_than_the_bucket_still_passes():
    proxy = core(to_server=LinkModel(rate=8_000, bucket=100))
    proxy.datagram_from_client(bytes(1000), CLIENT, now=0.0)
    proxy.datagram_from_client(bytes(100), CLIENT, now=0.0)
    sent = run_clock(proxy, until=100.0)
    # The first goes on a full bucket and leaves it 900 bytes in debt: 1 s to 100 again.
    assert [t for t, _ in sent] == pytest.approx([0.0, 1.0])


def test_queue_overflow_is_counted_apart_from_channel_loss():
    proxy = core(to_server=LinkModel(rate=8_000, bucket=1000, limit=10))
    for i in range(50):
        proxy.datagram_from_client(numbered(i, 1000), CLIENT, now=0.0)
    sent = run_clock(proxy, until=100.0)
    stats = proxy.stats[TO_SERVER]
    # The first goes at once on the full bucket, 10 wait for it to refill, 39 overflow.
    assert (stats.packets, stats.overflow, stats.lost, stats.forwarded) == (50, 39, 0, 11)
    assert [int.from_bytes(o.payload[:4], "big") for _, o in sent] == list(range(11))
    assert stats.loss_rate == 0.0


def test_held_bytes_are_bounded_over_all_flows():
    proxy = core(to_server=LinkModel(delay=1.0), max_held_bytes=5000)
    for c in range(10):
        proxy.datagram_from_client(bytes(1000), ("10.0.0.9", c), now=0.0)
    assert proxy.held_bytes == 5000 and proxy.stats[TO_SERVER].overflow == 5
    assert len(run_clock(proxy, until=2.0)) == 5 and proxy.held_bytes == 0


def test_fixed_delay_keeps_order_and_holds_until_due():
    proxy = core(to_server=LinkModel(delay=0.03))
    for i in range(100):
        proxy.datagram_from_client(numbered(i), CLIENT, now=i * 0.001)
        assert proxy.datagrams_to_send(i * 0.001) == [] or i * 0.001 >= 0.03
    sent = run_clock(proxy, until=1.0)
    order = [int.from_bytes(o.payload[:4], "big") for _, o in sent]
    assert sorted(order) == order
    early = core(to_server=LinkModel(delay=0.03))
    early.datagram_from_client(b"a", CLIENT, now=0.0)
    assert early.datagrams_to_send(0.0299) == [] and early.get_timer() == pytest.approx(0.03)
    assert [o.payload for o in early.datagrams_to_send(0.03)] == [b"a"]


def test_jitter_stays_in_its_window_and_delivers_everything_once():
    proxy = core(to_server=LinkModel(delay=0.05, jitter=0.02))
    for i in range(500):
        proxy.datagram_from_client(numbered(i), CLIENT, now=0.0)
    sent = run_clock(proxy, until=1.0)
    times = np.array([t for t, _ in sent])
    assert times.min() >= 0.03 and times.max() <= 0.07
    assert times.std() == pytest.approx(0.04 / np.sqrt(12), rel=0.15)  # uniform on 0.04
    order = [int.from_bytes(o.payload[:4], "big") for _, o in sent]
    assert sorted(order) == list(range(500)) and order != list(range(500))


def test_flow_table_refuses_when_full_and_expires_idle_flows():
    proxy = core(max_flows=2, idle_timeout=5.0)
    a, b, c = ("h", 1), ("h", 2), ("h", 3)
    proxy.datagram_from_client(b"1", a, now=0.0)
    proxy.datagram_from_client(b"2", b, now=1.0)
    proxy.datagram_from_client(b"3", c, now=2.0)
    assert [o.address for o in proxy.datagrams_to_send(2.0)] == [a, b]
    assert proxy.stats[TO_SERVER].refused == 1 and proxy.flow_count == 2
    proxy.datagram_from_server(b"keeps a alive", 0, now=4.0)
    proxy.datagrams_to_send(4.0)
    assert proxy.get_timer() == pytest.approx(6.0)  # b, idle since 1.0
    proxy.handle_timer(6.0)
    events = [proxy.next_event() for _ in range(3)]
    assert events == [FlowOpened(0, a), FlowOpened(1, b), FlowClosed(1, b)]
    proxy.datagram_from_client(b"3", c, now=6.5)
    assert [o.flow for o in proxy.datagrams_to_send(6.5)] == [2]
    proxy.datagram_from_server(b"late", 1, now=7.0)  # b's socket is gone
    assert proxy.datagrams_to_send(7.0) == [] and proxy.stats[TO_CLIENT].refused == 1


def test_a_flow_with_datagrams_in_flight_is_not_expired():
    proxy = core(to_client=LinkModel(delay=10.0), idle_timeout=1.0)
    proxy.datagram_from_client(b"req", CLIENT, now=0.0)
    assert [o.payload for o in proxy.datagrams_to_send(0.0)] == [b"req"]
    proxy.datagram_from_server(b"reply", 0, now=0.5)
    proxy.handle_timer(5.0)
    assert proxy.flow_count == 1
    assert [(t, o.payload) for t, o in run_clock(proxy, until=10.5)] == [(10.5, b"reply")]
    proxy.handle_timer(20.0)
    assert proxy.flow_count == 0


def test_bad_configuration_is_refused():
    for bad in (
        dict(delay=-1.0),
        dict(jitter=float("nan")),
        dict(rate=0.0),
        dict(bucket=0),
        dict(limit=0),
    ):
        with pytest.raises(ConfigError):
            LinkModel(**bad)
    with pytest.raises(ConfigError):
        ForwardingConfig(max_flows=0)
    with pytest.raises(ConfigError):
        ForwardingConfig(idle_timeout=0.0)
