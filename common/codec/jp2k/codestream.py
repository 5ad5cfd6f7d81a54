"""The JPEG 2000 codestream parser: marker segments, the tile grid, tile-parts.

This package's own parser (``struct``, big-endian, every length checked
against the buffer, ITU-T T.800 Annex A); malformed input raises
:class:`~sgi.errors.CodecError`.  It reads what the rest of the package
needs and no more: the image and tile geometry from SIZ, the number of
quality layers from COD, and each tile-part's SOT fields and extent.  It
rejects a gap in a tile's TPsot sequence (OpenJPEG fails on one: "Invalid
tile part index") and PPM (packed packet headers, which would point at the
wrong packets once tile-parts are removed; OpenJPEG never writes them).
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from sgi.errors import CodecError

# Marker codes (ITU-T T.800 Table A.2).
SOC, SOT, SOD, EOC = 0xFF4F, 0xFF90, 0xFF93, 0xFFD9
SIZ, COD, QCD = 0xFF51, 0xFF52, 0xFF5C
TLM, PLM, PPM = 0xFF55, 0xFF57, 0xFF60
COM = 0xFF64
#: Main-header markers that index tile-parts and so go stale when some are removed.
TILE_INDEXING_MARKERS = (TLM, PLM)
#: Markers without a length field (T.800 A.1.3; 0xFF30-0xFF3F are reserved ones).
_MARKERS_WITHOUT_LENGTH = {SOC, SOD, EOC} | set(range(0xFF30, 0xFF40))

SOT_LENGTH = 12  # marker (2) + Lsot (2) + Isot (2) + Psot (4) + TPsot (1) + TNsot (1)


@dataclass(frozen=True)
class TileGrid:
    """Image and tile geometry from the SIZ marker (T.800 B.3), in image pixels.

    ``depths`` is ``((bits, signed), ...)`` per component.
    """

    width: int
    height: int
    x_offset: int
    y_offset: int
    tile_width: int
    tile_height: int
    tile_x_offset: int
    tile_y_offset: int
    components: int
    depths: tuple[tuple[int, bool], ...]

    @property
    def tiles_across(self) -> int:
        return -(-(self.x_offset + self.width - self.tile_x_offset) // self.tile_width)

    @property
    def tiles_down(self) -> int:
        return -(-(self.y_offset + self.height - self.tile_y_offset) // self.tile_height)

    @property
    def tile_count(self) -> int:
        return self.tiles_across * self.tiles_down

    def tile_bounds(self, tile: int) -> tuple[int, int, int, int]:
        """``(row0, row1, col0, col1)`` of tile ``tile`` in image pixels (half-open)."""
        p, q = tile % self.tiles_across, tile // self.tiles_across
        x0 = max(self.tile_x_offset + p * self.tile_width, self.x_offset) - self.x_offset
        x1 = min(self.tile_x_offset + (p + 1) * self.tile_width, self.x_offset + self.width)
        y0 = max(self.tile_y_offset + q * self.tile_height, self.y_offset) - self.y_offset
        y1 = min(self.tile_y_offset + (q + 1) * self.tile_height, self.y_offset + self.height)
        return y0, y1 - self.y_offset, x0, x1 - self.x_offset

    def tile_index_map(self) -> np.ndarray:
        """``(height, width) int64``: the tile index of every pixel."""
        rows = (np.arange(self.height) + self.y_offset - self.tile_y_offset) // self.tile_height
        cols = (np.arange(self.width) + self.x_offset - self.tile_x_offset) // self.tile_width
        return rows[:, None] * self.tiles_across + cols[None, :]

    def missing_mask(self, present_tiles: Iterable[int]) -> np.ndarray:
        """``(height, width) bool``: True where the pixel's tile is not in ``present_tiles``."""
        present = np.zeros(self.tile_count, dtype=bool)
        present[np.fromiter(present_tiles, dtype=np.int64)] = True
        return ~present[self.tile_index_map()]


@dataclass(frozen=True)
class TilePart:
    """One tile-part: its SOT fields and its bytes from SOT to the end of its data."""

    tile: int
    part: int
    parts: int  # TNsot: 0 when the encoder did not say
    data: bytes


