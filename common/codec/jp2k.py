"""JPEG 2000 layer codec: 16-bit quantization, rate-controlled encoding, tile slicing.

Every layer image (a geometry image or a spectral layer, ``(h, w, 3)``) is
quantized to 16 bits per channel with its own per-channel range and coded as
one raw JPEG 2000 codestream (``.j2k``, no JP2 boxes: the ``.sgi`` container
carries the metadata) by OpenJPEG through glymur:

- irreversible 9/7 wavelet, no multi-component transform (x, y, z are not
  colours), one or more quality layers, tiles of ``tile_size`` pixels; or the
  reversible 5/3 wavelet for the lossless mode;
- rate control to a byte target: OpenJPEG's own allocation misses small-tile
  targets (its ratio ignores marker and packet-header overhead), so
  :func:`encode_lossy` searches the compression ratio by the secant method on
  log(size) until the codestream is within :data:`~common.constants.JP2K_RATE_TOLERANCE`
  of the target, and checks that the decoded PSNR is plausible;
- rate across tiles: OpenJPEG gives every tile the same share of the bytes,
  which wastes them on flat tiles; :func:`encode_lossy` also builds the
  codestream from a ladder of encodes, one rate per tile chosen for the least
  total squared error (0.4-2 dB better at the same bytes with 32-128 pixel
  tiles on a 256 x 256 geometry-like image), and keeps the better of the two;
- slicing: :func:`split_slices` cuts a codestream into its main header and one
  slice per tile (the tile's whole tile-parts, the GOM slices of section 6 of
  the paper) or, for ``layer_tile_parts`` encodes (one tile-part per quality
  layer), one slice per (tile, layer); :func:`splice_slices` puts any subset
  back into a decodable codestream and returns the mask of pixels whose tile
  is missing and how many layers every tile kept.

The codestream parser is this module's own (struct, big-endian, every length
checked against the buffer); malformed input raises :class:`CodecError`.
Measured with OpenJPEG 2.5 (and checked by the tests): a tile whose
tile-parts are all absent decodes as zeros and every other tile exactly as
before (tiles are coded independently); a tile cut after its k-th tile-part
decodes exactly as the first k quality layers whatever TNsot says; a gap in a
tile's TPsot sequence makes OpenJPEG fail ("Invalid tile part index"), so the
splice keeps each tile's leading run of tile-parts and the parser rejects gaps.

SOP/EPH markers are never written: OpenJPEG does not count them in its rate
allocation, so with small tiles and several quality layers they overshoot the
target several times over and the image collapses to 13-18 dB (measured with
``python -m bench.jp2k_tiles``); slices are recovered whole by the FEC layer
or not at all, so the markers would buy nothing.
"""

from __future__ import annotations

import math
import struct
import tempfile
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from sgi.codec.constants import (
    JP2K_COLLAPSE_MARGIN_DB,
    JP2K_MAX_RATE_ITERATIONS,
    JP2K_MAX_RESOLUTIONS,
    JP2K_RATE_TOLERANCE,
    JP2K_TILE_LADDER,
)
from sgi.errors import CodecError

#: Largest quantized value: 16 bits per channel.
QUANT_MAX = 65535

# Marker codes (ITU-T T.800 Table A.2).
SOC, SOT, SOD, EOC = 0xFF4F, 0xFF90, 0xFF93, 0xFFD9
SIZ, COD, QCD = 0xFF51, 0xFF52, 0xFF5C
TLM, PLM, PPM = 0xFF55, 0xFF57, 0xFF60
#: Main-header markers that index tile-parts and so go stale when some are removed.
_TILE_INDEXING_MARKERS = (TLM, PLM)
#: Markers without a length field (T.800 A.1.3; 0xFF30-0xFF3F are reserved ones).
_MARKERS_WITHOUT_LENGTH = {SOC, SOD, EOC} | set(range(0xFF30, 0xFF40))

_SOT_LENGTH = 12  # marker (2) + Lsot (2) + Isot (2) + Psot (4) + TPsot (1) + TNsot (1)


# --------------------------------------------------------------------------- #
# Quantization


def quantize(image: np.ndarray) -> tuple[np.ndarray, dict]:
    """Quantize a float image to 16 bits per channel, each channel with its own range.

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
        ``{"min": [c floats], "max": [c floats]}``, what :func:`dequantize` needs.
        The rounding error is at most ``(max_c - min_c) / 65535 / 2``.
    """
    image = np.asarray(image, dtype=np.float64)
    if image.ndim != 3 or image.shape[0] == 0 or image.shape[1] == 0:
        raise CodecError(f"expected an (h, w, c) image, got shape {image.shape}")
    if not np.all(np.isfinite(image)):
        raise CodecError("image has NaN or infinite values")
    low = image.min(axis=(0, 1))
    high = image.max(axis=(0, 1))
    span = high - low
    scale = np.divide(QUANT_MAX, span, out=np.zeros_like(span), where=span > 0)
    quantized = np.rint((image - low) * scale).clip(0, QUANT_MAX).astype(np.uint16)
    return quantized, {"min": low.tolist(), "max": high.tolist()}


