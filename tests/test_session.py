"""The sans-I/O sessions with an explicit clock and no sockets (deterministic loss patterns)."""

from __future__ import annotations

import numpy as np
import pytest
from stream_helpers import Network, synthetic_container

from sgi.codec import model as codec
from sgi.transport import wire
from sgi.transport.channel import GilbertElliott
from sgi.transport.session.client import (
    INITIAL_RTO,
    MAX_EARLY_PACKETS,
    MAX_RTO,
    MAX_TRIES,
    ClientSession,
    LossMeter,
)
from sgi.transport.session.events import SessionClosed, StreamClosed, UnitsRecovered
from sgi.transport.session.server import (
    AMPLIFICATION_FACTOR,
    DATAGRAM_SIZE_STEP,
    MAX_PENDING_REPLIES,
    MAX_UNVALIDATED_ADDRESSES,
    ServerConfig,
    ServerEndpoint,
    first_pass_order,
)
from sgi.transport.session.state import ClientState, ServerState
from sgi.transport.streaming import (
    MANIFEST_VERSION,
    Manifest,
    StreamableModel,
    channel_key,
    decode_units,
)

pytestmark = pytest.mark.timeout(120)

# Small datagrams and blocks, so the 4 kB model spans several blocks.
CONFIG = dict(rate=100_000, n_packets=8, max_datagram=400)


@pytest.fixture(scope="module")
def coded_model(tmp_path_factory):
    """4 kB of layers behind a 40 kB manifest (the side information inline, as the Table 1
    study cuts it): the manifest machinery (chunks, their repair) gets exercised."""
    container = synthetic_container(tmp_path_factory.mktemp("session-harmonics"))
    return container, StreamableModel.from_container("spot", container, side_units=False)


@pytest.fixture(scope="module")
def side_model(coded_model):
    """The same model as the server cuts it: about 40 kB of side units first, in the blocks."""
    container, _ = coded_model
    return container, StreamableModel.from_container("spot", container)


@pytest.fixture(scope="module")
def grid_model(tmp_path_factory):
    """The same layers, grid-only: no side information, the stream is its layers."""
    container = synthetic_container(tmp_path_factory.mktemp("session-harmonics"), grid_only=True)
    return container, StreamableModel.from_container("spot", container)


def _run(model, lose_down=None, lose_up=None, clients=1, until=60.0, **config):
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**{**CONFIG, **config}), b"s" * 32)
    sessions = [
        ClientSession("spot", 0.0, connection_id=1000 + i, max_datagram=400, deadline=30.0)
        for i in range(clients)
    ]
    net = Network(endpoint, sessions, lose_down, lose_up)
    net.run(until=until)
    return net, sessions


def _closed_events(net) -> list[SessionClosed]:
    return [e for _, e in net.server_events if isinstance(e, SessionClosed)]


def test_lossless_stream_decodes_exactly_and_closes_both_ways(coded_model):
    container, model = coded_model
    net, (client,) = _run(model)
    assert client.complete and client.state is ClientState.CLOSED
    ends = [e for _, e in net.client_events[id(client)] if isinstance(e, StreamClosed)]
    assert ends == [StreamClosed("complete", True)]
    (ended,) = _closed_events(net)
    challenge = len(bytes(wire.Challenge(0, b"\0" * 20)))  # sent before the session existed
    assert ended.reason == "complete" and ended.bytes_sent == net.bytes_down - challenge
    partial = decode_units(client.manifest, client.units)
    assert partial.exact and partial.slices_concealed == 0
    np.testing.assert_array_equal(
        partial.decoded.vertices, codec.decode_container(container).vertices
    )
    assert client.meter.lost == 0 and client.counters()["packets_recovered"] == 0
    # Several blocks went out, and the layers became decodable one after another.
    assert len({b for b in client._finished_blocks}) >= 2
    layers = [
        e.layers_complete for _, e in net.client_events[id(client)] if isinstance(e, UnitsRecovered)
    ]
    assert layers == sorted(layers) and layers[-1] == 3 and 1 in layers


def test_pacing_never_exceeds_the_token_bucket(coded_model):
    _, model = coded_model
    rate = 50_000
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**{**CONFIG, "rate": rate}))
    client = ClientSession("spot", 0.0, connection_id=7, max_datagram=400)
    stamps = []
    net = Network(endpoint, [client])
    original = endpoint.datagrams_to_send

    def recording(now):
        out = original(now)
        stamps.extend((now, len(d)) for d, _ in out)
        return out

    endpoint.datagrams_to_send = recording
    net.run()
    assert client.complete
    times = np.array([t for t, _ in stamps])
    sizes = np.array([s for _, s in stamps])
    burst = ServerConfig().burst_datagrams * 400
    # Bytes sent in any window [t0, t1] are at most burst + rate * (t1 - t0).
    cumulative = np.cumsum(sizes)
    for i in range(0, len(times), 7):
        sent = cumulative - (cumulative[i - 1] if i else 0)
        allowed = burst + rate * (times - times[i]) + 1e-6
        assert np.all(sent[i:] <= allowed[i:] + 1200)  # + the pre-validation replies


def test_deterministic_loss_pattern_completes_with_consistent_counters(coded_model):
    container, model = coded_model
    # Every 5th datagram from the server lost (20 %), the first report lost too.
    net, (client,) = _run(model, lose_down=lambda i: i % 5 == 4, lose_up=lambda i: i == 3)
    assert client.complete and client.state is ClientState.CLOSED
    meter = client.meter
    assert meter.received + meter.lost == meter.expected
    # Loss of data packets, by sequence: the pattern is over all datagrams, so
    # the data share of it is close to but not exactly 1/5.
    assert 0.1 < meter.loss_rate < 0.3
    assert meter.mean_burst == pytest.approx(1.0)  # isolated losses
    partial = decode_units(client.manifest, client.units)
    np.testing.assert_array_equal(
        partial.decoded.vertices, codec.decode_container(container).vertices
    )
    (ended,) = _closed_events(net)
    # The report told the server what the client measured.
    assert ended.reported_loss == pytest.approx(meter.loss_rate, abs=0.05)


