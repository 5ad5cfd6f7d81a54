"""The streaming protocol's datagrams: one dataclass per type, ``bytes(p)`` and ``parse``.

Every datagram is (big-endian)::

    offset  size  field
    0       2     magic b"SG"
    2       1     protocol version (PROTOCOL_VERSION)
    3       1     type (PacketType)
    4       1     flags (per type; unknown bits must be zero)
    5       8     connection id, chosen by the client
    13      L     payload (per type, below)
    13 + L  4     CRC-32 (zlib's) of bytes 0 .. 13 + L

so a datagram of ``n`` bytes has a payload of ``L = n - 17``: UDP says how long a
datagram is, so the header does not (version 1 repeated it in a u16, with a
reserved byte: 3 bytes a datagram, 0.4 % of a small model's stream).
:func:`parse_datagram` checks the length before it reads a field, then the
magic, version, type and CRC, then the type's payload, and raises :class:`~sgi.errors.ProtocolError`
with an exact message for the first fault: a corrupt datagram is an erasure
for the session, never wrong geometry.  ``bytes(parse_datagram(b)) == b`` for
every datagram this module writes.

Payloads (``meta`` is a msgpack map, length-prefixed with a u16):

* REQUEST: u16 meta length, meta ``{"model": str, "datagram": int}``, then zero
  padding (a request is padded so the server's answer to it stays within
  3x, as QUIC pads its Initial packets).  A forward-only request adds
  ``"repair": false`` (each block once, no repair rounds); the key is absent
  otherwise, so a request without it asks for repair, as before the key existed.
* CHALLENGE: u8 cookie length, cookie.  The stateless address-validation
  token (:class:`CookieJar`), as QUIC's Retry.
* ECHO: u8 cookie length, cookie, u16 meta length, meta as in REQUEST (with its
  ``repair`` key: the echo, not the request, opens the session).
* MANIFEST: u16 chunk index, u16 chunk count, u32 manifest length, u32 sequence
  (shared with DATA, so the client measures loss from the first datagram), chunk bytes.
* DATA: u32 sequence, u16 block, u8 index, u8 packets in the
  block, u16 first unit, u8 first layer, u8 last layer, u8 run count, then
  that many runs (u16 units, u8 source rows ``w``), then the packet's row of
  the block (see :mod:`sgi.transport.streaming`).
* REPORT: u32 received, u32 lost, u32 expected, f32 loss rate, f32 mean burst,
  u16 n, n u16 missing manifest chunks, u16 m, m u16 missing units.
* CLOSE: u8 reason, UTF-8 message (the rest).
* CLOSE_ACK: empty.
* ERROR: u16 code, UTF-8 message (the rest).
"""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
from dataclasses import dataclass
from dataclasses import field as dataclass_field
from enum import IntEnum
from typing import ClassVar

from sgi.errors import ProtocolError
from sgi.records import field, pack_map, unpack_map

try:  # the same CRC-32 as zlib's, vectorized (about a seventh of the time per datagram)
    from zlib_ng.zlib_ng import crc32
except ImportError:  # pragma: no cover - zlib-ng is a declared dependency
    from zlib import crc32

MAGIC = b"SG"
#: Bump when a peer of the previous version could not read the new datagrams
#: (2: no payload length, no reserved byte; DATA without the u16 stream number,
#: always 0 and read by no client: 5 bytes less a data datagram, 38 -> 33 with one run).
PROTOCOL_VERSION = 2
#: Default largest datagram either side sends (bytes, headers and CRC included):
#: below every path's MTU without fragmentation, as QUIC's 1200.
DEFAULT_MAX_DATAGRAM = 1200
#: The largest a UDP payload can be over IPv4; nothing longer is ever parsed.
MAX_UDP_PAYLOAD = 65507
HEADER = struct.Struct(">2sBBBQ")
CRC = struct.Struct(">I")
#: Bytes of framing around a payload.
OVERHEAD = HEADER.size + CRC.size
#: Longest model name a request may carry.
MAX_MODEL_NAME = 200
#: Longest cookie (the server's own are 20 bytes).
MAX_COOKIE = 64
_U16 = struct.Struct(">H")
_DATA = struct.Struct(">IHBBHBBB")
_RUN = struct.Struct(">HB")
_MANIFEST = struct.Struct(">HHII")
_MANIFEST_SEQUENCE_AT = HEADER.size + _MANIFEST.size - 4  # the chunk head's last field
_REPORT = struct.Struct(">IIIffH")
#: Most runs of equal source rows a DATA packet's plan may have: the plan rides
#: in every packet of a block, and the row length is computed for this many.
MAX_RUNS = 8
#: Manifests above this are refused (the side information of a 1M-vertex mesh fits).
MAX_MANIFEST_BYTES = 1 << 26


