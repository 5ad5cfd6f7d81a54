"""Slices of a codestream: whole tile-parts cut out, any subset spliced back.

:func:`split_slices` cuts a codestream into its main header and one slice
per tile (the tile's whole tile-parts, the GOM slices of section 6 of the
paper) or, for ``layer_tile_parts`` encodes (one tile-part per quality
layer), one slice per (tile, quality layer); :func:`splice_slices` puts any
subset back into a decodable codestream and returns the mask of pixels whose
tile is missing and how many tile-parts every tile kept.

Measured with OpenJPEG 2.5 (and checked by the tests): a tile whose
tile-parts are all absent decodes as zeros and every other tile exactly as
before (tiles are coded independently); a tile cut after its k-th tile-part
decodes exactly as the first k quality layers whatever TNsot says; a gap in
a tile's TPsot sequence makes OpenJPEG fail, so the splice keeps each
tile's leading run of tile-parts.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from sgi.codec.jp2k.codestream import (
    EOC,
    SOT,
    TILE_INDEXING_MARKERS,
    Codestream,
    TilePart,
    marker_segment,
    parse_main_header,
    parse_tile_part,
)
from sgi.errors import CodecError


def strip_tile_indexing(main_header: bytes) -> bytes:
    """The main header without TLM/PLM, which index tile-parts that may be removed."""
    kept = [main_header[:2]]
    offset = 2
    while offset < len(main_header):
        marker, size = marker_segment(main_header, offset, len(main_header))
        if marker not in TILE_INDEXING_MARKERS:
            kept.append(main_header[offset : offset + size])
        offset += size
    return b"".join(kept)


def split_slices(codestream: bytes, per_tile_part: bool = False) -> tuple[bytes, list[bytes]]:
    """Cut a codestream into its main header and slices of whole tile-parts.

    Parameters
    ----------
    codestream : bytes
    per_tile_part : bool
        False: one slice per tile present (all its tile-parts, in order).
        True: one slice per tile-part, in codestream order; with
        ``layer_tile_parts`` encodes that is one slice per (tile, quality layer).

    Returns
    -------
    main_header : bytes
        SOC through the last main-header marker (TLM/PLM dropped).
    slices : list of bytes
        Each starts with an SOT, so it names its own tile and tile-part and
        can be spliced back without any other slice.
    """
    parsed = Codestream.parse(codestream)
    header = strip_tile_indexing(parsed.main_header)
    if per_tile_part:
        return header, [p.data for p in parsed.tile_parts]
    by_tile: dict[int, list[bytes]] = {}
    for part in parsed.tile_parts:
        by_tile.setdefault(part.tile, []).append(part.data)
    return header, [b"".join(by_tile[t]) for t in sorted(by_tile)]


@dataclass(frozen=True)
class Spliced:
    """Result of :func:`splice_slices`.

    ``codestream`` decodes with OpenJPEG; ``missing : (h, w) bool`` is True on
    the pixels of tiles with no usable tile-part (they decode as zeros);
    ``tile_parts : (tiles,) int64`` is how many leading tile-parts each tile
    kept (with ``layer_tile_parts`` encodes: its quality layers);
    ``discarded`` counts tile-parts dropped because an earlier one of their
    tile was missing (OpenJPEG refuses a gap: "Invalid tile part index").
    """

    codestream: bytes
    missing: np.ndarray
    tile_parts: np.ndarray
    discarded: int


def splice_slices(main_header: bytes, slices: Iterable[bytes]) -> Spliced:
    """Rebuild a decodable codestream from the main header and any subset of slices.

    Parameters
    ----------
    main_header : bytes
        As returned by :func:`split_slices`.
    slices : iterable of bytes
        Any subset of the slices, in any order; a slice received twice is
        used once.

    Returns
    -------
    Spliced
        Each tile keeps the longest run of its tile-parts from part 0 that is
        present (measured: OpenJPEG decodes a tile cut after part k exactly
        as the first k+1 quality layers, whatever TNsot says, and fails on a
        gap); tiles with no part 0 are missing.

    Raises
    ------
    CodecError
        For malformed slices, two different slices claiming the same
        tile-part, or no usable tile-part at all (OpenJPEG cannot decode a
        codestream without one).
    """
    main_header = bytes(main_header)
    _, grid, _ = parse_main_header(main_header, standalone=True)
    received: dict[tuple[int, int], TilePart] = {}
    for piece in slices:
        piece = bytes(piece)
        offset = 0
        if not piece:
            raise CodecError("empty slice")
        while offset < len(piece):
            (marker,) = (
                struct.unpack_from(">H", piece, offset) if offset + 2 <= len(piece) else (0,)
            )
            if marker != SOT:
                raise CodecError(f"a slice must be whole tile-parts: no SOT at byte {offset}")
            part = parse_tile_part(piece, offset, grid)
            key = (part.tile, part.part)
            if key in received and received[key].data != part.data:
                raise CodecError(
                    f"two different slices carry tile {part.tile} tile-part {part.part}"
                )
            received[key] = part
            offset += len(part.data)
    kept: list[TilePart] = []
    counts = np.zeros(grid.tile_count, dtype=np.int64)
    for tile in range(grid.tile_count):
        while (tile, counts[tile]) in received:
            kept.append(received[tile, int(counts[tile])])
            counts[tile] += 1
    if not kept:
        # OpenJPEG rejects a codestream without a tile-part ("Stream too short").
        raise CodecError("no usable slices: the whole image is missing")
    codestream = main_header + b"".join(p.data for p in kept) + struct.pack(">H", EOC)
    Codestream.parse(codestream)  # the assembled stream passes the same checks as any
    return Spliced(
        codestream=codestream,
        missing=grid.missing_mask(np.flatnonzero(counts)),
        tile_parts=counts,
        discarded=len(received) - len(kept),
    )
