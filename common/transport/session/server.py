"""The server side of a stream: configuration, served models, one session per client, the endpoint.

:class:`ServerEndpoint` owns one server socket's worth of clients: it answers
requests statelessly (a cookie challenge, at most
:data:`AMPLIFICATION_FACTOR` times the bytes received from an address not yet
validated, and only as many a second as :data:`HANDSHAKE_RATE`: a flood's
datagrams beyond that are turned away on their header, unread), creates a
:class:`ServerSession` for each validated echo, and schedules the sessions
on a timer heap.  A :class:`ServerSession` sends the manifest, then the
model's units in FEC blocks paced by a
:class:`~sgi.transport.session.pacing.TokenBucket`, protected for the loss its
client reports, then repair rounds for what the client still lacks, then
closes.  A forward-only session (``ServerConfig.repair`` False, or a request
with ``repair`` False) sends each block once and no repair rounds: after the
pass it waits for a report that saw its end (answering only for missing
manifest chunks, without which nothing decodes), then closes.  Its state is
a :class:`~sgi.transport.session.state.ServerState`, moved only through the
table in :mod:`sgi.transport.session.state`.
"""

from __future__ import annotations

import heapq
import ipaddress
import itertools
import math
import os
from collections import OrderedDict, deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

from sgi.errors import ProtocolError, SGIError
from sgi.transport import wire
from sgi.transport.session.client import DEFAULT_REPORT_INTERVAL
from sgi.transport.session.events import Address, Event, SessionClosed, SessionStarted
from sgi.transport.session.pacing import SLACK, TokenBucket
from sgi.transport.session.state import SERVER_TRANSITIONS, ServerState, transition
from sgi.transport.streaming import (
    DEFAULT_BLOCK_CACHE_BYTES,
    Block,
    BlockBudget,
    BlockCache,
    StreamableModel,
    channel_key,
)

#: RFC 9000 section 8: before validation, at most this many bytes per byte received.
AMPLIFICATION_FACTOR = 3
#: Addresses whose unvalidated byte counts the server remembers (least recent dropped).
MAX_UNVALIDATED_ADDRESSES = 4096
#: An address without a session unheard for this many cookie lifetimes is forgotten:
#: no cookie it was given is valid by then and its allowance is full again, so
#: nothing it can do depends on the entry.  Without it every finished session's
#: address stayed (a retried CLOSE or REQUEST of a session already gone made a
#: new entry) until the table held MAX_UNVALIDATED_ADDRESSES of them (issue 15's soak).
UNVALIDATED_LIFETIMES = 1.0
#: Pre-validation answers queued at most (more are dropped, as a full socket would).
MAX_PENDING_REPLIES = 1024
#: Datagrams of no session (REQUEST, ECHO, CLOSE) read from one address: a burst
#: of this many, then this many a second; the rest are dropped before their CRC
#: is checked.  A client's handshake, its retries and fresh challenges included,
#: is a few; a flood from one socket is thousands a second, and each would cost
#: a parse, an HMAC and a send.
HANDSHAKE_BURST = 8
HANDSHAKE_RATE = 8.0
DEFAULT_MAX_SESSIONS = 256
#: Sessions one host (an IPv4 address, an IPv6 /64) may hold at once: one process
#: with many sockets is one host, and cannot take every slot.
DEFAULT_MAX_SESSIONS_PER_HOST = 4
#: Cookies whose echo opened a session, remembered until they expire, at most
#: (a replayed echo must not open a second one; when full, new sessions wait).
MAX_USED_COOKIES = 65536
#: Repair rounds after the first pass over the model.
DEFAULT_MAX_ROUNDS = 8
#: The token bucket holds at least this many seconds of the rate (and burst_datagrams).
BURST_SECONDS = 0.002
#: A session whose peer sends nothing for this long closes (seconds).
DEFAULT_IDLE_TIMEOUT = 10.0
#: A session whose peer's reports show nothing new received for this long closes
#: (seconds): reports alone do not hold a slot.
DEFAULT_PROGRESS_TIMEOUT = 10.0
#: Seconds between the tries of a CLOSE that is not acknowledged, and tries in all.
CLOSE_RETRY = 0.5
CLOSE_TRIES = 3
#: Datagram sizes below the server's largest are served rounded down to a multiple
#: of this: clients asking for every size between share a few block caches.
DATAGRAM_SIZE_STEP = 64
#: Packets a report must have seen before its loss replaces the prior: the report
#: a client sends when the manifest is whole saw one or two, and "no loss" from
#: them left the next blocks with no parity at all (at 5 % loss, layers whose
#: one packet was lost waited a report period for their repair).
MIN_ADAPT_PACKETS = 16
#: Blocks whose parity rows may wait behind later blocks' source rows (issue 14):
#: a block's source rows go at once, its parity after the source of up to this
#: many blocks more (or when there is no source left to send), so a lossless
#: client has every unit before any parity and its CLOSE cuts the parity off.
#: Well below the client's open blocks (64), so none is given up for waiting.
PARITY_WINDOW = 8


#: The datagram types an address without a session may send (the rest are dropped unread).
_NO_SESSION_TYPES = frozenset(
    {wire.PacketType.REQUEST, wire.PacketType.ECHO, wire.PacketType.CLOSE}
)
#: Where the connection id is among ``wire.HEADER``'s fields (after magic, version
#: and type), found from a datagram wire writes: the layout stays wire's.
_CID_FIELD = wire.HEADER.unpack_from(bytes(wire.CloseAck(0x5347495F43494421))).index(
    0x5347495F43494421
)