def test_manifest_chunks_lost_are_sent_again(coded_model):
    _, model = coded_model
    # Lose every manifest chunk of the first transmission but the first one.
    chunk_datagrams = -(-len(model.manifest) // (400 - wire.OVERHEAD - 12))
    net, (client,) = _run(model, lose_down=lambda i: 1 <= i <= chunk_datagrams - 1)
    assert client.complete
    assert client.manifest.n_units == len(model.units)


def _outage(model):
    """Server datagrams lost: 50 in a row from the last eighth of a lossless stream.

    The manifest comes first, so this hits the data: its last blocks (8
    packets each) are lost whole, and what is sent next as well.
    """
    net, _ = _run(model)
    start = net.sent_down - net.sent_down // 8
    return lambda i: start <= i < start + 50


def test_burst_loss_in_a_block_is_repaired_by_later_rounds(coded_model):
    container, model = coded_model
    # A long outage in the middle of the data: whole blocks are lost.
    net, (client,) = _run(model, lose_down=_outage(model))
    assert client.complete
    (ended,) = _closed_events(net)
    assert ended.rounds >= 1


@pytest.mark.parametrize("adaptive", [True, False])
def test_reports_set_the_channel_of_later_blocks(coded_model, adaptive):
    _, model = coded_model
    ge = GilbertElliott.from_loss_and_burst(0.2, 2.0)
    lost = ge.sample_losses(np.random.default_rng(3), 5000)[0]
    endpoint = ServerEndpoint(
        {"spot": model}, ServerConfig(**CONFIG, prior=(0.02, 1.0), adaptive=adaptive)
    )
    client = ClientSession("spot", 0.0, connection_id=5, max_datagram=400)
    net = Network(endpoint, [client], lose_down=lambda i: bool(lost[i]))
    keys = []
    original = endpoint.compute_wanted_blocks

    def recording():
        keys.extend(key[1] for _, key in endpoint.wanted_blocks())
        return original()

    endpoint.compute_wanted_blocks = recording
    net.run()
    assert client.complete
    assert keys[0] == channel_key(0.02, 1.0)
    if adaptive:
        measured = channel_key(client.meter.loss_rate, client.meter.mean_burst)
        assert keys[-1] != keys[0]
        assert abs(keys[-1][0] - measured[0]) <= 0.1
    else:
        assert set(keys) == {channel_key(0.02, 1.0)}


def test_anti_amplification_for_an_address_that_never_echoes(coded_model):
    _, model = coded_model
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG))
    addr = ("192.0.2.1", 4000)
    received = sent = 0
    for i in range(50):
        for data in (
            bytes(wire.Request(i, "spot", 400)),  # unpadded: as small as a request gets
            bytes(wire.Request(i, "nope", 400)),
            bytes(wire.Echo(i, b"\0" * 20, "spot", 400)),  # a forged cookie
        ):
            endpoint.receive_datagram(data, addr, float(i))
            received += len(data)
            out = endpoint.datagrams_to_send(float(i))
            assert all(a == addr for _, a in out)
            sent += sum(len(d) for d, _ in out)
            assert sent <= AMPLIFICATION_FACTOR * received
        endpoint.handle_timer(float(i))
    assert not endpoint.sessions
    assert endpoint.unvalidated_bytes(addr) == (received, sent)
    # Nothing but challenges and errors went out: no manifest, no data.
    kinds = set()
    endpoint.receive_datagram(bytes(wire.Request(99, "spot", 400)), addr, 60.0)
    for data, _ in endpoint.datagrams_to_send(60.0):
        kinds.add(type(wire.parse_datagram(data)))
    assert kinds <= {wire.Challenge, wire.Error}


def test_amplification_limit_withholds_answers_beyond_three_times():
    endpoint = ServerEndpoint({}, ServerConfig(**CONFIG))
    addr = ("192.0.2.9", 1)
    # A request that is shorter than a third of the error it would cause.
    request = bytes(wire.Request(1, "x", 400))
    endpoint.receive_datagram(request, addr, 0.0)
    (reply, _), *_ = endpoint.datagrams_to_send(0.0)
    assert len(reply) <= 3 * len(request)
    endpoint._count_received(("192.0.2.10", 1), 10)
    endpoint._reply(wire.Error(1, 1, "x" * 40), ("192.0.2.10", 1))  # 62 bytes > 30
    assert endpoint.refused == 1 and not endpoint.datagrams_to_send(0.0)


def test_server_state_is_bounded_against_floods(coded_model):
    _, model = coded_model
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG, max_sessions=3))
    for i in range(MAX_UNVALIDATED_ADDRESSES + 500):
        endpoint.receive_datagram(bytes(wire.Request(i, "spot", 400)), ("10.1.0.1", i), 0.0)
    assert len(endpoint._unvalidated) == MAX_UNVALIDATED_ADDRESSES
    assert len(endpoint._replies) <= MAX_PENDING_REPLIES
    endpoint.datagrams_to_send(0.0)
    # Sessions are capped: the fourth valid echo gets "busy".
    for i in range(4):
        addr = ("10.2.0.1", i)
        endpoint.receive_datagram(bytes(wire.Request(i, "spot", 400)), addr, 1.0)
        cookie = endpoint.cookies.issue(addr, i, 1.0)
        endpoint.receive_datagram(bytes(wire.Echo(i, cookie, "spot", 400)), addr, 1.0)
    assert len(endpoint.sessions) == 3
    errors = [wire.parse_datagram(d) for d, _ in endpoint.datagrams_to_send(1.0)]
    assert any(isinstance(p, wire.Error) and p.code == wire.ErrorCode.BUSY for p in errors)
    # Garbage is counted and dropped.
    before = endpoint.dropped
    for n in range(100):
        endpoint.receive_datagram(bytes([n]) * n, ("10.3.0.1", 1), 2.0)
    assert endpoint.dropped == before + 100


def test_client_state_is_bounded_against_a_hostile_server(coded_model):
    client = ClientSession("spot", 0.0, connection_id=9, max_datagram=400)
    client.receive_datagram(bytes(wire.Challenge(9, b"c" * 20)), None, 0.0)
    # Data before any manifest is buffered up to a cap.
    for seq in range(MAX_EARLY_PACKETS + 300):
        data = wire.Data(9, seq, seq % 60000, 0, 16, 0, 1, 1, ((1, 1),), b"x" * 300)
        client.receive_datagram(bytes(data), None, 0.1)
    assert len(client._early) == MAX_EARLY_PACKETS
    # A manifest larger than the client accepts, and oversize datagrams, are dropped.
    big = wire.ManifestChunk(9, 0, 2, 1 << 26, b"m" * 100)
    small = ClientSession("spot", 0.0, connection_id=9, max_manifest_bytes=1 << 20)
    small.receive_datagram(bytes(wire.Challenge(9, b"c" * 20)), None, 0.0)
    small.receive_datagram(bytes(big), None, 0.1)
    assert small._chunks == {} and small.dropped == 1
    dropped = client.dropped
    client.receive_datagram(bytes(wire.ManifestChunk(9, 0, 1, 600, b"m" * 600)), None, 0.2)
    assert client.dropped == dropped + 1  # 628 bytes > the 400 asked for
    # A complete manifest that is not one: refused, and the chunks start afresh.
    junk = wire.ManifestChunk(9, 0, 1, 50, b"j" * 50)
    client.receive_datagram(bytes(junk), None, 0.3)
    assert client.manifest is None and client._chunks == {}


def test_client_gives_up_on_a_silent_server():
    client = ClientSession("spot", 0.0, connection_id=1, deadline=60.0)
    sent, now = [], 0.0
    for _ in range(100):
        sent += client.datagrams_to_send(now)
        timer = client.get_timer()
        if timer is None:
            break
        now = timer
        client.handle_timer(now)
    assert client.state is ClientState.CLOSED and client.close_reason == "no answer from the server"
    requests = [wire.parse_datagram(d) for d in sent]
    assert all(isinstance(p, wire.Request) and len(bytes(p)) == 1200 for p in requests)
    # MAX_TRIES requests, the waits doubling from INITIAL_RTO up to MAX_RTO.
    assert len(requests) == MAX_TRIES
    waits = [min(INITIAL_RTO * 2**k, MAX_RTO) for k in range(MAX_TRIES)]
    assert now == pytest.approx(sum(waits))
    assert now < 30.0  # a silent server is given up within half a minute


