"""The server's asyncio adapter: one UDP socket around a ``ServerEndpoint``.

The endpoint (:class:`sgi.transport.session.server.ServerEndpoint`) decides
everything the protocol does; this module only moves datagrams between it
and an asyncio-dgram socket, sleeps until its timer, computes the blocks
sessions wait for in worker threads (the UEP search and the Reed-Solomon
encode must not stall the other sessions' pacing), and logs one line per
closed session.  Closed sessions are counted (:class:`ClosedSessions`), not
kept: a server's memory does not grow with the sessions it has served.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import json
import socket
import struct
import sys
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import asyncio_dgram

from sgi.errors import SGIError
from sgi.transport.session.events import Address, SessionClosed
from sgi.transport.session.server import ServerEndpoint
from sgi.transport.streaming import StreamableModel

#: Linux's UDP generic segmentation offload (4.18 and later): one ``sendmsg`` of
#: equal-sized segments leaves as that many datagrams.
UDP_SEGMENT = getattr(socket, "UDP_SEGMENT", 103)
#: The kernel's limits on one such send: UDP_MAX_SEGMENTS, and the 64 KiB of an IP packet.
GSO_MAX_SEGMENTS = 64
GSO_MAX_BYTES = 65000
#: What a kernel or device without segmentation offload answers.
_NO_GSO = {errno.EIO, errno.EINVAL, errno.EOPNOTSUPP, errno.ENOPROTOOPT, errno.EMSGSIZE}
_SEGMENT_SIZE = struct.Struct("=H")
#: How long a send waits for a full socket buffer to drain before it drops the rest.
SEND_STALL_TIMEOUT = 1.0
#: Datagrams read at once after each one awaited (issue 15's soak).
MAX_DRAIN = 256
#: Kernel receive buffer asked for (capped at net.core.rmem_max): while the
#: loop waits for a core on a loaded host, a flood of small datagrams filled
#: the default 208 KiB in a few milliseconds and the kernel dropped clients'
#: requests and reports with it (issue 15); 4 MiB is a few hundred of them.
RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024


def gso_runs(
    datagrams: Sequence[bytes],
    max_segments: int = GSO_MAX_SEGMENTS,
    max_bytes: int = GSO_MAX_BYTES,
) -> list[list[bytes]]:
    """Split datagrams, in order, into runs one segmentation-offload send can carry.

    In a run every datagram but the last has the first one's length and the
    last is no longer (the kernel cuts at that length); a run has at most
    ``max_segments`` datagrams and ``max_bytes`` bytes.
    """
    runs: list[list[bytes]] = []
    run: list[bytes] = []
    size = total = 0
    is_open = False  # the current run can take another datagram of its size
    for data in datagrams:
        n = len(data)
        if is_open and n <= size and total + n <= max_bytes and len(run) < max_segments:
            run.append(data)
            total += n
            is_open = n == size
        else:
            run = [data]
            runs.append(run)
            size = total = n
            is_open = True
    return runs


class DatagramSender:
    """Datagrams to a non-blocking UDP socket, each peer's group in as few system calls as can be.

    With ``gso`` (the default on Linux), a run of equal-sized datagrams to one
    address is one ``sendmsg`` with ``UDP_SEGMENT``; the first send a kernel or
    device refuses turns it off for good and the datagrams go one ``sendto``
    each, as they do without it.
    """

    def __init__(self, sock: socket.socket, gso: bool | None = None):
        self.sock = sock
        self.gso = sys.platform.startswith("linux") if gso is None else gso
        self.system_calls = 0
        self.stalled = 0  # datagrams dropped after the socket stayed full

    def send(self, datagrams: Sequence[bytes], addr: Address) -> int:
        """Send ``datagrams`` in order; how many left before the socket's buffer filled."""
        sock, sent = self.sock, 0
        if not self.gso:
            for data in datagrams:
                try:
                    sock.sendto(data, addr)
                except BlockingIOError:
                    break
                except OSError:
                    pass  # an unreachable client is its session's timeout to notice
                sent += 1
            self.system_calls += sent
            return sent
        for run in gso_runs(datagrams):
            try:
                if len(run) == 1:
                    sock.sendto(run[0], addr)
                else:
                    option = _SEGMENT_SIZE.pack(len(run[0]))
                    sock.sendmsg(run, [(socket.SOL_UDP, UDP_SEGMENT, option)], 0, addr)
            except BlockingIOError:
                return sent
            except OSError as exc:
                if len(run) > 1 and exc.errno in _NO_GSO:
                    self.gso = False
                    return sent + self.send(datagrams[sent:], addr)
            self.system_calls += 1
            sent += len(run)
        return sent

    async def wait_writable(self, timeout: float) -> bool:
        """Until the socket can take a datagram again (False after ``timeout`` seconds)."""
        loop = asyncio.get_running_loop()
        ready = loop.create_future()
        fd = self.sock.fileno()
        loop.add_writer(fd, lambda: ready.done() or ready.set_result(None))
        try:
            await asyncio.wait_for(ready, timeout)
            return True
        except TimeoutError:
            return False
        finally:
            loop.remove_writer(fd)

    async def send_all(self, datagrams: Sequence[bytes], addr: Address) -> None:
        """:meth:`send`, waiting while the socket's buffer is full (order kept, never forever)."""
        done = self.send(datagrams, addr)
        while done < len(datagrams):
            if not await self.wait_writable(SEND_STALL_TIMEOUT):
                self.stalled += len(datagrams) - done
                return
            done += self.send(datagrams[done:], addr)


