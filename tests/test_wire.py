"""Datagrams of the streaming protocol: golden bytes, round trips, every truncation, fuzz."""

from __future__ import annotations

import re
import struct
import zlib
from dataclasses import replace

import numpy as np
import pytest

from sgi.errors import ProtocolError, SGIError
from sgi.transport import wire

CID = 0x0123456789ABCDEF

SAMPLES = [
    wire.Request(CID, "spot", 1200, 0),
    wire.Request.padded(CID, "armadillo", 1200, 1000),
    wire.Challenge(CID, bytes(range(20))),
    wire.Echo(CID, b"\x01" * 20, "spot", 900),
    wire.Request.padded(CID, "spot", 1200, 1000, repair=False),
    wire.Echo(CID, b"\x01" * 20, "spot", 900, repair=False),
    wire.ManifestChunk(CID, 3, 10, 11_000, b"manifest bytes"),
    wire.Data(CID, 77, 5, 2, 16, 40, 1, 2, ((3, 4), (2, 9)), bytes(range(100))),
    wire.Report(CID, 100, 25, 125, 0.25, 2.5, (1, 7), (40, 41, 42)),  # f32-exact
    wire.Report(CID, 0, 0, 0, 0.0, 0.0),
    wire.Close(CID, wire.CloseReason.DEADLINE, "deadline"),
    wire.CloseAck(CID),
    wire.Error(CID, wire.ErrorCode.UNKNOWN_MODEL, "no model 'x'"),
]


def test_header_layout_is_the_documented_one():
    data = bytes(wire.CloseAck(CID))
    # magic, version 2, type 8, flags 0, connection id, CRC-32: no length, no reserved byte.
    assert data[:13] == b"SG\x02\x08\x00" + CID.to_bytes(8, "big")
    assert data[13:] == struct.pack(">I", zlib.crc32(data[:13]))
    assert len(data) == wire.OVERHEAD == 17
    # The payload is what lies between the header and the CRC.
    error = bytes(wire.Error(CID, 4, "x"))
    assert error[13:-4] == b"\x00\x04x" and len(error) == wire.OVERHEAD + 3


def test_golden_data_packet():
    packet = wire.Data(CID, 0x01020304, 0x0A0B, 2, 16, 0x0102, 1, 3, ((5, 4),), b"\xaa\xbb")
    body = (
        b"SG\x02\x05\x00"
        + CID.to_bytes(8, "big")
        # sequence, block, index, packets, first unit, layers 1..3, one run
        + bytes.fromhex("01020304 0a0b 02 10 0102 01 03 01")
        + bytes.fromhex("0005 04")  # the run: 5 units at w = 4
        + b"\xaa\xbb"
    )
    golden = body + struct.pack(">I", zlib.crc32(body))
    assert bytes(packet) == golden
    assert wire.parse_datagram(golden) == packet


def test_block_template_stamped_per_session_is_that_session_s_packet():
    packet = wire.Data(0, 0, 0, 5, 16, 0x0102, 1, 3, ((5, 4),), bytes(range(256)) * 3)
    template = packet.template()
    for cid, sequence, block in ((CID, 1, 0), (1, 0xFFFFFFFF, 0xFFFF), ((1 << 64) - 1, 77, 3)):
        expected = replace(packet, connection_id=cid, sequence=sequence, block=block)
        stamped = wire.stamp_data(template, cid, sequence, block)
        assert stamped == bytes(expected)
        assert wire.parse_datagram(stamped) == expected


def test_manifest_template_stamped_per_session_is_that_session_s_chunk():
    chunk = wire.ManifestChunk(0, 3, 9, 5000, bytes(range(256)) * 4)
    template = chunk.template()
    for cid, sequence in ((CID, 0), (1, 0xFFFFFFFF), ((1 << 64) - 1, 12345)):
        expected = replace(chunk, connection_id=cid, sequence=sequence)
        stamped = wire.stamp_manifest(template, cid, sequence)
        assert stamped == bytes(expected)
        assert wire.parse_datagram(stamped) == expected


def test_datagram_crc_is_zlib_s_crc32():
    # The protocol's CRC-32 is zlib's, whichever library computes it.
    rng = np.random.default_rng(4)
    for n in (0, 1, 15, 16, 17, 1180, 1200, 65507):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert wire.crc32(data) == zlib.crc32(data)
        assert wire.crc32(data[7:], wire.crc32(data[:7])) == zlib.crc32(data)