def test_deadline_with_a_server_that_stops_sending(coded_model):
    container, model = coded_model
    # The challenge, the manifest and a block and a bit arrive; then nothing, either way.
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG))
    client = ClientSession("spot", 0.0, connection_id=3, max_datagram=400, deadline=4.0)
    cut = 1 + -(-len(model.manifest) // (400 - wire.OVERHEAD - 12)) + 10
    net = Network(endpoint, [client], lose_down=lambda i: i >= cut, lose_up=lambda i: i >= 6)
    net.run(until=30.0)
    assert not client.complete and client.state is ClientState.CLOSED
    ends = [e for _, e in net.client_events[id(client)] if isinstance(e, StreamClosed)]
    assert len(ends) == 1 and not ends[0].acknowledged
    assert ends[0].reason.startswith("deadline")
    # What arrived decodes, the rest concealed.
    partial = decode_units(client.manifest, client.units)
    assert partial.decoded is not None and partial.layers_complete >= 1
    assert partial.slices_concealed > 0 and not partial.exact
    # The server's session ends by idle timeout, and says so.
    (ended,) = _closed_events(net)
    assert ended.reason == "idle timeout"


def test_several_clients_get_independent_streams(coded_model):
    container, model = coded_model
    net, clients = _run(model, clients=3, lose_down=lambda i: i % 7 == 3)
    reference = codec.decode_container(container).vertices
    assert len(_closed_events(net)) == 3
    for c in clients:
        assert c.complete
        np.testing.assert_array_equal(decode_units(c.manifest, c.units).decoded.vertices, reference)
    assert len({c.meter.expected for c in clients}) >= 1


def _challenged(endpoint, clients: dict):
    """Requests in, challenges back: ``clients`` ({address: ClientSession}) ready to echo."""
    for addr, client in clients.items():
        for data in client.datagrams_to_send(0.0):
            endpoint.receive_datagram(data, addr, 0.0)
    by_address = {a: d for d, a in endpoint.datagrams_to_send(0.0)}  # challenges: no session yet
    for addr, client in clients.items():
        client.receive_datagram(by_address[addr], None, 0.0)


def _echo(endpoint, addr, client):
    for data in client.datagrams_to_send(0.0):
        endpoint.receive_datagram(data, addr, 0.0)


def test_batches_group_each_session_s_datagrams_and_tolerate_new_sessions(coded_model):
    _, model = coded_model
    config = ServerConfig(**{**CONFIG, "rate": 1e9})
    twins = [ServerEndpoint({"spot": model}, config, b"s" * 32) for _ in range(2)]
    late_addr = ("10.0.0.2", 9)
    for n, endpoint in enumerate(twins):
        clients = {
            ("10.0.0.1", k + 1): ClientSession("spot", 0.0, connection_id=k) for k in range(3)
        }
        if n == 1:
            late = clients[late_addr] = ClientSession("spot", 0.0, connection_id=99)
        _challenged(endpoint, clients)
        for addr, client in clients.items():
            if addr != late_addr:
                _echo(endpoint, addr, client)
    flat = twins[0].datagrams_to_send(0.0)
    grouped = []
    for datagrams, addr in twins[1].batches_to_send(0.0):
        grouped.append((datagrams, addr))
        if len(grouped) == 1:  # a session starts while the caller is between groups
            _echo(twins[1], late_addr, late)
    # Each session's datagrams in one group, in order; the same stream as one at a time.
    assert [addr for _, addr in grouped] == [("10.0.0.1", k + 1) for k in range(3)]
    assert [(d, a) for ds, a in grouped for d in ds] == flat
    for datagrams, _ in grouped:
        cids = {wire.parse_datagram(d).connection_id for d in datagrams}
        assert len(cids) == 1 and len(datagrams) > 1
    assert len(twins[1].sessions) == 4  # the late one is served from the next call
    assert [a for _, a in twins[1].batches_to_send(0.0)] == [late_addr]


def test_clients_asking_for_every_datagram_size_share_a_few_caches(coded_model):
    _, model = coded_model
    config = ServerConfig(
        **{**CONFIG, "max_datagram": 1200, "max_sessions": 2000, "max_sessions_per_host": 2000}
    )
    endpoint = ServerEndpoint({"spot": model}, config, b"s" * 32)
    asked = range(256, 1261)  # fewer than MAX_PENDING_REPLIES challenges at once
    clients = {
        ("10.1.0.1", size): ClientSession("spot", 0.0, connection_id=size, max_datagram=size)
        for size in asked
    }
    _challenged(endpoint, clients)
    for addr, client in clients.items():
        _echo(endpoint, addr, client)
    sizes = {cid: s.max_datagram for cid, s in endpoint.sessions.items()}
    assert len(sizes) == len(asked)
    for size in asked:
        assert 256 <= sizes[size] <= min(size, 1200)
        assert sizes[size] > min(size, 1200) - DATAGRAM_SIZE_STEP
    assert len(set(sizes.values())) <= (1200 - 256) // DATAGRAM_SIZE_STEP + 2
    served = endpoint.models["spot"]
    assert len(served._caches) == len(served._manifests) == len(set(sizes.values()))
    for datagrams, addr in endpoint.batches_to_send(0.0):  # nothing longer than asked
        assert max(map(len, datagrams)) <= addr[1]


def test_a_loop_turn_visits_the_sessions_due_not_all_of_them(coded_model, monkeypatch):
    """Paced sessions that arrived apart: the work per turn follows what is due."""
    from sgi.transport.session import server as session_module

    _, model = coded_model
    visits = []
    original = session_module.ServerSession.datagrams_to_send

    def counted(self, now):
        visits.append(self.connection_id)
        return original(self, now)

    monkeypatch.setattr(session_module.ServerSession, "datagrams_to_send", counted)
    n = 40
    config = ServerConfig(
        **{**CONFIG, "rate": 2e6 / 8, "max_datagram": 1200, "max_sessions_per_host": n}
    )
    endpoint = ServerEndpoint({"spot": model}, config, b"s" * 32)
    clients = {("10.2.0.1", k + 1): ClientSession("spot", 0.0, connection_id=k) for k in range(n)}
    _challenged(endpoint, clients)
    arrivals = sorted((0.0005 * k, addr) for k, addr in enumerate(clients))  # 0.5 ms apart
    now, sent, turns = 0.0, 0, 0
    while now < 0.3:
        due = endpoint.get_timer()
        if arrivals and (due is None or arrivals[0][0] < due):
            now, addr = arrivals.pop(0)
            _echo(endpoint, addr, clients[addr])
        else:
            now = max(now, due)
        endpoint.handle_timer(now)
        sent += sum(len(d) for d, _ in endpoint.batches_to_send(now))
        endpoint.compute_wanted_blocks()
        turns += 1
    assert len(endpoint.sessions) == n and sent > 20 * n
    assert turns > 10 * n  # apart, they are due at different times
    # Visiting every session each turn would be turns * n visits; a visit per
    # arrival, per due timer and per block computed is about one per turn.
    assert len(visits) < 3 * turns
    assert len(endpoint._timers) <= 4 * n + 1024


def test_loss_meter_counts_gaps_as_bursts():
    meter = LossMeter()
    for seq in [0, 1, 4, 5, 6, 9, 10, 10]:
        meter.packet(seq)
    assert (meter.received, meter.expected, meter.lost, meter.bursts) == (7, 11, 4, 2)
    assert meter.loss_rate == pytest.approx(4 / 11)
    assert meter.mean_burst == 2.0


def test_manifest_parse_refuses_inconsistent_tables(coded_model):
    from sgi.errors import ProtocolError
    from sgi.transport.streaming import manifest_document, pack_manifest

    _, model = coded_model
    raw = manifest_document(model.manifest)
    Manifest.parse(model.manifest)
    for mutate in (
        lambda m: m.update(version=MANIFEST_VERSION + 1),
        lambda m: m.update(version=2),  # side information in the manifest
        lambda m: m["units"].__setitem__(0, None),  # no base layer
        lambda m: m["units"].pop(),  # a layer without its list
        lambda m: m["units"][0][1].__setitem__(1, 0),  # empty unit
        lambda m: m["units"][0].__setitem__(0, [0]),  # tiles for 4 tile-parts
        lambda m: m.setdefault("side", []).append(["uv", -1]),
        lambda m: m.update(units=[]),
    ):
        broken = manifest_document(model.manifest)
        mutate(broken)
        with pytest.raises(ProtocolError):
            Manifest.parse(pack_manifest(broken))
    assert raw["name"] == "spot"


def test_fuzzed_peer_datagrams_never_raise(coded_model):
    """Mutated and random datagrams into both sides mid-stream: dropped or absorbed."""
    import struct
    import zlib

    _, model = coded_model
    rng = np.random.default_rng(11)
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG))
    client = ClientSession("spot", 0.0, connection_id=42, max_datagram=400)
    net = Network(endpoint, [client])
    captured: list[bytes] = []
    original = endpoint.datagrams_to_send

    def capture(now):
        out = original(now)
        captured.extend(d for d, _ in out)
        return out

    endpoint.datagrams_to_send = capture
    net.run()
    assert client.complete
    # Replay mutations of real datagrams, CRC fixed so they reach the state machines.
    fresh = ClientSession("spot", 0.0, connection_id=42, max_datagram=400)
    server = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG))
    for i in range(2000):
        data = bytearray(captured[int(rng.integers(len(captured)))])
        for _ in range(int(rng.integers(1, 4))):
            data[int(rng.integers(6, len(data) - 4))] = int(rng.integers(256))
        body = bytes(data[:-4])
        data = body + struct.pack(">I", zlib.crc32(body))
        fresh.receive_datagram(data, None, 0.001 * i)
        server.receive_datagram(data, ("10.9.0.1", i % 50), 0.001 * i)
        fresh.handle_timer(0.001 * i)
        fresh.datagrams_to_send(0.001 * i)
        server.handle_timer(0.001 * i)
        server.datagrams_to_send(0.001 * i)
    assert len(fresh._blocks) <= 64 and len(fresh._early) <= MAX_EARLY_PACKETS
    assert len(server.sessions) == 0  # no forged echo validates


