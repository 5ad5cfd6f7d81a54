"""A coded model cut into stream units, protected block by block, and put back together.

This is the data the protocol of :mod:`common.session` moves:

* **Units.**  Every sent layer's JPEG 2000 codestream is cut at its tile-parts
  (:mod:`common.jp2k`): one unit for its main header, one for each tile-part
  (a GOM slice), in codestream order, layers base first.  A unit is the
  smallest thing that is either there or concealed.  Concatenating a layer's
  units and an EOC marker gives back its codestream byte for byte.
* **Manifest.**  What the client needs besides the units: the container
  header, the side sections (connectivity, image coordinates, cut-disk
  values), the unit table (layer, tile, bytes) and the gain of every unit.
  msgpack, sent reliably in chunks before the data.
* **Blocks.**  The sender protects a prefix of the units it still has to send
  in one PET block of ``N`` packets of ``M`` bytes (:mod:`common.fec`), with
  source rows per unit from the exact UEP optimum (:mod:`common.uep`) for
  the channel it currently believes in.  Units that the allocation leaves
  out start the next block, so the model goes as a sequence of blocks whose
  protection follows the receiver's reports.  Blocks are cached by their
  units and the (quantized) channel: clients on similar channels share them.
* **Decoding.**  With every unit of every layer, the decode is
  :func:`common.codec.decode_container` on the rebuilt container, so it
  equals the offline decode exactly.  Otherwise each layer is spliced from
  the tile-parts that arrived, and the pixels of missing tiles are concealed:
  by :func:`common.conceal.conceal_layer` (harmonic inpainting by default).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import msgpack
import numpy as np

from sgi.codec import jp2k
from sgi.codec import model as codec
from sgi.codec.conceal import DEFAULT_METHODS, conceal_layer
from sgi.codec.container import Container
from sgi.errors import AllocationError, CodecError, ContainerError, ProtocolError, SGIError
from sgi.transport import wire
from sgi.transport.channel import GilbertElliott
from sgi.transport.fec import BlockPlan, pack_block, plan_block, unpack_block
from sgi.transport.uep import allocate_equal_protection, allocate_unequal_protection

#: Side sections of the container the client needs before any layer.
SIDE_SECTIONS = ("faces", "removed", "vertex_uv", "removed_values")
#: Manifest format, bumped when a client of the previous one could not read it.
MANIFEST_VERSION = 1
#: Most units a model may have (unit ids are u16 on the wire).
MAX_UNITS = 0xFFFF
#: Most units one block carries (bounds the UEP search and the plan in every packet).
MAX_UNITS_PER_BLOCK = 96
#: Relative weight of each layer's distortion reduction against the one below
#: when no measured gains are given (layers halve the error, roughly).
DEFAULT_GAIN_RATIO = 0.5
_EOC = b"\xff\xd9"
#: Runs of equal source rows a block may have (its plan rides in every packet).
MAX_RUNS = 8


@dataclass(frozen=True)
class Unit:
    """One unit: ``layer`` (0-based), ``tile`` (-1 for the main header), its bytes."""

    layer: int
    tile: int
    data: bytes


def _layer_units(layer: int, codestream: bytes) -> list[Unit]:
    parsed = jp2k.Codestream.parse(codestream)
    units = [Unit(layer, -1, parsed.main_header)]
    units += [Unit(layer, part.tile, part.data) for part in parsed.tile_parts]
    if b"".join(u.data for u in units) + _EOC != codestream:
        raise CodecError(f"layer {layer + 1}: codestream does not split into its tile-parts")
    return units


@dataclass(frozen=True)
class StreamableModel:
    """A model ready to stream: its units, their gains and its manifest bytes.

    ``gains : (units,) float64`` are the UEP's ``R_i``: each layer's gain
    shared among its tile-parts by bytes, the main header a small share (it
    is needed for all of them, and comes first, so it is protected at least
    as much as any of them).
    """

    name: str
    units: tuple[Unit, ...]
    gains: np.ndarray
    manifest: bytes
    n_layers: int

    @property
    def sizes(self) -> np.ndarray:
        return np.array([len(u.data) for u in self.units], dtype=np.int64)

    @classmethod
    def from_container(
        cls, name: str, container: Container, layer_gains: Sequence[float] | None = None
    ) -> StreamableModel:
        """Cut a decodable container into units.

        Parameters
        ----------
        name : the model's name on the wire.
        container : an SGI or GI container (:func:`common.codec.to_container`).
        layer_gains : (l,) float, optional
            Distortion reduction each layer brings; default ``0.5 ** k``.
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
        units: list[Unit] = []
        gains: list[float] = []
        for k in range(n_layers):
            codestream = container.section(f"layer{k + 1}")
            if not codestream:
                continue
            layer = _layer_units(k, codestream)
            total = sum(len(u.data) for u in layer)
            for u in layer:
                # The header's share is its bytes' share, at least 1 %: positive, so
                # the allocation never drops it for free.
                gains.append(layer_gains[k] * max(len(u.data) / total, 0.01))
            units += layer
        if not units or units[0].layer != 0:
            raise ContainerError("the first layer is empty")
        if len(units) > MAX_UNITS:
            raise SGIError(f"{len(units)} units, more than the wire's {MAX_UNITS}")
        manifest = {
            "version": MANIFEST_VERSION,
            "name": name,
            "header": header,
            "side": {s: container.section(s) for s in SIDE_SECTIONS},
            "units": [[u.layer, u.tile, len(u.data)] for u in units],
        }
        return cls(
            name,
            tuple(units),
            np.asarray(gains),
            msgpack.packb(manifest, use_bin_type=True),
            n_layers,
        )


