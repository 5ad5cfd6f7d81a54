"""Encoding and decoding through OpenJPEG (glymur): one raw codestream per image.

Every layer image ``(h, w, 3) uint16`` is coded as one raw JPEG 2000
codestream (``.j2k``, no JP2 boxes: the ``.sgi`` container carries the
metadata): irreversible 9/7 wavelet, no multi-component transform (x, y, z
are not colours), LRCP progression, one or more quality layers, tiles of
``tile_size`` pixels; or the reversible 5/3 wavelet for the lossless mode.

SOP/EPH markers are never written: OpenJPEG does not count them in its rate
allocation, so with small tiles and several quality layers they overshoot
the target several times over and the image collapses to 13-18 dB
(measured with ``python -m bench.jp2k_tiles``); slices are recovered whole
by the FEC layer or not at all, so the markers would buy nothing.

glymur works on files, so each call goes through a private temporary
directory.
"""

from __future__ import annotations

import math
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sgi.codec.constants import JP2K_MAX_RESOLUTIONS
from sgi.codec.jp2k.codestream import Codestream
from sgi.errors import CodecError

#: The largest image :func:`decode` hands to OpenJPEG: ``sgi encode``'s largest
#: layer, 1024 x 1024 pixels (``sgi.codec.model.MAX_LAYER_PIXELS``, the cap that
#: keeps a decode under 256 MB; OpenJPEG holds 4 bytes a sample while it decodes).
MAX_DECODE_PIXELS = 1 << 20


