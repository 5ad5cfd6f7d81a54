"""Rate cost of small JPEG 2000 tiles (GOM slices), to choose the default tile size.

    python -m bench.jp2k_tiles [--size 256] [--blur 2.0] [--mesh common/data/spot.ply]

Test image: a smooth, geometry-like ``(size, size, 3)`` signal made from the
mesh itself.  Every pixel is a direction on the sphere (rows: polar angle at
pixel centres, columns: azimuth, periodic), takes the unit-cube position of
the vertex whose direction from the centroid is nearest (scipy cKDTree), and
the result is Gaussian-blurred (``--blur`` pixels; periodic across the
azimuth seam).  That is the kind of image a geometry image of a star-shaped
surface is, without depending on the parameterization code.

For tile sides 32, 64, 128, 256 and the whole image (one tile), for one
and three quality layers (cumulative byte shares 1/4, 1/2, 1), and for both
rate allocations of :func:`sgi.codec.jp2k.encode_lossy` (``uniform``: OpenJPEG's
equal share per tile; ``tiles``: a rate per tile from a ladder of encodes),
it reports:

- ``rd``: PSNR (16-bit peak) of :func:`sgi.codec.jp2k.encode_lossy` at budgets
  of 0.1 .. 3.2 bits per pixel (bytes = bpp * pixels / 8), with its size
  error and number of encodes; ``null`` where rate control cannot meet the
  budget within 5 % (the tiles' headers alone exceed it);
- ``bytes_for_equal_psnr``: bytes each tiling needs for the PSNR the whole
  image reaches at 0.2, 0.4 and 1.0 bpp (log-bytes interpolation of ``rd``),
  and the ratio to the whole image's bytes: the rate cost of the tiling;
- ``psnr_db_table``: the PSNRs of ``rd`` at a glance (columns = budgets);
- ``openjpeg_raw``: what one plain OpenJPEG encode at the nominal ratio
  (raw / target) gives, with and without SOP/EPH markers: the overshoot and
  the collapse that :func:`~sgi.codec.jp2k.encode_lossy` guards against, and
  whether :func:`~sgi.codec.jp2k.check_plausible` flags it;
- ``layer_tile_parts``: bytes and PSNR with one tile-part per tile against one
  per (tile, quality layer), 3 layers, same target.

Prints one JSON object on stdout; progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

from sgi.codec import jp2k
from sgi.codec.quantize import quantize
from sgi.errors import CodecError

TILE_SIZES = (32, 64, 128, 256, None)
BUDGETS_BPP = (0.1, 0.2, 0.4, 0.8, 1.6, 3.2)
LAYER_CONFIGS = {"1 layer": (1.0,), "3 layers": (0.25, 0.5, 1.0)}
EQUAL_PSNR_AT_BPP = (0.2, 0.4, 0.8)
ALLOCATIONS = ("uniform", "tiles")


def smooth_geometry_image(vertices: np.ndarray, size: int, blur: float) -> np.ndarray:
    """Spherical projection of a mesh's vertices, blurred: ``(size, size, 3) float64``.

    Parameters
    ----------
    vertices : (n, 3) float64
        Positions (any units); the image holds them unchanged per pixel.
    size : int
        Rows and columns.
    blur : float
        Gaussian sigma in pixels (0: none); periodic across the azimuth.
    """
    from scipy.ndimage import gaussian_filter
    from scipy.spatial import cKDTree

    vertices = np.asarray(vertices, dtype=np.float64)
    offsets = vertices - vertices.mean(axis=0)
    directions = offsets / np.linalg.norm(offsets, axis=1, keepdims=True).clip(1e-300)
    theta = (np.arange(size) + 0.5) * (np.pi / size)
    phi = np.arange(size) * (2 * np.pi / size)
    st = np.sin(theta)[:, None]
    grid = np.stack(
        np.broadcast_arrays(st * np.cos(phi), st * np.sin(phi), np.cos(theta)[:, None]), axis=-1
    )
    _, nearest = cKDTree(directions).query(grid.reshape(-1, 3))
    image = vertices[nearest].reshape(size, size, 3)
    if blur > 0:
        image = gaussian_filter(image, sigma=(blur, blur, 0), mode=("nearest", "wrap", "nearest"))
    return image


def _tile_name(tile: int | None) -> str:
    return "whole" if tile is None else str(tile)


def _bytes_for_psnr(points: list[tuple[int, float]], target: float) -> float | None:
    """Interpolate log(bytes) linearly in PSNR over a rate-distortion curve."""
    points = sorted(points)
    for (b0, p0), (b1, p1) in zip(points, points[1:], strict=False):
        if p0 <= target <= p1 and p1 > p0:
            t = (target - p0) / (p1 - p0)
            return math.exp(math.log(b0) + t * (math.log(b1) - math.log(b0)))
    return None


def run(size: int, blur: float, mesh_path: str | None) -> dict:
    from sgi.codec.mesh import load_mesh

    mesh = load_mesh(mesh_path)
    image, header = quantize(smooth_geometry_image(mesh.unit_vertices, size, blur))
    pixels = size * size
    result: dict = {
        "config": {
            "mesh": mesh.source,
            "size": size,
            "blur_px": blur,
            "tile_sizes": [_tile_name(t) for t in TILE_SIZES],
            "budgets_bpp": list(BUDGETS_BPP),
            "layers": {k: list(v) for k, v in LAYER_CONFIGS.items()},
            "flat_psnr_db": round(jp2k.flat_psnr_uint16(image), 2),
            "tile_mean_psnr_db": {
                _tile_name(t): round(jp2k.tile_mean_psnr_uint16(image, t), 2) for t in TILE_SIZES
            },
            "ranges": header,
        },
        "lossless_bytes": {},
        "rd": {},
        "bytes_for_equal_psnr": {},
        "openjpeg_raw": [],
        "layer_tile_parts": [],
    }
    runs = [
        (tile, name, fractions, allocation)
        for tile in TILE_SIZES
        for name, fractions in LAYER_CONFIGS.items()
        for allocation in (ALLOCATIONS if tile is not None else ALLOCATIONS[:1])
    ]
    for tile in TILE_SIZES:
        result["lossless_bytes"][_tile_name(tile)] = len(jp2k.encode_lossless(image, tile))
    t0 = time.perf_counter()
    for done, (tile, name, fractions, allocation) in enumerate(runs, 1):
        rows = []
        for bpp in BUDGETS_BPP:
            target = round(bpp * pixels / 8)
            start = time.perf_counter()
            try:
                enc = jp2k.encode_lossy(image, target, tile, fractions, allocation=allocation)
                rows.append(
                    {
                        "bpp": bpp,
                        "target_bytes": target,
                        "bytes": len(enc.codestream),
                        "size_error": round(enc.size_error, 4),
                        "encodes": enc.encodes,
                        "chosen": enc.allocation,
                        "psnr_db": round(enc.psnr_db, 2),
                        "seconds": round(time.perf_counter() - start, 3),
                    }
                )
            except CodecError as exc:
                rows.append({"bpp": bpp, "target_bytes": target, "error": str(exc)})
        result["rd"].setdefault(_tile_name(tile), {}).setdefault(name, {})[allocation] = rows
        print(
            f"jp2k_tiles: {done}/{len(runs)} tile {_tile_name(tile)} {name} {allocation}"
            f" ({time.perf_counter() - t0:.1f} s)",
            file=sys.stderr,
        )

    for name in LAYER_CONFIGS:
        whole = [r for r in result["rd"]["whole"][name]["uniform"] if "psnr_db" in r]
        table = {}
        for bpp in EQUAL_PSNR_AT_BPP:
            ref_row = next((r for r in whole if r["bpp"] == bpp), None)
            if ref_row is None:
                continue
            reference = ref_row["bytes"]
            entry = {"psnr_db": ref_row["psnr_db"], "whole_bytes": reference}
            for tile in TILE_SIZES[:-1]:
                for allocation in ALLOCATIONS:
                    curve = result["rd"][_tile_name(tile)][name][allocation]
                    needed = _bytes_for_psnr(
                        [(r["bytes"], r["psnr_db"]) for r in curve if "psnr_db" in r],
                        ref_row["psnr_db"],
                    )
                    entry[f"{_tile_name(tile)} {allocation}"] = (
                        None
                        if needed is None
                        else {"bytes": round(needed), "ratio": round(needed / reference, 3)}
                    )
            table[f"{bpp} bpp"] = entry
        result["bytes_for_equal_psnr"][name] = table
    result["psnr_db_table"] = {
        f"{tile} {name} {allocation}": [r.get("psnr_db") for r in rows]
        for tile, by_layers in result["rd"].items()
        for name, by_alloc in by_layers.items()
        for allocation, rows in by_alloc.items()
    }

    # The pitfall itself: one OpenJPEG encode at the nominal ratio, no search,
    # and whether check_plausible (the per-tile-mean floor) flags it.
    for bpp in (0.4, 1.0):
        target = round(bpp * pixels / 8)
        for tile in (32, 64, 128):
            for fractions in LAYER_CONFIGS.values():
                for markers in (False, True):
                    ratios = [image.size * 2 / target / f for f in fractions]
                    codestream = _raw_encode(image, ratios, tile, markers)
                    decoded = jp2k.decode(codestream)
                    try:
                        jp2k.check_plausible(image, decoded, tile)
                        flagged = False
                    except CodecError:
                        flagged = True
                    result["openjpeg_raw"].append(
                        {
                            "bpp": bpp,
                            "tile": tile,
                            "layers": len(fractions),
                            "sop_eph": markers,
                            "target_bytes": target,
                            "bytes": len(codestream),
                            "size_error": round(len(codestream) / target - 1, 3),
                            "psnr_db": round(jp2k.psnr_uint16(image, decoded), 2),
                            "flagged_collapse": flagged,
                        }
                    )

    # Cost of one tile-part per quality layer ((tile, layer) slices), 3 layers.
    fractions = LAYER_CONFIGS["3 layers"]
    for tile in (32, 64, 128):
        for bpp in (0.4, 0.8):
            target = round(bpp * pixels / 8)
            row = {"tile": tile, "bpp": bpp}
            for split in (False, True):
                try:
                    enc = jp2k.encode_lossy(
                        image, target, tile, fractions, allocation="uniform", layer_tile_parts=split
                    )
                    row["per_layer" if split else "per_tile"] = {
                        "bytes": len(enc.codestream),
                        "psnr_db": round(enc.psnr_db, 2),
                    }
                except CodecError as exc:
                    row["per_layer" if split else "per_tile"] = {"error": str(exc)}
            result["layer_tile_parts"].append(row)
    return result


def _raw_encode(image: np.ndarray, cratios: list[float], tile: int, markers: bool) -> bytes:
    """A single glymur encode, optionally with SOP/EPH (which sgi.codec.jp2k never writes)."""
    import tempfile
    from pathlib import Path

    import glymur

    with tempfile.TemporaryDirectory() as scratch:
        path = Path(scratch) / "raw.j2k"
        glymur.Jp2k(
            str(path),
            data=image,
            irreversible=True,
            mct=False,
            cratios=cratios,
            tilesize=(tile, tile),
            numres=jp2k.resolutions_for(image.shape[:2], tile),
            prog="LRCP",
            sop=markers,
            eph=markers,
        )
        return path.read_bytes()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--blur", type=float, default=2.0)
    parser.add_argument("--mesh", default=None, help="mesh file (default: bundled spot)")
    args = parser.parse_args(argv)
    print(json.dumps(run(args.size, args.blur, args.mesh), indent=1))


if __name__ == "__main__":
    main()