@pytest.mark.parametrize("packet", SAMPLES, ids=lambda p: type(p).__name__)
def test_round_trip(packet):
    data = bytes(packet)
    parsed = wire.parse_datagram(data)
    assert parsed == packet
    assert bytes(parsed) == data


def test_padded_request_is_the_asked_size():
    assert len(bytes(wire.Request.padded(CID, "spot", 1200, 1200))) == 1200


@pytest.mark.parametrize("packet", SAMPLES, ids=lambda p: type(p).__name__)
def test_every_truncation_and_extension_raises(packet):
    data = bytes(packet)
    for n in range(len(data)):
        with pytest.raises(ProtocolError):
            wire.parse_datagram(data[:n])
    with pytest.raises(ProtocolError, match="CRC mismatch"):
        wire.parse_datagram(data + b"\0")


def _reframe(data: bytes) -> bytes:
    """Recompute the CRC so a mutation reaches the field checks."""
    body = data[:-4]
    return body + struct.pack(">I", zlib.crc32(body))


def _with_payload(ptype: int, payload: bytes) -> bytes:
    head = wire.HEADER.pack(wire.MAGIC, wire.PROTOCOL_VERSION, ptype, 0, CID)
    return head + payload + struct.pack(">I", zlib.crc32(head + payload))


def test_invalid_variants_have_exact_messages():
    good = bytearray(bytes(wire.CloseAck(CID)))
    cases = []
    bad = bytearray(good)
    bad[0] = ord("X")
    cases.append((_reframe(bytes(bad)), "not an SGI datagram (bad magic)"))
    bad = bytearray(good)
    bad[2] = 9
    cases.append((_reframe(bytes(bad)), "protocol version 9 is not supported (2)"))
    old = b"SG\x01\x08\x00\x00" + CID.to_bytes(8, "big") + b"\x00\x00"  # version 1's CLOSE_ACK
    cases.append((old + struct.pack(">I", zlib.crc32(old)), "protocol version 1 is not supported"))
    bad = bytearray(good)
    bad[3] = 99
    cases.append((_reframe(bytes(bad)), "unknown datagram type 99"))
    bad = bytearray(good)
    bad[4] = 1
    cases.append((_reframe(bytes(bad)), "unknown flags 0x01"))
    bad = bytearray(good)
    bad[-1] ^= 1
    cases.append((bytes(bad), "CRC mismatch: the datagram is corrupt"))
    cases.append((b"\0" * 5, "datagram of 5 bytes is shorter than 17"))
    # Field checks behind a valid CRC.
    data_type = wire.PacketType.DATA
    head = struct.pack(">IHBBHBBB", 1, 0, 20, 16, 0, 1, 1, 1)
    cases.append(
        (_with_payload(data_type, head + b"\x00\x01\x04x"), "data: packet 20 of a 16-packet block")
    )
    head = struct.pack(">IHBBHBBB", 1, 0, 0, 16, 0, 1, 1, 2)
    cases.append(
        (
            _with_payload(data_type, head + b"\x00\x01\x09\x00\x01\x04x"),
            "data: run of 1 units at w = 4 in a 16-packet block (w must be 1..N and not decrease)",
        )
    )
    cases.append(
        (
            _with_payload(wire.PacketType.MANIFEST, struct.pack(">HHII", 5, 5, 10, 0) + b"x"),
            "manifest chunk 5 of 5",
        )
    )
    cases.append(
        (
            _with_payload(wire.PacketType.REQUEST, b"\x00\x03abc"),
            "request: metadata is not valid msgpack",
        )
    )
    meta = b"\x00\x01\x90"  # msgpack empty array
    cases.append(
        (_with_payload(wire.PacketType.REQUEST, meta), "request: metadata must be a map, not list")
    )
    cases.append(
        (
            _with_payload(wire.PacketType.CHALLENGE, b"\x05ab"),
            "challenge: cookie needs 5 bytes at offset 1, 2 remain",
        )
    )
    report = struct.pack(">IIIffH", 1, 1, 2, float("nan"), 1.0, 0) + b"\x00\x00"
    cases.append(
        (_with_payload(wire.PacketType.REPORT, report), "report: loss rate nan not in [0, 1]")
    )
    cases.append((_with_payload(wire.PacketType.CLOSE, b"\x00\xff"), "close: message is not UTF-8"))
    for data, message in cases:
        with pytest.raises(ProtocolError) as info:
            wire.parse_datagram(data)
        assert str(info.value).startswith(message), (str(info.value), message)
        assert isinstance(info.value, SGIError)


