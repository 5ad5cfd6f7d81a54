"""The fan-out relay (issue 18): one server session, copies to receivers through their own channels.

The protocol tests drive a real :class:`ServerEndpoint`, the relay's core and
unmodified :class:`ClientSession` s on an explicit clock; the end-to-end test
over real UDP is in ``tests/test_sweep.py`` (``sgi sweep --receivers``).
"""

from __future__ import annotations

import heapq
import itertools

import numpy as np
import pytest
from stream_helpers import synthetic_container

from sgi.codec import model as codec
from sgi.errors import ConfigError
from sgi.files import cache_dir
from sgi.transport import wire
from sgi.transport.channel import GilbertElliott
from sgi.transport.fanout import FanoutConfig, FanoutCore, merge_reports
from sgi.transport.forwarding import TO_SERVER
from sgi.transport.session.client import ClientSession, ClientState
from sgi.transport.session.events import SessionClosed, SessionStarted
from sgi.transport.session.server import ServerConfig, ServerEndpoint
from sgi.transport.streaming import StreamableModel, block_plan, decode_units, surviving_units

pytestmark = pytest.mark.timeout(120)

# Small datagrams and blocks, so the model spans several blocks.
CONFIG = dict(rate=100_000, n_packets=16, max_datagram=600, adaptive=False, prior=(0.1, 2.0))
RELAY = ("10.0.0.100", 7000)  # the relay's upstream socket, as the server sees it


@pytest.fixture(scope="module")
def coded_model():
    # The eigenpairs from the user's cache (keyed by content): a second run starts at once.
    container = synthetic_container(cache_dir("harmonics"))
    return container, StreamableModel.from_container("spot", container)


class Relayed:
    """Server, relay and clients on an explicit clock, ``latency`` seconds per hop."""

    def __init__(self, model, core, clients, latency=0.01, **config):
        self.endpoint = ServerEndpoint(
            {"spot": model}, ServerConfig(**{**CONFIG, **config}), b"s" * 32
        )
        self.core = core
        self.clients = clients  # None leaves a port without a receiver
        self.latency = latency
        self.now = 0.0
        self.address = {i: (f"10.0.1.{i + 1}", 5000 + i) for i in range(len(clients))}
        self.port = {a: i for i, a in self.address.items()}
        self.delivered = {i: [] for i in range(len(clients))}  # datagrams the relay let through
        self.server_events = []
        self._queue: list = []
        self._order = itertools.count()

    def _push(self, dest, data, extra):
        heapq.heappush(self._queue, (self.now + self.latency, next(self._order), dest, data, extra))

    def _flush(self):
        now = self.now
        for _ in range(2):
            for data, addr in self.endpoint.datagrams_to_send(now):
                assert addr == RELAY
                self._push("relay-up", data, None)
            if not self.endpoint.compute_wanted_blocks():
                break
        for i, c in enumerate(self.clients):
            if c is not None:
                for data in c.datagrams_to_send(now):
                    self._push("relay-down", data, i)
        for out in self.core.datagrams_to_send(now):
            if out.direction == TO_SERVER:
                self._push("server", out.payload, None)
            else:
                self.delivered[self.port[out.address]].append(out.payload)
                self._push("client", out.payload, self.port[out.address])
        while (event := self.endpoint.next_event()) is not None:
            self.server_events.append((now, event))

    def run(self, until=60.0):
        live = [c for c in self.clients if c is not None]
        handled = -1.0
        for _ in range(300_000):
            self._flush()
            done = all(c.state is ClientState.CLOSED for c in live)
            if done and not self.endpoint.sessions and not self._queue:
                return self.now
            times = [self.endpoint.get_timer(), self.core.get_timer()]
            times += [c.get_timer() for c in live]
            times = [t for t in times if t is not None]
            if self._queue:
                times.append(self._queue[0][0])
            if not times:
                return self.now
            due = min(times)
            if due <= handled:
                # A timer already handled at this time that stays put (a client's echo
                # retransmission once streaming waits for its next report): move on.
                later = [t for t in times if t > handled]
                if not later:
                    return self.now
                due = min(later)
            self.now = max(self.now, due)
            if self.now > until:
                return self.now
            while self._queue and self._queue[0][0] <= self.now:
                _, _, dest, data, extra = heapq.heappop(self._queue)
                if dest == "client":
                    self.clients[extra].receive_datagram(data, None, self.now)
                elif dest == "server":
                    self.endpoint.receive_datagram(data, RELAY, self.now)
                elif dest == "relay-up":
                    self.core.datagram_from_server(data, self.now)
                else:
                    self.core.datagram_from_receiver(data, extra, self.address[extra], self.now)
            for clock in (self.endpoint, self.core, *live):
                timer = clock.get_timer()
                if timer is not None and timer <= self.now:
                    clock.handle_timer(self.now)
            handled = self.now
        raise AssertionError(f"no end (t = {self.now})")


