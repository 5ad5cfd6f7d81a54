"""The .sgi container (issue 4): framing, checks, truncations, corruptions, fuzz."""

from __future__ import annotations

import struct
import zlib

import msgpack
import numpy as np
import pytest

from sgi.codec.container import (
    FORMAT_VERSION,
    MAGIC,
    Container,
    header_get,
    pack_array,
    read_container,
    unpack_array,
)
from sgi.errors import ContainerError, SGIError


@pytest.fixture
def sample():
    header = {"kind": "sgi", "layers": [{"width": 4, "height": 3, "min": [0.0, 1.0, -2.5]}]}
    sections = {"a": b"first section", "empty": b"", "b": bytes(range(256)) * 3}
    return Container(header, sections)


def test_round_trip_and_golden_prefix(sample):
    data = bytes(sample)
    parsed = Container.parse(data)
    assert parsed.header == sample.header
    assert list(parsed.sections) == ["a", "empty", "b"]
    assert parsed.sections == sample.sections
    assert bytes(parsed) == data
    # The prefix, field by field (big-endian).
    assert data[:8] == MAGIC == b"\x89SGI\r\n\x1a\n"
    assert data[8] == FORMAT_VERSION and data[9:12] == b"\0\0\0"
    header_len, header_crc, payload_len = struct.unpack(">III", data[12:24])
    header = data[24 : 24 + header_len]
    assert zlib.crc32(header) == header_crc
    assert payload_len == sum(len(s) for s in sample.sections.values())
    assert len(data) == 24 + header_len + payload_len
    table = msgpack.unpackb(header)["sections"]
    assert table == [[n, len(b), zlib.crc32(b)] for n, b in sample.sections.items()]


def test_every_truncation_raises_container_error(sample):
    data = bytes(sample)
    for cut in range(len(data)):
        with pytest.raises(ContainerError):
            Container.parse(data[:cut])
    with pytest.raises(ContainerError, match="trailing"):
        Container.parse(data + b"\0")


def _with_header(header_obj, payload=b"", version=FORMAT_VERSION, reserved=b"\0\0\0"):
    """A file with a valid CRC around an arbitrary header (to reach the later checks)."""
    header = msgpack.packb(header_obj, use_bin_type=True)
    return (
        struct.pack(
            ">8sB3sIII", MAGIC, version, reserved, len(header), zlib.crc32(header), len(payload)
        )
        + header
        + payload
    )


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda d: b"\x89PNG\r\n\x1a\n" + d[8:], "bad magic"),
        (lambda d: d[:8] + bytes([4]) + d[9:], "version 4 is not supported"),
        (lambda d: d[:8] + bytes([0]) + d[9:], "version 0 is not supported"),
        (lambda d: d[:9] + b"\0\0\1" + d[12:], "reserved"),
        (lambda d: d[:24] + bytes([d[24] ^ 1]) + d[25:], "header CRC"),
        (lambda d: d[:-1] + bytes([d[-1] ^ 0x80]), "section 'b' CRC"),
        (lambda d: d[:12] + struct.pack(">I", 1 << 30) + d[16:], "header length"),
        (lambda d: _with_header([1, 2]), "must be a map"),
        (lambda d: _with_header({"x": 1}), "no section table"),
        (lambda d: _with_header({"sections": [["a", 1, 0]]}), "add up to 1"),
        (lambda d: _with_header({"sections": [["a", -1, 0]]}, b""), "bad section table entry"),
        (lambda d: _with_header({"sections": [["a", 0, 0], ["a", 0, 0]]}), "appears twice"),
        (lambda d: _with_header({"sections": [["a", 2, 0]]}, b"xy"), "section 'a' CRC"),
    ],
)
def test_invalid_variants_raise_their_message(sample, make, message):
    with pytest.raises(ContainerError, match=message):
        Container.parse(make(bytes(sample)))


def test_not_msgpack_header_is_an_error():
    junk = b"\xc1\xc1\xc1"  # 0xc1 is never used in msgpack
    data = struct.pack(">8sB3sIII", MAGIC, 1, b"\0\0\0", len(junk), zlib.crc32(junk), 0) + junk
    with pytest.raises(ContainerError, match="not valid msgpack"):
        Container.parse(data)


def test_writing_refuses_reserved_key_and_unpackable_header():
    with pytest.raises(ContainerError, match="reserved"):
        bytes(Container({"sections": 1}))
    with pytest.raises(ContainerError, match="msgpack"):
        bytes(Container({"x": object()}))