@dataclass(frozen=True)
class Codestream:
    """A parsed codestream: main header (SOC .. before the first SOT), tile-parts.

    ``bytes(Codestream.parse(b)) == b`` for a codestream whose tile-parts all
    give their length (Psot != 0) and which ends in EOC.
    """

    main_header: bytes
    grid: TileGrid
    quality_layers: int
    tile_parts: tuple[TilePart, ...]

    def __bytes__(self) -> bytes:
        return self.main_header + b"".join(p.data for p in self.tile_parts) + struct.pack(">H", EOC)

    @classmethod
    def parse(cls, data: bytes) -> Codestream:
        """Parse and validate; raises :class:`CodecError` on anything malformed."""
        data = bytes(data)
        main_end, grid, layers = parse_main_header(data)
        parts = []
        offset = main_end
        seen_parts: dict[int, int] = {}
        while True:
            if offset + 2 > len(data):
                raise CodecError(f"codestream ends at byte {len(data)} without an EOC marker")
            (marker,) = struct.unpack_from(">H", data, offset)
            if marker == EOC:
                if offset + 2 != len(data):
                    raise CodecError(f"{len(data) - offset - 2} bytes after the EOC marker")
                break
            if marker != SOT:
                raise CodecError(f"expected SOT or EOC at byte {offset}, found 0x{marker:04X}")
            part = parse_tile_part(data, offset, grid)
            expected = seen_parts.get(part.tile, 0)
            if part.part != expected:
                raise CodecError(
                    f"tile {part.tile}: tile-part {part.part} where {expected} was expected"
                )
            seen_parts[part.tile] = expected + 1
            parts.append(part)
            offset += len(part.data)
        return cls(
            main_header=data[:main_end], grid=grid, quality_layers=layers, tile_parts=tuple(parts)
        )


def marker_segment(data: bytes, offset: int, limit: int) -> tuple[int, int]:
    """Marker and total size (marker included) of the marker segment at ``offset``."""
    if offset + 2 > limit:
        raise CodecError(f"truncated marker at byte {offset}")
    (marker,) = struct.unpack_from(">H", data, offset)
    if marker < 0xFF01:
        raise CodecError(f"expected a marker at byte {offset}, found 0x{marker:04X}")
    if marker in _MARKERS_WITHOUT_LENGTH:
        return marker, 2
    if offset + 4 > limit:
        raise CodecError(f"truncated length of marker 0x{marker:04X} at byte {offset}")
    (length,) = struct.unpack_from(">H", data, offset + 2)
    if length < 2 or offset + 2 + length > limit:
        raise CodecError(
            f"marker 0x{marker:04X} at byte {offset}: length {length} runs past byte {limit}"
        )
    return marker, 2 + length


def strip_markers(main_header: bytes, markers: Iterable[int]) -> bytes:
    """A standalone main header (SOC up to the first SOT) without the given marker segments.

    For COM (OpenJPEG's 39-byte "Created by OpenJPEG version ..." comment),
    which no decoder needs: the codestream decodes to the same pixels
    without it.  Raises :class:`CodecError` for a header that does not parse.
    """
    main_header = bytes(main_header)
    parse_main_header(main_header, standalone=True)
    drop = set(markers)
    kept, offset = [main_header[:2]], 2
    while offset < len(main_header):
        marker, size = marker_segment(main_header, offset, len(main_header))
        if marker not in drop:
            kept.append(main_header[offset : offset + size])
        offset += size
    return b"".join(kept)


def _parse_siz(data: bytes, offset: int, size: int) -> TileGrid:
    if size < 2 + 38:
        raise CodecError(f"SIZ marker too short ({size - 2} bytes)")
    (_, _, xsiz, ysiz, xo, yo, xt, yt, xto, yto, csiz) = struct.unpack_from(
        ">HHIIIIIIIIH", data, offset + 2
    )
    if size != 2 + 38 + 3 * csiz or csiz < 1:
        raise CodecError(f"SIZ length {size - 2} does not match {csiz} components")
    if not (xsiz > xo and ysiz > yo and xt > 0 and yt > 0):
        raise CodecError(f"SIZ describes an empty image or tile ({xsiz}x{ysiz}, tile {xt}x{yt})")
    if not (xto <= xo and yto <= yo and xto + xt > xo and yto + yt > yo):
        raise CodecError("SIZ tile offsets do not cover the image origin")
    comps = struct.unpack_from(f">{3 * csiz}B", data, offset + 40)
    depths = []
    for ssiz, dx, dy in zip(comps[0::3], comps[1::3], comps[2::3], strict=True):
        bits = (ssiz & 0x7F) + 1
        if bits > 38 or dx != 1 or dy != 1:
            raise CodecError(f"unsupported component: {bits} bits, subsampling {dx}x{dy}")
        depths.append((bits, bool(ssiz & 0x80)))
    grid = TileGrid(
        width=xsiz - xo,
        height=ysiz - yo,
        x_offset=xo,
        y_offset=yo,
        tile_width=xt,
        tile_height=yt,
        tile_x_offset=xto,
        tile_y_offset=yto,
        components=csiz,
        depths=tuple(depths),
    )
    if grid.tile_count > 65535:
        raise CodecError(f"{grid.tile_count} tiles, more than a codestream can index")
    return grid