# --------------------------------------------------------------------------- sizes
# What a session needs to know of the layout, so that no other module reads the
# structs above: how much of a datagram of a given size is left for its content.


def data_header_size(runs: int) -> int:
    """Bytes of a DATA datagram besides its row: framing, header and ``runs`` runs."""
    return OVERHEAD + _DATA.size + runs * _RUN.size


def data_row_size(max_datagram: int) -> int:
    """Row length ``M`` (bytes) of blocks sent in DATA datagrams of ``max_datagram`` bytes.

    Computed for a plan of :data:`MAX_RUNS` runs, so that every block's
    packets fit whatever its plan.
    """
    return max_datagram - data_header_size(MAX_RUNS)


def manifest_chunk_size(max_datagram: int) -> int:
    """Manifest bytes one MANIFEST datagram of ``max_datagram`` bytes carries."""
    return max_datagram - OVERHEAD - _MANIFEST.size


def report_capacity(max_datagram: int) -> int:
    """Missing chunk and unit numbers, together, a REPORT of ``max_datagram`` bytes carries."""
    return (max_datagram - OVERHEAD - _REPORT.size - _U16.size) // _U16.size


class PacketType(IntEnum):
    REQUEST = 1
    CHALLENGE = 2
    ECHO = 3
    MANIFEST = 4
    DATA = 5
    REPORT = 6
    CLOSE = 7
    CLOSE_ACK = 8
    ERROR = 9


class CloseReason(IntEnum):
    COMPLETE = 0  # the client has every unit
    DEADLINE = 1  # the client's deadline passed
    IDLE = 2  # the peer went silent
    SHUTDOWN = 3  # the server is stopping
    ERROR = 4


def close_reason_name(reason: int) -> str:
    """A CLOSE's reason byte as a word for logs (``"complete"``, ..., ``"reason 9"``)."""
    try:
        return CloseReason(reason).name.lower()
    except ValueError:
        return f"reason {reason}"


class ErrorCode(IntEnum):
    UNKNOWN_MODEL = 1
    BUSY = 2
    BAD_COOKIE = 3
    BAD_REQUEST = 4


#: The longest payload a datagram carries.
MAX_PAYLOAD = MAX_UDP_PAYLOAD - OVERHEAD


def _frame(ptype: int, connection_id: int, payload: bytes, flags: int = 0) -> bytes:
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    head = HEADER.pack(MAGIC, PROTOCOL_VERSION, ptype, flags, connection_id)
    body = head + payload
    return body + CRC.pack(crc32(body))


_SEQUENCE = struct.Struct(">I")
_SEQUENCE_AT = HEADER.size  # the data payload starts with the sequence number


_CONNECTION_ID = struct.Struct(">Q")
_CONNECTION_ID_AT = 5  # after magic, version, type and flags
_BLOCK = struct.Struct(">H")
_BLOCK_AT = HEADER.size + 4  # after the data payload's sequence


def stamp_data(template: bytes, connection_id: int, sequence: int, block: int) -> bytearray:
    """A :meth:`Data.template` made with connection id, sequence and block 0, for one session.

    A block's packets are the same for every session that is sent it but for
    these three fields, so the server serializes them once per block and
    stamps them per datagram:
    ``stamp_data(replace(d, connection_id=0, sequence=0, block=0).template(), c, s, b)
    == bytes(replace(d, connection_id=c, sequence=s, block=b))``.  The result
    is a bytearray (one copy of the template, no second one to make it bytes).
    """
    body = bytearray(template)
    _CONNECTION_ID.pack_into(body, _CONNECTION_ID_AT, connection_id)
    _SEQUENCE.pack_into(body, _SEQUENCE_AT, sequence)
    _BLOCK.pack_into(body, _BLOCK_AT, block)
    body += CRC.pack(crc32(body))
    return body