def test_fuzz_parses_or_raises_container_error(sample):
    # The only invariant: parse succeeds or raises ContainerError, whatever the bytes.
    rng = np.random.default_rng(20260412)
    data = bytearray(bytes(sample))
    for _ in range(3000):
        case = bytearray(data)
        kind = rng.integers(4)
        if kind == 0:  # flip bytes
            for pos in rng.integers(0, len(case), rng.integers(1, 8)):
                case[pos] = rng.integers(256)
        elif kind == 1:  # cut and splice
            a, b = sorted(rng.integers(0, len(case), 2))
            case = case[:a] + case[b:]
        elif kind == 2:  # random header with a valid CRC
            obj = rng.choice(
                [
                    {"sections": [["a", int(rng.integers(-3, 40)), int(rng.integers(0, 2**32))]]},
                    {"sections": "x"},
                    {"sections": [[1, 2, 3]]},
                    {"sections": [["a", True, 0]]},
                ]
            )
            case = bytearray(_with_header(obj, bytes(rng.integers(0, 256, rng.integers(0, 40)))))
        else:  # random bytes after a valid magic
            case = bytearray(MAGIC + bytes(rng.integers(0, 256, rng.integers(0, 200))))
        try:
            parsed = Container.parse(bytes(case))
        except ContainerError:
            continue
        assert isinstance(parsed.header, dict)


def test_arrays_round_trip_and_refuse_wrong_sizes():
    rng = np.random.default_rng(5)
    a = rng.integers(0, 65536, size=(7, 3)).astype(np.uint16)
    packed = pack_array(a, "<u2")
    np.testing.assert_array_equal(unpack_array(packed, "<u2", (7, 3), "a"), a)
    with pytest.raises(ContainerError, match="holds more than 40 bytes, expected 40 for"):
        unpack_array(packed, "<u2", (5, 4), "a")
    with pytest.raises(ContainerError, match="holds 42 bytes, expected 44 for"):
        unpack_array(packed, "<u2", (11, 2), "a")
    with pytest.raises(ContainerError, match="more than 2 bytes, expected 2 for"):
        unpack_array(packed, "<u2", (1,), "a")  # more data than the shape holds
    with pytest.raises(ContainerError, match="does not decompress"):
        unpack_array(b"not zlib", "<u2", (7, 3), "a")
    with pytest.raises(ContainerError, match="exceeds"):
        unpack_array(packed, "<u2", (1 << 20, 1 << 10), "a")
    with pytest.raises(ContainerError):
        unpack_array(packed + b"tail", "<u2", (7, 3), "a")


def test_header_get_checks_kinds():
    h = {"n": 3, "flag": True, "x": 1.5, "s": "t"}
    assert header_get(h, "n", int) == 3
    assert header_get(h, "x", (int, float)) == 1.5
    with pytest.raises(ContainerError, match="not bool"):
        header_get(h, "flag", int)
    with pytest.raises(ContainerError, match="lacks"):
        header_get(h, "missing", int)
    with pytest.raises(ContainerError, match="must be int"):
        header_get(h, "s", int)


def test_read_container_names_the_file(tmp_path, sample):
    path = tmp_path / "m.sgi"
    path.write_bytes(bytes(sample)[:-3])
    with pytest.raises(ContainerError, match="m.sgi: file truncated"):
        read_container(path)
    with pytest.raises(ContainerError, match="cannot read"):
        read_container(tmp_path / "missing.sgi")
    assert issubclass(ContainerError, SGIError)


def test_version_2_round_trips_and_version_1_stays_the_default(sample):
    from sgi.codec.container import GRID_ONLY_VERSION, SUPPORTED_VERSIONS

    assert FORMAT_VERSION == 1 and SUPPORTED_VERSIONS == (1, 2, 3) and GRID_ONLY_VERSION == 2
    v2 = Container(sample.header, sample.sections, version=2)
    data = bytes(v2)
    assert data[8] == 2 and bytes(sample)[8] == 1
    assert data[9:] == bytes(sample)[9:]  # the version byte is the only difference
    parsed = Container.parse(data)
    assert parsed.version == 2 and parsed.sections == sample.sections


def test_read_container_says_what_a_non_file_is_and_never_blocks_on_a_fifo(tmp_path):
    import os

    os.mkfifo(tmp_path / "pipe.sgi")  # opening it to read would block without a writer
    (tmp_path / "dir.sgi").mkdir()
    with pytest.raises(ContainerError, match="dir.sgi: a directory, not an .sgi file"):
        read_container(tmp_path / "dir.sgi")
    with pytest.raises(ContainerError, match="pipe.sgi: a FIFO, not an .sgi file"):
        read_container(tmp_path / "pipe.sgi")


def test_the_prefix_alone_tells_a_padded_or_truncated_file(sample):
    from sgi.codec.container import check_prefix

    data = bytes(sample)
    version, header_len, _, payload_len = check_prefix(data[:24], len(data))
    assert (version, 24 + header_len + payload_len) == (FORMAT_VERSION, len(data))
    with pytest.raises(ContainerError, match=f"has trailing bytes: {len(data) + 5} bytes"):
        check_prefix(data[:24], len(data) + 5)
    with pytest.raises(ContainerError, match="truncated"):
        check_prefix(data[:24], len(data) - 1)
    with pytest.raises(ContainerError, match="shorter than the 24-byte prefix"):
        check_prefix(data[:10], 10)
