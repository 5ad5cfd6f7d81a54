"""The one 16-bit quantizer (sgi.codec.quantize): its bound, its edge cases, and that the
geometry image and the layers quantize through it bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from sgi.codec.geometry_image import GeometryImage
from sgi.codec.layers import quantize_layer
from sgi.codec.quantize import (
    QUANT_MAX,
    dequantize,
    dequantize_values,
    quantize,
    quantize_values,
)
from sgi.errors import CodecError, SGIError


def test_quantize_round_trip_within_half_a_step_per_channel():
    rng = np.random.default_rng(4)
    image = rng.normal(size=(40, 50, 3)) * np.array([1e-4, 2.0, 300.0]) + np.array([0.5, -1, 7])
    quantized, header = quantize(image)
    assert quantized.dtype == np.uint16 and quantized.shape == image.shape
    assert quantized.min(axis=(0, 1)).tolist() == [0, 0, 0]
    assert quantized.max(axis=(0, 1)).tolist() == [65535] * 3
    span = np.array(header["max"]) - np.array(header["min"])
    error = np.abs(dequantize(quantized, header) - image).max(axis=(0, 1))
    assert np.all(error <= span / 65535 / 2 * (1 + 1e-9))
    # And the bound is tight: rounding really uses about half a step somewhere.
    assert np.all(error >= 0.45 * span / 65535)


def test_quantize_constant_channel_and_bad_input():
    image = np.zeros((4, 5, 3))
    image[..., 1] = 2.5
    image[..., 2] = np.arange(20).reshape(4, 5)
    quantized, header = quantize(image)
    assert np.all(quantized[..., :2] == 0)
    restored = dequantize(quantized, header)
    np.testing.assert_array_equal(restored[..., :2], image[..., :2])  # constants are exact
    assert np.abs(restored[..., 2] - image[..., 2]).max() <= 19 / 65535 / 2
    bad = image.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(CodecError, match="NaN"):
        quantize(bad)
    with pytest.raises(CodecError, match="ranges"):
        dequantize(quantized, {"min": [0, 0], "max": [1, 1]})
    with pytest.raises(CodecError, match="header"):
        dequantize(quantized, {"low": [0, 0, 0]})
    assert issubclass(CodecError, SGIError)


def test_quantize_values_is_the_formula_of_the_docstring():
    rng = np.random.default_rng(8)
    low, high = np.array([-1.0, 0.0, 5.0]), np.array([1.0, 1e-3, 5.0])
    values = rng.uniform(low - 0.1, high + 0.1, size=(200, 3))
    q = quantize_values(values, low, high)
    for k in range(3):
        span = high[k] - low[k]
        for x, got in zip(values[:, k], q[:, k], strict=True):
            want = 0 if span == 0 else min(max(round((x - low[k]) * QUANT_MAX / span), 0), 65535)
            assert got == want
    np.testing.assert_array_equal(
        dequantize_values(q, low, high), low + q * ((high - low) / QUANT_MAX)
    )


def test_geometry_image_and_layers_quantize_through_the_same_function():
    rng = np.random.default_rng(9)
    image = rng.normal(size=(6, 8, 3)) * [1.0, 3.0, 0.01]
    removed = rng.normal(size=(5, 3)) * 4.0  # wider than the image: it sets the range
    layer = quantize_layer(image, removed)
    gi = GeometryImage.quantize(image, layer.low, layer.high)
    np.testing.assert_array_equal(gi.pixels, layer.pixels)
    np.testing.assert_array_equal(gi.quantize_points(removed), layer.removed_values())
    np.testing.assert_array_equal(gi.positions(), layer.image())
    q, header = quantize(image)
    np.testing.assert_array_equal(GeometryImage.quantize(image).pixels, q)
    np.testing.assert_array_equal(GeometryImage.quantize(image).positions(), dequantize(q, header))