# --------------------------------------------------------------------------- manifest


@dataclass(frozen=True)
class Manifest:
    """The client's view of a model: header, side sections and the unit table."""

    name: str
    header: dict
    side: dict[str, bytes]
    unit_layers: np.ndarray  # (u,) int64, 0-based
    unit_tiles: np.ndarray  # (u,) int64, -1 for a main header
    unit_sizes: np.ndarray  # (u,) int64
    n_layers: int

    @property
    def n_units(self) -> int:
        return int(self.unit_sizes.size)

    @property
    def sent_layers(self) -> list[int]:
        """0-based layers with units (an encode may leave upper layers empty)."""
        return sorted(set(self.unit_layers.tolist()))

    def layer_units(self, layer: int) -> np.ndarray:
        return np.flatnonzero(self.unit_layers == layer)

    @classmethod
    def parse(cls, data: bytes, max_unit_bytes: int = 1 << 28) -> Manifest:
        """Check a manifest from the wire; :class:`ProtocolError` on anything off."""
        try:
            raw = msgpack.unpackb(data, raw=False, strict_map_key=False)
        except Exception as exc:  # msgpack raises several types for malformed input
            raise ProtocolError(f"manifest is not msgpack ({type(exc).__name__})") from None
        if not isinstance(raw, dict) or raw.get("version") != MANIFEST_VERSION:
            raise ProtocolError("manifest: not a map of the supported version")
        name, header, side, units = (raw.get(k) for k in ("name", "header", "side", "units"))
        if not isinstance(name, str) or not isinstance(header, dict):
            raise ProtocolError("manifest: name or header missing")
        if not isinstance(side, dict) or set(side) != set(SIDE_SECTIONS):
            raise ProtocolError(f"manifest: side sections must be {SIDE_SECTIONS}")
        if not all(isinstance(v, bytes) for v in side.values()):
            raise ProtocolError("manifest: side sections must be bytes")
        layers = header.get("layers")
        if not isinstance(layers, list) or not 1 <= len(layers) <= 16:
            raise ProtocolError("manifest: the header needs 1..16 layers")
        if not isinstance(units, list) or not 1 <= len(units) <= MAX_UNITS:
            raise ProtocolError(f"manifest: unit table must have 1..{MAX_UNITS} entries")
        ok = all(
            isinstance(u, list)
            and len(u) == 3
            and all(isinstance(x, int) and not isinstance(x, bool) for x in u)
            for u in units
        )
        table = np.asarray(units, dtype=np.int64) if ok else None
        if table is None or table.shape != (len(units), 3):
            raise ProtocolError("manifest: unit entries must be [layer, tile, bytes] ints")
        lay, tiles, sizes = table.T
        if np.any(lay < 0) or np.any(lay >= len(layers)) or np.any(np.diff(lay) < 0):
            raise ProtocolError("manifest: unit layers must ascend within the layer table")
        if np.any(sizes < 1) or int(sizes.sum()) > max_unit_bytes:
            raise ProtocolError("manifest: unit sizes must be positive and bounded")
        if np.any(tiles < -1) or np.any(tiles > 0xFFFF) or lay[0] != 0:
            raise ProtocolError("manifest: bad tile index, or the base layer has no units")
        for k in np.unique(lay):
            first = np.flatnonzero(lay == k)[0]
            if tiles[first] != -1 or np.sum(tiles[lay == k] == -1) != 1:
                raise ProtocolError(f"manifest: layer {k + 1} must start with one main header")
        return cls(name, header, dict(side), lay.copy(), tiles.copy(), sizes.copy(), len(layers))


