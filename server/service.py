"""The server's asyncio adapter: one UDP socket around :class:`common.session.ServerEndpoint`.

Everything the protocol decides lives in the endpoint; this module only moves
datagrams between it and an asyncio-dgram socket, sleeps until its timer,
computes the blocks sessions wait for in worker threads (the UEP search and
the Reed-Solomon encode must not stall the other sessions' pacing), and logs
one line per finished session.
"""

from __future__ import annotations

import asyncio
import json
import socket
import sys
from collections.abc import Callable

import asyncio_dgram

from common.session import ServerEndpoint, SessionEnded


def session_log_line(event: SessionEnded) -> str:
    """The one line per session: bytes sent, duration, the client's reported loss."""
    return json.dumps(
        {
            "session": f"{event.connection_id:016x}",
            "client": f"{event.address[0]}:{event.address[1]}",
            "model": event.model,
            "bytes_sent": event.bytes_sent,
            "packets_sent": event.packets_sent,
            "duration_s": round(event.duration, 4),
            "reported_loss": round(event.reported_loss, 5),
            "reported_burst": round(event.reported_burst, 3),
            "repair_rounds": event.rounds,
            "end": event.reason,
        }
    )


class StreamServer:
    """Serve an endpoint on a bound socket until :meth:`stop`.

    ``log`` receives one line per finished session (stderr by default).
    """

    def __init__(self, endpoint: ServerEndpoint, log: Callable[[str], None] | None = None):
        self.endpoint = endpoint
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.address: tuple[str, int] | None = None
        self.sessions_ended: list[SessionEnded] = []
        self._wake = asyncio.Event()
        self._stopping = False
        self._computing: set[tuple] = set()

    async def serve(self, host: str, port: int, started: asyncio.Future | None = None) -> None:
        loop = asyncio.get_running_loop()
        sock = await asyncio_dgram.bind((host, port))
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
            self.endpoint.shutdown(asyncio.get_running_loop().time())
            self._wake.set()

    async def _receive(self, sock, loop) -> None:
        while True:
            try:
                data, addr = await sock.recv()
            except asyncio_dgram.TransportClosed:
                return
            self.endpoint.receive_datagram(data, (addr[0], addr[1]), loop.time())
            self._wake.set()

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
        # descriptor of the same socket (closed with the loop below).
        wrapped = sock.socket
        raw = socket.fromfd(wrapped.fileno(), wrapped.family, wrapped.type)
        raw.setblocking(False)
        try:
            await self._serve_loop(sock, raw, loop)
        finally:
            raw.close()

    async def _serve_loop(self, sock, raw, loop) -> None:
        stop_deadline = None
        timer = self.endpoint.get_timer()
        while True:
            now = loop.time()
            # ``timer`` is the one computed before the last wait: a datagram that
            # arrived since can only have added timers, which the scan below finds
            # (a due one makes the wait zero and is handled on the next turn).
            if timer is not None and timer <= now:
                self.endpoint.handle_timer(now)
            for data, addr in self.endpoint.datagrams_to_send(now):
                # Straight to the non-blocking socket (a third of the per-datagram cost
                # of awaiting asyncio-dgram's send); when the kernel's buffer is full,
                # through asyncio-dgram, which queues it and waits until it drains, so
                # the order is kept.
                try:
                    raw.sendto(data, addr)
                except BlockingIOError:
                    try:
                        await sock.send(data, addr)
                    except (OSError, asyncio_dgram.TransportClosed):
                        pass
                except OSError:
                    pass  # an unreachable client is the session's timeout to notice
            for cache, key in self.endpoint.wanted_blocks():
                self._compute(cache, key)
            while (event := self.endpoint.next_event()) is not None:
                if isinstance(event, SessionEnded):
                    self.sessions_ended.append(event)
                    self.log(session_log_line(event))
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
