"""The streaming protocol as sans-I/O state machines: datagrams in, datagrams out, ``now`` given.

Like aioquic's ``QuicConnection``: nothing here touches a socket or a clock.
The adapters (``server/``, ``client/``) call

* ``receive_datagram(data, addr, now)`` for every datagram that arrives,
* ``datagrams_to_send(now)`` for what may leave now (paced); the server's
  ``batches_to_send(now)`` gives the same grouped by peer,
* ``get_timer()`` for the next time anything is due, ``handle_timer(now)`` then,
* ``next_event()`` for what happened (a layer decodable, a session ended, ...).

A stream (:class:`ServerEndpoint` and :class:`ServerSession` on one side,
:class:`ClientSession` on the other)::

    client                                 server
    REQUEST (padded to 1200 B)   ---->     stateless: at most 3x back
                                 <----     CHALLENGE (HMAC cookie over addr, cid, time)
    ECHO (cookie)                ---->     session created
                                 <----     MANIFEST chunks (reliable: NACKed in REPORTs)
                                 <----     DATA, block after block, paced by a token bucket
    REPORT every 250 ms          ---->     loss and burst -> protection of later blocks;
                                           missing units -> repair blocks after the pass
    CLOSE (complete / deadline)  ---->
                                 <----     CLOSE_ACK

Every length the peer controls is bounded (sessions, buffered packets and
blocks, manifest bytes), every datagram is parsed by :mod:`common.wire` and
dropped (and counted) if it does not parse, so no peer can crash, hang or
grow either side.
"""

from __future__ import annotations

import heapq
import itertools
import math
import os
from collections import OrderedDict, deque
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from sgi.errors import ProtocolError, SGIError
from sgi.transport import wire
from sgi.transport.streaming import (
    MAX_RUNS,
    Block,
    BlockCache,
    Manifest,
    StreamableModel,
    block_plan,
    channel_key,
    recover_units,
)

Address = tuple[str, int]

#: RFC 9000 section 8: before validation, at most this many bytes per byte received.
AMPLIFICATION_FACTOR = 3
#: Requests are padded to this size (QUIC pads its first Initial to 1200 bytes).
REQUEST_PADDED_SIZE = 1200
DEFAULT_REPORT_INTERVAL = 0.25
#: Addresses whose unvalidated byte counts the server remembers (least recent dropped).
MAX_UNVALIDATED_ADDRESSES = 4096
#: Pre-validation answers queued at most (more are dropped, as a full socket would).
MAX_PENDING_REPLIES = 1024
DEFAULT_MAX_SESSIONS = 256
#: Repair rounds after the first pass over the model.
DEFAULT_MAX_ROUNDS = 8
#: The token bucket holds at least this many seconds of the rate (and burst_datagrams).
BURST_SECONDS = 0.002
#: A session whose peer sends nothing for this long ends (seconds).
DEFAULT_IDLE_TIMEOUT = 10.0
#: Blocks a client keeps rows of at once, and data packets it buffers before the manifest.
MAX_OPEN_BLOCKS = 64
MAX_EARLY_PACKETS = 2048
#: The client's first retransmission timeout (doubling up to MAX_RTO), and tries.
INITIAL_RTO = 0.3
MAX_RTO = 2.0
MAX_TRIES = 8


# --------------------------------------------------------------------------- events


@dataclass(frozen=True)
class Event:
    pass


@dataclass(frozen=True)
class SessionStarted(Event):
    connection_id: int
    address: Address
    model: str


@dataclass(frozen=True)
class SessionEnded(Event):
    """One per server session: what the log line says."""

    connection_id: int
    address: Address
    model: str
    bytes_sent: int
    packets_sent: int
    duration: float
    reported_loss: float
    reported_burst: float
    reason: str
    rounds: int


@dataclass(frozen=True)
class ManifestReceived(Event):
    manifest: Manifest


@dataclass(frozen=True)
class UnitsRecovered(Event):
    """Units newly recovered; ``layers_complete`` counts complete layers from the base."""

    unit_ids: tuple[int, ...]
    layers_complete: int


@dataclass(frozen=True)
class StreamEnded(Event):
    """The client's stream is over: ``reason`` and whether the close was acknowledged."""

    reason: str
    acknowledged: bool


@dataclass(frozen=True)
class ServerError(Event):
    code: int
    message: str


# --------------------------------------------------------------------------- pacing


class TokenBucket:
    """Pacing at ``rate`` bytes per second with at most ``burst`` bytes at once."""

    def __init__(self, rate: float, burst: float, now: float):
        if not (math.isfinite(rate) and rate > 0 and burst > 0):
            raise SGIError(f"pacing needs a positive rate and burst, got {rate}, {burst}")
        self.rate, self.burst = float(rate), float(burst)
        self.tokens, self.stamp = float(burst), float(now)

    def refill(self, now: float) -> None:
        if now > self.stamp:
            self.tokens = min(self.burst, self.tokens + (now - self.stamp) * self.rate)
            self.stamp = now

    def take(self, size: int, now: float) -> bool:
        self.refill(now)
        # A hair of slack: float refills may land a fraction of a byte short of
        # the size the timer computed, which would spin the caller.
        if self.tokens + 1e-6 >= size:
            self.tokens = max(self.tokens - size, 0.0)
            return True
        return False

    def when(self, size: int) -> float:
        """The time ``size`` bytes will be available (at or after the last refill)."""
        return self.stamp + max(0.0, size - self.tokens) / self.rate


# --------------------------------------------------------------------------- server