def test_request_metadata_is_checked():
    import msgpack

    def request(meta) -> bytes:
        body = msgpack.packb(meta)
        return _with_payload(wire.PacketType.REQUEST, struct.pack(">H", len(body)) + body)

    for meta, message in [
        ({"model": "spot"}, "request: metadata keys must be model and datagram"),
        ({"model": "", "datagram": 1200}, "request: model name must be 1..200 characters"),
        ({"model": "s", "datagram": 10}, "request: datagram size 10 not in 256..65507"),
        ({"model": "s", "datagram": True}, "request metadata['datagram'] must be int, not bool"),
        ({"model": 7, "datagram": 1200}, "request metadata['model'] must be str, not int"),
        ({"model": "s", "datagram": 300, "x": 1}, "request: metadata keys must be model and"),
        ({"model": "s", "datagram": 300, "repair": 0}, "request metadata['repair'] must be bool"),
        ({"model": "s", "datagram": 300, "repair": True}, "request: metadata repair, when"),
    ]:
        with pytest.raises(ProtocolError, match="^" + re.escape(message)):
            wire.parse_datagram(request(meta))
    with pytest.raises(ProtocolError, match="padding is not zero"):
        wire.parse_datagram(
            _reframe(bytes(wire.Request.padded(CID, "s", 300, 1200))[:-5] + b"\x01" + b"\0" * 4)
        )


def test_writers_refuse_what_the_parser_would():
    for packet in [
        wire.Data(CID, 0, 0, 0, 16, 0, 1, 1, ((1, 17),), b"x"),
        wire.Data(CID, 0, 0, 0, 16, 0, 2, 1, ((1, 1),), b"x"),
        wire.Data(CID, 0, 0, 0, 16, 0, 1, 1, (), b"x"),
        wire.Report(CID, 1, 1, 1, 1.5, 1.0),
        wire.ManifestChunk(CID, 0, 1, 5, b"too long"),
        wire.Challenge(CID, b"x" * 65),
        wire.Close(CID, 300),
        wire.CloseAck(1 << 64),
    ]:
        with pytest.raises(ProtocolError):
            bytes(packet)


def test_cookie_binds_address_connection_and_time():
    jar = wire.CookieJar(b"k" * 32, lifetime=10.0)
    addr = ("127.0.0.1", 5000)
    cookie = jar.issue(addr, CID, now=100.0)
    assert len(cookie) == 20
    assert jar.valid(cookie, addr, CID, now=105.0)
    assert not jar.valid(cookie, ("127.0.0.1", 5001), CID, now=105.0)
    assert not jar.valid(cookie, ("127.0.0.2", 5000), CID, now=105.0)
    assert not jar.valid(cookie, addr, CID + 1, now=105.0)
    assert not jar.valid(cookie, addr, CID, now=110.5)  # expired
    assert not jar.valid(cookie[:-1] + bytes([cookie[-1] ^ 1]), addr, CID, now=101.0)
    assert not wire.CookieJar(b"j" * 32).valid(cookie, addr, CID, now=101.0)


def test_fuzz_parses_or_raises_protocol_error():
    rng = np.random.default_rng(20261212)
    seeds = [bytes(p) for p in SAMPLES]
    parsed = 0
    for i in range(6000):
        base = bytearray(seeds[i % len(seeds)])
        kind = i % 4
        if kind == 0:  # random bytes with a valid frame
            payload = rng.integers(0, 256, int(rng.integers(0, 80)), dtype=np.uint8).tobytes()
            data = _with_payload(int(rng.integers(1, 11)), payload)
        elif kind == 1:  # flips, CRC fixed so the field checks are reached
            for _ in range(int(rng.integers(1, 4))):
                base[int(rng.integers(0, len(base) - 4))] ^= 1 << int(rng.integers(0, 8))
            data = _reframe(bytes(base))
        elif kind == 2:  # truncate the payload, CRC fixed
            cut = int(rng.integers(wire.HEADER.size, len(base) - 3))
            body = bytes(base[:cut])
            data = body + struct.pack(">I", zlib.crc32(body))
        else:  # pure noise
            data = rng.integers(0, 256, int(rng.integers(0, 200)), dtype=np.uint8).tobytes()
        try:
            packet = wire.parse_datagram(data)
        except ProtocolError:
            continue
        parsed += 1
        assert bytes(packet) == data  # whatever parses is canonical
    assert parsed > 100