def first_pass_order(blocks, window: int = PARITY_WINDOW) -> list[tuple[int, int]]:
    """``[(block, row), ...]``: the order a forward-only first pass sends its rows in.

    ``blocks``: ``(n_packets, source_rows)`` per block in the order the pass
    builds them (``source_rows`` the block's largest w).  Each block's source
    rows go when it is built; its parity rows wait, behind the source of up to
    ``window`` later blocks (the oldest block's are then sent whole, before the
    next block's source), and once no source is left they go round robin, one
    row of each waiting block in turn.  This is the order
    :class:`ServerSession` sends (a test checks it on a real session), for the
    studies that lay a loss pattern over the wire's order (no repairs, no
    adaptation: nothing a report can change).
    """
    order: list[tuple[int, int]] = []
    waiting: deque[list[int]] = deque()
    for b, (n, source) in enumerate(blocks):
        if source < n:
            if len(waiting) >= window:
                old, start, end = waiting.popleft()
                order.extend((old, r) for r in range(start, end))
            order.extend((b, r) for r in range(source))
            waiting.append([b, source, n])
        else:
            order.extend((b, r) for r in range(n))
    while waiting:
        entry = waiting.popleft()
        order.append((entry[0], entry[1]))
        entry[1] += 1
        if entry[1] < entry[2]:
            waiting.append(entry)
    return order


@dataclass
class ServerConfig:
    """What every server session shares.

    ``rate`` in bytes per second per session; ``n_packets`` per FEC block;
    ``max_datagram`` the largest datagram sent (a client may ask for less);
    ``prior`` the (loss, burst) assumed before the first report;
    ``adaptive`` False keeps the prior for the whole stream (the baseline);
    ``equal`` protects with EEP instead of UEP; ``repair`` False makes every
    session forward-only (a client may ask for that itself); ``max_sessions`` in all and
    ``max_sessions_per_host`` from one host (:func:`host_key`);
    ``idle_timeout`` (nothing heard), ``progress_timeout`` (nothing new
    received by the peer, by its reports) and ``cookie_lifetime`` in seconds;
    ``block_cache_bytes`` bounds the blocks kept by every :class:`ServedModel`
    made with this config, all models and datagram sizes together
    (``block_budget``, least recently used out first).
    """

    rate: float = 2e6 / 8
    n_packets: int = 32
    max_datagram: int = wire.DEFAULT_MAX_DATAGRAM
    prior: tuple[float, float] = (0.05, 2.0)
    adaptive: bool = True
    equal: bool = False
    repair: bool = True
    max_sessions: int = DEFAULT_MAX_SESSIONS
    max_sessions_per_host: int = DEFAULT_MAX_SESSIONS_PER_HOST
    max_rounds: int = DEFAULT_MAX_ROUNDS
    idle_timeout: float = DEFAULT_IDLE_TIMEOUT
    progress_timeout: float = DEFAULT_PROGRESS_TIMEOUT
    burst_datagrams: int = 4
    cookie_lifetime: float = 10.0
    block_cache_bytes: int = DEFAULT_BLOCK_CACHE_BYTES
    block_budget: BlockBudget = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not 2 <= self.n_packets <= 255:
            raise SGIError(f"a block has 2..255 packets, not {self.n_packets}")
        if not 256 <= self.max_datagram <= wire.MAX_UDP_PAYLOAD:
            raise SGIError(f"datagram size must be 256..{wire.MAX_UDP_PAYLOAD}")
        if not (math.isfinite(self.rate) and self.rate > 0):
            raise SGIError(f"rate must be positive, got {self.rate}")
        if not 1 <= self.max_sessions_per_host:
            raise SGIError(f"sessions per host must be 1 or more, not {self.max_sessions_per_host}")
        if self.block_cache_bytes < self.n_packets * self.max_datagram:
            raise SGIError(
                f"the block cache must hold a block ({self.n_packets * self.max_datagram} bytes), "
                f"not {self.block_cache_bytes}"
            )
        self.block_budget = BlockBudget(self.block_cache_bytes)


def host_key(address: Address) -> str:
    """The host a session limit counts ``address`` under: an IPv4 address, an IPv6 /64.

    An IPv6 host is given a whole /64, so its addresses count as one;
    IPv4-mapped IPv6 addresses count as their IPv4 address.  A name that is
    not an IP address counts as itself.
    """
    try:
        ip = ipaddress.ip_address(address[0].split("%", 1)[0])
    except ValueError:
        return address[0]
    if ip.version == 6:
        if ip.ipv4_mapped is not None:
            return str(ip.ipv4_mapped)
        return str(ipaddress.ip_network(f"{ip}/64", strict=False))
    return str(ip)


def served_datagram_size(asked: int, largest: int) -> int:
    """The datagram size (bytes) a session uses for a client that can take ``asked`` bytes."""
    if asked >= largest:
        return largest
    return max(256, asked - asked % DATAGRAM_SIZE_STEP)