def check_uint16_image(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint16 or image.ndim != 3 or image.shape[2] != 3:
        raise CodecError(f"expected an (h, w, 3) uint16 image, got {image.dtype} {image.shape}")
    if min(image.shape[:2]) < 1:
        raise CodecError(f"empty image {image.shape}")
    return np.ascontiguousarray(image)


def check_tile_size(tile_size: int | None) -> None:
    if tile_size is not None and (int(tile_size) != tile_size or tile_size < 1):
        raise CodecError(f"tile size must be a positive integer, got {tile_size!r}")


def resolutions_for(shape: tuple[int, int], tile_size: int | None) -> int:
    """Wavelet resolution levels: as many as the smallest of tile and image allows
    (at least one sample at the coarsest level), at most JP2K_MAX_RESOLUTIONS."""
    side = min(shape) if tile_size is None else min(min(shape), tile_size)
    return int(max(1, min(JP2K_MAX_RESOLUTIONS, math.floor(math.log2(side)) + 1)))


def _tile_part_per_quality_layer_writer():
    """glymur's writer with OpenJPEG's tile-part division by layer (``opj_compress -TP L``).

    glymur does not expose ``tp_on``/``tp_flag`` of ``opj_cparameters_t``, so
    this sets them after glymur fills the structure (a private hook, checked
    by the tests: every tile must come out with one tile-part per quality layer).
    """
    import glymur

    class LayerTileParts(glymur.Jp2k):
        def _populate_cparams(self, img_array):
            super()._populate_cparams(img_array)
            self._cparams.tp_on = 1
            self._cparams.tp_flag = ord("L")

    return LayerTileParts


def _write_codestream(
    image: np.ndarray,
    tile_size: int | None,
    cratios: Sequence[float] | None,
    irreversible: bool,
    layer_tile_parts: bool = False,
) -> bytes:
    import glymur

    writer = _tile_part_per_quality_layer_writer() if layer_tile_parts else glymur.Jp2k
    with tempfile.TemporaryDirectory(prefix="sgi-jp2k-") as scratch:
        path = Path(scratch) / "layer.j2k"
        kwargs = {}
        if tile_size is not None:
            kwargs["tilesize"] = (tile_size, tile_size)
        if cratios is not None:
            kwargs["cratios"] = [float(c) for c in cratios]
        try:
            writer(
                str(path),
                data=image,
                irreversible=irreversible,
                mct=False,
                numres=resolutions_for(image.shape[:2], tile_size),
                prog="LRCP",
                **kwargs,
            )
        except Exception as exc:  # glymur raises bare Exception subclasses of several kinds
            raise CodecError(f"OpenJPEG could not encode the image: {exc}") from None
        return path.read_bytes()


def encode_lossless(image: np.ndarray, tile_size: int | None = None) -> bytes:
    """Lossless codestream (reversible 5/3 wavelet) of an ``(h, w, 3) uint16`` image.

    ``tile_size`` is the side of the square tiles in pixels (None: one tile).
    """
    image = check_uint16_image(image)
    check_tile_size(tile_size)
    return _write_codestream(image, tile_size, None, irreversible=False)


def encode_with_cratios(
    image: np.ndarray,
    cratios: Sequence[float],
    tile_size: int | None = None,
    layer_tile_parts: bool = False,
) -> bytes:
    """One OpenJPEG encode (9/7, no MCT) with the given per-layer compression ratios.

    ``cratios`` are decreasing, one per quality layer, relative to the raw
    16-bit samples (``h * w * 3 * 2`` bytes): 120 is 0.4 bits per pixel.
    ``layer_tile_parts`` writes each tile as one tile-part per quality layer
    (tile-part k holds quality layer k), so a slice can be a (tile, quality layer) unit.  No
    rate check: :func:`encode_lossy` is the one to use.
    """
    image = check_uint16_image(image)
    check_tile_size(tile_size)
    cratios = [float(c) for c in cratios]
    if not cratios or any(c <= 1 for c in cratios) or any(np.diff(cratios) >= 0):
        raise CodecError(f"compression ratios must be > 1 and decreasing, got {cratios}")
    codestream = _write_codestream(image, tile_size, cratios, True, layer_tile_parts)
    if layer_tile_parts:
        parts = Codestream.parse(codestream).tile_parts
        if any(p.parts != len(cratios) for p in parts):
            raise CodecError(
                "OpenJPEG did not divide the tiles into one tile-part per quality layer"
            )
    return codestream


def decode(
    codestream: bytes, quality_layers: int | None = None, shape: tuple[int, int] | None = None
) -> np.ndarray:
    """Decode a codestream to ``(h, w, 3) uint16``.

    ``quality_layers`` decodes only the first that many quality layers (None: all).
    ``shape`` is the ``(h, w)`` the caller expects (from its own header).
    The codestream is parsed (and so validated) by this module first, and
    the image size its SIZ marker declares is checked against ``shape`` and
    :data:`MAX_DECODE_PIXELS` before OpenJPEG allocates anything: one bit
    flipped in a width behind valid CRCs made it allocate 3.35 GB.  Tiles
    with no tile-part decode as zeros.
    """
    import glymur

    parsed = Codestream.parse(codestream)
    grid = parsed.grid
    if shape is not None and (grid.height, grid.width) != tuple(shape):
        raise CodecError(
            f"the codestream says {grid.width} x {grid.height}, expected {shape[1]} x {shape[0]}"
        )
    if grid.width * grid.height > MAX_DECODE_PIXELS:
        raise CodecError(
            f"the codestream says {grid.width} x {grid.height}, more than the "
            f"{MAX_DECODE_PIXELS} pixels of the largest layer sgi encode writes"
        )
    if grid.components != 3 or any(d != 16 or s for d, s in grid.depths):
        raise CodecError(f"expected 3 unsigned 16-bit components, got {grid.depths}")
    if quality_layers is not None and quality_layers < 1:
        raise CodecError(f"quality layers to decode must be >= 1, got {quality_layers}")
    with tempfile.TemporaryDirectory(prefix="sgi-jp2k-") as scratch:
        path = Path(scratch) / "layer.j2k"
        path.write_bytes(bytes(codestream))
        try:
            with warnings.catch_warnings():
                # glymur warns (UserWarning) about what OpenJPEG then fails on.
                warnings.simplefilter("ignore", UserWarning)
                jp2 = glymur.Jp2k(str(path))
                total = parsed.quality_layers
                if quality_layers is not None and quality_layers < total:
                    jp2.layer = quality_layers  # OpenJPEG's cp_layer: this many quality layers
                image = jp2[:]
        except Exception as exc:  # OpenJPEG errors surface as several exception types
            raise CodecError(f"OpenJPEG could not decode the codestream: {exc}") from None
    expected = (parsed.grid.height, parsed.grid.width, 3)
    if image.shape != expected or image.dtype != np.uint16:
        raise CodecError(f"decoded {image.dtype} {image.shape}, expected uint16 {expected}")
    return image