def test_layout_sizes_are_the_lengths_of_real_datagrams():
    """wire's size functions against the byte counts of datagrams it writes."""
    for runs in range(1, wire.MAX_RUNS + 1):
        plan = tuple((1, 2) for _ in range(runs))
        packet = wire.Data(CID, 0, 0, 0, 16, 0, 1, 1, plan, b"r" * 37)
        assert len(bytes(packet)) == wire.data_header_size(runs) + 37
    for max_datagram in (256, 400, 1200, wire.MAX_UDP_PAYLOAD):
        # The longest row with the most runs fills the datagram exactly.
        row = wire.data_row_size(max_datagram)
        plan = tuple((1, 2) for _ in range(wire.MAX_RUNS))
        packet = wire.Data(CID, 0, 0, 0, 16, 0, 1, 1, plan, b"r" * row)
        assert len(bytes(packet)) == max_datagram
        step = wire.manifest_chunk_size(max_datagram)
        chunk = wire.ManifestChunk(CID, 0, 1, wire.MAX_MANIFEST_BYTES, b"m" * step)
        assert len(bytes(chunk)) == max_datagram
        # A report with as many missing numbers as it carries fits; one more does not.
        room = wire.report_capacity(max_datagram)
        chunks, units = tuple(range(room // 3)), tuple(range(room - room // 3))
        full = wire.Report(CID, 0, 0, 0, 0.0, 0.0, chunks, units)
        assert max_datagram - 1 <= len(bytes(full)) <= max_datagram
        over = wire.Report(CID, 0, 0, 0, 0.0, 0.0, chunks, units + (0,))
        if max_datagram < wire.MAX_UDP_PAYLOAD:
            assert len(bytes(over)) > max_datagram
        else:  # no datagram is written longer than one UDP carries
            with pytest.raises(ProtocolError, match="exceeds"):
                bytes(over)


def test_a_plan_of_more_than_max_runs_is_refused_both_ways():
    plan = tuple((1, 2) for _ in range(wire.MAX_RUNS + 1))
    with pytest.raises(ProtocolError, match=f"need 1..{wire.MAX_RUNS}"):
        bytes(wire.Data(CID, 0, 0, 0, 16, 0, 1, 1, plan, b"x"))
    head = struct.pack(">IHBBHBBB", 1, 0, 0, 16, 0, 1, 1, len(plan))
    runs = b"".join(struct.pack(">HB", 1, 2) for _ in plan)
    with pytest.raises(ProtocolError, match=f"data: {len(plan)} runs, need 1..{wire.MAX_RUNS}"):
        wire.parse_datagram(_with_payload(wire.PacketType.DATA, head + runs + b"x"))


def test_forward_only_flag_is_a_key_only_when_set():
    import msgpack

    # Without the flag a request is byte for byte what it was before the key existed.
    old_meta = msgpack.packb({"model": "spot", "datagram": 1200})
    plain = bytes(wire.Request(CID, "spot", 1200))
    assert plain[wire.HEADER.size : -4] == struct.pack(">H", len(old_meta)) + old_meta
    assert wire.parse_datagram(plain).repair is True
    forward = wire.Request.padded(CID, "spot", 1200, 1200, repair=False)
    data = bytes(forward)
    assert len(data) == 1200 == len(bytes(wire.Request.padded(CID, "spot", 1200, 1200)))
    parsed = wire.parse_datagram(data)
    assert parsed == forward and parsed.repair is False
    echo = wire.parse_datagram(bytes(wire.Echo(CID, b"c" * 20, "spot", 1200, repair=False)))
    assert echo.repair is False