def session_log_line(event: SessionClosed, model: StreamableModel | None = None) -> str:
    """The one line per session: bytes sent, duration, the client's reported loss.

    With the ``model`` streamed, also what the bytes bought (issue 14): its
    layer bytes, every byte sent over them (manifest and all datagrams, the
    FEC's parity included) and bits per vertex of the mesh it was coded from.
    """
    line = {
        "session": f"{event.connection_id:016x}",
        "client": f"{event.address[0]}:{event.address[1]}",
        "model": event.model,
        "bytes_sent": event.bytes_sent,
        "packets_sent": event.packets_sent,
        "duration_s": round(event.duration, 4),
        "reported_loss": round(event.reported_loss, 5),
        "reported_burst": round(event.reported_burst, 3),
        "repair_rounds": event.rounds,
        "early_repairs": event.early_repairs,
        "end": event.reason,
    }
    if model is not None:
        line["layer_bytes"] = model.layer_bytes
        line["side_bytes"] = model.side_bytes
        line["sent_over_layers"] = round(event.bytes_sent / max(model.layer_bytes, 1), 4)
        vertices = model.input_vertices
        if vertices:
            line["bits_per_input_vertex"] = round(event.bytes_sent * 8 / vertices, 3)
    return json.dumps(line)


@dataclass
class ClosedSessions:
    """What the sessions closed so far add up to: counts, bytes, and why they closed.

    ``reasons`` counts the closing words (a small set: ``"complete"``,
    ``"idle timeout"``, ``"no progress"``, the peer's CLOSE reasons, ...).
    """

    count: int = 0
    bytes_sent: int = 0
    packets_sent: int = 0
    reasons: Counter = field(default_factory=Counter)

    def add(self, event: SessionClosed) -> None:
        self.count += 1
        self.bytes_sent += event.bytes_sent
        self.packets_sent += event.packets_sent
        self.reasons[event.reason] += 1


