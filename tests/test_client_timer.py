"""The client session's timer (issue 15): a due timer, once handled, is never due again at once.

An adapter sleeps until :meth:`ClientSession.get_timer` and then calls
:meth:`handle_timer`; a timer that stays in the past after being handled
makes that loop spin (the request's retransmission time was left armed in
MANIFEST and STREAMING, where nothing retransmits).
"""

from __future__ import annotations

import pytest
from stream_helpers import Network, synthetic_container

from sgi.transport.session.client import ClientSession
from sgi.transport.session.server import ServerConfig, ServerEndpoint
from sgi.transport.session.state import ClientState
from sgi.transport.streaming import StreamableModel

pytestmark = pytest.mark.timeout(600)


class _CheckedClient(ClientSession):
    """A client that records every handled timer left due at or before the time handled."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.stale: list[tuple[float, float, str]] = []

    def handle_timer(self, now: float) -> None:
        super().handle_timer(now)
        due = self.get_timer()
        if due is not None and due <= now:
            self.stale.append((now, due, self.state.name))


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    container = synthetic_container(tmp_path_factory.mktemp("timer"))
    return StreamableModel.from_container("spot", container, side_units=False)


@pytest.mark.parametrize("report_interval", [0.25, 1.0])
@pytest.mark.parametrize("drop", ["none", "every_fifth"])
def test_a_handled_timer_is_never_due_again_at_once(model, drop, report_interval):
    endpoint = ServerEndpoint(
        {"spot": model}, ServerConfig(rate=100_000, n_packets=8, max_datagram=400), b"s" * 32
    )
    client = _CheckedClient(
        "spot",
        0.0,
        connection_id=77,
        max_datagram=400,
        deadline=30.0,
        report_interval=report_interval,
    )
    lose = None if drop == "none" else (lambda i: i % 5 == 3)
    net = Network(endpoint, [client], lose_down=lose)
    net.run(until=60.0)
    assert client.complete and client.state is ClientState.CLOSED
    assert client.stale == []


def _streaming_client(model, report_interval=0.25):
    """A client brought to MANIFEST/STREAMING by hand at t ~ 0, and the server's last datagram."""
    endpoint = ServerEndpoint(
        {"spot": model}, ServerConfig(rate=100_000, n_packets=8, max_datagram=400), b"s" * 32
    )
    client = ClientSession(
        "spot",
        0.0,
        connection_id=78,
        max_datagram=400,
        deadline=60.0,
        report_interval=report_interval,
    )
    addr = ("10.0.0.9", 9)
    now, last = 0.0, None
    for _ in range(2000):
        for data in client.datagrams_to_send(now):
            endpoint.receive_datagram(data, addr, now)
        endpoint.compute_wanted_blocks()
        endpoint.handle_timer(now)
        for data, _ in endpoint.datagrams_to_send(now):
            client.receive_datagram(data, None, now)
            last = data
        if client.state is ClientState.STREAMING:
            break
        now += 0.005
    assert client.state is ClientState.STREAMING
    return client, last


@pytest.mark.parametrize("report_interval", [0.25, 1.0])
def test_streaming_timer_is_the_next_report_or_silence_not_the_echo_retry(model, report_interval):
    """The echo's retry time must not outlive validation (a report interval above the RTO)."""
    client, _ = _streaming_client(model, report_interval)
    due = client.get_timer()
    expected = min(
        client._next_report, client._last_heard + client.silence_timeout, client.deadline_at
    )
    assert due == pytest.approx(expected)


def test_the_silence_timer_is_handled_at_exactly_its_due_time(model):
    """Regression: (a + 10) - a < 10 in floats (a = 31.786...): a due silence went unhandled."""
    client, last = _streaming_client(model)
    heard = 31.7860441517437
    assert (heard + 10.0) - heard < 10.0  # the float case itself
    client.receive_datagram(last, None, heard)  # a duplicate: only the time it was heard counts
    assert client.silence_timeout == 10.0
    resumes = client.resumes
    for _ in range(1000):
        due = client.get_timer()
        client.handle_timer(due)
        client.datagrams_to_send(due)
        assert client.get_timer() is None or client.get_timer() > due, client.state
        if client.resumes > resumes:
            break
    assert client.resumes == resumes + 1


def test_a_cookie_that_expired_on_the_way_is_asked_for_again_not_the_end(model):
    """Soak (issue 15): a lagging server found the echo's cookie expired and the session ended."""
    from sgi.transport import wire

    endpoint = ServerEndpoint(
        {"spot": model}, ServerConfig(rate=100_000, n_packets=8, max_datagram=400), b"s" * 32
    )
    client = ClientSession("spot", 0.0, connection_id=79, max_datagram=400, deadline=60.0)
    net = Network(endpoint, [client])
    addr = net.addresses[id(client)]
    for data in client.datagrams_to_send(0.0):
        endpoint.receive_datagram(data, addr, 0.0)
    (challenge, _), *_ = endpoint.datagrams_to_send(0.0)
    client.receive_datagram(challenge, None, 0.01)
    (echo,) = client.datagrams_to_send(0.01)
    endpoint.receive_datagram(echo, addr, 20.0)  # 20 s on the way: past the 10 s lifetime
    (refusal, _), *_ = endpoint.datagrams_to_send(20.0)
    assert isinstance(wire.parse_datagram(refusal), wire.Error)
    client.receive_datagram(refusal, None, 20.01)
    assert client.state is ClientState.VALIDATING  # it was CLOSED: "server error: invalid cookie"
    net.now = 20.01
    net.run(until=80.0)
    assert client.complete and client.close_reason == "complete"
