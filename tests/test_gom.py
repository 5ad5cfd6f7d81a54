"""GOM packetization (issue 5): units of slices in a PET block, recovery, decoding."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from sgi.codec import jp2k
from sgi.codec import model as codec
from sgi.codec.param import parameterize
from sgi.codec.spectrum import manifold_harmonics
from sgi.errors import GOMError, SGIError
from sgi.transport import gom, uep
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


def _block(units, n=40, loss=0.1):
    """UEP-protected block for these units with made-up decreasing gains."""
    gains = [1.0 / (i + 1) for i in range(len(units.sizes))]
    m = -(-sum(units.sizes) // (n // 2)) + len(units.sizes)  # room for about 50 % parity
    alloc = uep.allocate_unequal_protection(
        units.sizes, gains, n, packet_size=m, channel=GilbertElliott.from_loss_and_burst(loss, 2)
    )
    assert all(alloc.source_rows), alloc
    return gom.packetize(units, alloc.source_rows, n, m)


def _original_pieces(units):
    return {
        (i, j): units.piece_bytes(i, j)
        for i, unit in enumerate(units.slice_map.units)
        for j in range(len(unit))
    }


def test_units_cover_the_codestreams(sgi_container, gi_container):
    units = gom.gom_units(sgi_container)
    assert len(units.sizes) == 3
    for k, unit in enumerate(units.slice_map.units):
        codestream = sgi_container.section(f"layer{k + 1}")
        header, slices = jp2k.split_slices(codestream)
        assert unit[0].is_header and units.piece_bytes(k, 0) == gom.strip_comments(header)
        assert [units.piece_bytes(k, j) for j in range(1, len(unit))] == slices
        # header + slices + EOC is the codestream (OpenJPEG writes no TLM here),
        # less OpenJPEG's 39-byte comment
        assert b"OpenJPEG" in header and len(header) - len(gom.strip_comments(header)) == 39
        assert len(units.payloads[k]) == len(codestream) - 2 - 39
    tiles = [len(u) - 1 for u in units.slice_map.units]
    assert tiles == [4, 4, 16]
    q = gom.gom_units(gi_container, by_quality_layer=True)
    assert len(q.sizes) == 3 and sum(q.sizes) == len(gi_container.section("layer1")) - 2 - 39
    assert [p.part for p in q.slice_map.units[2]] == [2] * 16
    with pytest.raises(GOMError, match="layer_tile_parts"):
        pixels = jp2k.decode(gi_container.section("layer1"))
        codestream = jp2k.encode_with_cratios(pixels, [200, 100], TILE)
        bad = codec.Container(gi_container.header, {**gi_container.sections, "layer1": codestream})
        gom.gom_units(bad, by_quality_layer=True)


@pytest.mark.parametrize("which", ["sgi", "gi"])
def test_no_loss_decodes_exactly_as_the_unprotected_codec(which, sgi_container, gi_container):
    container = sgi_container if which == "sgi" else gi_container
    units = gom.gom_units(container, by_quality_layer=which == "gi")
    block = _block(units)
    manifest = msgpack.unpackb(msgpack.packb(block.manifest()))
    received = np.ones(block.plan.n_packets, dtype=bool)
    recovered = gom.recover_layers(manifest, block.packets, received)
    assert recovered.units_complete.all() and all(im.complete for im in recovered.images)
    model = gom.decode_recovered(gom.side_container(container), recovered)
    reference = codec.decode_container(container)
    assert np.array_equal(model.decoded.vertices, reference.vertices)
    assert model.missing_pixels == (0,) * len(recovered.images)


def test_any_w_packets_recover_a_unit_and_w_minus_1_do_not(sgi_container):
    units = gom.gom_units(sgi_container)
    block = _block(units)
    original = _original_pieces(units)
    n = block.plan.n_packets
    rng = np.random.default_rng(5)
    for i, w in enumerate(block.plan.source_rows):
        for _ in range(4):
            received = np.zeros(n, dtype=bool)
            # Prefer losing systematic rows, the hard case for the decoder.
            order = np.concatenate([rng.permutation(np.arange(w, n)), rng.permutation(w)])
            received[order[:w]] = True
            rec = gom.recover_layers(block.manifest(), block.packets, received)
            assert rec.units_complete[i]
            assert rec.images[i].complete
            assert rec.images[i].slices == tuple(
                original[i, j] for j in range(1, len(units.slice_map.units[i]))
            )
            received[order[w - 1]] = False
            rec = gom.recover_layers(block.manifest(), block.packets, received)
            assert not rec.units_complete[i]


def test_partial_units_give_exactly_the_slices_in_received_rows(sgi_container):
    units = gom.gom_units(sgi_container)
    block = _block(units)
    plan = block.plan
    original = _original_pieces(units)
    rng = np.random.default_rng(11)
    for _ in range(20):
        received = rng.random(plan.n_packets) < 0.6
        rec = gom.recover_layers(block.manifest(), block.packets, received)
        complete, key = gom.surviving_pieces(block.manifest(), received)
        assert np.array_equal(rec.units_complete, complete)
        # Definition: a piece of an incomplete unit survives iff its rows all arrived.
        for i, unit in enumerate(units.slice_map.units):
            cols = plan.columns[i]
            for j, piece in enumerate(unit):
                rows = range(piece.offset // cols, (piece.offset + piece.length - 1) // cols + 1)
                expect = complete[i] or all(received[r] for r in rows)
                assert ((i, j) in key) == expect
        # The bytes the packets gave are the sender's, and the shortcut agrees.
        shortcut = gom.recovered_from_units(units, key)
        assert rec.images == shortcut.images
        for k, image in enumerate(rec.images):
            sent = {original[i, j] for (i, j) in key if units.slice_map.units[i][j].image == k}
            assert set(image.slices) | ({image.header} - {None}) == sent


def test_lost_slices_are_concealed_and_a_lost_base_layer_is_reported(sgi_container):
    units = gom.gom_units(sgi_container)
    side = gom.side_container(sgi_container)
    everything = frozenset(_original_pieces(units))
    full = gom.decode_recovered(side, gom.recovered_from_units(units, everything))
    drop = frozenset(x for x in everything if not (x[0] == 2 and x[1] in (3, 7)))
    partial = gom.decode_recovered(side, gom.recovered_from_units(units, drop))
    assert partial.missing_pixels == (0, 0, 2 * TILE * TILE)
    assert partial.present == (True, True, True)
    assert not np.array_equal(partial.decoded.vertices, full.decoded.vertices)
    # Without layer 2's header it is absent; without layer 1's, there is nothing.
    no_header = gom.recovered_from_units(units, everything - {(1, 0)})
    assert gom.decode_recovered(side, no_header).present == (True, False, True)
    lost = gom.recovered_from_units(units, everything - {(0, 0)})
    assert lost.first_layer_lost
    with pytest.raises(GOMError, match="first layer"):
        gom.decode_recovered(side, lost)


def test_corrupt_packets_count_as_lost(sgi_container):
    units = gom.gom_units(sgi_container)
    block = _block(units)
    n = block.plan.n_packets
    received = np.ones(n, dtype=bool)
    damaged = block.packets.copy()
    bad = [0, 3, 5]
    damaged[bad, 1] ^= 0x40
    rec = gom.recover_layers(block.manifest(), damaged, received)
    lost = received.copy()
    lost[bad] = False
    assert rec.key == gom.surviving_pieces(block.manifest(), lost)[1]
    assert rec.images == gom.recover_layers(block.manifest(), block.packets, lost).images
    # so w_i - 1 good packets plus corrupt ones never decode unit i
    w = block.plan.source_rows[0]
    some = np.zeros(n, dtype=bool)
    some[: w + 2] = True
    damaged = block.packets.copy()
    damaged[:3, 0] ^= 1
    assert not gom.recover_layers(block.manifest(), damaged, some).units_complete[0]


def test_manifest_round_trip_and_validation(sgi_container):
    block = _block(gom.gom_units(sgi_container))
    data = block.manifest()
    again = gom.Manifest.from_dict(msgpack.unpackb(msgpack.packb(data)))
    assert again.to_dict() == data
    assert again.plan == block.plan

    def mutated(change):
        d = msgpack.unpackb(msgpack.packb(data))
        change(d)
        return d

    cases = [
        lambda d: d.update(version=2),
        lambda d: d.update(n_packets=300),
        lambda d: d.update(packet_size=0),
        lambda d: d.update(images=0),
        lambda d: d["units"][0].update(source_rows=d["n_packets"] + 1),
        lambda d: d["units"][0]["pieces"][1].__setitem__(3, 5),  # overlapping pieces
        lambda d: d["units"][1]["pieces"][0].__setitem__(0, 9),  # no such image
        lambda d: d["units"][0]["pieces"].__setitem__(1, [0, 0, 0, 0]),
        lambda d: d["units"][0].update(pieces=[]),
        lambda d: d["units"][2].update(source_rows=1),  # cannot fit the packets
        lambda d: d.update(checksums=b"\0" * 3),
        lambda d: d.update(units="many"),
        lambda d: d["units"][0].update(source_rows=True),
    ]
    for change in cases:
        with pytest.raises(GOMError):
            gom.Manifest.from_dict(mutated(change))
    with pytest.raises(GOMError):
        gom.Manifest.from_dict([1, 2])
    # Seeded fuzz: random single-value mutations parse or raise GOMError, nothing else.
    rng = np.random.default_rng(0)
    for _ in range(300):
        d = msgpack.unpackb(msgpack.packb(data))
        unit = d["units"][rng.integers(len(d["units"]))]
        piece = unit["pieces"][rng.integers(len(unit["pieces"]))]
        piece[rng.integers(5)] = int(rng.integers(-3, 70000))
        try:
            gom.Manifest.from_dict(d)
        except GOMError:
            pass
    with pytest.raises(GOMError):
        gom.recover_layers(data, block.packets[:-1], np.ones(block.plan.n_packets, bool))


def test_block_shape_for_a_budget():
    assert gom.choose_block(3277, packet_size=64) == (51, 64)
    n, m = gom.choose_block(3277)
    assert n == gom.DEFAULT_TARGET_PACKETS and n * m <= 3277
    for bad in ({"packet_size": 1}, {"packet_size": 4000}, {"packet_size": 0}):
        with pytest.raises(SGIError):
            gom.choose_block(3277, **bad)
