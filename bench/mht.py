"""Benchmark: our banded eigensolver against scipy's eigsh on the same operator.

    python -m bench.mht --mesh ../shared/meshes/nefertiti-35k.ply --m 100 500 1000

For each m, both solvers run in a fresh subprocess (so peak memory is each
one's own), on the cotangent stiffness K and lumped mass M of the mesh in
unit-cube units.  The baseline is ``eigsh(K, k=m, M=M, sigma=-1e-3)`` with scipy's default
tolerance (machine precision); ``--same-tol-baseline`` adds eigsh at our
ARPACK tolerance, which isolates what the banding itself buys.  Prints
one JSON object: per m and solver the wall time (median over --repeat runs),
peak resident memory, the largest residual ``|K x - lambda M x|_inf``, the
M-orthonormality error, and the speed-up of ours over eigsh.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import statistics
import sys
import time
from pathlib import Path


def _operator(mesh_path, subdivide=0):
    from sgi.codec.laplacian import stiffness_matrix, vertex_areas
    from sgi.codec.mesh import load_mesh

    mesh = load_mesh(mesh_path)
    V, F = mesh.unit_vertices, mesh.faces
    if subdivide:
        import trimesh.remesh

        for _ in range(subdivide):  # midpoint subdivision: 4x the faces, ~4x the vertices
            V, F = trimesh.remesh.subdivide(V, F)
    return stiffness_matrix(V, F), vertex_areas(V, F)


def _run(solver, mesh_path, subdivide, m, band, queue):
    import numpy as np
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    K, mass = _operator(mesh_path, subdivide)
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    start = time.perf_counter()
    from sgi.codec.eigen import DEFAULT_TOL, banded_eigenpairs

    if solver == "banded":
        values, vectors, bands = banded_eigenpairs(K, mass, m, band=band)
        extra = {"bands": len(bands), "tol": DEFAULT_TOL}
    else:
        tol = DEFAULT_TOL if solver == "eigsh_same_tol" else 0.0
        values, vectors = spla.eigsh(K, k=m, M=sp.diags(mass), sigma=-1e-3, tol=tol)
        order = np.argsort(values)
        values, vectors = values[order], vectors[:, order]
        extra = {"tol": tol}
    seconds = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    residual = float(np.abs(K @ vectors - (mass[:, None] * vectors) * values).max())
    gram = vectors.T @ (mass[:, None] * vectors)
    queue.put(
        {
            "seconds": seconds,
            "peak_rss_mb": peak / 1024,
            "rss_growth_mb": (peak - base_rss) / 1024,
            "max_residual": residual,
            "orthonormality_error": float(np.abs(gram - np.eye(m)).max()),
            "lambda_max": float(values[-1]),
            "values": values.tolist(),
            **extra,
        }
    )


def measure(solver, mesh_path, subdivide, m, band):
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_run, args=(solver, mesh_path, subdivide, m, band, queue))
    proc.start()
    result = queue.get()
    proc.join()
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mesh", default="../shared/meshes/nefertiti-35k.ply")
    parser.add_argument("--m", type=int, nargs="+", default=[100, 500, 1000])
    parser.add_argument("--band", type=int, default=None, help="pairs per band (default: ours)")
    parser.add_argument("--repeat", type=int, default=1, help="runs per solver and m (median)")
    parser.add_argument(
        "--subdivide",
        type=int,
        default=0,
        help="midpoint-subdivide the mesh this many times first (35k -> 140k)",
    )
    parser.add_argument("--skip-baseline", action="store_true", help="time only our solver")
    parser.add_argument(
        "--same-tol-baseline",
        action="store_true",
        help="also time eigsh with our ARPACK tolerance instead of its default 0",
    )
    args = parser.parse_args(argv)
    if not Path(args.mesh).is_file():
        print(f"bench.mht: error: {args.mesh}: no such file", file=sys.stderr)
        return 2
    from sgi.codec.eigen import DEFAULT_BAND

    band = args.band or DEFAULT_BAND
    K, _ = _operator(args.mesh, args.subdivide)
    report = {
        "mesh": args.mesh,
        "subdivide": args.subdivide,
        "vertices": K.shape[0],
        "band": band,
        "runs": [],
    }
    for m in args.m:
        row = {"m": m}
        solvers = ["banded"]
        if not args.skip_baseline:
            solvers.append("eigsh")
            if args.same_tol_baseline:
                solvers.append("eigsh_same_tol")
        for solver in solvers:
            runs = []
            for i in range(args.repeat):
                print(f"bench.mht: m={m} {solver} run {i + 1}/{args.repeat}", file=sys.stderr)
                runs.append(measure(solver, args.mesh, args.subdivide, m, band))
            best = dict(runs[-1])
            best["seconds"] = statistics.median(r["seconds"] for r in runs)
            best["all_seconds"] = [r["seconds"] for r in runs]
            row[solver] = best
        if "eigsh" in row:
            import numpy as np

            a, b = np.array(row["banded"]["values"]), np.array(row["eigsh"]["values"])
            row["max_relative_eigenvalue_difference"] = float(
                np.max(np.abs(a[1:] - b[1:]) / np.abs(b[1:]))
            )
            row["speedup"] = row["eigsh"]["seconds"] / row["banded"]["seconds"]
            row["memory_ratio"] = row["banded"]["rss_growth_mb"] / row["eigsh"]["rss_growth_mb"]
        if "eigsh_same_tol" in row:
            row["speedup_same_tol"] = row["eigsh_same_tol"]["seconds"] / row["banded"]["seconds"]
        for solver in solvers:
            row.get(solver, {}).pop("values", None)
        row["result_matrix_mb"] = K.shape[0] * m * 8 / 2**20
        report["runs"].append(row)
        print(json.dumps(row), file=sys.stderr)
    json.dump(report, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
