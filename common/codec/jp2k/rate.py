"""Rate-controlled lossy encoding: a byte target met, the bytes spent where they help.

- Rate control to a byte target: OpenJPEG's own allocation misses
  small-tile targets (its ratio ignores marker and packet-header overhead),
  so :func:`encode_lossy` searches the compression ratio by the secant
  method on log(size) until the codestream is within
  :data:`~sgi.codec.constants.JP2K_RATE_TOLERANCE` of the target, and checks
  that the decoded PSNR is plausible (:func:`check_plausible`).
- Rate across tiles: OpenJPEG gives every tile the same share of the bytes,
  which wastes them on flat tiles; :func:`encode_lossy` also builds the
  codestream from a ladder of encodes, one rate per tile chosen for the
  least total squared error (0.4-2 dB better at the same bytes with 32-128
  pixel tiles on a 256 x 256 geometry-like image), and keeps the better of
  the two.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from sgi.codec.constants import (
    JP2K_COLLAPSE_MARGIN_DB,
    JP2K_MAX_RATE_ITERATIONS,
    JP2K_RATE_TOLERANCE,
    JP2K_TILE_LADDER,
)
from sgi.codec.jp2k.codestream import Codestream
from sgi.codec.jp2k.openjpeg import (
    check_tile_size,
    check_uint16_image,
    decode,
    encode_with_cratios,
)
from sgi.codec.jp2k.slices import splice_slices, split_slices
from sgi.codec.quantize import QUANT_MAX
from sgi.errors import CodecError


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


def _quality_layer_ratios(log_ratio: float, fractions: np.ndarray) -> list[float]:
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
        if _quality_layer_ratios(x, fractions)[-1] <= 1.0:
            break
        codestream = encode_with_cratios(
            image, _quality_layer_ratios(x, fractions), tile_size, layer_tile_parts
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
    image at :data:`~sgi.codec.constants.JP2K_TILE_LADDER` ratios around the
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
        ratios = _quality_layer_ratios(float(x), fractions)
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
    used = [x for x in rungs if _quality_layer_ratios(float(x), fractions)[-1] > 1.0]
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
        :func:`split_slices` with ``per_tile_part=True`` gives (tile, quality layer)
        slices and a tile whose later layers are lost decodes at fewer layers.

    Raises
    ------
    CodecError
        When no encode lands within the tolerance (for instance a target
        below the headers' own size), or the accepted one decodes implausibly.
    """
    image = check_uint16_image(image)
    check_tile_size(tile_size)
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