def test_due_timers_always_make_progress(coded_model):
    """Regression: 1.8 + 0.5 - 1.8 < 0.5 in floats left a due close retry unhandled."""
    _, model = coded_model
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG))
    addr = ("10.0.0.1", 1)
    cookie = endpoint.cookies.issue(addr, 5, 1.0)
    endpoint.receive_datagram(bytes(wire.Echo(5, cookie, "spot", 400)), addr, 1.0)
    session = endpoint.sessions[5]
    session.close(wire.CloseReason.COMPLETE, "test", 1.8)
    session.datagrams_to_send(1.8)
    for tries in (2, 3):
        due = session.get_timer()
        assert due == 1.8 + 0.5 * (tries - 1) or due > 1.8
        session.handle_timer(due)
        assert session._close_tries == tries
        session.datagrams_to_send(due)
    session.handle_timer(session.get_timer())
    assert session.state is ServerState.CLOSED
    assert session.close_reason == "test (close not acknowledged)"
    # The idle timeout, likewise, at exactly its due time.
    endpoint.receive_datagram(
        bytes(wire.Echo(6, endpoint.cookies.issue(addr, 6, 0.1), "spot", 400)), addr, 0.1
    )
    other = endpoint.sessions[6]
    other.last_heard = 0.1 + 0.2
    other.handle_timer(other.last_heard + other.config.idle_timeout)
    assert other.state is ServerState.CLOSED and other.close_reason == "idle timeout"


def test_block_cache_round_trips_through_disk(coded_model, tmp_path):
    from sgi.transport.streaming import BlockCache

    _, model = coded_model
    cache = BlockCache(model, 8, 341)
    keys = [
        cache.key(range(len(model.units)), (0.05, 2.0), False),
        cache.key(range(3, len(model.units)), (0.2, 2.0), True),
    ]
    built = [cache.compute(k) for k in keys]
    assert cache.save(tmp_path / "blocks.npz") == 2
    again = BlockCache(model, 8, 341)
    assert again.load(tmp_path / "blocks.npz") == 2 and again.computed == 0
    for key, block in zip(keys, built, strict=True):
        loaded = again.get(key)
        assert loaded.unit_ids == block.unit_ids and loaded.source_rows == block.source_rows
        np.testing.assert_array_equal(loaded.packets, block.packets)
    # Another block shape, or a damaged file, is ignored rather than trusted.
    assert BlockCache(model, 16, 341).load(tmp_path / "blocks.npz") == 0
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    assert BlockCache(model, 8, 341).load(tmp_path / "bad.npz") == 0


def test_the_moves_streams_make_are_the_table_s_and_cover_it(coded_model, monkeypatch):
    """Recorded through the modules' ``transition``: every move a real stream makes."""
    from sgi.transport.session import client as client_module
    from sgi.transport.session import server as server_module
    from sgi.transport.session import state

    moves = []

    def recording(table, current, new):
        moves.append((current, new))
        return state.transition(table, current, new)

    monkeypatch.setattr(server_module, "transition", recording)
    monkeypatch.setattr(client_module, "transition", recording)
    _, model = coded_model
    _run(model)  # lossless
    _run(model, lose_down=_outage(model))  # an outage: repair rounds
    _run(model, lose_down=lambda i: i % 5 == 4, lose_up=lambda i: i == 3)
    # A server that goes quiet (client: deadline; server: idle timeout) ...
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG))
    quiet = ClientSession("spot", 0.0, connection_id=3, max_datagram=400, deadline=4.0)
    Network(endpoint, [quiet], lose_down=lambda i: i >= 12, lose_up=lambda i: i >= 6).run(30.0)
    # ... and one that stops mid-stream (its sessions close with SHUTDOWN).
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG))
    stopped = ClientSession("spot", 0.0, connection_id=4, max_datagram=400, deadline=30.0)
    net = Network(endpoint, [stopped])
    net.run(until=0.3)
    stopped_in = stopped.state
    endpoint.close(net.now)
    net.run(until=30.0)
    assert stopped.state is ClientState.CLOSED and stopped.close_reason.startswith("server closed")
    tables = {ServerState: state.SERVER_TRANSITIONS, ClientState: state.CLIENT_TRANSITIONS}
    for current, new in moves:
        assert new in tables[type(current)][current]
    made = set(moves)
    S, C = ServerState, ClientState
    assert {
        (S.SENDING, S.AWAITING_REPORT),
        (S.AWAITING_REPORT, S.SENDING),  # a repair round
        (S.AWAITING_REPORT, S.DELIVERED),
        (S.DELIVERED, S.CLOSED),  # the client's close
        (S.SENDING, S.CLOSING),  # the server stopping
        (S.CLOSING, S.CLOSED),
        (C.REQUESTING, C.VALIDATING),
        (C.VALIDATING, C.MANIFEST),
        (C.MANIFEST, C.STREAMING),
        (C.STREAMING, C.CLOSING),
        (C.CLOSING, C.CLOSED),
        (stopped_in, C.CLOSED),  # the server's close
    } <= made


# --------------------------------------------------------------------------- issue 15


def _open(endpoint, addr, cid, now, model="spot"):
    """REQUEST, CHALLENGE, ECHO from ``addr`` at ``now``: the echo's bytes (the session is open)."""
    endpoint.receive_datagram(bytes(wire.Request.padded(cid, model, 1200, 400)), addr, now)
    (challenge,) = [d for d, a in endpoint.datagrams_to_send(now) if a == addr]
    cookie = wire.parse_datagram(challenge).cookie
    echo = bytes(wire.Echo(cid, cookie, model, 400))
    endpoint.receive_datagram(echo, addr, now)
    return echo


def _answers(endpoint, now) -> list[wire.Packet]:
    return [wire.parse_datagram(d) for d, _ in endpoint.datagrams_to_send(now)]


def test_one_host_with_256_sockets_holds_four_sessions_and_another_host_is_served(coded_model):
    _, model = coded_model
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG), b"s" * 32)
    refused = []
    for port in range(256):
        _open(endpoint, ("10.9.0.1", 1000 + port), port, 0.0)
        refused += [p for p in _answers(endpoint, 0.0) if isinstance(p, wire.Error)]
    assert len(endpoint.sessions) == 4 == endpoint.config.max_sessions_per_host
    assert len(refused) == 252 and {p.code for p in refused} == {wire.ErrorCode.BUSY}
    _open(endpoint, ("10.9.0.2", 5), 9999, 0.0)  # a client on another host
    assert 9999 in endpoint.sessions and endpoint.sessions_per_host == {
        "10.9.0.1": 4,
        "10.9.0.2": 1,
    }


