"""``sgi eval ORIGINAL MODEL.sgi``: the paper's error measures of a decoded model."""

from __future__ import annotations

import os

from sgi.codec import model as codec
from sgi.codec.mesh import load_mesh
from sgi.tools.arguments import print_report
from sgi.tools.decode import decode_file
from sgi.tools.encode import grid_surface_figures


def register(sub) -> None:
    p = sub.add_parser(
        "eval",
        help="measure a .sgi file against the mesh it was encoded from",
        description=(
            "Decode MODEL.sgi (up to --upto-layer) and compare it with ORIGINAL vertex by vertex "
            "in ORIGINAL's unit cube: d_r (RMS error) and PSNR = 20 log10(1/d_r), d_H (RMS error "
            "of the cotangent-Laplacian vectors) and 10 log10(1/d_H), with the layer bytes, the "
            "file bytes and bits per pixel (layer bits per pixel of the top layer). A grid-only "
            "file shares no connectivity with ORIGINAL: it gets the symmetric point-to-surface "
            "RMS and Hausdorff distance of its grid mesh instead (20000 samples a side, seed 0). "
            "Bytes: the file's total, its layers' and the rest (header and side information), "
            "and bits per input vertex."
        ),
    )
    p.add_argument("original", metavar="ORIGINAL", help="the mesh the model was encoded from")
    p.add_argument("model", metavar="MODEL.sgi", help="the coded model to measure against ORIGINAL")
    p.add_argument("--upto-layer", type=int, metavar="I", help="decode layers 1..I only")
    p.add_argument("--repair", action="store_true", help="repair ORIGINAL as `sgi encode --repair`")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    p.set_defaults(func=run)


def run(args):
    original = load_mesh(args.original, repair_mesh=args.repair)
    decoded = decode_file(args.model, args.upto_layer)
    if decoded.grid_only:
        # No shared connectivity: only the surface distance applies.
        nan = None
        figures = {"d_r": nan, "d_H": nan, "psnr_db": nan, "curvature_db": nan}
        figures.update(grid_surface_figures(original, decoded))
    else:
        figures = codec.evaluate(original, decoded)
    budget = decoded.header.get("budget", {})
    pixels = budget.get("pixels") if isinstance(budget, dict) else None
    layer_bytes = decoded.layer_bytes
    total = os.path.getsize(args.model)
    per_pixel = isinstance(pixels, int) and pixels > 0
    result = {
        "original": args.original,
        "model": args.model,
        "kind": decoded.kind,
        "grid_only": decoded.grid_only,
        "layers_used": decoded.layers_used,
        **figures,
        "bytes": layer_bytes,
        "file_bytes": total,
        "total_bytes": total,
        "side_info_bytes": total - layer_bytes,
        "bits_per_vertex": 8.0 * total / original.n_vertices,
        "bpp": 8.0 * layer_bytes / pixels if per_pixel else None,
        "total_bpp": 8.0 * total / pixels if per_pixel else None,
        "vertex_order": decoded.vertex_order,
    }
    if not args.json and decoded.grid_only:
        print_report(
            f"{args.model}: grid-only; grid mesh to ORIGINAL point-to-surface RMS "
            f"{figures['p2s_rms']:.4e}, Hausdorff {figures['hausdorff']:.4e} (unit cube), "
            f"{layer_bytes} layer bytes, {total} file bytes "
            f"({result['bits_per_vertex']:.2f} bits per input vertex)"
        )
    elif not args.json:
        print_report(
            f"{args.model}: d_r {figures['d_r']:.4e} (PSNR {figures['psnr_db']:.2f} dB), "
            f"d_H {figures['d_H']:.4e} ({figures['curvature_db']:.2f} dB), {layer_bytes} layer "
            f"bytes, {total} file bytes ({result['bits_per_vertex']:.2f} bits per input vertex)"
            + (
                f", {result['bpp']:.3f} bpp of layers, {result['total_bpp']:.3f} in all"
                if result["bpp"] is not None
                else ""
            )
        )
    return result