# --------------------------------------------------------------------------- blocks


@dataclass(frozen=True)
class Block:
    """One protected block: which units, at which ``w``, and its ``(N, M)`` packets."""

    unit_ids: tuple[int, ...]
    source_rows: tuple[int, ...]
    packets: np.ndarray  # (N, M) uint8

    def data_templates(self, first_layer: int, last_layer: int) -> tuple[bytes, ...]:
        """Every packet as a :class:`~common.wire.Data` template for ``wire.stamp_data``.

        Made once per block (connection id, sequence and block number 0) and
        shared by every session it is sent to; ``first_layer``..``last_layer``
        (1-based) is the layer span of its units.
        """
        cache = self.__dict__.setdefault("_templates", {})  # frozen: no attribute writes
        key = (first_layer, last_layer)
        if key not in cache:
            n, runs = self.packets.shape[0], self.runs
            cache[key] = tuple(
                wire.Data(0, 0, 0, 0, i, n, self.unit_ids[0], first_layer, last_layer, runs,
                          self.packets[i].tobytes()).template()
                for i in range(n)
            )  # fmt: skip
        return cache[key]

    @property
    def runs(self) -> tuple[tuple[int, int], ...]:
        """Run-length code of ``source_rows``: ``((count, w), ...)``."""
        out: list[list[int]] = []
        for w in self.source_rows:
            if out and out[-1][1] == w:
                out[-1][0] += 1
            else:
                out.append([1, w])
        return tuple((n, w) for n, w in out)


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


def build_block(
    model: StreamableModel,
    candidates: Sequence[int],
    n_packets: int,
    packet_size: int,
    key: tuple[float, float],
    equal: bool = False,
) -> Block:
    """Protect a prefix of ``candidates`` (unit ids, priority order) in one block.

    The allocation is UEP's exact optimum for the channel ``key`` (or EEP
    with ``equal``) over as many candidates as could fit with no parity at
    all; it sends a prefix of them.  Raises :class:`AllocationError` if not
    even the first fits (cannot happen for units up to ``N * M`` bytes).
    """
    sizes_all = model.sizes
    ids: list[int] = []
    total = 0
    for u in candidates[:MAX_UNITS_PER_BLOCK]:
        size = int(sizes_all[u])
        if ids and (total + size > n_packets * packet_size or len(ids) >= packet_size):
            break
        ids.append(int(u))
        total += size
    if not ids:
        raise AllocationError("no units to send")
    sizes = sizes_all[ids]
    gains = model.gains[ids]
    channel = channel_of(key)
    if equal:
        # EEP: one w for the whole block.  Over every prefix of the candidates the
        # smallest w that fits is the best for that prefix; keep the prefix whose
        # expected gain F(N - w) * sum R is largest (the UEP objective, EEP's means).
        alloc, best = None, -1.0
        for end in range(len(ids), 0, -1):
            try:
                trial = allocate_equal_protection(
                    sizes[:end], gains[:end], n_packets, packet_size=packet_size,
                    channel=channel,
                )  # fmt: skip
            except AllocationError:
                continue
            if trial.expected_gain > best:
                alloc, best = trial, trial.expected_gain
        if alloc is None:
            raise AllocationError(f"unit {ids[0]} of {sizes[0]} bytes does not fit a block")
        w = list(alloc.source_rows) + [0] * (len(ids) - len(alloc.source_rows))
    else:
        alloc = allocate_unequal_protection(
            sizes, gains, n_packets, packet_size=packet_size, channel=channel
        )
        w = list(alloc.source_rows)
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
    plan = plan_block([int(s) for s in sizes[:n_sent]], w, n_packets, packet_size)
    packets = pack_block(plan, [model.units[u].data for u in ids])
    packets.flags.writeable = False
    return Block(tuple(ids), tuple(int(x) for x in w), packets)