def test_hosts_are_ipv4_addresses_and_ipv6_slash_64s():
    from sgi.transport.session.server import host_key

    assert host_key(("192.0.2.7", 1)) == host_key(("192.0.2.7", 2)) == "192.0.2.7"
    assert host_key(("2001:db8:1:2::1", 1)) == host_key(("2001:db8:1:2:ffff::9", 1))
    assert host_key(("2001:db8:1:2::1", 1)) != host_key(("2001:db8:1:3::1", 1))
    assert host_key(("::ffff:192.0.2.7", 1)) == "192.0.2.7"
    assert host_key(("fe80::1%eth0", 1)) == "fe80::/64"


def test_reports_without_progress_expire_a_session_and_progress_keeps_it(coded_model):
    _, model = coded_model
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG), b"s" * 32)
    idle, busy = ("10.9.1.1", 1), ("10.9.1.2", 1)
    _open(endpoint, idle, 1, 0.0)
    _open(endpoint, busy, 2, 0.0)
    timeout = endpoint.config.progress_timeout
    closes = []
    t = 0.0
    while t < 3 * timeout:
        t += 2.0  # a REPORT every 2 s, as the issue's attacker sent them
        endpoint.compute_wanted_blocks()  # as the server does, off its loop
        endpoint.handle_timer(t)
        sent = endpoint.sessions[2].sequence if 2 in endpoint.sessions else 0
        for cid, addr, received in ((1, idle, 0), (2, busy, sent)):
            report = wire.Report(cid, received, 0, received, 0.0, 1.0)
            endpoint.receive_datagram(bytes(report), addr, t)
        closes += [p for p in _answers(endpoint, t) if isinstance(p, wire.Close)]
    ended = {}
    while (event := endpoint.next_event()) is not None:
        if isinstance(event, SessionClosed):
            ended[event.connection_id] = event
    # The idle reporter is closed within a report period of the timeout, and told so.
    assert ended[1].reason == "no progress" and ended[1].duration <= timeout + 2.0
    assert [(c.connection_id, c.message) for c in closes] == [(1, "no progress")]
    assert 1 not in endpoint.sessions and endpoint.sessions_per_host.get("10.9.1.1") is None
    # A report cannot claim more than was sent: the peer that received it all
    # is served on (its stream ended by the rounds, not by the progress timer).
    assert ended.get(2) is None or ended[2].reason != "no progress"


def test_a_report_claiming_more_than_was_sent_is_no_progress(coded_model):
    _, model = coded_model
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG), b"s" * 32)
    addr = ("10.9.2.1", 1)
    _open(endpoint, addr, 1, 0.0)
    for k in range(1, 12):
        endpoint.compute_wanted_blocks()
        endpoint.handle_timer(2.0 * k)
        liar = wire.Report(1, (1 << 31) + k, 0, (1 << 31) + k, 0.0, 1.0)
        endpoint.receive_datagram(bytes(liar), addr, 2.0 * k)
        endpoint.datagrams_to_send(2.0 * k)
    assert 1 not in endpoint.sessions
    reasons = [e.reason for e in iter(endpoint.next_event, None) if isinstance(e, SessionClosed)]
    assert reasons == ["no progress"]


def _no_progress_run(endpoint, addr, cid, start, end, step=2.0, compute=True):
    """The endpoint driven by its timers from ``start`` to ``end`` (s), a report showing
    nothing received every ``step`` s; ``compute``: the blocks wanted are computed at once.

    Returns the CLOSEs sent, with when."""
    closes, t, report_at = [], start, start + step
    while t < end:
        if compute:
            endpoint.compute_wanted_blocks()
        due = endpoint.get_timer()
        t = min(report_at, end) if due is None else min(max(due, t), report_at, end)
        endpoint.handle_timer(t)
        if t == report_at:
            endpoint.receive_datagram(bytes(wire.Report(cid, 0, 0, 0, 0.0, 1.0)), addr, t)
            report_at += step
        closes += [(t, p) for p in _answers(endpoint, t) if isinstance(p, wire.Close)]
    return closes


def test_the_progress_timer_stands_still_while_the_server_computes_a_block(coded_model):
    """Issue 15: "no progress" closed sessions whose next block the server had not computed."""
    _, model = coded_model
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG), b"s" * 32)
    addr = ("10.9.2.7", 1)
    _open(endpoint, addr, 3, 0.0)
    session = endpoint.sessions[3]
    timeout = endpoint.config.progress_timeout
    # Nothing computes the block the session waits for after its manifest (0.4 s
    # at 100 kB/s): three timeouts pass, reports showing nothing new, and it stays.
    assert _no_progress_run(endpoint, addr, 3, 0.0, 3 * timeout, compute=False) == []
    assert 3 in endpoint.sessions and session.waiting_for_block
    assert session.state is ServerState.SENDING and session.sequence > 0
    waited_from = session._block_wait_since
    assert 0.0 < waited_from < 1.0
    # Once the blocks come, the rest of the timeout runs: the session is closed when
    # the progress deadline, moved on by the wait, has passed, and not before.
    t = 3 * timeout
    closes = _no_progress_run(endpoint, addr, 3, t, t + 2 * timeout)
    assert not session.waiting_for_block and 3 not in endpoint.sessions
    ((closed_at, close),) = closes
    assert close.message == "no progress"
    # The wait ended at t; a later block's computing may pause the timer again (the
    # blocks here are computed at once, so by less than a step of the loop).
    assert t + timeout - waited_from - 1e-9 <= closed_at < t + timeout
    # The same session, its blocks computed from the start, is closed at the timeout.
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG), b"s" * 32)
    _open(endpoint, addr, 4, 0.0)
    ((closed_at, close),) = _no_progress_run(endpoint, addr, 4, 0.0, 3 * timeout)
    assert close.message == "no progress" and closed_at == timeout


def test_an_address_without_a_session_is_read_at_the_handshake_rate(coded_model):
    from sgi.transport.session.server import HANDSHAKE_BURST, HANDSHAKE_RATE

    _, model = coded_model
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG), b"s" * 32)
    flooder, other = ("10.9.4.1", 7), ("10.9.4.1", 8)
    for i in range(1000):  # one socket: 1000 requests at once
        endpoint.receive_datagram(bytes(wire.Request.padded(i, "spot", 1200, 400)), flooder, 0.0)
    challenges = [p for p in _answers(endpoint, 0.0) if isinstance(p, wire.Challenge)]
    assert len(challenges) == HANDSHAKE_BURST and endpoint.limited == 1000 - HANDSHAKE_BURST
    # Its allowance refills at the rate; another socket of the host has its own.
    for i in range(100):
        endpoint.receive_datagram(bytes(wire.Request.padded(i, "spot", 1200, 400)), flooder, 1.0)
    assert len(_answers(endpoint, 1.0)) == HANDSHAKE_RATE
    _open(endpoint, other, 5, 1.0)
    assert 5 in endpoint.sessions
    # A session's datagrams are never limited, and the other types of no session
    # are dropped unread (no address state made for them).
    limited, dropped = endpoint.limited, endpoint.dropped
    for k in range(100):
        endpoint.receive_datagram(bytes(wire.Report(5, 0, 0, 0, 0.0, 1.0)), other, 1.0)
        report = bytes(wire.Report(600 + k, 0, 0, 0, 0.0, 1.0))
        endpoint.receive_datagram(report, ("10.9.4.2", k), 1.0)
    assert endpoint.limited == limited and endpoint.dropped == dropped + 100
    assert not any(a[0] == "10.9.4.2" for a in endpoint._unvalidated)


def test_a_turn_sends_the_sessions_datagrams_before_answers_to_new_addresses(coded_model):
    _, model = coded_model
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG), b"s" * 32)
    _open(endpoint, ("10.9.6.1", 1), 1, 0.0)  # its manifest is queued, not yet sent
    request = bytes(wire.Request.padded(2, "spot", 1200, 400))
    endpoint.receive_datagram(request, ("10.9.6.2", 1), 0.0)
    order = [type(wire.parse_datagram(d)) for d, _ in endpoint.datagrams_to_send(0.0)]
    assert order[-1] is wire.Challenge and wire.ManifestChunk in order[:-1]