def stamp_manifest(template: bytes, connection_id: int, sequence: int) -> bytearray:
    """A :meth:`ManifestChunk.template` made with connection id and sequence 0, for one session.

    A model's manifest chunks are serialized once and shared by its sessions:
    ``stamp_manifest(replace(m, connection_id=0, sequence=0).template(), c, s)
    == bytes(replace(m, connection_id=c, sequence=s))``.
    """
    body = bytearray(template)
    _CONNECTION_ID.pack_into(body, _CONNECTION_ID_AT, connection_id)
    _SEQUENCE.pack_into(body, _MANIFEST_SEQUENCE_AT, sequence)
    body += CRC.pack(crc32(body))
    return body


def _check_cid(connection_id: int) -> None:
    if not 0 <= connection_id < 1 << 64:
        raise ProtocolError(f"connection id {connection_id} does not fit 64 bits")


class _Reader:
    """Bounds-checked reads from a payload; every shortfall is a ProtocolError."""

    def __init__(self, data: memoryview, what: str):
        self.data, self.offset, self.what = data, 0, what

    def take(self, n: int, field_name: str) -> bytes:
        if self.offset + n > len(self.data):
            raise ProtocolError(
                f"{self.what}: {field_name} needs {n} bytes at offset {self.offset}, "
                f"{len(self.data) - self.offset} remain"
            )
        out = bytes(self.data[self.offset : self.offset + n])
        self.offset += n
        return out

    def unpack(self, st: struct.Struct, field_name: str) -> tuple:
        return st.unpack(self.take(st.size, field_name))

    def rest(self) -> bytes:
        out = bytes(self.data[self.offset :])
        self.offset = len(self.data)
        return out

    def end(self) -> None:
        if self.offset != len(self.data):
            raise ProtocolError(f"{self.what}: {len(self.data) - self.offset} trailing bytes")


def _pack_meta(meta: dict) -> bytes:
    body = pack_map(meta)
    return _U16.pack(len(body)) + body


def _read_meta(reader: _Reader) -> dict:
    (n,) = reader.unpack(_U16, "metadata length")
    raw = reader.take(n, "metadata")
    return unpack_map(raw, ProtocolError, f"{reader.what}: metadata", max_bin_len=n, max_str_len=n)


def _request_meta(model: str, max_datagram: int, repair: bool) -> bytes:
    meta = {"model": model, "datagram": max_datagram}
    if not repair:
        meta["repair"] = False  # absent means True: old requests stay byte-identical
    return _pack_meta(meta)


def _model_meta(meta: dict, what: str) -> tuple[str, int, bool]:
    """``(model, datagram, repair)`` of a REQUEST's or ECHO's metadata, checked."""
    if not {"model", "datagram"} <= set(meta) <= {"model", "datagram", "repair"}:
        raise ProtocolError(f"{what}: metadata keys must be model and datagram (and repair)")
    model = field(meta, "model", str, f"{what} metadata", ProtocolError)
    datagram = field(meta, "datagram", int, f"{what} metadata", ProtocolError)
    repair = True
    if "repair" in meta:
        if field(meta, "repair", bool, f"{what} metadata", ProtocolError) is not False:
            # Only ever written as false: one encoding of each request.
            raise ProtocolError(f"{what}: metadata repair, when present, must be false")
        repair = False
    if not 1 <= len(model) <= MAX_MODEL_NAME:
        raise ProtocolError(f"{what}: model name must be 1..{MAX_MODEL_NAME} characters")
    if not 256 <= datagram <= MAX_UDP_PAYLOAD:
        raise ProtocolError(f"{what}: datagram size {datagram} not in 256..{MAX_UDP_PAYLOAD}")
    return model, datagram, repair


# --------------------------------------------------------------------------- types


