"""The lossy-link proxy's decisions, without sockets: drop, hold, or forward, given ``now``.

A :class:`ForwardingCore` sits between many clients and one server.  Datagrams
go in with :meth:`~ForwardingCore.datagram_from_client` and
:meth:`~ForwardingCore.datagram_from_server`; the ones due by ``now`` come out
of :meth:`~ForwardingCore.datagrams_to_send`; :meth:`~ForwardingCore.get_timer`
says when to call again, and :meth:`~ForwardingCore.next_event` reports flows
opened and closed so the I/O layer can make or close the upstream socket of
each client (the shape of aioquic's ``QuicConnection``).  ``netem/`` is the
asyncio adapter around it.

Each datagram crosses a *link*: one per client (a *flow*) and per direction.
In order, as in Linux netem:

1. the link's Gilbert-Elliott channel (:class:`sgi.transport.channel.GilbertElliott`)
   decides whether it is lost -- for every datagram the hidden state first
   makes its transition and then the loss is drawn in the new state; a flow's
   first datagram draws its state from the stationary law;
2. a token bucket at ``rate`` bits per second (the project's one bucket,
   :class:`~sgi.transport.session.pacing.TokenBucket`, at ``rate / 8`` bytes
   per second) releases it (a FIFO queue holds what waits; a datagram is
   released when the bucket holds ``min(size, bucket)`` bytes, so a datagram
   larger than the bucket still passes, and the bucket then goes into debt);
3. it is delivered ``delay`` seconds after its release, plus a jitter drawn
   uniformly from ``[-jitter, +jitter]`` (clipped at zero delay).  Without
   jitter the order of a link is kept; with jitter datagrams may be reordered.

Why one channel per flow and direction, rather than one per direction for
all clients: every client then sees the configured loss process on its own
packet sequence, whatever the others send -- what a receiver measures and
what the FEC was planned for is then the model, as if each client had its
own lossy access link.  One shared chain would hand each client a thinned
chain whose burst statistics depend on the other clients' traffic.

Datagrams a link holds (waiting for the bucket or in the delay line) are
bounded by ``limit`` per link and by ``max_held_bytes`` over the whole core;
a datagram that does not fit is dropped and counted as ``overflow``, apart
from the channel's ``lost``.  The flow table holds at most ``max_flows``
clients; a flow with nothing in flight that has seen no datagram either way
for ``idle_timeout`` seconds is closed, and a new client that finds the table
full is ``refused`` (existing flows are never evicted for a newcomer).

The measured statistics are on the channel's decisions only: ``loss_rate`` is
``lost / packets`` and ``mean_burst`` is ``lost / bursts``, a burst being a
maximal run of consecutive channel losses on one link -- the estimators of
:attr:`GilbertElliott.loss_rate` and :attr:`GilbertElliott.mean_burst_length`.
"""

from __future__ import annotations

import heapq
import math
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sgi.errors import ConfigError
from sgi.transport.channel import GilbertElliott
from sgi.transport.session.pacing import TokenBucket

#: Direction names, as keys of the statistics and of :class:`Outgoing`.
TO_SERVER = "to_server"
TO_CLIENT = "to_client"
DIRECTIONS = (TO_SERVER, TO_CLIENT)

#: Uniforms drawn per call to the generator by a link's loss process.
_UNIFORM_BLOCK = 1024