def _clients(n, repair=False, deadline=30.0):
    return [
        ClientSession(
            "spot", 0.0, connection_id=1000 + i, max_datagram=600, deadline=deadline, repair=repair
        )
        for i in range(n)
    ]


def _units_let_through(manifest, delivered: list[bytes]) -> set[int]:
    """The units the data datagrams a receiver got give back, by the FEC's rule alone."""
    blocks: dict[int, list[wire.Data]] = {}
    for data in delivered:
        packet = wire.parse_datagram(data)
        if isinstance(packet, wire.Data):
            blocks.setdefault(packet.block, []).append(packet)
    units = set()
    for packets in blocks.values():
        first = packets[0]
        ids = list(range(first.first_unit, first.first_unit + first.unit_count))
        n, m = first.n_packets, len(first.payload)
        layout = block_plan(manifest.unit_sizes, ids, first.runs, n, m)
        received = np.zeros(n, bool)
        received[[p.index for p in packets]] = True
        units.update(u for u, ok in zip(ids, surviving_units(layout, received), strict=True) if ok)
    return units


def test_one_session_upstream_each_receiver_decodes_what_its_channel_let_through(coded_model):
    container, model = coded_model
    channels = (
        None,
        GilbertElliott.from_loss_and_burst(0.2, 2.0),
        GilbertElliott.from_loss_and_burst(0.4, 2.0),
    )
    core = FanoutCore(FanoutConfig(channels, seed=5))
    net = Relayed(model, core, _clients(3))
    net.run()
    # The server saw one session, and sent its stream once: what the relay took from it.
    started = [e for _, e in net.server_events if isinstance(e, SessionStarted)]
    (ended,) = [e for _, e in net.server_events if isinstance(e, SessionClosed)]
    assert len(started) == 1 and ended.rounds == 0
    challenge = len(bytes(wire.Challenge(0, b"\0" * 20)))
    assert ended.bytes_sent == core.upstream["to_client"].bytes - challenge
    assert ended.packets_sent == core.upstream["to_client"].packets - 1
    report = core.report()
    assert report["streams"] == {"started": 1, "ended": 1, "open": False}
    lost = []
    for i, client in enumerate(net.clients):
        assert client.state is ClientState.CLOSED and client.manifest is not None
        # Each receiver holds exactly the units its own delivered datagrams give back.
        assert set(client.units) == _units_let_through(client.manifest, net.delivered[i])
        stats = report["receivers"][i]["to_receiver"]
        assert stats["forwarded"] == len(net.delivered[i])
        assert stats["packets"] == stats["forwarded"] + stats["lost"]
        lost.append(stats["lost"])
    # The lossless receiver decodes exactly the file; the lossy ones lost something.
    partial = decode_units(net.clients[0].manifest, net.clients[0].units)
    assert partial.exact
    np.testing.assert_array_equal(
        partial.decoded.vertices, codec.decode_container(container).vertices
    )
    assert lost[0] == 0 and lost[1] > 0 and lost[2] > lost[1]