class StreamServer:
    """Serve an endpoint on a bound socket until :meth:`stop`.

    ``log`` receives one line per closed session (stderr by default).
    """

    def __init__(
        self,
        endpoint: ServerEndpoint,
        log: Callable[[str], None] | None = None,
        gso: bool | None = None,
    ):
        self.endpoint = endpoint
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.address: tuple[str, int] | None = None
        self.closed = ClosedSessions()
        self.sender: DatagramSender | None = None
        self._gso = gso
        self._wake = asyncio.Event()
        self._stopping = False
        self._computing: set[tuple] = set()

    async def serve(
        self,
        host: str,
        port: int,
        started: asyncio.Future | None = None,
        reuse_port: bool = False,
    ) -> None:
        """Bind ``host:port``, set ``started`` to the bound address, serve until :meth:`stop`.

        ``reuse_port``: bind with ``SO_REUSEPORT``, beside other workers on the same
        port (the kernel sends each client's datagrams, by their addresses, to one).

        A bind that fails (the port in use, an address not local, a name that
        does not resolve) raises :class:`~sgi.errors.SGIError`, with
        ``started`` left unset: wait for this coroutine as well as for it.
        """
        loop = asyncio.get_running_loop()
        try:
            sock = await asyncio_dgram.bind((host, port), reuse_port=reuse_port or None)
        except OSError as exc:
            reason = exc.strerror or str(exc)
            raise SGIError(f"cannot listen on {host}:{port}: {reason}") from None
        with contextlib.suppress(OSError):
            sock.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        self.address = sock.sockname[:2]
        if started is not None and not started.done():
            started.set_result(self.address)
        receiver = asyncio.create_task(self._receive(sock, loop))
        try:
            await self._run(sock, loop)
        finally:
            receiver.cancel()
            sock.close()

    def stop(self) -> None:
        """Graceful: every session is closed (CLOSE sent), then the loop ends."""
        if not self._stopping:
            self._stopping = True
            self.endpoint.close(asyncio.get_running_loop().time())
            self._wake.set()

    async def _receive(self, sock, loop) -> None:
        # asyncio reads one datagram per turn of the loop, and a turn that
        # sends for 50 sessions is long: requests queued behind thousands of
        # reports went unanswered for the client's whole handshake ("no answer
        # from the server" in the soak, issue 15).  So each datagram awaited
        # is followed by whatever else has arrived, read from a duplicate
        # descriptor of the socket without waiting.
        wrapped = sock.socket
        raw = socket.fromfd(wrapped.fileno(), wrapped.family, wrapped.type)
        raw.setblocking(False)
        try:
            while True:
                try:
                    data, addr = await sock.recv()
                except asyncio_dgram.TransportClosed:
                    return
                self.endpoint.receive_datagram(data, (addr[0], addr[1]), loop.time())
                for _ in range(MAX_DRAIN):
                    try:
                        data, addr = raw.recvfrom(65536)
                    except OSError:  # nothing more now (or an error the next await sees)
                        break
                    self.endpoint.receive_datagram(data, (addr[0], addr[1]), loop.time())
                self._wake.set()
        finally:
            raw.close()

    def _compute(self, cache, key) -> None:
        ident = (id(cache), key)
        if ident in self._computing:
            return
        self._computing.add(ident)

        async def work():
            try:
                await asyncio.to_thread(cache.compute, key)
            finally:
                self._computing.discard(ident)
                self._wake.set()

        asyncio.create_task(work())

    async def _run(self, sock, loop) -> None:
        # asyncio hands out only a wrapper without I/O methods: send on a duplicate
        # descriptor of the same socket (closed with the loop below).  The
        # asyncio-dgram socket only receives, so nothing it queues can overtake.
        wrapped = sock.socket
        raw = socket.fromfd(wrapped.fileno(), wrapped.family, wrapped.type)
        raw.setblocking(False)
        self.sender = DatagramSender(raw, self._gso)
        try:
            await self._serve_loop(self.sender, loop)
        finally:
            raw.close()

    async def _serve_loop(self, sender: DatagramSender, loop) -> None:
        stop_deadline = None
        timer = self.endpoint.get_timer()
        while True:
            now = loop.time()
            # ``timer`` is the one computed before the last wait: a datagram that
            # arrived since can only have added timers, which the scan below finds
            # (a due one makes the wait zero and is handled on the next turn).
            if timer is not None and timer <= now:
                self.endpoint.handle_timer(now)
            for datagrams, addr in self.endpoint.batches_to_send(now):
                # Straight to the non-blocking socket, a session's datagrams in one
                # call where the kernel segments them (a fifth of the cost of one
                # sendto each, itself a third of awaiting asyncio-dgram's send).
                done = sender.send(datagrams, addr)
                if done < len(datagrams):  # the socket's buffer is full: wait, in order
                    await sender.send_all(datagrams[done:], addr)
            for cache, key in self.endpoint.wanted_blocks():
                self._compute(cache, key)
            while (event := self.endpoint.next_event()) is not None:
                if isinstance(event, SessionClosed):
                    self.closed.add(event)
                    served = self.endpoint.models.get(event.model)
                    self.log(session_log_line(event, getattr(served, "model", None)))
            if self._stopping:
                stop_deadline = stop_deadline or now + 2.0
                if not self.endpoint.sessions or now >= stop_deadline:
                    return
            timer = self.endpoint.get_timer()
            delay = None if timer is None else max(0.0, timer - loop.time())
            if self._stopping:
                delay = min(delay if delay is not None else 0.1, 0.1)
            self._wake.clear()
            if delay == 0.0:
                await asyncio.sleep(0)
                continue
            try:
                await asyncio.wait_for(self._wake.wait(), delay)
            except TimeoutError:
                pass