@dataclass(frozen=True)
class Request:
    """Client -> server: stream me this model, in datagrams of at most ``max_datagram`` bytes.

    ``repair`` False asks for a forward-only stream: each block once, with
    the protection the server's allocator chose, and no repair rounds.
    """

    TYPE: ClassVar[PacketType] = PacketType.REQUEST
    connection_id: int
    model: str
    max_datagram: int = DEFAULT_MAX_DATAGRAM
    padding: int = 0
    repair: bool = True

    def __bytes__(self) -> bytes:
        _check_cid(self.connection_id)
        meta = _request_meta(self.model, self.max_datagram, self.repair)
        return _frame(self.TYPE, self.connection_id, meta + bytes(self.padding))

    @classmethod
    def padded(
        cls, connection_id: int, model: str, size: int, max_datagram: int, repair: bool = True
    ) -> Request:
        """A request padded to ``size`` bytes on the wire (or unpadded if already longer)."""
        bare = len(bytes(cls(connection_id, model, max_datagram, 0, repair)))
        return cls(connection_id, model, max_datagram, max(0, size - bare), repair)

    @classmethod
    def _parse(cls, cid: int, flags: int, r: _Reader) -> Request:
        model, datagram, repair = _model_meta(_read_meta(r), "request")
        pad = r.rest()
        if pad.count(0) != len(pad):
            raise ProtocolError("request: padding is not zero")
        return cls(cid, model, datagram, len(pad), repair)


@dataclass(frozen=True)
class Challenge:
    """Server -> client: echo this cookie to prove you receive at your address."""

    TYPE: ClassVar[PacketType] = PacketType.CHALLENGE
    connection_id: int
    cookie: bytes

    def __bytes__(self) -> bytes:
        _check_cid(self.connection_id)
        if len(self.cookie) > MAX_COOKIE:
            raise ProtocolError(f"cookie of {len(self.cookie)} bytes exceeds {MAX_COOKIE}")
        return _frame(self.TYPE, self.connection_id, bytes([len(self.cookie)]) + self.cookie)

    @classmethod
    def _parse(cls, cid: int, flags: int, r: _Reader) -> Challenge:
        (n,) = r.take(1, "cookie length")
        if n > MAX_COOKIE:
            raise ProtocolError(f"challenge: cookie length {n} exceeds {MAX_COOKIE}")
        cookie = r.take(n, "cookie")
        r.end()
        return cls(cid, cookie)


@dataclass(frozen=True)
class Echo:
    """Client -> server: the request again, with the server's cookie."""

    TYPE: ClassVar[PacketType] = PacketType.ECHO
    connection_id: int
    cookie: bytes
    model: str
    max_datagram: int = DEFAULT_MAX_DATAGRAM
    repair: bool = True

    def __bytes__(self) -> bytes:
        _check_cid(self.connection_id)
        if len(self.cookie) > MAX_COOKIE:
            raise ProtocolError(f"cookie of {len(self.cookie)} bytes exceeds {MAX_COOKIE}")
        meta = _request_meta(self.model, self.max_datagram, self.repair)
        return _frame(self.TYPE, self.connection_id, bytes([len(self.cookie)]) + self.cookie + meta)

    @classmethod
    def _parse(cls, cid: int, flags: int, r: _Reader) -> Echo:
        (n,) = r.take(1, "cookie length")
        if n > MAX_COOKIE:
            raise ProtocolError(f"echo: cookie length {n} exceeds {MAX_COOKIE}")
        cookie = r.take(n, "cookie")
        model, datagram, repair = _model_meta(_read_meta(r), "echo")
        r.end()
        return cls(cid, cookie, model, datagram, repair)


@dataclass(frozen=True)
class ManifestChunk:
    """Server -> client: chunk ``index`` of ``count`` of the manifest (``total`` bytes)."""

    TYPE: ClassVar[PacketType] = PacketType.MANIFEST
    connection_id: int
    index: int
    count: int
    total: int
    data: bytes
    sequence: int = 0

    def __bytes__(self) -> bytes:
        _check_cid(self.connection_id)
        self._check()
        head = _MANIFEST.pack(self.index, self.count, self.total, self.sequence)
        return _frame(self.TYPE, self.connection_id, head + self.data)

    def template(self) -> bytes:
        """The datagram without its CRC trailer, for :func:`stamp_manifest`."""
        return bytes(self)[: -CRC.size]

    def _check(self) -> None:
        if not (0 <= self.index < self.count <= 0xFFFF):
            raise ProtocolError(f"manifest chunk {self.index} of {self.count}")
        if not 0 < self.total <= MAX_MANIFEST_BYTES:
            raise ProtocolError(f"manifest length {self.total} not in 1..{MAX_MANIFEST_BYTES}")
        if not 0 <= self.sequence < 1 << 32:
            raise ProtocolError(f"manifest: sequence {self.sequence} does not fit 32 bits")
        if not 0 < len(self.data) <= self.total:
            raise ProtocolError(
                f"manifest chunk of {len(self.data)} bytes for a {self.total}-byte manifest"
            )

    @classmethod
    def _parse(cls, cid: int, flags: int, r: _Reader) -> ManifestChunk:
        index, count, total, seq = r.unpack(_MANIFEST, "manifest chunk header")
        chunk = cls(cid, index, count, total, r.rest(), seq)
        chunk._check()
        return chunk