@dataclass(frozen=True)
class LinkModel:
    """What one direction of the proxy does to datagrams.

    Attributes
    ----------
    channel : GilbertElliott or None
        Loss process; None loses nothing.
    delay : float
        Fixed one-way delay in seconds, >= 0.
    jitter : float
        Half-width in seconds of the uniform delay variation, >= 0.
    rate : float or None
        Token-bucket rate in bits per second; None does not limit.
    bucket : int
        Token-bucket depth in bytes (the burst the link may send back to back).
    limit : int
        Datagrams a link may hold (bucket queue plus delay line), >= 1.
    """

    channel: GilbertElliott | None = None
    delay: float = 0.0
    jitter: float = 0.0
    rate: float | None = None
    bucket: int = 1500
    limit: int = 1000

    def __post_init__(self) -> None:
        for name in ("delay", "jitter"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"{name} must be a finite number of seconds >= 0, got {value}")
        if self.rate is not None and not (math.isfinite(self.rate) and self.rate > 0.0):
            raise ConfigError(f"rate must be positive and finite, got {self.rate}")
        if self.bucket < 1:
            raise ConfigError(f"token bucket must hold at least 1 byte, got {self.bucket}")
        if self.limit < 1:
            raise ConfigError(f"a link must be able to hold at least 1 datagram, got {self.limit}")

    @property
    def immediate(self) -> bool:
        """True when a datagram the channel keeps leaves at once."""
        return self.rate is None and self.delay == 0.0 and self.jitter == 0.0

    def describe(self) -> dict[str, Any]:
        """JSON-ready configuration, with the model's loss rate and mean burst."""
        channel = self.channel
        return {
            "gemodel": None if channel is None else list(channel.netem_args()),
            "loss_rate": 0.0 if channel is None else channel.loss_rate,
            "mean_burst": 0.0 if channel is None else channel.mean_burst_length,
            "delay": self.delay,
            "jitter": self.jitter,
            "rate": self.rate,
            "bucket": self.bucket,
            "limit": self.limit,
        }


@dataclass(frozen=True)
class ForwardingConfig:
    """The proxy: a model per direction, the flow table bounds and the seed."""

    to_server: LinkModel = field(default_factory=LinkModel)
    to_client: LinkModel = field(default_factory=LinkModel)
    max_flows: int = 1024
    idle_timeout: float = 60.0
    max_held_bytes: int = 64 * 1024 * 1024
    seed: int = 0

    def __post_init__(self) -> None:
        if self.max_flows < 1:
            raise ConfigError(f"max_flows must be >= 1, got {self.max_flows}")
        if not (math.isfinite(self.idle_timeout) and self.idle_timeout > 0.0):
            raise ConfigError(f"idle timeout must be positive seconds, got {self.idle_timeout}")
        if self.max_held_bytes < 1:
            raise ConfigError(f"max_held_bytes must be >= 1, got {self.max_held_bytes}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")

    def model(self, direction: str) -> LinkModel:
        return self.to_server if direction == TO_SERVER else self.to_client


class GilbertElliottProcess:
    """A Gilbert-Elliott chain stepped one packet at a time.

    The same law as :meth:`GilbertElliott.sample_losses` with its default
    (stationary) start: the first packet's state is drawn from the stationary
    law; every later packet first makes a transition, then its loss is drawn
    in the new state (netem's ``loss_gilb_ell`` order).

    Parameters
    ----------
    channel : GilbertElliott
    rng : numpy.random.Generator
        Owned by the process from now on.
    """

    def __init__(self, channel: GilbertElliott, rng: np.random.Generator) -> None:
        self.channel = channel
        self._rng = rng
        self._bad: bool | None = None
        # Plain floats: per-packet indexing of numpy arrays would cost more
        # than the rest of the proxy's decision.
        self._moves: list[float] = []
        self._draws: list[float] = []
        self._next = 0
        self._p, self._r = channel.p, channel.r
        self._start_bad = float(channel.stationary[1])
        self._loss = (1.0 - channel.k, 1.0 - channel.h)

    def lost(self) -> bool:
        """Advance one packet; True if it is lost."""
        if self._next == len(self._moves):
            # (block, 2): each packet's transition and loss uniforms side by side,
            # the order every seed's loss pattern has been drawn in since the start.
            uniforms = self._rng.random((_UNIFORM_BLOCK, 2))
            self._moves, self._draws = uniforms[:, 0].tolist(), uniforms[:, 1].tolist()
            self._next = 0
        move, draw = self._moves[self._next], self._draws[self._next]
        self._next += 1
        if self._bad is None:
            self._bad = move < self._start_bad
        elif self._bad:
            self._bad = move >= self._r
        else:
            self._bad = move < self._p
        return draw < self._loss[self._bad]


