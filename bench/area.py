"""Benchmark: the area-equalizing map (sgi.codec.area) against the conformal one.

    python -m bench.area [--alpha 1.0] [--runs 3] [--mesh PATH ...]

For every mesh in ../shared/meshes and for both maps: the log area ratio
(parameter share / surface share, surface-area weighted p5 / p95, min),
flipped triangles, the lossless 16-bit GI d_r at 256 and 512 (unit-cube
units, as ``sgi gi``), and the time of the area map against the conformal
step (medians of ``--runs`` runs in this process).  A mesh on which the map
raises is reported with its error.  JSON on stdout, progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


def _gi_errors(param, V, F) -> dict:
    from sgi.codec.geometry_image import geometry_image
    from sgi.codec.metrics import compare

    out = {}
    for res in (256, 512):
        gi = geometry_image(param, V, res, res)
        out[f"gi{res}_d_r"] = compare(V, gi.reconstruction, F)["d_r"]
    return out


def _row(path: Path, alpha: float, runs: int) -> dict:
    from sgi.codec.area import area_distortion, equalize_area
    from sgi.codec.mesh import load_mesh
    from sgi.codec.param import parameterize
    from sgi.errors import SGIError

    mesh = load_mesh(path)
    V, F = mesh.unit_vertices, mesh.faces
    conformal_s, area_s = [], []
    for _ in range(runs):
        start = time.perf_counter()
        param = parameterize(V, F)
        conformal_s.append(time.perf_counter() - start)
    row = {
        "mesh": path.name,
        "vertices": len(V),
        "conformal": {**area_distortion(param, V), **_gi_errors(param, V, F)},
        "conformal_seconds": statistics.median(conformal_s),
    }
    try:
        for _ in range(runs):
            start = time.perf_counter()
            equal = equalize_area(param, V, alpha=alpha)
            area_s.append(time.perf_counter() - start)
    except SGIError as exc:
        row["area"] = {"error": str(exc)}
        return row
    row["area"] = {**area_distortion(equal, V), **_gi_errors(equal, V, F)}
    row["area_seconds"] = statistics.median(area_s)
    row["time_ratio"] = row["area_seconds"] / row["conformal_seconds"]
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.area", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--mesh", type=Path, nargs="+", default=None)
    parser.add_argument("--alpha", type=float, default=1.0, help="equalize rho^alpha")
    parser.add_argument("--runs", type=int, default=3, help="timed runs per map (median)")
    args = parser.parse_args(argv)
    paths = args.mesh or sorted(SHARED.glob("*.ply"))
    rows = []
    for path in paths:
        print(f"bench.area: {path.name}", file=sys.stderr, flush=True)
        rows.append(_row(path, args.alpha, max(1, args.runs)))
    json.dump({"alpha": args.alpha, "rows": rows}, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
