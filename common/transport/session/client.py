"""The client side of a stream: request, validation, reassembly of blocks, reports, close.

:class:`ClientSession` requests a model, answers the server's cookie
challenge, gathers the manifest, recovers units from the FEC blocks as their
packets arrive (any ``w`` of a block's packets recover the units of that
protection), reports loss and what is missing every ``report_interval``
seconds, and closes when it has every unit or its deadline passes.  Its state
is a :class:`~sgi.transport.session.state.ClientState`, moved only through
the table in :mod:`sgi.transport.session.state`.  :class:`LossMeter` measures
the loss rate and burst lengths its reports carry.
"""

from __future__ import annotations

import math
import os
from collections import OrderedDict, deque
from dataclasses import dataclass, field

import numpy as np

from sgi.errors import ProtocolError, SGIError
from sgi.transport import wire
from sgi.transport.session.events import (
    Address,
    Event,
    ManifestReceived,
    ServerError,
    StreamClosed,
    UnitsRecovered,
)
from sgi.transport.session.state import CLIENT_TRANSITIONS, ClientState, transition
from sgi.transport.streaming import Manifest, block_plan, layers_complete, recover_units

#: Requests are padded to this size (QUIC pads its first Initial to 1200 bytes).
REQUEST_PADDED_SIZE = 1200
#: Seconds between the client's reports (the server waits four of them after a pass).
DEFAULT_REPORT_INTERVAL = 0.25
#: Blocks a client keeps rows of at once, and data packets it buffers before the manifest.
MAX_OPEN_BLOCKS = 64
MAX_EARLY_PACKETS = 2048
#: The client's first retransmission timeout (doubling up to MAX_RTO), and tries.
#: A lossy channel in bursts loses tries together: a Gilbert-Elliott chain
#: advances one packet a try, so at 20 % loss in bursts of 2 a failed round
#: trip is followed by another about 65 % of the time.  With 8 tries (about
#: 12 s) 2 of 100 forward-only sweep clients on Spot got no answer (estimate
#: 0.36 x 0.65^7 = 1.8 %); 16 (about 28 s) put it near 0.36 x 0.65^15 = 6e-4.
#: A dead server is still found sooner by its ICMP error while streaming.
INITIAL_RTO = 0.3
MAX_RTO = 2.0
MAX_TRIES = 16
#: Tries of a CLOSE that is not acknowledged, either side.
CLOSE_TRIES = 3
#: A stream whose server says nothing for this many round trips, and at least
#: MIN_SILENCE seconds, is taken for dead.  The floor is long because silence
#: alone is ambiguous: a live server behind an outage is silent too (the loss
#: tests' 50-datagram outage left 3 s of it), and one that has sent its last
#: round waits quietly for the client to close; as long as a server waits for
#: a silent client (10 s).  An ICMP error is the quick sign of a dead server.
SILENCE_RTTS = 8
MIN_SILENCE = 10.0
#: Requests (with the RTO's backoff) a client sends to a dead server before it gives up.
RESUME_TRIES = 5
#: Fresh challenges a client asks for when the server refuses its cookie (one
#: that expired while the echo was on its way: a lagging server, or the echoes
#: lost for the cookie's lifetime), before the refusal ends the session.
COOKIE_RETRIES = 3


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


def _signature(packet: wire.Data) -> tuple:
    """What every packet of one block repeats: first unit, runs, packets, row length."""
    return (packet.first_unit, packet.runs, packet.n_packets, len(packet.payload))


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
        self.signature = _signature(first)
        self.base = first.sequence - first.index  # blocks go out in consecutive sequences