class BlockCache:
    """Blocks by (units, channel key, EEP?), least recently used first out; thread-safe."""

    def __init__(self, model: StreamableModel, n_packets: int, packet_size: int, limit: int = 512):
        self.model, self.n_packets, self.packet_size, self.limit = (
            model, n_packets, packet_size, limit,
        )  # fmt: skip
        self._blocks: OrderedDict[tuple, Block] = OrderedDict()
        self._lock = threading.Lock()
        self.computed = 0

    @staticmethod
    def key(candidates: Sequence[int], channel: tuple[float, float], equal: bool) -> tuple:
        return (tuple(int(c) for c in candidates[:MAX_UNITS_PER_BLOCK]), channel, bool(equal))

    def get(self, key: tuple) -> Block | None:
        with self._lock:
            block = self._blocks.get(key)
            if block is not None:
                self._blocks.move_to_end(key)
            return block

    def compute(self, key: tuple) -> Block:
        """Build (off the event loop: this is the UEP search and the RS encode) and keep."""
        found = self.get(key)
        if found is not None:
            return found
        candidates, channel, equal = key
        block = build_block(
            self.model, candidates, self.n_packets, self.packet_size, channel, equal
        )
        with self._lock:
            self.computed += 1
            self._blocks[key] = block
            while len(self._blocks) > self.limit:
                self._blocks.popitem(last=False)
        return block

    def save(self, path) -> int:
        """Write every cached block to ``path`` (``.npz``); returns how many."""
        import json
        import os

        with self._lock:
            items = list(self._blocks.items())
        arrays = {}
        index = []
        for i, (key, block) in enumerate(items):
            arrays[f"packets{i}"] = block.packets
            index.append([list(key[0]), list(key[1]), key[2], list(block.unit_ids),
                          list(block.source_rows)])  # fmt: skip
        arrays["index"] = np.frombuffer(json.dumps(index).encode(), dtype=np.uint8)
        tmp = f"{path}.tmp{os.getpid()}.npz"
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
        return len(items)

    def load(self, path) -> int:
        """Add the blocks :meth:`save` wrote (for this model and block shape); returns how many.

        A file that does not match (shapes, unit ids) is ignored, never trusted.
        """
        import json

        try:
            with np.load(path) as data:
                index = json.loads(bytes(data["index"]).decode())
                blocks = []
                for i, (cands, channel, equal, ids, rows) in enumerate(index):
                    packets = np.array(data[f"packets{i}"], dtype=np.uint8)
                    if packets.shape != (self.n_packets, self.packet_size) or not ids:
                        return 0
                    if max(ids) >= len(self.model.units) or len(ids) != len(rows):
                        return 0
                    packets.flags.writeable = False
                    key = (tuple(cands), tuple(channel), bool(equal))
                    blocks.append((key, Block(tuple(ids), tuple(rows), packets)))
        except (OSError, ValueError, KeyError, TypeError):
            return 0
        with self._lock:
            for key, block in blocks:
                self._blocks[key] = block
        return len(blocks)


def block_plan(manifest_sizes: np.ndarray, unit_ids: Sequence[int], runs, n: int, m: int):
    """The :class:`~common.fec.BlockPlan` a receiver rebuilds from a data packet's fields."""
    w = [wv for count, wv in runs for _ in range(count)]
    return plan_block([int(manifest_sizes[u]) for u in unit_ids], w, n, m)


def recover_units(plan: BlockPlan, packets: np.ndarray, received: np.ndarray) -> list[bytes | None]:
    """The units of a block that the received rows allow (see :func:`common.fec.unpack_block`)."""
    units, _ = unpack_block(plan, packets, received)
    return units


# --------------------------------------------------------------------------- decoding


@dataclass(frozen=True)
class PartialDecode:
    """A decode of what has arrived.

    ``decoded`` is None when the base layer cannot be decoded at all.
    ``layers_complete`` counts layers (from the base) with every unit;
    ``layers_used`` layers that contributed; ``slices_concealed`` tiles of
    sent layers whose pixels were concealed.
    """

    decoded: codec.DecodedModel | None
    layers_complete: int
    layers_used: int
    slices_concealed: int
    exact: bool


def layers_complete(manifest: Manifest, have: np.ndarray) -> int:
    """Sent layers, from the base up, whose every unit is in ``have : (u,) bool``."""
    done = 0
    for k in manifest.sent_layers:
        if not have[manifest.layer_units(k)].all():
            break
        done += 1
    return done