@dataclass(frozen=True)
class Data:
    """Server -> client: packet ``index`` (one row) of FEC block ``block``.

    ``runs`` describes the block's PET layout: ``(units, w)`` pairs, so that the
    block carries units ``first_unit ..`` in that order, the first ``units`` of
    them each recoverable from any ``w`` packets of the block, and so on.
    ``first_layer``/``last_layer`` (1-based) are the model layers those units
    belong to.  ``sequence`` numbers every manifest and data datagram of the
    session, for the client's loss measurement.  ``block`` counts the
    session's blocks modulo 65536.  (Version 1 also carried a stream number,
    always 0, for a server that would offer several codings of a model: such
    a server would name them in the request and the manifest instead.)
    """

    TYPE: ClassVar[PacketType] = PacketType.DATA
    connection_id: int
    sequence: int
    block: int
    index: int
    n_packets: int
    first_unit: int
    first_layer: int
    last_layer: int
    runs: tuple[tuple[int, int], ...]
    payload: bytes

    def __bytes__(self) -> bytes:
        _check_cid(self.connection_id)
        self._check()
        head = _DATA.pack(
            self.sequence,
            self.block,
            self.index,
            self.n_packets,
            self.first_unit,
            self.first_layer,
            self.last_layer,
            len(self.runs),
        )
        runs = b"".join(_RUN.pack(n, w) for n, w in self.runs)
        return _frame(self.TYPE, self.connection_id, head + runs + self.payload)

    def template(self) -> bytes:
        """The datagram without its CRC trailer, to be sent with :func:`stamp_data`.

        A block's packets go to every client that gets the block, each time
        with that session's connection id, next sequence number and block
        number; serializing the packet once and stamping those in costs about a
        tenth of ``bytes(replace(...))``.
        """
        return bytes(self)[: -CRC.size]

    @property
    def unit_count(self) -> int:
        return sum(n for n, _ in self.runs)

    def _check(self) -> None:
        if not 0 <= self.sequence < 1 << 32:
            raise ProtocolError(f"data: sequence {self.sequence} does not fit 32 bits")
        if not 0 <= self.block <= 0xFFFF:
            raise ProtocolError(f"data: block {self.block} out of range")
        if not 1 <= self.n_packets <= 255 or not 0 <= self.index < self.n_packets:
            raise ProtocolError(f"data: packet {self.index} of a {self.n_packets}-packet block")
        if not 1 <= self.first_layer <= self.last_layer <= 255:
            raise ProtocolError(f"data: layer span {self.first_layer}..{self.last_layer}")
        if not 1 <= len(self.runs) <= MAX_RUNS:
            raise ProtocolError(f"data: {len(self.runs)} runs, need 1..{MAX_RUNS}")
        previous = 0
        for n, w in self.runs:
            if not (1 <= n <= 0xFFFF and previous <= w <= self.n_packets and w >= 1):
                raise ProtocolError(
                    f"data: run of {n} units at w = {w} in a {self.n_packets}-packet block "
                    "(w must be 1..N and not decrease)"
                )
            previous = w
        if self.first_unit + self.unit_count > 0xFFFF + 1:
            raise ProtocolError(f"data: units {self.first_unit}+{self.unit_count} past 65535")
        if not self.payload:
            raise ProtocolError("data: empty payload")

    @classmethod
    def _parse(cls, cid: int, flags: int, r: _Reader) -> Data:
        seq, block, index, n, first, lo, hi, nruns = r.unpack(_DATA, "data header")
        runs = tuple(r.unpack(_RUN, f"run {i}") for i in range(nruns))
        packet = cls(cid, seq, block, index, n, first, lo, hi, runs, r.rest())
        packet._check()
        return packet