def test_the_stream_waits_for_every_receiver_to_validate(coded_model):
    # Port 1's copies of the challenge are lost (a channel that loses everything for a
    # while would do; here the first copy): the data starts only after it echoed.
    _, model = coded_model
    core = FanoutCore(FanoutConfig((None, None), seed=1))
    net = Relayed(model, core, _clients(2))
    original = core._down

    def lose_first_challenge(receiver, payload, seen=[]):  # noqa: B006 -- a test's memo
        packet = wire.parse_datagram(payload)
        if receiver.port == 1 and isinstance(packet, wire.Challenge) and not seen:
            seen.append(packet)
            return
        original(receiver, payload)

    core._down = lose_first_challenge
    net.run()
    for client in net.clients:
        assert client.complete, client.close_reason
    first_data = next(
        i for i, d in enumerate(net.delivered[1]) if isinstance(wire.parse_datagram(d), wire.Data)
    )
    assert first_data > 0


def test_a_missing_receiver_delays_the_start_by_the_join_wait(coded_model):
    _, model = coded_model
    core = FanoutCore(FanoutConfig((None, None, None), seed=1, join_wait=2.0))
    clients = _clients(2) + [None]
    net = Relayed(model, core, clients)
    net.run()
    assert all(c.complete for c in clients[:2])
    # The session opened only after the join wait (2 s from the first request).
    (opened,) = [t for t, e in net.server_events if isinstance(e, SessionStarted)]
    assert 2.0 < opened < 2.2
    assert core.streams_ended == [{"stream": 0, "receivers": 2, "end": "closed by the receivers"}]
    assert core.report()["receivers"][2]["to_receiver"]["packets"] == 0


def test_requests_that_do_not_fit_the_stream_get_an_error():
    core = FanoutCore(FanoutConfig((None, None), seed=1))
    request = bytes(wire.Request.padded(1, "spot", 1200, 400, repair=False))
    core.datagram_from_receiver(request, 0, ("h", 1), 0.0)
    assert core.datagrams_to_send(0.0) == []  # waits for port 1
    # Another model, another address on a taken port: refused, one line each.
    for data, port, address in (
        (bytes(wire.Request.padded(2, "other", 1200, 400, repair=False)), 1, ("h", 2)),
        (bytes(wire.Request.padded(3, "spot", 1200, 400, repair=False)), 0, ("h", 3)),
    ):
        core.datagram_from_receiver(data, port, address, 0.1)
        (out,) = core.datagrams_to_send(0.1)
        error = wire.parse_datagram(out.payload)
        assert isinstance(error, wire.Error) and out.address == address
        assert error.code == wire.ErrorCode.BUSY
    # The second receiver joins: the leader's request goes upstream as it came.
    core.datagram_from_receiver(
        bytes(wire.Request.padded(4, "spot", 1200, 400, repair=False)), 1, ("h", 4), 0.2
    )
    (out,) = core.datagrams_to_send(0.2)
    assert out.direction == TO_SERVER and out.payload == request
    # A latecomer once the stream has started is refused.
    core2 = bytes(wire.Request.padded(5, "spot", 1200, 400, repair=False))
    core.datagram_from_receiver(core2, 1, ("h", 5), 0.3)
    (out,) = core.datagrams_to_send(0.3)
    assert isinstance(wire.parse_datagram(out.payload), wire.Error)
    assert core.refused == 3


def test_merged_report_speaks_for_the_worst_receiver_and_every_gap():
    a = wire.Report(1, 90, 10, 100, 0.1, 2.0, (3,), (7, 9))
    b = wire.Report(2, 70, 35, 105, 0.33, 1.5, (1, 3), (9, 11))
    merged = merge_reports(5, [a, b], capacity=4)
    assert merged.connection_id == 5
    assert (merged.received, merged.expected) == (90, 100)
    assert (merged.lost, merged.mean_burst) == (35, 1.5)
    assert merged.loss_rate == pytest.approx(0.33)
    assert merged.missing_chunks == (1, 3) and merged.missing_units == (7, 9)


def test_config_refuses_nonsense():
    with pytest.raises(ConfigError, match="1..64 receivers"):
        FanoutConfig(())
    with pytest.raises(ConfigError, match="join_wait"):
        FanoutConfig((None,), join_wait=0)
