"""SSIM (Wang et al. 2004) against its definition and its known properties."""

from __future__ import annotations

import numpy as np
import pytest

from sgi.image_quality import (
    DB_FLOOR,
    K1,
    K2,
    LUMA,
    SIGMA,
    WINDOW,
    gaussian_window,
    luminance,
    ssim,
    ssim_db,
    ssim_map,
)
from tests.conftest import icosphere


def picture(seed: int, shape=(40, 48)) -> np.ndarray:
    """A smooth 8-bit-range picture with edges: gradients, a disc and some texture."""
    rng = np.random.default_rng(seed)
    i, j = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    disc = ((i - shape[0] / 2) ** 2 + (j - shape[1] / 3) ** 2 < 90).astype(float)
    base = 60 + 2 * j + 80 * disc + 20 * np.sin(i / 3) + rng.normal(0, 3, shape)
    return np.clip(base, 0, 255)


def brute_force_ssim_map(x: np.ndarray, y: np.ndarray, L: float = 255.0) -> np.ndarray:
    """The SSIM of every valid window, one window at a time, from the 2-D Gaussian."""
    r = WINDOW // 2
    offsets = np.arange(-r, r + 1)
    w2 = np.exp(-(offsets[:, None] ** 2 + offsets[None, :] ** 2) / (2 * SIGMA**2))
    w2 /= w2.sum()
    c1, c2 = (K1 * L) ** 2, (K2 * L) ** 2
    h, w = x.shape
    out = np.empty((h - 2 * r, w - 2 * r))
    for a in range(r, h - r):
        for b in range(r, w - r):
            px, py = (
                x[a - r : a + r + 1, b - r : b + r + 1],
                y[a - r : a + r + 1, b - r : b + r + 1],
            )
            mx, my = np.sum(w2 * px), np.sum(w2 * py)
            vx, vy = np.sum(w2 * (px - mx) ** 2), np.sum(w2 * (py - my) ** 2)
            cxy = np.sum(w2 * (px - mx) * (py - my))
            out[a - r, b - r] = ((2 * mx * my + c1) * (2 * cxy + c2)) / (
                (mx**2 + my**2 + c1) * (vx + vy + c2)
            )
    return out


def test_the_map_matches_a_window_by_window_computation_on_a_small_picture():
    x, y = picture(0, (17, 19)), picture(1, (17, 19))
    fast = ssim_map(x, y)
    assert fast.shape == (17 - WINDOW + 1, 19 - WINDOW + 1)
    assert np.allclose(fast, brute_force_ssim_map(x, y), rtol=0, atol=1e-12)
    assert np.isclose(ssim(x, y), brute_force_ssim_map(x, y).mean(), rtol=0, atol=1e-12)


def test_a_picture_against_itself_is_exactly_one_and_the_measure_is_symmetric():
    x, y = picture(2), picture(3)
    assert ssim(x, x) == pytest.approx(1.0, abs=1e-12)
    assert np.allclose(ssim_map(x, x), 1.0, atol=1e-12)
    assert ssim(x, y) == pytest.approx(ssim(y, x), abs=1e-15)
    assert ssim(x, y) < 1.0


def test_ssim_falls_as_the_noise_grows():
    x = picture(4)
    rng = np.random.default_rng(5)
    noise = rng.normal(size=x.shape)
    values = [ssim(x, x + s * noise) for s in (1, 4, 16, 64)]
    assert all(a > b for a, b in zip(values, values[1:], strict=False))
    assert values[0] > 0.9 and values[-1] < 0.5


def test_a_constant_shift_moves_only_the_luminance_term():
    # Shifting y by d leaves the variances and the covariance alone, so each
    # window's SSIM is the luminance term (2 mu (mu + d) + C1) / (mu^2 + (mu + d)^2 + C1).
    x, d = picture(6), 25.0
    g = gaussian_window()
    mu = np.lib.stride_tricks.sliding_window_view(x, WINDOW, axis=0) @ g
    mu = np.lib.stride_tricks.sliding_window_view(mu, WINDOW, axis=1) @ g
    c1 = (K1 * 255) ** 2
    expected = (2 * mu * (mu + d) + c1) / (mu**2 + (mu + d) ** 2 + c1)
    assert np.allclose(ssim_map(x, x + d), expected, atol=1e-9)


