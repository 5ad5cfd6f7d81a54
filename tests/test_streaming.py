"""The packetizer (issues 5 and 11): units, PET blocks of runs, recovery, the concealing decoder.

The stream and the Table 1 study share all of it; the last tests check that
they cut and lay out identically.
"""

from __future__ import annotations

import re

import msgpack
import numpy as np
import pytest

from sgi.codec import jp2k
from sgi.codec import model as codec
from sgi.codec.param import parameterize
from sgi.codec.spectrum import manifold_harmonics
from sgi.errors import CodecError, FECError, ProtocolError, SGIError
from sgi.tools.studies import table1
from sgi.transport import fec, streaming, uep
from sgi.transport.channel import GilbertElliott

EPS = (0.04, 0.03)
TILE = 32


@pytest.fixture(scope="module")
def spot(load_shared, tmp_path_factory):
    mesh = load_shared("spot")
    # Shared with test_codec and test_table1: one eigen-solve of spot per session.
    cache = tmp_path_factory.getbasetemp() / "issue4-harmonics"
    basis = manifold_harmonics(mesh, 120, cache_dir=cache)
    param = parameterize(mesh.unit_vertices, mesh.faces)
    return mesh, param, basis


@pytest.fixture(scope="module")
def sgi_container(spot):
    mesh, param, basis = spot
    prepared = codec.prepare_model(mesh, param, [(64, 64), (64, 64), (128, 128)], basis, EPS)
    enc = codec.encode_model(prepared, 2400, TILE, split=[0.4, 0.25, 0.35])
    return codec.to_container(enc)


@pytest.fixture(scope="module")
def gi_container(spot):
    """A GI with three quality layers, one tile-part each, as the Table 1 study codes it."""
    mesh, param, _ = spot
    prepared = codec.prepare_model(mesh, param, [(128, 128)])
    q = prepared.quantized[0]
    enc = jp2k.encode_lossy(
        q.pixels, 2000, TILE, layer_fractions=(0.3, 0.6, 1.0), layer_tile_parts=True
    )
    vertices, _ = codec.reconstruct_vertices(
        prepared.layout, [q.image(enc.decoded)], [q.removed_values()]
    )
    encoded = codec.EncodedModel(prepared, 2000, TILE, [1.0], [enc], vertices, codec.SplitSearch(0))
    return codec.to_container(encoded)


def _cut(container, side_units=False):
    """The model cut as the Table 1 study cuts it (side information in the manifest), or
    as the stream does (``side_units``: side information as the first units)."""
    model = streaming.StreamableModel.from_container("spot", container, side_units=side_units)
    return model, streaming.Manifest.parse(model.manifest)


