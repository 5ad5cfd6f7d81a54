"""Every byte of a file (issue 14): total bytes against layer bytes, beside Draco.

``python -m bench.size [--meshes DIR|MESH ...] [--bpp 0.1 0.2 0.4 1] [--res 256] [--modes ...]``

For every mesh in DIR (default the shared meshes) one JSON line per row on
stdout:

* ``"mode": "grid"``: the default ``sgi encode`` file (grid-only, compact,
  the budget over the whole file) of a GI at each ``--bpp`` of the top
  layer: total bytes, layer bytes, their ratio, the grid mesh's
  point-to-surface RMS against the input (unit cube, 5000 samples a side, seed 0);
* ``"mode": "draco"`` / ``"raw"``: the original-connectivity file, side
  information coded by Draco or raw, the *layers* at each bpp (the side
  information exceeds small total budgets): total, layer and side bytes, d_r;
* ``"mode": "draco_mesh"``: DracoPy on the whole mesh at 8, 10, 12, 14
  quantization bits (compression level 10): bytes, p2s RMS, d_r (vertex by
  vertex in Draco's order), and the ratio of our Draco-coded side
  information to it.
* ``"mode": "side"``: the side information against Draco's whole mesh at
  the *same* bits per coordinate as ours uses (the honest comparison: the
  same connectivity, our two image coordinates and flag against Draco's
  three positions), for the two ways of putting the coordinates on the
  grid: ``fitted`` (what ``sgi encode --connectivity`` writes,
  :func:`sgi.codec.connectivity.fit_uv`) and ``rounded`` (the nearest grid
  point to the map's coordinates, the coding before), each at the fewest
  bits whose lossless d_r is within 1 % of the map's 32-bit coordinates'
  (``reference_d_r``): bits, bytes, lossless d_r, Draco's bytes and d_r at
  those bits, the ratio.

The GI is the one-layer case so that no eigen-solve is needed (the side
information and the header do not depend on the layer count but for a few
bytes per layer).  The baseline figures are measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from sgi.codec import connectivity
from sgi.codec import model as codec
from sgi.codec.container import Container
from sgi.codec.geometry_image import grid_mesh
from sgi.codec.mesh import load_mesh
from sgi.codec.metrics import rms_error, surface_distance
from sgi.codec.param import parameterize

SHARED = Path("/work/shared/meshes")
SAMPLES = 5000
DRACO_BITS = (8, 10, 12, 14)


def _p2s(mesh, vertices, faces) -> float:
    d = surface_distance(
        mesh.unit_vertices, mesh.faces, vertices, faces, np.random.default_rng(0), SAMPLES
    )
    return d["p2s_rms"]


def _rounded_side(prepared, bits: int) -> tuple[int, float]:
    """Bytes and lossless d_r of the map's coordinates rounded to the grid (the old coding)."""
    mesh, layout = prepared.mesh, prepared.layout
    n, f = layout.n_vertices, len(mesh.faces)
    data = connectivity.encode_side(n, mesh.faces, layout.kept, layout.vertex_uv, bits)
    order, _ = connectivity.draco_order(mesh.unit_vertices, mesh.faces)
    _, removed, uv = connectivity.decode_side(data, n, f)
    kept_input = order[np.setdiff1d(np.arange(n), removed)]
    vertex_uv = np.empty_like(layout.vertex_uv)
    vertex_uv[np.searchsorted(layout.kept, kept_input)] = uv
    rounded = codec.Layout(n, mesh.faces, layout.removed, layout.kept, vertex_uv)
    vertices = replace(prepared, layout=rounded).lossless_reconstruction()
    return len(data), rms_error(mesh.unit_vertices, vertices)


def _draco_mesh(mesh, bits: int) -> tuple[int, float]:
    """Bytes and d_r (in Draco's order) of DracoPy's whole mesh at ``bits``."""
    V = mesh.unit_vertices
    order, draco_faces = connectivity.draco_order(V, mesh.faces)
    data = connectivity._encode(V, mesh.faces, bits)
    points, faces = connectivity._decode(data)
    return len(data), (rms_error(V[order], points) if np.array_equal(faces, draco_faces) else None)


def _side_options(prepared, compact) -> dict:
    V = prepared.mesh.unit_vertices
    reference = rms_error(V, prepared.lossless_reconstruction())
    limit = reference * (1 + codec.UV_BITS_TOLERANCE)
    fitted = {
        "bits": compact.side.bits,
        "bytes": len(compact.side.data),
        "d_r": rms_error(V, compact.lossless_reconstruction()),
    }
    for b in codec.UV_BITS:
        size, d_r = _rounded_side(prepared, b)
        if d_r <= limit or b == codec.UV_BITS[-1]:
            rounded = {"bits": b, "bytes": size, "d_r": d_r}
            break
    out = {"reference_d_r": reference}
    for name, option in (("fitted", fitted), ("rounded", rounded)):
        draco_size, draco_d_r = _draco_mesh(prepared.mesh, option["bits"])
        option.update(
            draco_mesh_bytes=draco_size,
            draco_mesh_d_r=draco_d_r,
            side_over_draco_same_bits=option["bytes"] / draco_size,
        )
        out[name] = option
    out["fitted_over_rounded_bytes"] = fitted["bytes"] / rounded["bytes"]
    return out