class ServedModel:
    """A model and the caches of its blocks, one per datagram size.

    Every cache draws on ``config.block_budget``: the blocks of all the models
    served with one config stay within ``config.block_cache_bytes`` together.
    """

    def __init__(self, model: StreamableModel, config: ServerConfig):
        self.model, self.config = model, config
        self._caches: dict[int, BlockCache] = {}
        self._manifests: dict[int, tuple[bytes, ...]] = {}

    def cache(self, max_datagram: int) -> BlockCache:
        """The cache of blocks for datagrams of ``max_datagram`` bytes (``wire.data_row_size``)."""
        if max_datagram not in self._caches:
            self._caches[max_datagram] = BlockCache(
                self.model,
                self.config.n_packets,
                wire.data_row_size(max_datagram),
                self.config.block_budget,
            )
        return self._caches[max_datagram]

    def manifest_templates(self, max_datagram: int) -> tuple[bytes, ...]:
        """The manifest as chunk templates (connection id, sequence 0) for ``stamp_manifest``.

        Made once per datagram size and shared by every session of the model.
        """
        if max_datagram not in self._manifests:
            blob = self.model.manifest
            step = wire.manifest_chunk_size(max_datagram)
            chunks = [blob[i : i + step] for i in range(0, len(blob), step)]
            self._manifests[max_datagram] = tuple(
                wire.ManifestChunk(0, i, len(chunks), len(blob), chunk).template()
                for i, chunk in enumerate(chunks)
            )
        return self._manifests[max_datagram]


