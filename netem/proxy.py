"""The lossy-link proxy on real UDP sockets: an asyncio-dgram adapter around the forwarding core.

Clients send to the listening socket; each client address gets its own
upstream socket connected to the server, so the server sees one address per
client and its replies find their way back.  Every decision (drop, hold,
forward, when, expire) is :class:`sgi.transport.forwarding.ForwardingCore`'s; this
module only moves bytes and keeps the timer.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
from typing import Any

import asyncio_dgram

from sgi.errors import ConfigError
from sgi.transport.forwarding import (
    TO_SERVER,
    FlowClosed,
    FlowOpened,
    ForwardingConfig,
    ForwardingCore,
    Outgoing,
)

#: Kernel buffers asked for the listening socket and each upstream socket:
#: enough for a few hundred milliseconds of a fast sender while the event loop
#: is busy elsewhere (the kernel caps them at net.core.rmem_max / wmem_max).
LISTEN_BUFFER_BYTES = 4 * 1024 * 1024
UPSTREAM_BUFFER_BYTES = 1024 * 1024


def _grow_buffers(sock: socket.socket, size: int) -> None:
    for option in (socket.SO_RCVBUF, socket.SO_SNDBUF):
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, option, size)


async def resolve_udp(host: str, port: int) -> tuple:
    """The first UDP socket address of ``host:port``; ConfigError if it has none."""
    loop = asyncio.get_running_loop()
    try:
        infos = await loop.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise ConfigError(f"cannot resolve {host}:{port}: {exc.strerror}") from None
    return infos[0][4]


class LossyProxy:
    """Forward UDP between many clients and one server through a lossy model.

    Parameters
    ----------
    config : ForwardingConfig
        Loss, delay, jitter and rate per direction, flow table bounds, seed.
    listen : (str, int)
        Address clients send to (port 0 picks a free one; see :attr:`listen_address`).
    upstream : (str, int)
        The server.

    Attributes
    ----------
    failed : asyncio.Future
        Set after :meth:`start`; resolves with the exception if forwarding dies
        of a bug (peers' datagrams and socket errors never do that).

    Examples
    --------
    >>> proxy = LossyProxy(config, ("127.0.0.1", 0), ("127.0.0.1", 9000))  # doctest: +SKIP
    >>> await proxy.start(); ...; await proxy.close(); proxy.report()     # doctest: +SKIP
    """

    def __init__(
        self, config: ForwardingConfig, listen: tuple[str, int], upstream: tuple[str, int]
    ) -> None:
        self.core = ForwardingCore(config)
        self._listen_spec = listen
        self._upstream_spec = upstream
        self._upstream: tuple | None = None
        self._listen: Any = None
        self._flows: dict[int, Any] = {}  # flow id -> connected DatagramClient
        self._flow_tasks: dict[int, asyncio.Task] = {}
        self._pending: dict[int, list[bytes]] = {}  # due before the flow's socket was ready
        self._tasks: list[asyncio.Task] = []
        self._wake = asyncio.Event()
        self._timer: asyncio.TimerHandle | None = None
        self._timer_at: float | None = None
        self.send_errors = 0  # datagrams the core forwarded that could not be sent
        self.socket_errors = 0  # ICMP errors reported for earlier datagrams

    @property
    def listen_address(self) -> tuple:
        """The bound ``(host, port)`` clients should send to."""
        return self._listen.sockname

    async def start(self) -> None:
        """Bind, resolve the server and start forwarding."""
        self._loop = asyncio.get_running_loop()
        self._upstream = await resolve_udp(*self._upstream_spec)
        try:
            self._listen = await asyncio_dgram.bind(self._listen_spec)
        except OSError as exc:
            host, port = self._listen_spec
            raise ConfigError(f"cannot listen on {host}:{port}: {exc.strerror}") from None
        _grow_buffers(self._listen.socket, LISTEN_BUFFER_BYTES)
        self.failed = self._loop.create_future()
        self._tasks = [
            self._watched(self._from_clients(), "netem-from-clients"),
            self._watched(self._sender(), "netem-sender"),
        ]

    def _watched(self, coroutine, name: str) -> asyncio.Task:
        """A task whose unexpected death resolves :attr:`failed` instead of passing unnoticed."""
        task = asyncio.create_task(coroutine, name=name)
        task.add_done_callback(self._task_ended)
        return task

    def _task_ended(self, task: asyncio.Task) -> None:
        if task.cancelled() or self.failed.done():
            return
        error = task.exception()
        if error is not None:
            self.failed.set_exception(error)

    async def close(self) -> None:
        """Stop forwarding and close every socket; what is still held is not sent."""
        if getattr(self, "failed", None) is not None and not self.failed.done():
            self.failed.cancel()
        if self._timer is not None:
            self._timer.cancel()
        for task in [*self._tasks, *self._flow_tasks.values()]:
            task.cancel()
        await asyncio.gather(*self._tasks, *self._flow_tasks.values(), return_exceptions=True)
        for stream in self._flows.values():
            stream.close()
        if self._listen is not None:
            self._listen.close()
        self._flows.clear()
        self._flow_tasks.clear()

    def report(self) -> dict[str, Any]:
        """What the core measured, per direction (see :meth:`ForwardingCore.report`)."""
        report = self.core.report()
        report["send_errors"] = self.send_errors
        report["socket_errors"] = self.socket_errors
        return report

    # ------------------------------------------------------------ receive paths

    async def _from_clients(self) -> None:
        while True:
            try:
                data, address = await self._listen.recv()
            except asyncio_dgram.TransportClosed:
                return
            except OSError:  # an ICMP error for an earlier send to some client: not fatal
                self.socket_errors += 1
                continue
            self.core.datagram_from_client(data, address, self._loop.time())
            await self._take_events()
            self._wake.set()

    async def _from_server(self, flow_id: int, stream: Any) -> None:
        while True:
            try:
                data, _ = await stream.recv()
            except asyncio_dgram.TransportClosed:
                return
            except OSError:  # e.g. port unreachable while the server is not up yet
                self.socket_errors += 1
                continue
            self.core.datagram_from_server(data, flow_id, self._loop.time())
            self._wake.set()

    async def _take_events(self) -> None:
        while (event := self.core.next_event()) is not None:
            if isinstance(event, FlowOpened):
                self._pending.setdefault(event.flow, [])
                try:
                    stream = await asyncio_dgram.connect(self._upstream[:2])
                except OSError:
                    self.send_errors += 1
                    self._pending.pop(event.flow, None)
                    continue
                if self.core.flow_address(event.flow) is None:  # expired meanwhile
                    stream.close()
                    self._pending.pop(event.flow, None)
                    continue
                _grow_buffers(stream.socket, UPSTREAM_BUFFER_BYTES)
                self._flows[event.flow] = stream
                self._flow_tasks[event.flow] = self._watched(
                    self._from_server(event.flow, stream), f"netem-flow-{event.flow}"
                )
                for payload in self._pending.pop(event.flow, []):
                    await self._send_to_server(stream, payload)
            elif isinstance(event, FlowClosed):
                task = self._flow_tasks.pop(event.flow, None)
                if task is not None:
                    task.cancel()
                stream = self._flows.pop(event.flow, None)
                if stream is not None:
                    stream.close()

    # ------------------------------------------------------------ send path

    async def _sender(self) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            for out in self.core.datagrams_to_send(self._loop.time()):
                await self._send(out)
            await self._take_events()
            self._arm_timer()

    def _arm_timer(self) -> None:
        when = self.core.get_timer()
        if when is not None and self._timer_at is not None and self._timer_at <= when:
            # An earlier wake-up is armed; it will look again. (The idle expiry
            # moves with every datagram: re-arming each time would be most of the work.)
            return
        if self._timer is not None:
            self._timer.cancel()
        self._timer_at = when
        self._timer = None if when is None else self._loop.call_at(when, self._on_timer)

    def _on_timer(self) -> None:
        self._timer = self._timer_at = None
        self._wake.set()

    async def _send(self, out: Outgoing) -> None:
        if out.direction == TO_SERVER:
            stream = self._flows.get(out.flow)
            if stream is None:
                pending = self._pending.get(out.flow)
                if pending is not None:  # the upstream socket is being made
                    pending.append(out.payload)
                else:  # it could not be made (say, out of file descriptors)
                    self.send_errors += 1
                return
            await self._send_to_server(stream, out.payload)
            return
        if not out.payload:
            self._send_empty(self._listen, out.address)
            return
        await self._send_on(self._listen, self._listen.send, out.payload, out.address)

    async def _send_to_server(self, stream: Any, payload: bytes) -> None:
        if not payload:
            self._send_empty(stream, None)
            return
        await self._send_on(stream, stream.send, payload)

    def _send_empty(self, stream: Any, address: tuple | None) -> None:
        # asyncio's datagram transport silently skips empty datagrams (before
        # Python 3.13); UDP carries them, so they go out on a duplicate of the
        # socket's descriptor.
        try:
            with socket.socket(fileno=os.dup(stream.socket.fileno())) as raw:
                raw.setblocking(False)
                if address is None:
                    raw.send(b"")
                else:
                    raw.sendto(b"", address)
        except OSError:
            self.send_errors += 1

    async def _send_on(self, stream: Any, send, *args) -> None:
        # asyncio-dgram keeps the ICMP errors (say, port unreachable while the
        # server is not up, or at a client that has gone) in one queue for the
        # socket and raises the oldest from the next send, before sending.
        # They concern earlier datagrams: count them and send this one.
        self._discard_socket_errors(stream)
        try:
            await send(*args)
        except (OSError, asyncio_dgram.TransportClosed):
            self.send_errors += 1

    def _discard_socket_errors(self, stream: Any) -> None:
        while True:
            try:
                stream.exception  # noqa: B018 -- raises the oldest queued error, if any
                return
            except OSError:
                self.socket_errors += 1
