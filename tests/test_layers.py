"""SGI layers (issue 4): the tolerance rule per layer, layers adding back up, Fig. 8 decoding."""

from __future__ import annotations

import numpy as np
import pytest

from sgi.codec import jp2k
from sgi.codec.geometry_image import resample
from sgi.codec.layers import (
    closed_loop_layer_images,
    compose,
    eigenfunction_counts,
    grid_uv,
    layer_images,
    layer_vertex_signals,
    quantize_layer,
    quantize_layers,
    upsample,
)
from sgi.codec.param import parameterize
from sgi.codec.quantize import float32_outward
from sgi.codec.spectrum import manifold_harmonics
from sgi.errors import SpectrumError

EPS = (0.04, 0.01)


@pytest.fixture(scope="module")
def spot(load_shared, tmp_path_factory):
    """Spot, its parameterization and its full basis (one dense solve per session:
    the cache directory is shared by the issue-4 test modules)."""
    mesh = load_shared("spot")
    cache = tmp_path_factory.getbasetemp() / "issue4-harmonics"
    basis = manifold_harmonics(mesh, mesh.n_vertices, cache_dir=cache)
    param = parameterize(mesh.unit_vertices, mesh.faces)
    return mesh, param, basis


@pytest.mark.slow
def test_counts_follow_the_tolerance_rule(spot):
    mesh, _, basis = spot
    V = mesh.unit_vertices
    counts = eigenfunction_counts(basis, V, EPS)
    assert counts == [72, 1109]  # spot at the paper's 0.04 / 0.01
    C = basis.transform(V)
    for eps, m in zip(EPS, counts, strict=True):
        worst = lambda k: np.linalg.norm(V - basis.reconstruct(C, k), axis=1).max()  # noqa: E731
        assert worst(m) <= eps < worst(m - 1)


@pytest.mark.slow
def test_counts_reject_bad_tolerances(spot):
    mesh, _, basis = spot
    V = mesh.unit_vertices
    for bad in ([0.01, 0.04], [0.04, 0.04], [0.0], [float("nan")]):
        with pytest.raises(SpectrumError):
            eigenfunction_counts(basis, V, bad)
    with pytest.raises(SpectrumError, match="not reached"):
        eigenfunction_counts(basis, V, [1e-20])


@pytest.mark.slow
def test_layer_signals_are_differences_of_reconstructions_and_sum_to_the_mesh(spot):
    mesh, _, basis = spot
    V = mesh.unit_vertices
    counts = eigenfunction_counts(basis, V, EPS)
    layers = layer_vertex_signals(V, basis, counts)
    assert layers.shape == (3, mesh.n_vertices, 3)
    np.testing.assert_allclose(layers.sum(axis=0), V, rtol=0, atol=1e-14)
    C = basis.transform(V)
    M1, M2 = basis.reconstruct(C, counts[0]), basis.reconstruct(C, counts[1])
    np.testing.assert_allclose(layers[0], M1, atol=1e-15)
    np.testing.assert_allclose(layers[1], M2 - M1, atol=1e-15)
    np.testing.assert_allclose(layers[2], V - M2, atol=1e-15)
    # Each difference layer stays within its tolerances: |M - M_{i-1}| <= eps_{i-1}.
    assert np.linalg.norm(layers[2], axis=1).max() <= EPS[1]
    assert np.linalg.norm(layers[1] + layers[2], axis=1).max() <= EPS[0]
    # The one-layer case is the conventional geometry image: M itself, no basis.
    np.testing.assert_array_equal(layer_vertex_signals(V, None, [])[0], V)


def _lossless_decoded_layers(quantized, tile_size):
    """Every layer through a real lossless JPEG 2000 codestream and back."""
    out = []
    for layer in quantized:
        codestream = jp2k.encode_lossless(layer.pixels, tile_size)
        decoded = jp2k.decode(codestream)
        np.testing.assert_array_equal(decoded, layer.pixels)
        out.append(layer.image(decoded))
    return out


@pytest.mark.slow
def test_lossless_layers_add_up_to_the_full_reconstruction(spot):
    # Issue 4's test: the sum of all decoded layers at lossless 16-bit
    # quantization equals the full reconstruction to quantization error.
    mesh, param, basis = spot
    V = mesh.unit_vertices
    layers = layer_vertex_signals(V, basis, eigenfunction_counts(basis, V, EPS))
    res = [(96, 80)] * 3
    images = layer_images(param, layers, res)
    quantized = quantize_layers(param, layers, images)
    decoded = _lossless_decoded_layers(quantized, tile_size=64)
    full = resample(param, V[param.cut.kept], *res[0])
    bound = sum(q.step for q in quantized) / 2  # (3,) half a step per layer
    error = np.abs(compose(decoded) - full).reshape(-1, 3).max(axis=0)
    assert np.all(error <= bound * (1 + 1e-9) + 1e-15)
    # The bound is not loose by orders: quantization really is what is left.
    assert np.all(error >= bound / 20)
    # The cut-disk vertices add up the same way.
    removed = sum(q.removed_values() for q in quantized)
    assert np.all(np.abs(removed - V[param.cut.removed]).max(axis=0) <= bound * (1 + 1e-9))
    # The small layers keep their precision: their ranges (and steps) are
    # far below the first layer's.
    assert np.all(quantized[2].step < quantized[0].step / 10)


