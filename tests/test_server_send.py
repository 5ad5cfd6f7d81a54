"""The server's send path: segmentation-offload runs, and datagrams on real sockets."""

from __future__ import annotations

import asyncio
import socket

import pytest

from sgi.server.service import GSO_MAX_BYTES, GSO_MAX_SEGMENTS, DatagramSender, gso_runs

SO_NO_CHECK = getattr(socket, "SO_NO_CHECK", 11)  # Linux: send UDP without a checksum


def _datagrams(sizes: list[int]) -> list[bytes]:
    """Datagrams of these sizes, each numbered in its first two bytes (sizes >= 2)."""
    return [i.to_bytes(2, "big") + bytes([i % 251]) * (n - 2) for i, n in enumerate(sizes)]


def _check_runs(datagrams, runs, max_segments=GSO_MAX_SEGMENTS, max_bytes=GSO_MAX_BYTES):
    assert [d for run in runs for d in run] == list(datagrams)  # all of them, in order
    for run in runs:
        size = len(run[0])
        assert all(len(d) == size for d in run[:-1])  # the kernel cuts at the first's length
        assert len(run[-1]) <= size
        assert len(run) <= max_segments and sum(map(len, run)) <= max_bytes
    # Greedy: a run ends only where the next datagram could not join it.
    for run, following in zip(runs, runs[1:], strict=False):
        size, head = len(run[0]), len(following[0])
        assert (
            len(run[-1]) < size
            or head > size
            or len(run) == max_segments
            or sum(map(len, run)) + head > max_bytes
        )


@pytest.mark.parametrize(
    "sizes, lengths",
    [
        ([1200] * 42 + [930] + [1185] * 32, [43, 32]),  # a session's manifest, then a block
        ([1200] * 100, [54, 46]),  # 54 * 1200 is the most below GSO_MAX_BYTES
        ([100] * 200, [64, 64, 64, 8]),  # UDP_MAX_SEGMENTS
        ([100, 200, 200], [1, 2]),  # a longer datagram starts a run
        ([200, 100, 100], [2, 1]),  # a shorter one ends its run
        ([500], [1]),
        ([], []),
    ],
)
def test_runs_are_what_one_segmented_send_carries(sizes, lengths):
    datagrams = _datagrams(sizes)
    runs = gso_runs(datagrams)
    _check_runs(datagrams, runs)
    assert [len(run) for run in runs] == lengths


def test_runs_of_random_sizes_keep_every_rule():
    import numpy as np

    rng = np.random.default_rng(7)
    for _ in range(200):
        n = int(rng.integers(1, 300))
        sizes = rng.choice(
            [20, 300, 930, 1185, 1200, 9000], size=n, p=[0.05, 0.05, 0.1, 0.35, 0.4, 0.05]
        )
        datagrams = _datagrams([int(s) for s in sizes])
        limit = int(rng.integers(2, 70))
        _check_runs(datagrams, gso_runs(datagrams, limit, 30_000), limit, 30_000)


def _receiver() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(2.0)
    return sock


def _receive(sock: socket.socket, count: int) -> list[bytes]:
    return [sock.recv(65536) for _ in range(count)]


def _sender(no_check: bool = False) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    if no_check:
        sock.setsockopt(socket.SOL_SOCKET, SO_NO_CHECK, 1)
    sock.setblocking(False)
    return sock


GROUPS = [
    [1200] * 42 + [930],  # a manifest
    [1185] * 32,  # a block
    [64],  # a control datagram
    [1185] * 70 + [1000] * 3,
]


@pytest.mark.parametrize("gso", [True, False], ids=["segmented", "one-by-one"])
def test_sender_delivers_every_datagram_in_order(gso):
    receiver, raw = _receiver(), _sender()
    sender = DatagramSender(raw, gso=gso)
    try:
        sent = []
        for sizes in GROUPS:
            group = _datagrams(sizes)
            assert sender.send(group, receiver.getsockname()) == len(group)
            sent += group
        assert _receive(receiver, len(sent)) == sent  # each datagram whole, none merged
        assert sender.gso is gso
        runs = sum(len(gso_runs(_datagrams(sizes))) for sizes in GROUPS)
        assert sender.system_calls == (runs if gso else len(sent))
    finally:
        receiver.close()
        raw.close()


