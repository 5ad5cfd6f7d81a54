"""The fuzz targets: one per parser a peer's bytes or a file's reach.

Each target is ``bytes -> None``.  The only invariant: it returns, or raises
:class:`sgi.errors.SGIError` (the project's one-line error); any other
exception is a crash.  The runner (:mod:`fuzz.run`) adds the other two: no
input takes longer than the per-input time limit, and none makes the process
exceed the memory limit.

Targets, and what their input is:

* ``datagram`` -- a whole datagram, as the socket hands it to
  :func:`sgi.transport.wire.parse_datagram`.
* ``request``, ``challenge``, ``echo``, ``manifest_chunk``, ``data``,
  ``report``, ``close``, ``close_ack``, ``error`` -- a payload, framed as that
  type with a valid header and CRC (a random payload would almost never get
  past the CRC), then parsed.  A packet that parses must serialize and parse
  back to itself.
* ``manifest`` -- the reassembled manifest blob, through
  :meth:`sgi.transport.streaming.Manifest.parse` as the client calls it; a
  manifest that parses is then decoded, as the client would, with the real
  units of Spot resized to what it declares (:func:`decode_units`): once
  with every third tile-part missing (concealed), once with every unit.
* ``container`` -- an ``.sgi`` file: :meth:`Container.parse`, then
  :func:`sgi.codec.model.decode_container` (``sgi decode``) and
  :meth:`StreamableModel.from_container` (the server's load).
* ``container_crc`` -- the same, with the header's and every section's CRC
  recomputed first, so that mutations reach the header and the codestreams.
* ``client_session``, ``server_endpoint`` -- beyond the parsers, the session
  state machines: the input is a sequence of datagrams (u8 flags, u16
  length, bytes; unless a flag says otherwise each gets the session's
  connection id and a valid CRC) fed to a client session, or to a server
  endpoint serving Spot from two addresses, with their timers and sends
  between them.  Stricter: nothing a peer sends may raise at all.
* ``jp2k_units`` -- the JPEG 2000 codestreams as the client receives them:
  the real manifest of Spot, and the input as a presence bitmap (one bit a
  unit) followed by the units' bytes back to back (each unit as long as the
  manifest says); the units present go through :func:`decode_units` (splice,
  OpenJPEG, concealment).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import msgpack

from fuzz.mutate import Mutation, msgpack_tree, mutate_tree

CORPUS = Path(__file__).resolve().parents[1] / "corpus"
#: Files of the corpus that are context for the targets, not inputs.
CONTEXT = CORPUS / "_context"


@dataclass(frozen=True)
class Target:
    """A parser under test, its corpus folder and the mutations it adds to the byte ones."""

    name: str
    run: Callable[[bytes], None]
    extra: tuple[Mutation, ...] = ()
    #: Expected cost class: "fast" (microseconds an input) or "decode" (a JPEG 2000 decode).
    cost: str = "fast"
    #: True for the session targets, which may not raise even an SGIError.
    strict: bool = False

    @property
    def corpus_dir(self) -> Path:
        return CORPUS / self.name

    def corpus(self) -> list[bytes]:
        """The seed inputs (``seed-*``, then ``regress-*``: inputs of crashes since fixed)."""
        names = sorted(self.corpus_dir.glob("seed-*.bin")) + sorted(
            self.corpus_dir.glob("regress-*.bin")
        )
        return [p.read_bytes() for p in names]

    def known(self) -> list[Path]:
        """Inputs of crashes found and reported but not fixed yet (``known-*``)."""
        return sorted(self.corpus_dir.glob("known-*.bin"))


# --------------------------------------------------------------------------- datagrams


def _roundtrip(packet) -> None:
    from sgi.transport import wire

    again = wire.parse_datagram(bytes(packet))
    if again != packet:
        raise AssertionError(f"{type(packet).__name__} does not survive a round trip")


def datagram(data: bytes) -> None:
    from sgi.transport import wire

    _roundtrip(wire.parse_datagram(data))


def _framed(ptype_name: str) -> Callable[[bytes], None]:
    def run(payload: bytes) -> None:
        from sgi.transport import wire

        ptype = wire.PacketType[ptype_name]
        body = wire.HEADER.pack(wire.MAGIC, wire.PROTOCOL_VERSION, ptype, 0, 7)
        body += payload[: wire.MAX_UDP_PAYLOAD - wire.OVERHEAD]
        _roundtrip(wire.parse_datagram(body + struct.pack(">I", zlib.crc32(body))))

    run.__name__ = ptype_name.lower()
    return run


def frame_payload(datagram_bytes: bytes) -> bytes:
    """A datagram's payload (for seeding the per-type targets from captured datagrams)."""
    from sgi.transport import wire

    return datagram_bytes[wire.HEADER.size : -wire.CRC.size]