@dataclass
class ServerConfig:
    """What every server session shares.

    ``rate`` in bytes per second per session; ``n_packets`` per FEC block;
    ``max_datagram`` the largest datagram sent (a client may ask for less);
    ``prior`` the (loss, burst) assumed before the first report;
    ``adaptive`` False keeps the prior for the whole stream (the baseline);
    ``equal`` protects with EEP instead of UEP.
    """

    rate: float = 2e6 / 8
    n_packets: int = 32
    max_datagram: int = wire.DEFAULT_MAX_DATAGRAM
    prior: tuple[float, float] = (0.05, 2.0)
    adaptive: bool = True
    equal: bool = False
    max_sessions: int = DEFAULT_MAX_SESSIONS
    max_rounds: int = DEFAULT_MAX_ROUNDS
    idle_timeout: float = DEFAULT_IDLE_TIMEOUT
    burst_datagrams: int = 4
    cookie_lifetime: float = 10.0

    def __post_init__(self) -> None:
        if not 2 <= self.n_packets <= 255:
            raise SGIError(f"a block has 2..255 packets, not {self.n_packets}")
        if not 256 <= self.max_datagram <= wire.MAX_UDP_PAYLOAD:
            raise SGIError(f"datagram size must be 256..{wire.MAX_UDP_PAYLOAD}")
        if not (math.isfinite(self.rate) and self.rate > 0):
            raise SGIError(f"rate must be positive, got {self.rate}")


def data_header_size(runs: int) -> int:
    """Bytes of a DATA datagram besides its row, for a block of ``runs`` runs."""
    return wire.OVERHEAD + wire._DATA.size + runs * wire._RUN.size


#: Datagram sizes below the server's largest are served rounded down to a multiple
#: of this: clients asking for every size between share a few block caches.
DATAGRAM_SIZE_STEP = 64


def served_datagram_size(asked: int, largest: int) -> int:
    """The datagram size a session uses for a client that can take ``asked`` bytes."""
    if asked >= largest:
        return largest
    return max(256, asked - asked % DATAGRAM_SIZE_STEP)


def packet_size_for(max_datagram: int) -> int:
    """The row length ``M`` of blocks sent in datagrams of ``max_datagram`` bytes."""
    return max_datagram - data_header_size(MAX_RUNS)


class ServedModel:
    """A model and the caches of its blocks, one per datagram size."""

    def __init__(self, model: StreamableModel, config: ServerConfig):
        self.model, self.config = model, config
        self._caches: dict[int, BlockCache] = {}
        self._manifests: dict[int, tuple[bytes, ...]] = {}

    def cache(self, max_datagram: int) -> BlockCache:
        if max_datagram not in self._caches:
            self._caches[max_datagram] = BlockCache(
                self.model, self.config.n_packets, packet_size_for(max_datagram)
            )
        return self._caches[max_datagram]

    def manifest_templates(self, max_datagram: int) -> tuple[bytes, ...]:
        """The manifest as chunk templates (connection id, sequence 0) for ``stamp_manifest``.

        Made once per datagram size and shared by every session of the model.
        """
        if max_datagram not in self._manifests:
            blob = self.model.manifest
            step = max_datagram - wire.OVERHEAD - wire._MANIFEST.size
            chunks = [blob[i : i + step] for i in range(0, len(blob), step)]
            self._manifests[max_datagram] = tuple(
                wire.ManifestChunk(0, i, len(chunks), len(blob), chunk).template()
                for i, chunk in enumerate(chunks)
            )
        return self._manifests[max_datagram]