def dequantize(quantized: np.ndarray, header: dict) -> np.ndarray:
    """Inverse of :func:`quantize`: ``(h, w, c) uint16`` and its header to ``float64``."""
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
    return low + quantized.astype(np.float64) * ((high - low) / QUANT_MAX)


def psnr_uint16(reference: np.ndarray, other: np.ndarray) -> float:
    """PSNR in dB of two ``(h, w, c) uint16`` images, peak 65535 (inf when equal)."""
    diff = reference.astype(np.float64) - other.astype(np.float64)
    mse = float(np.mean(diff * diff))
    return math.inf if mse == 0 else 10.0 * math.log10(QUANT_MAX**2 / mse)


def flat_psnr_uint16(image: np.ndarray) -> float:
    """PSNR of the image against its own per-channel mean (three numbers' worth)."""
    mean = image.reshape(-1, image.shape[-1]).mean(axis=0)
    mse = float(np.mean((image.astype(np.float64) - mean) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(QUANT_MAX**2 / mse)


def tile_mean_psnr_uint16(image: np.ndarray, tile_size: int | None) -> float:
    """PSNR of the image against its per-tile, per-channel means (rounded to uint16).

    What a handful of bytes per tile buys: any working encode at a budget that
    fits the tiles' headers does better; OpenJPEG's collapsed ones do not.
    ``image : (h, w, c) uint16``; ``tile_size`` None is one tile.
    """
    h, w, c = image.shape
    side = max(h, w) if tile_size is None else tile_size
    across = -(-w // side)
    labels = ((np.arange(h) // side)[:, None] * across + (np.arange(w) // side)[None, :]).ravel()
    values = image.reshape(-1, c).astype(np.float64)
    counts = np.bincount(labels)
    means = np.stack(
        [np.bincount(labels, values[:, k], counts.size) for k in range(c)], axis=1
    ) / counts[:, None].clip(1)
    return psnr_uint16(image, np.rint(means[labels]).reshape(h, w, c).astype(np.uint16))


def check_plausible(
    image: np.ndarray,
    decoded: np.ndarray,
    tile_size: int | None,
    margin_db: float = JP2K_COLLAPSE_MARGIN_DB,
) -> float:
    """Raise :class:`CodecError` if a lossy decode looks like OpenJPEG's collapse.

    The decode's PSNR must be at least :func:`tile_mean_psnr_uint16` minus
    ``margin_db``.  Returns the decode's PSNR.
    """
    quality = psnr_uint16(image, decoded)
    floor = tile_mean_psnr_uint16(image, tile_size) - margin_db
    if quality < floor:
        raise CodecError(
            f"decode at {quality:.1f} dB is below the {floor + margin_db:.1f} dB of the "
            f"per-tile mean image (tile {tile_size}): OpenJPEG's rate allocation collapsed"
        )
    return quality


# --------------------------------------------------------------------------- #
# Encoding and decoding through glymur


def _check_uint16_image(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint16 or image.ndim != 3 or image.shape[2] != 3:
        raise CodecError(f"expected an (h, w, 3) uint16 image, got {image.dtype} {image.shape}")
    if min(image.shape[:2]) < 1:
        raise CodecError(f"empty image {image.shape}")
    return np.ascontiguousarray(image)


def resolutions_for(shape: tuple[int, int], tile_size: int | None) -> int:
    """Wavelet resolution levels: as many as the smallest of tile and image allows
    (at least one sample at the coarsest level), at most JP2K_MAX_RESOLUTIONS."""
    side = min(shape) if tile_size is None else min(min(shape), tile_size)
    return int(max(1, min(JP2K_MAX_RESOLUTIONS, math.floor(math.log2(side)) + 1)))


def _layer_tile_part_writer():
    """glymur's writer with OpenJPEG's tile-part division by layer (``opj_compress -TP L``).

    glymur does not expose ``tp_on``/``tp_flag`` of ``opj_cparameters_t``, so
    this sets them after glymur fills the structure (a private hook, checked
    by the tests: every tile must come out with one tile-part per layer).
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

    writer = _layer_tile_part_writer() if layer_tile_parts else glymur.Jp2k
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
    image = _check_uint16_image(image)
    _check_tile_size(tile_size)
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
    (tile-part k holds layer k), so a slice can be a (tile, layer) unit.  No
    rate check: :func:`encode_lossy` is the one to use.
    """
    image = _check_uint16_image(image)
    _check_tile_size(tile_size)
    cratios = [float(c) for c in cratios]
    if not cratios or any(c <= 1 for c in cratios) or any(np.diff(cratios) >= 0):
        raise CodecError(f"compression ratios must be > 1 and decreasing, got {cratios}")
    codestream = _write_codestream(image, tile_size, cratios, True, layer_tile_parts)
    if layer_tile_parts:
        parts = Codestream.parse(codestream).tile_parts
        if any(p.parts != len(cratios) for p in parts):
            raise CodecError("OpenJPEG did not divide the tiles into one tile-part per layer")
    return codestream


def _check_tile_size(tile_size: int | None) -> None:
    if tile_size is not None and (int(tile_size) != tile_size or tile_size < 1):
        raise CodecError(f"tile size must be a positive integer, got {tile_size!r}")


@dataclass(frozen=True)
class LossyEncoding:
    """Result of :func:`encode_lossy`.

    ``codestream`` is the ``.j2k`` bytes, ``decoded`` its full decode
    ``(h, w, 3) uint16``, ``psnr_db`` against the input.  ``allocation`` is
    ``"uniform"`` (one OpenJPEG encode, every tile at the same ratio) or
    ``"tiles"`` (tiles from several encodes, chosen across the image);
    ``tile_cratios : (tiles,) float64`` is the last layer's ratio each tile was
    coded at, ``encodes`` how many OpenJPEG encodes it took.
    """

    codestream: bytes
    decoded: np.ndarray
    psnr_db: float
    target_bytes: int
    allocation: str
    tile_cratios: np.ndarray
    encodes: int

    @property
    def size_error(self) -> float:
        """Relative miss of the target, ``len / target - 1``."""
        return len(self.codestream) / self.target_bytes - 1.0


def _layer_ratios(log_ratio: float, fractions: np.ndarray) -> list[float]:
    """Per-layer ratios keeping the layers' byte shares, last layer at ``exp(log_ratio)``."""
    return [math.exp(log_ratio) / f for f in fractions]


def _search_uniform_ratio(
    image: np.ndarray,
    target_bytes: int,
    tile_size: int | None,
    fractions: np.ndarray,
    tolerance: float,
    max_encodes: int,
    layer_tile_parts: bool,
) -> tuple[float, bytes, int]:
    """Secant search of one ratio for all tiles: ``(log ratio, codestream, encodes)``.

    Works on g(x) = log size(exp x) - log target, x the log of the last layer's
    ratio; size is close to raw / ratio, so the first step uses slope -1.
    """
    raw_bytes = image.size * 2
    log_target = math.log(target_bytes)
    x = math.log(raw_bytes / target_bytes)
    tried: list[tuple[float, float, bytes]] = []  # (x, g, codestream)
    for _ in range(max_encodes):
        if _layer_ratios(x, fractions)[-1] <= 1.0:
            break
        codestream = encode_with_cratios(
            image, _layer_ratios(x, fractions), tile_size, layer_tile_parts
        )
        g = math.log(len(codestream)) - log_target
        tried.append((x, g, codestream))
        if abs(len(codestream) / target_bytes - 1.0) <= tolerance:
            break
        below = [t for t in tried if t[1] < 0]
        above = [t for t in tried if t[1] > 0]
        if not below and len(above) >= 2:
            # A ratio four times higher that saves under 1 %: the headers alone
            # (SOT, SOD, empty packets of every tile) are above the target.
            (xl, gl, _), (xh, gh, _) = min(above), max(above)
            if xh - xl >= math.log(4) and gl - gh < 0.01:
                break
        if below and above:
            # Bracketed: secant between the closest pair, kept inside the bracket.
            xa, ga, _ = max(below, key=lambda t: t[1])
            xb, gb, _ = min(above, key=lambda t: t[1])
            step = xb - gb * (xa - xb) / (ga - gb) if ga != gb else 0.5 * (xa + xb)
            lo, hi = min(xa, xb), max(xa, xb)
            x = step if lo < step < hi else 0.5 * (xa + xb)
        elif len(tried) >= 2 and tried[-1][1] != tried[-2][1]:
            (x0, g0, _), (x1, g1, _) = tried[-2], tried[-1]
            slope = (g1 - g0) / (x1 - x0)
            x = x1 - g1 / slope if slope < 0 else x1 + (1.0 if g1 > 0 else -1.0)
        else:
            x = x + g
    best = min(tried, key=lambda t: abs(t[1]), default=None)
    if best is None or abs(len(best[2]) / target_bytes - 1.0) > tolerance:
        got = "no encode" if best is None else f"closest {len(best[2])} bytes"
        raise CodecError(
            f"cannot meet {target_bytes} bytes within {tolerance:.0%} "
            f"(tile {tile_size}, {len(fractions)} layers, {len(tried)} encodes, {got})"
        )
    return best[0], best[2], len(tried)


def _allocate_across_tiles(
    image: np.ndarray,
    target_bytes: int,
    tile_size: int,
    fractions: np.ndarray,
    tolerance: float,
    log_ratio: float,
    max_bytes: int,
    layer_tile_parts: bool,
    uniform: tuple[bytes, np.ndarray],
) -> tuple[bytes, np.ndarray, int] | None:
    """Choose each tile's ratio from a ladder of encodes to minimize the total error.

    OpenJPEG gives every tile the same share of the budget (its rate
    allocation is per tile), so flat tiles waste bytes that detailed ones
    need.  Tiles are coded independently under one main header, so a tile's
    tile-parts from any encode of the ladder fit any other: we encode the
    image at :data:`~common.constants.JP2K_TILE_LADDER` ratios around the
    uniform one, measure every tile's squared error and bytes in each, and
    pick one rung per tile by a Lagrangian sweep (equal slope) for the least
    total error with at least ``target * (1 - tolerance)`` and at most
    ``max_bytes`` bytes.

    ``uniform`` is the ``(codestream, decoded)`` of the uniform encode at
    ``log_ratio``, reused as the ladder's middle rung.  Returns
    ``(codestream, tile_cratios, encodes)``, or None when the rungs' main
    headers differ or no choice lands within the tolerance.
    """
    rungs = log_ratio + np.log(2.0) * np.asarray(JP2K_TILE_LADDER)
    sizes, errors, parts, header = [], [], [], None
    tile_map = None
    encodes = 0
    for x in rungs:
        ratios = _layer_ratios(float(x), fractions)
        if ratios[-1] <= 1.0:
            continue
        if x == log_ratio:
            codestream, decoded = uniform
        else:
            codestream = encode_with_cratios(image, ratios, tile_size, layer_tile_parts)
            decoded = decode(codestream)
            encodes += 1
        rung_header, slices = split_slices(codestream)
        if header is None:
            header = rung_header
            grid = Codestream.parse(codestream).grid
            tile_map = grid.tile_index_map().ravel()
        if rung_header != header or len(slices) != grid.tile_count:
            return None
        diff = decoded.astype(np.float64) - image
        errors.append(np.bincount(tile_map, (diff * diff).sum(axis=2).ravel(), grid.tile_count))
        sizes.append([len(s) for s in slices])
        parts.append(slices)
    if len(parts) < 2:
        return None
    bytes_ = np.array(sizes, dtype=np.float64).T  # (tiles, rungs)
    sse = np.array(errors).T
    fixed = len(header) + 2
    # Sweep lambda over every useful slope; each gives one choice per tile.
    slopes = np.geomspace(1e-6, 1e12, 721) * (sse.max() / max(bytes_.max(), 1.0))
    cost = sse[None, :, :] + slopes[:, None, None] * bytes_[None, :, :]
    choice = np.argmin(cost, axis=2)  # (slopes, tiles)
    rows = np.arange(bytes_.shape[0])
    totals = bytes_[rows, choice].sum(axis=1) + fixed
    total_sse = sse[rows, choice].sum(axis=1)
    # Never more bytes than the uniform encode spent (or the target, if it spent less).
    ok = (totals >= target_bytes * (1.0 - tolerance)) & (totals <= max_bytes)
    if not ok.any():
        return None
    best = np.flatnonzero(ok)[np.argmin(total_sse[ok])]
    picked = choice[best]
    codestream = splice_slices(header, [parts[k][t] for t, k in enumerate(picked)]).codestream
    used = [x for x in rungs if _layer_ratios(float(x), fractions)[-1] > 1.0]
    return codestream, np.exp(np.asarray(used))[picked], encodes


def encode_lossy(
    image: np.ndarray,
    target_bytes: int,
    tile_size: int | None = None,
    layer_fractions: Sequence[float] = (1.0,),
    tolerance: float = JP2K_RATE_TOLERANCE,
    max_encodes: int = JP2K_MAX_RATE_ITERATIONS,
    collapse_margin_db: float = JP2K_COLLAPSE_MARGIN_DB,
    allocation: str = "tiles",
    layer_tile_parts: bool = False,
) -> LossyEncoding:
    """Encode to ``target_bytes`` within ``tolerance`` (relative), checking the decode.

    Parameters
    ----------
    image : (h, w, 3) uint16
    target_bytes : int
        Size of the whole codestream (headers included).
    tile_size : int or None
        Side of the square tiles (GOM slices); None is one tile.
    layer_fractions : increasing floats ending in 1.0
        Cumulative share of the target taken by each quality layer: (0.25, 0.5,
        1.0) asks for three layers at a quarter, a half and all of the bytes.
        The ratios keep these proportions while the total is searched.
    tolerance : float
        Accepted ``|size / target - 1|``.
    max_encodes : int
        Encodes the uniform-ratio search may spend before giving up.
    collapse_margin_db : float
        The decode must be at most this far below the per-tile-mean image
        (:func:`check_plausible`); OpenJPEG's collapsed encodes are far below.
    allocation : {"tiles", "uniform"}
        ``"uniform"``: one ratio for every tile, OpenJPEG's own allocation.
        ``"tiles"`` (with more than one tile): also try a ratio per tile
        chosen across the image (:func:`_allocate_across_tiles`) and keep
        whichever decodes better.
    layer_tile_parts : bool
        One tile-part per quality layer (see :func:`encode_with_cratios`), so
        :func:`split_slices` with ``per_tile_part=True`` gives (tile, layer)
        slices and a tile whose later layers are lost decodes at fewer layers.

    Raises
    ------
    CodecError
        When no encode lands within the tolerance (for instance a target
        below the headers' own size), or the accepted one decodes implausibly.
    """
    image = _check_uint16_image(image)
    _check_tile_size(tile_size)
    fractions = np.asarray(layer_fractions, dtype=np.float64)
    if (
        fractions.ndim != 1
        or fractions.size == 0
        or not np.isclose(fractions[-1], 1.0)
        or np.any(fractions <= 0)
        or np.any(np.diff(fractions) <= 0)
    ):
        raise CodecError(f"layer fractions must increase to 1.0, got {list(layer_fractions)}")
    if allocation not in ("tiles", "uniform"):
        raise CodecError(f"allocation must be 'tiles' or 'uniform', got {allocation!r}")
    raw_bytes = image.size * 2
    if not 0 < target_bytes < raw_bytes:
        raise CodecError(f"target {target_bytes} bytes is not below the raw {raw_bytes} bytes")

    log_ratio, codestream, encodes = _search_uniform_ratio(
        image, target_bytes, tile_size, fractions, tolerance, max_encodes, layer_tile_parts
    )
    decoded = decode(codestream)
    quality = psnr_uint16(image, decoded)
    tiles = Codestream.parse(codestream).grid.tile_count
    result = LossyEncoding(
        codestream=codestream,
        decoded=decoded,
        psnr_db=quality,
        target_bytes=int(target_bytes),
        allocation="uniform",
        tile_cratios=np.full(tiles, math.exp(log_ratio)),
        encodes=encodes,
    )
    if allocation == "tiles" and tiles > 1:
        cap = max(int(target_bytes), len(codestream))
        found = _allocate_across_tiles(
            image,
            target_bytes,
            tile_size,
            fractions,
            tolerance,
            log_ratio,
            cap,
            layer_tile_parts,
            (codestream, decoded),
        )
        if found is not None:
            codestream, tile_cratios, more = found
            encodes += more
            decoded = decode(codestream)
            quality = psnr_uint16(image, decoded)
            if quality > result.psnr_db:
                result = LossyEncoding(
                    codestream=codestream,
                    decoded=decoded,
                    psnr_db=quality,
                    target_bytes=int(target_bytes),
                    allocation="tiles",
                    tile_cratios=tile_cratios,
                    encodes=encodes,
                )
            else:
                result = replace(result, encodes=encodes)
    check_plausible(image, result.decoded, tile_size, collapse_margin_db)
    return result


def decode(codestream: bytes, layers: int | None = None) -> np.ndarray:
    """Decode a codestream to ``(h, w, 3) uint16``.

    ``layers`` decodes only the first that many quality layers (None: all).
    The codestream is parsed (and so validated) by this module first; tiles
    with no tile-part decode as zeros.
    """
    import glymur

    parsed = Codestream.parse(codestream)
    if parsed.grid.components != 3 or any(d != 16 or s for d, s in parsed.grid.depths):
        raise CodecError(f"expected 3 unsigned 16-bit components, got {parsed.grid.depths}")
    if layers is not None and layers < 1:
        raise CodecError(f"quality layers to decode must be >= 1, got {layers}")
    with tempfile.TemporaryDirectory(prefix="sgi-jp2k-") as scratch:
        path = Path(scratch) / "layer.j2k"
        path.write_bytes(bytes(codestream))
        try:
            with warnings.catch_warnings():
                # glymur warns (UserWarning) about what OpenJPEG then fails on.
                warnings.simplefilter("ignore", UserWarning)
                jp2 = glymur.Jp2k(str(path))
                total = parsed.quality_layers
                if layers is not None and layers < total:
                    jp2.layer = layers  # OpenJPEG's cp_layer: decode this many layers
                image = jp2[:]
        except Exception as exc:  # OpenJPEG errors surface as several exception types
            raise CodecError(f"OpenJPEG could not decode the codestream: {exc}") from None
    expected = (parsed.grid.height, parsed.grid.width, 3)
    if image.shape != expected or image.dtype != np.uint16:
        raise CodecError(f"decoded {image.dtype} {image.shape}, expected uint16 {expected}")
    return image


# --------------------------------------------------------------------------- #
# Codestream parsing


@dataclass(frozen=True)
class TileGrid:
    """Image and tile geometry from the SIZ marker (T.800 B.3), in image pixels.

    ``depths`` is ``((bits, signed), ...)`` per component.
    """

    width: int
    height: int
    x_offset: int
    y_offset: int
    tile_width: int
    tile_height: int
    tile_x_offset: int
    tile_y_offset: int
    components: int
    depths: tuple[tuple[int, bool], ...]

    @property
    def tiles_across(self) -> int:
        return -(-(self.x_offset + self.width - self.tile_x_offset) // self.tile_width)

    @property
    def tiles_down(self) -> int:
        return -(-(self.y_offset + self.height - self.tile_y_offset) // self.tile_height)

    @property
    def tile_count(self) -> int:
        return self.tiles_across * self.tiles_down

    def tile_bounds(self, tile: int) -> tuple[int, int, int, int]:
        """``(row0, row1, col0, col1)`` of tile ``tile`` in image pixels (half-open)."""
        p, q = tile % self.tiles_across, tile // self.tiles_across
        x0 = max(self.tile_x_offset + p * self.tile_width, self.x_offset) - self.x_offset
        x1 = min(self.tile_x_offset + (p + 1) * self.tile_width, self.x_offset + self.width)
        y0 = max(self.tile_y_offset + q * self.tile_height, self.y_offset) - self.y_offset
        y1 = min(self.tile_y_offset + (q + 1) * self.tile_height, self.y_offset + self.height)
        return y0, y1 - self.y_offset, x0, x1 - self.x_offset

    def tile_index_map(self) -> np.ndarray:
        """``(height, width) int64``: the tile index of every pixel."""
        rows = (np.arange(self.height) + self.y_offset - self.tile_y_offset) // self.tile_height
        cols = (np.arange(self.width) + self.x_offset - self.tile_x_offset) // self.tile_width
        return rows[:, None] * self.tiles_across + cols[None, :]

    def missing_mask(self, present_tiles: Iterable[int]) -> np.ndarray:
        """``(height, width) bool``: True where the pixel's tile is not in ``present_tiles``."""
        present = np.zeros(self.tile_count, dtype=bool)
        present[np.fromiter(present_tiles, dtype=np.int64)] = True
        return ~present[self.tile_index_map()]


@dataclass(frozen=True)
class TilePart:
    """One tile-part: its SOT fields and its bytes from SOT to the end of its data."""

    tile: int
    part: int
    parts: int  # TNsot: 0 when the encoder did not say
    data: bytes


@dataclass(frozen=True)
class Codestream:
    """A parsed codestream: main header (SOC .. before the first SOT), tile-parts.

    ``bytes(Codestream.parse(b)) == b`` for a codestream whose tile-parts all
    give their length (Psot != 0) and which ends in EOC.
    """

    main_header: bytes
    grid: TileGrid
    quality_layers: int
    tile_parts: tuple[TilePart, ...]

    def __bytes__(self) -> bytes:
        return self.main_header + b"".join(p.data for p in self.tile_parts) + struct.pack(">H", EOC)

    @classmethod
    def parse(cls, data: bytes) -> Codestream:
        """Parse and validate; raises :class:`CodecError` on anything malformed."""
        data = bytes(data)
        main_end, grid, layers = _parse_main_header(data)
        parts = []
        offset = main_end
        seen_parts: dict[int, int] = {}
        while True:
            if offset + 2 > len(data):
                raise CodecError(f"codestream ends at byte {len(data)} without an EOC marker")
            (marker,) = struct.unpack_from(">H", data, offset)
            if marker == EOC:
                if offset + 2 != len(data):
                    raise CodecError(f"{len(data) - offset - 2} bytes after the EOC marker")
                break
            if marker != SOT:
                raise CodecError(f"expected SOT or EOC at byte {offset}, found 0x{marker:04X}")
            part = _parse_tile_part(data, offset, grid)
            expected = seen_parts.get(part.tile, 0)
            if part.part != expected:
                raise CodecError(
                    f"tile {part.tile}: tile-part {part.part} where {expected} was expected"
                )
            seen_parts[part.tile] = expected + 1
            parts.append(part)
            offset += len(part.data)
        return cls(main_header=data[:main_end], grid=grid, quality_layers=layers,
                   tile_parts=tuple(parts))  # fmt: skip


def _segment(data: bytes, offset: int, limit: int) -> tuple[int, int]:
    """Marker and total size (marker included) of the marker segment at ``offset``."""
    if offset + 2 > limit:
        raise CodecError(f"truncated marker at byte {offset}")
    (marker,) = struct.unpack_from(">H", data, offset)
    if marker < 0xFF01:
        raise CodecError(f"expected a marker at byte {offset}, found 0x{marker:04X}")
    if marker in _MARKERS_WITHOUT_LENGTH:
        return marker, 2
    if offset + 4 > limit:
        raise CodecError(f"truncated length of marker 0x{marker:04X} at byte {offset}")
    (length,) = struct.unpack_from(">H", data, offset + 2)
    if length < 2 or offset + 2 + length > limit:
        raise CodecError(
            f"marker 0x{marker:04X} at byte {offset}: length {length} runs past byte {limit}"
        )
    return marker, 2 + length


def _parse_siz(data: bytes, offset: int, size: int) -> TileGrid:
    if size < 2 + 38:
        raise CodecError(f"SIZ marker too short ({size - 2} bytes)")
    (_, _, xsiz, ysiz, xo, yo, xt, yt, xto, yto, csiz) = struct.unpack_from(
        ">HHIIIIIIIIH", data, offset + 2
    )
    if size != 2 + 38 + 3 * csiz or csiz < 1:
        raise CodecError(f"SIZ length {size - 2} does not match {csiz} components")
    if not (xsiz > xo and ysiz > yo and xt > 0 and yt > 0):
        raise CodecError(f"SIZ describes an empty image or tile ({xsiz}x{ysiz}, tile {xt}x{yt})")
    if not (xto <= xo and yto <= yo and xto + xt > xo and yto + yt > yo):
        raise CodecError("SIZ tile offsets do not cover the image origin")
    comps = struct.unpack_from(f">{3 * csiz}B", data, offset + 40)
    depths = []
    for ssiz, dx, dy in zip(comps[0::3], comps[1::3], comps[2::3], strict=True):
        bits = (ssiz & 0x7F) + 1
        if bits > 38 or dx != 1 or dy != 1:
            raise CodecError(f"unsupported component: {bits} bits, subsampling {dx}x{dy}")
        depths.append((bits, bool(ssiz & 0x80)))
    grid = TileGrid(
        width=xsiz - xo, height=ysiz - yo, x_offset=xo, y_offset=yo,
        tile_width=xt, tile_height=yt, tile_x_offset=xto, tile_y_offset=yto,
        components=csiz, depths=tuple(depths),
    )  # fmt: skip
    if grid.tile_count > 65535:
        raise CodecError(f"{grid.tile_count} tiles, more than a codestream can index")
    return grid


def _parse_main_header(data: bytes, standalone: bool = False) -> tuple[int, TileGrid, int]:
    """End offset of the main header, its tile grid and number of quality layers.

    ``standalone``: ``data`` is a main header alone (it ends where SOT would start).
    """
    if len(data) < 2 or struct.unpack_from(">H", data, 0)[0] != SOC:
        raise CodecError("not a JPEG 2000 codestream: no SOC marker")
    offset = 2
    grid = None
    layers = None
    have_qcd = False
    while True:
        if standalone and offset == len(data):
            break
        marker, size = _segment(data, offset, len(data))
        if marker == SOT:
            if standalone:
                raise CodecError(f"SOT inside a main header at byte {offset}")
            break
        if marker in (SOC, SOD, EOC):
            raise CodecError(f"marker 0x{marker:04X} inside the main header at byte {offset}")
        if grid is None and marker != SIZ:
            raise CodecError(f"first main-header marker is 0x{marker:04X}, not SIZ")
        if marker == SIZ:
            if grid is not None:
                raise CodecError("second SIZ marker")
            grid = _parse_siz(data, offset, size)
        elif marker == COD:
            if size < 2 + 12:
                raise CodecError(f"COD marker too short ({size - 2} bytes)")
            (layers,) = struct.unpack_from(">H", data, offset + 6)
            if layers < 1:
                raise CodecError("COD says zero quality layers")
        elif marker == QCD:
            have_qcd = True
        elif marker == PPM:
            # Packed packet headers for all tiles: removing tile-parts would leave
            # them pointing at the wrong packets.  OpenJPEG never writes PPM here.
            raise CodecError("codestreams with PPM (packed packet headers) are not supported")
        offset += size
    if layers is None or not have_qcd:
        raise CodecError("main header lacks a COD or QCD marker")
    return offset, grid, layers


def _parse_tile_part(data: bytes, offset: int, grid: TileGrid) -> TilePart:
    if offset + _SOT_LENGTH > len(data):
        raise CodecError(f"truncated SOT marker at byte {offset}")
    _, lsot, isot, psot, tpsot, tnsot = struct.unpack_from(">HHHIBB", data, offset)
    if lsot != 10:
        raise CodecError(f"SOT at byte {offset} has length {lsot}, not 10")
    if isot >= grid.tile_count:
        raise CodecError(f"SOT at byte {offset}: tile {isot} of {grid.tile_count}")
    if tnsot and tpsot >= tnsot:
        raise CodecError(f"SOT at byte {offset}: tile-part {tpsot} of {tnsot}")
    if psot == 0:
        # "Until EOC": only legal for the last tile-part of the codestream.
        end = len(data) - 2
        if end < offset or struct.unpack_from(">H", data, end)[0] != EOC:
            raise CodecError("last tile-part runs to the end but the codestream lacks EOC")
        psot = end - offset
    if psot < _SOT_LENGTH + 2 or offset + psot > len(data):
        raise CodecError(
            f"tile-part at byte {offset} claims {psot} bytes, {len(data) - offset} remain"
        )
    end = offset + psot
    cursor = offset + _SOT_LENGTH
    while True:
        marker, size = _segment(data, cursor, end)
        if marker == SOD:
            break
        if marker in (SOC, SOT, EOC, SIZ):
            raise CodecError(f"marker 0x{marker:04X} inside a tile-part header at byte {cursor}")
        cursor += size
    part_bytes = bytearray(data[offset:end])
    struct.pack_into(">I", part_bytes, 6, psot)  # a Psot of 0 becomes the real length
    return TilePart(tile=isot, part=tpsot, parts=tnsot, data=bytes(part_bytes))


# --------------------------------------------------------------------------- #
# Slices: one per tile, any subset back into a codestream


def _strip_tile_indexing(main_header: bytes) -> bytes:
    """The main header without TLM/PLM, which index tile-parts that may be removed."""
    kept = [main_header[:2]]
    offset = 2
    while offset < len(main_header):
        marker, size = _segment(main_header, offset, len(main_header))
        if marker not in _TILE_INDEXING_MARKERS:
            kept.append(main_header[offset : offset + size])
        offset += size
    return b"".join(kept)


def split_slices(codestream: bytes, per_tile_part: bool = False) -> tuple[bytes, list[bytes]]:
    """Cut a codestream into its main header and slices of whole tile-parts.

    Parameters
    ----------
    codestream : bytes
    per_tile_part : bool
        False: one slice per tile present (all its tile-parts, in order).
        True: one slice per tile-part, in codestream order; with
        ``layer_tile_parts`` encodes that is one slice per (tile, layer).

    Returns
    -------
    main_header : bytes
        SOC through the last main-header marker (TLM/PLM dropped).
    slices : list of bytes
        Each starts with an SOT, so it names its own tile and tile-part and
        can be spliced back without any other slice.
    """
    parsed = Codestream.parse(codestream)
    header = _strip_tile_indexing(parsed.main_header)
    if per_tile_part:
        return header, [p.data for p in parsed.tile_parts]
    by_tile: dict[int, list[bytes]] = {}
    for part in parsed.tile_parts:
        by_tile.setdefault(part.tile, []).append(part.data)
    return header, [b"".join(by_tile[t]) for t in sorted(by_tile)]


def slice_tile(slice_bytes: bytes) -> int:
    """Tile index a slice carries (from its first SOT), checked only that far."""
    if len(slice_bytes) < _SOT_LENGTH or struct.unpack_from(">H", slice_bytes, 0)[0] != SOT:
        raise CodecError("a slice must start with an SOT marker")
    return struct.unpack_from(">H", slice_bytes, 4)[0]


@dataclass(frozen=True)
class Spliced:
    """Result of :func:`splice_slices`.

    ``codestream`` decodes with OpenJPEG; ``missing : (h, w) bool`` is True on
    the pixels of tiles with no usable tile-part (they decode as zeros);
    ``tile_parts : (tiles,) int64`` is how many leading tile-parts each tile
    kept (with ``layer_tile_parts`` encodes: its quality layers);
    ``discarded`` counts tile-parts dropped because an earlier one of their
    tile was missing (OpenJPEG refuses a gap: "Invalid tile part index").
    """

    codestream: bytes
    missing: np.ndarray
    tile_parts: np.ndarray
    discarded: int


def splice_slices(main_header: bytes, slices: Iterable[bytes]) -> Spliced:
    """Rebuild a decodable codestream from the main header and any subset of slices.

    Parameters
    ----------
    main_header : bytes
        As returned by :func:`split_slices`.
    slices : iterable of bytes
        Any subset of the slices, in any order; a slice received twice is
        used once.

    Returns
    -------
    Spliced
        Each tile keeps the longest run of its tile-parts from part 0 that is
        present (measured: OpenJPEG decodes a tile cut after part k exactly
        as the first k+1 quality layers, whatever TNsot says, and fails on a
        gap); tiles with no part 0 are missing.

    Raises
    ------
    CodecError
        For malformed slices, two different slices claiming the same
        tile-part, or no usable tile-part at all (OpenJPEG cannot decode a
        codestream without one).
    """
    main_header = bytes(main_header)
    _, grid, _ = _parse_main_header(main_header, standalone=True)
    received: dict[tuple[int, int], TilePart] = {}
    for piece in slices:
        piece = bytes(piece)
        offset = 0
        if not piece:
            raise CodecError("empty slice")
        while offset < len(piece):
            (marker,) = (
                struct.unpack_from(">H", piece, offset) if offset + 2 <= len(piece) else (0,)
            )
            if marker != SOT:
                raise CodecError(f"a slice must be whole tile-parts: no SOT at byte {offset}")
            part = _parse_tile_part(piece, offset, grid)
            key = (part.tile, part.part)
            if key in received and received[key].data != part.data:
                raise CodecError(
                    f"two different slices carry tile {part.tile} tile-part {part.part}"
                )
            received[key] = part
            offset += len(part.data)
    kept: list[TilePart] = []
    counts = np.zeros(grid.tile_count, dtype=np.int64)
    for tile in range(grid.tile_count):
        while (tile, counts[tile]) in received:
            kept.append(received[tile, int(counts[tile])])
            counts[tile] += 1
    if not kept:
        # OpenJPEG rejects a codestream without a tile-part ("Stream too short").
        raise CodecError("no usable slices: the whole image is missing")
    codestream = main_header + b"".join(p.data for p in kept) + struct.pack(">H", EOC)
    Codestream.parse(codestream)  # the assembled stream passes the same checks as any
    return Spliced(
        codestream=codestream,
        missing=grid.missing_mask(np.flatnonzero(counts)),
        tile_parts=counts,
        discarded=len(received) - len(kept),
    )
