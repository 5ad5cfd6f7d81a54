"""The layers' low-pass reconstructions: the exact banded basis against the Chebyshev filter.

    python -m bench.lowpass --mesh ../shared/meshes/nefertiti-35k.ply --subdivide 0 1 \\
        --eps 0.04 0.01 --repeat 3 --exact-repeat 1

For each ``--subdivide k`` (midpoint subdivision k times: the same surface
with about 4^k times the vertices), each path runs in a child process of its
own (with one BLAS thread unless ``--blas-threads`` says otherwise), so its
peak RSS is its own:

- ``exact``: :func:`sgi.codec.spectrum.harmonics_for_tolerances` with
  ``m_max`` auto and no cache, as ``sgi encode --lowpass exact`` runs it
  (the filter's cutoff predicts m, then one banded solve, grown if short),
  and the layers' M_i truncated at the tolerance rule's m_i;
- ``filter``: :func:`sgi.codec.lowpass.low_pass_layers`, as ``sgi encode``
  runs it above ``DENSE_LIMIT`` vertices.

Reported per path: wall seconds of the work (the mesh loaded and subdivided
before the clock starts; medians over the repeats), peak RSS (the child's
``ru_maxrss``, median), m_i and the tolerance reached (max over vertices of
``|x - M_i|``, section 3.3); between the paths the d_r (RMS vertex distance,
unit cube) of each M_i and the speed-up.  One JSON object on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def load_subdivided(path: str, times: int):
    """The mesh at ``path`` midpoint-subdivided ``times`` times, as a validated Mesh."""
    import trimesh

    from sgi.codec.mesh import load_mesh, mesh_from_arrays

    mesh = load_mesh(path)
    if times == 0:
        return mesh
    V, F = mesh.vertices, mesh.faces
    for _ in range(times):
        V, F = trimesh.remesh.subdivide(V, F)
    return mesh_from_arrays(V, F, name=f"{path} subdivided {times}x")


def child(args) -> None:
    import numpy as np

    mesh = load_subdivided(args.mesh, args.subdivide)
    X = mesh.unit_vertices
    start = time.perf_counter()
    extra = {}
    if args.child == "exact":
        from sgi.codec.layers import eigenfunction_counts
        from sgi.codec.spectrum import harmonics_for_tolerances

        basis = harmonics_for_tolerances(mesh, args.eps, use_cache=False)
        counts = eigenfunction_counts(basis, X, args.eps)
        C = basis.transform(X)
        recon = np.stack([basis.reconstruct(C, m) for m in counts])
        extra = {"eigenfunctions": basis.size, "solve_seconds": basis.solve_seconds}
    else:
        from sgi.codec.lowpass import low_pass_layers

        found = low_pass_layers(mesh, args.eps)
        counts, recon = found.counts, found.reconstructions
        extra = {
            "cutoffs": found.cutoffs.tolist(),
            "degrees": found.degrees,
            "lambda_max": found.lambda_max,
            "coarse_vertices": found.coarse_vertices,
            "lambda_maxes": found.lambda_maxes,
        }
    seconds = time.perf_counter() - start
    reached = np.linalg.norm(X[None] - recon, axis=2).max(axis=1)
    np.save(args.out, recon)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(
        json.dumps(
            {
                "vertices": mesh.n_vertices,
                "seconds": seconds,
                "peak_rss_bytes": peak,
                "counts": [int(c) for c in counts],
                "max_residuals": reached.tolist(),
                **extra,
            }
        )
    )


def run_child(method: str, mesh: str, k: int, eps, out: Path, threads: int | None) -> dict:
    argv = [sys.executable, "-m", "bench.lowpass", "--child", method, "--mesh", mesh]
    argv += ["--subdivide", str(k), "--out", str(out), "--eps", *map(str, eps)]
    env = dict(os.environ)
    if threads is not None:
        env.update(OPENBLAS_NUM_THREADS=str(threads), OMP_NUM_THREADS=str(threads))
    proc = subprocess.run(argv, capture_output=True, text=True, cwd=REPO, env=env)
    if proc.returncode != 0:
        raise SystemExit(f"bench.lowpass: {method} at subdivision {k} failed:\n{proc.stderr}")
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    print(
        f"bench.lowpass: {Path(mesh).name} x{k} {method}: {result['seconds']:.1f} s, "
        f"{result['peak_rss_bytes'] / 2**30:.2f} GiB, m {result['counts']}",
        file=sys.stderr,
    )
    return result


def summarize(runs: list[dict]) -> dict:
    first = runs[-1]
    return {
        "runs": len(runs),
        "seconds_median": statistics.median(r["seconds"] for r in runs),
        "seconds": [round(r["seconds"], 2) for r in runs],
        "peak_rss_gib_median": statistics.median(r["peak_rss_bytes"] for r in runs) / 2**30,
        **{k: v for k, v in first.items() if k not in ("seconds", "peak_rss_bytes")},
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mesh", default=str(REPO.parent / "shared/meshes/nefertiti-35k.ply"))
    parser.add_argument("--subdivide", type=int, nargs="+", default=[0])
    parser.add_argument("--eps", type=float, nargs="+", default=[0.04, 0.01])
    parser.add_argument("--repeat", type=int, default=3, help="runs of the filter per mesh")
    parser.add_argument("--exact-repeat", type=int, default=1, help="runs of the exact path")
    parser.add_argument(
        "--blas-threads",
        type=int,
        default=1,
        help="OpenBLAS threads of both children (default 1: on a shared 2-core machine "
        "threaded BLAS under oversubscription slowed the filter's block products about 5x; "
        "0 leaves the environment alone)",
    )
    parser.add_argument("--child", choices=("exact", "filter"), help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    args.blas_threads = args.blas_threads or None
    if args.child:
        args.subdivide = args.subdivide[0]
        child(args)
        return
    import numpy as np

    results = []
    with tempfile.TemporaryDirectory() as scratch:
        for k in args.subdivide:
            paths = {m: Path(scratch) / f"{m}-{k}.npy" for m in ("exact", "filter")}
            filt = [
                run_child("filter", args.mesh, k, args.eps, paths["filter"], args.blas_threads)
                for _ in range(args.repeat)
            ]
            exact = [
                run_child("exact", args.mesh, k, args.eps, paths["exact"], args.blas_threads)
                for _ in range(args.exact_repeat)
            ]
            a, b = np.load(paths["exact"]), np.load(paths["filter"])
            d_r = np.sqrt(((a - b) ** 2).sum(axis=2).mean(axis=1))
            entry = {
                "subdivide": k,
                "vertices": filt[0]["vertices"],
                "eps": args.eps,
                "exact": summarize(exact),
                "filter": summarize(filt),
                "d_r_between_layers": d_r.tolist(),
                "d_r_over_eps": (d_r / np.array(args.eps)).tolist(),
            }
            entry["speedup"] = entry["exact"]["seconds_median"] / entry["filter"]["seconds_median"]
            results.append(entry)
    print(
        json.dumps(
            {"mesh": args.mesh, "load_average": os.getloadavg(), "results": results}, indent=1
        )
    )


if __name__ == "__main__":
    main()
