"""Time of each stage of ``sgi encode``, against the eigen-solve measured in the same run.

    python -m bench.encode [--meshes common/data/spot.ply ../shared/meshes/nefertiti-35k.ply]

For each mesh, the stages of an encode with the command's defaults (see
``common/commands/encode.py``: tolerances, resolutions, budget, tile side,
split search), each timed on its own in this process:

- ``validate``: read the file, check it is a closed manifold genus-0 mesh,
  normalize (:func:`common.mesh.load_mesh`);
- ``mht``: the manifold harmonics, solved afresh (no cache), ``m`` = all
  eigenfunctions up to ``DENSE_LIMIT`` vertices, else ``--m`` (the
  command's default is 1000);
- ``parameterization``: cut, Ricci flow, layout (:func:`common.param.parameterize`);
- ``spectral_layers``: the tolerance rule and the per-vertex layer signals;
- ``resampling``: the layers resampled onto their grids and quantized;
- ``jpeg2000``: rate-controlled coding of every layer and the split search
  (:func:`common.codec.encode_model`);
- ``container``: the ``.sgi`` bytes, written to a scratch file.

The target (issue 4): everything but the eigen-solve together takes at most
half of the eigen-solve's time; ``ratio`` is that sum over ``mht`` and
``meets_target`` whether it is <= 0.5.  Tolerances a mesh cannot reach with
``m`` eigenfunctions fall back to the largest ones it can (reported).
Prints one JSON object on stdout; progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_MESHES = ("common/data/spot.ply", "../shared/meshes/nefertiti-35k.ply")
TARGET_RATIO = 0.5


def _reachable(basis, vertices, tolerances):
    """The tolerances, each raised to what the basis reaches if it falls short."""
    from sgi.codec.spectrum import residual_norms

    best = float(residual_norms(basis, vertices)[:, 0].min())
    out = [max(e, best * 1.0001) for e in tolerances]
    for i in range(1, len(out)):
        out[i] = min(out[i], out[i - 1] * 0.999)
    return out


def bench_mesh(path: str, m_banded: int, bpp: float) -> dict:
    from sgi.codec import model as codec
    from sgi.codec.constants import DEFAULT_CUT_AREA, FILE_TILE_SIZE
    from sgi.codec.layers import (
        eigenfunction_counts,
        layer_images,
        layer_vertex_signals,
        quantize_layers,
    )
    from sgi.codec.mesh import load_mesh
    from sgi.codec.param import parameterize
    from sgi.codec.spectrum import DENSE_LIMIT, manifold_harmonics
    from sgi.tools.encode import DEFAULT_EPS, DEFAULT_LAYERS, parse_resolutions

    seconds: dict[str, float] = {}

    def timed(name, fn, *args, **kwargs):
        start = time.perf_counter()
        out = fn(*args, **kwargs)
        seconds[name] = time.perf_counter() - start
        print(f"bench.encode: {Path(path).name} {name} {seconds[name]:.2f} s", file=sys.stderr)
        return out

    mesh = timed("validate", load_mesh, path)
    n = mesh.n_vertices
    m = n if n <= DENSE_LIMIT else min(m_banded, n)
    basis = timed("mht", manifold_harmonics, mesh, m, use_cache=False)
    param = timed(
        "parameterization", parameterize, mesh.unit_vertices, mesh.faces, cut_area=DEFAULT_CUT_AREA
    )
    layers = DEFAULT_LAYERS
    wanted = DEFAULT_EPS[layers]
    tolerances = _reachable(basis, mesh.unit_vertices, wanted)
    resolutions = parse_resolutions(None, layers, gi=False)

    def spectral():
        counts = eigenfunction_counts(basis, mesh.unit_vertices, tolerances)
        return counts, layer_vertex_signals(mesh.unit_vertices, basis, counts)

    counts, signals = timed("spectral_layers", spectral)

    def resample():
        images = layer_images(param, signals, resolutions)
        return quantize_layers(param, signals, images)

    quantized = timed("resampling", resample)
    prepared = codec.PreparedModel(
        "sgi",
        mesh,
        param,
        codec.Layout.of(mesh, param),
        tolerances,
        counts,
        resolutions,
        quantized,
    )
    target = codec.budget_bytes(prepared, bpp=bpp)
    encoded = timed(
        "jpeg2000", codec.encode_model, prepared, target, tile_size=FILE_TILE_SIZE or None
    )

    def write():
        data = bytes(codec.to_container(encoded))
        with tempfile.TemporaryDirectory() as scratch:
            (Path(scratch) / "m.sgi").write_bytes(data)
        return len(data)

    file_bytes = timed("container", write)
    others = sum(v for k, v in seconds.items() if k != "mht")
    return {
        "mesh": path,
        "vertices": n,
        "eigenfunctions": m,
        "tolerances_wanted": wanted,
        "tolerances_used": tolerances,
        "counts": counts,
        "resolutions": resolutions,
        "bpp": bpp,
        "layer_bytes": encoded.layer_bytes,
        "file_bytes": file_bytes,
        "split": encoded.split,
        "jpeg2000_encodes": encoded.search.encodes,
        "seconds": {k: round(v, 3) for k, v in seconds.items()},
        "all_but_mht_seconds": round(others, 3),
        "ratio": round(others / seconds["mht"], 3),
        "meets_target": others <= TARGET_RATIO * seconds["mht"],
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--meshes", nargs="+", default=list(DEFAULT_MESHES))
    parser.add_argument("--m", type=int, default=1000, help="eigenfunctions above DENSE_LIMIT")
    parser.add_argument("--bpp", type=float, default=0.4)
    args = parser.parse_args(argv)
    # Imports (trimesh alone takes ~2 s) are the process's start-up, not a stage's work.
    start = time.perf_counter()
    import glymur  # noqa: F401
    import scipy.sparse.linalg  # noqa: F401
    import trimesh  # noqa: F401

    import sgi.codec.model  # noqa: F401
    import sgi.codec.param  # noqa: F401

    imports = time.perf_counter() - start
    runs = [bench_mesh(p, args.m, args.bpp) for p in args.meshes]
    print(
        json.dumps(
            {
                "target": f"all stages but mht <= {TARGET_RATIO} x mht",
                "imports_seconds": round(imports, 3),
                "meshes": runs,
                "all_meet_target": all(r["meets_target"] for r in runs),
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