def test_a_replayed_echo_opens_no_second_session(coded_model):
    _, model = coded_model
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG), b"s" * 32)
    addr = ("10.9.3.1", 1)
    echo = _open(endpoint, addr, 7, 0.0)
    assert 7 in endpoint.sessions
    endpoint.datagrams_to_send(0.0)
    endpoint.receive_datagram(bytes(wire.Close(7, wire.CloseReason.COMPLETE, "")), addr, 0.5)
    endpoint.datagrams_to_send(0.5)
    assert 7 not in endpoint.sessions
    for k in range(10):  # replayed within the cookie's lifetime
        endpoint.receive_datagram(echo, addr, 1.0 + k * 0.1)
    answers = _answers(endpoint, 2.0)
    assert 7 not in endpoint.sessions and endpoint.sessions_per_host == {}
    assert answers and all(
        isinstance(p, wire.Error) and p.code == wire.ErrorCode.BAD_COOKIE for p in answers
    )
    received, sent = endpoint.unvalidated_bytes(addr)
    assert sent <= AMPLIFICATION_FACTOR * received
    # The used cookies are forgotten once they could not be valid anyway.
    lifetime = endpoint.config.cookie_lifetime
    _open(endpoint, ("10.9.3.2", 1), 8, lifetime + 1.0)
    assert len(endpoint._used_cookies) == 1


def test_echoes_to_a_live_session_resend_nothing_and_a_nack_resends_its_chunks(coded_model):
    _, model = coded_model
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**{**CONFIG, "rate": 1e9}), b"s" * 32)
    addr = ("10.9.4.1", 1)
    echo = _open(endpoint, addr, 3, 0.0)
    first = _answers(endpoint, 0.0)
    count = next(p.count for p in first if isinstance(p, wire.ManifestChunk))
    assert count >= 3
    for k in range(10):
        endpoint.receive_datagram(echo, addr, 0.01 * (k + 1))
    again = _answers(endpoint, 0.2)
    assert not [p for p in again if isinstance(p, wire.ManifestChunk)]
    nack = wire.Report(3, 5, 0, 5, 0.0, 1.0, missing_chunks=(0, count - 1))
    endpoint.receive_datagram(bytes(nack), addr, 0.3)
    chunks = [p.index for p in _answers(endpoint, 0.3) if isinstance(p, wire.ManifestChunk)]
    assert chunks == [0, count - 1]


def test_ended_sessions_leave_no_state_behind(coded_model):
    _, model = coded_model
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**CONFIG), b"s" * 32)
    for k in range(200):  # one client churning: open, close, again
        t = 0.1 * k
        addr = ("10.9.5.1", 2000 + k)
        _open(endpoint, addr, k, t)
        endpoint.datagrams_to_send(t)
        endpoint.receive_datagram(bytes(wire.Close(k, wire.CloseReason.COMPLETE, "")), addr, t)
        endpoint.datagrams_to_send(t)
    endpoint.handle_timer(30.0)
    endpoint.datagrams_to_send(30.0)
    assert endpoint.sessions == {} and endpoint.sessions_per_host == {}
    assert not endpoint._due_at and not endpoint._waiting and not endpoint._touched
    # Used cookies: only those of the last cookie lifetime (10 s, one every 0.1 s).
    assert len(endpoint._used_cookies) <= endpoint.config.cookie_lifetime / 0.1 + 1


def test_addresses_of_finished_sessions_are_forgotten_after_a_cookie_lifetime(coded_model):
    # Issue 15's soak: each client's retried CLOSE (its ack lost) or late REQUEST
    # reaches a server whose session is already gone and gives its address an
    # entry of no session; those stayed until MAX_UNVALIDATED_ADDRESSES of them.
    _, model = coded_model
    endpoint = ServerEndpoint(
        {"spot": model}, ServerConfig(**CONFIG, cookie_lifetime=2.0), b"s" * 32
    )
    step, lifetime = 0.1, endpoint.config.cookie_lifetime
    sizes = []
    for k in range(300):  # 30 s of clients, a new port each, one after another
        t = step * k
        addr = ("10.9.6.1", 20000 + k)
        _open(endpoint, addr, k, t)
        endpoint.datagrams_to_send(t)
        close = bytes(wire.Close(k, wire.CloseReason.COMPLETE, ""))
        endpoint.receive_datagram(close, addr, t)
        endpoint.datagrams_to_send(t)
        endpoint.handle_timer(t + 0.02)  # the ack, when the pacing lets it go
        endpoint.datagrams_to_send(t + 0.02)
        assert k not in endpoint.sessions
        endpoint.receive_datagram(close, addr, t + 0.03)  # the retry: ack again
        (ack,) = _answers(endpoint, t + 0.03)
        assert isinstance(ack, wire.CloseAck) and ack.connection_id == k
        sizes.append(len(endpoint._unvalidated))
    # Bounded by the clients of the last lifetime (20), not by all 300 of them.
    assert max(sizes) <= lifetime / step + 2
    assert min(sizes[-100:]) >= lifetime / step - 2
    assert ("10.9.6.1", 20000 + 299) in endpoint._unvalidated
    assert ("10.9.6.1", 20000) not in endpoint._unvalidated


# ---------------------------------------------------------------- forward-only (issue 18)


def _logged_endpoint(model, **config) -> tuple[ServerEndpoint, list[bytes]]:
    """A server endpoint for ``model`` and the list every datagram it sends is appended to."""
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**{**CONFIG, **config}), b"s" * 32)
    sent: list[bytes] = []
    original = endpoint.datagrams_to_send

    def logged(now):
        out = original(now)
        sent.extend(data for data, _ in out)
        return out

    endpoint.datagrams_to_send = logged
    return endpoint, sent


def _forward_only_run(model, drop=frozenset(), deadline=30.0, client_repair=False, **config):
    """A forward-only stream; ``drop`` the indices of server datagrams lost.

    Returns the network, the client and every server datagram in send order.
    """
    endpoint, sent = _logged_endpoint(model, **{"adaptive": False, **config})
    client = ClientSession(
        "spot", 0.0, connection_id=77, max_datagram=400, deadline=deadline, repair=client_repair
    )
    net = Network(endpoint, [client], lose_down=lambda i: i in drop)
    net.run(until=60.0)
    return net, client, sent


class _From:
    """Every datagram index from ``first`` on (a ``drop`` for :func:`_forward_only_run`)."""

    def __init__(self, first: int):
        self.first = first

    def __contains__(self, i: int) -> bool:
        return i >= self.first


def _full_pass(model, **config) -> list[bytes]:
    """Every datagram of a whole forward-only pass, in send order.

    A lossless client closes once it has every unit, which cuts the parity rows
    still deferred (issue 18: blocks a block cannot keep at the loss target
    are split, so more of them have parity); this one loses every data
    datagram, so the server sends the pass to its end.  Forward only and not
    adaptive, a lossy run sends the same datagrams in the same order.
    """
    _, _, lossless = _forward_only_run(model, **config)
    first = next(i for i, d in enumerate(lossless) if isinstance(wire.parse_datagram(d), wire.Data))
    _, _, sent = _forward_only_run(model, drop=_From(first), **config)
    return sent


def _data_blocks(sent: list[bytes]) -> dict[int, list[tuple[int, wire.Data]]]:
    """Data datagrams by block number: ``[(send index, packet), ...]``."""
    blocks: dict[int, list] = {}
    for i, data in enumerate(sent):
        packet = wire.parse_datagram(data)
        if isinstance(packet, wire.Data):
            blocks.setdefault(packet.block, []).append((i, packet))
    return blocks