class ServerSession:
    """One validated client: manifest, then paced blocks, repair rounds, close.

    The endpoint drives it: :meth:`receive` with each of its peer's packets,
    :meth:`datagrams_to_send`, :meth:`get_timer` and :meth:`handle_timer`.
    ``state`` is a :class:`ServerState`; ``close_reason`` says why it closed.
    """

    def __init__(
        self,
        connection_id: int,
        address: Address,
        served: ServedModel,
        max_datagram: int,
        config: ServerConfig,
        now: float,
        repair: bool = True,
    ):
        self.connection_id, self.address = connection_id, address
        #: False: forward-only (each block once, no repair rounds).
        self.repair = repair and config.repair
        self.served, self.config = served, config
        self.model = served.model
        self.max_datagram = served_datagram_size(max_datagram, config.max_datagram)
        self.cache = served.cache(self.max_datagram)
        # Depth: a few datagrams, or what the rate carries in a couple of milliseconds
        # when that is more (fast links: fewer trips through the loop, same rate).
        depth = max(config.burst_datagrams * self.max_datagram, config.rate * BURST_SECONDS)
        self.bucket = TokenBucket(config.rate, depth, now)
        self.state = ServerState.SENDING
        self.started = now
        self.last_heard = now
        # When the peer's reports last showed more received than ever before.
        self.last_progress = now
        self._most_received = 0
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
        # Rows to send: [packet templates, block number, next index, end, units or None],
        # stamped when sent; ``units`` on a block's last entry (its last row's
        # sequence is then recorded for them).  A block's parity rows (past its
        # largest w) wait in ``_parity`` (at most PARITY_WINDOW blocks'), its
        # source rows go first.
        self._data: deque[list] = deque()
        self._parity: deque[list] = deque()
        # Unit -> the sequence after the last row of the block that last carried it:
        # a report that saw that far and still lacks the unit lost it (NACK).
        self._sent_end: dict[int, int] = {}
        # Unit -> times sent again; units sent again on a NACK, before the pass ended.
        self._repairs: dict[int, int] = {}
        self.early_repairs = 0
        self._chunks = served.manifest_templates(self.max_datagram)
        self._queue_manifest(range(len(self._chunks)))
        # A pass: units in priority order first, then the ones reports say are missing.
        self._pending_units: list[int] = list(range(len(self.model.units)))
        self._wanted: tuple | None = None
        self._pass_done_at = 0.0  # when the state last went SENDING -> AWAITING_REPORT
        self._last_missing: tuple[int, ...] | None = None
        self._last_report_expected = 0
        # Forward-only: when a report last came, whether it lacked manifest chunks,
        # when a chunk last left, and the reports after the pass that lacked some.
        self._last_report_at = -math.inf
        self._peer_lacks_manifest = False
        self._last_chunk_at = -math.inf
        self._manifest_waits = 0
        self._close_sent_at = 0.0
        self._close_code = wire.CloseReason.COMPLETE
        self._close_tries = 0
        self._wake_at: float | None = None
        # Since when the session has had nothing to send but a block the server is
        # computing (None: it is not waiting): the progress timer stands still then.
        self._block_wait_since: float | None = None

    def _enter(self, state: ServerState) -> None:
        if state is not self.state:
            self.state = transition(SERVER_TRANSITIONS, self.state, state)

    # ------------------------------------------------------------ input

    def receive(self, packet: wire.Packet, now: float) -> None:
        """One parsed packet of this session's peer, arrived at ``now`` (seconds)."""
        self.last_heard = now
        if self.state is ServerState.CLOSED:
            return
        if isinstance(packet, wire.Report):
            self._on_report(packet, now)
        elif isinstance(packet, wire.Close):
            self._control.clear()
            self._data.clear()
            self._parity.clear()
            self._control.append(bytes(wire.CloseAck(self.connection_id)))
            self._set_closed(wire.close_reason_name(packet.reason))
        elif isinstance(packet, wire.CloseAck):
            if self.state is ServerState.CLOSING:
                self._set_closed(self.close_reason or "closed")

    def _on_report(self, report: wire.Report, now: float) -> None:
        # Progress: more received than any report said before, and no more than was sent.
        if self._most_received < report.received <= self.sequence:
            self._most_received = report.received
            self.last_progress = now
        self.reported_loss, self.reported_burst = report.loss_rate, report.mean_burst
        if self.config.adaptive and report.expected >= MIN_ADAPT_PACKETS:
            channel = channel_key(report.loss_rate, max(report.mean_burst, 1.0))
            if channel != self.channel:
                self.channel = channel
                self._wanted = None  # the next block is protected for what was measured
        self._queue_manifest(c for c in report.missing_chunks if c < len(self._chunks))
        self._last_report_at = now
        self._peer_lacks_manifest = bool(report.missing_chunks)
        if self._peer_lacks_manifest and self.state is ServerState.AWAITING_REPORT:
            self._manifest_waits += 1
        self._last_missing = tuple(u for u in report.missing_units if u < len(self.model.units))
        self._last_report_expected = max(self._last_report_expected, report.expected)
        if self.repair and self._last_missing:
            self._on_nack(self._last_missing, report.expected)

    def _on_nack(self, missing: tuple[int, ...], expected: int) -> None:
        """A report's missing units (it lists them only once it has the manifest).

        Parity still queued for blocks the client has whole is dropped.  While
        the pass goes on, a unit the client lacks although the report saw
        past the last row of its block (source and parity: the FEC could not
        recover it) is sent again at once, ahead of the units not sent yet
        that come after it, instead of after the pass (issue 16: a layer whose
        block lost a packet completed only with the last layer).  At most
        ``max_rounds`` times a unit; what is left is the pass's repair rounds'.
        """
        lacking, top = set(missing), max(missing)
        # The report lists the lowest ids first, and may stop short: above its
        # last, nothing is known.
        self._parity = deque(
            e for e in self._parity if not all(u < top and u not in lacking for u in e[4])
        )
        if self.state is not ServerState.SENDING:
            return
        ends, repairs, limit = self._sent_end, self._repairs, self.config.max_rounds
        lost = [
            u for u in missing if u in ends and ends[u] <= expected and repairs.get(u, 0) < limit
        ]
        if lost:
            for u in lost:
                repairs[u] = repairs.get(u, 0) + 1
            self.early_repairs += len(lost)
            self._queue_units(lost)

    def _queue_units(self, units: Iterable[int]) -> None:
        """Units to send (again), merged into the pending ones in priority (id) order."""
        units = set(units)
        for u in units:
            self._sent_end.pop(u, None)  # the earlier send says nothing of the next one
        self._pending_units = sorted(units.union(self._pending_units))
        self._wanted = None

    def _queue_manifest(self, chunks: Iterable[int]) -> None:
        queued, control = self._queued_chunks, self._control
        for i in chunks:
            if i not in queued:
                queued.add(i)
                control.append(i)  # stamped (connection id, sequence) when it leaves

    # ------------------------------------------------------------ blocks

    def wanted_block(self) -> tuple | None:
        """The cache key of the next block, if the session is waiting for it to exist."""
        if self.state is not ServerState.SENDING or self._data:
            return None
        if self._wanted is None and self._pending_units:
            self._wanted = self.cache.key(self._pending_units, self.channel, self.config.equal)
        return self._wanted

    def _load_block(self, block: Block) -> None:
        unit_layers = [self.model.units[u].layer for u in block.unit_ids]
        templates = block.data_templates(min(unit_layers) + 1, max(unit_layers) + 1)
        number = self.block_number & 0xFFFF
        n, source = len(templates), max(block.source_rows)
        # Rows past the largest w are parity alone: they wait (the next row to
        # send is [2], the entry ends before [3]).
        if source < n:
            if len(self._parity) >= PARITY_WINDOW:
                self._data.append(self._parity.popleft())
            self._data.append([templates, number, 0, source, None])
            self._parity.append([templates, number, source, n, block.unit_ids])
        else:
            self._data.append([templates, number, 0, n, block.unit_ids])
        self.block_number += 1
        sent = set(block.unit_ids)
        self._pending_units = [u for u in self._pending_units if u not in sent]
        self._wanted = None

    def _next_round(self, now: float) -> None:
        """After a pass: repair what the client still lacks, wait for it to close, or close."""
        if self.state is ServerState.SENDING:
            self._enter(ServerState.AWAITING_REPORT)
            self._pass_done_at = now
        heard_end = self._last_report_expected >= self.sequence
        self._wake_at = None
        # Wait for a report that saw the end of the pass (or four report periods).
        wait_until = self._pass_done_at + 4 * DEFAULT_REPORT_INTERVAL
        if not heard_end and now < wait_until:  # same sum as the timer: no float spin
            self._wake_at = wait_until
            self._enter(ServerState.AWAITING_REPORT)
            return
        if not self.repair:
            # No unit is sent again, but the manifest is: without it nothing decodes.
            # Close once a report after the last chunk sent lacks none (or after a wait).
            since = max(self._pass_done_at, self._last_chunk_at)
            wait_until = since + 4 * DEFAULT_REPORT_INTERVAL
            settled = (
                heard_end
                and not self._peer_lacks_manifest
                and self._last_report_at >= self._last_chunk_at
            )
            if not settled and now < wait_until and self._manifest_waits <= self.config.max_rounds:
                self._wake_at = wait_until
                self._enter(ServerState.AWAITING_REPORT)
                return
            self._send_close(wire.CloseReason.COMPLETE, "forward only: every block sent once", now)
            return
        missing = self._last_missing if self._last_missing is not None else ()
        if missing and self.rounds < self.config.max_rounds:
            self.rounds += 1
            self._queue_units(missing)
            self._last_missing = None
            self._enter(ServerState.SENDING)
        elif not missing and self._last_missing is not None:
            # The client has everything; it will close.  Wait for it (idle timeout).
            self._enter(ServerState.DELIVERED)
        elif self.rounds >= self.config.max_rounds:
            self._send_close(wire.CloseReason.COMPLETE, "rounds exhausted", now)
        else:
            # No report since the pass ended: the idle timeout decides.
            self._wake_at = now + self.config.idle_timeout
            self._enter(ServerState.AWAITING_REPORT)

    def _send_close(self, reason: int, message: str, now: float) -> None:
        """Queue a CLOSE (the first, or a retry) in place of anything still to send."""
        self._data.clear()
        self._parity.clear()
        self._control.clear()  # the manifest is of no use to a stream that closes
        self._queued_chunks.clear()
        self._close_sent_at = now
        self._close_code = reason
        self.close_reason = message
        self._close_tries += 1
        self._control.append(bytes(wire.Close(self.connection_id, reason, message)))
        self._enter(ServerState.CLOSING)

    def _set_closed(self, reason: str) -> None:
        if self.state is not ServerState.CLOSED:
            self._enter(ServerState.CLOSED)
            self.close_reason = reason

    def close(self, reason: int, message: str, now: float) -> None:
        """Start the close handshake: a CLOSE with ``reason`` (a ``wire.CloseReason``).

        Anything still queued is dropped; the CLOSE is sent again every
        :data:`CLOSE_RETRY` seconds until acknowledged, :data:`CLOSE_TRIES`
        times in all.  Nothing happens if the session is closing or closed.
        """
        if self.state not in (ServerState.CLOSING, ServerState.CLOSED):
            self._send_close(reason, message, now)

    # ------------------------------------------------------------ output

    def provide(self, now: float) -> None:
        """Load the next block if the cache has it (the adapter computes misses).

        Not while manifest chunks wait: they go first anyway, and a block loaded
        later is protected for the channel the client reported meanwhile.
        Then note whether the session now waits for a block being computed.
        """
        self._provide(now)
        self._note_block_wait(now)

    def _note_block_wait(self, now: float) -> None:
        """Start or end a wait for a server-side block: the progress timer is paused during one.

        Waiting: nothing to send (no control datagram, no row) but a block the
        cache does not have yet.  The peer cannot progress then, through no
        fault of its own; at the wait's end the progress deadline moves on by
        its length.  Only such a wait pauses the timer: a peer whose reports
        show nothing new while the server has datagrams for it (or has sent
        them all) is still held to the deadline, or reports alone would hold a
        slot again.
        """
        waiting = (
            self.state is ServerState.SENDING
            and not self._control
            and not self._data
            and (key := self.wanted_block()) is not None
            and self.cache.get(key) is None
        )
        if waiting and self._block_wait_since is None:
            self._block_wait_since = now
        elif not waiting and self._block_wait_since is not None:
            self.last_progress += max(0.0, now - self._block_wait_since)
            self._block_wait_since = None

    @property
    def waiting_for_block(self) -> bool:
        """Whether the session waits for a block being computed (its progress timer paused)."""
        return self._block_wait_since is not None

    def _provide(self, now: float) -> None:
        if self._queued_chunks:
            return
        key = self.wanted_block()
        block = None if key is None else self.cache.get(key)
        if block is not None:
            self._load_block(block)
        elif not self._data and self._parity_due:
            self._data.append(self._next_parity_row())
        between_passes = self.state in (
            ServerState.SENDING,
            ServerState.AWAITING_REPORT,
            ServerState.DELIVERED,
        )
        if between_passes and not self._data and not self._pending_units and not self._parity:
            self._next_round(now)
            key = self.wanted_block()
            if key is not None and self.cache.get(key) is not None:
                self._load_block(self.cache.get(key))

    def _next_parity_row(self) -> list:
        """One row of deferred parity, the blocks' in turn (the oldest block first).

        A client that lost a row of the third block needs one of that block's
        parity rows, not thirty of the first's: round robin gives every block
        its first parity rows soon.  The row is the block's last entry when it
        is the block's last row.
        """
        templates, number, start, end, units = self._parity.popleft()
        if start + 1 < end:
            self._parity.append([templates, number, start + 1, end, units])
            units = None
        return [templates, number, start, start + 1, units]

    @property
    def _parity_due(self) -> bool:
        """Deferred parity may go: no source is left to send in this pass.

        Not while a block of source is being computed: its rows come first.
        """
        return bool(self._parity) and (
            self.state is not ServerState.SENDING or not self._pending_units
        )

    def datagrams_to_send(self, now: float) -> list[bytes]:
        """The datagrams the token bucket lets leave at ``now`` (seconds), in order.

        Control datagrams and manifest chunks first, then data packets, each
        stamped with the session's connection id and next sequence number;
        none longer than ``max_datagram`` bytes.  Call it after anything that
        may have queued some (a packet received, a timer handled, a block
        computed); an empty list means wait for :meth:`get_timer`.
        """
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
        self._note_block_wait(now)  # the last chunk or row may have left just now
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
            if not bucket.ready(size):
                break
            bucket.spend(size)
            queue.popleft()
            if chunk:
                out.append(stamp(chunks[head], cid, self.sequence & 0xFFFFFFFF))
                queued.discard(head)
                self.sequence += 1
                self._last_chunk_at = now
            else:
                out.append(head)
            sent += 1
        return sent > 0

    def _send_data(self, out: list[bytes], now: float) -> bool:
        """Stamp as many queued data packets as the bucket allows into ``out``.

        The hot path of a stream (a tight loop rather than one trip through
        :meth:`datagrams_to_send` per packet, on the bucket's tokens in a
        local, with the bucket's rules inlined).  False if the bucket allowed none.
        """
        bucket, queue, cid, stamp = self.bucket, self._data, self.connection_id, wire.stamp_data
        trailer, base = wire.CRC.size, self.sequence
        bucket.refill(now)
        tokens = bucket.tokens
        sent = 0
        while queue:
            entry = queue[0]
            templates, number, index, end, units = entry
            while index < end:
                size = len(templates[index]) + trailer  # never above the bucket's depth
                if tokens + SLACK < size:  # TokenBucket.ready
                    break
                tokens = max(tokens - size, 0.0)  # TokenBucket.spend
                out.append(stamp(templates[index], cid, (base + sent) & 0xFFFFFFFF, number))
                index += 1
                sent += 1
            entry[2] = index
            if index < end:
                break
            queue.popleft()
            if units is not None:  # the block's last row has left
                ends = self._sent_end
                for u in units:
                    ends[u] = base + sent
        bucket.tokens = tokens
        self.sequence += sent
        if not queue:
            self.provide(now)
        return sent > 0

    @property
    def forgettable(self) -> bool:
        """Closed with nothing left to send: the endpoint may forget the session."""
        return self.state is ServerState.CLOSED and not self._control

    def get_timer(self) -> float | None:
        """When (seconds) :meth:`handle_timer` or :meth:`datagrams_to_send` is due; None: never.

        The earliest of the idle timeout, the progress timeout (not while
        closing, nor while waiting for a block being computed), the bucket
        holding a full datagram (if anything waits to be sent), the next
        CLOSE retry, and the end of the wait for a report after a pass.
        """
        if self.state is ServerState.CLOSED:
            return self.bucket.when(self.max_datagram) if self._control else None
        times = [self.last_heard + self.config.idle_timeout]
        if self.state is not ServerState.CLOSING and self._block_wait_since is None:
            times.append(self.last_progress + self.config.progress_timeout)
        if self._control:
            times.append(self.bucket.when(self.max_datagram))
        elif self._data or self._parity_due:
            times.append(self.bucket.when(self.max_datagram))
        elif self.state is ServerState.CLOSING:
            times.append(self._close_sent_at + CLOSE_RETRY)
        elif (key := self.wanted_block()) is not None:
            if self.cache.get(key) is not None:  # computed since: send it
                times.append(self.bucket.when(self.max_datagram))
        elif self._wake_at is not None:
            times.append(self._wake_at)
        return min(times)

    def handle_timer(self, now: float) -> None:
        """Act on what is due at ``now`` (seconds): idle timeout, CLOSE retry, next round.

        Call it when :meth:`get_timer`'s time has come (calling it early does
        no harm), then :meth:`datagrams_to_send`.
        """
        if self.state is ServerState.CLOSED:
            return
        # Timers compare against the same sums get_timer returns, so a float
        # rounding can never leave a due timer unhandled (and the caller spinning).
        if now >= self.last_heard + self.config.idle_timeout:
            self._set_closed("idle timeout")
            return
        if (
            self.state is not ServerState.CLOSING
            and self._block_wait_since is None
            and now >= self.last_progress + self.config.progress_timeout
        ):
            # Heard from, but nothing more received: a held slot, not a stream.  One
            # CLOSE tells a real peer; none is waited for (the peer's timers end it).
            self._data.clear()
            self._parity.clear()
            self._control.clear()
            self._queued_chunks.clear()
            close = wire.Close(self.connection_id, wire.CloseReason.IDLE, "no progress")
            self._control.append(bytes(close))
            self._set_closed("no progress")
            return
        if self.state is ServerState.CLOSING and now >= self._close_sent_at + CLOSE_RETRY:
            if self._close_tries >= CLOSE_TRIES:
                self._set_closed(self.close_reason + " (close not acknowledged)")
            else:
                self._send_close(self._close_code, self.close_reason, now)
        self.provide(now)

    def closed_event(self, now: float) -> SessionClosed:
        """The :class:`SessionClosed` event of this session, forgotten at ``now``."""
        return SessionClosed(
            self.connection_id,
            self.address,
            self.model.name,
            self.bytes_sent,
            self.packets_sent,
            now - self.started,
            self.reported_loss,
            self.reported_burst,
            self.close_reason,
            self.rounds,
            self.early_repairs,
        )


