"""PNG files, written and read by this module alone: 8- or 16-bit, grey or RGB.

The one PNG path of the project: the 16-bit geometry image (Pillow cannot
keep 16-bit RGB), the normal maps, the renders of the tools and the client.

Writing (:func:`encode_png`) puts every row through one filter (None by
default, or any of the five) and can add private ancillary chunks, such as
the geometry image's range header.  Reading (:func:`decode_png`) checks
every chunk's CRC and accepts every filter type of the PNG specification
(ISO/IEC 15948, section 9), row by row, so a file written by another tool
with adaptive filtering reads back.  The filters, for a byte ``x`` with ``a``
the byte ``bpp`` to its left, ``b`` the byte above and ``c`` the byte above
``a`` (0 outside the image)::

    0 None     x
    1 Sub      x - a
    2 Up       x - b
    3 Average  x - floor((a + b) / 2)
    4 Paeth    x - paeth(a, b, c)   (the one of a, b, c nearest a + b - c)

all modulo 256.  Rows filtered with None, Sub or Up are undone with array
operations; Average and Paeth depend on the byte just reconstructed, so
those rows are undone one pixel at a time (what a reader must do; this
module's own files use None).  Interlaced files and palette, alpha and
low-bit-depth images are refused with a :class:`PNGError`.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Mapping

import numpy as np

from sgi.errors import SGIError

SIGNATURE = b"\x89PNG\r\n\x1a\n"

#: The filter types, by number.
FILTER_NONE, FILTER_SUB, FILTER_UP, FILTER_AVERAGE, FILTER_PAETH = range(5)

#: Colour type by channel count: 0 grey, 2 RGB.
_COLOUR_TYPES = {1: 0, 3: 2}

#: Largest side accepted from a file: bounds what a hostile header can make us allocate.
MAX_SIDE = 1 << 15


class PNGError(SGIError):
    """A PNG file is truncated, corrupt, or of a kind this module does not read."""


def encode_png(
    pixels: np.ndarray,
    chunks: Mapping[bytes, bytes] | None = None,
    filter_type: int = FILTER_NONE,
    level: int = 6,
) -> bytes:
    """The PNG file of ``pixels``.

    Parameters
    ----------
    pixels : (h, w) or (h, w, 1) or (h, w, 3), uint8 or uint16
        Grey or RGB samples; uint16 writes a 16-bit file.
    chunks : {type: body}
        Ancillary chunks written between IHDR and IDAT, for instance the
        geometry image's header; each type is four ASCII letters, the first
        lower case (ancillary).
    filter_type : int
        The filter every row goes through, 0 .. 4 (see the module docstring).
    level : int
        zlib compression level.
    """
    pixels = np.asarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if pixels.ndim != 3 or pixels.shape[2] not in _COLOUR_TYPES or min(pixels.shape[:2]) < 1:
        raise PNGError(f"expected an (h, w), (h, w, 1) or (h, w, 3) image, got {pixels.shape}")
    if pixels.dtype not in (np.uint8, np.uint16):
        raise PNGError(f"expected uint8 or uint16 samples, got {pixels.dtype}")
    if filter_type not in range(5):
        raise PNGError(f"PNG filter types are 0 .. 4, not {filter_type!r}")
    h, w, c = pixels.shape
    depth = 8 * pixels.dtype.itemsize
    rows = pixels.astype(f">u{pixels.dtype.itemsize}").view(np.uint8).reshape(h, -1)
    filtered = filter_rows(rows, c * pixels.dtype.itemsize, filter_type)
    raw = np.concatenate([np.full((h, 1), filter_type, np.uint8), filtered], axis=1)
    ihdr = struct.pack(">IIBBBBB", w, h, depth, _COLOUR_TYPES[c], 0, 0, 0)
    parts = [SIGNATURE, _chunk(b"IHDR", ihdr)]
    for kind, body in (chunks or {}).items():
        if len(kind) != 4 or not kind.isalpha() or not kind[:1].islower():
            raise PNGError(f"{kind!r} is not an ancillary chunk type")
        parts.append(_chunk(kind, body))
    parts += [_chunk(b"IDAT", zlib.compress(raw.tobytes(), level)), _chunk(b"IEND", b"")]
    return b"".join(parts)


def decode_png(data: bytes) -> tuple[np.ndarray, dict[bytes, bytes]]:
    """Pixels and ancillary chunks of a PNG file.

    Returns
    -------
    pixels : (h, w) or (h, w, 3), uint8 or uint16
        Grey files come back 2-D.
    chunks : {type: body}
        Every chunk other than IHDR, IDAT and IEND (the last of each type).

    Raises
    ------
    PNGError
        On a bad signature or CRC, a truncated file, corrupt image data, or
        a kind of PNG this module does not read.
    """
    data = bytes(data)
    if data[:8] != SIGNATURE:
        raise PNGError("not a PNG file")
    pos, chunks, idat, ihdr, ended = 8, {}, [], None, False
    while pos < len(data):
        if pos + 12 > len(data):
            raise PNGError(f"PNG is truncated at byte {pos}")
        length, kind = struct.unpack_from(">I4s", data, pos)
        end = pos + 12 + length
        if end > len(data):
            raise PNGError(f"PNG chunk {kind!r} is truncated")
        body = data[pos + 8 : end - 4]
        (crc,) = struct.unpack_from(">I", data, end - 4)
        if zlib.crc32(kind + body) != crc:
            raise PNGError(f"PNG chunk {kind!r} is corrupt (CRC mismatch)")
        if kind == b"IHDR":
            ihdr = body
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            ended = True
            break
        else:
            chunks[kind] = body
        pos = end
    if ihdr is None or not idat or not ended:
        raise PNGError("PNG lacks IHDR, IDAT or IEND")
    if len(ihdr) != 13:
        raise PNGError(f"PNG IHDR is {len(ihdr)} bytes, not 13")
    w, h, depth, colour, compression, filtering, interlace = struct.unpack(">IIBBBBB", ihdr)
    channels = {v: k for k, v in _COLOUR_TYPES.items()}.get(colour)
    if channels is None or depth not in (8, 16):
        raise PNGError(f"PNG colour type {colour} at depth {depth}: only 8/16-bit grey or RGB")
    if interlace or compression or filtering:
        raise PNGError("interlaced PNGs (or unknown compression or filter methods) are not read")
    if not (0 < w <= MAX_SIDE and 0 < h <= MAX_SIDE):
        raise PNGError(f"PNG is {w} x {h}, outside 1 .. {MAX_SIDE} pixels a side")
    bpp = channels * depth // 8
    stride = 1 + w * bpp
    inflater = zlib.decompressobj()
    try:
        raw = inflater.decompress(b"".join(idat), h * stride + 1)
    except zlib.error as exc:
        raise PNGError(f"PNG image data is corrupt: {exc}") from None
    if len(raw) != h * stride or not inflater.eof:
        raise PNGError("PNG image data has the wrong size")
    raw = np.frombuffer(raw, np.uint8).reshape(h, stride)
    rows = unfilter_rows(raw[:, 0], raw[:, 1:], bpp)
    pixels = rows.view(f">u{depth // 8}").reshape(h, w, channels).astype(f"u{depth // 8}")
    return (pixels[:, :, 0] if channels == 1 else pixels), chunks


def filter_rows(rows: np.ndarray, bpp: int, filter_type: int) -> np.ndarray:
    """``(h, n) uint8`` rows through one PNG filter; ``bpp`` bytes per pixel (at least 1)."""
    x = rows.astype(np.int16)
    a, b, c = _neighbours(x, bpp)
    if filter_type == FILTER_NONE:
        predicted = np.zeros_like(x)
    elif filter_type == FILTER_SUB:
        predicted = a
    elif filter_type == FILTER_UP:
        predicted = b
    elif filter_type == FILTER_AVERAGE:
        predicted = (a + b) >> 1
    else:
        predicted = _paeth(a, b, c)
    return ((x - predicted) & 0xFF).astype(np.uint8)


def unfilter_rows(types: np.ndarray, filtered: np.ndarray, bpp: int) -> np.ndarray:
    """Undo each row's filter: ``types : (h,) uint8``, ``filtered : (h, n) uint8`` -> ``(h, n)``."""
    h, n = filtered.shape
    out = np.zeros((h, n), np.uint8)
    above = np.zeros(n, np.int64)
    for i in range(h):
        kind = int(types[i])
        row = filtered[i].astype(np.int64)
        if kind == FILTER_NONE:
            line = row
        elif kind == FILTER_SUB:
            # x = r + a: a running sum along each of the bpp byte positions.
            line = np.cumsum(row.reshape(-1, bpp), axis=0).ravel() & 0xFF
        elif kind == FILTER_UP:
            line = (row + above) & 0xFF
        elif kind in (FILTER_AVERAGE, FILTER_PAETH):
            line = _unfilter_sequential(kind, row, above, bpp)
        else:
            raise PNGError(f"PNG row {i} has filter type {kind}, not 0 .. 4")
        out[i] = line
        above = line
    return out


def _unfilter_sequential(kind: int, row: np.ndarray, above: np.ndarray, bpp: int) -> np.ndarray:
    """Average and Paeth rows: each pixel's prediction needs the one just rebuilt."""
    pixels = row.reshape(-1, bpp)
    up = above.reshape(-1, bpp)
    line = np.empty_like(pixels)
    left = np.zeros(bpp, np.int64)
    corner = np.zeros(bpp, np.int64)
    for j in range(len(pixels)):
        b = up[j]
        predicted = (left + b) >> 1 if kind == FILTER_AVERAGE else _paeth(left, b, corner)
        left = (pixels[j] + predicted) & 0xFF
        line[j] = left
        corner = b
    return line.ravel()


def _neighbours(x: np.ndarray, bpp: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left (a), above (b) and above-left (c) of every byte of ``(h, n)`` rows, 0 outside."""
    a = np.zeros_like(x)
    a[:, bpp:] = x[:, :-bpp]
    b = np.zeros_like(x)
    b[1:] = x[:-1]
    c = np.zeros_like(x)
    c[1:] = a[:-1]
    return a, b, c


def _paeth(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The Paeth predictor (PNG 9.4): of a, b, c the nearest to a + b - c, ties to a then b."""
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
