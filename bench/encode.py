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

    python -m bench.encode --subdivide 1 2 [--mesh ../shared/meshes/nefertiti-35k.ply]
        [--eps 0.04 0.01] [--lowpass filter exact] [--repeat 1]

With ``--subdivide K ...``: the whole ``sgi encode`` (its defaults but
``--eps`` and ``--lowpass``) of the mesh midpoint-subdivided K times (about
4^K times the vertices: nefertiti 35k, 140k, 560k), each run a child process
of its own with a fresh eigenpair cache and one BLAS thread: its wall time,
CPU time (user + system, from ``wait4``: on a loaded machine the honest
figure), peak RSS, the encode's own stage times, the low-pass summary (m_i,
the tolerances reached, the filter's degrees or the eigenfunctions) and the
load average before and after.  ``exact`` is the reference pipeline (the
exact eigenbasis, the map computed on every vertex) and runs first; with
both, the new path's ``speedup_over_exact`` (wall and CPU, same run) and
``meets_speedup_target`` (CPU, :data:`SPEEDUP_TARGET`).  The issue-17
targets: at 560k vertices, eps 0.04 / 0.01, at most 120 s and 4 GiB; at 140k
10x faster than the exact path (measured 12.1x CPU, 34.6 s against 417.3 s).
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


#: The issue-17 targets: the whole encode at 560k vertices, and the new path
#: at 140k this many times faster than the exact one (CPU, the same run).
WHOLE_TARGET_SECONDS, WHOLE_TARGET_BYTES = 120.0, 4 << 30
SPEEDUP_TARGET = 10.0


def whole_encode(mesh: Path, eps, method: str, scratch: Path, bpp: float | None = None) -> dict:
    """One ``sgi encode`` child: wall, CPU and peak RSS (wait4), and its JSON report."""
    import os
    import subprocess

    out = scratch / f"{mesh.stem}-{method}.sgi"
    # "exact" is the reference pipeline: the exact eigenbasis and the map
    # computed on every vertex (no decimated copy, issue 17).
    full_map = "import sgi.codec.param.rectangle as r; r.COARSE_ABOVE_VERTICES = 1 << 62; "
    start_cli = "import sys; from sgi.tools.cli import main; sys.exit(main())"
    argv = [sys.executable, "-c", (full_map if method == "exact" else "") + start_cli]
    argv += ["encode", str(mesh), "-o", str(out)]
    argv += ["--eps", *map(str, eps), "--lowpass", method, "--json"]
    if bpp is not None:  # else the command's default (12 since fa1c861; 0.4 before)
        argv += ["--bpp", str(bpp)]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    env["SGI_CACHE_DIR"] = str(scratch / f"cache-{method}-{time.monotonic_ns()}")
    load = os.getloadavg()
    start = time.perf_counter()
    with tempfile.TemporaryFile() as out_file, tempfile.TemporaryFile() as err_file:
        proc = subprocess.Popen(argv, stdout=out_file, stderr=err_file, env=env)
        _, status, usage = os.wait4(proc.pid, 0)  # this child's own rusage
        proc.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - start
        out_file.seek(0)
        err_file.seek(0)
        stdout, stderr = out_file.read(), err_file.read()
    if proc.returncode != 0:
        return {"method": method, "status": proc.returncode, "error": stderr.decode()[-500:]}
    report = json.loads(stdout)
    return {
        "method": method,
        "vertices": report["vertices"],
        "wall_seconds": round(wall, 2),
        "cpu_seconds": round(usage.ru_utime + usage.ru_stime, 2),
        "peak_rss_gib": usage.ru_maxrss / 2**20,
        "stages": {k: round(v, 2) for k, v in report["seconds"].items()},
        "eigenfunctions": report["eigenfunctions"],
        "lowpass": report["lowpass"],
        "d_r": report["d_r"],
        "file_bytes": report["file_bytes"],
        "load_before": load,
        "load_after": os.getloadavg(),
    }


def main_subdivided(args) -> None:
    import statistics

    from bench.lowpass import load_subdivided

    results = []
    if "exact" in args.lowpass:  # the long one first, so a ratio is of one run
        args.lowpass = ["exact", *[m for m in args.lowpass if m != "exact"]]
    with tempfile.TemporaryDirectory(prefix="bench-encode-") as tmp:
        scratch = Path(tmp)
        for k in args.subdivide:
            import trimesh

            mesh = load_subdivided(args.mesh, k)
            path = scratch / f"{Path(args.mesh).stem}-x{k}.ply"
            trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(path)
            for method in args.lowpass:
                runs = []
                for _ in range(args.repeat):
                    run = whole_encode(path, args.eps, method, scratch, args.whole_bpp)
                    print(f"bench.encode: x{k} {method}: {run}", file=sys.stderr, flush=True)
                    runs.append(run)
                ok = [r for r in runs if "wall_seconds" in r]
                entry = {"subdivide": k, "vertices": mesh.n_vertices, "method": method}
                entry["runs"] = runs
                if ok:
                    entry["wall_median"] = statistics.median(r["wall_seconds"] for r in ok)
                    entry["cpu_median"] = statistics.median(r["cpu_seconds"] for r in ok)
                    entry["peak_rss_gib_max"] = max(r["peak_rss_gib"] for r in ok)
                    entry["meets_560k_target"] = (
                        entry["wall_median"] <= WHOLE_TARGET_SECONDS
                        and entry["peak_rss_gib_max"] * 2**30 <= WHOLE_TARGET_BYTES
                    )
                results.append(entry)
            by_method = {
                r["method"]: r for r in results if r["subdivide"] == k and "cpu_median" in r
            }
            if {"exact", "filter"} <= by_method.keys():
                exact, new = by_method["exact"], by_method["filter"]
                new["speedup_over_exact"] = {
                    "wall": exact["wall_median"] / new["wall_median"],
                    "cpu": exact["cpu_median"] / new["cpu_median"],
                }
                new["meets_speedup_target"] = (
                    exact["cpu_median"] >= SPEEDUP_TARGET * new["cpu_median"]
                )
                print(
                    f"bench.encode: x{k} exact / new: {new['speedup_over_exact']}", file=sys.stderr
                )
    print(json.dumps({"mesh": args.mesh, "eps": args.eps, "results": results}, indent=1))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--meshes", nargs="+", default=list(DEFAULT_MESHES))
    parser.add_argument("--m", type=int, default=1000, help="eigenfunctions above DENSE_LIMIT")
    parser.add_argument("--bpp", type=float, default=0.4)
    parser.add_argument(
        "--subdivide",
        type=int,
        nargs="+",
        help="the whole sgi encode of --mesh subdivided K times, per K (see the docstring)",
    )
    parser.add_argument("--mesh", default="../shared/meshes/nefertiti-35k.ply")
    parser.add_argument("--eps", type=float, nargs="+", default=[0.04, 0.01])
    parser.add_argument("--lowpass", nargs="+", choices=("filter", "exact"), default=["filter"])
    parser.add_argument("--repeat", type=int, default=1, help="runs per mesh and method")
    parser.add_argument(
        "--whole-bpp",
        type=float,
        help="--subdivide: the encode's --bpp (default: sgi encode's own default)",
    )
    args = parser.parse_args(argv)
    if args.subdivide:
        main_subdivided(args)
        return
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