def _block_units(packet: wire.Data) -> list[tuple[int, int]]:
    """``(unit, w)`` of every unit a block carries, from one of its packets."""
    w = [wv for count, wv in packet.runs for _ in range(count)]
    return list(
        zip(range(packet.first_unit, packet.first_unit + packet.unit_count), w, strict=True)
    )


@pytest.mark.parametrize("where", ["server", "request"])
def test_forward_only_sends_each_block_once(coded_model, where):
    container, model = coded_model
    # The server forward-only for everyone, or (repairing by default) for one request.
    server_repair = where == "request"
    net, client, sent = _forward_only_run(model, repair=server_repair, client_repair=server_repair)
    if where == "request":
        assert _closed_events(net)[0].reason == "complete"
        net, client, sent = _forward_only_run(model, client_repair=False)
    (ended,) = _closed_events(net)
    assert ended.rounds == 0 and client.state is ClientState.CLOSED and client.complete
    # Every packet of every block went out at most once, in order, the source rows
    # (below the block's largest w) all of them; the client, complete after them,
    # closed before the parity rows it did not need (issue 14).
    blocks = _data_blocks(sent)
    for packets in blocks.values():
        indices = [p.index for _, p in packets]
        source = max(w for _, w in packets[0][1].runs)
        assert indices == list(range(len(indices))) and len(indices) >= source
    fates = client.unit_fates(decode_units(client.manifest, client.units).layers_used)
    assert fates == {
        "units_direct": client.manifest.n_units,
        "units_by_fec": 0,
        "units_concealed": 0,
        "units_missing": 0,
    }


def _lossy_plan(model):
    """A reference stream of 4-packet blocks, and the losses the next two tests inflict.

    One block lost whole (not the last, so its gap is seen), and the first
    packet of another whose every run survives the loss of one packet.
    """
    reference = _full_pass(model, n_packets=4)
    blocks = _data_blocks(reference)
    numbers = sorted(blocks)
    assert len(numbers) >= 3
    lost_block = numbers[-2]

    def one_loss_survives(b):
        first = blocks[b][0][1]
        return max(w for _, w in _block_units(first)) < first.n_packets

    fec_block = next(b for b in numbers if b != lost_block and one_loss_survives(b))
    drop = {i for i, _ in blocks[lost_block]} | {blocks[fec_block][0][0]}
    return reference, blocks, lost_block, fec_block, frozenset(drop)


def test_forward_only_counts_match_what_was_dropped(coded_model):
    container, model = coded_model
    reference, blocks, lost_block, fec_block, drop = _lossy_plan(model)
    net, client, sent = _forward_only_run(model, drop=drop, n_packets=4)

    def stream(datagrams):
        kinds = (wire.ManifestChunk, wire.Data)
        return [d for d in datagrams if isinstance(wire.parse_datagram(d), kinds)]

    assert stream(sent) == stream(reference)  # the same stream (the losses are the network's)
    (ended,) = _closed_events(net)
    assert ended.rounds == 0 and ended.reason.startswith("forward only")
    assert client.close_reason.startswith("server closed: forward only")
    lost_units = {u for u, _ in _block_units(blocks[lost_block][0][1])}
    fec_units = {u for u, _ in _block_units(blocks[fec_block][0][1])}
    assert set(client.missing_units()) == lost_units
    assert client.units_by_fec == fec_units
    partial = decode_units(client.manifest, client.units)
    fates = client.unit_fates(partial.layers_used)
    used = set(client.manifest.sent_layers[: partial.layers_used])
    concealed = {u for u in lost_units if int(client.manifest.unit_layers[u]) in used}
    assert fates["units_by_fec"] == len(fec_units)
    assert fates["units_concealed"] == len(concealed)
    assert fates["units_missing"] == len(lost_units) - len(concealed)
    assert fates["units_direct"] == client.manifest.n_units - len(lost_units) - len(fec_units)
    assert client.counters()["packets_lost"] == len(drop)
    for u, data in client.units.items():  # what arrived is the server's, byte for byte
        assert data == model.units[u].data


def test_forward_only_client_waits_no_longer_than_its_deadline(coded_model):
    container, model = coded_model
    _, _, _, _, drop = _lossy_plan(model)
    _, _, lossy = _forward_only_run(model, drop=drop, n_packets=4)
    closes = [i for i, d in enumerate(lossy) if isinstance(wire.parse_datagram(d), wire.Close)]
    assert closes
    # Every try of the server's CLOSE lost too: only the deadline ends the client's wait.
    net, client, _ = _forward_only_run(
        model, drop=drop | set(range(closes[0], closes[0] + 10)), deadline=3.0, n_packets=4
    )
    assert client.close_reason.startswith("deadline")
    ends = [t for t, e in net.client_events[id(client)] if isinstance(e, StreamClosed)]
    # The deadline, then the client's CLOSE tried three times, 0.3 s doubling.
    assert ends and 3.0 <= ends[-1] <= 3.0 + 0.3 + 0.6 + 1.2 + 1e-9
    assert client.missing_units()


def test_forward_only_sends_the_manifest_again_until_the_client_has_it(coded_model):
    container, model = coded_model
    endpoint, sent = _logged_endpoint(model, adaptive=False, repair=False)
    dropped = []

    def lose(i):
        # The last manifest chunk, its first three times out (the pass has long
        # ended by the third): the server must not close before the client has it.
        packet = wire.parse_datagram(sent[i])
        last = isinstance(packet, wire.ManifestChunk) and packet.index == packet.count - 1
        if last and len(dropped) < 3:
            dropped.append(i)
            return True
        return False

    client = ClientSession("spot", 0.0, connection_id=78, max_datagram=400, deadline=30.0)
    net = Network(endpoint, [client], lose_down=lose)
    net.run(until=60.0)
    assert len(dropped) == 3
    assert client.manifest is not None and client.complete
    (ended,) = _closed_events(net)
    assert ended.rounds == 0
    # No unit went out twice: only the manifest chunk was sent again.
    blocks = _data_blocks(sent)
    for packets in blocks.values():
        assert [p.index for _, p in packets] == list(range(packets[0][1].n_packets))


def test_forward_only_a_lost_one_datagram_manifest_is_asked_for_and_sent_again(grid_model):
    # A grid-only model's manifest is one datagram: lost (twice), the client has no chunk
    # count to list gaps in, so it asks for chunk 0 itself and the server sends it again.
    container, model = grid_model
    endpoint, sent = _logged_endpoint(model, adaptive=False, repair=False)
    dropped = []

    def lose(i):
        if isinstance(wire.parse_datagram(sent[i]), wire.ManifestChunk) and len(dropped) < 2:
            dropped.append(i)
            return True
        return False

    client = ClientSession("spot", 0.0, connection_id=79, max_datagram=1200, deadline=30.0)
    assert len(model.manifest) <= wire.manifest_chunk_size(1200)  # one chunk
    net = Network(endpoint, [client], lose_down=lose)
    net.run(until=60.0)
    assert len(dropped) == 2
    assert client.manifest is not None and client.complete
    partial = decode_units(client.manifest, client.units)
    np.testing.assert_array_equal(
        partial.decoded.vertices, codec.decode_container(container).vertices
    )


def test_forward_only_keeps_the_units_whose_rows_arrived_in_a_block_short_of_w(coded_model):
    container, model = coded_model
    reference = _full_pass(model, n_packets=8)
    blocks = _data_blocks(reference)
    from sgi.transport.streaming import block_plan, surviving_units

    # The first block in which w - 1 rows (below every run's w: the FEC decodes
    # nothing of it) still hold a unit whole: the base layer kept at 0.5 % loss
    # (issue 13) can need more rows for its header than w - 1.
    for number in sorted(blocks):
        first = blocks[number][0][1]
        keep = min(w for _, w in first.runs) - 1
        ids = tuple(range(first.first_unit, first.first_unit + first.unit_count))
        layout = block_plan(model.sizes, ids, first.runs, first.n_packets, len(first.payload))
        rows = np.arange(first.n_packets) < keep
        expected = {u for u, ok in zip(ids, surviving_units(layout, rows), strict=True) if ok}
        if keep >= 1 and expected:
            break
    assert expected
    drop = frozenset(i for i, p in blocks[number] if p.index >= keep)
    net, client, _ = _forward_only_run(model, drop=drop, n_packets=8)
    got = {u for u in client.units if u in ids}
    assert got == expected
    assert not expected & client.units_by_fec  # its own rows, not the FEC