@pytest.mark.slow
def test_mixed_resolutions_decode_by_upsampling_to_the_top_layer(spot):
    # Paper, Fig. 8: 128 / 128 / 256.  The decode is the float upsample-and-add
    # to quantization error, and decoding up to layer i stops at its grid.
    mesh, param, basis = spot
    V = mesh.unit_vertices
    layers = layer_vertex_signals(V, basis, eigenfunction_counts(basis, V, EPS))
    res = [(128, 128), (128, 128), (256, 256)]
    images = layer_images(param, layers, res)
    quantized = quantize_layers(param, layers, images)
    decoded = _lossless_decoded_layers(quantized, tile_size=128)
    bound = sum(q.step for q in quantized) / 2
    top = compose(decoded)
    assert top.shape == (256, 256, 3)
    assert np.all(np.abs(top - compose(images)).reshape(-1, 3).max(axis=0) <= bound * (1 + 1e-9))
    upto2 = compose([decoded[0], decoded[1], None])
    assert upto2.shape == (128, 128, 3)
    M2 = layers[0] + layers[1]
    M2_image = resample(param, M2[param.cut.kept], 128, 128)
    bound2 = (quantized[0].step + quantized[1].step) / 2
    assert np.all(np.abs(upto2 - M2_image).reshape(-1, 3).max(axis=0) <= bound2 * (1 + 1e-9))
    # Upsampling smooths the bottom layers: the top image is close to, not
    # equal to, the mesh resampled at 256 (within a fraction of the model).
    full = resample(param, V[param.cut.kept], 256, 256)
    gap = np.sqrt(np.mean(np.sum((top - full) ** 2, axis=2)))
    assert 1e-5 < gap < 0.01


@pytest.mark.slow
def test_closed_loop_layers_decode_to_each_reconstruction_on_its_grid(spot):
    # The codec's layers: decoding layers 1..i at lossless 16 bits gives M_i
    # resampled at layer i's resolution, the top one the mesh's own GI, to
    # quantization error, at mixed resolutions (where open-loop layers do not).
    mesh, param, basis = spot
    V = mesh.unit_vertices
    layers = layer_vertex_signals(V, basis, eigenfunction_counts(basis, V, EPS))
    res = [(64, 64), (96, 80), (128, 128)]
    images = closed_loop_layer_images(param, layers, res)
    quantized = quantize_layers(param, layers, images)
    decoded = _lossless_decoded_layers(quantized, tile_size=64)
    reconstructions = np.cumsum(layers, axis=0)
    for i, (w, h) in enumerate(res):
        target = resample(param, reconstructions[i][param.cut.kept], w, h)
        present = decoded[: i + 1] + [None] * (len(res) - i - 1)
        bound = sum(q.step for q in quantized[: i + 1]) / 2
        error = np.abs(compose(present) - target).reshape(-1, 3).max(axis=0)
        assert np.all(error <= bound * (1 + 1e-9) + 1e-15), (i, error, bound)
    open_loop = compose(layer_images(param, layers, res))
    full = resample(param, V[param.cut.kept], *res[-1])
    open_gap = np.abs(open_loop - full).max()
    assert open_gap > 20 * np.abs(compose(images) - full).max()


def test_upsample_is_exact_on_bilinear_signals_and_periodic_in_u():
    w, h, W, H = 16, 9, 40, 33
    uv = grid_uv(w, h).reshape(h, w, 2)
    # A function of v alone, affine: bilinear interpolation reproduces it.
    image = np.stack([2.0 * uv[..., 1] - 1, np.ones((h, w)), -uv[..., 1]], axis=2)
    up = upsample(image, W, H)
    UV = grid_uv(W, H).reshape(H, W, 2)
    expected = np.stack([2.0 * UV[..., 1] - 1, np.ones((H, W)), -UV[..., 1]], axis=2)
    np.testing.assert_allclose(up, expected, atol=1e-12)
    # Periodic in u: a cosine around the model stays within the bilinear error
    # everywhere, including between the last column and the first.
    wave = np.cos(2 * np.pi * uv[..., 0])[..., None].repeat(3, axis=2)
    up = upsample(wave, W, H)
    truth = np.cos(2 * np.pi * UV[..., 0])
    assert np.abs(up[..., 0] - truth).max() < (2 * np.pi / w) ** 2 / 8 + 1e-12
    np.testing.assert_array_equal(upsample(image, w, h), image)


def test_quantize_layer_covers_image_and_carried_values_with_one_range():
    rng = np.random.default_rng(7)
    image = rng.normal(size=(5, 6, 3))
    carried = rng.normal(scale=3.0, size=(4, 3))  # outside the image's range
    q = quantize_layer(image, carried)
    # The range of both, widened to float32 values (issue 14: 4 bytes each in the header).
    low = np.minimum(image.min((0, 1)), carried.min(0))
    high = np.maximum(image.max((0, 1)), carried.max(0))
    np.testing.assert_array_equal((q.low, q.high), float32_outward(low, high))
    assert np.all(np.abs(q.image() - image) <= q.step / 2 + 1e-15)
    assert np.all(np.abs(q.removed_values() - carried) <= q.step / 2 + 1e-15)
    assert q.pixels.dtype == np.uint16 and q.removed.dtype == np.uint16


def test_compose_needs_a_layer():
    with pytest.raises(SpectrumError):
        compose([None, None])
