"""The 16-bit quantizer: floats to ``uint16`` per channel over a range, and back.

Every image the codec codes (the conventional geometry image, each spectral
layer) and the values it carries beside an image (the cut-disk vertices) go
through these functions, upstream of the layers and of JPEG 2000.  A value x
of channel c with range ``[low_c, high_c]`` becomes::

    q = round((x - low_c) * 65535 / (high_c - low_c)),  clipped to 0 .. 65535

and comes back as ``low_c + q * (high_c - low_c) / 65535``, so the error of
a value inside the range is at most half a step, ``(high_c - low_c) / 65535 / 2``.
A constant channel (``high_c == low_c``) quantizes to 0 and comes back exact.

The range travels as a *range header*, ``{"min": [c floats], "max": [c floats]}``,
the form the ``.sgi`` container and the stream manifest store.
"""

from __future__ import annotations

import numpy as np

from sgi.errors import CodecError

#: Largest quantized value: 16 bits per channel.
QUANT_MAX = 65535


def channel_range(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)``, each ``(c,) float64``: the per-channel min and max of ``(..., c)``."""
    flat = np.asarray(values, dtype=np.float64)
    flat = flat.reshape(-1, flat.shape[-1])
    return flat.min(axis=0), flat.max(axis=0)


def quantize_values(values: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """``(..., c)`` floats to ``(..., c) uint16`` over the per-channel range ``[low, high]``.

    ``low, high : (c,) float64``.  Values outside the range clip to 0 or 65535.
    """
    low = np.asarray(low, dtype=np.float64)
    span = np.asarray(high, dtype=np.float64) - low
    scale = np.divide(QUANT_MAX, span, out=np.zeros_like(span), where=span > 0)
    values = np.asarray(values, dtype=np.float64)
    return np.rint((values - low) * scale).clip(0, QUANT_MAX).astype(np.uint16)


def dequantize_values(quantized: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Inverse of :func:`quantize_values`: ``(..., c) uint16`` to ``(..., c) float64``."""
    low = np.asarray(low, dtype=np.float64)
    step = (np.asarray(high, dtype=np.float64) - low) / QUANT_MAX
    return low + np.asarray(quantized).astype(np.float64) * step


def range_header(low: np.ndarray, high: np.ndarray) -> dict:
    """The range as the container stores it: ``{"min": [...], "max": [...]}``."""
    return {
        "min": np.asarray(low, dtype=np.float64).tolist(),
        "max": np.asarray(high, dtype=np.float64).tolist(),
    }


def quantize(image: np.ndarray) -> tuple[np.ndarray, dict]:
    """Quantize a float image over its own per-channel range.

    Parameters
    ----------
    image : (h, w, c) float
        Finite values.

    Returns
    -------
    quantized : (h, w, c) uint16
        ``round((x - min_c) / (max_c - min_c) * 65535)``; a constant channel
        quantizes to 0.
    header : dict
        The range header, ``{"min": [c floats], "max": [c floats]}``, what
        :func:`dequantize` needs.
    """
    image = np.asarray(image, dtype=np.float64)
    if image.ndim != 3 or image.shape[0] == 0 or image.shape[1] == 0:
        raise CodecError(f"expected an (h, w, c) image, got shape {image.shape}")
    if not np.all(np.isfinite(image)):
        raise CodecError("image has NaN or infinite values")
    low, high = channel_range(image)
    return quantize_values(image, low, high), range_header(low, high)


def dequantize(quantized: np.ndarray, header: dict) -> np.ndarray:
    """``(h, w, c) uint16`` and its range header (checked) to ``(h, w, c) float64``.

    Raises :class:`CodecError` when the header is not a range of ``c``
    finite channels with ``max >= min``.
    """
    quantized = np.asarray(quantized)
    try:
        low = np.asarray(header["min"], dtype=np.float64)
        high = np.asarray(header["max"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise CodecError(f"bad quantization header: {exc!r}") from None
    channels = quantized.shape[-1] if quantized.ndim == 3 else -1
    if low.shape != (channels,) or high.shape != (channels,):
        raise CodecError(
            f"quantization header has {low.shape} / {high.shape} ranges "
            f"for an image of shape {quantized.shape}"
        )
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high >= low)):
        raise CodecError("quantization header ranges must be finite with max >= min")
    return dequantize_values(quantized, low, high)
