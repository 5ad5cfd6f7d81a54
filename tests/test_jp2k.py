"""JPEG 2000 layer codec: rate control, an independent reader, slicing, bad input.

Every test writes and reads real codestreams through OpenJPEG (glymur), on a
smooth geometry-like image made from Spot (bench.jp2k_tiles) and on noise.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest

from bench.jp2k_tiles import smooth_geometry_image
from sgi.codec import jp2k
from sgi.codec.jp2k import rate as jp2k_rate
from sgi.codec.quantize import dequantize, quantize
from sgi.errors import CodecError


@pytest.fixture(scope="module")
def smooth(load_shared) -> np.ndarray:
    """``(128, 128, 3) uint16``: Spot's vertices projected on the sphere and blurred."""
    image, _ = quantize(smooth_geometry_image(load_shared("spot").unit_vertices, 128, 2.0))
    return image


@pytest.fixture(scope="module")
def tiled(smooth) -> bytes:
    """A lossy 2-layer codestream of ``smooth`` with 32 x 32 tiles (16 tiles)."""
    return jp2k.encode_lossy(smooth, 6000, tile_size=32, layer_fractions=(0.5, 1.0)).codestream


# --------------------------------------------------------------------------- #
# Lossless and lossy coding


@pytest.mark.parametrize("tile_size", [None, 32])
def test_lossless_round_trip_is_exact_even_on_full_range_noise(tile_size):
    rng = np.random.default_rng(5)
    # 70 x 90 is not a multiple of the tile: partial tiles on two sides.
    noise = rng.integers(0, 65536, size=(70, 90, 3), dtype=np.uint16)
    codestream = jp2k.encode_lossless(noise, tile_size)
    np.testing.assert_array_equal(jp2k.decode(codestream), noise)
    grid = jp2k.Codestream.parse(codestream).grid
    assert (grid.width, grid.height, grid.components) == (90, 70, 3)
    assert grid.depths == ((16, False),) * 3
    assert grid.tile_count == (1 if tile_size is None else 3 * 3)


def test_lossless_through_quantization_meets_the_quantization_bound():
    rng = np.random.default_rng(6)
    image = rng.normal(size=(33, 47, 3)).cumsum(axis=0).cumsum(axis=1)
    quantized, header = quantize(image)
    restored = dequantize(jp2k.decode(jp2k.encode_lossless(quantized, 16)), header)
    span = np.array(header["max"]) - np.array(header["min"])
    assert np.all(np.abs(restored - image).max(axis=(0, 1)) <= span / 65535 / 2 * (1 + 1e-9))


@pytest.mark.parametrize(
    ("tile_size", "fractions", "budgets_bpp"),
    [
        (None, (1.0,), (0.25, 0.5, 1.0)),
        (64, (1.0,), (0.5, 1.0, 2.0)),
        (64, (0.25, 0.5, 1.0), (0.5, 1.0, 2.0)),
        # 32 x 32 tiles cost their headers: 0.5 bpp gives only ~23 dB (bench.jp2k_tiles).
        (32, (1.0,), (1.0, 2.0, 4.0)),
    ],
)
def test_lossy_meets_the_byte_target_and_quality_rises_with_budget(
    smooth, tile_size, fractions, budgets_bpp
):
    flat = jp2k.flat_psnr_uint16(smooth)
    previous = -np.inf
    for bpp in budgets_bpp:
        target = round(bpp * smooth.shape[0] * smooth.shape[1] / 8)
        enc = jp2k.encode_lossy(smooth, target, tile_size, fractions)
        assert abs(len(enc.codestream) / target - 1) <= 0.05
        assert abs(enc.size_error) <= 0.05
        np.testing.assert_array_equal(enc.decoded, jp2k.decode(enc.codestream))
        assert enc.psnr_db == pytest.approx(jp2k.psnr_uint16(smooth, enc.decoded))
        # Far above both the mean image and OpenJPEG's ~13-18 dB collapse.
        assert enc.psnr_db > max(flat + 10, 30)
        assert enc.psnr_db > previous + 2
        previous = enc.psnr_db
        assert jp2k.Codestream.parse(enc.codestream).quality_layers == len(fractions)