# --------------------------------------------------------------------------- manifest


@cache
def _real_units() -> tuple[bytes, ...]:
    """The real units of Spot, in manifest order (from the corpus context)."""
    from sgi.transport.streaming import Manifest

    manifest = Manifest.parse((CONTEXT / "manifest.bin").read_bytes())
    blob = (CONTEXT / "units.bin").read_bytes()
    out, offset = [], 0
    for size in manifest.unit_sizes.tolist():
        out.append(blob[offset : offset + size])
        offset += size
    return tuple(out)


#: Unit bytes the manifest target hands the decoder at most (the client holds what arrived).
_MANIFEST_UNIT_BYTES = 1 << 20


def manifest(data: bytes) -> None:
    import numpy as np

    from sgi.errors import SGIError
    from sgi.transport.streaming import Manifest, decode_units, layers_complete

    # As the client parses it (sgi.transport.session.client: 64 x its manifest cap).
    m = Manifest.parse(data, max_unit_bytes=(1 << 26) * 64)
    m.unit_parts, m.sent_layers  # noqa: B018 - derived tables a client reads
    real = _real_units()
    units, total = {}, 0
    for i, size in enumerate(m.unit_sizes.tolist()):
        if total + size > _MANIFEST_UNIT_BYTES:
            break
        base = real[i % len(real)]
        units[i] = (base + bytes(max(0, size - len(base))))[:size]
        total += size
    layers_complete(m, np.ones(m.n_units, dtype=bool))
    # As a lossy stream leaves it (every third tile-part missing: the concealing
    # path), and as a clean one does: each on its own, as a client meets either.
    tiles = m.unit_tiles.tolist()
    try:
        decode_units(m, {i: u for i, u in units.items() if not (tiles[i] >= 0 and i % 3 == 0)})
    except SGIError:
        pass
    decode_units(m, units)


# --------------------------------------------------------------------------- containers


def container(data: bytes) -> None:
    from sgi.codec import model
    from sgi.codec.container import Container
    from sgi.transport.streaming import StreamableModel

    c = Container.parse(data)
    model.decode_container(c)
    StreamableModel.from_container("fuzz", c)


def fix_crcs(data: bytes) -> bytes:
    """``data`` with its prefix lengths, header CRC and section CRCs made consistent.

    Reads the header length from the prefix; if the header is a msgpack map
    with a section table, each entry's length is clipped to what remains and
    its CRC recomputed.  Anything that does not fit is left as it is.
    """
    if len(data) < 24:
        return data
    magic, version, reserved, hlen, _, plen = struct.unpack_from(">8sB3sIII", data)
    hlen = min(hlen, len(data) - 24)
    header_bytes = data[24 : 24 + hlen]
    rest = data[24 + hlen :]
    try:
        header = msgpack.unpackb(header_bytes, raw=False, strict_map_key=False)
    except Exception:
        header = None
    if isinstance(header, dict) and isinstance(header.get("sections"), list):
        offset = 0
        for entry in header["sections"]:
            if isinstance(entry, list) and len(entry) == 3 and isinstance(entry[1], int):
                length = max(0, min(entry[1], len(rest) - offset))
                entry[1] = length
                entry[2] = zlib.crc32(rest[offset : offset + length])
                offset += length
        try:
            header_bytes = msgpack.packb(header, use_bin_type=True)
        except Exception:
            pass
        plen = len(rest)
    prefix = struct.pack(
        ">8sB3sIII", magic, version, reserved, len(header_bytes), zlib.crc32(header_bytes), plen
    )
    return prefix + header_bytes + rest


