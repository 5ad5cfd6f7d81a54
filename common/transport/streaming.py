"""The packetizer: a coded model cut into units, protected in PET blocks, and put back together.

The one packetization of this project.  The live stream (:mod:`sgi.transport.session`)
moves it over the wire and the Table 1 study (:mod:`sgi.tools.studies.table1`)
simulates it, so both measure the same thing:

* **Units.**  Every sent layer's JPEG 2000 codestream is cut at its tile-parts
  (:mod:`sgi.codec.jp2k`): one unit for its main header, one for each tile-part,
  in codestream order, layers base first.  A unit is the smallest thing that is
  either there or concealed.  The main header loses what no decoder needs:
  OpenJPEG's COM marker ("Created by OpenJPEG version 2.5.0", 39 bytes, 2-8 % of
  a layer at Table 1's budgets) and the TLM/PLM indexes of tile-parts that may go
  missing.  A layer's units and an EOC marker make a codestream that decodes to
  exactly the pixels of the original.
* **Manifest.**  What a client needs besides the units: the container header,
  the side sections (connectivity, image coordinates, cut-disk values), the unit
  table (layer, tile, bytes).  A msgpack map with one-letter keys
  (:data:`MANIFEST_VERSION`, :func:`pack_manifest`), sent reliably in chunks
  before the data.
* **Blocks.**  A block protects a sequence of units in ``N`` packets of ``M``
  bytes (:mod:`sgi.transport.fec`), with ``w`` source rows per unit.  Consecutive
  units with equal ``w`` form a *run*; a run's units, concatenated, are laid out
  together in the block's columns ``ceil(bytes / w)``: row-major over the first
  ``w`` rows, Reed-Solomon parity below.  Any ``w`` packets recover the whole run;
  with fewer, a unit whose bytes lie wholly in received (systematic) rows is
  still there, raw: the partial recovery of the paper's section 6.  A block's
  runs ride in every data packet (at most :data:`MAX_RUNS`), so the receiver
  rebuilds the layout (:func:`block_plan`) from any one of them.  The stream
  chooses ``w`` per unit from the exact UEP optimum (:mod:`sgi.transport.uep`)
  for the channel it believes in (:func:`build_block`), the study per SGI layer
  or JPEG 2000 quality layer.
* **Decoding.**  :func:`decode_units` is the one concealing decoder.  With whole
  layers from the base up it is :func:`sgi.codec.model.decode_container` on the
  rebuilt container, so it equals the offline decode exactly.  Otherwise each
  layer is spliced from the tile-parts that arrived (:func:`sgi.codec.jp2k.splice_slices`)
  and the pixels of missing tiles are concealed (:func:`sgi.codec.conceal.conceal_layer`,
  harmonic inpainting by default).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import re
import struct
import zlib
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from sgi.codec import jp2k
from sgi.codec import model as codec
from sgi.codec.conceal import DEFAULT_METHODS, METHODS, conceal_layer
from sgi.codec.container import Container, header_get, unpack_array
from sgi.codec.geometry_image import grid_mesh
from sgi.codec.layers import compose
from sgi.codec.quantize import dequantize
from sgi.errors import (
    AllocationError,
    CodecError,
    ConfigError,
    ContainerError,
    FECError,
    ProtocolError,
    SGIError,
)
from sgi.files import write_atomic
from sgi.records import field, pack_map_compact, unpack_map
from sgi.transport import fec, wire
from sgi.transport.channel import GilbertElliott
from sgi.transport.uep import (
    DEFERRED_TIE,
    allocate_equal_protection,
    allocate_unequal_protection,
)

#: Manifest format, bumped when a client of the previous one could not read it.
#: 4: one-letter keys (:data:`MANIFEST_KEYS`) and float32 values written as such
#: (spot's grid-only manifest 300 -> 170 bytes); 3: side information as units
#: inside the blocks; the header without what the decoder does not read; the unit
#: table per layer (2: the units of a run laid out together, partial recovery).
MANIFEST_VERSION = 4
#: The manifest's keys as the wire writes them, by level: the document's, its
#: header's and the header's mesh's (keys not listed travel as they are; none
#: may be one of these letters).  The keys cost a third of a grid-only manifest.
MANIFEST_KEYS = {
    "version": "v",
    "name": "n",
    "format": "f",
    "header": "h",
    "units": "u",
    "side": "s",
    "inline": "i",
}
MANIFEST_HEADER_KEYS = {
    "kind": "k",
    "layers": "l",
    "mesh": "m",
    "grid_only": "g",
    "compact": "c",
    "param": "p",
    "side": "s",
}
MANIFEST_MESH_KEYS = {"center": "c", "scale": "s", "vertices": "v", "faces": "f"}
#: A side section is cut into units of at most this many bytes (equal pieces): a
#: unit must fit a block, and the small blocks of the session tests hold 2.9 kB.
SIDE_UNIT_BYTES = 1024
#: Share of the base layer's gain all side units get together (shared by bytes):
#: positive, so the allocation never drops them for free, and small, so that,
#: coming first and needing at least the protection of what follows (UEP's
#: constraint 1), they get exactly the base layer's main header's.
SIDE_GAIN_SHARE = 0.01
#: Header entries no decoder reads (the encode's budget, split, spectrum and tile
#: size; the mesh's content hash; per layer its rate-control record): the manifest
#: leaves them out.  A layer's ``bytes`` is rebuilt from its units.
DESCRIPTIVE_KEYS = ("budget", "split", "spectrum", "tile_size")
DESCRIPTIVE_MESH_KEYS = ("hash",)
DESCRIPTIVE_LAYER_KEYS = ("bytes", "target_bytes", "psnr_db")
#: A grid-only decode reads no face count (the grid mesh has its own faces).
GRID_ONLY_MESH_KEYS = ("faces",)
#: A compact file's layer entries say their main header's bytes: the unit table
#: does too (each layer's first unit), and the client rebuilds it from that.
COMPACT_LAYER_KEYS = ("main_header_bytes",)
#: The sections of the layer codestreams (a compact file's shared main headers too);
#: every other section is side information.
_LAYER_SECTION = re.compile(r"(layer[1-9][0-9]*|main_headers)\Z")
#: Most units a model may have (unit ids are u16 on the wire).
MAX_UNITS = 0xFFFF
#: Most units one block carries (bounds the UEP search and the plan in every packet).
MAX_UNITS_PER_BLOCK = 96
#: Runs of equal source rows a block may have (its plan rides in every packet).
MAX_RUNS = 8
#: Relative weight of each layer's distortion reduction against the one below
#: when no measured gains are given (layers halve the error, roughly).
DEFAULT_GAIN_RATIO = 0.5
#: A packet payload is at most this many bytes (a UDP datagram's payload limit).
MAX_PACKET_SIZE = 65507
#: Packets per block :func:`choose_block` aims at when no packet size is given.
DEFAULT_TARGET_PACKETS = 48
#: Format of the files :meth:`BlockCache.save` writes; bumped when the packet
#: layout changes (2: units of a run laid out together; 3: packets no longer than
#: their columns, the units of a block consecutive; 4: build_block defers the units a
#: block cannot keep at the loss target, so cached blocks of 3 are another stream).
BLOCK_FILE_VERSION = 4
#: Unit ``tile`` of a main header, and of a piece of side information.
HEADER_TILE = -1
SIDE_TILE = -2
#: JPEG 2000 COM (comment) marker.
COM_MARKER = 0xFF64
_EOC = b"\xff\xd9"


# --------------------------------------------------------------------------- units


@dataclass(frozen=True)
class Unit:
    """One unit: ``layer`` (0-based SGI layer), ``tile`` (-1 for the main header),
    ``part`` (the tile-part's index within its tile, 0 for a main header), its bytes."""

    layer: int
    tile: int
    data: bytes
    part: int = 0


def strip_comments(main_header: bytes) -> bytes:
    """A validated main header (from :func:`sgi.codec.jp2k.split_slices`) without COM markers."""
    kept, offset = [main_header[:2]], 2
    while offset + 4 <= len(main_header):
        marker, length = struct.unpack_from(">HH", main_header, offset)
        if marker != COM_MARKER:
            kept.append(main_header[offset : offset + 2 + length])
        offset += 2 + length
    return b"".join(kept)


def cut_units(layer: int, codestream: bytes) -> list[Unit]:
    """Cut one layer's codestream into units: its main header, then its tile-parts.

    The header is :func:`strip_comments` of :func:`sgi.codec.jp2k.split_slices`'s
    (no COM, TLM or PLM marker); the tile-parts are byte for byte the
    codestream's.  Raises :class:`CodecError` for a codestream that does not parse.
    """
    try:
        parsed = jp2k.Codestream.parse(codestream)
        header = strip_comments(jp2k.split_slices(codestream)[0])
    except CodecError as exc:
        raise CodecError(f"layer {layer + 1}: {exc}") from None
    if bytes(parsed) != codestream:
        raise CodecError(f"layer {layer + 1}: codestream does not split into its tile-parts")
    units = [Unit(layer, HEADER_TILE, header)]
    units += [Unit(layer, p.tile, p.data, p.part) for p in parsed.tile_parts]
    return units


@dataclass(frozen=True)
class StreamableModel:
    """A model ready to stream: its units, their gains and its manifest bytes.

    ``gains : (units,) float64`` are the UEP's ``R_i``: each layer's gain
    shared among its tile-parts by bytes, the main header a small share (it
    is needed for all of them, and comes first, so it is protected at least
    as much as any of them), the side units (first of all) a smaller one
    (:data:`SIDE_GAIN_SHARE`).
    """

    name: str
    units: tuple[Unit, ...]
    gains: np.ndarray
    manifest: bytes
    n_layers: int

    @property
    def sizes(self) -> np.ndarray:
        """``(units,) int64``: bytes per unit."""
        return np.array([len(u.data) for u in self.units], dtype=np.int64)

    @property
    def layer_bytes(self) -> int:
        """Bytes of the layers' units (main headers and tile-parts, no side information)."""
        return sum(len(u.data) for u in self.units if u.tile != SIDE_TILE)

    @property
    def side_bytes(self) -> int:
        """Bytes of the side units (0 for a grid-only model)."""
        return sum(len(u.data) for u in self.units if u.tile == SIDE_TILE)

    @property
    def input_vertices(self) -> int | None:
        """Vertices of the mesh it was coded from (the header's), None if it does not say."""
        mesh = manifest_document(self.manifest)["header"].get("mesh")
        count = mesh.get("vertices") if isinstance(mesh, dict) else None
        return count if isinstance(count, int) and count > 0 else None

    @classmethod
    def from_container(
        cls,
        name: str,
        container: Container,
        layer_gains: Sequence[float] | None = None,
        side_units: bool = True,
    ) -> StreamableModel:
        """Cut a decodable container into units.

        Parameters
        ----------
        name : the model's name on the wire.
        container : an SGI or GI container (:func:`sgi.codec.model.to_container`),
            grid-only or not.
        layer_gains : (l,) float, optional
            Distortion reduction each layer brings; default ``0.5 ** k``.
        side_units : bool
            True (the stream): every section that is not a layer codestream
            (connectivity, image coordinates, cut-disk values: whatever the
            container holds besides its layers) is cut into units of at most
            :data:`SIDE_UNIT_BYTES`, sent first, in the base layer, protected
            like it.  False (the Table 1 study, as the paper): they ride in
            the manifest and are not counted.
        """
        header = container.header
        entries = header.get("layers")
        if not isinstance(entries, list) or not entries:
            raise ContainerError("container has no layer table")
        n_layers = len(entries)
        if layer_gains is None:
            layer_gains = [DEFAULT_GAIN_RATIO**k for k in range(n_layers)]
        layer_gains = np.asarray(layer_gains, dtype=np.float64)
        if layer_gains.shape != (n_layers,) or np.any(layer_gains < 0):
            raise SGIError(f"need {n_layers} non-negative layer gains, got {layer_gains}")
        side_names = side_section_names(container)
        units: list[Unit] = []
        gains: list[float] = []
        inline: dict[str, bytes] = {}
        if side_units:
            total_side = max(sum(len(container.sections[s]) for s in side_names), 1)
            for s in side_names:
                data, offset = container.sections[s], 0
                for size in side_pieces(len(data)):
                    units.append(Unit(0, SIDE_TILE, data[offset : offset + size]))
                    gains.append(layer_gains[0] * SIDE_GAIN_SHARE * size / total_side)
                    offset += size
        else:
            inline = {s: container.sections[s] for s in side_names}
        table: list[list | None] = []
        # Whole codestreams (a compact file's rebuilt from its shared main headers).
        codestreams = codec.layer_codestreams(container)
        for k in range(n_layers):
            codestream = codestreams[k]
            if not codestream:
                if k == 0:
                    raise ContainerError("the first layer is empty")
                table.append(None)
                continue
            layer = cut_units(k, codestream)
            total = sum(len(u.data) for u in layer)
            for u in layer:
                # The header's share is its bytes' share, at least 1 %: positive, so
                # the allocation never drops it for free.
                gains.append(layer_gains[k] * max(len(u.data) / total, 0.01))
            units += layer
            tiles = [u.tile for u in layer[1:]]
            # Tiles in order, one tile-part each (the usual case) go without a list.
            in_order = tiles == list(range(len(tiles)))
            table.append([None if in_order else tiles, [len(u.data) for u in layer]])
        if len(units) > MAX_UNITS:
            raise SGIError(f"{len(units)} units, more than the wire's {MAX_UNITS}")
        manifest = {
            "version": MANIFEST_VERSION,
            "name": name,
            "format": container.version,
            "header": _wire_header(decoding_header(header), [t is not None for t in table]),
            "units": table,
        }
        # Both optional (a grid-only model has neither).
        if side_units and side_names:
            manifest["side"] = [[s, len(container.sections[s])] for s in side_names]
        if inline:
            manifest["inline"] = inline
        return cls(name, tuple(units), np.asarray(gains), pack_manifest(manifest), n_layers)


def side_section_names(container: Container) -> list[str]:
    """The container's side sections, in file order: every section but the layer codestreams."""
    return [s for s in container.sections if not _LAYER_SECTION.match(s)]


def side_pieces(length: int) -> list[int]:
    """Bytes of the units a side section of ``length`` bytes is cut into.

    As few as :data:`SIDE_UNIT_BYTES` allows, of equal size (the first ones a
    byte longer when it does not divide); none for an empty section.
    """
    if length <= 0:
        return []
    count = -(-length // SIDE_UNIT_BYTES)
    size, longer = divmod(length, count)
    return [size + 1] * longer + [size] * (count - longer)


def decoding_header(header: Mapping) -> dict:
    """The container header less what no decoder reads (:data:`DESCRIPTIVE_KEYS` and the like).

    A grid-only model's ``param`` goes too (the grid mesh needs no vertex
    counts of the cut); the layer table keeps every layer's size and range.
    """
    out = {k: v for k, v in header.items() if k not in DESCRIPTIVE_KEYS and k != "sections"}
    grid_only = out.get("grid_only") is True
    mesh_keys, layer_keys = DESCRIPTIVE_MESH_KEYS, DESCRIPTIVE_LAYER_KEYS
    if grid_only:
        out.pop("param", None)
        mesh_keys += GRID_ONLY_MESH_KEYS
    if out.get("compact") is True:
        layer_keys += COMPACT_LAYER_KEYS
    if isinstance(out.get("mesh"), dict):
        out["mesh"] = {k: v for k, v in out["mesh"].items() if k not in mesh_keys}
    if isinstance(out.get("layers"), list):
        out["layers"] = [
            {k: v for k, v in e.items() if k not in layer_keys} if isinstance(e, dict) else e
            for e in out["layers"]
        ]
    return out


#: A grid-only model's layer that is not sent: its size and range are never read
#: (:func:`sgi.codec.layers.compose` skips it), so the manifest leaves it out and
#: the client writes this in its place.
UNSENT_LAYER = {"width": 2, "height": 2, "min": [0.0, 0.0, 0.0], "max": [0.0, 0.0, 0.0]}
_LAYER_FIELDS = ("width", "height", "min", "max")


def _wire_header(header: dict, sent: Sequence[bool]) -> dict:
    """The header as the manifest carries it: layer entries as ``[w, h, min, max(, rest)]``
    lists (the keys cost a fifth of a small manifest), a grid-only model's unsent
    layers as nil."""
    grid_only = header.get("grid_only") is True
    layers = []
    for entry, is_sent in zip(header["layers"], sent, strict=True):
        if grid_only and not is_sent:
            layers.append(None)
        elif isinstance(entry, dict) and all(k in entry for k in _LAYER_FIELDS):
            rest = {k: v for k, v in entry.items() if k not in _LAYER_FIELDS}
            layers.append([entry[k] for k in _LAYER_FIELDS] + ([rest] if rest else []))
        else:
            layers.append(entry)
    return {**header, "layers": layers}


def _read_header(header: dict, sent: Sequence[bool]) -> dict:
    """Inverse of :func:`_wire_header`; :class:`ProtocolError` for an entry of neither form."""
    grid_only = header.get("grid_only") is True
    layers = []
    for k, (entry, is_sent) in enumerate(zip(header["layers"], sent, strict=True)):
        if entry is None and grid_only and not is_sent:
            entry = dict(UNSENT_LAYER)
        elif isinstance(entry, list):
            if len(entry) not in (4, 5) or (len(entry) == 5 and not isinstance(entry[4], dict)):
                raise ProtocolError(f"manifest: layer {k + 1}'s entry must be [w, h, min, max]")
            rest = entry[4] if len(entry) == 5 else {}
            if set(rest) & set(_LAYER_FIELDS):
                raise ProtocolError(f"manifest: layer {k + 1}'s entry repeats its fields")
            entry = {**dict(zip(_LAYER_FIELDS, entry[:4], strict=True)), **rest}
        elif not isinstance(entry, dict):
            raise ProtocolError(f"manifest: layer {k + 1}'s entry must be a list or a map")
        layers.append(entry)
    return {**header, "layers": layers}


# --------------------------------------------------------------------------- manifest


def _renamed(record: dict, keys: Mapping[str, str], where: str) -> dict:
    taken = set(keys.values())
    for k in record:
        if k in taken:
            raise SGIError(f"manifest: {where} key {k!r} is one of the wire's short keys")
    return {keys.get(k, k): v for k, v in record.items()}


def _restored(record: dict, keys: Mapping[str, str], where: str) -> dict:
    long_of = {short: k for k, short in keys.items()}
    out = {}
    for k, v in record.items():
        if k in keys:  # one encoding of each manifest: a long key is not read
            raise ProtocolError(f"manifest: {where} key {k!r} must be written {keys[k]!r}")
        out[long_of.get(k, k)] = v
    return out


def pack_manifest(document: Mapping) -> bytes:
    """A manifest document (long keys, as :meth:`StreamableModel.from_container` builds
    it) as the wire's bytes: the keys of :data:`MANIFEST_KEYS` and its header's and
    mesh's shortened, float32-exact floats in 4 bytes (:func:`sgi.records.pack_map_compact`)."""
    out = _renamed(dict(document), MANIFEST_KEYS, "document")
    header = out.get("h")
    if isinstance(header, dict):
        header = _renamed(header, MANIFEST_HEADER_KEYS, "header")
        if isinstance(header.get("m"), dict):
            header["m"] = _renamed(header["m"], MANIFEST_MESH_KEYS, "mesh")
        out["h"] = header
    return pack_map_compact(out)


def manifest_document(data: bytes) -> dict:
    """Inverse of :func:`pack_manifest`: the document with its long keys, unchecked
    beyond that (:meth:`Manifest.parse` checks it); :class:`ProtocolError` for bytes
    that are not a manifest map, or a key written long."""
    raw = unpack_map(data, ProtocolError, "manifest")
    if "version" in raw:  # a version-3 manifest, or older
        version = f"{raw['version']!r:.20}"
        raise ProtocolError(f"manifest version {version}, this reader knows {MANIFEST_VERSION}")
    out = _restored(raw, MANIFEST_KEYS, "document")
    header = out.get("header")
    if isinstance(header, dict):
        header = _restored(header, MANIFEST_HEADER_KEYS, "header")
        if isinstance(header.get("mesh"), dict):
            header["mesh"] = _restored(header["mesh"], MANIFEST_MESH_KEYS, "mesh")
        out["header"] = header
    return out


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


@dataclass(frozen=True)
class Manifest:
    """The client's view of a model: header, side information and the unit table.

    ``unit_layers``, ``unit_tiles``, ``unit_sizes``, ``unit_parts`` are
    ``(u,) int64``: 0-based layer, tile (-1 for a main header, -2 for a side
    unit), bytes, and the tile-part's index within its tile (units of a tile
    come in codestream order).  ``side_sections`` names the side sections
    carried as units, ``(name, bytes)`` in unit order (they are the first
    units, of layer 0); ``side`` holds those carried in the manifest itself
    (none in a stream).  ``container_version`` is the ``.sgi`` format version
    the header belongs to.
    """

    name: str
    header: dict
    side: dict[str, bytes]
    unit_layers: np.ndarray
    unit_tiles: np.ndarray
    unit_sizes: np.ndarray
    n_layers: int
    side_sections: tuple[tuple[str, int], ...] = ()
    container_version: int = 1

    @property
    def n_units(self) -> int:
        return int(self.unit_sizes.size)

    @property
    def sent_layers(self) -> list[int]:
        """0-based layers with units (an encode may leave upper layers empty)."""
        return sorted(set(self.unit_layers[self.unit_tiles != SIDE_TILE].tolist()))

    @property
    def side_units(self) -> np.ndarray:
        """Unit ids of the side information, in order (empty for a grid-only model)."""
        return np.flatnonzero(self.unit_tiles == SIDE_TILE)

    @property
    def unit_parts(self) -> np.ndarray:
        parts = self.__dict__.get("_parts")
        if parts is None:
            seen: dict[tuple[int, int], int] = {}
            parts = np.zeros(self.n_units, dtype=np.int64)
            pairs = zip(self.unit_layers.tolist(), self.unit_tiles.tolist(), strict=True)
            for i, key in enumerate(pairs):
                if key[1] >= 0:
                    parts[i] = seen.get(key, 0)
                    seen[key] = parts[i] + 1
            self.__dict__["_parts"] = parts  # frozen: cache without an attribute write
        return parts

    def layer_units(self, layer: int) -> np.ndarray:
        """Unit ids of a 0-based layer's codestream, its main header first (no side units)."""
        return np.flatnonzero((self.unit_layers == layer) & (self.unit_tiles != SIDE_TILE))

    def side_data(self, units: Mapping[int, bytes]) -> dict[str, bytes] | None:
        """Every side section, the manifest's and the units'; None while a side unit is missing."""
        out = dict(self.side)
        ids = self.side_units.tolist()
        if not all(u in units for u in ids):
            return None
        at = 0
        for name, length in self.side_sections:
            count = len(side_pieces(length))
            out[name] = b"".join(units[u] for u in ids[at : at + count])
            at += count
        return out

    @classmethod
    def parse(cls, data: bytes, max_unit_bytes: int = 1 << 28) -> Manifest:
        """Check a manifest from the wire; :class:`ProtocolError` on anything off."""
        raw = manifest_document(data)
        version = field(raw, "version", int, "manifest", ProtocolError)
        if version != MANIFEST_VERSION:
            raise ProtocolError(f"manifest version {version}, this reader knows {MANIFEST_VERSION}")
        name = field(raw, "name", str, "manifest", ProtocolError)
        container_version = field(raw, "format", int, "manifest", ProtocolError)
        header = field(raw, "header", dict, "manifest", ProtocolError)
        side = field(raw, "side", list, "manifest", ProtocolError) if "side" in raw else []
        inline = field(raw, "inline", dict, "manifest", ProtocolError) if "inline" in raw else {}
        table = field(raw, "units", list, "manifest", ProtocolError)
        if not 1 <= container_version <= 255:
            raise ProtocolError(f"manifest: container format {container_version} out of range")
        layers = field(header, "layers", list, "manifest header", ProtocolError)
        if not 1 <= len(layers) <= 16:
            raise ProtocolError("manifest: the header needs 1..16 layers")
        if len(table) != len(layers):
            raise ProtocolError(f"manifest: {len(table)} unit lists for {len(layers)} layers")
        names: set[str] = set()
        sections: list[tuple[str, int]] = []
        for entry in side:
            if not (
                isinstance(entry, list)
                and len(entry) == 2
                and isinstance(entry[0], str)
                and _is_int(entry[1])
                and 0 <= entry[1] <= max_unit_bytes
            ):
                raise ProtocolError("manifest: side entries must be [name, bytes]")
            sections.append((entry[0], entry[1]))
        for s, body in inline.items():
            if not isinstance(body, bytes):
                raise ProtocolError(f"manifest: inline section {s!r:.40} must be bytes")
        for s in [s for s, _ in sections] + list(inline):
            if s in names or _LAYER_SECTION.match(s) or s == "sections":
                raise ProtocolError(f"manifest: side section {s!r:.40} repeated or reserved")
            names.add(s)
        lay: list[int] = []
        tiles: list[int] = []
        sizes: list[int] = []
        for _, length in sections:
            pieces = side_pieces(length)
            lay += [0] * len(pieces)
            tiles += [SIDE_TILE] * len(pieces)
            sizes += pieces
        for k, entry in enumerate(table):
            if entry is None and k > 0:
                continue
            if not (isinstance(entry, list) and len(entry) == 2 and isinstance(entry[1], list)):
                raise ProtocolError(f"manifest: layer {k + 1}'s units must be [tiles, sizes]")
            part_tiles, part_sizes = entry
            if not 1 <= len(part_sizes) <= MAX_UNITS or not all(
                _is_int(x) and 1 <= x <= max_unit_bytes for x in part_sizes
            ):
                raise ProtocolError(f"manifest: layer {k + 1}'s unit sizes must be positive ints")
            n_parts = len(part_sizes) - 1
            if part_tiles is None:
                part_tiles = list(range(n_parts))
            if not (
                isinstance(part_tiles, list)
                and len(part_tiles) == n_parts
                and all(_is_int(t) and 0 <= t <= 0xFFFF for t in part_tiles)
            ):
                raise ProtocolError(f"manifest: layer {k + 1}'s tiles must be {n_parts} tile ids")
            lay += [k] * len(part_sizes)
            tiles += [HEADER_TILE, *part_tiles]
            sizes += part_sizes
            if len(sizes) > MAX_UNITS:
                raise ProtocolError(f"manifest: more than {MAX_UNITS} units")
        unit_sizes = np.asarray(sizes, dtype=np.int64)
        if np.any(unit_sizes < 1) or int(unit_sizes.sum()) > max_unit_bytes:
            raise ProtocolError("manifest: unit sizes must be positive and bounded")
        header = _read_header(
            header, [k == 0 or entry is not None for k, entry in enumerate(table)]
        )
        return cls(
            name,
            header,
            dict(inline),
            np.asarray(lay, dtype=np.int64),
            np.asarray(tiles, dtype=np.int64),
            unit_sizes,
            len(layers),
            tuple(sections),
            container_version,
        )


# --------------------------------------------------------------------------- block layout


def runs_of(source_rows: Sequence[int]) -> tuple[tuple[int, int], ...]:
    """Run-length code of per-unit source rows: ``((count, w), ...)``."""
    out: list[list[int]] = []
    for w in source_rows:
        if out and out[-1][1] == w:
            out[-1][0] += 1
        else:
            out.append([1, int(w)])
    return tuple((n, w) for n, w in out)


@dataclass(frozen=True)
class BlockLayout:
    """Where every unit of a block lives.

    ``plan`` is the :class:`~sgi.transport.fec.BlockPlan` of the block's runs
    (one FEC entry per run: the run's bytes, its ``w``); for unit ``i`` of the
    block, ``unit_sizes[i]`` bytes start at byte ``unit_offsets[i]`` of run
    ``unit_runs[i]``.
    """

    plan: fec.BlockPlan
    unit_sizes: tuple[int, ...]
    unit_runs: tuple[int, ...]
    unit_offsets: tuple[int, ...]

    @property
    def n_packets(self) -> int:
        return self.plan.n_packets

    @property
    def packet_size(self) -> int:
        return self.plan.packet_size

    @property
    def source_rows(self) -> tuple[int, ...]:
        """``w`` of every unit."""
        return tuple(self.plan.source_rows[r] for r in self.unit_runs)


def block_layout(
    unit_sizes: Sequence[int], source_rows: Sequence[int], n_packets: int, packet_size: int
) -> BlockLayout:
    """Lay units out in one block so that any ``source_rows[i]`` packets recover unit ``i``.

    Parameters
    ----------
    unit_sizes : (u,) int
        Bytes of the block's units, in block order.
    source_rows : (u,) int
        ``w`` per unit in ``1..n_packets`` (0: not sent, never recovered).
    n_packets, packet_size : int
        ``N <= 255`` and ``M``.

    Raises
    ------
    FECError
        If a ``w`` is out of range or the runs need more than ``M`` columns.
    """
    sizes = [int(s) for s in unit_sizes]
    if len(sizes) != len(source_rows):
        raise FECError(f"{len(sizes)} units but {len(source_rows)} source-row counts")
    unit_runs, unit_offsets, run_sizes = [], [], []
    run = -1
    for i, size in enumerate(sizes):
        if i == 0 or source_rows[i] != source_rows[i - 1]:
            run += 1
            run_sizes.append(0)
        unit_runs.append(run)
        unit_offsets.append(run_sizes[run])
        run_sizes[run] += size
    run_rows = [int(w) for _, w in runs_of(source_rows)]
    plan = fec.plan_block(run_sizes, run_rows, n_packets, packet_size)
    return BlockLayout(plan, tuple(sizes), tuple(unit_runs), tuple(unit_offsets))


def pack_units(layout: BlockLayout, payloads: Sequence[bytes]) -> np.ndarray:
    """``(N, M) uint8``: the block's packets carrying these units (row ``j`` is packet ``j``)."""
    if len(payloads) != len(layout.unit_sizes):
        raise FECError(f"layout has {len(layout.unit_sizes)} units, got {len(payloads)}")
    runs: list[list[bytes]] = [[] for _ in layout.plan.layer_sizes]
    for run, payload in zip(layout.unit_runs, payloads, strict=True):
        runs[run].append(bytes(payload))
    return fec.pack_block(layout.plan, [b"".join(r) for r in runs])


def _rows_of(layout: BlockLayout, i: int) -> tuple[int, int]:
    """First and last row holding unit ``i``'s bytes (its run's systematic rows)."""
    cols = layout.plan.columns[layout.unit_runs[i]]
    start = layout.unit_offsets[i]
    return start // cols, (start + layout.unit_sizes[i] - 1) // cols


def surviving_units(layout: BlockLayout, received: np.ndarray) -> np.ndarray:
    """``(u,) bool``: the block's units the received packets give back, by the flags alone.

    Unit ``i`` survives if its run has at least ``w`` received packets (the FEC
    decodes it), or if every row holding its bytes was received.  The same as
    ``[x is not None for x in recover_units(...)]``, without any Reed-Solomon work.
    """
    received = np.asarray(received, dtype=bool)
    if received.shape != (layout.n_packets,):
        raise FECError(f"expected {layout.n_packets} received flags, got {received.shape}")
    count = int(received.sum())
    # Rows lost so far, cumulatively: "rows a..b all received" is one subtraction.
    lost_before = np.concatenate([[0], np.cumsum(~received)])
    out = np.zeros(len(layout.unit_sizes), dtype=bool)
    for i, run in enumerate(layout.unit_runs):
        w = layout.plan.source_rows[run]
        if w == 0:
            continue
        if count >= w:
            out[i] = True
            continue
        first, last = _rows_of(layout, i)
        out[i] = lost_before[last + 1] == lost_before[first]
    return out


def recover_units(
    layout: BlockLayout, packets: np.ndarray, received: np.ndarray
) -> list[bytes | None]:
    """Every unit of the block the received rows allow, exactly, or None.

    Parameters
    ----------
    layout : BlockLayout
    packets : (N, M) uint8
        Rows of lost packets are ignored.
    received : (N,) bool
        Packets that arrived intact.
    """
    runs, _ = fec.unpack_block(layout.plan, packets, received)
    alive = surviving_units(layout, received)
    out: list[bytes | None] = []
    for i, (run, offset, size) in enumerate(
        zip(layout.unit_runs, layout.unit_offsets, layout.unit_sizes, strict=True)
    ):
        if not alive[i]:
            out.append(None)
        elif runs[run] is not None:
            out.append(runs[run][offset : offset + size])
        else:
            # Systematic rows hold the run's bytes row-major: row r is [r c, (r + 1) c).
            cols = layout.plan.columns[run]
            start = layout.plan.column_offsets[run]
            w = layout.plan.source_rows[run]
            rows = np.asarray(packets, dtype=np.uint8)[:w, start : start + cols].reshape(-1)
            out.append(rows[offset : offset + size].tobytes())
    return out


def block_plan(
    manifest_sizes: np.ndarray, unit_ids: Sequence[int], runs, n: int, m: int
) -> BlockLayout:
    """The :class:`BlockLayout` a receiver rebuilds from a data packet's fields."""
    w = [wv for count, wv in runs for _ in range(count)]
    if len(w) != len(unit_ids):
        raise ProtocolError(f"data: runs cover {len(w)} units, the block has {len(unit_ids)}")
    return block_layout([int(manifest_sizes[u]) for u in unit_ids], w, n, m)


def choose_block(
    budget_bytes: int,
    packet_size: int | None = None,
    target_packets: int = DEFAULT_TARGET_PACKETS,
) -> tuple[int, int]:
    """``(N, M)``: packets per block and payload bytes per packet for a byte budget.

    With ``packet_size`` given, ``N = budget // M`` (the budget counts source
    and parity together, so ``N M <= budget``); otherwise ``N`` is
    ``target_packets`` (fewer if the budget is tiny) and ``M = budget // N``.
    Raises :class:`FECError` if that gives fewer than 2 or more than 255
    packets, or an empty packet.
    """
    budget = int(budget_bytes)
    if packet_size is not None:
        m = int(packet_size)
        if not 1 <= m <= MAX_PACKET_SIZE:
            raise FECError(f"packet size must be 1..{MAX_PACKET_SIZE} bytes, not {packet_size}")
        n = budget // m
    else:
        n = max(2, min(int(target_packets), fec.MAX_PACKETS, budget // 16))
        m = budget // n
    if not 2 <= n <= fec.MAX_PACKETS or m < 1:
        raise FECError(
            f"a budget of {budget} bytes in packets of {m} bytes makes {n} packets; "
            f"a block needs 2..{fec.MAX_PACKETS}: choose another packet size"
        )
    return n, m


# --------------------------------------------------------------------------- stream blocks


@dataclass(frozen=True)
class Block:
    """One protected block: which units, at which ``w``, and its ``(N, M)`` packets."""

    unit_ids: tuple[int, ...]
    source_rows: tuple[int, ...]
    packets: np.ndarray  # (N, M) uint8

    def data_templates(self, first_layer: int, last_layer: int) -> tuple[bytes, ...]:
        """Every packet as a :class:`~sgi.transport.wire.Data` template for ``wire.stamp_data``.

        Made once per block (connection id, sequence and block number 0) and
        shared by every session it is sent to; ``first_layer``..``last_layer``
        (1-based) is the layer span of its units.
        """
        cache = self.__dict__.setdefault("_templates", {})  # frozen: no attribute writes
        key = (first_layer, last_layer)
        if key not in cache:
            n, runs, first = self.packets.shape[0], self.runs, self.unit_ids[0]
            cache[key] = tuple(
                wire.Data(
                    0,
                    0,
                    0,
                    i,
                    n,
                    first,
                    first_layer,
                    last_layer,
                    runs,
                    self.packets[i].tobytes(),
                ).template()
                for i in range(n)
            )
        return cache[key]

    @property
    def runs(self) -> tuple[tuple[int, int], ...]:
        """Run-length code of ``source_rows``: ``((count, w), ...)``."""
        return runs_of(self.source_rows)


def channel_key(loss_rate: float, mean_burst: float) -> tuple[float, float]:
    """A measured channel rounded to the grid blocks are cached on.

    Loss to 0.01 in [0, 0.5], burst to 0.25 in [1, 16]; a burst below 1 (no
    loss seen) counts as 1.
    """
    loss = round(min(max(float(loss_rate), 0.0), 0.5), 2)
    burst = round(min(max(float(mean_burst), 1.0), 16.0) * 4) / 4
    return loss, burst


def channel_of(key: tuple[float, float]) -> GilbertElliott:
    loss, burst = key
    # At loss 0.5 a burst of 1 needs p = 1, which is still a channel; above it
    # none exists, so the key grid stops there.
    return GilbertElliott.from_loss_and_burst(loss, burst)


def least_protection(source_rows: Sequence[int], loss_pmf: np.ndarray) -> list[int]:
    """``source_rows`` with every tie of the allocation broken toward less parity.

    Each sent unit's ``w`` (last first, never above the next unit's: UEP's
    constraint 1) is raised as long as its probability of being decodable,
    ``F(N - w)`` for the loss law ``loss_pmf : (N + 1,)``, stays exactly what
    it was.  On a channel that loses nothing every ``w`` becomes ``N``: no
    parity, where the optimum, indifferent, had spent the block on it (a
    lossless 4 kB stream sent 9.9 kB).  On a lossy channel ``F`` falls with
    every ``w`` and nothing changes.
    """
    n = loss_pmf.shape[0] - 1
    cdf = np.cumsum(loss_pmf)
    w = [int(x) for x in source_rows]
    upper = n
    for i in range(len(w) - 1, -1, -1):
        if w[i] == 0:
            continue
        while w[i] < upper and cdf[n - w[i] - 1] >= cdf[n - w[i]]:
            w[i] += 1
        upper = w[i]
    return w


#: A block is as short as keeps its units decodable but for this probability
#: (UEP's target for the base layer, Table 1's 0.5 %): :func:`block_packets`.
BLOCK_LOSS_TARGET = 0.005


def block_packets(total: int, n_packets: int, packet_size: int, channel: GilbertElliott) -> int:
    """Packets of a block of ``total`` bytes: at most ``n_packets``, as few as the channel allows.

    With blocks following layers, a 2 kB layer alone in a block of 32
    packets of 1,141 bytes leaves the allocation 34 kB to fill: it protects
    the layer with 30 rows of parity (about 31 kB), which a client whose
    CLOSE is late receives.  The block instead has the fewest packets ``N``
    (from the ``k = ceil(total / M)`` its bytes need up) for which ``k`` of
    them arrive with probability at least ``1 - BLOCK_LOSS_TARGET`` on
    ``channel``; the allocation then protects within those.  ``k`` on a
    lossless channel, ``n_packets`` if none is enough.
    """
    k = max(1, -(-int(total) // int(packet_size)))
    for n in range(k, n_packets):
        if np.cumsum(channel.loss_pmf(n))[n - k] >= 1.0 - BLOCK_LOSS_TARGET:
            return n
    return n_packets


#: Decodability (a probability) a unit may lose to :func:`level_protection`: a tie
#: (fifty times below the block's :data:`BLOCK_LOSS_TARGET`).
PROTECTION_TIE = 1e-4


def level_protection(source_rows: Sequence[int], loss_pmf: np.ndarray) -> list[int]:
    """``source_rows`` with each ``w`` raised to the block's largest where that is a tie.

    Rows below the largest ``w`` are source rows of some unit, so a lossless
    client takes all of them, and the parity of a unit at a smaller ``w``
    rides in them: nefertiti's base layer, its main header at w = 1 beside
    its tiles at w = 2, sent 2,016 bytes of rows for 1,551 to stay decodable
    with 31 of 32 packets lost rather than 30 (about 1e-30 apart at 5 %
    loss).  A ``w`` is raised when its probability of being decodable,
    ``F(N - w)``, falls by at most :data:`PROTECTION_TIE`; 0 (not sent) stays.
    """
    n = loss_pmf.shape[0] - 1
    cdf = np.cumsum(loss_pmf)
    top = max(source_rows, default=0)
    return [
        top if 0 < w < top and cdf[n - w] - cdf[n - top] <= PROTECTION_TIE else int(w)
        for w in source_rows
    ]


def meets_loss_target(
    total: int, n_packets: int, packet_size: int, channel: GilbertElliott
) -> bool:
    """Whether ``total`` bytes in ``n_packets`` packets of ``packet_size`` are lost with
    probability at most :data:`BLOCK_LOSS_TARGET` on ``channel`` (all their source rows
    needed)."""
    k = max(1, -(-int(total) // int(packet_size)))
    if k > n_packets:
        return False
    return bool(np.cumsum(channel.loss_pmf(n_packets))[n_packets - k] >= 1.0 - BLOCK_LOSS_TARGET)


def deferred_gains(
    sizes: np.ndarray, gains: np.ndarray, n_packets: int, packet_size: int, channel: GilbertElliott
) -> np.ndarray:
    """``(u,)``: what the units after unit ``i`` bring if a block stops at ``i``.

    Parameters
    ----------
    sizes : (u,) int
        Bytes of a block's candidate units, in order (one layer's, consecutive).
    gains : (u,) float
        Their ``R``.
    n_packets, packet_size : int
        The most packets a block may have, and ``M``.
    channel : GilbertElliott

    Returns
    -------
    (u,) float64
        ``D_i = q_i * sum_{j > i} R_j``, with ``q_i`` the probability that the
        units after ``i`` arrive in a block of their own: the
        :func:`block_packets` of their bytes, of which their ``k = ceil(S / M)``
        source rows are needed (``>= 1 - BLOCK_LOSS_TARGET`` when a block that
        long is allowed).  ``D`` of the last unit is 0.
    """
    sizes = np.asarray(sizes, dtype=np.int64)
    out = np.zeros(sizes.size)
    tails = np.cumsum(sizes[::-1])[::-1]  # tails[i]: bytes of units i..
    tail_gains = np.cumsum(np.asarray(gains, float)[::-1])[::-1]
    for i in range(sizes.size - 1):
        total = int(tails[i + 1])
        k = -(-total // int(packet_size))
        n = block_packets(total, n_packets, packet_size, channel)
        q = float(np.cumsum(channel.loss_pmf(n))[n - k]) if k <= n else 0.0
        out[i] = q * float(tail_gains[i + 1])
    return out


def build_block(
    model: StreamableModel,
    candidates: Sequence[int],
    n_packets: int,
    packet_size: int,
    key: tuple[float, float],
    equal: bool = False,
) -> Block:
    """Protect a prefix of ``candidates`` (unit ids, priority order) in one block.

    The prefix is of consecutive unit ids (the wire names a block's units by
    the first and a count) of one layer (side units count as the base layer's),
    as many as fit.  The packets are at most
    ``packet_size`` bytes: as many as the allocation's columns; a block without
    parity has as few packets as its bytes need.

    The allocation is UEP's exact optimum for the channel ``key`` (or EEP
    with ``equal``) over as many candidates as could fit with no parity at
    all; it sends a prefix of them.  When those candidates need more than
    ``n_packets`` to be lost with probability <= :data:`BLOCK_LOSS_TARGET`
    (:func:`meets_loss_target`), the units it leaves out count at what the
    next block gives them (:func:`deferred_gains`), not as lost: a layer of
    22 source rows in a block of 32 at 20 % loss decodes with probability
    0.88 only, and sending part of it with more parity here and the rest in
    a block of its own is worth more.  Raises :class:`AllocationError` if not
    even the first fits (cannot happen for units up to ``N * M`` bytes).
    """
    sizes_all, units = model.sizes, model.units
    ids: list[int] = []
    total = 0
    for u in candidates[:MAX_UNITS_PER_BLOCK]:
        size = int(sizes_all[u])
        if ids and (total + size > n_packets * packet_size or len(ids) >= packet_size):
            break
        if ids and int(u) != ids[-1] + 1:
            # A data packet names its block's units by the first and a count: they
            # must be consecutive (a repair of units 1-4 and 6 labelled 1-5 had the
            # client take unit 5's place for 6, and lay out 1-4 wrongly).
            break
        if ids and units[int(u)].layer != units[ids[0]].layer:
            # Blocks follow layers (issue 16): a block never spans a layer boundary,
            # so a layer decodes as soon as its own packets are in, and a block's
            # rows past its largest w are parity alone (the session sends them last).
            break
        ids.append(int(u))
        total += size
    if not ids:
        raise AllocationError("no units to send")
    sizes = sizes_all[ids]
    gains = model.gains[ids]
    channel = channel_of(key)
    most = n_packets
    n_packets = block_packets(int(sizes.sum()), most, packet_size, channel)
    if meets_loss_target(int(sizes.sum()), n_packets, packet_size, channel):
        # The block's own rule prices its parity: the units fit it at the target, and
        # any left out are as good as lost (a block more would cost more than it adds).
        later = np.zeros(len(ids))
    else:
        later = deferred_gains(sizes, gains, most, packet_size, channel)
    if equal:
        # EEP: one w for the whole block.  Over every prefix of the candidates the
        # smallest w that fits is the best for that prefix; keep the prefix whose
        # expected gain F(N - w) * (sum R + what the rest gets later) is largest
        # (the UEP objective, EEP's means); ties to the longest.
        alloc, best = None, -1.0
        for end in range(len(ids), 0, -1):
            try:
                trial = allocate_equal_protection(
                    sizes[:end], gains[:end], n_packets, packet_size=packet_size, channel=channel
                )
            except AllocationError:
                continue
            value = trial.expected_gain + later[end - 1] * trial.decodable[-1]
            if value > best + DEFERRED_TIE * float(gains.sum()):
                alloc, best = trial, value
        if alloc is None:
            raise AllocationError(f"unit {ids[0]} of {sizes[0]} bytes does not fit a block")
        w = list(alloc.source_rows) + [0] * (len(ids) - len(alloc.source_rows))
    else:
        alloc = allocate_unequal_protection(
            sizes, gains, n_packets, packet_size=packet_size, channel=channel, deferred=later
        )
        pmf = channel.loss_pmf(n_packets)
        w = level_protection(least_protection(alloc.source_rows, pmf), pmf)
    sent = [i for i, x in enumerate(w) if x > 0]
    if not sent:
        # Even the base unit's best protection fits nowhere: send it bare.
        if int(sizes[0]) > n_packets * packet_size:
            raise AllocationError(f"unit {ids[0]} of {sizes[0]} bytes exceeds a block")
        sent, w = [0], [n_packets]
    n_sent = sent[-1] + 1
    # Every data packet carries the block's runs of equal w: keep at most
    # MAX_RUNS of them (the units after go to the next block).
    changes = np.flatnonzero(np.diff(w[:n_sent])) + 1
    if changes.size >= MAX_RUNS:
        n_sent = int(changes[MAX_RUNS - 1])
    ids, w = ids[:n_sent], w[:n_sent]
    if all(x == n_packets for x in w):
        # No parity at all (a channel believed lossless): as few packets as the
        # bytes need, not N thin ones (32 packets of 128 bytes for a 4 kB model
        # paid 32 datagram headers).  Each packet says how many its block has.
        n_packets = max(1, -(-int(sizes[:n_sent].sum()) // packet_size))
        w = [n_packets] * len(w)
    # The allocation counted ceil(S / w) columns per unit; a run's units laid out
    # together need at most that many, so the layout always fits.
    layout = block_layout([int(s) for s in sizes[:n_sent]], w, n_packets, packet_size)
    # Packets as long as the columns the runs use: a block the allocation left
    # narrower than M goes without the padding (a 4 kB model in 32 packets of
    # 1170 bytes used 512 columns and sent 658 bytes of zeros in each packet).
    # The receiver takes M from the packet's length.
    used = sum(layout.plan.columns)
    if used < packet_size:
        layout = block_layout(layout.unit_sizes, w, n_packets, used)
    packets = pack_units(layout, [model.units[u].data for u in ids])
    packets.flags.writeable = False
    return Block(tuple(ids), tuple(int(x) for x in w), packets)


#: Bytes of blocks (``Block.packets``) one server keeps, every model and datagram size
#: together (issue 15: 256 MB a process).  Measured (1,200-byte datagrams, 32 packets,
#: the prior channel): a first pass is 47 KiB of blocks for spot, 76 KiB for
#: nefertiti-35k and armadillo-15k, 322 KiB for hand-8k unfiltered (147 kB of layers),
#: so 64 MiB holds some 200 first passes of the largest (every size at a dozen
#: channels) and 256 sessions' blocks in flight (256 x 32 x 1,200 B = 9.4 MiB).  Per
#: size and model, 512 blocks each, spot alone had reached 111 MiB (16 sizes).
DEFAULT_BLOCK_CACHE_BYTES = 64 << 20


class BlockBudget:
    """One byte budget for the blocks of many :class:`BlockCache`, least recently used first out.

    ``limit`` in bytes (of ``Block.packets``).  The order of use is one
    :class:`~collections.OrderedDict` of ``(cache, key)`` shared by every cache,
    so a block of one model or datagram size can push out another's; the bytes
    are in a plain dict beside it.  Blocks are computed in worker threads while
    the event loop reads: every access is one C-level dict operation (atomic
    under the GIL), the byte count is summed in one C-level pass (no running
    total that two threads could update at once; 10,000 blocks, 64 MiB of the
    smallest, sum in about 0.1 ms against milliseconds to compute one), and an
    eviction that races a lookup or another eviction is a miss or a no-op.  An
    evictor drops the order entry, then the bytes, then the block; an inserter
    keeps the block, then its bytes, then its order entry: a block kept is
    counted.  The block just added is never evicted, so a cache always holds
    the block its session waits for.
    """

    def __init__(self, limit: int = DEFAULT_BLOCK_CACHE_BYTES):
        self.limit = int(limit)
        self._order: OrderedDict[tuple, None] = OrderedDict()
        self._sizes: dict[tuple, int] = {}

    @property
    def nbytes(self) -> int:
        """Bytes of the blocks kept."""
        return sum(self._sizes.values())

    def __len__(self) -> int:
        return len(self._order)

    def touch(self, cache: BlockCache, key: tuple) -> None:
        with contextlib.suppress(KeyError):  # evicted meanwhile
            self._order.move_to_end((cache, key))

    def add(self, cache: BlockCache, key: tuple, nbytes: int) -> None:
        """Count a block ``cache`` now holds under ``key``, then evict down to the limit."""
        entry = (cache, key)
        self._sizes[entry] = int(nbytes)
        self._order[entry] = None
        self.touch(cache, key)  # a stale entry for the key keeps its place otherwise
        total = self.nbytes
        while total > self.limit and len(self._order) > 1:
            try:
                oldest, _ = self._order.popitem(last=False)
            except KeyError:  # emptied by another thread
                break
            if oldest == entry:  # raced to the front: keep the newest
                self._order[entry] = None
                break
            total -= self._sizes.pop(oldest, 0)
            oldest[0]._blocks.pop(oldest[1], None)


class BlockCache:
    """Blocks by (units, channel key, EEP?), under a byte budget (:class:`BlockBudget`).

    ``budget`` is shared by every cache of a server (least recently used out
    first across them all); None gives the cache one of its own, of
    :data:`DEFAULT_BLOCK_CACHE_BYTES`.  Safe for adapter threads computing
    blocks while the event loop reads: every access is one C-level
    :class:`~collections.OrderedDict` operation (atomic under the GIL), and a
    lookup that races an eviction is a miss.
    """

    def __init__(
        self,
        model: StreamableModel,
        n_packets: int,
        packet_size: int,
        budget: BlockBudget | None = None,
    ):
        self.model = model
        self.n_packets = n_packets
        self.packet_size = packet_size
        self.budget = BlockBudget() if budget is None else budget
        self._blocks: OrderedDict[tuple, Block] = OrderedDict()
        self.computed = 0

    @staticmethod
    def key(candidates: Sequence[int], channel: tuple[float, float], equal: bool) -> tuple:
        return (tuple(int(c) for c in candidates[:MAX_UNITS_PER_BLOCK]), channel, bool(equal))

    def get(self, key: tuple) -> Block | None:
        block = self._blocks.get(key)
        if block is not None:
            self.budget.touch(self, key)
        return block

    def _keep(self, key: tuple, block: Block) -> Block:
        """Keep ``block`` unless another thread kept one for ``key`` first; the one kept."""
        kept = self._blocks.setdefault(key, block)
        if kept is block:
            self.budget.add(self, key, block.packets.nbytes)
        return kept

    def compute(self, key: tuple) -> Block:
        """Build (off the event loop: this is the UEP search and the RS encode) and keep."""
        found = self.get(key)
        if found is not None:
            return found
        candidates, channel, equal = key
        block = build_block(
            self.model, candidates, self.n_packets, self.packet_size, channel, equal
        )
        self.computed += 1
        return self._keep(key, block)

    def save(self, path) -> int:
        """Write every cached block to ``path`` (``.npz``, atomically); returns how many."""
        items = list(self._blocks.items())
        arrays = {}
        index = []
        for i, (key, block) in enumerate(items):
            arrays[f"packets{i}"] = block.packets
            index.append(
                [list(key[0]), list(key[1]), key[2], list(block.unit_ids), list(block.source_rows)]
            )
        document = {
            "version": BLOCK_FILE_VERSION,
            "shape": [self.n_packets, self.packet_size],
            "blocks": index,
        }
        arrays["index"] = np.frombuffer(json.dumps(document).encode(), dtype=np.uint8)
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        write_atomic(path, buffer.getvalue())
        return len(items)

    def load(self, path) -> int:
        """Add the blocks :meth:`save` wrote (for this model and block shape); returns how many.

        A file that does not match (format version, shapes, unit ids) is ignored,
        never trusted.
        """
        try:
            with np.load(path) as data:
                document = json.loads(bytes(data["index"]).decode())
                if not isinstance(document, dict) or document.get("version") != BLOCK_FILE_VERSION:
                    return 0
                if document.get("shape") != [self.n_packets, self.packet_size]:
                    return 0  # blocks of another shape (a block may be smaller than it)
                blocks = []
                for i, (cands, channel, equal, ids, rows) in enumerate(document["blocks"]):
                    packets = np.array(data[f"packets{i}"], dtype=np.uint8)
                    n, m = packets.shape
                    if not (1 <= n <= self.n_packets and 1 <= m <= self.packet_size and ids):
                        return 0
                    if max(ids) >= len(self.model.units) or len(ids) != len(rows):
                        return 0
                    packets.flags.writeable = False
                    key = (tuple(cands), tuple(channel), bool(equal))
                    blocks.append((key, Block(tuple(ids), tuple(rows), packets)))
        except (OSError, ValueError, KeyError, TypeError):
            return 0
        for key, block in blocks:
            self._keep(key, block)
        return len(blocks)


# --------------------------------------------------------------------------- decoding


@dataclass(frozen=True)
class PartialDecode:
    """A decode of what has arrived.

    ``decoded`` is None when the base layer cannot be decoded at all.
    ``layers_complete`` counts layers (from the base) with every unit;
    ``layers_used`` layers that contributed; ``slices_concealed`` tiles of
    sent layers that did not decode (concealed, or absent with their layer);
    ``pixels_concealed`` pixels inpainted in the layers that contributed;
    ``exact`` everything arrived (the decode is the offline one).
    """

    decoded: codec.DecodedModel | None
    layers_complete: int
    layers_used: int
    slices_concealed: int
    exact: bool
    pixels_concealed: int = 0


def layers_complete(manifest: Manifest, have: np.ndarray) -> int:
    """Sent layers, from the base up, whose every unit is in ``have : (u,) bool``.

    The side units count as the base layer's.
    """
    if not have[manifest.side_units].all():
        return 0  # the base layer needs the side information
    done = 0
    for k in manifest.sent_layers:
        if not have[manifest.layer_units(k)].all():
            break
        done += 1
    return done


def _tile_count(manifest: Manifest, layer: int) -> int:
    tiles = manifest.unit_tiles[manifest.layer_units(layer)]
    return len(set(tiles[tiles != HEADER_TILE].tolist()))


def _container(
    manifest: Manifest,
    codestreams: Mapping[int, tuple[bytes, bytes]],
    side: Mapping[str, bytes],
) -> Container:
    """The container the units rebuild: ``codestreams`` maps a layer to (main header,
    tile-parts), a compact file's layers go as it writes them (shared main headers)."""
    sections = dict(side)
    header = dict(manifest.header)
    compact = header.get("compact") is True
    layers, heads = [], []
    for k, entry in enumerate(header["layers"]):
        head, parts = codestreams.get(k, (b"", b""))
        data = parts if compact else (head + parts + _EOC if head else b"")
        sections[f"layer{k + 1}"] = data
        if isinstance(entry, dict):
            entry = {**entry, "bytes": len(data)}
            if compact:
                entry["main_header_bytes"] = len(head)
        layers.append(entry)
        heads.append(head)
    if compact:
        sections["main_headers"] = zlib.compress(b"".join(heads), 9)
    header["layers"] = layers
    header.pop("sections", None)
    return Container(header, sections, manifest.container_version)


def conceal_methods(n_layers: int, conceal: str | Sequence[str] | None = None) -> tuple[str, ...]:
    """One concealment method per layer: ``conceal`` for all, one each, or the defaults.

    The defaults are :data:`sgi.codec.conceal.DEFAULT_METHODS` (harmonic
    inpainting on every layer, the best measured by ``bench.conceal``).
    """
    if conceal is None:
        methods = tuple(DEFAULT_METHODS[min(k, len(DEFAULT_METHODS) - 1)] for k in range(n_layers))
    elif isinstance(conceal, str):
        methods = (conceal,) * n_layers
    else:
        methods = tuple(conceal)
    if len(methods) != n_layers or any(m not in METHODS for m in methods):
        raise ConfigError(f"conceal must be one of {METHODS} per layer, got {methods}")
    return methods


def decode_units(
    manifest: Manifest, units: Mapping[int, bytes], conceal: str | Sequence[str] | None = None
) -> PartialDecode:
    """Decode a model from the units received so far, concealing missing tiles.

    Parameters
    ----------
    manifest : Manifest
    units : unit id -> bytes (exactly the sender's unit)
    conceal : str or one per layer, optional
        :data:`sgi.codec.conceal.METHODS`; default :func:`conceal_methods`'s.

    Raises
    ------
    SGIError
        If what arrived does not decode (a corrupt manifest, say); lost units
        never raise, they are concealed.
    """
    methods = conceal_methods(manifest.n_layers, conceal)
    have = np.zeros(manifest.n_units, dtype=bool)
    have[[u for u in units if 0 <= u < manifest.n_units]] = True
    complete = layers_complete(manifest, have)
    sent_layers = manifest.sent_layers
    prefix = sent_layers[:complete]
    side = manifest.side_data(units)
    if side is None:
        # Without the side information nothing decodes (it came first, most protected).
        return PartialDecode(None, 0, 0, sum(_tile_count(manifest, k) for k in sent_layers), False)
    if not any(have[manifest.layer_units(k)].any() for k in sent_layers[complete:]):
        # Whole layers from the base up: the offline decoder's path, exactly.
        missing = sum(_tile_count(manifest, k) for k in sent_layers[complete:])
        if not prefix:
            return PartialDecode(None, 0, 0, missing, False)
        codestreams = {}
        for k in prefix:
            ids = manifest.layer_units(k).tolist()
            codestreams[k] = (units[ids[0]], b"".join(units[u] for u in ids[1:]))
        decoded = codec.decode_container(
            _container(manifest, codestreams, side), upto_layer=prefix[-1] + 1
        )
        exact = complete == len(sent_layers)
        return PartialDecode(decoded, complete, complete, 0 if exact else missing, exact)
    return _decode_concealed(manifest, units, side, have, complete, methods)


def _layer_shape(k: int, entry) -> tuple[int, int, dict]:
    """``(width, height, ranges)`` of a layer-table entry, checked (:class:`ContainerError`)."""
    where = f"layers[{k}]"
    if not isinstance(entry, dict):
        raise ContainerError(f"{where} must be a map")
    width = header_get(entry, "width", int, where)
    height = header_get(entry, "height", int, where)
    if not (2 <= width <= codec.MAX_LAYER_SIDE and 2 <= height <= codec.MAX_LAYER_SIDE):
        raise ContainerError(f"{where}: resolution {width} x {height} out of range")
    ranges = {}
    for key in ("min", "max"):
        value = header_get(entry, key, list, where)
        if len(value) != 3 or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in value
        ):
            raise ContainerError(f"{where}.{key} must be 3 finite numbers")
        ranges[key] = value
    return width, height, ranges


def _decode_concealed(
    manifest: Manifest,
    units: Mapping[int, bytes],
    side: Mapping[str, bytes],
    have: np.ndarray,
    complete: int,
    methods: tuple[str, ...],
) -> PartialDecode:
    container = _container(manifest, {}, side)
    grid_only = codec.is_grid_only(container)
    kind = header_get(container.header, "kind", str)
    entries = [_layer_shape(k, entry) for k, entry in enumerate(container.header["layers"])]
    n_layers = len(entries)
    if grid_only:
        layout, norm = None, codec.read_normalization(container)
    else:
        layout, norm = codec.read_layout(container)
        removed_q = unpack_array(
            container.section("removed_values"),
            "<u2",
            (n_layers, len(layout.removed), 3),
            "removed_values",
        )
    parts = manifest.unit_parts
    images: list[np.ndarray | None] = []
    removed_values = []
    slices_missing = 0
    pixels = 0
    for k, (width, height, ranges) in enumerate(entries):
        if layout is not None:
            removed_values.append(dequantize(removed_q[k][None], ranges)[0])
        ids = manifest.layer_units(k)
        if ids.size == 0:
            images.append(None)
            continue
        header_id, part_ids = int(ids[0]), ids[1:]
        n_tiles = _tile_count(manifest, k)
        present = [int(u) for u in part_ids if have[u]]
        # OpenJPEG needs the main header and at least one tile's first tile-part.
        if not have[header_id] or not any(parts[u] == 0 for u in present):
            images.append(None)
            slices_missing += n_tiles
            continue
        spliced = jp2k.splice_slices(units[header_id], [units[u] for u in present])
        decoded_pixels = jp2k.decode(spliced.codestream, shape=(height, width))
        if decoded_pixels.shape != (height, width, 3):
            raise ContainerError(f"layer {k + 1}: decoded {decoded_pixels.shape}")
        image = dequantize(decoded_pixels, ranges)
        missing = spliced.missing
        slices_missing += n_tiles - int(np.count_nonzero(spliced.tile_parts))
        if missing.any():
            image = conceal_layer(image, missing, methods[k])
            pixels += int(missing.sum())
        images.append(image)
    used = sum(im is not None for im in images)
    if images[0] is None:
        return PartialDecode(None, complete, 0, slices_missing, False)
    if layout is None:
        # The grid mesh of the composed image, as the offline decoder of a grid-only file.
        image = compose(images)
        vertices, faces = grid_mesh(image)
    else:
        vertices, image = codec.reconstruct_vertices(layout, images, removed_values)
        faces = layout.faces
    decoded = codec.DecodedModel(kind, vertices, faces, image, norm, used, container.header)
    return PartialDecode(decoded, complete, used, slices_missing, False, pixels)