# --------------------------------------------------------------------------- issue 14


@pytest.mark.parametrize("which", ["side", "grid"])
def test_streams_as_the_server_cuts_them_decode_exactly_through_loss(which, side_model, grid_model):
    """Side information in the blocks (or none): a one-datagram manifest, exact decodes."""
    container, model = side_model if which == "side" else grid_model
    reference = codec.decode_container(container)
    assert len(model.manifest) <= wire.manifest_chunk_size(wire.DEFAULT_MAX_DATAGRAM)
    for lose in (None, lambda i: i % 5 == 4, lambda i: i % 7 == 3, lambda i: 6 <= i < 30):
        net, (client,) = _run(model, lose_down=lose, lose_up=lambda i: i == 3)
        assert client.complete and client.state is ClientState.CLOSED
        partial = decode_units(client.manifest, client.units)
        assert partial.exact
        np.testing.assert_array_equal(partial.decoded.vertices, reference.vertices)
        np.testing.assert_array_equal(partial.decoded.faces, reference.faces)
        # Every unit the client holds is the server's, byte for byte.
        assert all(data == model.units[u].data for u, data in client.units.items())
    # The first refinement is the base layer, and with side units it needs them all.
    layers = [e for _, e in net.client_events[id(client)] if isinstance(e, UnitsRecovered)]
    first = next(e for e in layers if e.layers_complete >= 1)
    got = {u for e in layers[: layers.index(first) + 1] for u in e.unit_ids}
    manifest = client.manifest
    assert set(manifest.side_units.tolist()) <= got
    assert set(manifest.layer_units(0).tolist()) <= got


def _layer_steps(net, client) -> list[tuple[float, int]]:
    """``(time, layers complete)`` each time the client's complete layers grew."""
    steps, last = [], 0
    for t, e in net.client_events[id(client)]:
        if isinstance(e, UnitsRecovered) and e.layers_complete > last:
            steps.append((t, e.layers_complete))
            last = e.layers_complete
    return steps


def test_blocks_follow_layers_and_a_lossless_client_gets_source_rows_first(grid_model):
    # Issue 16: the server's default blocks (32 packets) carry a 4 kB model in one
    # block, so a client saw 1-2 refinements; issue 14: parity a lossless client
    # never needed went out before its CLOSE could stop it.
    container, model = grid_model
    endpoint, sent = _logged_endpoint(model, n_packets=32, prior=(0.05, 2.0))
    client = ClientSession("spot", 0.0, connection_id=77, max_datagram=400, deadline=30.0)
    net = Network(endpoint, [client])
    net.run(until=60.0)
    assert client.complete and client.meter.lost == 0
    assert client.counters()["packets_recovered"] == 0
    data = [wire.parse_datagram(d) for d in sent]
    data = [p for p in data if isinstance(p, wire.Data)]
    layers = client.manifest.unit_layers
    for p in data:  # no block spans a layer boundary
        assert len({int(layers[u]) for u in range(p.first_unit, p.first_unit + p.unit_count)}) == 1
        assert p.first_layer == p.last_layer
    # Rows at or past a block's largest w are parity alone: every source row of
    # every block goes before any of them.
    parity = [i for i, p in enumerate(data) if p.index >= max(w for _, w in p.runs)]
    source = [i for i, p in enumerate(data) if p.index < max(w for _, w in p.runs)]
    assert parity and source and max(source) < min(parity)
    # And a layer completes as its own block's rows arrive, one after another.
    steps = _layer_steps(net, client)
    assert [k for _, k in steps] == [1, 2, 3]
    assert steps[0][0] < steps[1][0] < steps[2][0]
    partial = decode_units(client.manifest, client.units)
    np.testing.assert_array_equal(
        partial.decoded.vertices, codec.decode_container(container).vertices
    )


def test_a_lost_packet_of_the_base_layer_is_repaired_before_the_pass_ends(grid_model):
    # Issue 16: repairs waited for the end of the pass, so a layer whose block lost
    # a packet completed only with the last layer.  At 2 kB/s the 4 kB pass takes
    # about two seconds, eight report periods: the client's report names the
    # lost unit (its block had no parity: a lossless prior) and it goes again at once.
    container, model = grid_model
    endpoint, sent = _logged_endpoint(model, rate=2000, prior=(0.0, 1.0), adaptive=False)
    client = ClientSession("spot", 0.0, connection_id=77, max_datagram=400, deadline=30.0)
    first_data = {}

    def lose(i):
        packet = wire.parse_datagram(sent[i])
        if isinstance(packet, wire.Data) and not first_data:
            first_data[i] = packet
            return True
        return False

    net = Network(endpoint, [client], lose_down=lose)
    net.run(until=60.0)
    assert client.complete and client.meter.lost == 1
    (lost,) = first_data.values()
    assert lost.first_layer == 1
    (ended,) = _closed_events(net)
    assert ended.rounds == 0 and ended.early_repairs >= 1  # repaired during the pass
    # The repair goes after the block being sent when the report came (layer 2's,
    # here), so layers 1 and 2 may complete together; but before layer 3.
    steps = _layer_steps(net, client)
    assert len(steps) >= 2 and steps[-1][1] == 3 and steps[0][1] < 3
    packets = [wire.parse_datagram(d) for d in sent]
    last_layer = max(
        i for i, p in enumerate(packets) if isinstance(p, wire.Data) and p.last_layer == 3
    )
    first_repair = next(
        i
        for i, p in enumerate(packets)
        if isinstance(p, wire.Data) and p.block > 0 and p.first_unit == lost.first_unit
    )
    assert first_repair < last_layer
    partial = decode_units(client.manifest, client.units)
    np.testing.assert_array_equal(
        partial.decoded.vertices, codec.decode_container(container).vertices
    )


@pytest.mark.parametrize("window", [2, None])
def test_first_pass_order_is_the_order_a_forward_only_session_sends(
    coded_model, window, monkeypatch
):
    # Issue 18: the sweep's simulation lays its loss pattern over the rows in the
    # wire's order (source first, parity deferred and round robin since issue 14),
    # so first_pass_order must be what a session sends.  Every data packet is lost
    # on the way down: the client never completes, so nothing cuts the pass short.
    from sgi.transport.session import server as server_module

    if window is not None:
        monkeypatch.setattr(server_module, "PARITY_WINDOW", window)
    container, model = coded_model
    endpoint, sent = _logged_endpoint(model, n_packets=4, prior=(0.2, 2.0), adaptive=False)
    client = ClientSession(
        "spot", 0.0, connection_id=77, max_datagram=400, deadline=20.0, repair=False
    )

    def lose(i):
        return isinstance(wire.parse_datagram(sent[i]), wire.Data)

    Network(endpoint, [client], lose_down=lose).run(until=60.0)
    data = [wire.parse_datagram(d) for d in sent]
    data = [p for p in data if isinstance(p, wire.Data)]
    blocks = _data_blocks(sent)
    numbers = sorted(blocks)
    assert numbers == list(range(len(numbers))) and len(numbers) > 2 * (window or 1)
    shapes = []
    for b in numbers:
        first = blocks[b][0][1]
        shapes.append((first.n_packets, max(w for _, w in first.runs)))
    assert any(source < n for n, source in shapes)  # parity to defer
    assert [(p.block, p.index) for p in data] == first_pass_order(
        shapes, window or server_module.PARITY_WINDOW
    )
