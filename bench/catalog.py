"""Catalog throughput: ``sgi encode DIR`` on a Dask cluster of 1 against 2 workers.

    nice python -m bench.catalog --workers 1 2 --res 64 128 --split-steps 4

The catalog is eight meshes: the six in ../shared/meshes (``SGI_SHARED_MESHES``)
and two more made from them, spot and koala midpoint-subdivided once (11.7k
and 16k vertices, so they take the filter path of the low-pass layers).  Each
``--workers N`` runs the real command, ``sgi encode DIR -o OUT --workers N
--json``, in a child process with a fresh eigenpair cache (every run does the
same work from cold), over the same folder with the same options; the first
``--workers`` value is the baseline timed in the same run.

Reported per run: the wall seconds of the whole command (``wall_seconds``),
the seconds from the local cluster's start line on stderr to the exit
(``encode_seconds``: the catalog's work, less the cluster's start), the
tasks' own seconds summed (``task_seconds``), meshes encoded and failed, and
the load average before and after (the machine may be shared: figures taken
under load say so).  Speed-ups are baseline over run, on both clocks; the
issue's target is 1.7 for two workers against one.  One JSON object on stdout.

Measured 2026-12-21 on the 2-core machine shared with other agents (load
average 20 falling to 15 during the runs, the command niced), with the
defaults above: 1 worker 878 s wall (854 s after the cluster's start, tasks
842 s; nefertiti-35k alone 250 s), 2 workers 457 s (448 s): 1.92x wall, 1.91x
after the start.  The load fell between the runs, which favours the second.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SGI_SHARED_MESHES", REPO.parent / "shared" / "meshes"))
#: The two meshes made here: (shared mesh's name prefix, midpoint subdivisions).
SUBDIVIDED = (("spot", 1), ("koala", 1))
TARGET_SPEEDUP = 1.7


def build_catalog(folder: Path) -> list[dict]:
    """Write the eight meshes into ``folder``; their names and vertex counts."""
    import trimesh

    from sgi.codec.mesh import load_mesh

    sources = sorted(SHARED.glob("*.ply"))
    if len(sources) < 6:
        raise SystemExit(f"bench.catalog: need the six shared meshes in {SHARED}")
    meshes = []
    for path in sources:
        shutil.copyfile(path, folder / path.name)
        meshes.append({"name": path.stem, "vertices": load_mesh(path).n_vertices})
    for prefix, times in SUBDIVIDED:
        (path,) = [p for p in sources if p.name.startswith(prefix)]
        mesh = load_mesh(path)
        V, F = mesh.vertices, mesh.faces
        for _ in range(times):
            V, F = trimesh.remesh.subdivide(V, F)
        name = f"{path.stem}-sub{times}"
        trimesh.Trimesh(V, F, process=False).export(folder / f"{name}.ply")
        meshes.append({"name": name, "vertices": len(V)})
    return meshes


def run_catalog(folder: Path, workers: int, options: list[str], scratch: Path) -> dict:
    """One ``sgi encode DIR --workers N``; its clocks and outcome."""
    out = scratch / f"out-{workers}"
    env = {**os.environ, "SGI_CACHE_DIR": str(scratch / f"cache-{workers}")}
    command = [sys.executable, "-m", "sgi.tools.cli", "encode", str(folder), "-o", str(out)]
    command += ["--workers", str(workers), "--json", *options]
    load_before = os.getloadavg()
    start = time.perf_counter()
    cluster_up = None
    with open(scratch / f"stdout-{workers}.jsonl", "w+") as stdout:
        proc = subprocess.Popen(command, stdout=stdout, stderr=subprocess.PIPE, text=True, env=env)
        log = []
        for line in proc.stderr:
            log.append(line)
            if cluster_up is None and "local cluster of" in line:
                cluster_up = time.perf_counter()
        status = proc.wait()
        wall = time.perf_counter() - start
        stdout.seek(0)
        records = [json.loads(line) for line in stdout if line.strip()]
    if status not in (0, 1) or cluster_up is None:
        raise SystemExit(f"bench.catalog: --workers {workers} exited {status}:\n{''.join(log)}")
    ok = [r for r in records if r["status"] == "ok"]
    return {
        "workers": workers,
        "exit_status": status,
        "wall_seconds": wall,
        "cluster_start_seconds": cluster_up - start,
        "encode_seconds": wall - (cluster_up - start),
        "task_seconds": sum(r["task_seconds"] for r in ok),
        "encoded": len(ok),
        "failed": {r["name"]: r["message"] for r in records if r["status"] != "ok"},
        "per_mesh_task_seconds": {r["name"]: r["task_seconds"] for r in ok},
        "load_average_before": load_before[0],
        "load_average_after": os.getloadavg()[0],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--res", nargs="+", default=["64", "128"])
    parser.add_argument("--bpp", default="1.0")
    parser.add_argument("--split-steps", default="4")
    args = parser.parse_args(argv)
    options = ["--res", *args.res, "--bpp", args.bpp, "--split-steps", args.split_steps]
    with tempfile.TemporaryDirectory(prefix="bench-catalog-") as tmp:
        scratch = Path(tmp)
        folder = scratch / "catalog"
        folder.mkdir()
        meshes = build_catalog(folder)
        runs = [run_catalog(folder, n, options, scratch) for n in args.workers]
    base = runs[0]
    for run in runs:
        run["speedup_wall"] = base["wall_seconds"] / run["wall_seconds"]
        run["speedup_encode"] = base["encode_seconds"] / run["encode_seconds"]
    result = {
        "bench": "catalog",
        "command": "sgi encode DIR -o OUT --workers N --json " + " ".join(options),
        "cpu_count": os.cpu_count(),
        "meshes": meshes,
        "baseline_workers": base["workers"],
        "target_speedup": TARGET_SPEEDUP,
        "runs": runs,
    }
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