def test_quality_layers_decode_progressively(smooth):
    enc = jp2k.encode_lossy(smooth, 3000, 64, (0.25, 0.5, 1.0))
    psnrs = [jp2k.psnr_uint16(smooth, jp2k.decode(enc.codestream, q)) for q in (1, 2, 3)]
    assert psnrs[0] + 3 < psnrs[1] and psnrs[1] + 3 < psnrs[2]
    assert psnrs[2] == pytest.approx(enc.psnr_db)
    np.testing.assert_array_equal(jp2k.decode(enc.codestream, 7), enc.decoded)  # 7 > 3: all
    with pytest.raises(CodecError, match=">= 1"):
        jp2k.decode(enc.codestream, 0)


def test_unreachable_targets_raise_codec_error(smooth):
    # 64 tiles x 3 layers of packet headers do not fit in 0.25 bpp: OpenJPEG's
    # floor is far above the target, and the search says so.
    with pytest.raises(CodecError, match="cannot meet 512 bytes within 5%"):
        jp2k.encode_lossy(smooth, 512, 16, (0.25, 0.5, 1.0))
    with pytest.raises(CodecError, match="not below the raw"):
        jp2k.encode_lossy(smooth, smooth.size * 2, None)
    with pytest.raises(CodecError, match="increase to 1.0"):
        jp2k.encode_lossy(smooth, 2000, None, (0.5, 0.4, 1.0))
    with pytest.raises(CodecError, match="uint16"):
        jp2k.encode_lossless(smooth.astype(np.int32))


def test_openjpegs_silent_collapse_is_caught(smooth):
    # The pitfall as measured: 64 x 64 tiles, SOP/EPH markers, 3 quality layers
    # at about 1 bpp.  The size is within 5 % of the target (it is stuck at
    # 2154 bytes whatever the ratio), yet it decodes at ~13 dB (without the
    # markers: ~49 dB).
    from bench.jp2k_tiles import _raw_encode

    target = 2100
    ratios = [smooth.size * 2 / target / f for f in (0.25, 0.5, 1.0)]
    collapsed = _raw_encode(smooth, ratios, 64, markers=True)
    assert abs(len(collapsed) / target - 1) <= 0.05
    decoded = jp2k.decode(collapsed)
    assert jp2k.psnr_uint16(smooth, decoded) < 15
    with pytest.raises(CodecError, match="collapsed"):
        jp2k.check_plausible(smooth, decoded, 64)
    honest = jp2k.decode(_raw_encode(smooth, ratios, 64, markers=False))
    assert jp2k.check_plausible(smooth, honest, 64) > 45


def test_collapsed_decode_is_rejected(smooth, monkeypatch):
    # Stand in for OpenJPEG's collapse (right size, ~13 dB) with a decode of zeros.
    monkeypatch.setattr(
        jp2k_rate, "decode", lambda codestream, quality_layers=None: np.zeros_like(smooth)
    )
    with pytest.raises(CodecError, match="collapsed"):
        jp2k.encode_lossy(smooth, 2000, None)


# --------------------------------------------------------------------------- #
# An independent decoder


def test_imagecodecs_reads_our_codestreams_pixel_for_pixel(smooth, tiled):
    imagecodecs = pytest.importorskip("imagecodecs")
    lossless = jp2k.encode_lossless(smooth, 32)
    np.testing.assert_array_equal(imagecodecs.jpeg2k_decode(lossless), smooth)
    for codestream in (tiled, jp2k.encode_lossy(smooth, 1500, None).codestream):
        theirs = imagecodecs.jpeg2k_decode(codestream)
        assert theirs.dtype == np.uint16 and theirs.shape == smooth.shape
        # Measured equal (same 9/7 synthesis); the issue allows 1.
        diff = np.abs(theirs.astype(np.int64) - jp2k.decode(codestream))
        assert diff.max() <= 1
    # A spliced codestream with a tile missing is standard enough for it too.
    header, slices = jp2k.split_slices(tiled)
    result = jp2k.splice_slices(header, slices[:3] + slices[4:])
    spliced, missing = result.codestream, result.missing
    theirs = imagecodecs.jpeg2k_decode(spliced)
    assert np.all(theirs[missing] == 0)
    assert np.abs(theirs.astype(np.int64) - jp2k.decode(spliced)).max() <= 1


# --------------------------------------------------------------------------- #
# Parsing, slicing and splicing


