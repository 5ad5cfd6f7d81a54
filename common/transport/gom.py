"""GOM packetization: layer codestreams -> slices -> one PET block of protected packets.

Section 6 of the paper.  Every layer codestream of an encoded model is cut
into its JPEG 2000 main header and slices of whole tile-parts
(:func:`common.jp2k.split_slices`: one slice per tile, the "group of
macroblocks"), and the slices are gathered into *units*, the things that are
protected unequally:

* ``by_quality_layer=False`` (the SGI): one unit per layer image, its main
  header first, then its tile slices;
* ``by_quality_layer=True`` (the GI, whose one image has JPEG 2000 quality
  layers coded one tile-part per quality layer): one unit per (image, quality
  layer); unit ``q`` holds tile-part ``q`` of every tile, the first also the
  main header.

The units are laid out in one transmission block of ``N`` packets of ``M``
bytes by :mod:`common.fec` with ``w_i`` source rows for unit ``i``, so any
``w_i`` received packets recover unit ``i`` exactly.  The code is systematic
and :func:`common.fec.pack_block` puts unit ``i``'s bytes row-major over the
first ``w_i`` rows of its ``c_i`` columns (packet ``j < w_i`` carries bytes
``[j c_i, (j + 1) c_i)`` of the unit), so with fewer than ``w_i`` packets the
received systematic rows still hold raw bytes of the unit: every *piece*
(main header or slice) whose bytes lie wholly in received rows is usable, and
a decoder gets the tiles it can and conceals the rest
(:mod:`common.conceal`).

The slice map is what a receiver needs besides the packets: for every unit its
size, ``w_i`` and pieces ``[image, tile, part, offset, length]`` (tile -1 is
the main header, ``part`` the piece's first tile-part); with ``N``, ``M`` and
the packets' CRC-32s it makes the *manifest*, a plain msgpack-friendly dict
(:meth:`Manifest.to_dict`, :meth:`Manifest.from_dict`, which validates
everything and raises :class:`~common.errors.GOMError`).  Together with the
container header and its side sections (connectivity, vertex coordinates,
cut-disk values: :func:`side_container`) it is all a client needs.

Decoding (:func:`decode_recovered`) splices each image's recovered pieces
(:func:`common.jp2k.splice_slices`), decodes it, conceals the pixels of
missing tiles and rebuilds every vertex as :func:`common.codec.decode_container`
does; with everything received it gives exactly the same vertices.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from sgi.codec import jp2k
from sgi.codec.container import Container, header_get, unpack_array
from sgi.codec.model import DecodedModel, read_layout, reconstruct_vertices
from sgi.codec.quantize import dequantize
from sgi.errors import CodecError, ContainerError, FECError, GOMError
from sgi.transport import fec

#: Version of the manifest dict; bump when an old reader could not read a new one.
MANIFEST_VERSION = 1
#: A packet payload is at most this many bytes (a UDP datagram's payload limit).
MAX_PACKET_SIZE = 65507
#: Pieces one manifest may describe (a 4096 x 4096 image in 32-pixel tiles, 8 quality layers).
MAX_PIECES = 1 << 17
#: Default packets per block chosen by :func:`choose_block` when no packet size is given.
DEFAULT_TARGET_PACKETS = 48
#: Piece ``tile`` value of a main header.
HEADER_TILE = -1
#: JPEG 2000 COM (comment) marker: OpenJPEG's "Created by OpenJPEG version 2.5.0",
#: 39 of the 141 bytes of a main header, which no decoder needs.
COM_MARKER = 0xFF64
#: Concealment methods :func:`decode_recovered` knows (see :mod:`common.conceal`).
CONCEAL_METHODS = ("harmonic", "zero", "none")


@dataclass(frozen=True)
class Piece:
    """A byte range of a unit: one image's main header or one slice of whole tile-parts.

    ``image`` is the 0-based layer index in the container, ``tile`` the tile
    (:data:`HEADER_TILE` for the main header), ``part`` the first tile-part
    the slice holds, ``offset``/``length`` its bytes within the unit.
    """

    image: int
    tile: int
    part: int
    offset: int
    length: int

    @property
    def is_header(self) -> bool:
        return self.tile == HEADER_TILE

    def as_list(self) -> list[int]:
        return [self.image, self.tile, self.part, self.offset, self.length]


@dataclass(frozen=True)
class SliceMap:
    """Which pieces every unit holds; ``units[i]`` is the pieces of unit ``i`` in order.

    ``images`` is the number of layer images of the model (the container's layers).
    """

    images: int
    units: tuple[tuple[Piece, ...], ...]

    @property
    def sizes(self) -> tuple[int, ...]:
        """Bytes per unit."""
        return tuple(sum(p.length for p in unit) for unit in self.units)

    @property
    def piece_count(self) -> int:
        return sum(len(u) for u in self.units)


@dataclass(frozen=True)
class GOMUnits:
    """A model cut into units, ready for :func:`packetize`.

    ``slice_map`` says what is where, ``payloads[i]`` is unit ``i``'s bytes.
    """

    slice_map: SliceMap
    payloads: tuple[bytes, ...]

    @property
    def sizes(self) -> tuple[int, ...]:
        return tuple(len(p) for p in self.payloads)

    def piece_bytes(self, unit: int, index: int) -> bytes:
        piece = self.slice_map.units[unit][index]
        return self.payloads[unit][piece.offset : piece.offset + piece.length]


def strip_comments(main_header: bytes) -> bytes:
    """A validated main header (from :func:`common.jp2k.split_slices`) without COM markers.

    At Table 1's budgets a layer is 0.5-2 kB, so the 39 bytes of OpenJPEG's
    comment are 2-8 % of it; the decode is the same without them.
    """
    kept, offset = [main_header[:2]], 2
    while offset + 4 <= len(main_header):
        marker, length = struct.unpack_from(">HH", main_header, offset)
        if marker != COM_MARKER:
            kept.append(main_header[offset : offset + 2 + length])
        offset += 2 + length
    return b"".join(kept)


def gom_units(container: Container, by_quality_layer: bool = False) -> GOMUnits:
    """Cut the container's layer codestreams into slices and gather them into units.

    Parameters
    ----------
    container : Container
        From :func:`common.codec.to_container` (or a read ``.sgi``).
    by_quality_layer : bool
        One unit per (image, JPEG 2000 quality layer) instead of one per image;
        needs codestreams coded with one tile-part per quality layer
        (``layer_tile_parts``).

    Returns
    -------
    GOMUnits
        Images with no codestream (a dropped layer) give no unit.  Unit order:
        image by image, quality layer by quality layer.  Main headers lose
        their COM markers (:func:`strip_comments`).

    Raises
    ------
    GOMError
        If a codestream cannot be split as asked.
    """
    entries = header_get(container.header, "layers", list)
    units: list[tuple[Piece, ...]] = []
    payloads: list[bytes] = []
    for k in range(len(entries)):
        codestream = container.section(f"layer{k + 1}")
        if not codestream:
            continue
        try:
            parsed = jp2k.Codestream.parse(codestream)
            header = strip_comments(jp2k.split_slices(codestream)[0])
        except CodecError as exc:
            raise GOMError(f"layer {k + 1}: {exc}") from None
        if by_quality_layer:
            layers = parsed.quality_layers
            by_part: dict[int, list[jp2k.TilePart]] = {}
            for part in parsed.tile_parts:
                by_part.setdefault(part.part, []).append(part)
            if layers > 1 and (
                sorted(by_part) != list(range(layers))
                or any(p.parts != layers for p in parsed.tile_parts)
            ):
                raise GOMError(
                    f"layer {k + 1} has {layers} quality layers but not one tile-part per "
                    "layer in every tile; encode it with layer_tile_parts"
                )
            groups = [
                [(p.tile, p.part, p.data) for p in sorted(by_part[q], key=lambda p: p.tile)]
                for q in sorted(by_part)
            ]
        else:
            by_tile: dict[int, list[jp2k.TilePart]] = {}
            for part in parsed.tile_parts:
                by_tile.setdefault(part.tile, []).append(part)
            groups = [[(t, 0, b"".join(p.data for p in by_tile[t])) for t in sorted(by_tile)]]
        for q, group in enumerate(groups):
            pieces, chunks, offset = [], [], 0
            if q == 0:
                pieces.append(Piece(k, HEADER_TILE, 0, 0, len(header)))
                chunks.append(header)
                offset = len(header)
            for tile, part, data in group:
                pieces.append(Piece(k, tile, part, offset, len(data)))
                chunks.append(data)
                offset += len(data)
            units.append(tuple(pieces))
            payloads.append(b"".join(chunks))
    if not units:
        raise GOMError("the model has no layer codestream to send")
    return GOMUnits(SliceMap(len(entries), tuple(units)), tuple(payloads))


# --------------------------------------------------------------------------- #
# Block shape and packetization


def choose_block(
    budget_bytes: int,
    packet_size: int | None = None,
    target_packets: int = DEFAULT_TARGET_PACKETS,
) -> tuple[int, int]:
    """``(N, M)``: packets per block and payload bytes per packet for a byte budget.

    With ``packet_size`` given, ``N = budget // M`` (the budget counts source
    and parity together, so ``N M <= budget``); otherwise ``N`` is
    ``target_packets`` (fewer if the budget is tiny) and ``M = budget // N``.

    Raises
    ------
    GOMError
        If that gives fewer than 2 or more than 255 packets, or an empty packet.
    """
    budget = int(budget_bytes)
    if packet_size is not None:
        m = int(packet_size)
        if not 1 <= m <= MAX_PACKET_SIZE:
            raise GOMError(f"packet size must be 1..{MAX_PACKET_SIZE} bytes, not {packet_size}")
        n = budget // m
    else:
        n = max(2, min(int(target_packets), fec.MAX_PACKETS, budget // 16))
        m = budget // n
    if not 2 <= n <= fec.MAX_PACKETS or m < 1:
        raise GOMError(
            f"a budget of {budget} bytes in packets of {m} bytes makes {n} packets; "
            f"a block needs 2..{fec.MAX_PACKETS}: choose another packet size"
        )
    return n, m


@dataclass(frozen=True)
class Manifest:
    """What a receiver needs to recover units from a block's packets.

    ``slice_map`` and ``plan`` (from :func:`common.fec.plan_block`) say where
    every piece is; ``checksums : (N,) uint32`` the packets' CRC-32s (None
    when the transport checks packets itself).
    """

    slice_map: SliceMap
    plan: fec.BlockPlan
    checksums: np.ndarray | None = None

    def to_dict(self) -> dict:
        """A plain dict of ints, lists and bytes (msgpack-friendly)."""
        out = {
            "version": MANIFEST_VERSION,
            "images": self.slice_map.images,
            "n_packets": self.plan.n_packets,
            "packet_size": self.plan.packet_size,
            "units": [
                {"source_rows": w, "pieces": [p.as_list() for p in unit]}
                for w, unit in zip(self.plan.source_rows, self.slice_map.units, strict=True)
            ],
        }
        if self.checksums is not None:
            out["checksums"] = np.asarray(self.checksums, dtype=">u4").tobytes()
        return out

    @classmethod
    def from_dict(cls, data: Mapping) -> Manifest:
        """Validate a dict from :meth:`to_dict` (possibly from a peer) and rebuild the manifest.

        Raises
        ------
        GOMError
            With what is wrong, for any dict that does not describe a consistent
            block: wrong version or types, counts out of range, pieces that do
            not tile their unit, units that do not fit the packets.
        """
        if not isinstance(data, Mapping):
            raise GOMError(f"manifest must be a map, not {type(data).__name__}")
        version = _get_int(data, "version", 0, 1 << 16)
        if version != MANIFEST_VERSION:
            raise GOMError(f"manifest version {version}, this reader knows {MANIFEST_VERSION}")
        images = _get_int(data, "images", 1, 16)
        n = _get_int(data, "n_packets", 1, fec.MAX_PACKETS)
        m = _get_int(data, "packet_size", 1, MAX_PACKET_SIZE)
        raw_units = data.get("units")
        if not isinstance(raw_units, list) or not 1 <= len(raw_units) <= m:
            raise GOMError(f"manifest units must be a list of 1..{m} units")
        units, rows, total = [], [], 0
        for i, raw in enumerate(raw_units):
            where = f"unit {i}"
            if not isinstance(raw, Mapping):
                raise GOMError(f"{where} must be a map")
            rows.append(_get_int(raw, "source_rows", 0, n, where))
            pieces_raw = raw.get("pieces")
            if not isinstance(pieces_raw, list) or not pieces_raw:
                raise GOMError(f"{where}: pieces must be a non-empty list")
            total += len(pieces_raw)
            if total > MAX_PIECES:
                raise GOMError(f"manifest describes more than {MAX_PIECES} pieces")
            pieces, offset = [], 0
            for j, p in enumerate(pieces_raw):
                if (
                    not isinstance(p, list | tuple)
                    or len(p) != 5
                    or not all(isinstance(x, int) and not isinstance(x, bool) for x in p)
                ):
                    raise GOMError(f"{where} piece {j} must be 5 ints")
                piece = Piece(*p)
                if not 0 <= piece.image < images:
                    raise GOMError(f"{where} piece {j}: image {piece.image} of {images}")
                if not (HEADER_TILE <= piece.tile <= 65534 and 0 <= piece.part <= 254):
                    raise GOMError(f"{where} piece {j}: tile {piece.tile} part {piece.part}")
                if piece.offset != offset or piece.length < 1:
                    raise GOMError(f"{where} piece {j}: pieces must tile the unit in order")
                offset += piece.length
                pieces.append(piece)
            if offset > n * m:
                raise GOMError(f"{where}: {offset} bytes cannot fit a block of {n} x {m}")
            units.append(tuple(pieces))
        slice_map = SliceMap(images, tuple(units))
        try:
            plan = fec.plan_block(slice_map.sizes, rows, n, m)
        except FECError as exc:
            raise GOMError(f"manifest block: {exc}") from None
        checksums = data.get("checksums")
        if checksums is not None:
            if not isinstance(checksums, bytes | bytearray) or len(checksums) != 4 * n:
                raise GOMError(f"manifest checksums must be {4 * n} bytes")
            checksums = np.frombuffer(bytes(checksums), dtype=">u4").astype(np.uint32)
        return cls(slice_map, plan, checksums)


def _get_int(data: Mapping, key: str, low: int, high: int, where: str = "manifest") -> int:
    value = data.get(key)
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise GOMError(f"{where}: {key!r} must be an int in {low}..{high}, got {value!r}")
    return value


@dataclass(frozen=True)
class Packetized:
    """One protected block: ``packets : (N, M) uint8``, their ``checksums : (N,) uint32``."""

    units: GOMUnits
    plan: fec.BlockPlan
    packets: np.ndarray
    checksums: np.ndarray

    @property
    def slice_map(self) -> SliceMap:
        return self.units.slice_map

    def manifest(self) -> dict:
        """The manifest dict (see :class:`Manifest`), checksums included."""
        return Manifest(self.slice_map, self.plan, self.checksums).to_dict()


def packetize(
    units: GOMUnits, source_rows: Sequence[int], n_packets: int, packet_size: int
) -> Packetized:
    """Protect the units in one block: any ``source_rows[i]`` packets recover unit ``i``.

    Parameters
    ----------
    units : GOMUnits
    source_rows : (U,) int
        ``w_i`` in 1..N per unit, or 0 for a unit left out (e.g. from
        :func:`common.uep.allocate_unequal_protection`).
    n_packets, packet_size : int
        ``N <= 255`` and ``M``.

    Raises
    ------
    GOMError
        If the units do not fit (``sum ceil(S_i / w_i) > M``) or ``w`` is out of range.
    """
    if len(source_rows) != len(units.payloads):
        raise GOMError(f"{len(units.payloads)} units but {len(source_rows)} source-row counts")
    try:
        plan = fec.plan_block(units.sizes, source_rows, n_packets, packet_size)
        packets = fec.pack_block(plan, units.payloads)
    except FECError as exc:
        raise GOMError(str(exc)) from None
    return Packetized(units, plan, packets, fec.packet_checksums(packets))


# --------------------------------------------------------------------------- #
# Recovery


def _as_manifest(manifest: Manifest | Mapping) -> Manifest:
    return manifest if isinstance(manifest, Manifest) else Manifest.from_dict(manifest)


def surviving_pieces(
    manifest: Manifest | Mapping, received: np.ndarray
) -> tuple[np.ndarray, frozenset]:
    """Which units decode whole and which pieces survive, from the received flags alone.

    Parameters
    ----------
    manifest : Manifest or its dict
    received : (N,) bool
        Packets that arrived intact.

    Returns
    -------
    complete : (U,) bool
        Unit ``i`` had at least ``w_i`` packets: it is recovered exactly.
    pieces : frozenset of (unit, piece index)
        Every usable piece: all of a complete unit's, and of an incomplete one
        those whose bytes lie wholly in received systematic rows.  The decode
        depends on nothing else, so this set is a key for memoizing decodes.
    """
    manifest = _as_manifest(manifest)
    plan = manifest.plan
    received = np.asarray(received, dtype=bool)
    if received.shape != (plan.n_packets,):
        raise GOMError(f"expected {plan.n_packets} received flags, got {received.shape}")
    count = int(received.sum())
    complete = np.zeros(len(plan.source_rows), dtype=bool)
    usable: list[tuple[int, int]] = []
    # Rows lost so far, cumulatively, so "rows a..b all received" is one subtraction.
    lost_before = np.concatenate([[0], np.cumsum(~received)])
    for i, (unit, w, cols) in enumerate(
        zip(manifest.slice_map.units, plan.source_rows, plan.columns, strict=True)
    ):
        if w == 0 or cols == 0:
            continue
        if count >= w:
            complete[i] = True
            usable += [(i, j) for j in range(len(unit))]
            continue
        for j, piece in enumerate(unit):
            first = piece.offset // cols
            last = (piece.offset + piece.length - 1) // cols
            if lost_before[last + 1] == lost_before[first]:
                usable.append((i, j))
    return complete, frozenset(usable)


@dataclass(frozen=True)
class RecoveredImage:
    """One layer image's recovered pieces.

    ``header`` is its main header (None if lost), ``slices`` the recovered
    slices, ``complete`` True when every piece of the image arrived,
    ``decodable`` True when the header and at least one tile's first
    tile-part arrived (otherwise OpenJPEG has nothing to decode).
    """

    header: bytes | None
    slices: tuple[bytes, ...]
    complete: bool
    decodable: bool


@dataclass(frozen=True)
class RecoveredLayers:
    """What a block's packets gave back.

    ``images`` one :class:`RecoveredImage` per container layer (images that
    were not sent: no header, no slices, not complete); ``units_complete :
    (U,) bool`` units decoded exactly by the FEC; ``key`` the surviving
    pieces (see :func:`surviving_pieces`), equal keys decode equally.
    """

    images: tuple[RecoveredImage, ...]
    units_complete: np.ndarray
    key: frozenset

    @property
    def first_layer_lost(self) -> bool:
        """The base layer is not usable at all (no header or no first tile-part of image 0)."""
        return not self.images[0].decodable


def _assemble(slice_map: SliceMap, key: frozenset, piece_bytes) -> RecoveredLayers:
    headers: list[bytes | None] = [None] * slice_map.images
    slices: list[list[bytes]] = [[] for _ in range(slice_map.images)]
    totals = np.zeros(slice_map.images, dtype=np.int64)
    got = np.zeros(slice_map.images, dtype=np.int64)
    first_parts = np.zeros(slice_map.images, dtype=bool)
    for i, unit in enumerate(slice_map.units):
        for j, piece in enumerate(unit):
            totals[piece.image] += 1
            if (i, j) not in key:
                continue
            got[piece.image] += 1
            data = piece_bytes(i, j)
            if piece.is_header:
                headers[piece.image] = data
            else:
                slices[piece.image].append(data)
                first_parts[piece.image] |= piece.part == 0
    images = tuple(
        RecoveredImage(
            headers[k],
            tuple(slices[k]),
            bool(totals[k] and got[k] == totals[k]),
            bool(headers[k] is not None and first_parts[k]),
        )
        for k in range(slice_map.images)
    )
    complete = np.array(
        [all((i, j) in key for j in range(len(u))) for i, u in enumerate(slice_map.units)]
    )
    return RecoveredLayers(images, complete, key)


def recover_layers(
    manifest: Manifest | Mapping, packets: np.ndarray, received: np.ndarray
) -> RecoveredLayers:
    """Recover every unit the packets allow, and the usable pieces of the others.

    Parameters
    ----------
    manifest : Manifest or its dict (validated)
    packets : (N, M) uint8
        Rows of lost packets are ignored.
    received : (N,) bool
        Packets that arrived; those whose CRC-32 does not match the manifest's
        checksums (when it has them) count as lost.

    Returns
    -------
    RecoveredLayers
    """
    manifest = _as_manifest(manifest)
    plan = manifest.plan
    packets = np.asarray(packets, dtype=np.uint8)
    received = np.asarray(received, dtype=bool)
    if packets.shape != (plan.n_packets, plan.packet_size):
        raise GOMError(
            f"expected ({plan.n_packets}, {plan.packet_size}) packets, got {packets.shape}"
        )
    if received.shape != (plan.n_packets,):
        raise GOMError(f"expected {plan.n_packets} received flags, got {received.shape}")
    if manifest.checksums is not None:
        received = fec.mark_corrupt_as_lost(packets, received, manifest.checksums)
    _, key = surviving_pieces(manifest, received)
    whole, _ = fec.unpack_block(plan, packets, received)
    offsets = plan.column_offsets

    def piece_bytes(i: int, j: int) -> bytes:
        piece = manifest.slice_map.units[i][j]
        if whole[i] is not None:
            return whole[i][piece.offset : piece.offset + piece.length]
        cols = plan.columns[i]
        # Systematic rows hold the unit's bytes row-major: row r is [r cols, (r + 1) cols).
        rows = packets[: plan.source_rows[i], offsets[i] : offsets[i] + cols].reshape(-1)
        return rows[piece.offset : piece.offset + piece.length].tobytes()

    return _assemble(manifest.slice_map, key, piece_bytes)


def recovered_from_units(units: GOMUnits, key: frozenset) -> RecoveredLayers:
    """The :class:`RecoveredLayers` a receiver gets when exactly the pieces in ``key`` survive.

    The sender-side shortcut for simulations: the same result as
    :func:`recover_layers` on packets whose :func:`surviving_pieces` is ``key``,
    without decoding any Reed-Solomon code.
    """
    return _assemble(units.slice_map, key, units.piece_bytes)


# --------------------------------------------------------------------------- #
# Decoding


def side_container(container: Container) -> Container:
    """The container without its layer codestreams: what a client gets besides the block."""
    sections = {k: v for k, v in container.sections.items() if not k.startswith("layer")}
    return Container(container.header, sections, container.version)


@dataclass(frozen=True)
class RecoveredModel:
    """A model decoded from recovered pieces.

    ``decoded`` the vertices (as :func:`common.codec.decode_container` gives
    them); per layer image, ``present`` (it contributed), ``missing_pixels``
    (pixels of missing tiles, concealed by ``conceal[k]``).
    """

    decoded: DecodedModel
    present: tuple[bool, ...]
    missing_pixels: tuple[int, ...]
    conceal: tuple[str, ...]


def default_conceal(n_layers: int) -> tuple[str, ...]:
    """Harmonic inpainting on every layer (the better method measured by ``bench.conceal``)."""
    from sgi.codec.conceal import DEFAULT_METHODS

    return tuple(DEFAULT_METHODS[min(k, len(DEFAULT_METHODS) - 1)] for k in range(n_layers))


def decode_recovered(
    container: Container,
    recovered: RecoveredLayers,
    conceal: str | Sequence[str] | None = None,
) -> RecoveredModel:
    """Decode what was recovered into every vertex, concealing missing tiles.

    Parameters
    ----------
    container : Container
        The model's header and side sections (:func:`side_container`; layer
        sections, if present, are not read).
    recovered : RecoveredLayers
    conceal : str or one per layer, optional
        :data:`CONCEAL_METHODS`: ``"harmonic"`` (Laplace inpainting from the
        decoded pixels around, periodic in u), ``"zero"`` (drop the missing
        part of the layer: zero displacement; never sensible for layer 1)
        or ``"none"`` (leave the decoder's zeros, i.e. each channel's
        minimum).  Default :func:`default_conceal`.

    Raises
    ------
    GOMError
        If the base layer was lost (nothing to show), or the pieces do not fit
        the header; :class:`~common.errors.ContainerError` for a bad header.
    """
    h = container.header
    kind = header_get(h, "kind", str)
    layout, norm = read_layout(container)
    entries = header_get(h, "layers", list)
    n_layers = len(entries)
    if not 1 <= n_layers <= 16 or n_layers != len(recovered.images):
        raise GOMError(f"{len(recovered.images)} recovered images for {n_layers} layers")
    methods = (
        default_conceal(n_layers)
        if conceal is None
        else (conceal,) * n_layers
        if isinstance(conceal, str)
        else tuple(conceal)
    )
    if len(methods) != n_layers or any(m not in CONCEAL_METHODS for m in methods):
        raise GOMError(f"conceal must be one of {CONCEAL_METHODS} per layer, got {methods}")
    if recovered.first_layer_lost:
        raise GOMError("the first layer was lost: nothing to decode")
    from sgi.codec.conceal import conceal_layer

    r = len(layout.removed)
    removed_q = unpack_array(
        container.section("removed_values"), "<u2", (n_layers, r, 3), "removed_values"
    )
    images: list[np.ndarray | None] = []
    removed_values, present, missing_counts = [], [], []
    for k, (entry, image) in enumerate(zip(entries, recovered.images, strict=True)):
        where = f"layers[{k}]"
        if not isinstance(entry, dict):
            raise ContainerError(f"{where} must be a map")
        w = header_get(entry, "width", int, where)
        hh = header_get(entry, "height", int, where)
        ranges = {"min": header_get(entry, "min", list, where),
                  "max": header_get(entry, "max", list, where)}  # fmt: skip
        removed_values.append(dequantize(removed_q[k][None], ranges)[0])
        if not image.decodable:
            images.append(None)
            present.append(False)
            missing_counts.append(0)
            continue
        try:
            spliced = jp2k.splice_slices(image.header, image.slices)
            pixels = jp2k.decode(spliced.codestream)
        except CodecError as exc:
            raise GOMError(f"layer {k + 1}: {exc}") from None
        if pixels.shape != (hh, w, 3):
            raise GOMError(f"{where}: codestream is {pixels.shape}, header {hh} x {w}")
        values = dequantize(pixels, ranges)
        missing = spliced.missing
        if missing.any():
            values = conceal_layer(values, missing, methods[k])
        images.append(values)
        present.append(True)
        missing_counts.append(int(missing.sum()))
    vertices, composed = reconstruct_vertices(layout, images, removed_values)
    decoded = DecodedModel(kind, vertices, layout.faces, composed, norm, sum(present), h)
    return RecoveredModel(decoded, tuple(present), tuple(missing_counts), methods)