class ServerSession:
    """One validated client: manifest, then paced blocks, repairs, close."""

    def __init__(
        self,
        connection_id: int,
        address: Address,
        served: ServedModel,
        max_datagram: int,
        config: ServerConfig,
        now: float,
    ):
        self.connection_id, self.address, self.served, self.config = (
            connection_id, address, served, config,
        )  # fmt: skip
        self.model = served.model
        self.max_datagram = served_datagram_size(max_datagram, config.max_datagram)
        self.cache = served.cache(self.max_datagram)
        # Depth: a few datagrams, or what the rate carries in a couple of milliseconds
        # when that is more (fast links: fewer trips through the loop, same rate).
        depth = max(config.burst_datagrams * self.max_datagram, config.rate * BURST_SECONDS)
        self.bucket = TokenBucket(config.rate, depth, now)
        self.started = now
        self.last_heard = now
        self.closed = False
        self.close_reason = ""
        self.bytes_sent = 0
        self.packets_sent = 0
        self.sequence = 0
        self.channel = channel_key(*config.prior)
        self.reported_loss = 0.0
        self.reported_burst = 0.0
        self.rounds = 0
        self.block_number = 0
        # Control datagrams (bytes), and manifest chunks by index, stamped when sent.
        self._control: deque[bytes | int] = deque()
        self._queued_chunks: set[int] = set()
        # Blocks to send: [packet templates, block number, next index], stamped when sent.
        self._data: deque[list] = deque()
        self._chunks = served.manifest_templates(self.max_datagram)
        self._queue_manifest(range(len(self._chunks)))
        # First pass: units in priority order; then repair rounds from reports.
        self._pending_units: list[int] = list(range(len(self.model.units)))
        self._wanted: tuple | None = None
        self._pass_done_at: float | None = None
        self._last_missing: tuple[int, ...] | None = None
        self._last_report_expected = 0
        self._closing_since: float | None = None
        self._close_tries = 0
        self._wake_at: float | None = None

    # ------------------------------------------------------------ input

    def receive(self, packet: wire.Packet, now: float) -> None:
        self.last_heard = now
        if self.closed:
            return
        if isinstance(packet, wire.Echo):
            # The client did not hear the manifest start: send what it lacks again.
            self._queue_manifest(range(len(self._chunks)))
        elif isinstance(packet, wire.Report):
            self._on_report(packet)
        elif isinstance(packet, wire.Close):
            self._control.clear()
            self._data.clear()
            self._control.append(bytes(wire.CloseAck(self.connection_id)))
            self._finish(_reason_name(packet.reason))
        elif isinstance(packet, wire.CloseAck):
            if self._closing_since is not None:
                self._finish(self.close_reason or "closed")

    def _on_report(self, report: wire.Report) -> None:
        self.reported_loss, self.reported_burst = report.loss_rate, report.mean_burst
        if self.config.adaptive and report.expected > 0:
            channel = channel_key(report.loss_rate, max(report.mean_burst, 1.0))
            if channel != self.channel:
                self.channel = channel
                self._wanted = None  # the next block is protected for what was measured
        self._queue_manifest(c for c in report.missing_chunks if c < len(self._chunks))
        self._last_missing = tuple(u for u in report.missing_units if u < len(self.model.units))
        self._last_report_expected = max(self._last_report_expected, report.expected)

    def _queue_manifest(self, chunks) -> None:
        queued, control = self._queued_chunks, self._control
        for i in chunks:
            if i not in queued:
                queued.add(i)
                control.append(i)  # stamped (connection id, sequence) when it leaves

    # ------------------------------------------------------------ blocks

    def wanted_block(self) -> tuple | None:
        """The cache key of the next block, if the session is waiting for it to exist."""
        if self.closed or self._data or self._closing_since is not None:
            return None
        if self._wanted is None and self._pending_units:
            self._wanted = self.cache.key(self._pending_units, self.channel, self.config.equal)
        return self._wanted

    def _load_block(self, block: Block) -> None:
        unit_layers = [self.model.units[u].layer for u in block.unit_ids]
        templates = block.data_templates(min(unit_layers) + 1, max(unit_layers) + 1)
        number = self.block_number & 0xFFFF
        self._data.append([templates, number, 0])  # the next packet to send is [2]
        self.block_number += 1
        sent = set(block.unit_ids)
        self._pending_units = [u for u in self._pending_units if u not in sent]
        self._wanted = None

    def _next_round(self, now: float) -> None:
        """After a pass: repair what the client still lacks, or close."""
        if self._pass_done_at is None:
            self._pass_done_at = now
        heard_end = self._last_report_expected >= self.sequence
        self._wake_at = None
        # Wait for a report that saw the end of the pass (or four report periods).
        wait_until = self._pass_done_at + 4 * DEFAULT_REPORT_INTERVAL
        if not heard_end and now < wait_until:  # same sum as the timer: no float spin
            self._wake_at = wait_until
            return
        missing = self._last_missing if self._last_missing is not None else ()
        if missing and self.rounds < self.config.max_rounds:
            self.rounds += 1
            self._pending_units = sorted(missing)
            self._pass_done_at = None
            self._last_missing = None
        elif not missing and self._last_missing is not None:
            # The client has everything; it will close.  Wait for it (idle timeout).
            return
        elif self.rounds >= self.config.max_rounds:
            self._begin_close(wire.CloseReason.COMPLETE, "rounds exhausted", now)
        else:
            # No report since the pass ended: the idle timeout decides.
            self._wake_at = now + self.config.idle_timeout

    def _begin_close(self, reason: int, message: str, now: float) -> None:
        self._data.clear()
        self._control.clear()  # the manifest is of no use to a stream that ends
        self._queued_chunks.clear()
        self._closing_since = now
        self.close_reason = message
        self._close_tries += 1
        self._control.append(bytes(wire.Close(self.connection_id, reason, message)))

    def _finish(self, reason: str) -> None:
        if not self.closed:
            self.closed = True
            self.close_reason = reason

    # ------------------------------------------------------------ output

    def provide(self, now: float) -> None:
        """Load the next block if the cache has it (the adapter computes misses).

        Not while manifest chunks wait: they go first anyway, and a block loaded
        later is protected for the channel the client reported meanwhile.
        """
        if self._queued_chunks:
            return
        key = self.wanted_block()
        if key is not None:
            block = self.cache.get(key)
            if block is not None:
                self._load_block(block)
        if (
            not self._data
            and not self._pending_units
            and self._closing_since is None
            and not self.closed
        ):
            self._next_round(now)
            key = self.wanted_block()
            if key is not None and self.cache.get(key) is not None:
                self._load_block(self.cache.get(key))

    def datagrams_to_send(self, now: float) -> list[bytes]:
        out: list[bytes] = []
        self.provide(now)
        while True:
            if self._control:
                if not self._send_control(out, now):
                    break
            elif self._data:
                if not self._send_data(out, now):
                    break
            else:
                break
        self.bytes_sent += sum(map(len, out))
        self.packets_sent += len(out)
        return out

    def _send_control(self, out: list[bytes], now: float) -> bool:
        """Control datagrams and manifest chunks, as many as the bucket allows, into ``out``.

        A chunk is queued as its index and stamped as it leaves.  False if the
        bucket allowed none.
        """
        bucket, queue, queued = self.bucket, self._control, self._queued_chunks
        chunks, cid, stamp = self._chunks, self.connection_id, wire.stamp_manifest
        trailer = wire.CRC.size
        bucket.refill(now)
        sent = 0
        while queue:
            head = queue[0]
            chunk = type(head) is int
            size = len(chunks[head]) + trailer if chunk else len(head)
            if bucket.tokens + 1e-6 < size:  # the slack of TokenBucket.take
                break
            bucket.tokens = max(bucket.tokens - size, 0.0)
            queue.popleft()
            if chunk:
                out.append(stamp(chunks[head], cid, self.sequence & 0xFFFFFFFF))
                queued.discard(head)
                self.sequence += 1
            else:
                out.append(head)
            sent += 1
        return sent > 0

    def _send_data(self, out: list[bytes], now: float) -> bool:
        """Stamp as many queued data packets as the bucket allows into ``out``.

        The hot path of a stream (a tight loop rather than one trip through
        :meth:`datagrams_to_send` per packet).  False if the bucket allowed none.
        """
        bucket, queue, cid, stamp = self.bucket, self._data, self.connection_id, wire.stamp_data
        trailer, base = wire.CRC.size, self.sequence
        bucket.refill(now)
        tokens = bucket.tokens
        sent = 0
        while queue:
            entry = queue[0]
            templates, number, index = entry
            end = len(templates)
            while index < end:
                size = len(templates[index]) + trailer
                if tokens + 1e-6 < size:  # the slack of TokenBucket.take
                    break
                tokens = max(tokens - size, 0.0)
                out.append(stamp(templates[index], cid, (base + sent) & 0xFFFFFFFF, number))
                index += 1
                sent += 1
            entry[2] = index
            if index < end:
                break
            queue.popleft()
        bucket.tokens = tokens
        self.sequence += sent
        if not queue:
            self.provide(now)
        return sent > 0

    def get_timer(self) -> float | None:
        if self.closed:
            return self.bucket.when(self.max_datagram) if self._control else None
        times = [self.last_heard + self.config.idle_timeout]
        if self._control:
            times.append(self.bucket.when(self.max_datagram))
        elif self._data:
            times.append(self.bucket.when(self.max_datagram))
        elif self._closing_since is not None:
            times.append(self._closing_since + 0.5)
        elif (key := self.wanted_block()) is not None:
            if self.cache.get(key) is not None:  # computed since: send it
                times.append(self.bucket.when(self.max_datagram))
        elif self._wake_at is not None:
            times.append(self._wake_at)
        return min(times)

    def handle_timer(self, now: float) -> None:
        if self.closed:
            return
        # Timers compare against the same sums get_timer returns, so a float
        # rounding can never leave a due timer unhandled (and the caller spinning).
        if now >= self.last_heard + self.config.idle_timeout:
            self._finish("idle timeout")
            return
        if self._closing_since is not None and now >= self._closing_since + 0.5:
            if self._close_tries >= 3:
                self._finish(self.close_reason + " (close not acknowledged)")
            else:
                self._begin_close(wire.CloseReason.COMPLETE, self.close_reason, now)
        self.provide(now)

    def shutdown(self, now: float) -> None:
        if not self.closed and self._closing_since is None:
            self._begin_close(wire.CloseReason.SHUTDOWN, "server shutting down", now)

    def ended(self, now: float) -> SessionEnded:
        return SessionEnded(
            self.connection_id, self.address, self.model.name, self.bytes_sent,
            self.packets_sent, now - self.started, self.reported_loss, self.reported_burst,
            self.close_reason, self.rounds,
        )  # fmt: skip