def test_parse_round_trips_and_split_splice_of_all_slices_is_identity(tiled, smooth):
    parsed = jp2k.Codestream.parse(tiled)
    assert bytes(parsed) == tiled
    assert parsed.grid.tile_count == 16 and parsed.quality_layers == 2
    assert [p.tile for p in parsed.tile_parts] == list(range(16))
    header, slices = jp2k.split_slices(tiled)
    # Each slice names its own tile: spliced alone, it brings back that tile only.
    alone = [np.flatnonzero(jp2k.splice_slices(header, [s]).tile_parts).tolist() for s in slices]
    assert len(slices) == 16 and alone == [[t] for t in range(16)]
    assert len(header) + sum(map(len, slices)) + 2 == len(tiled)
    rng = np.random.default_rng(7)
    shuffled = [slices[i] for i in rng.permutation(16)]
    result = jp2k.splice_slices(header, shuffled)
    spliced, missing = result.codestream, result.missing
    assert spliced == tiled and not missing.any() and missing.shape == smooth.shape[:2]


def test_dropping_one_slice_zeros_exactly_its_tile(tiled):
    full = jp2k.decode(tiled)
    header, slices = jp2k.split_slices(tiled)
    grid = jp2k.Codestream.parse(tiled).grid
    for drop in range(len(slices)):
        result = jp2k.splice_slices(header, slices[:drop] + slices[drop + 1 :])
        spliced, missing = result.codestream, result.missing
        r0, r1, c0, c1 = grid.tile_bounds(drop)
        expected = np.zeros(full.shape[:2], dtype=bool)
        expected[r0:r1, c0:c1] = True
        np.testing.assert_array_equal(missing, expected)
        decoded = jp2k.decode(spliced)
        assert np.all(decoded[missing] == 0) and np.any(full[missing] != 0)
        # Tiles are coded independently: every other pixel is bit-identical.
        np.testing.assert_array_equal(decoded[~missing], full[~missing])


def test_any_subset_of_slices_decodes_and_layers_still_work(tiled):
    full_1 = jp2k.decode(tiled, 1)
    header, slices = jp2k.split_slices(tiled)
    rng = np.random.default_rng(8)
    for _ in range(4):
        keep = np.flatnonzero(rng.random(len(slices)) < 0.5)
        if keep.size == 0:
            continue
        result = jp2k.splice_slices(header, [slices[i] for i in keep])
        spliced, missing = result.codestream, result.missing
        grid = jp2k.Codestream.parse(spliced).grid
        np.testing.assert_array_equal(missing, grid.missing_mask(keep))
        decoded = jp2k.decode(spliced, 1)
        assert np.all(decoded[missing] == 0)
        np.testing.assert_array_equal(decoded[~missing], full_1[~missing])
    with pytest.raises(CodecError, match="no usable slices"):
        jp2k.splice_slices(header, [])
    # A slice received twice is used once; a different one claiming its place is an error.
    twice = jp2k.splice_slices(header, [slices[2], slices[2]])
    assert twice.codestream == jp2k.splice_slices(header, [slices[2]]).codestream
    assert twice.tile_parts.tolist() == [0, 0, 1] + [0] * 13 and twice.discarded == 0
    forged = bytearray(slices[2])
    forged[-1] ^= 0xFF
    with pytest.raises(CodecError, match="two different slices carry tile 2 tile-part 0"):
        jp2k.splice_slices(header, [slices[2], bytes(forged)])


def test_partial_tiles_mask_matches_the_grid():
    rng = np.random.default_rng(9)
    image = rng.integers(0, 65536, size=(50, 70, 3), dtype=np.uint16)
    header, slices = jp2k.split_slices(jp2k.encode_lossless(image, 32))
    assert len(slices) == 2 * 3
    result = jp2k.splice_slices(header, slices[:5])  # drop the corner tile 5
    spliced, missing = result.codestream, result.missing
    expected = np.zeros((50, 70), dtype=bool)
    expected[32:, 64:] = True
    np.testing.assert_array_equal(missing, expected)
    decoded = jp2k.decode(spliced)
    np.testing.assert_array_equal(decoded[~missing], image[~missing])
    assert np.all(decoded[missing] == 0)


# --------------------------------------------------------------------------- #
# Corrupt input: golden-style variants and a fuzz loop


@pytest.fixture(scope="module")
def small() -> bytes:
    """A small lossless 2 x 2-tile codestream (a few hundred bytes) of a gradient."""
    ramp = np.linspace(0, 65535, 24 * 24 * 3).reshape(24, 24, 3).astype(np.uint16)
    return jp2k.encode_lossless(ramp, 12)


def _sot_offsets(codestream: bytes) -> list[int]:
    parsed = jp2k.Codestream.parse(codestream)
    offsets, offset = [], len(parsed.main_header)
    for part in parsed.tile_parts:
        offsets.append(offset)
        offset += len(part.data)
    return offsets