class ServerEndpoint:
    """Every client of one server socket: address validation, then one session each.

    The adapter calls :meth:`receive_datagram` for every datagram,
    :meth:`batches_to_send` (or :meth:`datagrams_to_send`) for what may
    leave, :meth:`get_timer` and :meth:`handle_timer` for time, and
    :meth:`next_event` for sessions started and closed; blocks the sessions
    wait for are computed off the loop from :meth:`wanted_blocks`.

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
        self.sessions_per_host: dict[str, int] = {}
        # Cookies that opened a session, with when they expire (in issue order).
        self._used_cookies: OrderedDict[bytes, float] = OrderedDict()
        self._unvalidated: OrderedDict[Address, list[int]] = OrderedDict()
        self._replies: deque[tuple[bytes, Address]] = deque()
        self._events: deque[Event] = deque()
        self.dropped = 0  # datagrams that did not parse or had no session
        self.limited = 0  # datagrams of no session beyond their address's allowance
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

    def _parse_or_drop(self, data: bytes):
        """``data`` parsed (:func:`sgi.transport.wire.parse_datagram`), or None and counted in
        ``dropped`` when it does not parse."""
        try:
            return wire.parse_datagram(data)
        except ProtocolError:
            self.dropped += 1
            return None

    def receive_datagram(self, data: bytes, addr: Address, now: float) -> None:
        """One datagram ``data`` from ``addr``, arrived at ``now`` (seconds).

        A datagram that does not parse, or belongs to no session and opens
        none, is counted in ``dropped``; nothing a peer sends raises.  Call
        :meth:`batches_to_send` afterwards: the answer may be ready.
        """
        self._clock = max(self._clock, now)
        # The cheapest checks first (a flood costs what turning it away costs):
        # the length, magic and version, then a session's datagrams are parsed
        # for it; of the rest only the types that may open or end one, and only
        # as many as the address's handshake allowance, get a CRC check and a parse.
        if not wire.OVERHEAD <= len(data) <= wire.MAX_UDP_PAYLOAD:
            self.dropped += 1
            return
        head = wire.HEADER.unpack_from(data)
        magic, version, ptype, cid = head[0], head[1], head[2], head[_CID_FIELD]
        if magic != wire.MAGIC or version != wire.PROTOCOL_VERSION:
            self.dropped += 1
            return
        session = self.sessions.get(cid)
        if session is not None:
            if session.address != addr:
                self.dropped += 1  # no migration: another address cannot speak for it
                return
            packet = self._parse_or_drop(data)
            if packet is None:
                return
            session.receive(packet, now)
            self._touched[cid] = None
            return
        if ptype not in _NO_SESSION_TYPES:
            self.dropped += 1  # a session's datagram, and no such session
            return
        if not self._admit(addr, now):
            self.limited += 1
            return
        packet = self._parse_or_drop(data)
        if packet is None:
            return
        if isinstance(packet, wire.Request):
            self._count_received(addr, len(data))
            if packet.model not in self.models:
                unknown = f"no model {packet.model!r}"
                self._reply(wire.Error(cid, wire.ErrorCode.UNKNOWN_MODEL, unknown), addr)
            else:
                self._reply(wire.Challenge(cid, self.cookies.issue(addr, cid, now)), addr)
        elif isinstance(packet, wire.Echo):
            self._count_received(addr, len(data))
            host = host_key(addr)
            self._expire_cookies(now)
            if not self.cookies.valid(packet.cookie, addr, cid, now):
                self._reply(wire.Error(cid, wire.ErrorCode.BAD_COOKIE, "invalid cookie"), addr)
            elif packet.cookie in self._used_cookies:
                # A replay: the session this echo opened is over.
                self._reply(wire.Error(cid, wire.ErrorCode.BAD_COOKIE, "cookie used"), addr)
            elif packet.model not in self.models:
                unknown = f"no model {packet.model!r}"
                self._reply(wire.Error(cid, wire.ErrorCode.UNKNOWN_MODEL, unknown), addr)
            elif self.sessions_per_host.get(host, 0) >= self.config.max_sessions_per_host:
                busy = "too many sessions from this address"
                self._reply(wire.Error(cid, wire.ErrorCode.BUSY, busy), addr)
            elif (
                len(self.sessions) >= self.config.max_sessions
                or len(self._used_cookies) >= MAX_USED_COOKIES
            ):
                self._reply(wire.Error(cid, wire.ErrorCode.BUSY, "server busy"), addr)
            else:
                self._unvalidated.pop(addr, None)
                self._used_cookies[packet.cookie] = now + self.config.cookie_lifetime
                self.sessions_per_host[host] = self.sessions_per_host.get(host, 0) + 1
                self.sessions[cid] = ServerSession(
                    cid,
                    addr,
                    self.models[packet.model],
                    packet.max_datagram,
                    self.config,
                    now,
                    repair=packet.repair,
                )
                self._touched[cid] = None
                self._events.append(SessionStarted(cid, addr, packet.model))
        elif isinstance(packet, wire.Close):
            # A close for a session already gone (our ack was lost): ack again; it
            # is smaller than the close, so it amplifies nothing.
            self._replies.append((bytes(wire.CloseAck(cid)), addr))
        else:
            self.dropped += 1

    def _expire_cookies(self, now: float) -> None:
        """Forget used cookies too old to be valid anyway (the oldest come first)."""
        used = self._used_cookies
        while used and next(iter(used.values())) < now:
            used.popitem(last=False)

    def _address(self, addr: Address, now: float) -> list:
        """``[received, sent, allowance]`` of an address without a session, made most recent.

        ``allowance`` a :class:`TokenBucket` of datagrams (:data:`HANDSHAKE_BURST`,
        :data:`HANDSHAKE_RATE`).  Addresses not admitted for
        :data:`UNVALIDATED_LIFETIMES` cookie lifetimes are forgotten first
        (:meth:`_expire_unvalidated`), then the least recent of more than
        :data:`MAX_UNVALIDATED_ADDRESSES`.
        """
        known = self._unvalidated
        entry = known.get(addr)
        if entry is None:
            self._expire_unvalidated(now)
            entry = [0, 0, TokenBucket(HANDSHAKE_RATE, HANDSHAKE_BURST, now)]
            known[addr] = entry
            while len(known) > MAX_UNVALIDATED_ADDRESSES:
                known.popitem(last=False)
        else:
            known.move_to_end(addr)
        return entry

    def _expire_unvalidated(self, now: float) -> None:
        """Forget addresses without a session whose allowance was last drawn on long ago.

        The table is in order of use, so the stale ones are at its front; an
        entry's allowance stamp is when it was last admitted (seconds).
        """
        known = self._unvalidated
        horizon = now - UNVALIDATED_LIFETIMES * self.config.cookie_lifetime
        while known:
            oldest = next(iter(known.values()))
            if oldest[2].stamp >= horizon:
                break
            known.popitem(last=False)

    def _admit(self, addr: Address, now: float) -> bool:
        """Whether one more datagram of no session from ``addr`` is read (its allowance)."""
        return self._address(addr, now)[2].take(1, now)

    def _count_received(self, addr: Address, size: int) -> None:
        self._address(addr, self._clock)[0] += size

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
        """What may leave at ``now`` (seconds, paced), as ``(datagrams, address)`` per peer.

        Each session's datagrams together, so that an adapter can hand a group
        to the kernel in one call (UDP segmentation offload), then the answers
        to addresses without a session (the streams already served come before
        new-address work); sending the groups' datagrams one by one in this
        order is the same stream.  A generator: a session's
        datagrams are stamped when the caller asks for them, so one session's
        are in memory at a time, and the caller may wait between groups (a
        session touched meanwhile is visited again by the next call).  Call
        it after :meth:`receive_datagram` and :meth:`handle_timer`, and when
        a wanted block has been computed.
        """
        self._clock = max(self._clock, now)
        self._collect_due(now)
        self._wake_waiting()
        visit = list(self._touched)
        self._touched.clear()
        closed = []
        for cid in visit:
            session = self.sessions.get(cid)
            if session is None:
                continue
            datagrams = session.datagrams_to_send(now)
            self._schedule(cid, session)
            if datagrams:
                yield datagrams, session.address
            if session.forgettable:
                closed.append(cid)
        self._forget(now, closed)
        while self._replies:
            data, addr = self._replies.popleft()
            yield [data], addr

    def datagrams_to_send(self, now: float) -> list[tuple[bytes, Address]]:
        """:meth:`batches_to_send` as a list of ``(datagram, address)`` pairs."""
        return [(data, addr) for group, addr in self.batches_to_send(now) for data in group]

    def get_timer(self) -> float | None:
        """The next time (seconds) anything is due; None if nothing ever is.

        The latest ``now`` given if something is due already (an answer
        queued, a session touched, a block computed).  Call
        :meth:`handle_timer` then, or earlier when a datagram arrives.
        """
        self._wake_waiting()
        if self._replies or self._touched:
            return self._clock
        timers, due_at = self._timers, self._due_at
        while timers and due_at.get(timers[0][2]) != timers[0][0]:
            heapq.heappop(timers)  # stale: that session's timer moved since
        return timers[0][0] if timers else None

    def handle_timer(self, now: float) -> None:
        """Let the sessions due by ``now`` (seconds) act: timeouts, CLOSE retries, next rounds.

        Then call :meth:`batches_to_send` for what they queued.
        """
        self._clock = max(self._clock, now)
        self._collect_due(now)
        closed = []
        for cid in self._touched:
            session = self.sessions.get(cid)
            if session is not None:
                session.handle_timer(now)
                if session.forgettable:
                    closed.append(cid)
        self._forget(now, closed)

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

    def _forget(self, now: float, closed: list[int]) -> None:
        """Forget sessions that are closed with nothing left to send."""
        for cid in closed:
            session = self.sessions.pop(cid, None)
            if session is not None:  # not forgotten already while a caller waited
                host = host_key(session.address)
                left = self.sessions_per_host[host] - 1
                if left:
                    self.sessions_per_host[host] = left
                else:
                    del self.sessions_per_host[host]
                self._due_at.pop(cid, None)
                self._waiting.pop(cid, None)
                self._touched.pop(cid, None)
                self._events.append(session.closed_event(now))

    def close(self, now: float) -> None:
        """Close every session (the server is stopping), at ``now`` (seconds).

        Each sends a CLOSE with reason SHUTDOWN; keep driving the endpoint
        until ``sessions`` is empty (acknowledged, or given up after the retries).
        """
        self._clock = max(self._clock, now)
        for cid, session in self.sessions.items():
            session.close(wire.CloseReason.SHUTDOWN, "server shutting down", now)
            self._touched[cid] = None

    def next_event(self) -> Event | None:
        """The oldest event not yet taken, or None: :class:`SessionStarted`, :class:`SessionClosed`.

        Call it until None after every other call.
        """
        return self._events.popleft() if self._events else None