def _reason_name(reason: int) -> str:
    try:
        return wire.CloseReason(reason).name.lower()
    except ValueError:
        return f"reason {reason}"


class ServerEndpoint:
    """Every client of one server socket: address validation, then one session each.

    A loop turn costs what the sessions due in it cost, not what all of them
    do: each session's timer sits in a heap, and a session is visited (its
    datagrams stamped, its timer recomputed) only when that timer is due,
    when a datagram of its peer arrived, or when the block it waits for has
    been computed.
    """

    def __init__(
        self,
        models: dict[str, StreamableModel | ServedModel],
        config: ServerConfig | None = None,
        secret: bytes | None = None,
    ):
        self.config = config or ServerConfig()
        self.models = {
            name: m if isinstance(m, ServedModel) else ServedModel(m, self.config)
            for name, m in models.items()
        }
        self.cookies = wire.CookieJar(secret or os.urandom(32), self.config.cookie_lifetime)
        self.sessions: dict[int, ServerSession] = {}
        self._unvalidated: OrderedDict[Address, list[int]] = OrderedDict()
        self._replies: deque[tuple[bytes, Address]] = deque()
        self._events: deque[Event] = deque()
        self.dropped = 0  # datagrams that did not parse or had no session
        self.refused = 0  # answers withheld by the amplification limit
        # Scheduling.  ``_due_at[cid]`` is a session's timer as last computed, with
        # one valid ``(due, order, cid)`` entry in the heap ``_timers`` (others with
        # that cid are stale and skipped); ``_touched`` the sessions to visit next
        # (an ordered set); ``_waiting`` those whose next block is not cached yet.
        self._timers: list[tuple[float, int, int]] = []
        self._due_at: dict[int, float] = {}
        self._order = itertools.count()
        self._touched: dict[int, None] = {}
        self._waiting: dict[int, None] = {}
        self._clock = -math.inf  # the latest ``now`` the caller gave

    # ------------------------------------------------------------ input

    def receive_datagram(self, data: bytes, addr: Address, now: float) -> None:
        self._clock = max(self._clock, now)
        try:
            packet = wire.parse_datagram(data)
        except ProtocolError:
            self.dropped += 1
            return
        cid = packet.connection_id
        session = self.sessions.get(cid)
        if session is not None:
            if session.address != addr:
                self.dropped += 1  # no migration: another address cannot speak for it
                return
            session.receive(packet, now)
            self._touched[cid] = None
            return
        if isinstance(packet, wire.Request):
            self._count_received(addr, len(data))
            if packet.model not in self.models:
                self._reply(wire.Error(cid, wire.ErrorCode.UNKNOWN_MODEL,
                                       f"no model {packet.model!r}"), addr)  # fmt: skip
            else:
                self._reply(wire.Challenge(cid, self.cookies.issue(addr, cid, now)), addr)
        elif isinstance(packet, wire.Echo):
            self._count_received(addr, len(data))
            if not self.cookies.valid(packet.cookie, addr, cid, now):
                self._reply(wire.Error(cid, wire.ErrorCode.BAD_COOKIE, "invalid cookie"), addr)
            elif packet.model not in self.models:
                self._reply(wire.Error(cid, wire.ErrorCode.UNKNOWN_MODEL,
                                       f"no model {packet.model!r}"), addr)  # fmt: skip
            elif len(self.sessions) >= self.config.max_sessions:
                self._reply(wire.Error(cid, wire.ErrorCode.BUSY, "server busy"), addr)
            else:
                self._unvalidated.pop(addr, None)
                self.sessions[cid] = ServerSession(
                    cid, addr, self.models[packet.model], packet.max_datagram, self.config, now
                )
                self._touched[cid] = None
                self._events.append(SessionStarted(cid, addr, packet.model))
        elif isinstance(packet, wire.Close):
            # A close for a session already gone (our ack was lost): ack again; it
            # is smaller than the close, so it amplifies nothing.
            self._replies.append((bytes(wire.CloseAck(cid)), addr))
        else:
            self.dropped += 1

    def _count_received(self, addr: Address, size: int) -> None:
        counts = self._unvalidated.pop(addr, None) or [0, 0]
        counts[0] += size
        self._unvalidated[addr] = counts
        while len(self._unvalidated) > MAX_UNVALIDATED_ADDRESSES:
            self._unvalidated.popitem(last=False)

    def _reply(self, packet: wire.Packet, addr: Address) -> None:
        data = bytes(packet)
        counts = self._unvalidated.get(addr)
        if counts is None or counts[1] + len(data) > AMPLIFICATION_FACTOR * counts[0]:
            self.refused += 1
            return
        if len(self._replies) >= MAX_PENDING_REPLIES:
            self.refused += 1
            return
        counts[1] += len(data)
        self._replies.append((data, addr))

    def unvalidated_bytes(self, addr: Address) -> tuple[int, int]:
        """``(received, sent)`` to an address not yet validated (0, 0 if unknown)."""
        counts = self._unvalidated.get(addr, [0, 0])
        return counts[0], counts[1]

    # ------------------------------------------------------------ blocks

    def wanted_blocks(self) -> list[tuple[BlockCache, tuple]]:
        """Blocks sessions wait for that are not cached yet: compute them off the loop."""
        out, seen = [], set()
        for cid in self._waiting:
            session = self.sessions[cid]
            key = session.wanted_block()
            if key is not None and session.cache.get(key) is None:
                ident = (id(session.cache), key)
                if ident not in seen:
                    seen.add(ident)
                    out.append((session.cache, key))
        return out

    def compute_wanted_blocks(self) -> int:
        """Compute every wanted block here (tests and studies, with no event loop)."""
        wanted = self.wanted_blocks()
        for cache, key in wanted:
            cache.compute(key)
        return len(wanted)

    # ------------------------------------------------------------ output

    def batches_to_send(self, now: float) -> Iterator[tuple[list[bytes], Address]]:
        """What may leave now (paced), grouped: ``(datagrams, address)`` per peer, in order.

        Answers to unvalidated addresses come first, then each session's
        datagrams together, so that an adapter can hand a group to the kernel
        in one call (UDP segmentation offload); sending the groups' datagrams
        one by one in this order is the same stream.  A generator: a session's
        datagrams are stamped when the caller asks for them, so one session's
        are in memory at a time, and the caller may wait between groups (a
        session touched meanwhile is visited again by the next call).
        """
        self._clock = max(self._clock, now)
        while self._replies:
            data, addr = self._replies.popleft()
            yield [data], addr
        self._collect_due(now)
        self._wake_waiting()
        visit = list(self._touched)
        self._touched.clear()
        ended = []
        for cid in visit:
            session = self.sessions.get(cid)
            if session is None:
                continue
            datagrams = session.datagrams_to_send(now)
            self._schedule(cid, session)
            if datagrams:
                yield datagrams, session.address
            if session.closed and not session._control:
                ended.append(cid)
        self._reap(now, ended)

    def datagrams_to_send(self, now: float) -> list[tuple[bytes, Address]]:
        """:meth:`batches_to_send` one ``(datagram, address)`` pair at a time."""
        return [(data, addr) for group, addr in self.batches_to_send(now) for data in group]

    def get_timer(self) -> float | None:
        """The next time anything is due: the latest ``now`` given, if something is already."""
        self._wake_waiting()
        if self._replies or self._touched:
            return self._clock
        timers, due_at = self._timers, self._due_at
        while timers and due_at.get(timers[0][2]) != timers[0][0]:
            heapq.heappop(timers)  # stale: that session's timer moved since
        return timers[0][0] if timers else None

    def handle_timer(self, now: float) -> None:
        self._clock = max(self._clock, now)
        self._collect_due(now)
        ended = []
        for cid in self._touched:
            session = self.sessions.get(cid)
            if session is not None:
                session.handle_timer(now)
                if session.closed and not session._control:
                    ended.append(cid)
        self._reap(now, ended)

    def _collect_due(self, now: float) -> None:
        """Sessions whose timer is due join the ones to visit."""
        timers, due_at, touched = self._timers, self._due_at, self._touched
        while timers and timers[0][0] <= now:
            due, _, cid = heapq.heappop(timers)
            if due_at.get(cid) == due:
                del due_at[cid]
                touched[cid] = None

    def _wake_waiting(self) -> None:
        """Sessions whose awaited block has been computed since are visited next."""
        for cid in [c for c in self._waiting if self._block_ready(self.sessions[c])]:
            del self._waiting[cid]
            self._touched[cid] = None

    @staticmethod
    def _block_ready(session: ServerSession) -> bool:
        key = session.wanted_block()
        return key is None or session.cache.get(key) is not None

    def _schedule(self, cid: int, session: ServerSession) -> None:
        """After a visit: the session's timer into the heap, and whether it waits for a block."""
        due = session.get_timer()
        if due is None:
            self._due_at.pop(cid, None)
        elif self._due_at.get(cid) != due:
            self._due_at[cid] = due
            heapq.heappush(self._timers, (due, next(self._order), cid))
            if len(self._timers) > 4 * len(self.sessions) + 1024:  # mostly stale: rebuild
                self._timers = [(t, next(self._order), c) for c, t in self._due_at.items()]
                heapq.heapify(self._timers)
        if self._block_ready(session):
            self._waiting.pop(cid, None)
        else:
            self._waiting[cid] = None

    def _reap(self, now: float, ended: list[int]) -> None:
        """Forget sessions that are closed with nothing left to send."""
        for cid in ended:
            session = self.sessions.pop(cid, None)
            if session is not None:  # not reaped already while a caller waited
                self._due_at.pop(cid, None)
                self._waiting.pop(cid, None)
                self._touched.pop(cid, None)
                self._events.append(session.ended(now))

    def shutdown(self, now: float) -> None:
        self._clock = max(self._clock, now)
        for cid, session in self.sessions.items():
            session.shutdown(now)
            self._touched[cid] = None

    def next_event(self) -> Event | None:
        return self._events.popleft() if self._events else None