def test_the_window_is_the_normalized_gaussian_of_the_paper():
    g = gaussian_window()
    assert g.shape == (11,) and np.isclose(g.sum(), 1.0)
    assert np.allclose(g, g[::-1]) and g.argmax() == 5
    assert np.isclose(g[5] / g[6], np.exp(1 / (2 * 1.5**2)))


def test_colour_pictures_are_compared_on_their_bt601_luminance():
    rng = np.random.default_rng(7)
    rgb = rng.integers(0, 256, size=(20, 24, 3)).astype(np.uint8)
    assert np.allclose(
        luminance(rgb), rgb[..., 0] * 0.299 + rgb[..., 1] * 0.587 + rgb[..., 2] * 0.114
    )
    assert np.isclose(LUMA.sum(), 1.0)
    other = rng.integers(0, 256, size=(20, 24, 3)).astype(np.uint8)
    assert ssim(rgb, other) == pytest.approx(ssim(luminance(rgb), luminance(other)), abs=1e-15)


def test_the_db_scale_is_minus_ten_log_of_the_dissimilarity_and_floored():
    assert ssim_db(0.9) == pytest.approx(10.0)
    assert ssim_db(0.99) == pytest.approx(20.0)
    assert ssim_db(1.0) == pytest.approx(-10 * np.log10(DB_FLOOR))
    assert ssim_db(0.0) == pytest.approx(0.0)


def test_mismatched_or_too_small_pictures_are_refused():
    with pytest.raises(ValueError, match="different shapes"):
        ssim(np.zeros((20, 20)), np.zeros((20, 21)))
    with pytest.raises(ValueError, match="smaller than the window"):
        ssim(np.zeros((10, 20)), np.zeros((10, 20)))
    with pytest.raises(ValueError, match=r"\(h, w\) or \(h, w, 3\)"):
        luminance(np.zeros((4, 4, 4)))


def drawn_width(pixels: np.ndarray) -> int:
    """Columns of a render that hold anything but the white background."""
    return int(np.count_nonzero((pixels < 250).any(axis=2).any(axis=0)))


@pytest.mark.slow
def test_a_render_framed_on_another_mesh_uses_that_mesh_s_camera():
    # ssim_render sees a decode with the camera framed on the original: a
    # sphere of half the radius, framed on the whole one, spans half as many
    # columns (the view is perspective, so within a few pixels).
    from sgi.render import render_mesh

    V, F = icosphere(2)
    whole = render_mesh(V, F, size=(128, 128), view_direction=(0, 0, 1))
    half = render_mesh(0.5 * V, F, size=(128, 128), view_direction=(0, 0, 1), frame=V)
    alone = render_mesh(0.5 * V, F, size=(128, 128), view_direction=(0, 0, 1))
    assert drawn_width(half) == pytest.approx(drawn_width(whole) / 2, abs=3)
    assert drawn_width(alone) == pytest.approx(drawn_width(whole), abs=2)


@pytest.mark.slow
def test_ssim_render_is_top_for_the_original_and_falls_with_noise_down_to_nothing_shown():
    from bench.quality import VIEWS, render_views, scores

    V, F = icosphere(3)
    views = render_views(V, F, V)
    assert len(views) == len(VIEWS) == 8 and views[0].dtype == np.float64
    noise = np.random.default_rng(3).normal(size=V.shape)
    figures = [
        scores(V, F, W, measures=("ssim_render",), views=views)["ssim_render"]
        for W in (1e-6 * V, V + 1e-2 * noise, V + 1e-3 * noise, V)
    ]
    assert np.all(np.diff(figures) > 0), figures
    assert figures[-1] == pytest.approx(ssim_db(1.0))  # identical renders