MODES = ("side", "draco_mesh", "grid", "draco", "raw")


def rows_for(path: Path, bpps, res: int, modes=MODES):
    mesh = load_mesh(path)
    t = time.perf_counter()
    param = parameterize(mesh.unit_vertices, mesh.faces)
    prepared = codec.prepare_model(mesh, param, [(res, res)])
    compact = codec.compact_side(prepared)
    base = {"mesh": path.stem, "vertices": mesh.n_vertices, "faces": len(mesh.faces)}
    base["prepare_seconds"] = time.perf_counter() - t
    side = len(compact.side.data)
    if "side" in modes:
        yield {**base, "mode": "side", **_side_options(prepared, compact)}
    draco = {}
    V = mesh.unit_vertices
    order, draco_faces = connectivity.draco_order(V, mesh.faces)
    for bits in DRACO_BITS if "draco_mesh" in modes else ():
        data = connectivity._draco().encode(
            V, mesh.faces.astype(np.uint32), quantization_bits=bits, compression_level=10
        )
        points, faces = connectivity._decode(data)
        same = np.array_equal(faces, draco_faces)
        draco[bits] = len(data)
        yield {
            **base,
            "mode": "draco_mesh",
            "bits": bits,
            "total_bytes": len(data),
            "bits_per_vertex": 8 * len(data) / mesh.n_vertices,
            "p2s_rms": _p2s(mesh, points, faces),
            "d_r": rms_error(V[order], points) if same else None,
            "our_side_bytes": side,
            "side_over_draco": side / len(data),
        }
    for bpp in bpps if {"grid", "draco", "raw"} & set(modes) else ():
        target = codec.budget_bytes(prepared, bpp=bpp)
        row = {**base, "bpp": bpp, "target_bytes": target}
        if "grid" in modes:
            try:
                enc = codec.encode_total(prepared, target, True, True, tile_size=None)
                data = bytes(codec.to_container(enc, grid_only=True, compact=True))
                decoded = codec.decode_container(Container.parse(data))
                yield {
                    **row,
                    "mode": "grid",
                    "scope": "total",
                    "total_bytes": len(data),
                    "layer_bytes": decoded.layer_bytes,
                    "total_over_layers": len(data) / decoded.layer_bytes,
                    "bits_per_vertex": 8 * len(data) / mesh.n_vertices,
                    "p2s_rms": _p2s(mesh, *grid_mesh(decoded.image)),
                }
            except Exception as exc:  # a budget too small is a row, not a crash
                yield {**row, "mode": "grid", "error": str(exc)}
        for mode, prep, compact_file in (("draco", compact, True), ("raw", prepared, False)):
            if mode not in modes:
                continue
            try:
                enc = codec.encode_model(prep, target, None)
                data = bytes(codec.to_container(enc, compact=compact_file))
                decoded = codec.decode_container(Container.parse(data))
                yield {
                    **row,
                    "mode": mode,
                    "scope": "layers",
                    "total_bytes": len(data),
                    "layer_bytes": decoded.layer_bytes,
                    "side_bytes": len(data) - decoded.layer_bytes,
                    "bits_per_vertex": 8 * len(data) / mesh.n_vertices,
                    "d_r": codec.evaluate(mesh, decoded)["d_r"],
                    "uv_bits": prep.side.bits if prep.side is not None else 32,
                }
            except Exception as exc:
                yield {**row, "mode": mode, "error": str(exc)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.size", description=__doc__)
    parser.add_argument("--meshes", type=Path, nargs="+", default=[SHARED], help="files or dirs")
    parser.add_argument("--bpp", type=float, nargs="+", default=[0.1, 0.2, 0.4, 1.0])
    parser.add_argument("--res", type=int, default=256)
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES), help="rows")
    args = parser.parse_args(argv)
    paths = [p for m in args.meshes for p in (sorted(m.glob("*.ply")) if m.is_dir() else [m])]
    paths.sort(key=lambda p: p.stat().st_size)  # the small meshes' rows first
    if not paths:
        print(f"bench.size: error: no .ply meshes in {args.meshes}", file=sys.stderr)
        return 2
    for path in paths:
        for row in rows_for(path, args.bpp, args.res, args.modes):
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