def test_every_truncation_raises_codec_error(small):
    for end in range(len(small)):
        with pytest.raises(CodecError):
            jp2k.Codestream.parse(small[:end])
    for end in (0, 1, 2, 50, len(small) // 2, len(small) - 2, len(small) - 1):
        with pytest.raises(CodecError):
            jp2k.decode(small[:end])


def _patched(data: bytes, offset: int, fmt: str, value: int) -> bytes:
    out = bytearray(data)
    struct.pack_into(fmt, out, offset, value)
    return bytes(out)


def test_invalid_variants_raise_their_message(small):
    sot = _sot_offsets(small)
    assert len(sot) == 4
    siz = 2  # SIZ follows SOC
    after_siz = siz + 2 + struct.unpack_from(">H", small, siz + 2)[0]
    cases = {
        "no SOC": small[2:],
        "not SIZ": _patched(small, siz, ">H", 0xFF64),
        "does not match": _patched(small, siz + 38, ">H", 4),  # Csiz
        "empty image": _patched(small, siz + 6, ">I", 0),  # Xsiz
        "has length 11": _patched(small, sot[1] + 2, ">H", 11),  # Lsot
        "tile 4 of 4": _patched(small, sot[1] + 4, ">H", 4),  # Isot
        "claims": _patched(small, sot[1] + 6, ">I", 1 << 30),  # Psot
        "tile-part 1 where 0": _patched(small, sot[0] + 10, ">H", 0x0102),  # TPsot 1 of 2
        "tile-part 1 of 1": _patched(small, sot[0] + 10, ">B", 1),  # TPsot 1 of TNsot 1
        "after the EOC": small + b"\x00",
        "expected SOT or EOC": small[:-2] + b"\xff\x64",
        "PPM": small[:after_siz] + b"\xff\x60\x00\x03\x00" + small[after_siz:],
    }
    for message, data in cases.items():
        with pytest.raises(CodecError, match=message):
            jp2k.Codestream.parse(data)
        with pytest.raises(CodecError):
            jp2k.decode(data)
    header, slices = jp2k.split_slices(small)
    with pytest.raises(CodecError, match="whole tile-parts: no SOT at byte 0"):
        jp2k.splice_slices(header, [b"\xff\x93" + slices[0]])
    with pytest.raises(CodecError, match="whole tile-parts"):
        jp2k.splice_slices(header, [slices[0] + b"\x00"])
    with pytest.raises(CodecError, match="claims"):
        jp2k.splice_slices(header, [slices[0][:-1]])
    with pytest.raises(CodecError, match="SOT inside a main header"):
        jp2k.splice_slices(header + slices[1], [slices[0]])


def test_psot_zero_last_tile_part_is_read_to_eoc(small):
    sot = _sot_offsets(small)
    open_ended = _patched(small, sot[-1] + 6, ">I", 0)
    assert bytes(jp2k.Codestream.parse(open_ended)) == small
    np.testing.assert_array_equal(jp2k.decode(open_ended), jp2k.decode(small))
    with pytest.raises(CodecError, match="lacks EOC"):
        jp2k.Codestream.parse(open_ended[:-2])


def test_fuzz_parses_or_raises_codec_error(small, tiled):
    rng = np.random.default_rng(10)
    outcomes = {"parsed": 0, "error": 0}
    for _ in range(400):
        data = bytearray(small)
        for position in rng.integers(0, len(data), size=rng.integers(1, 5)):
            data[position] = rng.integers(0, 256)
        if rng.random() < 0.3:
            data = data[: rng.integers(0, len(data))]
        try:
            jp2k.Codestream.parse(bytes(data))
            outcomes["parsed"] += 1
        except CodecError:
            outcomes["error"] += 1
    assert outcomes["parsed"] > 20 and outcomes["error"] > 20
    # Decoding corrupt but parseable streams through OpenJPEG: an image or CodecError.
    header, slices = jp2k.split_slices(tiled)
    for _ in range(30):
        piece = bytearray(slices[rng.integers(len(slices))])
        for position in rng.integers(14, len(piece), size=3):  # keep the SOT intact
            piece[position] = rng.integers(0, 256)
        try:
            spliced = jp2k.splice_slices(header, [bytes(piece)]).codestream
            decoded = jp2k.decode(spliced)
            assert decoded.shape == (128, 128, 3) and decoded.dtype == np.uint16
        except CodecError:
            pass


def _tile_psnrs(encoding: jp2k.LossyEncoding, image: np.ndarray) -> np.ndarray:
    grid = jp2k.Codestream.parse(encoding.codestream).grid
    labels = grid.tile_index_map().ravel()
    sse = ((encoding.decoded.astype(np.float64) - image) ** 2).sum(axis=2).ravel()
    mse = np.bincount(labels, sse) / (np.bincount(labels) * 3)
    return 10 * np.log10(65535.0**2 / mse)


@pytest.mark.parametrize("bpp", [1.0, 2.0])
def test_rate_across_tiles_beats_openjpegs_equal_share_at_no_more_bytes(smooth, bpp):
    imagecodecs = pytest.importorskip("imagecodecs")
    target = round(bpp * smooth.shape[0] * smooth.shape[1] / 8)
    uniform = jp2k.encode_lossy(smooth, target, 32, allocation="uniform")
    across = jp2k.encode_lossy(smooth, target, 32)
    assert uniform.allocation == "uniform" and across.allocation == "tiles"
    assert len(across.codestream) <= max(target, len(uniform.codestream))
    assert abs(across.size_error) <= 0.05
    # Measured +0.6 dB (1 bpp) and +0.5 dB (2 bpp) on this image.
    assert across.psnr_db > uniform.psnr_db + 0.3
    # Bytes move from flat tiles to detailed ones, so tile qualities even out
    # (per-tile PSNR spread 4.7 -> 2.7 dB and 4.7 -> 2.2 dB measured).
    assert _tile_psnrs(across, smooth).std() < 0.8 * _tile_psnrs(uniform, smooth).std()
    assert np.ptp(np.log2(across.tile_cratios)) >= 0.5
    # Tile-parts from different encodes under one main header: still standard.
    np.testing.assert_array_equal(imagecodecs.jpeg2k_decode(across.codestream), across.decoded)


def test_layer_tile_parts_make_tile_layer_slices(smooth):
    enc = jp2k.encode_lossy(smooth, 3000, 64, (0.25, 0.5, 1.0), layer_tile_parts=True)
    assert abs(enc.size_error) <= 0.05
    parsed = jp2k.Codestream.parse(enc.codestream)
    assert [(p.tile, p.part, p.parts) for p in parsed.tile_parts] == [
        (t, k, 3) for t in range(4) for k in range(3)
    ]
    header, slices = jp2k.split_slices(enc.codestream, per_tile_part=True)
    assert len(slices) == 12
    by_layers = {q: jp2k.decode(enc.codestream, q) for q in (1, 2, 3)}
    labels = parsed.grid.tile_index_map()
    # Tile t keeps its first q_t layers (TNsot still says 3): each tile decodes
    # exactly as the whole codestream decoded at q_t layers.
    layers_kept = [1, 3, 2, 0]
    subset = [slices[3 * t + k] for t, q in enumerate(layers_kept) for k in range(q)]
    result = jp2k.splice_slices(header, subset[::-1])
    assert result.tile_parts.tolist() == layers_kept and result.discarded == 0
    np.testing.assert_array_equal(result.missing, labels == 3)
    decoded = jp2k.decode(result.codestream)
    for tile, q in enumerate(layers_kept):
        here = labels == tile
        expected = by_layers[q][here] if q else 0
        np.testing.assert_array_equal(decoded[here], expected)
    # A gap (layer 2 of tile 0 lost, layer 3 received) cannot be decoded past:
    # OpenJPEG fails on it, so splicing keeps layer 1 and discards layer 3.
    raw_gap = header + b"".join(s for i, s in enumerate(slices) if i != 1) + b"\xff\xd9"
    with pytest.raises(CodecError, match="tile 0: tile-part 2 where 1 was expected"):
        jp2k.decode(raw_gap)
    gap = jp2k.splice_slices(header, [s for i, s in enumerate(slices) if i != 1])
    assert gap.tile_parts.tolist() == [1, 3, 3, 3] and gap.discarded == 1
    decoded = jp2k.decode(gap.codestream)
    np.testing.assert_array_equal(decoded[labels == 0], by_layers[1][labels == 0])
    np.testing.assert_array_equal(decoded[labels != 0], by_layers[3][labels != 0])
    imagecodecs = pytest.importorskip("imagecodecs")
    np.testing.assert_array_equal(imagecodecs.jpeg2k_decode(gap.codestream), decoded)