# --------------------------------------------------------------------------- client


@dataclass
class LossMeter:
    """Loss rate and mean burst length from data sequence numbers.

    A gap between the highest sequence seen and a new one is a burst of that
    many losses; a late packet that fills part of a gap counts as received
    (and no longer lost), without splitting the burst's count.
    """

    received: int = 0
    expected: int = 0
    bursts: int = 0
    _late: int = 0
    _seen: set = field(default_factory=set)

    def packet(self, sequence: int) -> bool:
        """Count one arrival; False for a duplicate."""
        if sequence in self._seen:
            return False
        self._seen.add(sequence)
        if len(self._seen) > 65536:  # bounded: forget the oldest half
            cutoff = self.expected - 32768
            self._seen = {s for s in self._seen if s >= cutoff}
        if sequence >= self.expected:
            if sequence > self.expected:
                self.bursts += 1
            self.expected = sequence + 1
        self.received += 1
        return True

    @property
    def lost(self) -> int:
        return max(self.expected - self.received, 0)

    @property
    def loss_rate(self) -> float:
        return self.lost / self.expected if self.expected else 0.0

    @property
    def mean_burst(self) -> float:
        return self.lost / self.bursts if self.bursts and self.lost else 0.0


class _OpenBlock:
    def __init__(self, first: wire.Data, manifest: Manifest):
        self.n = first.n_packets
        self.m = len(first.payload)
        self.runs = first.runs
        self.unit_ids = tuple(range(first.first_unit, first.first_unit + first.unit_count))
        if self.unit_ids[-1] >= manifest.n_units:
            raise ProtocolError("data: units beyond the manifest's table")
        self.plan = block_plan(manifest.unit_sizes, self.unit_ids, self.runs, self.n, self.m)
        self.rows = np.zeros((self.n, self.m), dtype=np.uint8)
        self.received = np.zeros(self.n, dtype=bool)
        self.done = np.zeros(len(self.unit_ids), dtype=bool)
        self.signature = (first.first_unit, self.runs, self.n, self.m)
        self.base = first.sequence - first.index  # blocks go out in consecutive sequences


