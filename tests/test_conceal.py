"""Concealment of lost slices (issue 5): harmonic inpainting on the periodic image."""

from __future__ import annotations

import numpy as np
import pytest

from sgi.codec.conceal import conceal_layer, grid_neighbours, harmonic_fill
from sgi.errors import ConcealmentError


def _seam_hole(h: int, w: int) -> np.ndarray:
    """A hole across the periodic seam (last and first columns), clear of the cut rows."""
    missing = np.zeros((h, w), dtype=bool)
    missing[4 : h - 5, w - 7 :] = True
    missing[4 : h - 5, :6] = True
    return missing


def test_reproduces_discrete_harmonic_data_across_the_seam():
    h, w = 24, 32
    i, j = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    theta = 2 * np.pi * 2 / w
    alpha = np.arccosh(2 - np.cos(theta))  # cosh(alpha) + cos(theta) = 2: discrete harmonic
    wave = np.cos(theta * j) * np.cosh(alpha * (i - h / 2)) / np.cosh(alpha * h / 2)
    exact = np.stack([1.5 + 0.25 * i, wave, 3.0 - 0.1 * i + 2.0 * wave], axis=-1)
    missing = _seam_hole(h, w)
    damaged = exact.copy()
    damaged[missing] = 0.0
    filled = harmonic_fill(damaged, missing)
    np.testing.assert_allclose(filled, exact, atol=1e-10)
    assert np.array_equal(filled[~missing], exact[~missing])


def test_moving_the_seam_changes_nothing():
    # Periodic in u: rolling the columns of any data and hole rolls the fill.
    rng = np.random.default_rng(3)
    h, w = 20, 28
    data = rng.normal(size=(h, w, 2))
    missing = _seam_hole(h, w)
    missing[0, 10:14] = True  # also on a cut row, where the stencil is one-sided
    filled = harmonic_fill(data, missing)
    for shift in (1, 7, w // 2):
        rolled = harmonic_fill(np.roll(data, shift, axis=1), np.roll(missing, shift, axis=1))
        np.testing.assert_allclose(np.roll(rolled, -shift, axis=1), filled, atol=1e-12)


def test_concealment_strictly_reduces_the_error_on_a_smooth_layer(load_shared):
    from sgi.codec.geometry_image import resample
    from sgi.codec.param import parameterize

    mesh = load_shared("spot")
    param = parameterize(mesh.unit_vertices, mesh.faces)
    image = resample(param, mesh.unit_vertices[param.cut.kept], 64, 64)
    missing = np.zeros((64, 64), dtype=bool)
    missing[32:, 48:] = True  # one 32-pixel tile of a tile grid, decoded as the minimum
    missing[:32, 16:32] = True
    decoded = image.copy()
    decoded[missing] = image.reshape(-1, 3).min(axis=0)
    error = {
        method: float(np.sqrt(np.mean((conceal_layer(decoded, missing, method) - image) ** 2)))
        for method in ("none", "zero", "harmonic")
    }
    assert error["harmonic"] < 0.5 * error["none"]
    assert error["harmonic"] < 0.5 * error["zero"]
    # and it never touches a known pixel
    filled = conceal_layer(decoded, missing, "harmonic")
    assert np.array_equal(filled[~missing], image[~missing])


def test_edges_and_degenerate_masks():
    a, b = grid_neighbours(3, 4)
    assert len(a) == 3 * 4 + 2 * 4  # periodic rows of 4, 2 vertical rows of edges
    image = np.arange(12.0).reshape(3, 4)
    assert np.array_equal(harmonic_fill(image, np.zeros((3, 4), bool)), image)
    with pytest.raises(ConcealmentError):
        harmonic_fill(image, np.ones((3, 4), bool))
    with pytest.raises(ConcealmentError):
        conceal_layer(image, np.zeros((3, 4), bool), "median")
    one = np.zeros((3, 4), bool)
    one[1, 2] = True
    # A single missing pixel is the mean of its four neighbours.
    assert harmonic_fill(image, one)[1, 2] == pytest.approx((5 + 7 + 2 + 10) / 4)


def test_huge_but_finite_values_fill_without_overflow():
    """Regression (issue 15): a manifest's huge layer ranges gave an overflow in the stencil sums.

    The fill is a weighted mean of the known pixels (the discrete maximum
    principle), so it is finite and inside their range whatever their size.
    """
    h, w = 6, 8
    rng = np.random.default_rng(5)
    image = rng.uniform(-1.0, 1.0, size=(h, w, 3)) * np.array([1.7e308, 1e-300, 1.0])
    image[0, :, 0] = 1.7e308
    image[-1, :, 0] = -1.7e308
    missing = np.zeros((h, w), bool)
    missing[2:4, 3:6] = True
    with np.errstate(all="raise"):
        filled = harmonic_fill(image, missing)
    assert np.isfinite(filled).all()
    known = image[~missing]
    assert (filled[missing] <= known.max(axis=0)).all()
    assert (filled[missing] >= known.min(axis=0)).all()
    # Scaling is linear: the same fill as the image scaled down by 2**1000 (exact in floats).
    small = harmonic_fill(np.ldexp(image, -1000), missing)
    np.testing.assert_allclose(np.ldexp(small[..., 0], 1000), filled[..., 0], rtol=1e-12)
    np.testing.assert_array_equal(filled[~missing], image[~missing])