def parse_main_header(data: bytes, standalone: bool = False) -> tuple[int, TileGrid, int]:
    """End offset of the main header, its tile grid and number of quality layers.

    ``standalone``: ``data`` is a main header alone (it ends where SOT would start).
    """
    if len(data) < 2 or struct.unpack_from(">H", data, 0)[0] != SOC:
        raise CodecError("not a JPEG 2000 codestream: no SOC marker")
    offset = 2
    grid = None
    layers = None
    have_qcd = False
    while True:
        if standalone and offset == len(data):
            break
        marker, size = marker_segment(data, offset, len(data))
        if marker == SOT:
            if standalone:
                raise CodecError(f"SOT inside a main header at byte {offset}")
            break
        if marker in (SOC, SOD, EOC):
            raise CodecError(f"marker 0x{marker:04X} inside the main header at byte {offset}")
        if grid is None and marker != SIZ:
            raise CodecError(f"first main-header marker is 0x{marker:04X}, not SIZ")
        if marker == SIZ:
            if grid is not None:
                raise CodecError("second SIZ marker")
            grid = _parse_siz(data, offset, size)
        elif marker == COD:
            if size < 2 + 12:
                raise CodecError(f"COD marker too short ({size - 2} bytes)")
            (layers,) = struct.unpack_from(">H", data, offset + 6)
            if layers < 1:
                raise CodecError("COD says zero quality layers")
        elif marker == QCD:
            have_qcd = True
        elif marker == PPM:
            # Packed packet headers for all tiles: removing tile-parts would leave
            # them pointing at the wrong packets.  OpenJPEG never writes PPM here.
            raise CodecError("codestreams with PPM (packed packet headers) are not supported")
        offset += size
    if layers is None or not have_qcd:
        raise CodecError("main header lacks a COD or QCD marker")
    return offset, grid, layers


def parse_tile_part(data: bytes, offset: int, grid: TileGrid) -> TilePart:
    if offset + SOT_LENGTH > len(data):
        raise CodecError(f"truncated SOT marker at byte {offset}")
    _, lsot, isot, psot, tpsot, tnsot = struct.unpack_from(">HHHIBB", data, offset)
    if lsot != 10:
        raise CodecError(f"SOT at byte {offset} has length {lsot}, not 10")
    if isot >= grid.tile_count:
        raise CodecError(f"SOT at byte {offset}: tile {isot} of {grid.tile_count}")
    if tnsot and tpsot >= tnsot:
        raise CodecError(f"SOT at byte {offset}: tile-part {tpsot} of {tnsot}")
    if psot == 0:
        # "Until EOC": only legal for the last tile-part of the codestream.
        end = len(data) - 2
        if end < offset or struct.unpack_from(">H", data, end)[0] != EOC:
            raise CodecError("last tile-part runs to the end but the codestream lacks EOC")
        psot = end - offset
    if psot < SOT_LENGTH + 2 or offset + psot > len(data):
        raise CodecError(
            f"tile-part at byte {offset} claims {psot} bytes, {len(data) - offset} remain"
        )
    end = offset + psot
    cursor = offset + SOT_LENGTH
    while True:
        marker, size = marker_segment(data, cursor, end)
        if marker == SOD:
            break
        if marker in (SOC, SOT, EOC, SIZ):
            raise CodecError(f"marker 0x{marker:04X} inside a tile-part header at byte {cursor}")
        cursor += size
    part_bytes = bytearray(data[offset:end])
    struct.pack_into(">I", part_bytes, 6, psot)  # a Psot of 0 becomes the real length
    return TilePart(tile=isot, part=tpsot, parts=tnsot, data=bytes(part_bytes))
