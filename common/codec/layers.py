"""Spectral geometry image layers (the paper, section 3.3 and Fig. 8).

Given l layers and tolerances eps_1 > ... > eps_{l-1} (unit-cube units), the
tolerance rule (:func:`common.spectrum.eigenfunctions_for_tolerances`) gives
m_i, the fewest eigenfunctions whose reconstruction M_i is within eps_i of
every vertex.  The layer signals are per-vertex differences of consecutive
reconstructions::

    SGI_1 = M_1,  SGI_i = M_i - M_{i-1},  SGI_l = M - M_{l-1},

so they add up to the mesh M exactly, vertex by vertex.  The M_i come from
the exact basis, or, for large meshes, from a polynomial low-pass filter of
the Laplacian at each eps (:mod:`sgi.codec.lowpass`: no eigenvectors, each
M_i within its eps, its m_i the eigenvalues below the cutoff).  Each layer is then
resampled by the shared parameterization onto a grid of its own resolution
(:func:`common.geometry_image.resample`, linear in the signal) and quantized
to 16 bits per channel (:mod:`sgi.codec.quantize`) with its own per-channel range, so a small
high-frequency layer keeps its precision.  The conventional geometry image
is the one-layer case, SGI_1 = M, with no eigen-solve.

The vertices inside the two cut disks are not in any image
(:class:`common.param.CutMesh`); each layer carries their layer values
through the same quantizer, so decoding up to layer i puts them at M_i too.

Decoding up to layer i (Fig. 8): the layers present are upsampled (bilinear,
periodic in u) to the resolution of the highest one and added; every input
vertex is then sampled bilinearly at its own (u, v) in the sum
(:func:`common.geometry_image.original_mesh_from_image`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sgi.codec.geometry_image import resample, sample_bilinear
from sgi.codec.lowpass import LowPassReconstruction, check_tolerances
from sgi.codec.param import Parameterization
from sgi.codec.quantize import QUANT_MAX, channel_range, dequantize, quantize_values, range_header
from sgi.codec.spectrum import HarmonicBasis, eigenfunctions_for_tolerances, residual_norms
from sgi.errors import SpectrumError

#: Where the layers take their low-pass reconstructions M_i from: the exact
#: manifold-harmonic basis (the paper's definition, truncated at m_i), or a
#: polynomial filter's reconstructions at the tolerances
#: (:mod:`sgi.codec.lowpass`, no eigenvectors).
LowPassSource = HarmonicBasis | LowPassReconstruction


def eigenfunction_counts(
    basis: LowPassSource, signal: np.ndarray, tolerances: Sequence[float]
) -> list[int]:
    """m_1..m_{l-1} for decreasing tolerances, by the tolerance rule of section 3.3.

    Parameters
    ----------
    basis : the harmonics of the mesh (unit-cube units), or the filtered
        reconstructions of ``signal`` at these tolerances (their counts are
        the eigenvalues below each cutoff).
    signal : (n, 3) float64, the unit-cube vertices.
    tolerances : l - 1 strictly decreasing positive floats.

    Raises
    ------
    SpectrumError
        When the tolerances do not decrease, the basis is too small to reach
        one, or the filtered reconstructions are of other tolerances.
    """
    eps = check_tolerances(tolerances)
    if isinstance(basis, LowPassReconstruction):
        if basis.tolerances != eps or basis.reconstructions.shape[1:] != np.shape(signal):
            raise SpectrumError(
                f"the filtered reconstructions are for eps {basis.tolerances} of "
                f"{basis.reconstructions.shape[1]} vertices, not {eps} of {len(signal)}"
            )
        return list(basis.counts)
    norms = residual_norms(basis, signal)
    counts = eigenfunctions_for_tolerances(norms[:, 0], eps)
    for e, m in zip(eps, counts, strict=True):
        if m is None:
            raise SpectrumError(
                f"eps {e:g} is not reached with {basis.size} eigenfunctions "
                f"(best max residual {norms[:, 0].min():.4g}); compute more"
            )
    return [int(m) for m in counts]


def layer_vertex_signals(
    signal: np.ndarray, basis: LowPassSource | None, counts: Sequence[int]
) -> np.ndarray:
    """The per-vertex layer signals SGI_1..SGI_l, ``(l, n, 3) float64``.

    ``signal : (n, 3)`` is M; ``counts`` are m_1..m_{l-1} (non-decreasing),
    l = len(counts) + 1.  With no counts the one layer is M itself (the
    conventional geometry image) and ``basis`` may be None.  With an exact
    basis M_i is the reconstruction from its first m_i functions; with
    filtered reconstructions, M_i is theirs (``counts`` must be their
    counts).  The layers sum to ``signal`` exactly up to rounding: the last
    one is ``M - M_{l-1}``.
    """
    signal = np.asarray(signal, dtype=np.float64)
    counts = [int(m) for m in counts]
    if any(b < a for a, b in zip(counts, counts[1:], strict=False)):
        raise SpectrumError(f"eigenfunction counts must not decrease, got {counts}")
    if not counts:
        return signal[None].copy()
    if isinstance(basis, LowPassReconstruction):
        if counts != list(basis.counts):
            raise SpectrumError(f"counts {counts} are not the filter's {basis.counts}")
        cumulative = [*basis.reconstructions, signal]
    else:
        if basis is None or counts[-1] > basis.size or counts[0] < 1:
            size = None if basis is None else basis.size
            raise SpectrumError(f"counts {counts} need 1..{size} eigenfunctions")
        coefficients = basis.transform(signal)
        cumulative = [basis.reconstruct(coefficients, m) for m in counts] + [signal]
    layers = [cumulative[0]] + [b - a for a, b in zip(cumulative, cumulative[1:], strict=False)]
    return np.stack(layers)


def layer_images(
    param: Parameterization, vertex_signals: np.ndarray, resolutions: Sequence[tuple[int, int]]
) -> list[np.ndarray]:
    """Each layer resampled onto its own grid: a list of ``(h_i, w_i, 3) float64``.

    ``vertex_signals : (l, n, 3)`` over all input vertices (the cylinder's
    are ``param.cut.kept``); ``resolutions`` one ``(width, height)`` per layer.
    """
    if len(resolutions) != len(vertex_signals):
        raise SpectrumError(
            f"{len(vertex_signals)} layers need {len(vertex_signals)} resolutions, "
            f"got {len(resolutions)}"
        )
    kept = param.cut.kept
    return [
        resample(param, layer[kept], int(w), int(h))
        for layer, (w, h) in zip(vertex_signals, resolutions, strict=True)
    ]


def closed_loop_layer_images(
    param: Parameterization, vertex_signals: np.ndarray, resolutions: Sequence[tuple[int, int]]
) -> list[np.ndarray]:
    """Layer images that add up, as the decoder adds them, to each reconstruction.

    Like :func:`layer_images`, but layer ``i`` is the displacement from what
    the decoder composes of layers ``1..i-1`` (each upsampled to layer
    ``i``'s grid, as :func:`compose` does) to the reconstruction ``M_i``
    resampled at layer ``i``'s resolution.  So decoding layers ``1..i``
    gives ``M_i`` on that grid exactly (before quantization), the top one
    the plain geometry image of ``M``.  The layers of :func:`layer_images`
    instead lose what upsampling a coarse ``M_1`` misses: on spot at
    32/64 the lossless 2-layer decode had twice the d_r of a 64 x 64 GI.
    """
    if len(resolutions) != len(vertex_signals):
        raise SpectrumError(
            f"{len(vertex_signals)} layers need {len(vertex_signals)} resolutions, "
            f"got {len(resolutions)}"
        )
    kept = param.cut.kept
    cumulative = np.cumsum(np.asarray(vertex_signals, dtype=np.float64), axis=0)
    images: list[np.ndarray] = []
    for reconstruction, (w, h) in zip(cumulative, resolutions, strict=True):
        target = resample(param, reconstruction[kept], int(w), int(h))
        below = sum((upsample(image, int(w), int(h)) for image in images), np.zeros_like(target))
        images.append(target - below)
    return images


# --------------------------------------------------------------------------- #
# 16-bit quantization with the carried cut-disk values


@dataclass(frozen=True)
class QuantizedLayer:
    """One layer at 16 bits per channel, its range, and its cut-disk values.

    Attributes
    ----------
    pixels : (h, w, 3) uint16, ``round((x - min_c) / (max_c - min_c) * 65535)``.
    removed : (r, 3) uint16, the cut-disk vertices' values, same quantizer.
    low, high : (3,) float64, the per-channel range (image and cut-disk
        values together), as :func:`sgi.codec.quantize.dequantize` reads it.
    """

    pixels: np.ndarray
    removed: np.ndarray
    low: np.ndarray
    high: np.ndarray

    @property
    def range_header(self) -> dict:
        return range_header(self.low, self.high)

    @property
    def step(self) -> np.ndarray:
        """``(3,)``: the quantization step of each channel (0 for a constant one)."""
        return (self.high - self.low) / QUANT_MAX

    def image(self, pixels: np.ndarray | None = None) -> np.ndarray:
        """``(h, w, 3) float64`` from these (or decoded) pixels."""
        return dequantize(self.pixels if pixels is None else pixels, self.range_header)

    def removed_values(self) -> np.ndarray:
        """``(r, 3) float64``: the dequantized cut-disk values."""
        return dequantize(self.removed[None], self.range_header)[0]


def quantize_layer(image: np.ndarray, removed_values: np.ndarray) -> QuantizedLayer:
    """Quantize ``image : (h, w, 3)`` and ``removed_values : (r, 3)`` with one range.

    The range is the per-channel min and max over both, so the rounding
    error of every pixel and carried value is at most half a step.
    """
    image = np.asarray(image, dtype=np.float64)
    removed_values = np.asarray(removed_values, dtype=np.float64).reshape(-1, 3)
    low, high = channel_range(np.concatenate([image.reshape(-1, 3), removed_values]))
    return QuantizedLayer(
        quantize_values(image, low, high), quantize_values(removed_values, low, high), low, high
    )


def quantize_layers(
    param: Parameterization, vertex_signals: np.ndarray, images: Sequence[np.ndarray]
) -> list[QuantizedLayer]:
    """:func:`quantize_layer` for every layer, with its cut-disk vertices' values."""
    removed = param.cut.removed
    return [
        quantize_layer(image, layer[removed])
        for image, layer in zip(images, vertex_signals, strict=True)
    ]


# --------------------------------------------------------------------------- #
# Decoding: upsample and add


def grid_uv(width: int, height: int) -> np.ndarray:
    """``(height * width, 2)``: the (u, v) of every pixel, u = j / w, v = i / (h - 1)."""
    i, j = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    return np.stack([j.ravel() / width, i.ravel() / (height - 1)], axis=1)


def upsample(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resample ``image : (h, w, c)`` bilinearly onto a ``height x width`` grid.

    Both grids cover the same periodic rectangle, so the samples are taken at
    the new pixels' own (u, v).  The identity when the sizes agree.
    """
    h, w = image.shape[:2]
    if (w, h) == (width, height):
        return np.asarray(image, dtype=np.float64)
    out = sample_bilinear(np.asarray(image, dtype=np.float64), grid_uv(width, height))
    return out.reshape(height, width, *image.shape[2:])


def compose(images: Sequence[np.ndarray | None]) -> np.ndarray:
    """Sum of the layers present, at the resolution of the highest one present.

    ``images`` are the dequantized layers ``(h_i, w_i, 3)`` in order, None for
    a layer that is absent (not sent, or beyond the layer decoded to); the
    lower ones are upsampled to the highest present layer's grid (Fig. 8).
    """
    present = [k for k, image in enumerate(images) if image is not None]
    if not present:
        raise SpectrumError("no layer to decode")
    top = images[present[-1]]
    height, width = top.shape[:2]
    total = np.zeros((height, width, top.shape[2]))
    for k in present:
        total += upsample(images[k], width, height)
    return total