def test_a_socket_the_kernel_will_not_segment_for_falls_back_to_one_by_one():
    # Linux refuses UDP_SEGMENT (EINVAL) on a socket sending without checksums.
    receiver, raw = _receiver(), _sender(no_check=True)
    sender = DatagramSender(raw, gso=True)
    try:
        group = _datagrams([1200] * 10 + [500])
        assert sender.send(group, receiver.getsockname()) == len(group)
        assert not sender.gso
        assert _receive(receiver, len(group)) == group
        assert sender.send(group[:3], receiver.getsockname()) == 3
        assert _receive(receiver, 3) == group[:3]
    finally:
        receiver.close()
        raw.close()


def test_send_all_waits_for_a_full_buffer_and_keeps_the_order(tmp_path):
    """A sender whose peer reads late: Unix datagram sockets block, as UDP's rarely do."""
    address = str(tmp_path / "peer")
    right = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    right.bind(address)
    left = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    left.setblocking(False)
    sender = DatagramSender(left, gso=False)
    group = _datagrams([1000] * 2000)

    async def run():
        loop = asyncio.get_running_loop()
        received = []

        def drain():  # the reader starts late: the sender has to wait for it
            right.setblocking(False)

            def read():
                try:
                    while True:
                        received.append(right.recv(65536))
                except BlockingIOError:
                    pass

            loop.add_reader(right.fileno(), read)

        sending = asyncio.create_task(sender.send_all(group, address))
        await asyncio.sleep(0.2)
        waiting = not sending.done()  # a full queue (max_dgram_qlen datagrams) holds it up
        drain()
        await sending
        await asyncio.sleep(0.1)
        loop.remove_reader(right.fileno())
        assert waiting
        return received

    try:
        assert sender.send(group[:1], address) == 1
        received = asyncio.run(run())
    finally:
        left.close()
        right.close()
    assert received == group[:1] + group
    assert sender.stalled == 0


def test_the_log_line_and_the_summary_say_what_the_stream_cost(tmp_path):
    """Issue 14: total bytes over the layers' and bits per input vertex, server and client."""
    import json

    from stream_helpers import synthetic_container

    from sgi.client.cli import stream_bytes
    from sgi.server.service import session_log_line
    from sgi.transport.session.events import SessionClosed
    from sgi.transport.streaming import Manifest, StreamableModel

    container = synthetic_container(tmp_path, grid_only=True)
    model = StreamableModel.from_container("spot", container)
    # Units hold no COM marker (39 bytes) and no EOC (2) of each codestream.
    layers = sum(len(container.section(f"layer{k}")) for k in (1, 2, 3)) - 3 * (39 + 2)
    assert model.layer_bytes == layers and model.side_bytes == 0
    vertices = container.header["mesh"]["vertices"]
    assert model.input_vertices == vertices == 2562
    event = SessionClosed(1, ("127.0.0.1", 9), "spot", 5000, 7, 0.1, 0.0, 0.0, "complete", 0)
    line = json.loads(session_log_line(event, model))
    assert line["layer_bytes"] == layers and line["side_bytes"] == 0
    assert line["sent_over_layers"] == round(5000 / layers, 4)
    assert line["bits_per_input_vertex"] == round(5000 * 8 / 2562, 3)
    assert "layer_bytes" not in json.loads(session_log_line(event))
    summary = stream_bytes(Manifest.parse(model.manifest), 5000)
    assert summary == {
        "bytes_received": 5000,
        "layer_bytes": layers,
        "bits_per_input_vertex": round(5000 * 8 / 2562, 3),
    }
    assert stream_bytes(None, 40)["layer_bytes"] is None


def test_the_server_asks_the_kernel_for_a_receive_buffer_a_flood_does_not_fill_at_once():
    """Issue 15: the default 208 KiB held a few milliseconds of a flood; clients' datagrams
    were dropped with it while the loop waited for a core."""
    from pathlib import Path

    from sgi.server.service import RECEIVE_BUFFER_BYTES, StreamServer
    from sgi.transport.session.server import ServerEndpoint

    # Linux doubles what it is asked for (bookkeeping), up to twice rmem_max.
    cap = int(Path("/proc/sys/net/core/rmem_max").read_text())
    server = StreamServer(ServerEndpoint({}))

    async def run():
        started = asyncio.get_running_loop().create_future()
        serving = asyncio.create_task(server.serve("127.0.0.1", 0, started))
        await started
        while server.sender is None:
            await asyncio.sleep(0.01)
        size = server.sender.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        server.stop()
        await serving
        return size

    assert asyncio.run(run()) >= 2 * min(RECEIVE_BUFFER_BYTES, cap)