@dataclass(frozen=True)
class Report:
    """Client -> server, every few hundred ms: what arrived and what the channel did.

    ``received``/``lost`` count data packets (a loss is a gap in the sequence
    numbers), ``expected`` is one past the highest sequence seen.  The server
    uses ``loss_rate`` and ``mean_burst`` to protect what it still sends, and
    the missing lists to send the manifest chunks and units again.
    """

    TYPE: ClassVar[PacketType] = PacketType.REPORT
    connection_id: int
    received: int
    lost: int
    expected: int
    loss_rate: float
    mean_burst: float
    missing_chunks: tuple[int, ...] = ()
    missing_units: tuple[int, ...] = ()

    def __bytes__(self) -> bytes:
        _check_cid(self.connection_id)
        self._check()
        head = (self.received, self.lost, self.expected, self.loss_rate, self.mean_burst)
        out = [_REPORT.pack(*head, len(self.missing_chunks))]
        out.append(struct.pack(f">{len(self.missing_chunks)}H", *self.missing_chunks))
        out.append(_U16.pack(len(self.missing_units)))
        out.append(struct.pack(f">{len(self.missing_units)}H", *self.missing_units))
        return _frame(self.TYPE, self.connection_id, b"".join(out))

    def _check(self) -> None:
        for name in ("received", "lost", "expected"):
            if not 0 <= getattr(self, name) < 1 << 32:
                raise ProtocolError(f"report: {name} does not fit 32 bits")
        if not (math.isfinite(self.loss_rate) and 0.0 <= self.loss_rate <= 1.0):
            raise ProtocolError(f"report: loss rate {self.loss_rate} not in [0, 1]")
        if not (math.isfinite(self.mean_burst) and 0.0 <= self.mean_burst <= 1e6):
            raise ProtocolError(f"report: mean burst {self.mean_burst} out of range")
        for name in ("missing_chunks", "missing_units"):
            values = getattr(self, name)
            if len(values) > 0xFFFF or any(not 0 <= v <= 0xFFFF for v in values):
                raise ProtocolError(f"report: {name} out of range")

    @classmethod
    def _parse(cls, cid: int, flags: int, r: _Reader) -> Report:
        received, lost, expected, loss, burst, n = r.unpack(_REPORT, "report header")
        chunks = struct.unpack(f">{n}H", r.take(2 * n, "missing chunks"))
        (m,) = r.unpack(_U16, "missing unit count")
        units = struct.unpack(f">{m}H", r.take(2 * m, "missing units"))
        r.end()
        report = cls(cid, received, lost, expected, loss, burst, chunks, units)
        report._check()
        return report


@dataclass(frozen=True)
class Close:
    """Either side: the stream ends; the other side answers with :class:`CloseAck`."""

    TYPE: ClassVar[PacketType] = PacketType.CLOSE
    connection_id: int
    reason: int = CloseReason.COMPLETE
    message: str = ""

    def __bytes__(self) -> bytes:
        _check_cid(self.connection_id)
        if not 0 <= self.reason <= 255:
            raise ProtocolError(f"close: reason {self.reason} does not fit a byte")
        payload = bytes([self.reason]) + self.message.encode("utf-8")
        return _frame(self.TYPE, self.connection_id, payload)

    @classmethod
    def _parse(cls, cid: int, flags: int, r: _Reader) -> Close:
        (reason,) = r.take(1, "close reason")
        return cls(cid, reason, _utf8(r.rest(), "close"))


@dataclass(frozen=True)
class CloseAck:
    """The answer to :class:`Close`."""

    TYPE: ClassVar[PacketType] = PacketType.CLOSE_ACK
    connection_id: int

    def __bytes__(self) -> bytes:
        _check_cid(self.connection_id)
        return _frame(self.TYPE, self.connection_id, b"")

    @classmethod
    def _parse(cls, cid: int, flags: int, r: _Reader) -> CloseAck:
        r.end()
        return cls(cid)