@dataclass
class DirectionStats:
    """Counters of one direction, summed over every flow that ever existed.

    ``packets`` came in; of them ``lost`` were dropped by the channel, ``overflow``
    because a queue was full, ``refused`` because the flow table was full
    (client to server only); ``forwarded`` went out.  The rest are in flight.
    """

    packets: int = 0
    bytes: int = 0
    lost: int = 0
    bursts: int = 0
    overflow: int = 0
    refused: int = 0
    forwarded: int = 0
    forwarded_bytes: int = 0

    @property
    def channel_packets(self) -> int:
        """Packets the channel made a decision on (all but the refused)."""
        return self.packets - self.refused

    @property
    def loss_rate(self) -> float:
        """Measured channel loss rate ``lost / channel_packets`` (0 with no packets)."""
        return self.lost / self.channel_packets if self.channel_packets else 0.0

    @property
    def mean_burst(self) -> float:
        """Measured mean length of a run of consecutive channel losses (0 with none)."""
        return self.lost / self.bursts if self.bursts else 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "packets": self.packets,
            "bytes": self.bytes,
            "forwarded": self.forwarded,
            "forwarded_bytes": self.forwarded_bytes,
            "lost": self.lost,
            "bursts": self.bursts,
            "overflow": self.overflow,
            "refused": self.refused,
            "loss_rate": self.loss_rate,
            "mean_burst": self.mean_burst,
        }


@dataclass(frozen=True)
class Outgoing:
    """A datagram to send now: to the server on ``flow``'s socket, or to ``address``."""

    direction: str
    flow: int
    address: Any
    payload: bytes


@dataclass(frozen=True)
class FlowOpened:
    """A new client: the I/O layer opens an upstream socket for ``flow``."""

    flow: int
    address: Any


@dataclass(frozen=True)
class FlowClosed:
    """``flow`` expired: the I/O layer closes its upstream socket."""

    flow: int
    address: Any


class _Link:
    """One flow's one direction: loss process, token bucket, queue, statistics."""

    __slots__ = (
        "model",
        "stats",
        "process",
        "jitter_rng",
        "previous_lost",
        "bucket",
        "queue",
        "held",
    )

    def __init__(
        self, model: LinkModel, stats: DirectionStats, seed: tuple[int, ...], now: float
    ) -> None:
        self.model = model
        self.stats = stats
        self.process = (
            None
            if model.channel is None
            else GilbertElliottProcess(model.channel, np.random.default_rng([*seed, 0]))
        )
        # Its own stream, so the loss pattern of a seed does not depend on the jitter.
        self.jitter_rng = np.random.default_rng([*seed, 1])
        self.previous_lost = False
        # LinkModel.rate is in bits per second, as netem's; the bucket counts bytes.
        self.bucket = (
            None if model.rate is None else TokenBucket(model.rate / 8.0, model.bucket, now)
        )
        self.queue: deque[bytes] = deque()
        self.held = 0

    def channel_drops(self) -> bool:
        lost = self.process is not None and self.process.lost()
        if lost:
            self.stats.lost += 1
            if not self.previous_lost:
                self.stats.bursts += 1
        self.previous_lost = lost
        return lost

    def release_time(self, size: int, now: float) -> float:
        """When (seconds, ``now`` at the earliest) a datagram of ``size`` bytes may go."""
        self.bucket.refill(now)
        return max(now, self.bucket.when(size))

    def consume(self, size: int, now: float) -> None:
        """A datagram of ``size`` bytes goes at ``now``: spend it (into debt if need be)."""
        self.bucket.refill(now)
        self.bucket.spend(size)

    def delivery_delay(self) -> float:
        model = self.model
        if model.jitter == 0.0:
            return model.delay
        return max(0.0, model.delay + self.jitter_rng.uniform(-model.jitter, model.jitter))


