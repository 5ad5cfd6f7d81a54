"""Issue 14: the layers' ranges and the mesh's centre and scale are float32 values.

Rounded when they are made (the quantizer's range outward, the normalization's
centre to the nearest, its scale down), so the header and the manifest write
them in 5 bytes instead of 9 and every reader gets back exactly the values the
encoder used.
"""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from sgi.codec.container import Container
from sgi.codec.mesh import CENTER_SHIFT, Normalization
from sgi.codec.quantize import (
    RANGE_WIDENING,
    channel_range,
    dequantize_values,
    float32_outward,
    quantize_values,
)
from sgi.records import pack_map, pack_map_compact, unpack_map


def _f32(x) -> bool:
    return bool(np.all(np.asarray(x, np.float64).astype(np.float32).astype(np.float64) == x))


def test_pack_map_compact_writes_float32_where_exact_and_reads_back_the_same():
    value = {
        "exact": [0.0, -0.5, 0.25, 2.0**100, float("inf"), -0.0],
        "not": [0.1, 1e300, 1 / 3],
        "other": {"b": b"\x00\x01", "s": "text", "i": -3, "n": None, "t": True, "l": (1, 2)},
    }
    compact = pack_map_compact(value)
    back = unpack_map(compact, ValueError, "test")
    assert back["exact"] == value["exact"] and back["not"] == value["not"]
    assert np.signbit(back["exact"][-1])
    # Six floats in 5 bytes instead of 9; the rest as pack_map writes it.
    assert len(pack_map(value)) - len(compact) == 6 * 4
    plain = {"b": b"\x00", "s": "x", "i": [1, 2, {"k": None}]}
    assert pack_map_compact(plain) == pack_map(plain)
    # NaN stays float64 (it is not equal to itself, so not "exact").
    assert len(pack_map_compact({"x": float("nan")})) == len(pack_map({"x": float("nan")}))


def test_float32_outward_contains_the_range_within_one_float32_step():
    rng = np.random.default_rng(14)
    for scale in (1e-6, 0.03, 1.0, 1e4):
        values = rng.normal(size=(500, 3)) * scale + rng.normal(size=3)
        low, high = channel_range(values)
        exact_low, exact_high = values.min(axis=0), values.max(axis=0)
        assert np.all(low <= exact_low) and np.all(high >= exact_high)
        # At most one float32 step (of the value's magnitude) outward, and at most
        # RANGE_WIDENING of the span: else the channel keeps its float64 range.
        step = np.spacing(np.abs(np.stack([exact_low, exact_high])).astype(np.float32))
        assert np.all(exact_low - low <= step[0]) and np.all(high - exact_high <= step[1])
        widening = (exact_low - low) + (high - exact_high)
        assert np.all(widening <= RANGE_WIDENING * (exact_high - exact_low))
        for c in range(3):
            rounded = _f32(low[c]) and _f32(high[c])
            assert rounded or (low[c] == exact_low[c] and high[c] == exact_high[c])
            # Rounded whenever one float32 step each side stays within the allowance.
            if step[:, c].sum() <= RANGE_WIDENING * (exact_high[c] - exact_low[c]):
                assert rounded
        # Quantized over that range, the values come back within half a step.
        q = quantize_values(values, low, high)
        err = np.abs(dequantize_values(q, low, high) - values)
        assert np.all(err <= (high - low) / 65535 / 2 * (1 + 1e-9))
    # A constant channel keeps its value (and comes back exact); float32 values stay.
    low, high = float32_outward(np.array([0.1, 0.5]), np.array([0.1, 0.75]))
    assert low.tolist() == [0.1, 0.5] and high.tolist() == [0.1, 0.75]
    # Beyond float32's range: the float64 value.
    low, high = float32_outward(np.array([-1e300]), np.array([1e300]))
    assert low.tolist() == [-1e300] and high.tolist() == [1e300]


@pytest.mark.parametrize("offset", [0.0, 7.3, -1234.567, 1e5, 1e7])
def test_normalization_is_float32_and_keeps_the_box_in_the_unit_cube(offset):
    rng = np.random.default_rng(3)
    vertices = rng.normal(size=(300, 3)) * [1.0, 2.5, 0.3] + offset
    n = Normalization.of(vertices)
    assert _f32(n.scale)
    # The centre is float32 unless that would move the box by more than 2^-20 of it
    # (a small mesh far from the origin keeps its float64 centre).
    center = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    extent = (vertices.max(axis=0) - vertices.min(axis=0)).max()
    shift = np.abs(center.astype(np.float32) - center).max()
    assert _f32(n.center) == (shift <= CENTER_SHIFT * extent)
    if offset in (0.0, 7.3):
        assert _f32(n.center)
    if offset == 1e7:
        assert not _f32(n.center)
    unit = n.to_unit(vertices)
    assert unit.min() >= 0.0 and unit.max() <= 1.0
    extent = unit.max(axis=0) - unit.min(axis=0)
    assert extent.max() == pytest.approx(1.0, rel=4e-6)
    np.testing.assert_allclose(n.from_unit(unit), vertices, rtol=0, atol=1e-9 * (1 + abs(offset)))


def test_a_header_of_float32_values_costs_four_bytes_less_a_value():
    low, high = channel_range(np.random.default_rng(1).normal(size=(50, 3)))
    header = {"layers": [{"min": low.tolist(), "max": high.tolist()}], "mesh": {"scale": 0.5}}
    data = bytes(Container(header, {"layer1": b"x"}, 3))
    parsed = Container.parse(data)
    assert parsed.header == header  # the same float64 values
    table = {**header, "sections": [["layer1", 1, 0]]}
    as_float64 = len(msgpack.packb(table, use_bin_type=True))
    assert as_float64 - len(pack_map_compact(table)) == 7 * 4
    assert bytes(parsed) == data
