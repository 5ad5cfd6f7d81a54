"""One stream to many receivers, without sockets: the fan-out relay's decisions, given ``now``.

The multicast-like case over unicast.  A :class:`FanoutCore` holds one
session with the server and copies every datagram the server sends it to
each of its receivers, each through its own Gilbert-Elliott channel, so each
receiver decodes what its own channel let through from one block sequence
(the server protects and paces one stream, whatever the number of
receivers).  Receiver ``i`` is whoever sends to the relay's port ``i``
(:meth:`FanoutCore.datagram_from_receiver` takes the port's index), so a
receiver's channel is fixed by where it sends, not by when it arrives.

The receivers are unmodified clients; the relay speaks for them as one:

* *Joining.*  The first valid REQUEST opens a *stream*; the request is held
  until every port has a receiver (or ``join_wait`` seconds have passed), then
  the first receiver's (the *leader's*) is sent upstream: its connection id is
  the stream's.  Every other receiver must ask for the same model, datagram
  size and repair flag, else it gets an ERROR; a request to a port already
  taken, or after the stream has started, gets an ERROR too.
* *Copies.*  Each datagram from the server is sent to every receiver still
  open under that receiver's own connection id (the header rewritten, the
  CRC recomputed by :mod:`sgi.transport.wire`), after that receiver's channel
  decides whether it is lost.  The server's cookie challenge is copied too;
  a receiver that asks again after its copy was lost gets the challenge
  again, and the relay itself sends it again every :data:`CHALLENGE_RETRY`
  seconds to each receiver that has not echoed.  One ECHO goes upstream (the
  cookie opens one session), once every receiver has echoed (or
  ``join_wait`` seconds after the challenge): the first block then finds
  every receiver validated, as a multicast group is joined before the
  transmission starts.
* *Reports.*  Every receiver's REPORT replaces that receiver's last one.
  Once every receiver still open has reported, a merged REPORT
  (:func:`merge_reports`) goes upstream, at most one per
  :data:`REPORT_INTERVAL` (a client's own cadence, so the server counts its
  waits as for one client): the union of the missing manifest chunks and
  units (each repair round then reaches every receiver, as a multicast NACK
  union would; forward-only receivers ask for no units, so only the
  manifest, without which nothing decodes, is ever sent again), the highest
  ``received`` (progress), the lowest ``expected`` (the end of the pass
  seen by everyone), and the loss rate and burst of the receiver that
  measured the most loss (an adaptive server then protects for the worst
  receiver).  A receiver that has not reported yet holds the merged reports
  back for up to :data:`REPORT_HOLD` seconds (a report speaking only for the
  others would tell the server that nobody lacks anything); one that says
  nothing for that long (it lost everything, or its reports are lost) no
  longer does.
* *Close.*  A receiver's CLOSE is acknowledged by the relay itself.  The
  server's CLOSE is acknowledged upstream at once and copied to every
  receiver still open, again every :data:`CLOSE_RETRY` seconds until each has
  acknowledged it or closed, :data:`CLOSE_TRIES` copies in all (a copy lost
  on every try leaves that receiver to its deadline).  When every receiver
  has closed first, a CLOSE goes upstream.  Either way the stream ends and
  the next REQUEST opens a new one; a stream that hears nothing either way
  for ``idle_timeout`` seconds ends too.

What a channel does: loss only (no delay or rate: the server paces the one
stream), one :class:`~sgi.transport.forwarding.GilbertElliottProcess` per
receiver and direction, drawn from ``default_rng([seed, stream, port,
direction, 0])`` (direction 0 toward the receiver, 1 back), so a stream is
reproduced by its seed.  The return path loses only with ``return_loss``
(from a receiver's second datagram on: its first request is what makes it known).
Statistics per port, summed over streams, are
:class:`~sgi.transport.forwarding.DirectionStats`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from sgi.errors import ConfigError, ProtocolError
from sgi.transport import wire
from sgi.transport.channel import GilbertElliott
from sgi.transport.forwarding import (
    TO_CLIENT,
    TO_SERVER,
    DirectionStats,
    GilbertElliottProcess,
    Outgoing,
)

#: Seconds between merged reports upstream (the client's report interval), and the
#: longest a receiver that has not reported holds a merged report back.
REPORT_INTERVAL = 0.25
REPORT_HOLD = 2 * REPORT_INTERVAL
#: Seconds between the relay's copies of the challenge to receivers that have not echoed.
CHALLENGE_RETRY = 0.25
#: Seconds between the relay's copies of the server's CLOSE to a receiver, and copies in all.
CLOSE_RETRY = 0.25
CLOSE_TRIES = 10
#: Statistics keys of a receiver's two directions.
TO_RECEIVER = "to_receiver"
FROM_RECEIVER = "from_receiver"

# Stream phases.
_JOINING = "joining"  # receivers arriving; nothing sent upstream yet
_REQUESTED = "requested"  # the leader's request went upstream
_OPEN = "open"  # challenge (and then the stream) from the server
_CLOSING = "closing"  # the server sent CLOSE


@dataclass(frozen=True)
class FanoutConfig:
    """The relay: one downstream channel per port, the join wait, the idle timeout, the seed.

    Attributes
    ----------
    channels : tuple of GilbertElliott or None
        Receiver ``i``'s channel (port ``i``); None loses nothing.  1..64 of them.
    return_loss : bool
        The return path (receiver to relay) loses with the receiver's channel too.
    join_wait : float
        Seconds after the first request before the stream starts with the
        receivers there are (it starts at once when every port has one).
    idle_timeout : float
        Seconds without a datagram either way after which a stream is forgotten.
    seed : int
    """

    channels: tuple[GilbertElliott | None, ...]
    return_loss: bool = False
    join_wait: float = 5.0
    idle_timeout: float = 30.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not 1 <= len(self.channels) <= 64:
            raise ConfigError(f"a fan-out has 1..64 receivers, not {len(self.channels)}")
        for name in ("join_wait", "idle_timeout"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"{name} must be positive seconds, got {value}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")

    @property
    def receivers(self) -> int:
        return len(self.channels)


class _Leg:
    """One direction of one receiver in one stream: its loss process and statistics."""

    __slots__ = ("process", "stats", "previous_lost")

    def __init__(self, channel, stats: DirectionStats, seed: tuple[int, ...]) -> None:
        self.process = (
            None
            if channel is None
            else GilbertElliottProcess(channel, np.random.default_rng([*seed, 0]))
        )
        self.stats = stats
        self.previous_lost = False

    def passes(self, size: int) -> bool:
        """Count a datagram of ``size`` bytes; True if the channel keeps it."""
        stats = self.stats
        stats.packets += 1
        stats.bytes += size
        lost = self.process is not None and self.process.lost()
        if lost:
            stats.lost += 1
            if not self.previous_lost:
                stats.bursts += 1
        else:
            stats.forwarded += 1
            stats.forwarded_bytes += size
        self.previous_lost = lost
        return not lost


class _Receiver:
    __slots__ = ("port", "address", "cid", "down", "up", "report", "echoed", "closed")

    def __init__(self, port: int, address: Any, cid: int, down: _Leg, up: _Leg) -> None:
        self.port = port
        self.address = address
        self.cid = cid
        self.down = down
        self.up = up
        self.report: wire.Report | None = None
        self.echoed = False
        self.closed = False


class _Stream:
    __slots__ = (
        "number",
        "request",
        "receivers",
        "phase",
        "started_at",
        "last_heard",
        "challenge",
        "challenged_at",
        "echo",
        "echo_sent",
        "close",
        "close_tries",
        "close_at",
        "report_due",
        "due_since",
        "reported_at",
        "challenge_at",
    )

    def __init__(self, number: int, request: wire.Request, now: float) -> None:
        self.number = number
        self.request = request
        self.receivers: dict[int, _Receiver] = {}  # port -> receiver
        self.phase = _JOINING
        self.started_at = now
        self.last_heard = now
        self.challenge: wire.Challenge | None = None
        self.challenged_at = math.inf
        self.echo: wire.Echo | None = None  # the first receiver's, until it goes upstream
        self.echo_sent = False
        self.close: wire.Close | None = None  # the server's, while copies go out
        self.close_tries = 0
        self.close_at = math.inf  # the next copy
        self.report_due = False  # a receiver's report came since the last merged one
        self.due_since = math.inf  # when the first report since the last merged one came
        self.reported_at = -math.inf  # when the last merged report went upstream
        self.challenge_at = math.inf  # the relay's next copy of the challenge

    @property
    def cid(self) -> int:
        return self.request.connection_id

    def open_receivers(self) -> list[_Receiver]:
        return [r for r in self.receivers.values() if not r.closed]


def merge_reports(cid: int, reports: list[wire.Report], capacity: int) -> wire.Report:
    """One REPORT under ``cid`` that speaks for several receivers' last ``reports``.

    Missing chunks and units: the sorted unions, chunks first, at most
    ``capacity`` numbers together.  ``received``: the largest; ``expected``:
    the smallest.  ``lost``, ``loss_rate`` and ``mean_burst``: those of the
    report with the highest loss rate.
    """
    worst = max(reports, key=lambda r: r.loss_rate)
    chunks = sorted({c for r in reports for c in r.missing_chunks})[:capacity]
    units = sorted({u for r in reports for u in r.missing_units})[: capacity - len(chunks)]
    return wire.Report(
        cid,
        max(r.received for r in reports),
        worst.lost,
        min(r.expected for r in reports),
        worst.loss_rate,
        worst.mean_burst,
        tuple(chunks),
        tuple(units),
    )


class FanoutCore:
    """One upstream session, its datagrams copied to a receiver per port; the clock is ``now``.

    Parameters
    ----------
    config : FanoutConfig

    Notes
    -----
    Inputs: :meth:`datagram_from_receiver` (with the port's index) and
    :meth:`datagram_from_server`; outputs: :meth:`datagrams_to_send`
    (:class:`~sgi.transport.forwarding.Outgoing` with direction ``to_server``
    or ``to_client``, ``flow`` the port, ``address`` the receiver);
    :meth:`get_timer` says when to call :meth:`handle_timer`.  Times are
    seconds on any monotonic clock, never decreasing.
    """

    def __init__(self, config: FanoutConfig) -> None:
        self.config = config
        self.stats = [
            {TO_RECEIVER: DirectionStats(), FROM_RECEIVER: DirectionStats()}
            for _ in config.channels
        ]
        self.upstream = {TO_SERVER: DirectionStats(), TO_CLIENT: DirectionStats()}
        self.streams_started = 0
        self.streams_ended: list[dict[str, Any]] = []
        self.refused = 0  # requests answered with an ERROR
        self.dropped = 0  # datagrams that belong to no stream or do not parse
        self._stream: _Stream | None = None
        self._outbox: list[Outgoing] = []

    # ------------------------------------------------------------ input

    def datagram_from_receiver(self, payload: bytes, port: int, address: Any, now: float) -> None:
        """A datagram from ``address`` to the relay's port ``port`` (0-based)."""
        if not 0 <= port < self.config.receivers:
            raise ValueError(f"no port {port}")
        try:
            packet = wire.parse_datagram(payload)
        except ProtocolError:
            self.dropped += 1
            return
        stream = self._stream
        receiver = None if stream is None else stream.receivers.get(port)
        if receiver is not None and receiver.address != address:
            receiver = None
            if isinstance(packet, wire.Request):
                self._refuse(packet, port, address, "this port's receiver is taken")
                return
        if receiver is None:
            if isinstance(packet, wire.Request):
                self._join(packet, port, address, now)
                return
            elif isinstance(packet, wire.Close):
                # A receiver of an ended stream whose acknowledgement was lost: ack again.
                self._to(port, address, bytes(wire.CloseAck(packet.connection_id)))
                return
            else:
                self.dropped += 1
                return
        stream.last_heard = now
        if not receiver.up.passes(len(payload)):
            return
        if packet.connection_id != receiver.cid:  # a resumed client: a new stream is not served
            self.dropped += 1
            return
        self._from_receiver(stream, receiver, packet, now)

    def datagram_from_server(self, payload: bytes, now: float) -> None:
        """A datagram the server sent to the relay's upstream socket."""
        self.upstream[TO_CLIENT].packets += 1
        self.upstream[TO_CLIENT].bytes += len(payload)
        stream = self._stream
        try:
            packet = wire.parse_datagram(payload)
        except ProtocolError:
            self.dropped += 1
            return
        if stream is None or stream.phase == _JOINING or packet.connection_id != stream.cid:
            self.dropped += 1
            return
        stream.last_heard = now
        if isinstance(packet, wire.Challenge):
            stream.challenge = packet
            if stream.phase == _REQUESTED:
                stream.phase, stream.challenged_at = _OPEN, now
                stream.challenge_at = now + CHALLENGE_RETRY
        elif isinstance(packet, wire.Close):
            if stream.phase == _CLOSING:
                return  # a retry: the relay has acknowledged, and copies on its own
            stream.phase, stream.close = _CLOSING, packet
            self._up(bytes(wire.CloseAck(stream.cid)))
            self._copy_close(stream, now)
            return
        for receiver in stream.open_receivers():
            copy = payload if receiver.cid == stream.cid else self._restamp(packet, receiver.cid)
            self._down(receiver, copy)
        if isinstance(packet, wire.Error):  # only ever an answer to a request or an echo
            self._end(stream, f"server error: {packet.message}")

    # ------------------------------------------------------------ output

    def datagrams_to_send(self, now: float) -> list[Outgoing]:
        """Every datagram due by ``now``, in order."""
        self.handle_timer(now)
        out, self._outbox = self._outbox, []
        return out

    def get_timer(self) -> float | None:
        """When :meth:`handle_timer` is due next (the join wait, the idle timeout), or None."""
        stream = self._stream
        if stream is None:
            return None
        times = [stream.last_heard + self.config.idle_timeout]
        if stream.phase == _JOINING:
            times.append(stream.started_at + self.config.join_wait)
        elif stream.echo is not None:
            times.append(stream.challenged_at + self.config.join_wait)
        return min(times + [self._report_time(stream), stream.challenge_at, stream.close_at])

    def handle_timer(self, now: float) -> None:
        stream = self._stream
        if stream is None:
            return
        wait = self.config.join_wait
        if stream.phase == _JOINING and now >= stream.started_at + wait:
            self._start(stream)
        if stream.echo is not None and now >= stream.challenged_at + wait:
            self._send_echo(stream)
        if now >= stream.challenge_at:
            self._copy_challenge(stream, now)
        if stream.report_due:
            self._merged_report(stream, now)
        if now >= stream.close_at:
            self._copy_close(stream, now)
        if self._stream is stream and now >= stream.last_heard + self.config.idle_timeout:
            self._end(stream, "idle")

    # ------------------------------------------------------------ inspection

    @property
    def stream_phase(self) -> str | None:
        return None if self._stream is None else self._stream.phase

    def report(self) -> dict[str, Any]:
        """JSON-ready statistics: per port (both directions, all streams) and upstream."""
        receivers = []
        for port, (channel, stats) in enumerate(zip(self.config.channels, self.stats, strict=True)):
            receivers.append(
                {
                    "port": port,
                    "model": {
                        "gemodel": None if channel is None else list(channel.netem_args()),
                        "loss_rate": 0.0 if channel is None else channel.loss_rate,
                        "mean_burst": 0.0 if channel is None else channel.mean_burst_length,
                        "return_loss": self.config.return_loss,
                    },
                    **{k: v.as_dict() for k, v in stats.items()},
                }
            )
        return {
            "streams": {
                "started": self.streams_started,
                "ended": len(self.streams_ended),
                "open": self._stream is not None,
            },
            "upstream": {k: v.as_dict() for k, v in self.upstream.items()},
            "refused": self.refused,
            "dropped": self.dropped,
            "receivers": receivers,
        }

    # ------------------------------------------------------------ internals

    def _join(self, request: wire.Request, port: int, address: Any, now: float):
        stream = self._stream
        if stream is None:
            stream = self._stream = _Stream(self.streams_started, request, now)
            self.streams_started += 1
        elif stream.phase != _JOINING:
            self._refuse(request, port, address, "the fan-out stream has started")
            return None
        else:
            lead = stream.request
            wanted = (lead.model, lead.max_datagram, lead.repair)
            if (request.model, request.max_datagram, request.repair) != wanted:
                self._refuse(
                    request, port, address, f"the fan-out stream is {lead.model!r}, {wanted[1:]}"
                )
                return None
        seed = (self.config.seed, stream.number, port)
        channel = self.config.channels[port]
        stats = self.stats[port]
        receiver = _Receiver(
            port,
            address,
            request.connection_id,
            _Leg(channel, stats[TO_RECEIVER], (*seed, 0)),
            _Leg(channel if self.config.return_loss else None, stats[FROM_RECEIVER], (*seed, 1)),
        )
        stream.receivers[port] = receiver
        if len(stream.receivers) == self.config.receivers:
            self._start(stream)
        return receiver

    def _refuse(self, request: wire.Request, port: int, address: Any, why: str) -> None:
        self.refused += 1
        error = wire.Error(request.connection_id, wire.ErrorCode.BUSY, why)
        self._to(port, address, bytes(error))

    def _start(self, stream: _Stream) -> None:
        stream.phase = _REQUESTED
        self._up(bytes(stream.request))

    def _from_receiver(self, stream: _Stream, receiver: _Receiver, packet, now: float) -> None:
        if isinstance(packet, wire.Request):
            if stream.phase == _REQUESTED:
                self._up(bytes(stream.request))  # the leader's, again: no challenge came yet
            elif stream.challenge is not None and stream.phase == _OPEN:
                self._down(receiver, self._restamp(stream.challenge, receiver.cid))
        elif isinstance(packet, wire.Echo):
            if stream.phase == _OPEN and not receiver.echoed:
                receiver.echoed = True
                if stream.echo is None and not stream.echo_sent:
                    stream.echo = packet
                if all(r.echoed or r.closed for r in stream.receivers.values()):
                    self._send_echo(stream)
        elif isinstance(packet, wire.Report):
            receiver.report = packet
            if not stream.report_due:
                stream.report_due, stream.due_since = True, now
            self._merged_report(stream, now)
        elif isinstance(packet, wire.Close):
            self._down(receiver, bytes(wire.CloseAck(receiver.cid)))
            receiver.closed = True
            if not stream.open_receivers():
                if stream.phase == _CLOSING:
                    self._end(stream, "closed by the server")
                else:
                    self._up(bytes(replace(packet, connection_id=stream.cid)))
                    self._end(stream, "closed by the receivers")
        elif isinstance(packet, wire.CloseAck):
            receiver.closed = True
            if stream.phase == _CLOSING and not stream.open_receivers():
                self._end(stream, "closed by the server")
        else:
            self.dropped += 1

    @staticmethod
    def _report_time(stream: _Stream) -> float:
        """When the next merged report may go: a report interval after the last one, and
        once every open receiver has reported or :data:`REPORT_HOLD` has passed."""
        if not stream.report_due:
            return math.inf
        when = stream.reported_at + REPORT_INTERVAL
        if any(r.report is None for r in stream.open_receivers()):
            when = max(when, stream.due_since + REPORT_HOLD)
        return when

    def _merged_report(self, stream: _Stream, now: float) -> None:
        """The merged report upstream, if it is time (:meth:`_report_time`)."""
        if now < self._report_time(stream):
            return
        stream.report_due, stream.due_since = False, math.inf
        reports = [r.report for r in stream.open_receivers() if r.report is not None]
        if not reports:
            return
        capacity = wire.report_capacity(stream.request.max_datagram)
        self._up(bytes(merge_reports(stream.cid, reports, capacity)))
        stream.reported_at = now

    def _copy_close(self, stream: _Stream, now: float) -> None:
        """The server's CLOSE to every receiver still open; the stream ends after the last try."""
        waiting = stream.open_receivers()
        if not waiting:
            self._end(stream, "closed by the server")
            return
        if stream.close_tries >= CLOSE_TRIES:
            self._end(stream, f"closed by the server; {len(waiting)} receivers did not acknowledge")
            return
        for receiver in waiting:
            self._down(receiver, self._restamp(stream.close, receiver.cid))
        stream.close_tries += 1
        stream.close_at = now + CLOSE_RETRY

    def _copy_challenge(self, stream: _Stream, now: float) -> None:
        """The challenge again to every receiver that has not echoed, until the echo goes."""
        if stream.echo_sent or stream.phase != _OPEN:
            stream.challenge_at = math.inf
            return
        for receiver in stream.open_receivers():
            if not receiver.echoed:
                self._down(receiver, self._restamp(stream.challenge, receiver.cid))
        stream.challenge_at = now + CHALLENGE_RETRY

    def _send_echo(self, stream: _Stream) -> None:
        if stream.echo is not None:
            self._up(self._restamp(stream.echo, stream.cid))
            stream.echo, stream.echo_sent = None, True
        stream.challenge_at = math.inf

    def _end(self, stream: _Stream, why: str) -> None:
        if self._stream is stream:
            self._stream = None
            self.streams_ended.append(
                {"stream": stream.number, "receivers": len(stream.receivers), "end": why}
            )

    @staticmethod
    def _restamp(packet, cid: int) -> bytes:
        return bytes(replace(packet, connection_id=cid))

    def _up(self, payload: bytes) -> None:
        self.upstream[TO_SERVER].packets += 1
        self.upstream[TO_SERVER].bytes += len(payload)
        self._outbox.append(Outgoing(TO_SERVER, -1, None, payload))

    def _down(self, receiver: _Receiver, payload: bytes) -> None:
        if receiver.down.passes(len(payload)):
            self._to(receiver.port, receiver.address, payload)

    def _to(self, port: int, address: Any, payload: bytes) -> None:
        self._outbox.append(Outgoing(TO_CLIENT, port, address, payload))
