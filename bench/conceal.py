"""Concealment of lost tiles: d_H with and without it, at 1, 2 and 4 lost tiles.

    python -m bench.conceal [--mesh common/data/spot.ply] [--trials 8] [--seed 0]

Encodes the mesh as a GI and as a 3-layer SGI (JPEG 2000 tiles of
``--tile-size`` pixels, so every layer has several slices), then for every
layer image drops 1, 2 and 4 of its tile-parts (one per tile) at random
(seeded trials) and decodes the rest of the packetizer's units
(:class:`sgi.transport.streaming.StreamableModel`) through the client's
decoder, :func:`sgi.transport.streaming.decode_units`, with each
concealment: ``none`` (the decoder's zeros), ``zero`` (no displacement, layers
above the first) and ``harmonic`` (Laplace inpainting, periodic in u).
Prints JSON: per configuration, layer, lost-tile count and method, the mean
d_H and 10 log10(1/d_H) and the RMS pixel error of the concealed layer image
against the complete decode; the baseline in the same run is the decode with
nothing lost.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from sgi.codec import jp2k
from sgi.codec import model as codec
from sgi.codec.mesh import load_mesh
from sgi.codec.metrics import curvature_db, mean_curvature_error
from sgi.codec.param import parameterize
from sgi.codec.quantize import dequantize
from sgi.codec.spectrum import manifold_harmonics
from sgi.transport import streaming


def _layer_image(container, manifest, units, k, method):
    """The concealed, dequantized layer-k image of a partial decode (for the pixel error)."""
    from sgi.codec.conceal import conceal_layer

    entry = container.header["layers"][k]
    ids = manifest.layer_units(k)
    spliced = jp2k.splice_slices(units[int(ids[0])], [units[int(u)] for u in ids[1:] if u in units])
    values = dequantize(jp2k.decode(spliced.codestream), entry)
    return conceal_layer(values, spliced.missing, method) if spliced.missing.any() else values


def measure(name, mesh, container, trials, rng) -> dict:
    model = streaming.StreamableModel.from_container(name, container)
    manifest = streaming.Manifest.parse(model.manifest)
    V, F = mesh.unit_vertices, mesh.faces
    everything = {u: unit.data for u, unit in enumerate(model.units)}
    base = streaming.decode_units(manifest, everything)
    base_dh = mean_curvature_error(V, base.decoded.vertices, F)
    out = {"config": name, "no_loss": {"d_H": base_dh, "db": curvature_db(base_dh)}, "layers": []}
    n_layers = len(container.header["layers"])
    for k in manifest.sent_layers:
        tiles = manifest.layer_units(k)[1:].tolist()
        reference = _layer_image(container, manifest, everything, k, "none")
        methods = ["none", "harmonic"] + (["zero"] if k > 0 else [])
        layer = {"layer": k + 1, "slices": len(tiles), "lost": {}}
        for lost in (1, 2, 4):
            if lost >= len(tiles):
                continue
            figures = {m: {"d_H": [], "pixel_rms": []} for m in methods}
            for _ in range(trials):
                drop = set(rng.choice(tiles, size=lost, replace=False).tolist())
                units = {u: data for u, data in everything.items() if u not in drop}
                for method in methods:
                    conceal = ["harmonic"] * n_layers
                    conceal[k] = method
                    partial = streaming.decode_units(manifest, units, conceal)
                    d_h = mean_curvature_error(V, partial.decoded.vertices, F)
                    image = _layer_image(container, manifest, units, k, method)
                    figures[method]["d_H"].append(d_h)
                    figures[method]["pixel_rms"].append(
                        float(np.sqrt(np.mean((image - reference) ** 2)))
                    )
            layer["lost"][str(lost)] = {
                m: {
                    "d_H": float(np.mean(f["d_H"])),
                    "db": float(np.mean([curvature_db(d) for d in f["d_H"]])),
                    "pixel_rms": float(np.mean(f["pixel_rms"])),
                }
                for m, f in figures.items()
            }
            best = min(layer["lost"][str(lost)].items(), key=lambda kv: kv[1]["d_H"])
            layer["lost"][str(lost)]["best"] = best[0]
        out["layers"].append(layer)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", default="common/data/spot.ply")
    parser.add_argument("--trials", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tile-size", type=int, default=64)
    parser.add_argument("--bpp", type=float, default=1.0, help="source budget (top layer)")
    parser.add_argument("--tolerances", type=float, nargs=2, default=[0.04, 0.015])
    args = parser.parse_args(argv)
    start = time.perf_counter()
    mesh = load_mesh(args.mesh)
    param = parameterize(mesh.unit_vertices, mesh.faces)
    m = mesh.n_vertices if mesh.n_vertices <= 4000 else 1000
    basis = manifold_harmonics(mesh, m)
    rng = np.random.default_rng(args.seed)
    results = []
    for name, res, b in (
        ("GI-256", [(256, 256)], None),
        ("SGI-128/128/256", [(128, 128), (128, 128), (256, 256)], basis),
    ):
        prepared = codec.prepare_model(
            mesh, param, res, b, args.tolerances if b is not None else ()
        )
        target = codec.budget_bytes(prepared, bpp=args.bpp)
        split = None if b is None else [0.25, 0.25, 0.5]
        enc = codec.encode_model(prepared, target, args.tile_size, split=split)
        results.append(measure(name, mesh, codec.to_container(enc), args.trials, rng))
        print(f"{name} done ({time.perf_counter() - start:.0f} s)", file=sys.stderr)
    summary = {}
    for r in results:
        for layer in r["layers"]:
            for lost, methods in layer["lost"].items():
                summary[f"{r['config']} layer {layer['layer']} lost {lost}"] = methods["best"]
    json.dump(
        {
            "mesh": args.mesh,
            "tile_size": args.tile_size,
            "bpp": args.bpp,
            "trials": args.trials,
            "seed": args.seed,
            "results": results,
            "best_method": summary,
            "seconds": time.perf_counter() - start,
        },
        sys.stdout,
        indent=2,
    )
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
