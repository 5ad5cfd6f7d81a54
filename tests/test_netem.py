"""The lossy proxy on real loopback sockets: what it measures, what it forwards, its CLI."""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import subprocess
import sys

import asyncio_dgram
import numpy as np
import pytest
from loss_statistics import batch_means_standard_errors, loss_rate_standard_error, mean_burst

from sgi.netem.proxy import LossyProxy
from sgi.transport.channel import GilbertElliott
from sgi.transport.forwarding import TO_CLIENT, TO_SERVER, ForwardingConfig, LinkModel

#: Sockets and subprocesses: never let one hang the suite.
pytestmark = pytest.mark.timeout(180)

LOOPBACK = ("127.0.0.1", 0)
#: What ``--loss 0.05 --burst 2`` asks for.
CHANNEL = GilbertElliott.from_loss_and_burst(0.05, 2.0)


async def until(condition, timeout=20.0):
    """Poll ``condition()`` on the event loop; fail the test if it never holds."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not condition():
        if loop.time() > deadline:
            raise AssertionError("condition not reached: the proxy stalled")
        await asyncio.sleep(0.001)


class EchoServer:
    """A UDP server that records what it gets and sends every datagram back."""

    def __init__(self, echo: bool = True):
        self.echo = echo
        self.received: list[tuple[bytes, tuple]] = []

    async def start(self):
        self.stream = await asyncio_dgram.bind(LOOPBACK)
        # The test's own loop also sends: a big buffer keeps the kernel from dropping.
        self.stream.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.task = asyncio.create_task(self._serve())
        return self.stream.sockname

    async def _serve(self):
        while True:
            data, address = await self.stream.recv()
            self.received.append((data, address))
            if self.echo:
                await self.stream.send(data, address)

    def close(self):
        self.task.cancel()
        self.stream.close()


def payload(i: int, rng: np.random.Generator) -> bytes:
    """A sequence number, then random bytes of a random length (the byte-identity check)."""
    return i.to_bytes(4, "big") + rng.bytes(int(rng.integers(0, 1196)))


def sequence(data: bytes) -> int:
    return int.from_bytes(data[:4], "big")


def check_against_model(lost: np.ndarray, channel: GilbertElliott) -> dict:
    """Measured loss rate and mean burst within 4 standard errors of the model."""
    n = len(lost)
    se_loss = loss_rate_standard_error(channel, n)
    _, se_burst = batch_means_standard_errors(lost)
    measured = {"loss_rate": lost.mean(), "mean_burst": mean_burst(lost)}
    assert abs(measured["loss_rate"] - channel.loss_rate) < 4 * se_loss, (measured, se_loss)
    assert abs(measured["mean_burst"] - channel.mean_burst_length) < 4 * se_burst, (
        measured,
        se_burst,
    )
    return measured


@pytest.mark.timeout(120)
def test_twenty_thousand_datagrams_both_ways_match_the_model_and_arrive_intact():
    n, window = 20_000, 100
    config = ForwardingConfig(
        to_server=LinkModel(channel=CHANNEL), to_client=LinkModel(channel=CHANNEL), seed=1
    )

    async def scenario():
        server = EchoServer()
        upstream = await server.start()
        proxy = LossyProxy(config, LOOPBACK, upstream)
        await proxy.start()
        client = await asyncio_dgram.connect(proxy.listen_address)
        echoed = []

        async def receive():
            while True:
                echoed.append((await client.recv())[0])

        receiver = asyncio.create_task(receive())
        rng = np.random.default_rng(7)
        sent = [payload(i, rng) for i in range(n)]
        stats = proxy.core.stats
        try:
            # Send a window, then wait until every datagram of it has been
            # decided and everything forwarded has arrived: the kernel's socket
            # buffers never overflow, so every loss is the channel's.
            for start in range(0, n, window):
                for data in sent[start : start + window]:
                    await client.send(data)
                await until(
                    lambda s=start: (
                        stats[TO_SERVER].packets == s + window
                        and len(server.received) == stats[TO_SERVER].forwarded
                        and stats[TO_CLIENT].packets == stats[TO_SERVER].forwarded
                        and len(echoed) == stats[TO_CLIENT].forwarded
                    )
                )
            assert not proxy.failed.done()  # no forwarding task died
        finally:
            receiver.cancel()
            client.close()
            await proxy.close()
            server.close()
        return sent, server.received, echoed, proxy.report()

    sent, at_server, at_client, report = asyncio.run(scenario())
    at_server_data = [data for data, _ in at_server]
    kept_up = np.zeros(n, dtype=bool)
    kept_up[[sequence(d) for d in at_server_data]] = True
    # Byte-identical and in order, both ways.
    assert at_server_data == [sent[i] for i in np.flatnonzero(kept_up)]
    order_down = [sequence(d) for d in at_client]
    assert at_client == [sent[i] for i in order_down] and order_down == sorted(order_down)
    assert len({address for _, address in at_server}) == 1  # one upstream socket for one client
    # The losses the endpoints see are the ones the proxy reports.
    lost_up = ~kept_up
    kept_down = np.isin(np.flatnonzero(kept_up), order_down)
    lost_down = ~kept_down
    assert report[TO_SERVER]["lost"] == lost_up.sum() and report[TO_SERVER]["overflow"] == 0
    assert report[TO_CLIENT]["lost"] == lost_down.sum() and report[TO_CLIENT]["overflow"] == 0
    assert report[TO_SERVER]["mean_burst"] == pytest.approx(mean_burst(lost_up))
    assert report[TO_CLIENT]["mean_burst"] == pytest.approx(mean_burst(lost_down))
    check_against_model(lost_up, CHANNEL)
    check_against_model(lost_down, CHANNEL)
    assert report["send_errors"] == 0


def test_many_clients_each_get_their_own_upstream_socket_and_their_own_replies():
    async def scenario():
        server = EchoServer()
        upstream = await server.start()
        proxy = LossyProxy(ForwardingConfig(), LOOPBACK, upstream)
        await proxy.start()
        clients = [await asyncio_dgram.connect(proxy.listen_address) for _ in range(8)]
        for round_ in range(5):
            for c, client in enumerate(clients):
                await client.send(bytes([c, round_]) * 50)
        replies = [[(await client.recv())[0] for _ in range(5)] for client in clients]
        report = proxy.report()
        for client in clients:
            client.close()
        assert not proxy.failed.done()  # no forwarding task died
        await proxy.close()
        server.close()
        return server.received, replies, report

    at_server, replies, report = asyncio.run(scenario())
    for c, got in enumerate(replies):
        assert got == [bytes([c, r]) * 50 for r in range(5)]
    by_address = {}
    for data, address in at_server:
        by_address.setdefault(address, set()).add(data[0])
    assert len(by_address) == 8 and all(len(ids) == 1 for ids in by_address.values())
    assert report["flows"]["open"] == 8 and report[TO_CLIENT]["forwarded"] == 40


def test_full_queue_drops_are_overflow_not_loss():
    # 100 bytes/s: the first datagram takes the bucket, 5 wait, the other 14 overflow.
    config = ForwardingConfig(to_server=LinkModel(rate=800.0, bucket=1000, limit=5))

    async def scenario():
        server = EchoServer()
        upstream = await server.start()
        proxy = LossyProxy(config, LOOPBACK, upstream)
        await proxy.start()
        client = await asyncio_dgram.connect(proxy.listen_address)
        for i in range(20):
            await client.send(i.to_bytes(4, "big") + bytes(996))
        await until(lambda: proxy.core.stats[TO_SERVER].packets == 20 and server.received)
        report = proxy.report()
        client.close()
        assert not proxy.failed.done()  # no forwarding task died
        await proxy.close()
        server.close()
        return server.received, report

    at_server, report = asyncio.run(scenario())
    up = report[TO_SERVER]
    assert (up["forwarded"], up["overflow"], up["lost"], report["held_bytes"]) == (1, 14, 0, 5000)
    assert [sequence(d) for d, _ in at_server] == [0]


def test_idle_flows_expire_and_the_client_comes_back_as_a_new_flow():
    config = ForwardingConfig(idle_timeout=0.05)

    async def scenario():
        server = EchoServer()
        upstream = await server.start()
        proxy = LossyProxy(config, LOOPBACK, upstream)
        await proxy.start()
        client = await asyncio_dgram.connect(proxy.listen_address)
        await client.send(b"first")
        await client.recv()
        await until(lambda: proxy.core.flows_closed == 1)
        await client.send(b"second")
        reply = (await client.recv())[0]
        report = proxy.report()
        client.close()
        assert not proxy.failed.done()  # no forwarding task died
        await proxy.close()
        server.close()
        return reply, server.received, report

    reply, at_server, report = asyncio.run(scenario())
    assert reply == b"second"
    assert report["flows"]["opened"] == 2
    assert at_server[0][1] != at_server[1][1]  # a fresh upstream socket


# ---------------------------------------------------------------- the command line


def netem_command(*args):
    return [sys.executable, "-m", "sgi.netem.cli", *args]


@pytest.mark.timeout(60)
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_cli_forwards_prints_stats_and_final_json_on_signal(signum):
    n = 3000

    async def scenario():
        server = EchoServer(echo=False)
        host, port = await server.start()
        proc = await asyncio.create_subprocess_exec(
            *netem_command(
                "--listen",
                "127.0.0.1:0",
                "--upstream",
                f"{host}:{port}",
                "--gemodel",
                "2",
                "40",
                "100",
                "0",
                "--loss-direction",
                "to-server",
                "--seed",
                "3",
                "--stats-every",
                "0.05",
            ),
            stdout=subprocess.PIPE,
        )
        listening = json.loads(await proc.stdout.readline())
        proxy_host, proxy_port = listening["listen"].rsplit(":", 1)
        client = await asyncio_dgram.connect((proxy_host, int(proxy_port)))
        stats_lines = []
        while not stats_lines:  # the periodic statistics come while idle too
            stats_lines.append(json.loads(await proc.stdout.readline()))
        for i in range(n):
            await client.send(i.to_bytes(4, "big"))
            if i % 50 == 49:  # gently: the kernel must not drop at the proxy's socket
                await asyncio.sleep(0.002)
        # Stop once the periodic statistics show every datagram decided (a busy
        # machine may keep the proxy behind the sender for a while).
        while True:
            line = json.loads(await asyncio.wait_for(proc.stdout.readline(), 30))
            stats_lines.append(line)
            if line[TO_SERVER]["packets"] == n:
                break
        await until(lambda: len(server.received) == stats_lines[-1][TO_SERVER]["forwarded"])
        proc.send_signal(signum)
        rest = (await proc.stdout.read()).decode().splitlines()
        code = await proc.wait()
        client.close()
        server.close()
        return listening, stats_lines, [json.loads(line) for line in rest], code, server.received

    listening, first_stats, rest, code, at_server = asyncio.run(scenario())
    assert code == 0 and listening["event"] == "listening" and listening["seed"] == 3
    assert first_stats[0]["event"] == "stats"
    final = rest[-1]
    assert final["event"] == "final" and all(r["event"] == "stats" for r in rest[:-1])
    up, down = final[TO_SERVER], final[TO_CLIENT]
    channel = GilbertElliott.from_netem(2, 40, 100, 0)
    assert up["model"]["loss_rate"] == pytest.approx(channel.loss_rate)
    assert up["model"]["mean_burst"] == pytest.approx(2.5)
    assert down["model"]["loss_rate"] == 0.0 and down["packets"] == 0
    assert up["packets"] == n and up["forwarded"] == len(at_server)
    kept = np.zeros(n, dtype=bool)
    kept[[sequence(d) for d, _ in at_server]] = True
    assert up["lost"] == (~kept).sum() and up["mean_burst"] == pytest.approx(mean_burst(~kept))
    check_against_model(~kept, channel)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--loss", "1.5"], "probability"),
        (["--loss", "0.05", "--burst", "0.5"], "mean burst length 0.5"),
        (["--burst", "2"], "--burst needs a --loss"),
        (["--gemodel", "1", "2", "3", "4", "5"], "at most 4"),
        (["--gemodel", "150"], "must be in [0, 1]"),
        (["--loss", "0.05", "--gemodel", "1"], "not allowed with"),
        (["--delay", "fast"], "not a duration"),
        # tc reads a bare delay as microseconds (issue 16): refused, not read as seconds.
        (["--delay", "20"], "'20' is 20us to tc, 20s elsewhere"),
        (["--jitter", "5"], "a link delay needs its unit"),
        (["--rate", "2Mbitz"], "not a bit rate"),
        (["--limit", "0"], "at least 1 datagram"),
    ],
)
def test_cli_refuses_bad_input_with_one_line_and_status_2(args, message):
    proc = subprocess.run(
        netem_command("--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:9", *args),
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    # One error line (argparse's usage before it, for what argparse itself refuses).
    error = proc.stderr.strip().splitlines()[-1]
    assert error.startswith("sgi-netem: error: ") and message in error


def test_cli_refuses_an_address_it_cannot_listen_on():
    proc = subprocess.run(
        netem_command("--listen", "192.0.2.1:9999", "--upstream", "127.0.0.1:9"),
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip() == "sgi-netem: error: cannot listen on 192.0.2.1:9999: " + (
        "Cannot assign requested address"
    )


def test_a_full_flow_table_refuses_newcomers_and_odd_sizes_pass_intact():
    config = ForwardingConfig(max_flows=3)

    async def scenario():
        loop = asyncio.get_running_loop()
        server = EchoServer()
        upstream = await server.start()
        proxy = LossyProxy(config, LOOPBACK, upstream)
        await proxy.start()
        # A plain socket first: asyncio's transports will not send an empty datagram.
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        raw.setblocking(False)
        raw.connect(proxy.listen_address)
        others = [await asyncio_dgram.connect(proxy.listen_address) for _ in range(5)]
        raw.send(b"hello")
        await until(lambda: proxy.core.flow_count == 1)
        for client in others:
            await client.send(b"hello")
        await until(lambda: proxy.core.stats[TO_SERVER].packets == 6)
        # The admitted ones keep working, with empty and maximal UDP payloads.
        for size in (0, 1, 65507):
            raw.send(bytes([7]) * size)
        await until(lambda: len(server.received) == 6)
        # (The echo server's empty reply is skipped by its asyncio transport.)
        replies = [await asyncio.wait_for(loop.sock_recv(raw, 70000), 20) for _ in range(3)]
        report = proxy.report()
        raw.close()
        for client in others:
            client.close()
        assert not proxy.failed.done()  # no forwarding task died
        await proxy.close()
        server.close()
        return server.received, replies, report

    at_server, replies, report = asyncio.run(scenario())
    first_address = at_server[0][1]
    assert [d for d, a in at_server if a == first_address] == [
        b"hello",
        b"",
        b"\x07",
        b"\x07" * 65507,
    ]
    assert replies == [b"hello", b"\x07", b"\x07" * 65507]
    assert report["flows"]["open"] == 3 and report[TO_SERVER]["refused"] == 3
    assert report[TO_SERVER]["loss_rate"] == 0.0  # refusals are not channel losses
    assert report["send_errors"] == 0


def test_cli_help_names_the_netem_convention():
    proc = subprocess.run(netem_command("--help"), capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0 and proc.stdout.startswith("usage: sgi-netem")
    assert "--gemodel" in proc.stdout and "--stats-every" in proc.stdout


def test_a_server_that_is_not_up_yet_costs_nothing_but_those_datagrams():
    async def scenario():
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(LOOPBACK)
        upstream = probe.getsockname()
        probe.close()  # nothing listens there now: the kernel answers port unreachable
        proxy = LossyProxy(ForwardingConfig(), LOOPBACK, upstream)
        await proxy.start()
        client = await asyncio_dgram.connect(proxy.listen_address)
        for i in range(50):
            await client.send(b"early %d" % i)
        await until(lambda: proxy.core.stats[TO_SERVER].forwarded == 50)
        await asyncio.sleep(0.05)  # let the ICMP errors come back
        server = EchoServer()
        server.stream = await asyncio_dgram.bind(upstream)
        server.task = asyncio.create_task(server._serve())
        await client.send(b"late")
        reply = (await asyncio.wait_for(client.recv(), 20))[0]
        report = proxy.report()
        client.close()
        assert not proxy.failed.done()  # no forwarding task died
        await proxy.close()
        server.close()
        return reply, server.received, report

    reply, at_server, report = asyncio.run(scenario())
    assert reply == b"late" and [d for d, _ in at_server] == [b"late"]
    assert report[TO_SERVER]["forwarded"] == 51 and report["flows"]["open"] == 1
    assert report["send_errors"] == 0 and report["socket_errors"] > 0  # port unreachable


def test_ipv6_clients_and_server():
    if not socket.has_ipv6:
        pytest.skip("no IPv6")
    try:
        socket.socket(socket.AF_INET6, socket.SOCK_DGRAM).bind(("::1", 0))
    except OSError:
        pytest.skip("no IPv6 loopback")

    async def scenario():
        server = EchoServer()
        server.stream = await asyncio_dgram.bind(("::1", 0))
        server.task = asyncio.create_task(server._serve())
        host, port = server.stream.sockname[:2]
        proxy = LossyProxy(ForwardingConfig(), ("::1", 0), (host, port))
        await proxy.start()
        client = await asyncio_dgram.connect(proxy.listen_address[:2])
        await client.send(b"over six")
        reply = (await asyncio.wait_for(client.recv(), 20))[0]
        client.close()
        assert not proxy.failed.done()  # no forwarding task died
        await proxy.close()
        server.close()
        return reply

    assert asyncio.run(scenario()) == b"over six"


# ---------------------------------------------------------------- the fan-out relay (issue 18)


def test_fanout_relay_over_udp_copies_one_stream_through_each_receivers_channel():
    # A scripted server on a real socket: it challenges the one request the relay
    # sends, takes the one echo, then sends n numbered datagrams of its session.
    # Each receiver gets them under its own connection id, through its own channel.
    from sgi.netem.fanout import FanoutProxy
    from sgi.transport import wire
    from sgi.transport.fanout import FanoutConfig

    n = 3000
    channel = GilbertElliott.from_loss_and_burst(0.2, 2.0)

    async def scenario():
        server = EchoServer(echo=False)
        host, port = await server.start()
        proxy = FanoutProxy(FanoutConfig((None, channel), seed=4), LOOPBACK, (host, port))
        await proxy.start()
        receivers = [await asyncio_dgram.connect(a[:2]) for a in proxy.listen_addresses]
        cids = [11, 22]
        for cid, r in zip(cids, receivers, strict=True):
            await r.send(bytes(wire.Request.padded(cid, "m", 1200, 1200, repair=False)))
        await until(lambda: len(server.received) == 1)
        request, relay = server.received[0]
        assert wire.parse_datagram(request).connection_id == 11  # the leader's, as it came
        await server.stream.send(bytes(wire.Challenge(11, b"c" * 20)), relay)
        arrived = [0, 0]  # every datagram each receiver got
        for i, (cid, r) in enumerate(zip(cids, receivers, strict=True)):
            while True:  # receiver 1's copy may be lost: the relay sends it again
                data, _ = await asyncio.wait_for(r.recv(), 5)
                arrived[i] += 1
                if isinstance(wire.parse_datagram(data), wire.Challenge):
                    break
            assert wire.parse_datagram(data) == wire.Challenge(cid, b"c" * 20)
            await r.send(bytes(wire.Echo(cid, b"c" * 20, "m", 1200, False)))
        await until(lambda: len(server.received) == 2)
        assert wire.parse_datagram(server.received[1][0]) == wire.Echo(
            11, b"c" * 20, "m", 1200, False
        )
        got = [[], []]

        async def take(i):
            while True:
                packet = wire.parse_datagram((await receivers[i].recv())[0])
                arrived[i] += 1
                if isinstance(packet, wire.ManifestChunk):
                    assert packet.connection_id == cids[i]
                    got[i].append(packet.sequence)

        readers = [asyncio.create_task(take(i)) for i in range(2)]
        for s in range(n):
            chunk = wire.ManifestChunk(11, 0, 1, 100, bytes(100), sequence=s)
            await server.stream.send(bytes(chunk), relay)
            if s % 10 == 9:  # gently: the kernel must not drop at the relay's socket
                await asyncio.sleep(0.002)

        def everything_arrived():
            report = proxy.report()
            forwarded = [r["to_receiver"]["forwarded"] for r in report["receivers"]]
            taken = report["upstream"]["to_client"]["packets"] == n + 1
            return taken and arrived == forwarded

        await until(everything_arrived)
        for task in readers:
            task.cancel()
        # Both close: the relay acknowledges each, then closes upstream under the leader's id.
        for cid, r in zip(cids, receivers, strict=True):
            await r.send(bytes(wire.Close(cid, wire.CloseReason.DEADLINE, "deadline")))
        await until(lambda: len(server.received) == 3)
        closed = wire.parse_datagram(server.received[2][0])
        report = proxy.report()
        await proxy.close()
        server.close()
        for r in receivers:
            r.close()
        return got, closed, report

    got, closed, report = asyncio.run(scenario())
    assert sorted(got[0]) == list(range(n))  # the lossless receiver: every copy
    kept = np.zeros(n, bool)
    kept[got[1]] = True
    down = report["receivers"][1]["to_receiver"]
    assert down["forwarded"] == down["packets"] - down["lost"]
    check_against_model(~kept, channel)
    assert isinstance(closed, wire.Close) and closed.connection_id == 11
    assert report["streams"] == {"started": 1, "ended": 1, "open": False}
    assert report["upstream"]["to_client"]["packets"] == n + 1


def test_cli_fanout_lists_a_port_per_receiver_and_reports_each():
    proc = subprocess.Popen(
        netem_command(
            "--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:9", "--receivers", "0,0.2"
        ),
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        listening = json.loads(proc.stdout.readline())
        proc.send_signal(signal.SIGTERM)
        final = json.loads(proc.stdout.readline())
        assert proc.wait(30) == 0
    finally:
        proc.kill()
    assert listening["receivers"] == 2 and len(set(listening["listen"])) == 2
    assert [r["model"]["loss_rate"] for r in final["receivers"]] == pytest.approx([0.0, 0.2])
    assert final["streams"]["started"] == 0


@pytest.mark.parametrize(
    "args, message",
    [
        (["--receivers", "0.1,x"], "loss rates like"),
        (["--receivers", "0.1,1.2"], "in [0, 1)"),
        (["--receivers", "0.1", "--delay", "10ms"], "--delay does not go with --receivers"),
        (["--receivers", "0.1", "--loss", "0.1"], "--loss does not go with --receivers"),
        (["--receivers", "0.1", "--loss-direction", "to-server"], "to-client"),
    ],
)
def test_cli_fanout_refuses_what_it_does_not_do(args, message):
    proc = subprocess.run(
        netem_command("--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:9", *args),
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    (error,) = proc.stderr.strip().splitlines()
    assert error.startswith("sgi-netem: error: ") and message in error