class _Flow:
    __slots__ = ("id", "address", "last_active", "links")

    def __init__(self, flow_id: int, address: Any, now: float, links: dict[str, _Link]) -> None:
        self.id = flow_id
        self.address = address
        self.last_active = now
        self.links = links

    @property
    def idle(self) -> bool:
        return all(link.held == 0 for link in self.links.values())


# Heap entries: (time, sequence, kind, flow, direction, payload).
_RELEASE = 0  # the head of a link's bucket queue may go
_DELIVER = 1  # a datagram leaves the delay line


class ForwardingCore:
    """Flow table, per-link loss, rate and delay for a proxy; the clock is ``now``.

    Parameters
    ----------
    config : ForwardingConfig

    Notes
    -----
    Times are seconds on any monotonic clock, passed in by the caller and never
    decreasing.  Seeds: the link of flow ``i`` (numbered from 0 in order of
    first datagram) and direction ``d`` (0 to the server, 1 to the client)
    draws from ``default_rng([seed, i, d, 0])``, so a run is reproduced by the
    same seed and the same order of datagrams.
    """

    def __init__(self, config: ForwardingConfig) -> None:
        self.config = config
        self.stats = {direction: DirectionStats() for direction in DIRECTIONS}
        self._flows: OrderedDict[int, _Flow] = OrderedDict()  # least recently active first
        self._by_address: dict[Any, _Flow] = {}
        self._next_flow = 0
        self._heap: list[tuple] = []
        self._sequence = 0
        self._outbox: list[Outgoing] = []
        self._events: deque[FlowOpened | FlowClosed] = deque()
        self.held_bytes = 0
        self.flows_opened = 0
        self.flows_closed = 0

    # ------------------------------------------------------------ input

    def datagram_from_client(self, payload: bytes, address: Any, now: float) -> None:
        """A datagram from the client at ``address`` toward the server."""
        stats = self.stats[TO_SERVER]
        stats.packets += 1
        stats.bytes += len(payload)
        flow = self._by_address.get(address)
        if flow is None:
            self._expire(now)
            if len(self._flows) >= self.config.max_flows:
                stats.refused += 1
                return
            flow = self._open(address, now)
        self._admit(flow, TO_SERVER, payload, now)

    def datagram_from_server(self, payload: bytes, flow_id: int, now: float) -> None:
        """A datagram the server sent to ``flow_id``'s upstream socket."""
        stats = self.stats[TO_CLIENT]
        stats.packets += 1
        stats.bytes += len(payload)
        flow = self._flows.get(flow_id)
        if flow is None:  # closed while the datagram was on its way: the socket is gone too
            stats.refused += 1
            return
        self._admit(flow, TO_CLIENT, payload, now)

    # ------------------------------------------------------------ output

    def datagrams_to_send(self, now: float) -> list[Outgoing]:
        """Every datagram due by ``now``, in the order they became due."""
        self.handle_timer(now)
        out, self._outbox = self._outbox, []
        return out

    def get_timer(self) -> float | None:
        """The next time something is due (a release, a delivery, an expiry), or None."""
        times = []
        if self._heap:
            times.append(self._heap[0][0])
        if self._flows:
            oldest = next(iter(self._flows.values()))
            times.append(oldest.last_active + self.config.idle_timeout)
        return min(times) if times else None

    def handle_timer(self, now: float) -> None:
        """Release, deliver and expire everything due by ``now``."""
        heap = self._heap
        while heap and heap[0][0] <= now:
            when, _, kind, flow, direction, payload = heapq.heappop(heap)
            link = flow.links[direction]
            if kind == _RELEASE:
                self._release_head(flow, direction, when)
            else:
                link.held -= 1
                self.held_bytes -= len(payload)
                self._emit(flow, direction, payload)
        self._expire(now)

    def next_event(self) -> FlowOpened | FlowClosed | None:
        """The oldest flow event not yet taken, or None."""
        return self._events.popleft() if self._events else None

    # ------------------------------------------------------------ inspection

    @property
    def flow_count(self) -> int:
        return len(self._flows)

    def flow_address(self, flow_id: int) -> Any:
        flow = self._flows.get(flow_id)
        return None if flow is None else flow.address

    def report(self) -> dict[str, Any]:
        """JSON-ready measured statistics and configured model, per direction."""
        return {
            "flows": {
                "open": len(self._flows),
                "opened": self.flows_opened,
                "closed": self.flows_closed,
            },
            "held_bytes": self.held_bytes,
            **{
                direction: {
                    **self.stats[direction].as_dict(),
                    "model": self.config.model(direction).describe(),
                }
                for direction in DIRECTIONS
            },
        }

    # ------------------------------------------------------------ internals

    def _open(self, address: Any, now: float) -> _Flow:
        flow_id = self._next_flow
        self._next_flow += 1
        seed = (self.config.seed, flow_id)
        links = {
            direction: _Link(self.config.model(direction), self.stats[direction], (*seed, d), now)
            for d, direction in enumerate(DIRECTIONS)
        }
        flow = _Flow(flow_id, address, now, links)
        self._flows[flow_id] = flow
        self._by_address[address] = flow
        self.flows_opened += 1
        self._events.append(FlowOpened(flow_id, address))
        return flow

    def _expire(self, now: float) -> None:
        timeout = self.config.idle_timeout
        while self._flows:
            flow = next(iter(self._flows.values()))
            if flow.last_active + timeout > now:
                return
            if not flow.idle:  # something still in flight: look again a timeout later
                flow.last_active = now
                self._flows.move_to_end(flow.id)
                continue
            del self._flows[flow.id]
            del self._by_address[flow.address]
            self.flows_closed += 1
            self._events.append(FlowClosed(flow.id, flow.address))

    def _push(self, when: float, kind: int, flow: _Flow, direction: str, payload: bytes) -> None:
        heapq.heappush(self._heap, (when, self._sequence, kind, flow, direction, payload))
        self._sequence += 1

    def _admit(self, flow: _Flow, direction: str, payload: bytes, now: float) -> None:
        flow.last_active = now
        self._flows.move_to_end(flow.id)
        link = flow.links[direction]
        if link.channel_drops():
            return
        model = link.model
        if model.immediate:
            self._emit(flow, direction, payload)
            return
        if link.held >= model.limit or self.held_bytes + len(payload) > self.config.max_held_bytes:
            link.stats.overflow += 1
            return
        link.held += 1
        self.held_bytes += len(payload)
        if model.rate is None:
            self._schedule_delivery(flow, direction, payload, now)
            return
        if not link.queue:
            release = link.release_time(len(payload), now)
            if release <= now:  # the bucket has room: no need to queue it at all
                link.consume(len(payload), now)
                self._schedule_delivery(flow, direction, payload, now)
                return
            link.queue.append(payload)  # a new head: it is its own release's only waiter
            self._push(release, _RELEASE, flow, direction, b"")
            return
        link.queue.append(payload)

    def _release_head(self, flow: _Flow, direction: str, now: float) -> None:
        link = flow.links[direction]
        payload = link.queue.popleft()
        link.consume(len(payload), now)
        self._schedule_delivery(flow, direction, payload, now)
        if link.queue:
            size = len(link.queue[0])
            self._push(link.release_time(size, now), _RELEASE, flow, direction, b"")

    def _schedule_delivery(self, flow: _Flow, direction: str, payload: bytes, now: float) -> None:
        link = flow.links[direction]
        wait = link.delivery_delay()
        if wait == 0.0:
            link.held -= 1
            self.held_bytes -= len(payload)
            self._emit(flow, direction, payload)
        else:
            self._push(now + wait, _DELIVER, flow, direction, payload)

    def _emit(self, flow: _Flow, direction: str, payload: bytes) -> None:
        stats = self.stats[direction]
        stats.forwarded += 1
        stats.forwarded_bytes += len(payload)
        self._outbox.append(Outgoing(direction, flow.id, flow.address, payload))
