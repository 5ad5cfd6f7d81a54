"""The fan-out relay on real UDP sockets: an asyncio-dgram adapter around the fan-out core.

Receiver ``i`` sends to the relay's listening socket ``i`` (one port per
receiver, so each port is one channel); the relay holds one socket connected
to the server, so the server sees one client.  Every decision (who joins,
what goes upstream, which copy is lost) is
:class:`sgi.transport.fanout.FanoutCore`'s; this module only moves bytes and
keeps the timer.
"""

from __future__ import annotations

import asyncio
from typing import Any

import asyncio_dgram

from sgi.errors import ConfigError
from sgi.netem.proxy import LISTEN_BUFFER_BYTES, UPSTREAM_BUFFER_BYTES, _grow_buffers, resolve_udp
from sgi.transport.fanout import FanoutConfig, FanoutCore
from sgi.transport.forwarding import TO_SERVER


class FanoutProxy:
    """One stream from ``upstream`` copied to a receiver per listening port.

    Parameters
    ----------
    config : FanoutConfig
        One channel per receiver (port), join wait, idle timeout, seed.
    listen : (str, int)
        Host and first port: receiver ``i`` listens on ``port + i`` (port 0: a
        free port each; see :attr:`listen_addresses`).
    upstream : (str, int)
        The server.

    Attributes
    ----------
    failed : asyncio.Future
        Set after :meth:`start`; resolves with the exception if relaying dies of
        a bug (peers' datagrams and socket errors never do that).
    """

    def __init__(
        self, config: FanoutConfig, listen: tuple[str, int], upstream: tuple[str, int]
    ) -> None:
        self.core = FanoutCore(config)
        self._listen_spec = listen
        self._upstream_spec = upstream
        self._ports: list[Any] = []
        self._server: Any = None
        self._tasks: list[asyncio.Task] = []
        self._wake = asyncio.Event()
        self._timer: asyncio.TimerHandle | None = None
        self.send_errors = 0
        self.socket_errors = 0

    @property
    def listen_addresses(self) -> list[tuple]:
        """The bound ``(host, port)`` of each receiver, in port order."""
        return [p.sockname for p in self._ports]

    async def start(self) -> None:
        """Bind every port, connect to the server and start relaying."""
        self._loop = asyncio.get_running_loop()
        upstream = await resolve_udp(*self._upstream_spec)
        host, first = self._listen_spec
        try:
            for i in range(self.core.config.receivers):
                port = 0 if first == 0 else first + i
                self._ports.append(await asyncio_dgram.bind((host, port)))
            self._server = await asyncio_dgram.connect(upstream[:2])
        except OSError as exc:
            for stream in self._ports:
                stream.close()
            raise ConfigError(f"cannot listen on {host}:{first} and up: {exc.strerror}") from None
        for stream in self._ports:
            _grow_buffers(stream.socket, LISTEN_BUFFER_BYTES)
        _grow_buffers(self._server.socket, UPSTREAM_BUFFER_BYTES)
        self.failed = self._loop.create_future()
        coroutines = [self._from_receivers(i, s) for i, s in enumerate(self._ports)]
        coroutines += [self._from_server(), self._sender()]
        for coroutine in coroutines:
            task = asyncio.create_task(coroutine)
            task.add_done_callback(self._task_ended)
            self._tasks.append(task)

    def _task_ended(self, task: asyncio.Task) -> None:
        if task.cancelled() or self.failed.done():
            return
        if task.exception() is not None:
            self.failed.set_exception(task.exception())

    async def close(self) -> None:
        """Stop relaying and close every socket."""
        if getattr(self, "failed", None) is not None and not self.failed.done():
            self.failed.cancel()
        if self._timer is not None:
            self._timer.cancel()
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        for stream in [*self._ports, self._server]:
            if stream is not None:
                stream.close()

    def report(self) -> dict[str, Any]:
        """What the core measured, per receiver and upstream (see :meth:`FanoutCore.report`)."""
        report = self.core.report()
        report["send_errors"] = self.send_errors
        report["socket_errors"] = self.socket_errors
        return report

    # ------------------------------------------------------------ receive paths

    async def _from_receivers(self, port: int, stream: Any) -> None:
        while True:
            try:
                data, address = await stream.recv()
            except asyncio_dgram.TransportClosed:
                return
            except OSError:  # an ICMP error for an earlier send: not fatal
                self.socket_errors += 1
                continue
            self.core.datagram_from_receiver(data, port, address, self._loop.time())
            self._wake.set()

    async def _from_server(self) -> None:
        while True:
            try:
                data, _ = await self._server.recv()
            except asyncio_dgram.TransportClosed:
                return
            except OSError:
                self.socket_errors += 1
                continue
            self.core.datagram_from_server(data, self._loop.time())
            self._wake.set()

    # ------------------------------------------------------------ send path

    async def _sender(self) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            for out in self.core.datagrams_to_send(self._loop.time()):
                if out.direction == TO_SERVER:
                    await self._send(self._server, out.payload)
                else:
                    await self._send(self._ports[out.flow], out.payload, out.address)
            if self._timer is not None:
                self._timer.cancel()
            when = self.core.get_timer()
            self._timer = None if when is None else self._loop.call_at(when, self._wake.set)

    async def _send(self, stream: Any, *args) -> None:
        # asyncio-dgram raises a queued ICMP error (about an earlier datagram) from
        # the next send: count it, then send this one.
        while True:
            try:
                stream.exception  # noqa: B018 -- raises the oldest queued error, if any
                break
            except OSError:
                self.socket_errors += 1
        try:
            await stream.send(*args)
        except (OSError, asyncio_dgram.TransportClosed):
            self.send_errors += 1
