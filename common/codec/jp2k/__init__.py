"""JPEG 2000 for layer images: rate-controlled encoding, the codestream, its slices.

Every layer image (a geometry image or a spectral layer, quantized to
``(h, w, 3) uint16`` by :mod:`sgi.codec.quantize`) is coded as one raw
JPEG 2000 codestream by OpenJPEG.  The package, one concern per module, in
the order the data flows:

- :mod:`~sgi.codec.jp2k.openjpeg`: one OpenJPEG encode (lossless, or at
  given per-quality-layer compression ratios) and the decode, through glymur;
- :mod:`~sgi.codec.jp2k.rate`: :func:`encode_lossy`, a byte target met by a
  secant search of the ratio and a per-tile allocation across the image,
  with the PSNR checks that catch OpenJPEG's collapsed encodes;
- :mod:`~sgi.codec.jp2k.codestream`: the parser (:class:`Codestream`,
  :class:`TileGrid`, :class:`TilePart`), which validates every codestream
  before OpenJPEG sees it;
- :mod:`~sgi.codec.jp2k.slices`: :func:`split_slices` cuts a codestream into
  whole tile-parts, :func:`splice_slices` puts any subset back.

The names below are the package's interface; import them from here
(``from sgi.codec import jp2k``), the modules are its implementation.
"""

from sgi.codec.jp2k.codestream import COM, Codestream, TileGrid, TilePart, strip_markers
from sgi.codec.jp2k.openjpeg import (
    decode,
    encode_lossless,
    encode_with_cratios,
    resolutions_for,
)
from sgi.codec.jp2k.rate import (
    LossyEncoding,
    check_plausible,
    encode_lossy,
    flat_psnr_uint16,
    psnr_uint16,
    tile_mean_psnr_uint16,
)
from sgi.codec.jp2k.slices import Spliced, splice_slices, split_slices, strip_tile_indexing

__all__ = [
    "COM",
    "Codestream",
    "LossyEncoding",
    "Spliced",
    "TileGrid",
    "TilePart",
    "check_plausible",
    "decode",
    "encode_lossless",
    "encode_lossy",
    "encode_with_cratios",
    "flat_psnr_uint16",
    "psnr_uint16",
    "resolutions_for",
    "splice_slices",
    "split_slices",
    "strip_markers",
    "strip_tile_indexing",
    "tile_mean_psnr_uint16",
]
