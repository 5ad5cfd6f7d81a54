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
the form the ``.sgi`` container and the stream manifest store; an image's own
range is widened to float32 values (:func:`float32_outward`), 4 bytes each there.
"""

from __future__ import annotations

import numpy as np

from sgi.errors import CodecError

#: Largest quantized value: 16 bits per channel.
QUANT_MAX = 65535
#: Most :func:`float32_outward` may widen a range, as a share of its span (a
#: sixteenth of a quantization step).
RANGE_WIDENING = 2.0**-20


def channel_range(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)``, each ``(c,) float64``: the per-channel min and max of ``(..., c)``,
    widened to the nearest float32 values outside (:func:`float32_outward`)."""
    flat = np.asarray(values, dtype=np.float64)
    flat = flat.reshape(-1, flat.shape[-1])
    return float32_outward(flat.min(axis=0), flat.max(axis=0))


def float32_outward(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[low, high]`` (each ``(c,) float64``) widened to float32 values: low down, high up.

    A range header of float32 values is written in half the bytes
    (:func:`sgi.records.pack_map_compact`) and read back as the same float64
    values, so the file and the stream decode identically.  The range grows
    by at most one float32 step at each end.  A channel keeps its float64
    range when that would widen it by more than :data:`RANGE_WIDENING` of its
    span (a narrow range far from zero), when it is constant (``low == high``)
    or beyond float32's range.
    """
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        lo32, hi32 = low.astype(np.float32), high.astype(np.float32)
        lo32 = np.where(
            lo32.astype(np.float64) > low, np.nextafter(lo32, np.float32(-np.inf)), lo32
        )
        hi32 = np.where(
            hi32.astype(np.float64) < high, np.nextafter(hi32, np.float32(np.inf)), hi32
        )
        widening = (low - lo32.astype(np.float64)) + (hi32.astype(np.float64) - high)
        keep = (low == high) | ~np.isfinite(lo32) | ~np.isfinite(hi32)
        keep |= ~(widening <= RANGE_WIDENING * (high - low))
    low = np.where(keep, low, lo32.astype(np.float64))
    return low, np.where(keep, high, hi32.astype(np.float64))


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