def _container(manifest: Manifest, codestreams: Mapping[int, bytes]) -> Container:
    sections = dict(manifest.side)
    header = dict(manifest.header)
    layers = []
    for k, entry in enumerate(header["layers"]):
        data = codestreams.get(k, b"")
        sections[f"layer{k + 1}"] = data
        layers.append({**entry, "bytes": len(data)} if isinstance(entry, dict) else entry)
    header["layers"] = layers
    header.pop("sections", None)
    return Container(header, sections)


def decode_units(manifest: Manifest, units: Mapping[int, bytes]) -> PartialDecode:
    """Decode a model from the units received so far, concealing missing slices.

    Parameters
    ----------
    manifest : Manifest
    units : unit id -> bytes (exactly the sender's unit)

    Raises
    ------
    SGIError
        If what arrived does not decode (a corrupt manifest, say); lost units
        never raise, they are concealed.
    """
    have = np.zeros(manifest.n_units, dtype=bool)
    have[[u for u in units if 0 <= u < manifest.n_units]] = True
    complete = layers_complete(manifest, have)
    sent_layers = manifest.sent_layers
    if complete == len(sent_layers) or all(
        have[manifest.layer_units(k)].all() or not have[manifest.layer_units(k)].any()
        for k in sent_layers
    ):
        # Whole layers only: the offline decoder's path, exactly.
        if complete == 0:
            return PartialDecode(None, 0, 0, 0, False)
        codestreams = {}
        for k in sent_layers[:complete]:
            ids = manifest.layer_units(k)
            codestreams[k] = b"".join(units[int(u)] for u in ids) + _EOC
        container = _container(manifest, codestreams)
        upto = max(codestreams) + 1
        decoded = codec.decode_container(container, upto_layer=upto)
        exact = complete == len(sent_layers)
        concealed = 0 if exact else int(np.sum(manifest.unit_tiles[~have] >= 0))
        return PartialDecode(decoded, complete, complete, concealed, exact)
    return _decode_concealed(manifest, units, have, complete)


def _decode_concealed(
    manifest: Manifest, units: Mapping[int, bytes], have: np.ndarray, complete: int
) -> PartialDecode:
    container = _container(manifest, {})
    layout, norm = codec.read_layout(container)
    entries = container.header["layers"]
    r = len(layout.removed)
    n_layers = len(entries)
    from sgi.codec.container import unpack_array

    removed_q = unpack_array(
        container.section("removed_values"), "<u2", (n_layers, r, 3), "removed_values"
    )
    images: list[np.ndarray | None] = []
    removed_values = []
    concealed = 0
    used = 0
    for k, entry in enumerate(entries):
        ranges = {"min": entry["min"], "max": entry["max"]}
        removed_values.append(jp2k.dequantize(removed_q[k][None], ranges)[0])
        ids = manifest.layer_units(k)
        if ids.size == 0:
            images.append(None)
            continue
        header_id, part_ids = int(ids[0]), ids[1:]
        tiles = manifest.unit_tiles[part_ids]
        present = [int(u) for u in part_ids if have[u]]
        got = {int(manifest.unit_tiles[u]) for u in present}
        concealed += len(set(tiles.tolist()) - got)
        if not have[header_id] or not present:
            images.append(None)
            continue
        header = jp2k._strip_tile_indexing(units[header_id])
        spliced = jp2k.splice_slices(header, [units[u] for u in present])
        pixels = jp2k.decode(spliced.codestream)
        if pixels.shape != (entry["height"], entry["width"], 3):
            raise ContainerError(f"layer {k + 1}: decoded {pixels.shape}")
        image = jp2k.dequantize(pixels, ranges)
        missing = spliced.missing
        if missing.any():
            # Harmonic inpainting from the pixels around (periodic in u), the
            # measured best of common.conceal for every layer.
            method = DEFAULT_METHODS[min(k, len(DEFAULT_METHODS) - 1)]
            image = conceal_layer(image, missing, method)
        images.append(image)
        used += 1
    if images[0] is None:
        return PartialDecode(None, complete, 0, concealed, False)
    vertices, image = codec.reconstruct_vertices(layout, images, removed_values)
    decoded = codec.DecodedModel(
        container.header["kind"], vertices, layout.faces, image, norm, used, container.header
    )
    return PartialDecode(decoded, complete, used, concealed, False)