def _block(model, manifest, groups, n=40, loss=0.1):
    """UEP-protected block of these groups (made-up decreasing gains), as Table 1 builds it."""
    sizes = [int(manifest.unit_sizes[g].sum()) for g in groups]
    gains = [1.0 / (i + 1) for i in range(len(groups))]
    m = -(-sum(sizes) // (n // 2)) + len(groups)  # room for about 50 % parity
    channel = GilbertElliott.from_loss_and_burst(loss, 2)
    alloc = uep.allocate_unequal_protection(sizes, gains, n, packet_size=m, channel=channel)
    assert all(alloc.source_rows), alloc
    ids = np.concatenate(groups)
    rows = [w for g, w in zip(groups, alloc.source_rows, strict=True) for _ in g]
    layout = streaming.block_layout(manifest.unit_sizes[ids], rows, n, m)
    packets = streaming.pack_units(layout, [model.units[u].data for u in ids])
    return ids, layout, packets


def _by_layer(manifest):
    return [manifest.layer_units(k) for k in manifest.sent_layers]


def _brute_rows(layout, i):
    """Rows holding unit ``i``, from the definition: its run's bytes row-major over ``w`` rows."""
    run = layout.unit_runs[i]
    run_bytes = sum(s for s, r in zip(layout.unit_sizes, layout.unit_runs, strict=True) if r == run)
    w = layout.plan.source_rows[run]
    cols = -(-run_bytes // w)
    start = layout.unit_offsets[i]
    return set(range(start // cols, (start + layout.unit_sizes[i] - 1) // cols + 1))


def test_units_cover_the_codestreams(sgi_container, gi_container):
    model, manifest = _cut(sgi_container)
    assert manifest.sent_layers == [0, 1, 2]
    for k in range(3):
        codestream = sgi_container.section(f"layer{k + 1}")
        header, slices = jp2k.split_slices(codestream)
        ids = manifest.layer_units(k)
        units = [model.units[u] for u in ids]
        assert units[0].tile == streaming.HEADER_TILE
        assert units[0].data == streaming.strip_comments(header)
        assert [u.data for u in units[1:]] == slices  # one tile-part per tile here
        # header + tile-parts + EOC is the codestream (OpenJPEG writes no TLM here),
        # less OpenJPEG's 39-byte comment, and it decodes to the same pixels.
        assert b"OpenJPEG" in header and len(header) - len(units[0].data) == 39
        assert b"OpenJPEG" not in units[0].data
        rebuilt = b"".join(u.data for u in units) + b"\xff\xd9"
        assert len(rebuilt) == len(codestream) - 39
        assert np.array_equal(jp2k.decode(rebuilt), jp2k.decode(codestream))
    assert [len(manifest.layer_units(k)) - 1 for k in range(3)] == [4, 4, 16]
    gi_model, gi_manifest = _cut(gi_container)
    groups = table1.protection_groups(gi_container, gi_manifest, by_quality_layer=True)
    sizes = [int(gi_manifest.unit_sizes[g].sum()) for g in groups]
    assert len(groups) == 3 and sum(sizes) == len(gi_container.section("layer1")) - 2 - 39
    assert gi_manifest.unit_parts[groups[2]].tolist() == [2] * 16
    assert gi_manifest.unit_tiles[groups[2]].tolist() == list(range(16))
    assert groups[0][0] == 0 and gi_manifest.unit_tiles[groups[0][1:]].tolist() == list(range(16))
    with pytest.raises(CodecError, match="layer_tile_parts"):
        pixels = jp2k.decode(gi_container.section("layer1"))
        codestream = jp2k.encode_with_cratios(pixels, [200, 100], TILE)
        entry = {**gi_container.header["layers"][0], "bytes": len(codestream)}
        header = {**gi_container.header, "layers": [entry]}
        bad = codec.Container(header, {**gi_container.sections, "layer1": codestream})
        table1.protection_groups(bad, _cut(bad)[1], by_quality_layer=True)


@pytest.mark.parametrize("which", ["sgi", "gi"])
def test_no_loss_decodes_exactly_as_the_unprotected_codec(which, sgi_container, gi_container):
    container = sgi_container if which == "sgi" else gi_container
    model, manifest = _cut(container)
    groups = table1.protection_groups(container, manifest, by_quality_layer=which == "gi")
    ids, layout, packets = _block(model, manifest, groups)
    received = np.ones(layout.n_packets, dtype=bool)
    units = streaming.recover_units(layout, packets, received)
    assert all(u is not None for u in units)
    partial = streaming.decode_units(manifest, dict(zip(ids.tolist(), units, strict=True)))
    reference = codec.decode_container(container)
    assert partial.exact and partial.pixels_concealed == 0 and partial.slices_concealed == 0
    assert np.array_equal(partial.decoded.vertices, reference.vertices)


def test_any_w_packets_recover_a_run_and_w_minus_1_do_not(sgi_container):
    model, manifest = _cut(sgi_container)
    ids, layout, packets = _block(model, manifest, _by_layer(manifest))
    plan = layout.plan
    n = layout.n_packets
    assert len(plan.source_rows) >= 2  # UEP protects the base layer more: two runs or more
    rng = np.random.default_rng(5)
    for run, w in enumerate(plan.source_rows):
        members = [i for i, r in enumerate(layout.unit_runs) if r == run]
        for _ in range(4):
            received = np.zeros(n, dtype=bool)
            # Prefer losing systematic rows, the hard case for the decoder.
            order = np.concatenate([rng.permutation(np.arange(w, n)), rng.permutation(w)])
            received[order[:w]] = True
            units = streaming.recover_units(layout, packets, received)
            assert [units[i] for i in members] == [model.units[ids[i]].data for i in members]
            received[order[w - 1]] = False
            assert not fec.unpack_block(plan, packets, received)[1][run]
            units = streaming.recover_units(layout, packets, received)
            # Without the FEC only units whose rows all arrived come back.
            for i in members:
                whole = _brute_rows(layout, i) <= set(np.flatnonzero(received).tolist())
                assert (units[i] is not None) == whole


def test_partial_runs_give_exactly_the_units_in_received_rows(sgi_container):
    model, manifest = _cut(sgi_container)
    ids, layout, packets = _block(model, manifest, _by_layer(manifest))
    rng = np.random.default_rng(11)
    partial_seen = 0
    for _ in range(40):
        received = rng.random(layout.n_packets) < 0.6
        units = streaming.recover_units(layout, packets, received)
        alive = streaming.surviving_units(layout, received)
        count = int(received.sum())
        got = set(np.flatnonzero(received).tolist())
        for i, data in enumerate(units):
            # Definition: a unit survives iff its run decodes or its rows all arrived.
            w = layout.source_rows[i]
            expect = count >= w or _brute_rows(layout, i) <= got
            assert alive[i] == expect == (data is not None)
            if data is not None:
                assert data == model.units[ids[i]].data
            partial_seen += bool(data is not None and count < w)
    assert partial_seen > 0  # the case of interest happened


def test_lost_tiles_are_concealed_and_a_lost_base_layer_is_reported(sgi_container):
    model, manifest = _cut(sgi_container)
    everything = {u: unit.data for u, unit in enumerate(model.units)}
    full = streaming.decode_units(manifest, everything)
    layer3 = manifest.layer_units(2)
    drop = {int(layer3[3]), int(layer3[7])}  # tile-parts (so tiles) 2 and 6 of layer 3
    partial = streaming.decode_units(
        manifest, {u: d for u, d in everything.items() if u not in drop}
    )
    assert partial.pixels_concealed == 2 * TILE * TILE and partial.slices_concealed == 2
    assert partial.layers_used == 3 and partial.layers_complete == 2 and not partial.exact
    assert not np.array_equal(partial.decoded.vertices, full.decoded.vertices)
    # Concealing beats leaving the decoder's zeros.
    bare = streaming.decode_units(
        manifest, {u: d for u, d in everything.items() if u not in drop}, "none"
    )
    error = {
        name: float(np.abs(p.decoded.vertices - full.decoded.vertices).max())
        for name, p in (("harmonic", partial), ("none", bare))
    }
    assert error["harmonic"] < error["none"]
    # Without layer 2's header it is absent; without layer 1's, there is nothing.
    header2 = int(manifest.layer_units(1)[0])
    no_header = streaming.decode_units(
        manifest, {u: d for u, d in everything.items() if u != header2}
    )
    assert no_header.layers_used == 2 and no_header.slices_concealed == 4
    assert no_header.layers_complete == 1 and no_header.pixels_concealed == 0
    lost = streaming.decode_units(manifest, {u: d for u, d in everything.items() if u != 0})
    assert lost.decoded is None and lost.layers_used == 0
    with pytest.raises(SGIError, match="conceal"):
        streaming.decode_units(manifest, everything, "median")


def test_corrupt_packets_count_as_lost(sgi_container):
    model, manifest = _cut(sgi_container)
    _, layout, packets = _block(model, manifest, _by_layer(manifest))
    n = layout.n_packets
    checksums = fec.packet_checksums(packets)
    received = np.ones(n, dtype=bool)
    damaged = packets.copy()
    bad = [0, 3, 5]
    damaged[bad, 1] ^= 0x40
    marked = fec.mark_corrupt_as_lost(damaged, received, checksums)
    lost = received.copy()
    lost[bad] = False
    assert np.array_equal(marked, lost)
    assert streaming.recover_units(layout, damaged, marked) == streaming.recover_units(
        layout, packets, lost
    )
    # so w - 1 good packets plus corrupt ones never decode the first run
    w = layout.plan.source_rows[0]
    some = np.zeros(n, dtype=bool)
    some[: w + 2] = True
    damaged = packets.copy()
    damaged[:3, 0] ^= 1
    marked = fec.mark_corrupt_as_lost(damaged, some, checksums)
    assert not fec.unpack_block(layout.plan, damaged, marked)[1][0]


def test_manifest_round_trip_and_validation(sgi_container):
    model, manifest = _cut(sgi_container, side_units=True)
    raw = streaming.manifest_document(model.manifest)
    assert raw["version"] == streaming.MANIFEST_VERSION and raw["name"] == "spot"
    # On the wire the keys are letters: the document's, the header's and the mesh's.
    wire_keys = msgpack.unpackb(model.manifest, raw=False)
    assert set(wire_keys) <= set(streaming.MANIFEST_KEYS.values())
    assert set(wire_keys["h"]) <= set(streaming.MANIFEST_HEADER_KEYS.values())
    assert set(wire_keys["h"]["m"]) <= set(streaming.MANIFEST_MESH_KEYS.values())
    assert streaming.pack_manifest(raw) == model.manifest
    assert np.array_equal(manifest.unit_sizes, model.sizes)
    assert manifest.unit_layers.tolist() == [u.layer for u in model.units]
    assert manifest.unit_tiles.tolist() == [u.tile for u in model.units]
    assert manifest.unit_parts.tolist() == [u.part for u in model.units]
    assert manifest.container_version == sgi_container.version

    def mutated(change):
        d = streaming.manifest_document(model.manifest)
        change(d)
        return streaming.pack_manifest(d)

    def mutated_on_the_wire(change):
        d = msgpack.unpackb(model.manifest, raw=False)
        change(d)
        return msgpack.packb(d, use_bin_type=True)

    for change, message in [
        (lambda d: d.update(units=d.pop("u")), "manifest: document key 'units' must be written"),
        (lambda d: d["h"].update(kind="sgi"), "manifest: header key 'kind' must be written 'k'"),
        (lambda d: d["h"]["m"].update(scale=1.0), "manifest: mesh key 'scale' must be written"),
        # A version-3 manifest (long keys): refused by its version, not by a key.
        (lambda d: d.update(version=3), "manifest version 3, this reader knows 4"),
    ]:
        with pytest.raises(ProtocolError, match="^" + re.escape(message)):
            streaming.Manifest.parse(mutated_on_the_wire(change))

    cases = [
        lambda d: d.update(version=streaming.MANIFEST_VERSION + 1),
        lambda d: d.update(version=2),  # side information in the manifest, unprotected
        lambda d: d.update(version=True),
        lambda d: d.update(name=7),
        lambda d: d.update(format=0),
        lambda d: d.update(format=True),
        lambda d: d.pop("header"),
        lambda d: d["header"].update(layers=[]),
        lambda d: d.update(side="faces"),
        lambda d: d["side"].append(["faces", 10]),  # twice
        lambda d: d["side"].append(["layer2", 10]),  # a layer's name
        lambda d: d["side"].append(["uv", -1]),
        lambda d: d["side"].append(["uv", True]),
        lambda d: d["side"].append(["uv"]),
        lambda d: d.setdefault("inline", {}).update(faces=b"x"),  # also a side unit
        lambda d: d.setdefault("inline", {}).update(uv="text"),
        lambda d: d.update(inline=[]),
        lambda d: d["header"]["layers"][0].pop(),  # [w, h, min]
        lambda d: d["header"]["layers"][0].append([]),  # a fifth that is not a map
        lambda d: d["header"]["layers"][0].append({"width": 3}),  # a field twice
        lambda d: d["header"]["layers"].__setitem__(0, None),  # nil, and not grid-only
        lambda d: d["header"]["layers"].__setitem__(1, "64x64"),
        lambda d: d["units"].__setitem__(0, None),  # no base layer
        lambda d: d["units"].pop(),  # a layer without its list
        lambda d: d["units"][0][1].__setitem__(1, 0),  # empty unit
        lambda d: d["units"][0][1].__setitem__(1, True),
        lambda d: d["units"][0].__setitem__(0, [0, 1]),  # tiles for 4 tile-parts
        lambda d: d["units"][0].__setitem__(0, [0, 1, 2, -1]),  # no such tile
        lambda d: d["units"][0].__setitem__(1, []),  # not even a main header
        lambda d: d["units"][0].pop(),
        lambda d: d.update(units="many"),
        lambda d: d.update(units=[]),
    ]
    for change in cases:
        with pytest.raises(ProtocolError):
            streaming.Manifest.parse(mutated(change))
    for junk in (b"", b"\xc1", msgpack.packb([1, 2])):
        with pytest.raises(ProtocolError):
            streaming.Manifest.parse(junk)
    # Seeded fuzz: random single-value mutations parse or raise ProtocolError, nothing else.
    rng = np.random.default_rng(0)
    for _ in range(300):
        d = streaming.manifest_document(model.manifest)
        layer = d["units"][rng.integers(len(d["units"]))]
        if rng.random() < 0.5:
            sizes = layer[1]
            sizes[rng.integers(len(sizes))] = int(rng.integers(-3, 70000))
        else:
            entry = d["side"][rng.integers(len(d["side"]))]
            entry[1] = int(rng.integers(-3, 1 << 30))
        try:
            streaming.Manifest.parse(streaming.pack_manifest(d))
        except ProtocolError:
            pass


def test_block_layout_refuses_what_does_not_fit():
    with pytest.raises(FECError):
        streaming.block_layout([100, 100], [1, 2], 4, 10)  # 100 + 50 columns > 10
    with pytest.raises(FECError):
        streaming.block_layout([10], [5], 4, 10)  # w above N
    with pytest.raises(ProtocolError):
        streaming.block_plan(np.array([5, 5, 5]), [0, 1, 2], ((2, 1),), 4, 10)
    # Two units of one run share columns: ceil(26 / 4) = 7, where one each would take
    # 2 ceil(13 / 4) = 8, which with the last unit's 4 would not fit 11.
    layout = streaming.block_layout([13, 13, 7], [4, 4, 2], 6, 11)
    assert layout.plan.columns == (7, 4) and layout.unit_offsets == (0, 13, 0)
    assert layout.unit_runs == (0, 0, 1) and layout.source_rows == (4, 4, 2)


def test_block_shape_for_a_budget():
    assert streaming.choose_block(3277, packet_size=64) == (51, 64)
    n, m = streaming.choose_block(3277)
    assert n == streaming.DEFAULT_TARGET_PACKETS and n * m <= 3277
    for bad in ({"packet_size": 1}, {"packet_size": 4000}, {"packet_size": 0}):
        with pytest.raises(SGIError):
            streaming.choose_block(3277, **bad)


def test_the_study_and_the_stream_cut_and_lay_out_identically(spot, sgi_container):
    """Table 1 measures the stream's packetization: the same units, manifest and layout."""
    mesh = spot[0]
    model, manifest = _cut(sgi_container)
    source = table1.Source(mesh, sgi_container, False, 1.0, None)
    assert source.payloads == tuple(u.data for u in model.units)
    for name in ("unit_layers", "unit_tiles", "unit_sizes", "unit_parts"):
        assert np.array_equal(getattr(source.manifest, name), getattr(manifest, name))
    assert source.manifest.side == manifest.side and source.manifest.header == manifest.header
    assert source.sizes == tuple(int(manifest.unit_sizes[g].sum()) for g in _by_layer(manifest))
    # The stream's cut is the study's with the side information as units in front.
    stream, stream_manifest = _cut(sgi_container, side_units=True)
    side = stream_manifest.side_units
    assert side.tolist() == list(range(side.size)) and side.size > 0
    assert stream.units[side.size :] == model.units and stream_manifest.side == {}
    # The stream's block for these units and w, rebuilt by a receiver from its runs,
    # is the study's layout, and its packets are the study's packets.
    n, m = 24, 64
    block = streaming.build_block(model, range(len(model.units)), n, m, (0.1, 2.0))
    assert block.packets.shape[0] <= n and block.packets.shape[1] <= m
    # As short as the channel allows (block_packets), as long as the columns used.
    n, m = block.packets.shape
    receiver = streaming.block_plan(manifest.unit_sizes, block.unit_ids, block.runs, n, m)
    study = streaming.block_layout(
        manifest.unit_sizes[list(block.unit_ids)], block.source_rows, n, m
    )
    assert receiver == study
    payloads = [model.units[u].data for u in block.unit_ids]
    np.testing.assert_array_equal(streaming.pack_units(study, payloads), block.packets)
    # and the study's per-group block is this layout with each group's w.
    w, n, m = (10, 20, 30), 40, 300
    ids, layout = source.block(w, n, m)
    assert ids.tolist() == list(range(len(model.units)))
    rows = [w[u.layer] for u in model.units]
    assert layout == streaming.block_layout(model.sizes, rows, n, m)
    assert layout.plan.source_rows == w  # one run per layer


def test_the_stream_sends_side_information_as_units_protected_like_the_base_layer(
    sgi_container,
):
    """Nothing unprotected: side sections ride first in the blocks, the manifest only names them."""
    model, manifest = _cut(sgi_container, side_units=True)
    sides = {s: sgi_container.section(s) for s in streaming.side_section_names(sgi_container)}
    assert set(sides) == {"faces", "removed", "vertex_uv", "removed_values"}
    assert manifest.side == {} and len(model.manifest) < 1200  # one datagram
    assert [n for n, _ in manifest.side_sections] == list(sides)
    ids = manifest.side_units
    assert model.side_bytes == sum(len(b) for b in sides.values()) == manifest.unit_sizes[ids].sum()
    assert manifest.unit_sizes[ids].max() <= streaming.SIDE_UNIT_BYTES
    assert set(manifest.unit_layers[ids].tolist()) == {0}
    everything = {u: unit.data for u, unit in enumerate(model.units)}
    assert manifest.side_data(everything) == sides
    partial = streaming.decode_units(manifest, everything)
    reference = codec.decode_container(sgi_container)
    assert partial.exact and np.array_equal(partial.decoded.vertices, reference.vertices)
    # One side unit lost: nothing decodes, the base layer counts as incomplete.
    for lost in (int(ids[0]), int(ids[-1])):
        rest = {u: d for u, d in everything.items() if u != lost}
        partial = streaming.decode_units(manifest, rest)
        assert partial.decoded is None and partial.layers_complete == 0
        assert partial.slices_concealed == 4 + 4 + 16
        have = np.ones(manifest.n_units, dtype=bool)
        have[lost] = False
        assert streaming.layers_complete(manifest, have) == 0
    # In the stream's blocks the side units come first, with the base layer's protection
    # at least: no more source rows than layer 1's main header where a block holds both
    # (UEP's constraint 1).  A block that cannot keep them all at the loss target leaves
    # the rest (side units first) to the next (issue 18).
    n, m = 64, 1100
    header = int(manifest.layer_units(0)[0])
    for key in ((0.1, 2.0), (0.02, 1.0), (0.3, 4.0)):
        pending, order = list(range(len(model.units))), []
        while pending:
            block = streaming.build_block(model, pending, n, m, key)
            order += block.unit_ids
            rows = dict(zip(block.unit_ids, block.source_rows, strict=True))
            if header in rows:
                side_rows = [rows[int(u)] for u in ids if int(u) in rows]
                assert max(side_rows, default=0) <= rows[header]
                assert all(rows[header] <= rows[u] for u in rows if u > header)
            pending = [u for u in pending if u not in block.unit_ids]
        assert order[: ids.size] == ids.tolist()


@pytest.fixture(scope="module")
def grid_container(spot):
    mesh, param, basis = spot
    prepared = codec.prepare_model(mesh, param, [(64, 64), (64, 64), (128, 128)], basis, EPS)
    enc = codec.encode_model(prepared, 2400, TILE, split=[0.4, 0.25, 0.35])
    return codec.to_container(enc, grid_only=True)


def test_a_grid_only_stream_has_a_one_datagram_manifest_and_decodes_as_the_file(grid_container):
    from sgi.transport import wire

    model, manifest = _cut(grid_container, side_units=True)
    assert model.side_bytes == 0 and manifest.side_units.size == 0
    assert len(model.manifest) <= wire.manifest_chunk_size(wire.DEFAULT_MAX_DATAGRAM)
    # What the decoder does not read stays home; what it reads is the file's.
    header = manifest.header
    # Layer entries travel as [w, h, min, max] and come back as the file's maps.
    raw = streaming.manifest_document(model.manifest)
    assert all(isinstance(e, list) and len(e) == 4 for e in raw["header"]["layers"])
    assert "side" not in raw and "inline" not in raw
    for entry, mine in zip(grid_container.header["layers"], header["layers"], strict=True):
        assert all(mine[k] == entry[k] for k in ("width", "height", "min", "max"))
    for key in streaming.DESCRIPTIVE_KEYS + ("param",):
        assert key not in header
    assert "hash" not in header["mesh"]
    assert header["mesh"]["center"] == grid_container.header["mesh"]["center"]
    # Ranges, centre and scale are float32 values (rounded at encode): 5 bytes each on
    # the wire instead of 9, read back as the file's float64 values exactly.
    floats = [*header["mesh"]["center"], header["mesh"]["scale"]]
    floats += [x for e in grid_container.header["layers"] for k in ("min", "max") for x in e[k]]
    assert all(float(np.float32(x)) == x for x in floats)
    as_float64 = msgpack.packb(msgpack.unpackb(model.manifest, raw=False), use_bin_type=True)
    assert len(as_float64) - len(model.manifest) == 4 * len(floats)
    everything = {u: unit.data for u, unit in enumerate(model.units)}
    partial = streaming.decode_units(manifest, everything)
    reference = codec.decode_container(grid_container)
    assert partial.exact and partial.decoded.grid_only
    assert np.array_equal(partial.decoded.vertices, reference.vertices)
    assert np.array_equal(partial.decoded.faces, reference.faces)
    # The base layer alone is the file decoded to its first layer.
    base = {int(u): everything[int(u)] for u in manifest.layer_units(0)}
    first = streaming.decode_units(manifest, base)
    assert first.layers_complete == 1
    np.testing.assert_array_equal(
        first.decoded.vertices, codec.decode_container(grid_container, 1).vertices
    )
    # A lost tile of layer 3 is concealed on the grid: same grid, other positions.
    lost = int(manifest.layer_units(2)[5])
    concealed = streaming.decode_units(manifest, {u: d for u, d in everything.items() if u != lost})
    assert concealed.pixels_concealed == TILE * TILE and concealed.layers_used == 3
    assert np.array_equal(concealed.decoded.faces, reference.faces)
    moved = np.abs(concealed.decoded.vertices - reference.vertices).max(axis=1)
    assert 0 < np.count_nonzero(moved) <= TILE * TILE + 2


def test_a_block_holds_consecutive_units_only(sgi_container):
    """Data packets name a block's units by the first and a count: a gap ends the block."""
    model, manifest = _cut(sgi_container)
    block = streaming.build_block(model, [1, 2, 3, 4, 6, 7], 8, 400, (0.05, 2.0))
    assert block.unit_ids == (1, 2, 3, 4)
    rest = streaming.build_block(model, [6, 7, 9], 8, 400, (0.05, 2.0))
    assert rest.unit_ids == (6, 7)


@pytest.mark.parametrize("side", ["raw", "draco", "grid"])
def test_compact_files_stream_their_whole_codestreams_and_decode_as_the_file(spot, side):
    """Shared main headers (version 3 files) are cut back into whole codestreams; the
    client rebuilds the compact file, Draco-coded side information included."""
    mesh, param, basis = spot
    prepared = codec.prepare_model(mesh, param, [(64, 64), (64, 64), (128, 128)], basis, EPS)
    if side == "draco":
        prepared = codec.compact_side(prepared)
    enc = codec.encode_model(prepared, 2400, TILE, split=[0.4, 0.25, 0.35])
    container = codec.to_container(enc, grid_only=side == "grid", compact=True)
    assert codec.is_compact(container) and "main_headers" in container.sections
    model, manifest = _cut(container, side_units=True)
    assert "main_headers" not in dict(manifest.side_sections)
    for k, codestream in enumerate(codec.layer_codestreams(container)):
        units = [model.units[u] for u in manifest.layer_units(k)]
        assert jp2k.Codestream.parse(b"".join(u.data for u in units) + b"\xff\xd9").grid
        assert np.array_equal(
            jp2k.decode(b"".join(u.data for u in units) + b"\xff\xd9"), jp2k.decode(codestream)
        )
    everything = {u: unit.data for u, unit in enumerate(model.units)}
    partial = streaming.decode_units(manifest, everything)
    reference = codec.decode_container(container)
    assert partial.exact
    np.testing.assert_array_equal(partial.decoded.vertices, reference.vertices)
    np.testing.assert_array_equal(partial.decoded.faces, reference.faces)
    lost = int(manifest.layer_units(2)[3])
    concealed = streaming.decode_units(manifest, {u: d for u, d in everything.items() if u != lost})
    assert concealed.pixels_concealed == TILE * TILE and concealed.decoded is not None


def test_a_grid_only_layer_not_sent_costs_the_manifest_nothing(spot):
    """The split left layers 2 and 3 empty: nil in the manifest, a placeholder after."""
    mesh, param, basis = spot
    prepared = codec.prepare_model(mesh, param, [(64, 64), (64, 64), (128, 128)], basis, EPS)
    enc = codec.encode_model(prepared, 2400, TILE, split=[1.0, 0.0, 0.0])
    container = codec.to_container(enc, grid_only=True)
    model, manifest = _cut(container, side_units=True)
    raw = streaming.manifest_document(model.manifest)
    assert raw["header"]["layers"][1:] == [None, None] and raw["units"][1:] == [None, None]
    assert manifest.header["layers"][1] == streaming.UNSENT_LAYER
    everything = {u: unit.data for u, unit in enumerate(model.units)}
    partial = streaming.decode_units(manifest, everything)
    assert partial.exact
    np.testing.assert_array_equal(
        partial.decoded.vertices, codec.decode_container(container).vertices
    )


def test_blocks_never_span_a_layer_and_carry_the_whole_model(grid_container):
    # Issue 16: blocks follow layers, so each layer decodes from its own packets.
    model = streaming.StreamableModel.from_container("spot", grid_container)
    cache = streaming.BlockCache(model, 32, 1141)
    pending, blocks = list(range(len(model.units))), []
    for key in [(0.0, 1.0), (0.05, 2.0), (0.2, 2.0)]:
        pending, blocks = list(range(len(model.units))), []
        while pending:
            block = cache.compute(cache.key(pending, key, False))
            blocks.append(block)
            pending = [u for u in pending if u not in block.unit_ids]
        layers = [{model.units[u].layer for u in b.unit_ids} for b in blocks]
        assert all(len(x) == 1 for x in layers)
        assert [min(x) for x in layers] == sorted(min(x) for x in layers)
        assert sorted(u for b in blocks for u in b.unit_ids) == list(range(len(model.units)))
    assert len(blocks) >= model.n_layers


def test_level_protection_raises_w_only_where_decodability_ties():
    channel = GilbertElliott.from_loss_and_burst(0.05, 2.0)
    n = 32
    pmf = channel.loss_pmf(n)
    cdf = np.cumsum(pmf)
    # At w = 1 and 2 of 32 packets a unit is decodable but for ~1e-30: a tie.
    assert streaming.level_protection([1, 2, 2], pmf) == [2, 2, 2]
    assert cdf[n - 1] - cdf[n - 2] <= streaming.PROTECTION_TIE
    # At w = 20 against 28 the difference is real: kept (UEP's choice stands).
    assert cdf[n - 20] - cdf[n - 28] > streaming.PROTECTION_TIE
    assert streaming.level_protection([20, 28], pmf) == [20, 28]
    assert streaming.level_protection([0, 1, 3], pmf) == [0, 3, 3]  # 0 (not sent) stays


def test_a_block_is_as_short_as_the_channel_allows():
    m = 1141
    lossless = GilbertElliott.from_loss_and_burst(0.0, 1.0)
    assert streaming.block_packets(2057, 32, m, lossless) == 2  # no parity at all
    for loss in (0.02, 0.05, 0.2):
        channel = GilbertElliott.from_loss_and_burst(loss, 2.0)
        n = streaming.block_packets(2057, 32, m, channel)
        # The fewest packets of which two arrive but with probability <= 0.5 %.
        two_of = [np.cumsum(channel.loss_pmf(k))[k - 2] for k in (n - 1, n)]
        assert two_of[1] >= 1 - streaming.BLOCK_LOSS_TARGET > two_of[0]
        assert 2 < n < 32
    # A channel no block of 32 is enough for: 32.
    assert streaming.block_packets(30 * m, 32, m, GilbertElliott.from_loss_and_burst(0.2, 2)) == 32


def _credited_brute_force(sizes, gains, deferred, n, m, pmf, base_cap=None):
    """Best ``(value, w)`` of ``sum_i R_i F(N - w_i) + D_s F(N - w_s)`` (``s`` the top
    unit sent) over every prefix and every non-decreasing ``w``, by enumeration; with
    ``base_cap``, ``w_1`` lost with probability at most that (when one such fits)."""
    from itertools import combinations_with_replacement

    cdf = np.cumsum(pmf)
    safe = [w for w in range(1, n + 1) if -(-sizes[0] // w) <= m]
    if base_cap is not None and any(1 - cdf[n - w] <= base_cap + 1e-12 for w in safe):
        safe = [w for w in safe if 1 - cdf[n - w] <= base_cap + 1e-12]
    best, arg = 0.0, ()
    for s in range(1, len(sizes) + 1):
        for w in combinations_with_replacement(range(1, n + 1), s):  # non-decreasing
            if w[0] not in safe or sum(-(-sizes[i] // w[i]) for i in range(s)) > m:
                continue
            value = sum(gains[i] * cdf[n - w[i]] for i in range(s))
            value += deferred[s - 1] * cdf[n - w[-1]]
            if value > best + 1e-12:
                best, arg = value, w
    return best, arg


@pytest.mark.parametrize("seed", range(12))
def test_the_allocation_with_deferred_credit_is_the_brute_force_optimum(seed):
    # uep.allocate_unequal_protection(deferred=D): a block that stops at unit s is
    # worth its expected gain plus D_s F(N - w_s).  Checked against enumeration.
    rng = np.random.default_rng(seed)
    units = int(rng.integers(2, 5))
    n = int(rng.integers(3, 8))
    sizes = rng.integers(1, 30, units).tolist()
    gains = rng.uniform(0.1, 1.0, units).tolist()
    deferred = rng.uniform(0.0, 1.5, units).tolist()
    deferred[-1] = 0.0
    m = int(rng.integers(max(-(-sizes[0] // n), 1), sum(sizes) + 2))
    channel = GilbertElliott.from_loss_and_burst(float(rng.uniform(0.05, 0.4)), 2.0)
    pmf = channel.loss_pmf(n)
    alloc = uep.allocate_unequal_protection(
        sizes, gains, n, packet_size=m, loss_pmf=pmf, max_base_loss=None, deferred=deferred
    )
    sent = [w for w in alloc.source_rows if w]
    value = alloc.expected_gain + (deferred[len(sent) - 1] * alloc.decodable[len(sent) - 1])
    best, _ = _credited_brute_force(sizes, gains, deferred, n, m, pmf)
    assert value == pytest.approx(best, rel=1e-9)
    # No credit: the plain optimum, as before.
    plain = uep.allocate_unequal_protection(
        sizes, gains, n, packet_size=m, loss_pmf=pmf, max_base_loss=None
    )
    assert plain.expected_gain == pytest.approx(
        _credited_brute_force(sizes, gains, [0.0] * units, n, m, pmf)[0], rel=1e-9
    )


def _one_layer_model(sizes):
    """A model of one layer of units of these sizes, gains shared by bytes (as the stream's)."""
    units = tuple(streaming.Unit(0, i, bytes([i % 251]) * s) for i, s in enumerate(sizes))
    gains = np.asarray(sizes, float) / sum(sizes)
    return streaming.StreamableModel("x", units, gains, b"", 1)


def _stream(model, key, equal, most=8, m=100):
    """The first pass's blocks for ``key`` and its expected gain (blocks independent)."""
    pending, blocks, gain = list(range(len(model.units))), [], 0.0
    channel = streaming.channel_of(key)
    while pending:
        block = streaming.build_block(model, pending, most, m, key, equal)
        blocks.append(block)
        pmf = channel.loss_pmf(block.packets.shape[0])
        dec = uep.decodable_probabilities(block.source_rows, pmf)
        gain += float(model.gains[list(block.unit_ids)] @ dec)
        pending = [u for u in pending if u not in block.unit_ids]
    return blocks, gain


@pytest.mark.parametrize("equal", [False, True])
def test_a_block_that_cannot_keep_its_units_at_the_target_defers_some(equal):
    # Issue 18: a header of 10 bytes and eight units of 60 (one layer), blocks of at
    # most 8 packets of 100 bytes, 20 % loss in bursts of 2.  All nine in one block
    # need 5 of its 8 rows, lost with probability 1 - F(3) > 5 % (block_packets cannot
    # meet 0.5 % within 8).  build_block counted a unit it left out as lost although
    # the next block carries it, so it sent all nine there (w up to 6, F(2) = 0.75);
    # the first block should be the optimum that credits what the rest gets later.
    sizes = [10] + [60] * 8
    model = _one_layer_model(sizes)
    key = (0.2, 2.0)
    channel = streaming.channel_of(key)
    pmf8 = channel.loss_pmf(8)
    cdf = np.cumsum(pmf8)
    assert 1 - cdf[8 - 5] > 0.05
    assert not streaming.meets_loss_target(sum(sizes), 8, 100, channel)
    first = streaming.build_block(model, range(9), 8, 100, key, equal)
    assert 0 < len(first.unit_ids) < 9
    # What the rest gets later: a block of its own, as block_packets sizes it.
    later = streaming.deferred_gains(model.sizes, model.gains, 8, 100, channel)
    for i in range(8):
        rest = sum(sizes[i + 1 :])
        n = streaming.block_packets(rest, 8, 100, channel)
        q = np.cumsum(channel.loss_pmf(n))[n - -(-rest // 100)]
        assert later[i] == pytest.approx(q * rest / sum(sizes))
    assert later[-1] == 0.0
    # The first block is the credited optimum, by enumeration.
    if equal:
        # s units at the smallest common w whose columns fit in 100.
        options = []
        for s in range(1, 10):
            w = min(w for w in range(1, 9) if sum(-(-x // w) for x in sizes[:s]) <= 100)
            options.append((cdf[8 - w] * (model.gains[:s].sum() + later[s - 1]), s))
        assert len(first.unit_ids) == max(options)[1]
    else:
        cap = uep.DEFAULT_MAX_BASE_LOSS  # build_block keeps each block's first unit
        _, w = _credited_brute_force(sizes, list(model.gains), list(later), 8, 100, pmf8, cap)
        assert len(first.unit_ids) == len(w)
    # And the whole stream is worth more than the one block that sent all nine.
    blocks, gain = _stream(model, key, equal)
    assert sorted(u for b in blocks for u in b.unit_ids) == list(range(9))
    assert gain > float(model.gains.sum()) * cdf[8 - 5] + 0.05


def test_a_block_that_meets_the_target_defers_nothing():
    # At 2 % loss in blocks of up to 16 packets the six units meet the target in one
    # block (of block_packets' length): a unit left out would cost a block more, so
    # nothing is credited and the block is the plain optimum, all six in it.
    model = _one_layer_model([100] * 6)
    key = (0.02, 2.0)
    channel = streaming.channel_of(key)
    n = streaming.block_packets(600, 16, 100, channel)
    assert n < 16 and streaming.meets_loss_target(600, n, 100, channel)
    for equal in (False, True):
        blocks, _ = _stream(model, key, equal, most=16)
        assert [b.unit_ids for b in blocks] == [tuple(range(6))]