class ClientSession:
    """Request a model, validate, reassemble blocks, report, close.

    Parameters
    ----------
    model : name to request.
    now : the request time (``deadline`` counts from it).
    connection_id : 64-bit id; random if omitted.
    deadline : seconds until the client stops waiting and closes.
    """

    def __init__(
        self,
        model: str,
        now: float,
        connection_id: int | None = None,
        max_datagram: int = wire.DEFAULT_MAX_DATAGRAM,
        deadline: float = 10.0,
        report_interval: float = DEFAULT_REPORT_INTERVAL,
        max_manifest_bytes: int = 1 << 26,
    ):
        self.model = model
        self.connection_id = (
            int.from_bytes(os.urandom(8), "big") if connection_id is None else connection_id
        )
        self.max_datagram = max_datagram
        self.started = now
        self.deadline_at = now + deadline
        self.report_interval = report_interval
        self.max_manifest_bytes = max_manifest_bytes
        self.state = "requesting"
        self.cookie: bytes | None = None
        self.manifest: Manifest | None = None
        self.meter = LossMeter()
        self.units: dict[int, bytes] = {}
        self.dropped = 0
        self.close_reason = ""
        self._chunks: dict[int, bytes] = {}
        self._chunk_count = 0
        self._manifest_total = 0
        self._blocks: OrderedDict[int, _OpenBlock] = OrderedDict()
        self._finished_blocks: OrderedDict[int, tuple] = OrderedDict()
        self._early: deque[wire.Data] = deque()
        self._out: deque[bytes] = deque()
        self._events: deque[Event] = deque()
        self._rto = INITIAL_RTO
        self._tries = 1
        self._retransmit_at = now + self._rto
        self._next_report = math.inf
        self._progress_at = now
        self._send_request()

    # ------------------------------------------------------------ output helpers

    def _send_request(self) -> None:
        self._out.append(
            bytes(
                wire.Request.padded(
                    self.connection_id, self.model, REQUEST_PADDED_SIZE, self.max_datagram
                )
            )  # fmt: skip
        )

    def _send_echo(self) -> None:
        self._out.append(
            bytes(wire.Echo(self.connection_id, self.cookie, self.model, self.max_datagram))
        )

    def _arm(self, now: float, reset: bool = False) -> None:
        if reset:
            self._rto, self._tries = INITIAL_RTO, 1
        else:
            self._rto, self._tries = min(2 * self._rto, MAX_RTO), self._tries + 1
        self._retransmit_at = now + self._rto

    # ------------------------------------------------------------ input

    def receive_datagram(self, data: bytes, addr: Address | None, now: float) -> None:
        try:
            packet = wire.parse_datagram(data)
        except ProtocolError:
            self.dropped += 1
            return
        if packet.connection_id != self.connection_id or self.state == "closed":
            self.dropped += 1
            return
        if len(data) > self.max_datagram:
            self.dropped += 1  # larger than we asked for: refuse to buffer it
            return
        try:
            self._dispatch(packet, now)
        except SGIError:  # inconsistent with the manifest or the block's other packets
            self.dropped += 1

    def _dispatch(self, packet: wire.Packet, now: float) -> None:
        if isinstance(packet, wire.Challenge):
            if self.state == "requesting":
                self.cookie = packet.cookie
                self.state = "validating"
                self._send_echo()
                self._arm(now, reset=True)
        elif isinstance(packet, wire.Error):
            if self.state in ("requesting", "validating"):
                self._events.append(ServerError(packet.code, packet.message))
                self._end(f"server error: {packet.message}", acknowledged=True)
        elif isinstance(packet, wire.ManifestChunk):
            self._on_chunk(packet, now)
        elif isinstance(packet, wire.Data):
            self._on_data(packet, now)
        elif isinstance(packet, wire.Close):
            self._out.append(bytes(wire.CloseAck(self.connection_id)))
            self._end(f"server closed: {packet.message or _reason_name(packet.reason)}", True)
        elif isinstance(packet, wire.CloseAck):
            if self.state == "closing":
                self._end(self.close_reason, acknowledged=True)
        else:
            self.dropped += 1

    def _on_chunk(self, chunk: wire.ManifestChunk, now: float) -> None:
        if self.state not in ("validating", "manifest", "streaming"):
            return
        self.meter.packet(chunk.sequence)
        if self.manifest is not None:
            return
        if chunk.total > self.max_manifest_bytes:
            raise ProtocolError(f"manifest of {chunk.total} bytes exceeds the client's limit")
        if self._chunk_count == 0:
            self._chunk_count, self._manifest_total = chunk.count, chunk.total
        elif (chunk.count, chunk.total) != (self._chunk_count, self._manifest_total):
            raise ProtocolError("manifest chunks disagree on the count or length")
        if chunk.count > chunk.total:
            raise ProtocolError("manifest has more chunks than bytes")
        if chunk.index not in self._chunks:
            stored = sum(len(c) for c in self._chunks.values())
            if stored + len(chunk.data) > self._manifest_total:
                raise ProtocolError("manifest chunks exceed the manifest length")
            self._chunks[chunk.index] = chunk.data
            self._progress_at = now
            if len(self._chunks) == max(self._chunk_count // 2, 1) and self._chunk_count > 1:
                # An early report, half-way: the loss it measured protects the first blocks.
                self._out.append(self._report(now))
        if self.state == "validating":
            self.state = "manifest"
            self._next_report = now + self.report_interval
        if len(self._chunks) == self._chunk_count:
            blob = b"".join(self._chunks[i] for i in range(self._chunk_count))
            if len(blob) != self._manifest_total:
                raise ProtocolError("manifest chunks do not add up to its length")
            try:
                self.manifest = Manifest.parse(blob, max_unit_bytes=self.max_manifest_bytes * 64)
            except ProtocolError:
                # A valid CRC on every chunk but a bad whole: start the manifest afresh.
                self._chunks.clear()
                self._chunk_count = 0
                raise
            self._chunks.clear()
            self.state = "streaming"
            self._out.append(self._report(now))  # and one when the manifest is complete
            self._events.append(ManifestReceived(self.manifest))
            while self._early:
                self._absorb(self._early.popleft(), now, counted=True)

    def _on_data(self, packet: wire.Data, now: float) -> None:
        if self.state not in ("manifest", "streaming", "validating"):
            return
        if self.manifest is None:
            if self.state == "validating":
                self.state = "manifest"  # the manifest's start was lost; data proves validation
                self._next_report = now + self.report_interval
            if len(self._early) < MAX_EARLY_PACKETS:
                self._early.append(packet)
            self.meter.packet(packet.sequence)
            return
        self._absorb(packet, now)

    def _absorb(self, packet: wire.Data, now: float, counted: bool = False) -> None:
        if not counted and not self.meter.packet(packet.sequence):
            return  # a duplicate
        finished = self._finished_blocks.get(packet.block)
        if finished is not None:
            if finished[0] == (packet.first_unit, packet.runs, packet.n_packets,
                               len(packet.payload)):  # fmt: skip
                finished[2][packet.index] = True  # arrived after FEC no longer needed it
            return
        block = self._blocks.get(packet.block)
        if block is None:
            block = _OpenBlock(packet, self.manifest)
            if len(self._blocks) >= MAX_OPEN_BLOCKS:
                self._blocks.popitem(last=False)  # the oldest block is given up
            self._blocks[packet.block] = block
        elif block.signature != (packet.first_unit, packet.runs, packet.n_packets,
                                 len(packet.payload)):  # fmt: skip
            raise ProtocolError(f"data: block {packet.block} changed its layout")
        if block.received[packet.index]:
            return
        block.rows[packet.index] = np.frombuffer(packet.payload, dtype=np.uint8)
        block.base = packet.sequence - packet.index
        block.received[packet.index] = True
        count = int(block.received.sum())
        thresholds = [w for _, w in block.runs]
        if count in thresholds or count >= max(thresholds):
            self._decode_block(packet.block, block)

    def _decode_block(self, number: int, block: _OpenBlock) -> None:
        units = recover_units(block.plan, block.rows, block.received)
        new = []
        for i, (u, data) in enumerate(zip(block.unit_ids, units, strict=True)):
            if data is not None and not block.done[i]:
                block.done[i] = True
                if u not in self.units:
                    self.units[u] = data
                    new.append(u)
        if block.done.all():
            del self._blocks[number]
            self._finished_blocks[number] = (block.signature, block.base, block.received)
            while len(self._finished_blocks) > 4096:
                self._finished_blocks.popitem(last=False)
        if new:
            from sgi.transport.streaming import layers_complete

            have = np.zeros(self.manifest.n_units, dtype=bool)
            have[list(self.units)] = True
            self._events.append(UnitsRecovered(tuple(new), layers_complete(self.manifest, have)))

    # ------------------------------------------------------------ status

    @property
    def complete(self) -> bool:
        return self.manifest is not None and len(self.units) == self.manifest.n_units

    def missing_units(self) -> list[int]:
        if self.manifest is None:
            return []
        return [u for u in range(self.manifest.n_units) if u not in self.units]

    @property
    def packets_recovered(self) -> int:
        """Lost packets of blocks whose every unit the FEC recovered anyway."""
        total = 0
        for _, base, received in self._finished_blocks.values():
            seqs = base + np.arange(received.size)
            total += int(np.sum(~received & (seqs < self.meter.expected)))
        return total

    def counters(self) -> dict[str, int]:
        return {
            "packets_received": self.meter.received,
            "packets_lost": self.meter.lost,
            "packets_recovered": self.packets_recovered,
        }

    def _report(self, now: float) -> bytes:
        room = (self.max_datagram - wire.OVERHEAD - wire._REPORT.size - 2) // 2
        chunks = []
        if self.manifest is None and self._chunk_count:
            # Chunks go out in order: a gap below the highest one seen is a loss; the
            # ones above are in flight, unless nothing has come for two report periods.
            stalled = now - self._progress_at > 2 * self.report_interval
            top = self._chunk_count if stalled else max(self._chunks, default=-1)
            chunks = [i for i in range(top) if i not in self._chunks][:room]
        units = self.missing_units()[: max(room - len(chunks), 0)]
        return bytes(
            wire.Report(self.connection_id, self.meter.received & 0xFFFFFFFF,
                        self.meter.lost & 0xFFFFFFFF, self.meter.expected & 0xFFFFFFFF,
                        float(np.float32(min(max(self.meter.loss_rate, 0.0), 1.0))),
                        float(np.float32(min(self.meter.mean_burst, 1e6))),
                        tuple(chunks), tuple(units))
        )  # fmt: skip

    # ------------------------------------------------------------ timers and output

    def close(self, reason: int, message: str, now: float) -> None:
        """Start the close handshake (the adapter calls it, or the session at the deadline)."""
        if self.state in ("closing", "closed"):
            return
        self.state = "closing"
        self.close_reason = message
        self._close_code = reason
        self._out.append(bytes(wire.Close(self.connection_id, reason, message)))
        self._arm(now, reset=True)

    def _end(self, reason: str, acknowledged: bool) -> None:
        if self.state != "closed":
            self.state = "closed"
            self.close_reason = reason
            self._events.append(StreamEnded(reason, acknowledged))

    def get_timer(self) -> float | None:
        if self.state == "closed":
            return None
        if self.state == "closing":
            return self._retransmit_at
        times = [self._retransmit_at, self.deadline_at]
        if self.state in ("manifest", "streaming"):
            times.append(self._next_report)
        return min(times)

    def handle_timer(self, now: float) -> None:
        if self.state == "closed":
            return
        if self.state == "closing":
            if now >= self._retransmit_at:
                if self._tries >= 3:
                    self._end(self.close_reason + " (close not acknowledged)", False)
                    return
                self._out.append(
                    bytes(wire.Close(self.connection_id, self._close_code, self.close_reason))
                )
                self._arm(now)
            return
        if now >= self.deadline_at:
            self.close(wire.CloseReason.DEADLINE, "deadline", now)
            return
        if self.state in ("requesting", "validating"):
            if now >= self._retransmit_at:
                if self._tries >= MAX_TRIES:
                    self._end("no answer from the server", False)
                    return
                self._send_request() if self.state == "requesting" else self._send_echo()
                self._arm(now)
            return
        # manifest / streaming
        if now >= self._next_report:
            self._out.append(self._report(now))
            self._next_report = now + self.report_interval
            self._retransmit_at = math.inf
        if self.complete:
            self.close(wire.CloseReason.COMPLETE, "complete", now)

    def datagrams_to_send(self, now: float) -> list[bytes]:
        if self.complete and self.state == "streaming":
            self.close(wire.CloseReason.COMPLETE, "complete", now)
        out = list(self._out)
        self._out.clear()
        return out

    def next_event(self) -> Event | None:
        return self._events.popleft() if self._events else None
