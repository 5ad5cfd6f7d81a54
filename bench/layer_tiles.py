"""Rate cost of JPEG 2000 tiles on the real layer images (GI and SGI), to choose the tile size.

    python -m bench.layer_tiles [--mesh common/data/spot.ply] [--tiles 64 128 256 0]

``bench.jp2k_tiles`` measures tiles on a synthetic spherical projection.
This one uses what the codec actually codes: the parameterization and the
layers of :func:`common.codec.prepare_model` for

- ``GI-256`` and ``GI-512`` (one layer each),
- ``SGI-128/128/256`` (eps 0.04, 0.01: the ``sgi encode`` layout),
- ``SGI-256/512`` (eps 0.0075, the paper's Fig. 8),

and for every tile side (0: the whole image as one tile) reports

- ``layers``: for each layer image on its own, the bytes each tiling needs
  for the PSNR the untiled image reaches at 0.2, 0.4 and 0.8 bits per
  pixel of that layer (log-bytes interpolation over a sweep of
  :func:`sgi.codec.jp2k.encode_lossy` budgets), as a ratio to the untiled
  bytes: the rate cost of tiling that image;
- ``models``: end to end, d_H and d_r of each model coded at 0.1 .. 0.8 bpp
  (bits of all layers per pixel of the top layer) with the split search of
  :func:`common.codec.encode_model`, per tile side: what the tiling costs in
  the measure the codec optimizes.

The baseline is the untiled image, measured in the same run.  Prints one
JSON object on stdout; progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from sgi.codec import jp2k
from sgi.codec import model as codec
from sgi.errors import CodecError

CONFIGS = {
    "GI-256": ([], [(256, 256)]),
    "GI-512": ([], [(512, 512)]),
    "SGI-128/128/256": ([0.04, 0.01], [(128, 128), (128, 128), (256, 256)]),
    "SGI-256/512": ([0.0075], [(256, 256), (512, 512)]),
}
LAYER_BPP = (0.05, 0.1, 0.2, 0.4, 0.8, 1.6)
EQUAL_PSNR_AT_BPP = (0.2, 0.4, 0.8)
MODEL_BPP = (0.1, 0.2, 0.4, 0.8)


def _bytes_for_psnr(points: list[tuple[int, float]], target: float) -> float | None:
    points = sorted(points)
    for (b0, p0), (b1, p1) in zip(points, points[1:], strict=False):
        if p0 <= target <= p1 and p1 > p0:
            t = (target - p0) / (p1 - p0)
            return math.exp(math.log(b0) + t * (math.log(b1) - math.log(b0)))
    return None


def _tile(t: int) -> int | None:
    return None if t == 0 else t


def layer_costs(pixels, tiles) -> dict:
    """Rate-distortion of one uint16 layer image per tiling and the equal-PSNR byte ratios."""
    h, w = pixels.shape[:2]
    curves = {}
    for t in tiles:
        rows = []
        for bpp in LAYER_BPP:
            target = round(bpp * w * h / 8)
            try:
                enc = jp2k.encode_lossy(pixels, target, _tile(t))
                rows.append((len(enc.codestream), enc.psnr_db))
            except CodecError:
                continue  # headers alone exceed the budget
        curves[t] = rows
    out = {"psnr_db": {str(t): [round(p, 2) for _, p in rows] for t, rows in curves.items()}}
    whole = dict(zip(LAYER_BPP, curves.get(0, []), strict=False))
    for bpp in EQUAL_PSNR_AT_BPP:
        if bpp not in whole:
            continue
        ref_bytes, ref_psnr = whole[bpp]
        entry = {"psnr_db": round(ref_psnr, 2), "whole_bytes": ref_bytes}
        for t in tiles:
            if t == 0:
                continue
            needed = _bytes_for_psnr(curves[t], ref_psnr)
            entry[str(t)] = None if needed is None else round(needed / ref_bytes, 3)
        out[f"{bpp} bpp"] = entry
    return out


def run(mesh_path: str | None, tiles: list[int], m: int, split_steps: int) -> dict:
    from sgi.codec.mesh import load_mesh
    from sgi.codec.param import parameterize
    from sgi.codec.spectrum import manifold_harmonics

    mesh = load_mesh(mesh_path)
    param = parameterize(mesh.unit_vertices, mesh.faces)
    basis = manifold_harmonics(mesh, min(m, mesh.n_vertices))
    result = {
        "config": {
            "mesh": mesh.source,
            "tiles": tiles,
            "layer_bpp": LAYER_BPP,
            "model_bpp": MODEL_BPP,
            "split_steps": split_steps,
        },
        "layers": {},
        "models": {},
    }
    t0 = time.perf_counter()
    for name, (eps, resolutions) in CONFIGS.items():
        prepared = codec.prepare_model(mesh, param, resolutions, basis if eps else None, eps)
        for k, q in enumerate(prepared.quantized):
            w, h = resolutions[k]
            label = f"{name} layer {k + 1} ({w}x{h})"
            result["layers"][label] = layer_costs(q.pixels, tiles)
            print(f"layer_tiles: {label} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
        model = {}
        for t in tiles:
            rows = []
            for bpp in MODEL_BPP:
                target = codec.budget_bytes(prepared, bpp=bpp)
                try:
                    enc = codec.encode_model(
                        prepared, target, tile_size=_tile(t), split_steps=split_steps
                    )
                except CodecError as exc:
                    rows.append({"bpp": bpp, "error": str(exc)[:120]})
                    continue
                from sgi.codec.metrics import compare

                fig = compare(mesh.unit_vertices, enc.vertices, mesh.faces)
                rows.append(
                    {
                        "bpp": bpp,
                        "bytes": enc.layer_bytes,
                        "d_H": fig["d_H"],
                        "d_r": fig["d_r"],
                        "split": enc.split,
                    }
                )
            model[str(t)] = rows
            print(
                f"layer_tiles: {name} tile {t} models ({time.perf_counter() - t0:.0f} s)",
                file=sys.stderr,
            )
        result["models"][name] = model
        # d_H relative to the untiled encode at each budget: the tiling's cost.
        whole = {r["bpp"]: r for r in model.get("0", []) if "d_H" in r}
        result["models"][name]["d_H_ratio_to_whole"] = {
            str(t): [
                round(r["d_H"] / whole[r["bpp"]]["d_H"], 3)
                if "d_H" in r and r["bpp"] in whole
                else None
                for r in model[str(t)]
            ]
            for t in tiles
            if t != 0
        }
    result["seconds"] = round(time.perf_counter() - t0, 1)
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mesh", default=None, help="mesh file (default: bundled spot)")
    parser.add_argument("--tiles", type=int, nargs="+", default=[64, 128, 256, 0])
    parser.add_argument("--m", type=int, default=3000, help="eigenfunctions (capped at n)")
    parser.add_argument("--split-steps", type=int, default=4)
    args = parser.parse_args(argv)
    tiles = sorted(set(args.tiles) | {0}, key=lambda t: (t == 0, t))
    print(json.dumps(run(args.mesh, tiles, args.m, args.split_steps), indent=1))


if __name__ == "__main__":
    main()
