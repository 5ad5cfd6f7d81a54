"""Benchmark: conformal parameterization and resampling, against the MHT baseline.

    python -m bench.param                       # timing, 35k and 140k meshes
    python -m bench.param --cut-study           # cut size vs distortion and GI error
    python -m bench.param --maps [--runs 3]     # conformal against stretch on the shared meshes

Timing: on nefertiti (35k vertices) and on nefertiti subdivided once (140k),
the whole parameterization (cuts, Ricci flow to 1e-8, layout) and the
resampling of the positions at 512 x 512, each in a fresh subprocess so
its peak memory is its own.  The baseline, in the same run and on the same
35k mesh, is scipy's ``eigsh(K, k=300, M=M, sigma=-1e-3)`` on the cotangent
stiffness and lumped mass in unit-cube units (the MHT at m = 300); the
issue's target is ``parameterization <= 0.25 x eigsh``.

Cut study: for each shared mesh and each cut area, the area distortion and
the lossless 16-bit GI error at 256 x 256, from which
``constants.DEFAULT_CUT_AREA`` was chosen.

Maps (issue 12): for every shared mesh, the paper's conformal map (principal
axis), the stretch-minimizing map and the isometric map (the stretch map, then
the isometric phase where its stretch is high; both ``--cut-axis auto``): log area ratio
(parameter share / surface share, weighted by surface area) p5 / p95 / min,
flipped triangles, the stretch the map minimizes, lossless 16-bit GI d_r at 256 and 512
(unit-cube units, at the input's vertices), the point-to-surface RMS of the
GI-512 grid mesh (the decode without connectivity: the image's own mesh,
its ends closed by fans to the cut rows' means; 20,000 samples, seed 0), and
the time of each (median of ``--runs``, in this process) with their ratios to
the conformal map's (``time_ratio`` the stretch map's, ``isometric_time_ratio``).

Prints one JSON object on stdout; progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import sys
import time
from pathlib import Path

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"
NEFERTITI = SHARED / "nefertiti-35k.ply"


def _mesh(path, subdivide: int):
    import numpy as np
    import trimesh

    from sgi.codec.mesh import load_mesh

    mesh = load_mesh(path)
    V, F = mesh.unit_vertices, mesh.faces
    for _ in range(subdivide):
        V, F = trimesh.remesh.subdivide(V, F)
    return np.asarray(V, float), np.asarray(F, np.int64)


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _param_job(path, subdivide, res, queue):
    import tracemalloc

    from sgi.codec.geometry_image import resample
    from sgi.codec.param import parameterize, quality

    V, F = _mesh(path, subdivide)
    base = _peak_mb()
    start = time.perf_counter()
    param = parameterize(V, F)
    seconds = time.perf_counter() - start
    param_peak = _peak_mb()
    # Again under tracemalloc for the numpy peak (it slows allocation, so
    # not in the timed run).
    tracemalloc.start()
    parameterize(V, F)
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    q = quality(param, V)
    start = time.perf_counter()
    resample(param, V[param.cut.kept], res, res)
    resample_seconds = time.perf_counter() - start
    queue.put(
        {
            "vertices": len(V),
            "faces": len(F),
            "parameterization_seconds": seconds,
            "newton_iterations": param.flow.iterations,
            "seconds_per_newton_iteration": param.flow.seconds / max(1, param.flow.iterations),
            "flow_seconds": param.flow.seconds,
            "factorization_seconds": param.flow.factor_seconds,
            "ptolemy_flips": param.flow.flips,
            "curvature_error": param.flow.curvature_error,
            "flipped_triangles": q["flipped_triangles"],
            "quasi_conformal_mean": q["quasi_conformal"]["mean"],
            "modulus": param.modulus,
            "peak_numpy_mb": traced_peak / 2**20,
            "peak_rss_mb": param_peak,
            "rss_growth_mb": param_peak - base,
            f"resample_{res}_seconds": resample_seconds,
        }
    )


def _eigsh_job(path, k, seed, queue):
    import numpy as np
    import scipy.sparse.linalg as spla

    from sgi.codec.laplacian import mass_matrix, stiffness_matrix

    V, F = _mesh(path, 0)
    K, M = stiffness_matrix(V, F), mass_matrix(V, F)
    base = _peak_mb()
    start = time.perf_counter()
    # A seeded start vector: ARPACK's own random one makes the time vary
    # between runs (19 s to 78 s seen on this machine for the same call).
    v0 = np.random.default_rng(seed).standard_normal(K.shape[0])
    spla.eigsh(K, k=k, M=M, sigma=-1e-3, v0=v0)
    seconds = time.perf_counter() - start
    queue.put(
        {
            "vertices": len(V),
            "k": k,
            "seconds": seconds,
            "peak_rss_mb": _peak_mb(),
            "rss_growth_mb": _peak_mb() - base,
        }
    )


def _in_subprocess(target, *args):
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=target, args=(*args, queue))
    proc.start()
    result = queue.get()
    proc.join()
    return result


def timing(path: Path, k: int, res: int, seed: int) -> dict:
    print(f"bench.param: parameterizing {path.name}", file=sys.stderr)
    p35 = _in_subprocess(_param_job, str(path), 0, res)
    print(f"bench.param: {p35['parameterization_seconds']:.1f} s; subdivided once", file=sys.stderr)
    p140 = _in_subprocess(_param_job, str(path), 1, res)
    print(f"bench.param: {p140['parameterization_seconds']:.1f} s; eigsh k={k}", file=sys.stderr)
    eig = _in_subprocess(_eigsh_job, str(path), k, seed)
    print(f"bench.param: eigsh {eig['seconds']:.1f} s", file=sys.stderr)
    ratio = p35["parameterization_seconds"] / eig["seconds"]
    return {
        "mesh": str(path),
        "parameterization_35k": p35,
        "parameterization_140k": p140,
        f"eigsh_k{k}_35k": eig,
        "ratio_param_over_eigsh": ratio,
        "target_ratio": 0.25,
        "meets_target": ratio <= 0.25,
    }


def cut_study(areas: list[float], res: int) -> dict:
    import numpy as np

    from sgi.codec.geometry_image import geometry_image
    from sgi.codec.mesh import load_mesh
    from sgi.codec.metrics import compare
    from sgi.codec.param import parameterize, quality

    rows = []
    for path in sorted(SHARED.glob("*.ply")):
        mesh = load_mesh(path)
        V = mesh.unit_vertices
        diag = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
        for area in areas:
            print(f"bench.param: {path.name} cut area {area}", file=sys.stderr)
            param = parameterize(V, mesh.faces, cut_area=area)
            q = quality(param, V)
            gi = geometry_image(param, V, res, res)
            err = compare(V, gi.reconstruction, mesh.faces)
            rows.append(
                {
                    "mesh": path.name,
                    "cut_area": area,
                    "removed_vertices": q["removed_vertices"],
                    "modulus": q["modulus"],
                    "area_log_ratio_mean": q["area_log_ratio"]["mean"],
                    "area_log_ratio_p5": q["area_log_ratio"]["p5"],
                    "area_log_ratio_p95": q["area_log_ratio"]["p95"],
                    "quasi_conformal_mean": q["quasi_conformal"]["mean"],
                    f"gi{res}_d_r_over_diagonal": err["d_r"] / diag,
                    f"gi{res}_d_H": err["d_H"],
                    "flipped_triangles": q["flipped_triangles"],
                }
            )
    return {"resolution": res, "rows": rows}


def _map_row(param, V, F) -> dict:
    import numpy as np

    from sgi.codec.area import area_distortion
    from sgi.codec.geometry_image import geometry_image, grid_mesh
    from sgi.codec.metrics import compare, surface_distance

    area = area_distortion(param, V)
    row = {
        "map": param.map,
        "energy": param.energy,
        "axis": param.axis,
        "cut_ends": [int(e) for e in param.cut.ends],
        "stretch": param.stretch,
        "log_area_p5": area["p5"],
        "log_area_p95": area["p95"],
        "log_area_min": area["min"],
        "flipped_triangles": area["flipped_triangles"],
    }
    for res in (256, 512):
        gi = geometry_image(param, V, res, res)
        row[f"gi{res}_d_r"] = compare(V, gi.reconstruction, F)["d_r"]
    GV, GF = grid_mesh(gi.positions)
    distance = surface_distance(V, F, GV, GF, np.random.default_rng(0))
    row["gi512_grid_p2s_rms"] = distance["p2s_rms"]
    return row


def maps(runs: int, names: list[str] | None = None) -> dict:
    import statistics

    from sgi.codec.mesh import load_mesh
    from sgi.codec.param import parameterize

    rows = []
    for path in sorted(SHARED.glob("*.ply")):
        if names and not any(path.name.startswith(name) for name in names):
            continue
        print(f"bench.param: {path.name}", file=sys.stderr, flush=True)
        mesh = load_mesh(path)
        V, F = mesh.unit_vertices, mesh.faces
        row = {"mesh": path.name, "vertices": len(V)}
        for name, kwargs in (
            ("conformal", {"map": "conformal", "axis": "pca"}),
            ("stretch", {"map": "stretch", "axis": "auto"}),
            ("isometric", {"map": "isometric", "axis": "auto"}),
        ):
            seconds = []
            for _ in range(runs):
                start = time.perf_counter()
                param = parameterize(V, F, **kwargs)
                seconds.append(time.perf_counter() - start)
            row[name] = {**_map_row(param, V, F), "seconds": statistics.median(seconds)}
        row["time_ratio"] = row["stretch"]["seconds"] / row["conformal"]["seconds"]
        row["isometric_time_ratio"] = row["isometric"]["seconds"] / row["conformal"]["seconds"]
        rows.append(row)
    return {"runs": runs, "rows": rows}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.param", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--mesh", type=Path, default=NEFERTITI)
    parser.add_argument("--k", type=int, default=300, help="eigenpairs for the eigsh baseline")
    parser.add_argument("--res", type=int, default=512, help="resampling resolution")
    parser.add_argument("--seed", type=int, default=0, help="seed of eigsh's start vector")
    parser.add_argument(
        "--cut-study",
        action="store_true",
        help="measure distortion and GI error against the cut size instead",
    )
    parser.add_argument(
        "--cut-areas", type=float, nargs="+", default=[0.0, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05]
    )
    parser.add_argument(
        "--maps",
        action="store_true",
        help="conformal, stretch and isometric maps on the shared meshes",
    )
    parser.add_argument("--runs", type=int, default=3, help="timed runs per map (--maps)")
    parser.add_argument(
        "--only", nargs="+", metavar="NAME", help="--maps on the meshes whose names start so"
    )
    args = parser.parse_args(argv)
    if args.maps:
        result = maps(args.runs, args.only)
    elif args.cut_study:
        result = cut_study(args.cut_areas, 256)
    else:
        if not args.mesh.is_file():
            print(f"bench.param: {args.mesh} not found", file=sys.stderr)
            return 2
        result = timing(args.mesh, args.k, args.res, args.seed)
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