def container_crc(data: bytes) -> None:
    container(fix_crcs(data))


def container_header_tree(rng, data: bytearray, _corpus) -> bytearray:
    """Change one to three values of an ``.sgi`` header (the CRCs are the target's to fix)."""
    if len(data) < 24:
        return data
    (hlen,) = struct.unpack_from(">I", data, 12)
    try:
        header = msgpack.unpackb(bytes(data[24 : 24 + hlen]), raw=False, strict_map_key=False)
        tree = mutate_tree(rng, header, rng.choice((1, 1, 2, 3)))
        new = msgpack.packb(tree, use_bin_type=True)
    except Exception:
        return data
    out = bytearray(data[:24]) + new + data[24 + hlen :]
    struct.pack_into(">I", out, 12, len(new))
    return out


# --------------------------------------------------------------------------- codestreams


@cache
def _context_manifest():
    from sgi.transport.streaming import Manifest

    return Manifest.parse((CONTEXT / "manifest.bin").read_bytes())


def units_input(present: list[bool], units: list[bytes]) -> bytes:
    """The ``jp2k_units`` input for these units (``present`` one flag a unit)."""
    bits = bytearray((len(present) + 7) // 8)
    for i, p in enumerate(present):
        if p:
            bits[i // 8] |= 1 << (i % 8)
    return bytes(bits) + b"".join(units)


def jp2k_units(data: bytes) -> None:
    from sgi.transport.streaming import decode_units

    m = _context_manifest()
    n = m.n_units
    nbits = (n + 7) // 8
    bits, blob = data[:nbits], data[nbits:]
    units, offset = {}, 0
    for i, size in enumerate(m.unit_sizes.tolist()):
        piece = blob[offset : offset + size]
        offset += size
        if len(piece) == size and i // 8 < len(bits) and bits[i // 8] >> (i % 8) & 1:
            units[i] = piece
    decode_units(m, units)


# --------------------------------------------------------------------------- sessions


def datagram_records(data: bytes) -> list[tuple[int, bytes]]:
    """``[(flags, datagram), ...]`` of a session target's input: u8 flags, u16 length, bytes."""
    out, at = [], 0
    while at + 3 <= len(data):
        flags, length = data[at], int.from_bytes(data[at + 1 : at + 3], "big")
        out.append((flags, data[at + 3 : at + 3 + length]))
        at += 3 + length
    return out


def records_input(records: list[tuple[int, bytes]]) -> bytes:
    """The inverse of :func:`datagram_records`."""
    return b"".join(bytes([f]) + len(d).to_bytes(2, "big") + d for f, d in records)


def _fix_datagram(flags: int, datagram: bytes, cid: int) -> bytes:
    """Unless ``flags`` says not to: the session's connection id and a valid CRC."""
    from sgi.transport import wire

    if len(datagram) < wire.OVERHEAD:
        return datagram
    body = bytearray(datagram[:-4])
    if not flags & 1:
        body[5:13] = cid.to_bytes(8, "big")  # wire's connection id field
    if not flags & 2:
        return bytes(body) + zlib.crc32(body).to_bytes(4, "big")
    return bytes(body) + datagram[-4:]


def _no_raise(what: str, call, *args) -> None:
    from sgi.errors import SGIError

    try:
        call(*args)
    except SGIError as exc:  # a session must count and drop, not raise
        raise AssertionError(f"{what} raised {type(exc).__name__}: {exc}") from None


def client_session(data: bytes) -> None:
    """A client session fed the server's datagrams of the input; nothing may raise."""
    from sgi.transport.session.client import ClientSession

    session = ClientSession("spot", 0.0, connection_id=100, max_datagram=600, deadline=30.0)
    session.datagrams_to_send(0.0)
    now = 0.0
    for flags, datagram in datagram_records(data):
        now += 0.002 if flags & 4 else 0.05
        _no_raise(
            "receive_datagram",
            session.receive_datagram,
            _fix_datagram(flags, datagram, 100),
            None,
            now,
        )
        timer = session.get_timer()
        if timer is not None and timer <= now:
            _no_raise("handle_timer", session.handle_timer, now)
        while session.next_event() is not None:
            pass
        session.datagrams_to_send(now)
    _no_raise("handle_timer", session.handle_timer, now + 60.0)
    session.datagrams_to_send(now + 60.0)


@cache
def _served_model():
    from sgi.codec.container import Container
    from sgi.transport.session.server import ServedModel, ServerConfig
    from sgi.transport.streaming import StreamableModel

    sgi = next(iter(sorted((CORPUS / "container").glob("seed-*.bin")))).read_bytes()
    config = ServerConfig(rate=200_000, n_packets=8, max_datagram=600)
    model = StreamableModel.from_container("spot", Container.parse(sgi))
    return ServedModel(model, config), config


def server_endpoint(data: bytes) -> None:
    """The server endpoint fed a client's datagrams (from two addresses); nothing may raise."""
    from sgi.transport.session.server import ServerEndpoint

    served, config = _served_model()
    endpoint = ServerEndpoint({"spot": served}, config, b"k" * 32)
    now = 0.0
    for flags, datagram in datagram_records(data):
        now += 0.002 if flags & 4 else 0.05
        address = ("10.0.0.1", 5000) if not flags & 8 else ("10.0.0.2", 5001)
        fixed = _fix_datagram(flags, datagram, 100)
        _no_raise("receive_datagram", endpoint.receive_datagram, fixed, address, now)
        timer = endpoint.get_timer()
        if timer is not None and timer <= now:
            _no_raise("handle_timer", endpoint.handle_timer, now)
        endpoint.compute_wanted_blocks()
        endpoint.datagrams_to_send(now)
        while endpoint.next_event() is not None:
            pass
    _no_raise("handle_timer", endpoint.handle_timer, now + 60.0)
    endpoint.datagrams_to_send(now + 60.0)


def _selftest(data: bytes) -> None:
    """A target with one bug of each kind, so the runner is shown to catch them."""
    import time

    from sgi.errors import ProtocolError

    if data == b"crash":
        raise IndexError("a planted crash")
    if data == b"hang":
        time.sleep(60)
    if data == b"memory":
        _selftest.hoard = b"\x01" * (300 << 20)  # touched: 300 MB resident
    if data[:1] == b"x":
        raise ProtocolError("refused")


TARGETS: dict[str, Target] = {
    t.name: t
    for t in (
        Target("datagram", datagram),
        *(
            Target(name.lower(), _framed(name))
            for name in (
                "REQUEST",
                "CHALLENGE",
                "ECHO",
                "DATA",
                "REPORT",
                "CLOSE",
                "CLOSE_ACK",
                "ERROR",
            )
        ),
        Target("manifest_chunk", _framed("MANIFEST")),
        Target("manifest", manifest, (msgpack_tree,), cost="decode"),
        Target("container", container, cost="decode"),
        Target("container_crc", container_crc, (container_header_tree,), cost="decode"),
        Target("jp2k_units", jp2k_units, cost="decode"),
        Target("client_session", client_session, cost="decode", strict=True),
        Target("server_endpoint", server_endpoint, cost="decode", strict=True),
    )
}
#: Not a parser: the runner's own test (tests/test_fuzz.py).
SELFTEST = Target("_selftest", _selftest)


def get_target(name: str) -> Target:
    """The target called ``name`` (the self-test included); KeyError if none."""
    return SELFTEST if name == SELFTEST.name else TARGETS[name]