class ClientSession:
    """Request a model, validate, reassemble blocks, report, close; resume after a restart.

    A dead server is noticed by the adapter's ICMP errors
    (:meth:`receive_unreachable`) or by silence over :attr:`silence_timeout`.
    The session then requests the model again under a new connection id,
    with the retransmission backoff, :data:`RESUME_TRIES` times: a restarted
    server (or proxy) starts a new stream, whose manifest is compared with
    the one held, and every unit already recovered is kept.  Unanswered, the
    session closes with a reason that says so.

    Parameters
    ----------
    model : name to request.
    now : the request time (``deadline`` counts from it).
    connection_id : 64-bit id; random if omitted.
    deadline : seconds until the client stops waiting and closes.
    repair : False asks for a forward-only stream (each block once, no repair
        rounds): the session keeps what the FEC let through, and closes when
        the server does or the deadline passes.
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
        repair: bool = True,
    ):
        self.model = model
        self.repair = repair
        self.connection_id = (
            int.from_bytes(os.urandom(8), "big") if connection_id is None else connection_id
        )
        self.max_datagram = max_datagram
        self.started = now
        self.deadline_at = now + deadline
        self.report_interval = report_interval
        self.max_manifest_bytes = max_manifest_bytes
        self.state = ClientState.REQUESTING
        self.cookie: bytes | None = None
        self.manifest: Manifest | None = None
        self.meter = LossMeter()
        self.units: dict[int, bytes] = {}
        #: Units recovered from a block with a packet lost before it decoded (by the FEC).
        self.units_by_fec: set[int] = set()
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
        self._close_code = wire.CloseReason.COMPLETE
        self._last_heard = now
        self._requested_at = now
        #: Seconds from the first request to the challenge; None until measured.
        self.rtt: float | None = None
        self.unreachable = 0  # ICMP errors the adapter reported
        self.resumes = 0  # streams restarted after a dead server
        self._resume_phase: str | None = None  # None, "request" or "echo"
        self._manifest_pending = False  # a resumed stream's manifest is being gathered
        self._manifest_blob: bytes | None = None
        self._reported_layers = 0  # layers complete when a report last said so
        self._cookie_retries = 0  # fresh challenges asked for after a refused cookie
        self._rechallenge = False  # a REQUEST went out again while VALIDATING
        self._received_before = 0  # packets of streams before a resume
        self._lost_before = 0
        self._send_request()

    # ------------------------------------------------------------ output helpers

    def _send_request(self) -> None:
        self._out.append(
            bytes(
                wire.Request.padded(
                    self.connection_id,
                    self.model,
                    REQUEST_PADDED_SIZE,
                    self.max_datagram,
                    self.repair,
                )
            )
        )

    def _send_echo(self) -> None:
        self._out.append(
            bytes(
                wire.Echo(
                    self.connection_id, self.cookie, self.model, self.max_datagram, self.repair
                )
            )
        )

    def _enter(self, state: ClientState) -> None:
        self.state = transition(CLIENT_TRANSITIONS, self.state, state)

    def _arm(self, now: float, reset: bool = False) -> None:
        if reset:
            self._rto, self._tries = INITIAL_RTO, 1
        else:
            self._rto, self._tries = min(2 * self._rto, MAX_RTO), self._tries + 1
        self._retransmit_at = now + self._rto

    # ------------------------------------------------------------ input

    def receive_datagram(self, data: bytes, addr: Address | None, now: float) -> None:
        """One datagram ``data`` from the server (``addr`` unused), arrived at ``now`` (seconds).

        A datagram that does not parse, is not this session's, is longer than
        ``max_datagram`` or disagrees with the manifest is counted in
        ``dropped``; nothing the server sends raises.  Then call
        :meth:`next_event` and :meth:`datagrams_to_send`.
        """
        try:
            packet = wire.parse_datagram(data)
        except ProtocolError:
            self.dropped += 1
            return
        if packet.connection_id != self.connection_id or self.state is ClientState.CLOSED:
            self.dropped += 1
            return
        if len(data) > self.max_datagram:
            self.dropped += 1  # larger than we asked for: refuse to buffer it
            return
        self._last_heard = now
        try:
            self._dispatch(packet, now)
        except SGIError:  # inconsistent with the manifest or the block's other packets
            self.dropped += 1

    def _dispatch(self, packet: wire.Packet, now: float) -> None:
        if isinstance(packet, wire.Challenge):
            if self.state is ClientState.REQUESTING:
                if self._tries == 1:
                    self.rtt = now - self._requested_at
                self.cookie = packet.cookie
                self._enter(ClientState.VALIDATING)
                self._send_echo()
                self._arm(now, reset=True)
            elif self._resume_phase == "request" or (
                self._rechallenge and self.state is ClientState.VALIDATING
            ):
                self.cookie = packet.cookie
                self._rechallenge = False
                if self._resume_phase == "request":
                    self._resume_phase = "echo"
                self._send_echo()
                self._arm(now, reset=True)
        elif isinstance(packet, wire.Error):
            validating = self.state is ClientState.VALIDATING or self._resume_phase == "echo"
            if (
                packet.code == wire.ErrorCode.BAD_COOKIE
                and validating
                and self._cookie_retries < COOKIE_RETRIES
            ):
                # The cookie expired on the way: ask for a fresh one, not the end.
                self._cookie_retries += 1
                if self._resume_phase == "echo":
                    self._resume_phase = "request"
                else:
                    self._rechallenge = True
                self._send_request()
                self._arm(now, reset=True)
            elif self.state in (ClientState.REQUESTING, ClientState.VALIDATING):
                self._events.append(ServerError(packet.code, packet.message))
                self._set_closed(f"server error: {packet.message}", acknowledged=True)
        elif isinstance(packet, wire.ManifestChunk):
            self._on_chunk(packet, now)
        elif isinstance(packet, wire.Data):
            self._on_data(packet, now)
        elif isinstance(packet, wire.Close):
            self._out.append(bytes(wire.CloseAck(self.connection_id)))
            reason = packet.message or wire.close_reason_name(packet.reason)
            self._set_closed(f"server closed: {reason}", acknowledged=True)
        elif isinstance(packet, wire.CloseAck):
            if self.state is ClientState.CLOSING:
                self._set_closed(self.close_reason, acknowledged=True)
        else:
            self.dropped += 1

    def _restart_transport(self) -> None:
        """The first packet of a resumed stream: its sequences and blocks start afresh."""
        self._received_before += self.meter.received
        self._lost_before += self.meter.lost + self._open_block_tail()
        self.meter = LossMeter()
        self._blocks.clear()
        self._finished_blocks.clear()
        self._early.clear()
        self._chunks.clear()
        self._chunk_count = 0
        self._manifest_pending = True
        self._resume_phase = None
        self._retransmit_at = math.inf

    def _on_chunk(self, chunk: wire.ManifestChunk, now: float) -> None:
        if self.state not in (ClientState.VALIDATING, ClientState.MANIFEST, ClientState.STREAMING):
            return
        if self._resume_phase == "echo":
            self._restart_transport()
        self.meter.packet(chunk.sequence)
        if self.manifest is not None and not self._manifest_pending:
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
        if self.state is ClientState.VALIDATING:
            self._enter(ClientState.MANIFEST)
            self._next_report = now + self.report_interval
        if len(self._chunks) == self._chunk_count:
            blob = b"".join(self._chunks[i] for i in range(self._chunk_count))
            if len(blob) != self._manifest_total:
                raise ProtocolError("manifest chunks do not add up to its length")
            try:
                manifest = Manifest.parse(blob, max_unit_bytes=self.max_manifest_bytes * 64)
            except ProtocolError:
                # A valid CRC on every chunk but a bad whole: start the manifest afresh.
                self._chunks.clear()
                self._chunk_count = 0
                raise
            self._chunks.clear()
            resumed = self._manifest_pending
            self._manifest_pending = False
            if not resumed or blob != self._manifest_blob:
                # A first manifest, or a restarted server serving another model
                # under the name: what was recovered belongs to the old one.
                self.units.clear()
                self.units_by_fec.clear()
                self.manifest, self._manifest_blob = manifest, blob
                self._events.append(ManifestReceived(self.manifest))
            if self.state is not ClientState.STREAMING:
                self._enter(ClientState.STREAMING)
            self._out.append(self._report(now))  # and one when the manifest is complete
            while self._early:
                self._absorb(self._early.popleft(), now, counted=True)

    def _on_data(self, packet: wire.Data, now: float) -> None:
        if self.state not in (ClientState.VALIDATING, ClientState.MANIFEST, ClientState.STREAMING):
            return
        if self._resume_phase == "echo":
            self._restart_transport()
        if self.manifest is None or self._manifest_pending:
            if self.state is ClientState.VALIDATING:
                # The manifest's start was lost; data proves validation.
                self._enter(ClientState.MANIFEST)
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
            if finished[0] == _signature(packet):
                finished[2][packet.index] = True  # arrived after FEC no longer needed it
            return
        block = self._blocks.get(packet.block)
        if block is None:
            block = _OpenBlock(packet, self.manifest)
            if len(self._blocks) >= MAX_OPEN_BLOCKS:
                self._blocks.popitem(last=False)  # the oldest block is given up
            self._blocks[packet.block] = block
        elif block.signature != _signature(packet):
            raise ProtocolError(f"data: block {packet.block} changed its layout")
        if block.received[packet.index]:
            return
        block.rows[packet.index] = np.frombuffer(packet.payload, dtype=np.uint8)
        block.base = packet.sequence - packet.index
        block.received[packet.index] = True
        count = int(block.received.sum())
        thresholds = [w for _, w in block.runs]
        if count in thresholds or count >= max(thresholds):
            self._decode_block(packet.block, block, now=now)

    def _decode_block(
        self, number: int, block: _OpenBlock, salvage: bool = False, now: float | None = None
    ) -> None:
        units = recover_units(block.plan, block.rows, block.received)
        # A packet missing below the last one arrived: its rows came from the FEC.
        # Salvaged (below every threshold), only units whose own rows all arrived.
        last = int(np.flatnonzero(block.received)[-1])
        by_fec = not salvage and not block.received[:last].all()
        new = []
        for i, (u, data) in enumerate(zip(block.unit_ids, units, strict=True)):
            if data is not None and not block.done[i]:
                block.done[i] = True
                if u not in self.units:
                    self.units[u] = data
                    new.append(u)
                    if by_fec:
                        self.units_by_fec.add(u)
        if block.done.all():
            del self._blocks[number]
            self._finished_blocks[number] = (block.signature, block.base, block.received)
            while len(self._finished_blocks) > 4096:
                self._finished_blocks.popitem(last=False)
        if new:
            have = np.zeros(self.manifest.n_units, dtype=bool)
            have[list(self.units)] = True
            complete = layers_complete(self.manifest, have)
            self._events.append(UnitsRecovered(tuple(new), complete))
            if now is not None and self.repair and complete > self._reported_layers:
                # A report as each layer completes: the server drops the parity of
                # the blocks it no longer needs, and sends again at once what a
                # block without enough packets lost (instead of a report period on).
                self._reported_layers = complete
                self._out.append(self._report(now))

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
        """Lost packets of blocks whose every unit the FEC recovered anyway.

        A block's rows leave in index order, but its parity rows may leave
        after later blocks' source rows (the server defers them): the rows
        lost are those missing below the block's last row that arrived.
        """
        total = 0
        for _, _, received in self._finished_blocks.values():
            got = np.flatnonzero(received)
            if got.size:
                total += int(got[-1] + 1 - got.size)
        return total

    def unit_fates(self, layers_used: int) -> dict[str, int]:
        """How each unit of the manifest ended, given the decode's ``layers_used``.

        ``units_direct`` arrived with no packet of their block lost before it
        decoded; ``units_by_fec`` were recovered although one was;
        ``units_concealed`` are missing from a layer that contributed to the
        decode (their tiles concealed); ``units_missing`` are missing from a
        layer that did not.  The four add up to the manifest's units.
        """
        if self.manifest is None:
            return {"units_direct": 0, "units_by_fec": 0, "units_concealed": 0, "units_missing": 0}
        absent = [u for u in range(self.manifest.n_units) if u not in self.units]
        layers = self.manifest.unit_layers
        used = set(self.manifest.sent_layers[:layers_used])
        concealed = sum(1 for u in absent if int(layers[u]) in used)
        return {
            "units_direct": len(self.units) - len(self.units_by_fec),
            "units_by_fec": len(self.units_by_fec),
            "units_concealed": concealed,
            "units_missing": len(absent) - concealed,
        }

    def _open_block_tail(self) -> int:
        """Rows of started blocks after the last packet seen: lost once the stream ended."""
        total = 0
        for block in self._blocks.values():
            seqs = block.base + np.arange(block.n)
            total += int(np.sum(~block.received & (seqs >= self.meter.expected)))
        return total

    def counters(self) -> dict[str, int]:
        """Packets received, lost and recovered, over every stream of the session.

        While streaming, ``packets_lost`` counts gaps below the highest sequence
        seen; once closed it also counts the rest of every block begun, which
        a server that died or stopped never sent.
        """
        lost = self._lost_before + self.meter.lost
        if self.state is ClientState.CLOSED:
            lost += self._open_block_tail()
        return {
            "packets_received": self._received_before + self.meter.received,
            "packets_lost": lost,
            "packets_recovered": self.packets_recovered,
        }

    @property
    def silence_timeout(self) -> float:
        """Seconds without a datagram after which a streaming server is taken for dead."""
        rtt = self.rtt if self.rtt is not None else INITIAL_RTO
        return max(SILENCE_RTTS * rtt, MIN_SILENCE)

    def receive_unreachable(self, now: float) -> None:
        """The adapter saw an ICMP error (port or host unreachable) at ``now`` (seconds).

        Before the challenge the request's retransmissions go on (the server
        may not be up yet); once streaming, the server is dead or restarting:
        the session requests the model again at once.
        """
        self.unreachable += 1
        if self.state in (ClientState.MANIFEST, ClientState.STREAMING) and (
            self._resume_phase is None
        ):
            self._start_resume(now)

    def _start_resume(self, now: float) -> None:
        # A new connection id: nothing the old stream still has in flight can
        # mix with the new one's blocks.
        self.connection_id = int.from_bytes(os.urandom(8), "big")
        self.resumes += 1
        self._resume_phase = "request"
        self._send_request()
        self._arm(now, reset=True)

    def _report(self, now: float) -> bytes:
        room = wire.report_capacity(self.max_datagram)
        chunks = []
        if self.manifest is None:
            # Chunks go out in order: a gap below the highest one seen is a loss; the
            # ones above are in flight, unless nothing has come for two report periods
            # or a block's data has (the server sends the whole manifest first).
            stalled = now - self._progress_at > 2 * self.report_interval or bool(self._early)
            if self._chunk_count:
                top = self._chunk_count if stalled else max(self._chunks, default=-1)
                chunks = [i for i in range(top) if i not in self._chunks][:room]
            elif stalled and room:
                # Not one chunk yet (a one-datagram manifest lost): ask for the first,
                # which says how many there are; even a forward-only server resends it.
                chunks = [0]
        # Forward-only: no unit will be sent again, so none is asked for.
        units = self.missing_units()[: max(room - len(chunks), 0)] if self.repair else []
        meter = self.meter
        report = wire.Report(
            self.connection_id,
            meter.received & 0xFFFFFFFF,
            meter.lost & 0xFFFFFFFF,
            meter.expected & 0xFFFFFFFF,
            float(np.float32(min(max(meter.loss_rate, 0.0), 1.0))),
            float(np.float32(min(meter.mean_burst, 1e6))),
            tuple(chunks),
            tuple(units),
        )
        return bytes(report)

    # ------------------------------------------------------------ timers and output

    def close(self, reason: int, message: str, now: float) -> None:
        """Start the close handshake: a CLOSE with ``reason`` (a ``wire.CloseReason``).

        The adapter calls it to give up; the session calls it itself when it
        has every unit or the deadline passes.  The CLOSE is sent again on a
        doubling timeout until acknowledged, :data:`CLOSE_TRIES` times in all.
        Nothing happens if the session is closing or closed.
        """
        if self.state in (ClientState.CLOSING, ClientState.CLOSED):
            return
        self._enter(ClientState.CLOSING)
        self.close_reason = message
        self._close_code = reason
        self._out.append(bytes(wire.Close(self.connection_id, reason, message)))
        self._arm(now, reset=True)

    def _salvage_open_blocks(self) -> None:
        """At the end: the units of blocks short of every threshold whose own rows all arrived.

        A block is decoded as its packets reach a run's ``w``; one that never
        does may still hold units whose systematic rows all came (the rest of
        its packets lost or never sent, as in a forward-only stream).
        """
        if self.manifest is None or self._manifest_pending:
            return
        for number, block in list(self._blocks.items()):
            if block.received.any():
                self._decode_block(number, block, salvage=True)

    def _set_closed(self, reason: str, acknowledged: bool) -> None:
        if self.state is not ClientState.CLOSED:
            self._salvage_open_blocks()
            self._enter(ClientState.CLOSED)
            self.close_reason = reason
            self._events.append(StreamClosed(reason, acknowledged))

    def get_timer(self) -> float | None:
        """The time (seconds) :meth:`handle_timer` is due next; None once closed.

        The earliest of a retransmission (request, echo or close), the
        deadline and the next report.
        """
        if self.state is ClientState.CLOSED:
            return None
        if self.state is ClientState.CLOSING:
            return self._retransmit_at
        times = [self.deadline_at]
        if self.state in (ClientState.MANIFEST, ClientState.STREAMING) and (
            self._resume_phase is None
        ):
            # Nothing retransmits here: the request's (or echo's) retry time is
            # stale, and handle_timer would never clear it (the loop would spin).
            times += [self._next_report, self._last_heard + self.silence_timeout]
        else:
            times.append(self._retransmit_at)
        return min(times)

    def handle_timer(self, now: float) -> None:
        """Act on what is due at ``now`` (seconds): retransmissions, deadline, report, close.

        Call it when :meth:`get_timer`'s time has come (calling it early does
        no harm), then :meth:`datagrams_to_send` and :meth:`next_event`.
        """
        state = self.state
        if state is ClientState.CLOSED:
            return
        if state is ClientState.CLOSING:
            if now >= self._retransmit_at:
                if self._tries >= CLOSE_TRIES:
                    self._set_closed(self.close_reason + " (close not acknowledged)", False)
                    return
                self._out.append(
                    bytes(wire.Close(self.connection_id, self._close_code, self.close_reason))
                )
                self._arm(now)
            return
        if now >= self.deadline_at:
            self.close(wire.CloseReason.DEADLINE, "deadline", now)
            return
        if state in (ClientState.REQUESTING, ClientState.VALIDATING):
            if now >= self._retransmit_at:
                if self._tries >= MAX_TRIES:
                    refused = " (ICMP: port unreachable)" if self.unreachable else ""
                    self._set_closed(f"no answer from the server{refused}", False)
                    return
                if state is ClientState.REQUESTING or self._rechallenge:
                    self._send_request()
                else:
                    self._send_echo()
                self._arm(now)
            return
        # MANIFEST or STREAMING
        if self._resume_phase is not None:
            if now >= self._retransmit_at:
                if self._tries >= RESUME_TRIES:
                    why = "unreachable" if self.unreachable else "silent"
                    self._set_closed(
                        f"server {why}: {self._tries} requests unanswered "
                        f"for {now - self._last_heard:.1f} s",
                        False,
                    )
                    return
                if self._resume_phase == "request":
                    self._send_request()
                else:
                    self._send_echo()
                self._arm(now)
            return
        # The same sum get_timer returns: now - heard >= timeout can be false
        # at now == heard + timeout in floats, and the due timer would stay due.
        if now >= self._last_heard + self.silence_timeout:
            self._start_resume(now)
            return
        if now >= self._next_report:
            self._out.append(self._report(now))
            self._next_report = now + self.report_interval
            self._retransmit_at = math.inf
        if self.complete:
            self.close(wire.CloseReason.COMPLETE, "complete", now)

    def datagrams_to_send(self, now: float) -> list[bytes]:
        """The datagrams to send at ``now`` (seconds), in order, none above ``max_datagram``.

        Requests, echoes, reports, CLOSE and CLOSE_ACK; none is paced.  Call
        it after :meth:`receive_datagram` and :meth:`handle_timer`.
        """
        if self.complete and self.state is ClientState.STREAMING:
            self.close(wire.CloseReason.COMPLETE, "complete", now)
        out = list(self._out)
        self._out.clear()
        return out

    def next_event(self) -> Event | None:
        """The oldest event not yet taken, or None; call it until None after every other call.

        :class:`ManifestReceived`, :class:`UnitsRecovered`, :class:`ServerError`,
        and last :class:`StreamClosed`.
        """
        return self._events.popleft() if self._events else None
