"""The one PNG path: every filter type against a per-byte transcription of the spec,
files written by other libraries, and malformed files."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import pytest

from sgi.codec.png import SIGNATURE, PNGError, decode_png, encode_png

FILTERS = range(5)


def _reference_predictor(kind: int, a: int, b: int, c: int) -> int:
    """The predictor of PNG filter ``kind`` for one byte (ISO/IEC 15948, 9.2 - 9.4)."""
    if kind == 0:
        return 0
    if kind == 1:
        return a
    if kind == 2:
        return b
    if kind == 3:
        return (a + b) // 2
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    if pa <= pb and pa <= pc:
        return a
    return b if pb <= pc else c


def _reference_filter(rows: list[bytes], kinds: list[int], bpp: int) -> bytes:
    """Filter byte rows one byte at a time; the filtered scanlines with their type bytes."""
    out = bytearray()
    previous = bytes(len(rows[0]))
    for row, kind in zip(rows, kinds, strict=True):
        out.append(kind)
        for i, x in enumerate(row):
            a = row[i - bpp] if i >= bpp else 0
            c = previous[i - bpp] if i >= bpp else 0
            out.append((x - _reference_predictor(kind, a, previous[i], c)) % 256)
        previous = row
    return bytes(out)


def _reference_unfilter(scanlines: bytes, height: int, bpp: int) -> list[bytes]:
    """Undo the filters one byte at a time."""
    stride = len(scanlines) // height
    rows, previous = [], bytes(stride - 1)
    for r in range(height):
        kind, line = scanlines[r * stride], scanlines[r * stride + 1 : (r + 1) * stride]
        row = bytearray()
        for i, x in enumerate(line):
            a = row[i - bpp] if i >= bpp else 0
            c = previous[i - bpp] if i >= bpp else 0
            row.append((x + _reference_predictor(kind, a, previous[i], c)) % 256)
        rows.append(bytes(row))
        previous = bytes(row)
    return rows


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _png_from_scanlines(w: int, h: int, depth: int, colour: int, scanlines: bytes) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0)
    return (
        SIGNATURE
        + _chunk(b"IHDR", ihdr)
        + _chunk(b"IDAT", zlib.compress(scanlines))
        + _chunk(b"IEND", b"")
    )


def _scanlines(data: bytes) -> tuple[bytes, int, int]:
    """Inflated image data, height and bytes per pixel of a PNG, read independently."""
    pos, idat = 8, b""
    while pos < len(data):
        length, kind = struct.unpack_from(">I4s", data, pos)
        if kind == b"IHDR":
            w, h, depth, colour = struct.unpack_from(">IIBB", data, pos + 8)
        if kind == b"IDAT":
            idat += data[pos + 8 : pos + 8 + length]
        pos += 12 + length
    channels = {0: 1, 2: 3}[colour]
    return zlib.decompress(idat), h, channels * depth // 8


def _sample_image(rng, dtype, channels, shape=(7, 11)):
    """A smooth ramp plus noise, so the predictors see both small and wrapping residuals."""
    top = np.iinfo(dtype).max
    h, w = shape
    ramp = np.add.outer(np.arange(h) * 37, np.arange(w) * 91)[:, :, None] * (top // 1000)
    noise = rng.integers(0, top // 8, size=(h, w, channels))
    image = ((ramp + noise) % (top + 1)).astype(dtype)
    return image[:, :, 0] if channels == 1 else image


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("channels", [1, 3])
@pytest.mark.parametrize("kind", FILTERS)
def test_each_filter_type_reads_back_as_the_per_byte_reference_wrote_it(kind, channels, dtype):
    rng = np.random.default_rng(kind * 10 + channels)
    image = _sample_image(rng, dtype, channels)
    h, w = image.shape[:2]
    bpp = channels * np.dtype(dtype).itemsize
    rows = image.astype(np.dtype(dtype).newbyteorder(">")).reshape(h, -1).view(np.uint8)
    scanlines = _reference_filter([bytes(r) for r in rows], [kind] * h, bpp)
    depth, colour = 8 * np.dtype(dtype).itemsize, {1: 0, 3: 2}[channels]
    data = _png_from_scanlines(w, h, depth, colour, scanlines)
    pixels, _ = decode_png(data)
    assert pixels.dtype == dtype and pixels.shape == image.shape
    np.testing.assert_array_equal(pixels, image)


@pytest.mark.parametrize("kind", FILTERS)
def test_each_filter_type_we_write_is_what_the_per_byte_reference_reads(kind):
    rng = np.random.default_rng(100 + kind)
    image = _sample_image(rng, np.uint16, 3)
    data = encode_png(image, filter_type=kind)
    scanlines, h, bpp = _scanlines(data)
    assert set(scanlines[:: len(scanlines) // h]) == {kind}
    rows = _reference_unfilter(scanlines, h, bpp)
    back = np.frombuffer(b"".join(rows), ">u2").reshape(image.shape)
    np.testing.assert_array_equal(back, image)
    np.testing.assert_array_equal(decode_png(data)[0], image)


def test_rows_with_mixed_filters_read_back():
    rng = np.random.default_rng(5)
    image = _sample_image(rng, np.uint16, 3, shape=(20, 9))
    rows = image.astype(">u2").reshape(20, -1).view(np.uint8)
    kinds = [int(k) for k in rng.integers(0, 5, 20)]
    scanlines = _reference_filter([bytes(r) for r in rows], kinds, 6)
    pixels, _ = decode_png(_png_from_scanlines(9, 20, 16, 2, scanlines))
    np.testing.assert_array_equal(pixels, image)


def test_a_filtered_16_bit_rgb_png_written_by_imagecodecs_reads_back():
    imagecodecs = pytest.importorskip("imagecodecs")
    rng = np.random.default_rng(3)
    image = (np.cumsum(rng.integers(0, 300, (64, 80, 3)), axis=1) % 65536).astype(np.uint16)
    data = imagecodecs.png_encode(image)
    scanlines, h, _ = _scanlines(data)
    used = set(scanlines[:: len(scanlines) // h])
    assert used - {0}, "imagecodecs wrote only unfiltered rows: the test would prove nothing"
    pixels, _ = decode_png(data)
    np.testing.assert_array_equal(pixels, image)
    np.testing.assert_array_equal(imagecodecs.png_decode(encode_png(image)), image)


def test_an_8_bit_png_written_by_pillow_reads_back_and_pillow_reads_ours():
    from PIL import Image

    rng = np.random.default_rng(4)
    for image in (_sample_image(rng, np.uint8, 3, (30, 40)), _sample_image(rng, np.uint8, 1)):
        buffer = io.BytesIO()
        Image.fromarray(image).save(buffer, format="PNG")
        np.testing.assert_array_equal(decode_png(buffer.getvalue())[0], image)
        np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(encode_png(image)))), image)


def test_ancillary_chunks_round_trip_and_critical_ones_are_refused():
    image = np.zeros((2, 3, 3), np.uint8)
    _, chunks = decode_png(encode_png(image, {b"sgHd": b"\x01\x02"}))
    assert chunks == {b"sgHd": b"\x01\x02"}
    with pytest.raises(PNGError, match="ancillary"):
        encode_png(image, {b"PLTE": b""})


def test_malformed_files_raise_png_error():
    image = np.arange(48, dtype=np.uint16).reshape(4, 4, 3)
    data = encode_png(image)
    corrupt = bytearray(data)
    corrupt[-20] ^= 0xFF
    interlaced = bytearray(data)
    interlaced[8 + 8 + 12] = 1  # IHDR's interlace byte (its CRC is then wrong too)
    ihdr = struct.pack(">IIBBBBB", 4, 4, 16, 2, 0, 0, 1)
    interlaced_ok = data[:8] + _chunk(b"IHDR", ihdr) + data[8 + 25 :]
    palette = data[:8] + _chunk(b"IHDR", struct.pack(">IIBBBBB", 4, 4, 8, 3, 0, 0, 0)) + data[33:]
    bad_filter = _png_from_scanlines(1, 1, 8, 0, b"\x05\x00")
    short = _png_from_scanlines(2, 2, 8, 0, b"\x00\x00\x00\x00\x00")
    for bad, message in [
        (b"not a png at all", "not a PNG"),
        (data[:40], "truncated"),
        (bytes(corrupt), "CRC"),
        (bytes(interlaced), "CRC"),
        (interlaced_ok, "interlaced"),
        (palette, "colour type 3"),
        (bad_filter, "filter type 5"),
        (short, "wrong size"),
        (data[:8] + data[33:], "lacks IHDR"),
    ]:
        with pytest.raises(PNGError, match=message):
            decode_png(bad)
    with pytest.raises(PNGError):
        encode_png(np.zeros((2, 2, 4), np.uint8))
    with pytest.raises(PNGError):
        encode_png(np.zeros((2, 2), np.float32))