@dataclass(frozen=True)
class Error:
    """Server -> client: the request cannot be served (unknown model, busy, ...)."""

    TYPE: ClassVar[PacketType] = PacketType.ERROR
    connection_id: int
    code: int
    message: str = ""

    def __bytes__(self) -> bytes:
        _check_cid(self.connection_id)
        if not 0 <= self.code <= 0xFFFF:
            raise ProtocolError(f"error: code {self.code} does not fit 16 bits")
        return _frame(self.TYPE, self.connection_id, _U16.pack(self.code) + self.message.encode())

    @classmethod
    def _parse(cls, cid: int, flags: int, r: _Reader) -> Error:
        (code,) = r.unpack(_U16, "error code")
        return cls(cid, code, _utf8(r.rest(), "error"))


def _utf8(raw: bytes, what: str) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ProtocolError(f"{what}: message is not UTF-8") from None


Packet = Request | Challenge | Echo | ManifestChunk | Data | Report | Close | CloseAck | Error
_TYPES = {
    cls.TYPE: cls
    for cls in (Request, Challenge, Echo, ManifestChunk, Data, Report, Close, CloseAck, Error)
}


def parse_datagram(data: bytes) -> Packet:
    """Check and decode one datagram; raises :class:`ProtocolError` with what is wrong."""
    view = memoryview(data)
    if len(view) < OVERHEAD:
        raise ProtocolError(f"datagram of {len(view)} bytes is shorter than {OVERHEAD}")
    if len(view) > MAX_UDP_PAYLOAD:
        raise ProtocolError(f"datagram of {len(view)} bytes exceeds {MAX_UDP_PAYLOAD}")
    magic, version, ptype, flags, cid = HEADER.unpack_from(view)
    if magic != MAGIC:
        raise ProtocolError("not an SGI datagram (bad magic)")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(f"protocol version {version} is not supported ({PROTOCOL_VERSION})")
    length = len(view) - OVERHEAD
    (crc,) = CRC.unpack_from(view, HEADER.size + length)
    if crc32(view[: HEADER.size + length]) != crc:
        raise ProtocolError("CRC mismatch: the datagram is corrupt")
    if ptype not in _TYPES:
        raise ProtocolError(f"unknown datagram type {ptype}")
    if flags:
        raise ProtocolError(f"unknown flags 0x{flags:02x}")
    cls = _TYPES[PacketType(ptype)]
    reader = _Reader(view[HEADER.size : HEADER.size + length], cls.__name__.lower())
    return cls._parse(cid, flags, reader)


# --------------------------------------------------------------------------- cookies


@dataclass
class CookieJar:
    """Stateless address-validation tokens, as QUIC's Retry tokens.

    A cookie is ``u32 issue time (ms, wrapping) || HMAC-SHA256(secret, addr,
    port, connection id, time)[:16]``: the server keeps nothing per address
    and can still tell that the echo comes from a client that received its
    challenge at that address, within ``lifetime`` seconds.
    """

    secret: bytes
    lifetime: float = 10.0
    _TIME: ClassVar[struct.Struct] = struct.Struct(">I")
    size: int = dataclass_field(default=20, init=False)

    def _mac(self, address: tuple[str, int], connection_id: int, stamp: bytes) -> bytes:
        text = f"{address[0]}|{address[1]}|{connection_id}".encode() + stamp
        return hmac.new(self.secret, text, hashlib.sha256).digest()[:16]

    def issue(self, address: tuple[str, int], connection_id: int, now: float) -> bytes:
        stamp = self._TIME.pack(int(now * 1000) & 0xFFFFFFFF)
        return stamp + self._mac(address, connection_id, stamp)

    def valid(
        self, cookie: bytes, address: tuple[str, int], connection_id: int, now: float
    ) -> bool:
        if len(cookie) != self.size:
            return False
        stamp, mac = cookie[:4], cookie[4:]
        if not hmac.compare_digest(mac, self._mac(address, connection_id, stamp)):
            return False
        (issued,) = self._TIME.unpack(stamp)
        age = ((int(now * 1000) & 0xFFFFFFFF) - issued) & 0xFFFFFFFF
        return age <= self.lifetime * 1000
